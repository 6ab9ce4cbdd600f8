//! The `fused` grip method: the paper's cures for its own errors, built as a second method
//! beside [`super::paper`].
//!
//! Per frame:
//! 1. **Ground**: a robust plane ([`super::ground`]) through points no mask covers, over the whole
//!    frame and again around each log (a heightfield is only locally flat).
//! 2. **Mask and depth consistency**: mask points on the ground (within `ground_band_m`) or far
//!    above it are dropped; a detection with too few points raised above the ground is flat
//!    (a road or ground patch) and is skipped as [`SkipReason::GroundLike`]. Once a track is
//!    seasoned its mask also grows (`mask_grow_px`) into unclaimed pixels on the model's
//!    surface, up to the log's depth edges: a learnt segmenter's masks stop short of them.
//! 3. **Fusion over time**: every tracked log's points go, in the world frame (through the
//!    frame's pose), into the track's voxel map: bounded (`max_voxels_per_log`), each voxel a
//!    running mean whose weight is capped (so it follows a slowly drifting pose), voxels not seen
//!    for `max_voxel_age_frames` dropped. A frame whose points do not lie on the track's model
//!    (the tracker switched logs) restarts the map.
//! 4. **Whole-log model**: a truncated cone ([`super::cone_fit`]) fitted to the fused points,
//!    warm-started from the last fit, with the ground contact prior when the log rests on the
//!    ground. Each end is *seen* once two frames showed it inside the image with background
//!    (not the log, not an occluder) beyond it; an unseen end is placed at the nominal log length
//!    (`nominal_length_m`, the assortment length the harvester bucks to) from the seen one.
//! 5. **Grip point**: on the top surface above the model's centre of gravity (METHOD.md), with its
//!    one-sigma uncertainty along radial / axial / vertical from the fit's covariance (and at
//!    least the scatter of the track's last grips), and the probability that the grapple closes
//!    around the log given that uncertainty.
//! 6. **Proposal**: the paper's rule (candidates within the working range, nearest first) among
//!    estimates whose grasp probability is at least `min_grasp_probability` and whose sigmas are
//!    within `max_sigma_m`.
//!
//! 7. **Bundle grips** ([`super::bundle`]): around the proposal and its side-by-side neighbours,
//!    this frame's or remembered (`recent`), when the grapple holds them all.
//!
//! Steps 2 to 5 run per log on [`FusedConfig::threads`] threads: each log works on its own
//! track's model, and the results are put together in the segmenter's order, so the estimates
//! are the same on any number of threads.

use std::collections::{BTreeMap, HashMap};
use std::hash::{BuildHasherDefault, Hasher};
use std::sync::OnceLock;

use loggrip_common::graspable::{Frustum, Grapple, WORLD_UP, frustum_centroid_from_small_end_m};
use nalgebra::{Isometry3, Matrix3, Point3, Unit, Vector3, Vector6};

use super::bundle::{self, BundleConfig};
use super::cone_fit::{ConeFit, ConeFitConfig, ConeFitError, FitPoint, ShapePriors, fit_cone_with};
use super::ground::{GroundConfig, GroundPlane, SplitMix, fit_plane};
use super::{
    GripEstimate, GripEstimator, GripInput, GripOutput, SelectionConfig, SkipCounts, SkipReason,
};
use crate::cloud::DepthCloud;
use crate::frame::Instance;
use crate::track::TrackId;

/// The fused method's parameters.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FusedConfig {
    pub selection: SelectionConfig,
    pub ground: GroundConfig,
    pub cone: ConeFitConfig,
    pub grapple: Grapple,
    /// Fused map voxel edge (m).
    pub voxel_m: f64,
    pub max_voxels_per_log: usize,
    /// Observations a voxel's mean counts at most (older ones fade: a drifting pose is followed).
    pub voxel_count_cap: u32,
    /// Voxels not observed for this many frames are dropped (SLAM drift bound).
    pub max_voxel_age_frames: u64,
    /// Mask pixels used per log and frame at most (evenly spread).
    pub max_points_per_mask: usize,
    /// Points lower than this above the ground are ground, not log (m).
    pub ground_band_m: f64,
    /// Points higher than this above the ground are not on a log (m).
    pub max_height_m: f64,
    /// A detection is flat (road, ground) when fewer than this share of its points are at least
    /// `raised_m` above the ground.
    pub min_raised_fraction: f64,
    pub raised_m: f64,
    /// Median distance (m) of a frame's points from the track's model above which the track is
    /// taken to have switched logs and its map restarts.
    pub track_switch_m: f64,
    /// Once a track's model is seasoned, a frame's points farther than this from its surface
    /// (or 3 residual sigmas, if more) are not its log's (a neighbour merged into the mask, a
    /// mask that bleeds onto the next log) and are left out of its map (m). The silhouettes and
    /// the ends still see them: a model that is off cannot narrow its own radius prior.
    pub surface_gate_m: f64,
    /// A track unseen for this many frames is forgotten.
    pub forget_track_frames: u64,
    /// How far (pixels) a mask grows into the pixels around it that no mask claims and whose
    /// points lie on the track's model (within the surface gate), once the model is seasoned:
    /// a learnt segmenter's masks stop short of the log's silhouette (the shipped model's
    /// cover about 84 % of a log's pixels on the sparse row), which narrows the silhouette
    /// radius. The growth stops where the points leave the surface (a depth edge). The shipped
    /// model's masks miss up to 11 pixels along the top edge of a log's far end, 6 m away
    /// (docs/evaluation.md); at 6 pixels the far end's silhouette looked the narrower and the
    /// large end was taken at the small one. Set it to the segmenter's
    /// [`crate::frame::Segmenter::mask_shortfall_px`] (`eval` and `run` do; the default is
    /// the shipped model's): growth from a whole mask takes only pixels of other logs and of
    /// the ground that happen to lie within the gate (with the oracle's masks, 12 pixels
    /// instead of its 4 took the dense pile's radial and vertical RMSE from 0.012 and 0.009 m
    /// to 0.030 and 0.018 m). 0: masks as they are.
    pub mask_grow_px: u32,
    /// How far (pixels) of `mask_grow_px` a mask may grow past the model's extent along its
    /// axis (and at most 0.5 m, `GROW_PAST_END_MAX_M`). A mask that stops short of a log's end
    /// gets its end back this way, but grown as far there as across the log it ran on past the
    /// end: on the sparse row with the model's masks, 12 pixels everywhere put the small end
    /// 0.19 m too far out, and no growth past the ends left a large end of the unorganized pile
    /// 8 cm short (docs/evaluation.md).
    pub mask_grow_past_end_px: u32,
    /// The logs' nominal length (m), used to place an end that has not been seen; `None`: never.
    pub nominal_length_m: Option<f64>,
    /// How far (m) an observed length may fall short of the nominal one, or run past it, and
    /// still count as the whole log. A log observed shorter or longer than that with both ends
    /// seen has an end that is not where the log ends (a mask cut short, or one run on over
    /// the next log's end): its centre of gravity is in doubt along the axis by half the
    /// difference. With the model's masks on the calibration worlds' dense pile, a nearest log
    /// modelled 0.3-0.4 m too long put its grip 13-15 cm off along the axis, under axial
    /// sigmas of 8 cm (docs/evaluation.md, "Calibration").
    pub length_tolerance_m: f64,
    /// How far (m) a model may run past the nominal length before it is refused as more than
    /// one log (`too_long`: two logs end to end in one mask, or a log and the ground beyond it).
    pub max_length_excess_m: f64,
    /// Lowest grasp probability a proposal may have.
    pub min_grasp_probability: f64,
    /// Largest one-sigma uncertainty (radial, axial, vertical; m) a proposal may have.
    pub max_sigma_m: [f64; 3],
    /// Ground sample grid step (pixels).
    pub ground_stride_px: u32,
    /// Frames of evidence a log needs before it may be proposed.
    pub min_frames_fused: u32,
    /// Largest angle (rad) between a log's axis and the ground plane (logs lie down).
    pub max_axis_tilt_rad: f64,
    /// Largest taper (radius change per metre) of a fit taken for a log (cedar: under 0.01).
    pub max_taper: f64,
    /// The logs' taper, radius change per metre: mean and sigma of its size; its sign (which
    /// end is the large one) comes from the silhouettes. The centre of gravity of a 4 m log
    /// moves about 4.4 cm per centimetre of radius difference, which the fit alone measures too
    /// coarsely (the whole-log model's end radii take this taper when the fit's agrees in sign
    /// or is about zero, see `centre_of_gravity_taper`). Its size also sets how far from the
    /// middle the centre of gravity may lie when the large end is in doubt, for the axial sigma
    /// (`grip_of`), and its sigma how far it may lie from the nominal one. Default: Japanese
    /// cedar as the simulator draws it, 0.8-2 cm per metre in diameter, uniformly
    /// (docs/simulator.md): 0.007 a metre in radius, sigma 0.006 / sqrt(12) = 0.0017 (the
    /// small ends' 0.16 m floor narrows it a little more). `None`: the taper as measured, and
    /// the model's own offset of the centre of gravity stands for that distance.
    pub nominal_taper: Option<[f64; 2]>,
    /// An instance with more than this share of its mask pixels inside better-scored
    /// instances' masks is a duplicate (a learnt segmenter's second detection of a log, or a
    /// fragment of it such as its lower half) and is skipped. A pixel two kept masks share is
    /// the better-scored one's. Above 1: no instance is a duplicate.
    pub max_mask_overlap: f64,
    /// Bundle grips around the proposed log and its neighbours (`None`: single logs only).
    pub bundles: Option<BundleConfig>,
    /// Threads the logs of a frame are estimated on (0: the machine's cores). The estimates
    /// are the same on any number.
    pub threads: usize,
    /// The depth camera's one-sigma depth error at 1 m (m); a stereo camera's grows with the
    /// square of the range (`ZED2i` datasheet: under 1 % up to 3 m, 0.0031). The uncertainty of
    /// a far log's grip grows with it.
    pub depth_sigma_at_1m_m: f64,
}

impl Default for FusedConfig {
    fn default() -> Self {
        Self {
            selection: SelectionConfig::default(),
            ground: GroundConfig::default(),
            cone: ConeFitConfig::default(),
            grapple: Grapple::default(),
            voxel_m: 0.03,
            max_voxels_per_log: 20_000,
            voxel_count_cap: 20,
            max_voxel_age_frames: 450,
            max_points_per_mask: 2000,
            ground_band_m: 0.06,
            max_height_m: 1.5,
            min_raised_fraction: 0.35,
            raised_m: 0.06,
            track_switch_m: 0.12,
            surface_gate_m: 0.05,
            forget_track_frames: 300,
            mask_grow_px: crate::segment::onnx::MASK_SHORTFALL_PX,
            mask_grow_past_end_px: 6,
            nominal_length_m: Some(4.0),
            length_tolerance_m: 0.2,
            max_length_excess_m: 0.5,
            min_grasp_probability: 0.9,
            max_sigma_m: [0.05, 0.1, 0.05],
            ground_stride_px: 8,
            min_frames_fused: 5,
            max_axis_tilt_rad: 0.15,
            max_taper: 0.02,
            nominal_taper: Some([0.007, 0.0017]),
            max_mask_overlap: 0.6,
            bundles: Some(BundleConfig::default()),
            threads: 0,
            depth_sigma_at_1m_m: 0.0031,
        }
    }
}

/// A log as the fused method models it (world frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LogModel {
    pub small_end: Point3<f64>,
    pub large_end: Point3<f64>,
    pub small_radius_m: f64,
    pub large_radius_m: f64,
    /// Whether the small and the large end were seen (else placed at the nominal length, or,
    /// with neither seen, the model spans only what was observed).
    pub ends_seen: [bool; 2],
}

impl LogModel {
    /// The model as `loggrip_common::graspable` describes a log.
    pub fn frustum(&self) -> Frustum {
        Frustum {
            small_end: self.small_end,
            large_end: self.large_end,
            small_radius_m: self.small_radius_m,
            large_radius_m: self.large_radius_m,
        }
    }
}

/// Uncertainty every estimate has across the log (radial, vertical; m): pose jitter, the voxel
/// grid and model error for a log resting on the ground (the contact prior holds the axis
/// height, so vertical is the better known; radially the depth noise adds
/// [`RADIAL_DEPTH_SHARE`])...
///
/// Vertical was 1 cm until 2026-12-21's seventh session: over the proposable grips of 21
/// calibration worlds (docs/evaluation.md, "Calibration") 88 % of the vertical errors fell
/// within one sigma (76-94 % in each metre of range); 5 mm brings them to 79 %.
const SIGMA_FLOOR_M: [f64; 2] = [0.015, 0.005];
/// ... and for a log resting on other logs or on nothing seen: a one-sided surface fit leaves
/// radius and axis depth coupled, which the covariance of the fit alone underrates (measured on
/// the dense pile's second layer, docs/evaluation.md).
const SIGMA_FLOOR_UNSUPPORTED_M: f64 = 0.08;
/// Shares of the contact gap, how far a fit held to the ground still ends up from resting on
/// it (its axis height above the plane less its radius, at the grip), that go into the radial
/// and the vertical sigma. The fit holds a log on the ground only softly (a 2 cm prior,
/// `ConeFitConfig::ground_contact_sigma_m`), and a one-sided surface fit trades the radius
/// against the axis's depth while keeping the top where the points show it: a radius off by d
/// moves the axis d away from or towards the camera (radially, for a log seen from the side)
/// and opens a gap of 2 d. So half the gap is radial. A gap also comes from ground that the
/// local plane fits poorly (bumpy forest floor), or from a log on other logs taken for one on
/// the ground. The grip's height is the top's, which the points show, so only a tenth goes
/// into the vertical sigma.
///
/// Measured on the calibration worlds (docs/evaluation.md, "Calibration"), before the gap
/// counted: of the proposable candidates held to the ground, those within 4 cm of resting on
/// it were 89-90 % within one radial sigma, those 4-6 cm off 6-34 %, those 6-10 cm off 0-22 %;
/// the vertical tenth brought the vertical share of those worlds, each log weighted equally,
/// to about 68 % (offline, from the sigmas and gaps of a temporary build).
const CONTACT_GAP_SHARE: [f64; 2] = [0.5, 0.1];
/// Uncertainty of an observed end along the axis (m) near the camera...
const SIGMA_END_M: f64 = 0.03;
/// ... and the part that grows with the depth noise at the grip's range, as a share of one
/// pixel's depth sigma there (`FusedConfig::depth_sigma_at_1m_m`): the end is a quantile of
/// noisy voxels, and seen end-on the noise lies along the axis. The share grows with how far
/// the masks are grown back ([`depth_shares`]): growth takes the pixels within the surface
/// gate, which widens with the depth noise, so a grown mask runs on past an end by more where
/// the depth is noisier. This is the share at the shipped model's 12 pixels...
///
/// This share, [`RADIAL_DEPTH_SHARE`] and the floors were chosen on calibration worlds that
/// the evaluation does not score (`--seed 1` of sparse and unorganized, seeds 1-3 of dense):
/// over the candidates sure enough to be proposed, the seen ends' errors grew from 2 cm at
/// 4-5 m to 5-6 cm at 6-7 m, and to 15-17 cm on average at 7-8 m, where the sparse row's large
/// ends are seen end-on; the radial errors from 2.6 cm at 4-5 m to 8-10 cm at 8-14 m, while
/// the sigmas stayed at the 2.5 cm floor (docs/evaluation.md, "Calibration").
const END_DEPTH_SHARE: f64 = 0.5;
/// ... and the least of it, for masks grown by much less (the oracle's 4 pixels): at 0.5 the
/// oracle's proposable grips on the sparse row and the unorganized pile, logs seen whole,
/// were 3 cm off along the axis (median) under sigmas of 7-8 cm, 92 and 90 % within one sigma
/// (each log weighted equally; the 21 calibration worlds and the three scored runs,
/// docs/evaluation.md, "Calibration").
const END_DEPTH_SHARE_LEAST: f64 = 0.2;
/// The part of the radial uncertainty that grows with the depth noise, likewise: a one-sided
/// surface fit couples the axis's depth with the radius, and the stereo error that a block of
/// pixels shares does not average out over a frame. A mask grown farther takes more pixels at
/// the log's edges, where the gate lets the depth noise in. The share at the shipped model's
/// 12 pixels...
const RADIAL_DEPTH_SHARE: f64 = 0.2;
/// ... and the least of it: at 0.2 the oracle's proposable grips were 82 % within one radial
/// sigma (each log weighted equally; 55 logs of the same runs), the depth share making most
/// of the sigma beyond 6 m (3.4 of 4.0 cm at 7-8 m, errors 2.5 cm RMS there).
const RADIAL_DEPTH_SHARE_LEAST: f64 = 0.16;

/// The shares of one pixel's depth sigma that go into the radial sigma and into a seen end's
/// sigma along the axis, for masks grown by `mask_grow_px`: in proportion to the growth
/// relative to the shipped model's ([`crate::segment::onnx::MASK_SHORTFALL_PX`], for which
/// [`RADIAL_DEPTH_SHARE`] and [`END_DEPTH_SHARE`] were measured), and never under the least
/// shares, measured with the oracle's 4 pixels. Two segmenters are all these rest on: another
/// segmenter's masks need their own calibration (`loggrip-edge calibration`).
fn depth_shares(mask_grow_px: u32) -> [f64; 2] {
    let relative = growth_relative_to_model(mask_grow_px);
    [
        RADIAL_DEPTH_SHARE_LEAST.max(RADIAL_DEPTH_SHARE * relative),
        END_DEPTH_SHARE_LEAST.max(END_DEPTH_SHARE * relative),
    ]
}

/// The depth noise's parts (m) in the radial sigma and in a seen end's sigma along the axis,
/// for a grip `camera_to_grip` from the camera.
fn depth_noise_m(config: &FusedConfig, camera_to_grip: &Vector3<f64>) -> [f64; 2] {
    let depth_sigma = config.depth_sigma_at_1m_m * camera_to_grip.norm_squared();
    depth_shares(config.mask_grow_px).map(|share| share * depth_sigma)
}

/// How far masks grown by `mask_grow_px` are grown, relative to the shipped model's shortfall
/// ([`crate::segment::onnx::MASK_SHORTFALL_PX`]), for which the terms that grow with the
/// growth ([`depth_shares`], [`silhouette_taper_systematic`]) were measured: 1 there.
fn growth_relative_to_model(mask_grow_px: u32) -> f64 {
    f64::from(mask_grow_px) / f64::from(crate::segment::onnx::MASK_SHORTFALL_PX)
}
/// Spread of real log lengths around the nominal one (m).
const SIGMA_LENGTH_M: f64 = 0.05;
/// How far beyond an end (m) the background is probed: three rows of probes, each across the
/// middle of the log's visible face.
const END_PROBES_M: [f64; 3] = [0.15, 0.25, 0.35];
/// Where across the visible face (in radii from its middle) the probes of a row lie.
const END_PROBES_ACROSS: [f64; 3] = [-0.5, 0.0, 0.5];
/// Of the nine probes beyond an end, how many must show background for the frame to count as
/// a sighting of the end.
const END_PROBES_BACKGROUND: usize = 6;
/// Frames that must each show an end before the model takes it as seen: one frame's stereo
/// hole or mask gap beyond a log is not an end.
const END_SIGHTINGS: u32 = 2;

#[derive(Clone, Copy, Debug, Default)]
struct Voxel {
    sum: Vector3<f64>,
    count: u32,
    /// The frame index that last observed it, its low 32 bits (ages are compared in `u32`, so
    /// they hold for 2^32 frames, 9 years at 15 Hz; 32 bytes a voxel, not 40).
    last_frame: u32,
}

/// A fast hasher for packed voxel keys (splitmix finaliser).
#[derive(Clone, Copy, Debug, Default)]
struct VoxelHasher(u64);

impl Hasher for VoxelHasher {
    fn finish(&self) -> u64 {
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = self.0.rotate_left(8) ^ u64::from(b);
        }
    }

    fn write_u64(&mut self, n: u64) {
        self.0 ^= n;
    }
}

type VoxelMap = HashMap<u64, Voxel, BuildHasherDefault<VoxelHasher>>;

/// An end of a log some frames showed, with background beyond it.
#[derive(Clone, Copy, Debug)]
struct EndSighting {
    /// The end's axis point, world frame, as the last sighting placed it.
    axis_point: Point3<f64>,
    /// Frames that showed it.
    frames: u32,
}

/// One track's evidence.
#[derive(Clone, Debug, Default)]
struct TrackModel {
    voxels: VoxelMap,
    last_frame: u64,
    /// Axis points of ends sighted so far (at most 4), each with the frames that showed it.
    seen_ends: Vec<EndSighting>,
    fit: Option<ConeFit>,
    /// Frames that added points since the map (re)started.
    frames: u32,
    /// Radii measured from the silhouette, one per frame, the last [`SILHOUETTES`].
    silhouette_radii_m: std::collections::VecDeque<f64>,
    /// Tapers measured from the silhouette (the two halves' radii), likewise, along
    /// `taper_reference_axis`.
    silhouette_tapers: std::collections::VecDeque<f64>,
    /// The direction the silhouette tapers are measured along: the fit's axis when the first
    /// was.
    taper_reference_axis: Vector3<f64>,
    /// World grip points of the last [`GRIP_HISTORY`] estimates since the map (re)started: their
    /// scatter is uncertainty the fit's covariance does not see (see [`scatter_m`]).
    recent_grips_in_world: std::collections::VecDeque<Point3<f64>>,
}

/// Silhouette radius measurements a track keeps.
const SILHOUETTES: usize = 40;
/// The part of a silhouette taper's error (radius change per metre) that is the same in every
/// frame: a neighbour that hides one half's edge, a mask that stops short or bleeds at one
/// end. On the dense pile the median over 40 frames missed the true taper by up to 0.01 with
/// the oracle segmenter (two of five logs of the wrong sign or about zero) and by 0.008 with
/// the ONNX model (docs/evaluation.md), while the spread over the frames alone made such a
/// median look certain (`taper_p_wrong` 0.00). This is the least of it...
const SILHOUETTE_TAPER_SYSTEMATIC: f64 = 0.002;
/// ... which grows in proportion to how far the segmenter's masks fall short of a log
/// (`FusedConfig::mask_grow_px`): masks that stop short unevenly make one half's silhouette
/// the narrower in every frame. 0.002 at the oracle's 4 pixels (its value above), this at the
/// shipped model's 12 (0.0005 a metre per pixel): on the calibration worlds' dense pile the
/// model's masks took the large end at the small one in 612 of 3711 proposable estimates (16
/// %, grips about 0.2 m off along the axis under axial sigmas of 8 cm), 0.002 making the doubt
/// about the large end look small (docs/evaluation.md, "Calibration").
const SILHOUETTE_TAPER_SYSTEMATIC_AT_MODEL: f64 = 0.006;

/// The error of a track's silhouette taper that is the same in every frame, for masks that
/// fall short of a log by up to `mask_shortfall_px`.
fn silhouette_taper_systematic(mask_shortfall_px: u32) -> f64 {
    SILHOUETTE_TAPER_SYSTEMATIC
        .max(SILHOUETTE_TAPER_SYSTEMATIC_AT_MODEL * growth_relative_to_model(mask_shortfall_px))
}
/// Sigma (m) of the radius prior from three or more silhouettes. It is far tighter than the
/// silhouettes' own scatter (0.8 cm from frame to frame on the log below): the prior is one
/// term against the fit's up to 1000 surface points, each weighted by the fit's residual
/// variance, so at 1.5 cm the points decided the radius, and a one-sided surface fit's radius
/// is biased low where the mask covers only part of the face. On the sparse row with the
/// model's masks the silhouettes gave 0.163 m (mean of 205 frames; the log's true mean 0.159
/// m) and the fit 0.125 m, its grip 6 cm too near (docs/evaluation.md); at 1.5 mm the radius
/// follows the silhouettes and the surface places the axis.
const SILHOUETTE_RADIUS_SIGMA_M: f64 = 0.0015;
/// A mask pixel whose depth lies this many depth sigmas (at its neighbours' median depth) from
/// that median is not on the log ([`smoothed_point`]). A learnt segmenter's mask runs a pixel
/// or two onto what lies beyond a log's edge, and a median of the mask's depths around such a
/// pixel puts it on the log, just outside its true silhouette or past its end. Background
/// behind a log lies 0.3 m or more beyond its edge from the machine's camera height; the depth
/// noise of one pixel about the median of its neighbours is under one sigma (half its variance
/// is shared by the stereo matcher's blocks). On the unorganized run with the model's masks
/// the proposals of log 16, whose masks ran on past its end, went from 9 at 0.165 m radial
/// RMSE to 5 at 0.017 m; the other logs' errors moved by a centimetre or less
/// (docs/evaluation.md).
const DEPTH_JUMP_SIGMAS: f64 = 3.0;
/// The least depth jump (m) that takes a mask pixel off the log: near the camera the depth
/// sigma is millimetres, and a log's own curvature spans centimetres across the window.
const DEPTH_JUMP_MIN_M: f64 = 0.2;
/// How far (m) past the model's extent along its axis the mask growth may go in its first
/// `mask_grow_past_end_px` steps.
const GROW_PAST_END_MAX_M: f64 = 0.5;
/// Grip estimates a track keeps for their scatter.
const GRIP_HISTORY: usize = 10;
/// Grips (a frame's own included) from which their scatter is measured.
const SCATTER_MIN_GRIPS: usize = 3;

/// Appends `value`, dropping the oldest when `values` already holds `cap`.
fn push_bounded<T>(values: &mut std::collections::VecDeque<T>, value: T, cap: usize) {
    if values.len() >= cap {
        values.pop_front();
    }
    values.push_back(value);
}

impl TrackModel {
    /// Whether the map holds enough frames (`min_frames_fused`) for its model to gate the
    /// next points; with enough grips too, its estimates may be proposed (`may_propose`).
    fn seasoned(&self, config: &FusedConfig) -> bool {
        self.frames >= config.min_frames_fused
    }

    /// Whether the track's estimates may be proposed: seasoned, and with [`SCATTER_MIN_GRIPS`]
    /// grips (its latest included) so that their scatter is part of the sigmas. A track's first
    /// two grips were off by more than their sigmas said. Over the grips of the 21 calibration
    /// worlds (docs/evaluation.md, "Calibration") that passed the other tests, within one
    /// radial / axial / vertical sigma were 22 / 44 / 50 % of the 18 first grips, 44 / 55 / 52 %
    /// of the 73 second, and 68 / 67 / 69 % of the 72 third.
    fn may_propose(&self, config: &FusedConfig) -> bool {
        self.seasoned(config) && self.recent_grips_in_world.len() >= SCATTER_MIN_GRIPS
    }

    /// The priors for the next fit, and the probability that the taper's sign is wrong.
    /// - Radius: from the silhouettes seen, a high quantile (an occluded silhouette is narrower,
    ///   never wider, than the log).
    /// - Taper along `axis`: its sign from the silhouettes' two halves, its size from
    ///   `nominal_taper` when given (else as measured). Before the silhouettes give a sign, the
    ///   nominal size with the last fit's sign, in doubt: the fit's own taper is steepened by
    ///   the end faces and the lower edges cut at the ground.
    ///
    /// `taper_systematic`: the part of a silhouette taper's error that more frames do not
    /// average out ([`silhouette_taper_systematic`]).
    fn shape_priors(
        &self,
        axis: &Vector3<f64>,
        nominal_taper: Option<[f64; 2]>,
        taper_systematic: f64,
    ) -> (ShapePriors, f64) {
        let mut priors = ShapePriors::default();
        let mut p_wrong = 0.5;
        if !self.silhouette_radii_m.is_empty() {
            let mut r: Vec<f64> = self.silhouette_radii_m.iter().copied().collect();
            r.sort_by(f64::total_cmp);
            let at = ((r.len() - 1) as f64 * 0.75).round() as usize;
            // One or two silhouettes: wider (either may be occluded). The fit checks ground
            // contact against this radius; a contact taken without it is not trusted.
            let sigma_m = if r.len() >= 3 {
                SILHOUETTE_RADIUS_SIGMA_M
            } else {
                0.025
            };
            priors.radius_m = Some((r[at], sigma_m));
            if self.silhouette_tapers.len() >= 3 {
                let mut t: Vec<f64> = self.silhouette_tapers.iter().copied().collect();
                t.sort_by(f64::total_cmp);
                let median = t[t.len() / 2];
                let n = t.len() as f64;
                let mean = t.iter().sum::<f64>() / n;
                let sd = (t.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
                // Standard error of a median: 1.25 sd / sqrt(n), and the error that more
                // frames do not average out.
                let se = (1.2533 * sd / n.sqrt()).hypot(taper_systematic);
                p_wrong = normal_cdf(-median.abs() / se);
                let along = median * canonical_sign(axis, &self.taper_reference_axis);
                priors.taper = Some(match nominal_taper {
                    Some([size, sigma]) => (along.signum() * size, sigma),
                    None => (along, 0.004),
                });
            }
        }
        if priors.taper.is_none()
            && let (Some([size, sigma]), Some(previous)) = (nominal_taper, &self.fit)
        {
            priors.taper = Some((previous.taper.signum() * size, sigma));
            p_wrong = 0.3;
        }
        (priors, p_wrong)
    }
}

/// `+1` or `-1`: the sign that turns `axis` into the track's reference direction (the axis of
/// its first silhouette taper), so tapers measured along fits of either sign add up. A fixed
/// split of directions (positive x, say) would flip for a log lying across it: a fit's axis
/// along y with an x component of either sign turned the taper's sign from frame to frame.
fn canonical_sign(axis: &Vector3<f64>, reference: &Vector3<f64>) -> f64 {
    if axis.dot(reference) >= 0.0 {
        1.0
    } else {
        -1.0
    }
}

/// The standard normal distribution function (Abramowitz-Stegun 7.1.26, error below 1.5e-7).
fn normal_cdf(x: f64) -> f64 {
    let z = x.abs() / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * z);
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let erf = 1.0 - poly * (-z * z).exp();
    if x >= 0.0 {
        0.5 * (1.0 + erf)
    } else {
        0.5 * (1.0 - erf)
    }
}

/// The camera-frame point of mask pixel `pixel` with its depth replaced by the median of the
/// depths around it (a 7 x 7 window sampled every other pixel) that lie under the same mask:
/// stereo depth noise runs along the rays, and on a curved surface a fit to raw points is
/// biased by about sigma^2 / (2 r) (4 cm on a 15 cm log at 5 m); the median also drops flying
/// pixels. `None` without depth, and for a pixel whose own depth lies more than
/// [`DEPTH_JUMP_SIGMAS`] depth sigmas (`depth_sigma_at_1m_m` times the depth squared), and at
/// least [`DEPTH_JUMP_MIN_M`], from that median.
fn smoothed_point(
    cloud: &DepthCloud<'_>,
    labels: &[u16],
    label: u16,
    pixel: u32,
    width: u32,
    depth_sigma_at_1m_m: f64,
) -> Option<Point3<f64>> {
    let (u, v) = (pixel % width, pixel / width);
    let centre = cloud.point_at(u, v)?;
    // Unused slots stay infinite, so they sort to the end.
    let mut depths = [f64::INFINITY; 16];
    let mut n = 0;
    let mut take = |neighbour: usize| {
        if labels.get(neighbour) == Some(&label)
            && let Some(z) = cloud.depth_at(neighbour as u32)
        {
            depths[n] = z;
            n += 1;
        }
    };
    let (u_us, v_us, w_us) = (u as usize, v as usize, width as usize);
    if u_us >= 3 && v_us >= 3 && u_us + 3 < w_us {
        // Inside the image's left, top and right margins (the common case).
        for row in [v_us - 3, v_us - 1, v_us + 1, v_us + 3] {
            let at = row * w_us + u_us;
            for neighbour in [at - 3, at - 1, at + 1, at + 3] {
                take(neighbour);
            }
        }
    } else {
        for dv in [-3i32, -1, 1, 3] {
            for du in [-3i32, -1, 1, 3] {
                if let (Some(uu), Some(vv)) = (u.checked_add_signed(du), v.checked_add_signed(dv))
                    && uu < width
                {
                    take((vv * width + uu) as usize);
                }
            }
        }
    }
    if n < 5 {
        return Some(centre);
    }
    sort16(&mut depths);
    let window = &depths[..n];
    let upper = window[n / 2];
    let z = if n % 2 == 1 {
        upper
    } else {
        0.5 * (window[n / 2 - 1] + upper)
    };
    // A pixel whose own depth is far from its mask neighbours' sees past the log (a mask that
    // runs onto the background beyond its edge) or something in front of it: the median would
    // put it on the log, just outside its silhouette.
    let jump_limit_m = (DEPTH_JUMP_SIGMAS * depth_sigma_at_1m_m * z * z).max(DEPTH_JUMP_MIN_M);
    if (centre.z - z).abs() > jump_limit_m {
        return None;
    }
    Some(Point3::from(centre.coords * (z / centre.z)))
}

/// Sorts 16 values that are not NaN, ascending: Batcher's odd-even merge sort, 63
/// compare-exchanges written out, so the values stay in registers, each a select the compiler
/// must not turn into a branch (written as `if`, they compiled to data-dependent branches, and
/// the unorganized pile's fused grip stage took about 1.2 ms longer: docs/evaluation.md).
fn sort16(v: &mut [f64; 16]) {
    macro_rules! network {
        ($(($a:literal, $b:literal)),* $(,)?) => {
            $(
                let (x, y) = (v[$a], v[$b]);
                let swap = y < x;
                v[$a] = std::hint::select_unpredictable(swap, y, x);
                v[$b] = std::hint::select_unpredictable(swap, x, y);
            )*
        };
    }
    network!(
        (0, 1),
        (2, 3),
        (4, 5),
        (6, 7),
        (8, 9),
        (10, 11),
        (12, 13),
        (14, 15),
        (0, 2),
        (1, 3),
        (4, 6),
        (5, 7),
        (8, 10),
        (9, 11),
        (12, 14),
        (13, 15),
        (1, 2),
        (5, 6),
        (9, 10),
        (13, 14),
        (0, 4),
        (1, 5),
        (2, 6),
        (3, 7),
        (8, 12),
        (9, 13),
        (10, 14),
        (11, 15),
        (2, 4),
        (3, 5),
        (10, 12),
        (11, 13),
        (1, 2),
        (3, 4),
        (5, 6),
        (9, 10),
        (11, 12),
        (13, 14),
        (0, 8),
        (1, 9),
        (2, 10),
        (3, 11),
        (4, 12),
        (5, 13),
        (6, 14),
        (7, 15),
        (4, 8),
        (5, 9),
        (6, 10),
        (7, 11),
        (2, 4),
        (3, 5),
        (6, 8),
        (7, 9),
        (10, 12),
        (11, 13),
        (1, 2),
        (3, 4),
        (5, 6),
        (7, 8),
        (9, 10),
        (11, 12),
        (13, 14),
    );
}

/// The silhouette radius of `points`: from their width across `axis` and the line of sight over
/// the middle of the log (2nd to 98th percentile, so stray pixels do not widen it), undoing
/// what those percentiles and the ground band take off. `along` holds each point's position
/// along the fit's axis (`fit.s_of`); `resting_on` the ground plane and band when the log rests
/// on the ground ([`rests_on_ground`]).
///
/// A cylinder's silhouette is evenly covered by pixels across its width, so the percentiles
/// keep 96 % of it. A log that rests on the ground (its lowest points at the ground band) has
/// also lost the bottom of its silhouette to the band, which drops points less than
/// `ground_band_m` up: 0.8-1.4 cm of a 16 cm radius seen from 2.5 m up at 5-8 m. Both together
/// narrowed the radius prior by about 2 cm on the sparse row (docs/evaluation.md), and a fit
/// one-sided enough to follow the prior puts the axis, and the grip, as much too near.
fn silhouette_radius_m(
    points: &[Point3<f64>],
    along: &[f64],
    fit: &ConeFit,
    camera_in_world: &Point3<f64>,
    s_window: (f64, f64),
    resting_on: Option<(&GroundPlane, f64)>,
) -> Option<f64> {
    let axis = fit.axis.into_inner();
    let mid = 0.5 * (s_window.0 + s_window.1);
    let sight = fit.axis_point(mid) - camera_in_world;
    let across = axis.cross(&sight).try_normalize(1e-9)?;
    let mut side: Vec<f64> = points
        .iter()
        .zip(along)
        .filter(|(_, s)| (s_window.0..s_window.1).contains(*s))
        .map(|(p, _)| (p - fit.point_on_axis).dot(&across))
        .collect();
    if side.len() < 50 {
        return None;
    }
    let [low, high] = super::quantiles(&mut side, [0.02, 0.98]);
    let half_width = 0.5 * (high - low);
    let r = match resting_on {
        Some((plane, band_m)) => {
            let sight_across = (sight - axis * sight.dot(&axis)).try_normalize(1e-9)?;
            radius_clipped_by_ground(half_width, &across, &sight_across, &plane.normal, band_m)
        }
        None => half_width / 0.96,
    };
    (r > 0.02 && r < 0.8).then_some(r)
}

/// Whether `points` reach down to the ground band: a log resting on the ground, whose
/// silhouette the band clips. Decided once per frame, for all of its silhouettes alike (a
/// taper from two halves decided apart would take the clip's correction for taper).
fn rests_on_ground(points: &[Point3<f64>], plane: &GroundPlane, band_m: f64) -> bool {
    let mut heights: Vec<f64> = points.iter().map(|p| plane.height_m(p)).collect();
    let [lowest, _] = super::quantiles(&mut heights, [0.02, 0.5]);
    lowest < band_m + 0.03
}

/// The radius of a cylinder resting on the ground whose silhouette, less its points under
/// `band_m` and between the 2nd and 98th percentile across, is `half_width_m` wide on each side
/// of its middle. In the plane across the axis, with `sight` the unit line of sight and
/// `across` the unit silhouette direction (both across the axis) and the axis one radius up,
/// the visible point at `t` across lies `r + t (across . up) - sqrt(r^2 - t^2) (sight . up)` up;
/// the band removes the silhouette below `t_c` on the side toward the ground, and the
/// percentiles keep 96 % of the rest.
fn radius_clipped_by_ground(
    half_width_m: f64,
    across: &Vector3<f64>,
    sight: &Vector3<f64>,
    up: &Vector3<f64>,
    band_m: f64,
) -> f64 {
    // Both bisections end within 2^-26 of their ranges (1 m, and r): under 0.02 micrometre.
    // (40 by 50 steps took a tenth of the fused method's time on the perception bench.)
    const BISECTION_STEPS: usize = 26;
    // With the ground side at negative t.
    let across_up = across.dot(up).abs();
    let sight_up = sight.dot(up);
    let kept_width = |r: f64| {
        let height = |t: f64| r + t * across_up - (r * r - t * t).max(0.0).sqrt() * sight_up;
        if height(-r) >= band_m {
            return 2.0 * r;
        }
        if height(0.0) <= band_m {
            return 0.0;
        }
        let (mut lo, mut hi) = (-r, 0.0);
        for _ in 0..BISECTION_STEPS {
            let t = 0.5 * (lo + hi);
            if height(t) > band_m {
                hi = t;
            } else {
                lo = t;
            }
        }
        r - hi
    };
    let (mut lo, mut hi) = (0.0, 1.0);
    for _ in 0..BISECTION_STEPS {
        let r = 0.5 * (lo + hi);
        if 0.48 * kept_width(r) < half_width_m {
            lo = r;
        } else {
            hi = r;
        }
    }
    0.5 * (lo + hi)
}

/// The camera-frame points of the pixels around `instance`'s mask, up to `grow_px` pixels out,
/// that no mask claims and whose points lie within `gate_m` of `fit`'s surface (past its ends
/// only in the first `past_end_px` steps, and at most [`GROW_PAST_END_MAX_M`]), grown out from
/// the mask pixel by pixel: the growth stops where the points leave the surface, and at points
/// within the ground band of `ground` (the caller drops those anyway, and near a log's foot the
/// ground lies within the gate of its surface for a strip a dozen pixels wide, which the growth
/// crept over). Raw depths: the median of [`smoothed_point`] would mix the log's depths with the
/// background's at the silhouette.
fn grow_onto_surface(
    instance: &Instance,
    labels: &[u16],
    fit: &ConeFit,
    gate_m: f64,
    input: &GripInput<'_>,
    config: &FusedConfig,
    ground: Option<&GroundPlane>,
) -> Vec<Point3<f64>> {
    let (grow_px, past_end_px) = (config.mask_grow_px, config.mask_grow_past_end_px);
    let mut grown = Vec::new();
    if grow_px == 0 {
        return grown;
    }
    let k = &input.frame.intrinsics;
    let (w, h) = (k.width, k.height);
    let world_from_camera = &input.frame.world_from_camera;
    let [u0, v0, u1, v1] = instance.bbox_px;
    let (bu0, bv0) = (u0.saturating_sub(grow_px), v0.saturating_sub(grow_px));
    let (bu1, bv1) = ((u1 + grow_px).min(w - 1), (v1 + grow_px).min(h - 1));
    if bu1 < bu0 || bv1 < bv0 {
        return grown;
    }
    let bw = (bu1 - bu0 + 1) as usize;
    let local = |u: u32, v: u32| (v - bv0) as usize * bw + (u - bu0) as usize;
    // Unlabelled pixels already tried; mask pixels are never tried (their label is not 0).
    let mut visited = vec![0_u64; (bw * (bv1 - bv0 + 1) as usize).div_ceil(64)];
    // The growth starts from the mask pixels next to an unlabelled one. Neighbours by pixel
    // index: at the image's left and right edges the index wraps to the other edge, which can
    // only add a start that grows nothing (the bounds are checked below).
    let unlabelled = |at: Option<u32>| at.is_some_and(|at| labels.get(at as usize) == Some(&0));
    let mut frontier: Vec<(u32, u32)> = instance
        .pixels
        .iter()
        .filter(|&&p| {
            unlabelled(p.checked_sub(1))
                || unlabelled(p.checked_add(1))
                || unlabelled(p.checked_sub(w))
                || unlabelled(p.checked_add(w))
        })
        .map(|&p| (p % w, p / w))
        .filter(|&(u, v)| (bu0..=bu1).contains(&u) && (bv0..=bv1).contains(&v))
        .collect();
    let [s0, s1] = fit.s_range_m;
    let mut next = Vec::new();
    for step in 0..grow_px {
        let past_end_m = if step < past_end_px {
            GROW_PAST_END_MAX_M
        } else {
            0.0
        };
        next.clear();
        for &(u, v) in &frontier {
            let neighbours = [
                (u.wrapping_sub(1), v),
                (u + 1, v),
                (u, v.wrapping_sub(1)),
                (u, v + 1),
            ];
            for (nu, nv) in neighbours {
                if !(bu0..=bu1).contains(&nu) || !(bv0..=bv1).contains(&nv) {
                    continue;
                }
                if labels.get((nv * w + nu) as usize) != Some(&0) {
                    continue;
                }
                let at = local(nu, nv);
                let (word, bit) = (at / 64, 1_u64 << (at % 64));
                if visited[word] & bit != 0 {
                    continue;
                }
                visited[word] |= bit;
                let Some(p) = input.cloud.point_at(nu, nv) else {
                    continue;
                };
                let in_world = world_from_camera * p;
                if ground.is_some_and(|g| g.height_m(&in_world) < config.ground_band_m) {
                    continue;
                }
                let s = fit.s_of(&in_world);
                if fit.residual_m(&in_world).abs() < gate_m
                    && s > s0 - past_end_m
                    && s < s1 + past_end_m
                {
                    grown.push(p);
                    next.push((nu, nv));
                }
            }
        }
        std::mem::swap(&mut frontier, &mut next);
        if frontier.is_empty() {
            break;
        }
    }
    grown
}

impl TrackModel {
    fn reset(&mut self) {
        self.voxels.clear();
        self.seen_ends.clear();
        self.fit = None;
        self.frames = 0;
        self.silhouette_radii_m.clear();
        self.silhouette_tapers.clear();
        self.recent_grips_in_world.clear();
    }

    fn add(&mut self, points: &[Point3<f64>], frame: u64, config: &FusedConfig) {
        let inv = 1.0 / config.voxel_m;
        let cap = config.voxel_count_cap.max(1);
        let frame32 = frame as u32;
        for p in points {
            let key = voxel_key(p, inv);
            let voxel = self.voxels.entry(key).or_default();
            if voxel.count >= cap {
                voxel.sum *= f64::from(cap - 1) / f64::from(voxel.count);
                voxel.count = cap - 1;
            }
            voxel.sum += p.coords;
            voxel.count += 1;
            voxel.last_frame = frame32;
        }
        self.last_frame = frame;
        self.frames += 1;
        let age = |v: &Voxel| u64::from(frame32.saturating_sub(v.last_frame));
        let too_old = |v: &Voxel| age(v) > config.max_voxel_age_frames;
        if frame.is_multiple_of(30) || self.voxels.len() > config.max_voxels_per_log {
            self.voxels.retain(|_, v| !too_old(v));
        }
        if self.voxels.len() > config.max_voxels_per_log {
            // Keep the most recently seen, then the most observed (ties: by key, so the result
            // does not depend on the hash map's order).
            let mut order: Vec<(std::cmp::Reverse<u64>, u32, u64)> = self
                .voxels
                .iter()
                .map(|(k, v)| (std::cmp::Reverse(age(v)), v.count, *k))
                .collect();
            // Only which are kept matters, not their order: a selection, not a sort (a full
            // map is trimmed every frame, and sorting its 20 000 voxels took a third of the
            // fused method's time on the sparse row).
            order.select_nth_unstable_by(config.max_voxels_per_log, |a, b| b.cmp(a));
            for (_, _, key) in &order[config.max_voxels_per_log..] {
                self.voxels.remove(key);
            }
        }
    }

    /// The extent of the voxels on `fit`'s surface along its axis (0.5 and 99.5 percentiles of
    /// those observed twice or more).
    fn extent_along(&self, fit: &ConeFit) -> Option<[f64; 2]> {
        let limit = 3.0 * fit.residual_sigma_m.max(0.01);
        // At most about 6000 voxels (evenly spread) bound the cost.
        let step = self.voxels.len().div_ceil(6000).max(1);
        let mut s: Vec<f64> = self
            .voxels
            .values()
            .step_by(step)
            .filter(|v| v.count >= 2)
            .map(|v| Point3::from(v.sum / f64::from(v.count)))
            .filter(|p| fit.residual_m(p).abs() < limit)
            .map(|p| fit.s_of(&p))
            .collect();
        if s.len() < 20 {
            return None;
        }
        Some(super::quantiles(&mut s, [0.005, 0.995]))
    }

    /// The voxel means as fit points, at most `max` (evenly spread).
    fn fit_points(&self, max: usize) -> Vec<FitPoint> {
        let step = self.voxels.len().div_ceil(max.max(1)).max(1);
        // The hasher has no random state, so the map's order (and this subsample) is the same
        // on every run with the same input.
        self.voxels
            .iter()
            .step_by(step)
            .map(|(_, v)| FitPoint {
                point: Point3::from(v.sum / f64::from(v.count)),
                weight: f64::from(v.count),
            })
            .collect()
    }
}

/// The label of pixels under instance `index` (see [`FusedEstimator::label_pixels`]).
fn label_of(index: usize) -> u16 {
    u16::try_from(index + 1).unwrap_or(u16::MAX)
}

fn voxel_key(p: &Point3<f64>, inv_voxel: f64) -> u64 {
    let q = |v: f64| ((v * inv_voxel).floor() as i64 & 0x1F_FFFF) as u64;
    q(p.x) << 42 | q(p.y) << 21 | q(p.z)
}

/// The `fused` estimator (see the module docs).
#[derive(Debug, Default)]
pub struct FusedEstimator {
    config: FusedConfig,
    tracks: HashMap<TrackId, TrackModel>,
    /// The last modelled estimate of each track seen in the last frames, with the frame and
    /// whether it was seasoned (bundle partners and obstacles; ordered, so runs repeat).
    recent: BTreeMap<TrackId, (u64, GripEstimate, bool)>,
    /// Per pixel, 1 + the index of the instance whose mask covers it (0: none; overlaps: the
    /// best-scored; see [`Self::label_pixels`]).
    labels: Vec<u16>,
}

impl FusedEstimator {
    pub fn new(config: FusedConfig) -> Self {
        Self {
            config,
            ..Self::default()
        }
    }

    pub fn config(&self) -> &FusedConfig {
        &self.config
    }

    /// Logs the estimator keeps evidence for.
    pub fn tracked_logs(&self) -> usize {
        self.tracks.len()
    }

    /// Voxels of the fused map of `track`.
    pub fn fused_voxels(&self, track: TrackId) -> usize {
        self.tracks.get(&track).map_or(0, |t| t.voxels.len())
    }

    /// Fills `self.labels` (per pixel: [`label_of`] the instance it belongs to, 0 for none),
    /// best-scored instance first, and returns per instance whether it is a duplicate: more
    /// than `max_mask_overlap` of its pixels already claimed by better-scored instances. A
    /// duplicate claims no pixels; a pixel two kept masks claim is the better one's. (Leaving
    /// such pixels to neither starved a thin log between two dilated neighbours: on the dense
    /// pile's hook run 4 logs were lifted instead of 6, docs/evaluation.md.)
    fn label_pixels(&mut self, instances: &[Instance], pixel_count: usize) -> Vec<bool> {
        self.labels.clear();
        self.labels.resize(pixel_count, 0);
        let mut order: Vec<usize> = (0..instances.len()).collect();
        order.sort_by(|&a, &b| instances[b].score.total_cmp(&instances[a].score));
        let mut duplicates = vec![false; instances.len()];
        for index in order {
            let instance = &instances[index];
            let claimed = instance
                .pixels
                .iter()
                .filter(|&&p| self.labels.get(p as usize).is_some_and(|&c| c != 0))
                .count();
            if claimed as f64 > self.config.max_mask_overlap * instance.pixels.len() as f64 {
                duplicates[index] = true;
                continue;
            }
            let label = label_of(index);
            for &p in &instance.pixels {
                if let Some(c) = self.labels.get_mut(p as usize)
                    && *c == 0
                {
                    *c = label;
                }
            }
        }
        duplicates
    }
}

/// Ground samples: world points of pixels no mask covers, on a grid.
struct GroundSamples {
    /// Pixel of each sample, in row order (v, then u, ascending).
    uv: Vec<(u32, u32)>,
    points: Vec<Point3<f64>>,
}

impl GroundSamples {
    fn within(&self, bbox: [u32; 4], margin: u32) -> Vec<Point3<f64>> {
        let (u0, v0) = (
            bbox[0].saturating_sub(margin),
            bbox[1].saturating_sub(margin),
        );
        let (u1, v1) = (
            bbox[2].saturating_add(margin),
            bbox[3].saturating_add(margin),
        );
        // The samples are in row order: only the rows v0..=v1 need a look.
        let first = self.uv.partition_point(|&(_, v)| v < v0);
        let end = self.uv.partition_point(|&(_, v)| v <= v1).max(first);
        self.uv[first..end]
            .iter()
            .zip(&self.points[first..end])
            .filter(|((u, _), _)| (u0..=u1).contains(u))
            .map(|(_, p)| *p)
            .collect()
    }
}

impl GripEstimator for FusedEstimator {
    fn name(&self) -> &'static str {
        "fused"
    }

    /// A candidate whose grasp probability and sigmas pass the thresholds and whose track has
    /// fused `min_frames_fused` frames or more and given [`SCATTER_MIN_GRIPS`] grips, as
    /// [`Self::estimate`] requires of its own proposal: so an operator's choice cannot propose
    /// a log that the method holds back as too new, and `eval` calibrates the sigmas of what
    /// can be proposed.
    fn proposable(&self, e: &GripEstimate) -> bool {
        e.candidate
            && certain(e, &self.config)
            && e.track_id
                .and_then(|t| self.tracks.get(&t))
                .is_some_and(|m| m.may_propose(&self.config))
    }

    fn forget(&mut self, tracks: &[TrackId]) {
        for t in tracks {
            self.tracks.remove(t);
            self.recent.remove(t);
        }
    }

    #[allow(clippy::too_many_lines)]
    fn estimate(&mut self, input: &GripInput<'_>) -> GripOutput {
        let mut out = GripOutput::default();
        let config = self.config;
        let frame = input.frame;
        let pose = &frame.world_from_camera;
        let k = frame.intrinsics;
        let (w, h) = (k.width, k.height);
        let frame_index = frame.index;

        // 1. Ground samples outside every mask.
        let duplicates = self.label_pixels(input.instances, k.pixel_count());
        let stride = config.ground_stride_px.max(1);
        let mut samples = GroundSamples {
            uv: Vec::new(),
            points: Vec::new(),
        };
        for v in (stride / 2..h).step_by(stride as usize) {
            for u in (stride / 2..w).step_by(stride as usize) {
                if self.labels[(v * w + u) as usize] != 0 {
                    continue;
                }
                if let Some(p) = input.cloud.point_at(u, v) {
                    samples.uv.push((u, v));
                    samples.points.push(pose * p);
                }
            }
        }
        let seed = frame_index.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let global = fit_plane(&samples.points, &config.ground, seed);
        let camera_in_world = Point3::from(pose.translation.vector);

        // 2.-5. Per instance, on up to `threads` threads: each instance works on its own
        // track's model (taken out of the map meanwhile), so the result does not depend on the
        // threads.
        let labels = std::mem::take(&mut self.labels);
        let context = FrameContext {
            input,
            labels: &labels,
            duplicates: &duplicates,
            samples: &samples,
            global,
            camera_in_world,
            seed,
            config,
        };
        let outcomes = self.estimate_instances(&context);
        self.labels = labels;
        let (mut tried, mut without_depth) = (0_usize, 0_usize);
        // Estimates of logs with too little evidence yet: too few frames or grips (never
        // proposed).
        let mut unseasoned: Vec<usize> = Vec::new();
        for outcome in outcomes {
            out.skips.merge(&outcome.skips);
            tried += usize::from(outcome.tried);
            without_depth += usize::from(outcome.without_depth);
            if let Some(estimate) = outcome.estimate {
                out.estimates.push(estimate);
                if !outcome.may_propose {
                    unseasoned.push(out.estimates.len() - 1);
                }
            }
        }
        if tried > 0 && without_depth == tried {
            out.skips.add(SkipReason::NoValidDepth);
        }
        self.tracks
            .retain(|_, t| frame_index.saturating_sub(t.last_frame) <= config.forget_track_frames);

        // 6. Proposal among the certain enough.
        let proposable: Vec<GripEstimate> = out
            .estimates
            .iter()
            .enumerate()
            .map(|(i, e)| {
                let certain = !unseasoned.contains(&i) && certain(e, &config);
                if e.candidate && !certain && config.selection.in_range(e.range_m) {
                    out.skips.add(SkipReason::Uncertain);
                }
                GripEstimate {
                    candidate: e.candidate && certain,
                    ..e.clone()
                }
            })
            .collect();
        out.proposed = super::select_proposal(&proposable, &config.selection, &mut out.skips);

        // 7. Bundles around the proposal: its neighbours in the same layer, from this frame or
        // remembered from the last frames (a static log's model stays valid, and a pile's
        // neighbours are seldom detected in the same frame). A neighbour needs a seasoned
        // model, not a certain one: its sigmas enter the bundle's probability.
        if let Some(bundles) = &config.bundles {
            for (i, e) in out.estimates.iter().enumerate() {
                if let Some(track) = e.track_id
                    && e.log_model.is_some()
                {
                    let seasoned = !unseasoned.contains(&i) && e.sigma_m.is_some();
                    self.recent
                        .insert(track, (frame_index, e.clone(), seasoned));
                }
            }
            // Forget what is too old, and what this frame sees through: a log lifted (or a
            // misfit) since.
            self.recent.retain(|_, (seen, e, _)| {
                frame_index.saturating_sub(*seen) <= bundles.memory_frames
                    && (*seen == frame_index || !e.log_model.is_some_and(|m| vanished(&m, input)))
            });
            let proposed_track = out.proposal().and_then(|e| e.track_id);
            if let Some(proposed_track) = proposed_track {
                let here: Vec<TrackId> = out.estimates.iter().filter_map(|e| e.track_id).collect();
                let mut pool: Vec<GripEstimate> = out
                    .estimates
                    .iter()
                    .enumerate()
                    .map(|(i, e)| GripEstimate {
                        candidate: e.candidate && !unseasoned.contains(&i) && e.sigma_m.is_some(),
                        ..e.clone()
                    })
                    .collect();
                pool.extend(
                    self.recent
                        .iter()
                        .filter(|(t, (_, _, seasoned))| *seasoned && !here.contains(t))
                        .map(|(_, (_, e, _))| GripEstimate {
                            candidate: true,
                            ..e.clone()
                        }),
                );
                let obstacles: Vec<(TrackId, Frustum)> = self
                    .recent
                    .iter()
                    .filter_map(|(t, (_, e, _))| Some((*t, e.log_model?.frustum())))
                    .collect();
                let camera = Point3::from(pose.translation.vector);
                out.bundles = bundle::find_bundles(
                    &pool,
                    &|e| e.candidate,
                    &obstacles,
                    &camera,
                    &config.grapple,
                    bundles,
                );
                out.proposed_bundle = bundle::bundle_for(
                    &out.bundles,
                    proposed_track,
                    &|range_m| config.selection.in_range(range_m),
                    bundles,
                );
            }
        }
        out
    }
}

/// What [`estimate_instance`] needs of the frame (shared, read-only, by every thread).
struct FrameContext<'a, 'i> {
    input: &'a GripInput<'i>,
    /// Per instance: whether it duplicates better-scored ones (see
    /// [`FusedConfig::max_mask_overlap`]).
    duplicates: &'a [bool],
    /// Per pixel, 1 + the index of the best-scored kept instance whose mask covers it.
    labels: &'a [u16],
    samples: &'a GroundSamples,
    global: Option<GroundPlane>,
    camera_in_world: Point3<f64>,
    /// The frame's seed of the ground fits.
    seed: u64,
    config: FusedConfig,
}

/// What one instance gave: skips, and an estimate when it got that far.
#[derive(Default)]
struct InstanceOutcome {
    skips: SkipCounts,
    /// Tracked, so tried.
    tried: bool,
    /// Tried, and no point under its mask had depth.
    without_depth: bool,
    estimate: Option<GripEstimate>,
    /// The estimate's model has enough frames and grips to be proposed
    /// ([`TrackModel::may_propose`]).
    may_propose: bool,
}

/// A track's instances of the frame (indices, in order) and its model, worked on by one thread.
struct TrackJob {
    track: Option<TrackId>,
    indices: Vec<usize>,
    model: Option<TrackModel>,
}

impl FusedEstimator {
    /// Runs [`estimate_instance`] for every instance of the frame (the result in instance
    /// order) on up to [`FusedConfig::threads`] threads. The work is split by track: a job is
    /// a track's instances, in order, with its model, taken out of the map meanwhile and put
    /// back after (two instances of one track, which a tracker never gives, share the model in
    /// turn, as on one thread). So the result is the same on any number of threads.
    fn estimate_instances(&mut self, ctx: &FrameContext<'_, '_>) -> Vec<InstanceOutcome> {
        let input = ctx.input;
        let mut jobs: Vec<TrackJob> = Vec::new();
        let mut job_of_track: HashMap<TrackId, usize> = HashMap::new();
        for index in 0..input.instances.len() {
            let track = input.track_of(index).map(|t| t.track_id);
            if let Some(&job) = track.and_then(|t| job_of_track.get(&t)) {
                jobs[job].indices.push(index);
                continue;
            }
            if let Some(t) = track {
                job_of_track.insert(t, jobs.len());
            }
            jobs.push(TrackJob {
                track,
                indices: vec![index],
                model: track.and_then(|t| self.tracks.remove(&t)),
            });
        }
        let threads = self.threads().min(jobs.len());
        let queue = std::sync::Mutex::new(jobs.into_iter());
        let work = || {
            let mut points = Vec::new();
            let mut outcomes = Vec::new();
            let mut models = Vec::new();
            // A poisoned lock means another worker panicked; the scope raises that panic.
            while let Some(mut job) = queue.lock().ok().and_then(|mut q| q.next()) {
                for &index in &job.indices {
                    let outcome = estimate_instance(ctx, index, &mut job.model, &mut points);
                    outcomes.push((index, outcome));
                }
                if let (Some(track), Some(model)) = (job.track, job.model) {
                    models.push((track, model));
                }
            }
            (outcomes, models)
        };
        let (mut outcomes, models) = std::thread::scope(|scope| {
            let helpers: Vec<_> = (1..threads).map(|_| scope.spawn(work)).collect();
            let (mut outcomes, mut models) = work();
            for helper in helpers {
                match helper.join() {
                    Ok((more, more_models)) => {
                        outcomes.extend(more);
                        models.extend(more_models);
                    }
                    Err(panic) => std::panic::resume_unwind(panic),
                }
            }
            (outcomes, models)
        });
        self.tracks.extend(models);
        outcomes.sort_unstable_by_key(|(index, _)| *index);
        outcomes.into_iter().map(|(_, outcome)| outcome).collect()
    }

    /// The threads the per-instance work runs on.
    fn threads(&self) -> usize {
        // Asked once: on Linux the answer reads the cgroup's CPU quota from files.
        static CORES: OnceLock<usize> = OnceLock::new();
        match self.config.threads {
            0 => *CORES.get_or_init(|| {
                std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
            }),
            n => n,
        }
    }
}

/// Steps 2 to 5 for instance `index`: its points, the fusion into its track's model (`slot`:
/// `None` before the track has one), the whole-log model and the grip. `points` is scratch.
#[allow(clippy::too_many_lines)]
fn estimate_instance(
    ctx: &FrameContext<'_, '_>,
    index: usize,
    slot: &mut Option<TrackModel>,
    points: &mut Vec<Point3<f64>>,
) -> InstanceOutcome {
    let mut out = InstanceOutcome::default();
    let input = ctx.input;
    let config = ctx.config;
    let frame = input.frame;
    let pose = &frame.world_from_camera;
    let k = frame.intrinsics;
    let w = k.width;
    let frame_index = frame.index;
    let instance = &input.instances[index];
    let Some(track) = input.track_of(index) else {
        out.skips.add(SkipReason::NotTracked);
        return out;
    };
    if ctx.duplicates.get(index).copied().unwrap_or(false) {
        out.skips.add(SkipReason::DuplicateMask);
        return out;
    }
    let candidate = track.is_candidate();
    if !candidate {
        out.skips.add(SkipReason::NotTrackedInPreviousFrame);
    }
    out.tried = true;
    if instance.pixels.is_empty() {
        out.skips.add(SkipReason::EmptyMask);
        return out;
    }
    // 2. Points under the mask (evenly thinned), world frame, on / off the ground.
    let step = instance
        .pixels
        .len()
        .div_ceil(config.max_points_per_mask.max(1));
    let pixels: Vec<u32> = instance.pixels.iter().step_by(step).copied().collect();
    if pixels.iter().any(|&p| p as usize >= k.pixel_count()) {
        out.skips.add(SkipReason::MaskOutsideImage);
        return out;
    }
    let label = label_of(index);
    points.clear();
    points.extend(pixels.iter().filter_map(|&p| {
        smoothed_point(
            &input.cloud,
            ctx.labels,
            label,
            p,
            w,
            config.depth_sigma_at_1m_m,
        )
    }));
    if points.is_empty() {
        out.without_depth = true;
        out.skips.add(SkipReason::NoDepthUnderMask);
        return out;
    }
    let margin = ((instance.bbox_px[2] - instance.bbox_px[0])
        .max(instance.bbox_px[3] - instance.bbox_px[1])
        / 3)
    .max(40);
    let local = ctx.samples.within(instance.bbox_px, margin);
    let ground = fit_plane(&local, &config.ground, ctx.seed ^ index as u64).or(ctx.global);
    if let Some(model) = slot.as_ref()
        && !track.new_track
        && model.seasoned(&config)
        && let Some(fit) = &model.fit
    {
        let gate = config.surface_gate_m.max(3.0 * fit.residual_sigma_m);
        let grown = grow_onto_surface(
            instance,
            ctx.labels,
            fit,
            gate,
            input,
            &config,
            ground.as_ref(),
        );
        points.extend(grown.into_iter().step_by(step));
    }
    let world: Vec<Point3<f64>> = points.iter().map(|p| pose * p).collect();
    let kept: Vec<Point3<f64>> = match &ground {
        Some(plane) => {
            let raised = world
                .iter()
                .filter(|p| plane.height_m(p) > config.raised_m)
                .count();
            if (raised as f64) < config.min_raised_fraction * world.len() as f64 {
                out.skips.add(SkipReason::GroundLike);
                return out;
            }
            world
                .into_iter()
                .filter(|p| {
                    let z = plane.height_m(p);
                    z > config.ground_band_m && z < config.max_height_m
                })
                .collect()
        }
        None => world,
    };
    if kept.len() < config.cone.min_points {
        out.skips.add(SkipReason::TooFewPoints);
        return out;
    }

    // 3. Fusion.
    let model = slot.get_or_insert_with(TrackModel::default);
    if track.new_track {
        model.reset();
    }
    // A log this frame sees through is gone (lifted, or a misfit): start again, even
    // when the new points happen to lie on the old model's surface (the log that
    // rested on a lifted one touches its old bottom).
    if let Some(fit) = &model.fit {
        let [s0, s1] = fit.s_range_m;
        let old = LogModel {
            small_end: fit.axis_point(s0),
            large_end: fit.axis_point(s1),
            small_radius_m: fit.radius_at_m(s0),
            large_radius_m: fit.radius_at_m(s1),
            ends_seen: [false, false],
        };
        if vanished(&old, input) {
            model.reset();
        }
    }
    if let Some(fit) = &model.fit {
        let mut residuals: Vec<f64> = kept
            .iter()
            .step_by(kept.len().div_ceil(400).max(1))
            .map(|p| fit.residual_m(p).abs())
            .collect();
        let mid = residuals.len() / 2;
        let (_, median, _) = residuals.select_nth_unstable_by(mid, f64::total_cmp);
        if *median > config.track_switch_m {
            model.reset();
        }
    }
    // Points off a seasoned model's surface are another log's: they stay out of the map, and
    // out of the silhouette (which decides the radius: `SILHOUETTE_RADIUS_SIGMA_M`).
    let on_surface = match &model.fit {
        Some(fit) if model.seasoned(&config) => {
            let gate = config.surface_gate_m.max(3.0 * fit.residual_sigma_m);
            points.clear();
            points.extend(kept.iter().filter(|p| fit.residual_m(p).abs() < gate));
            model.add(points, frame_index, &config);
            true
        }
        _ => {
            model.add(&kept, frame_index, &config);
            false
        }
    };
    if let Some(fit) = &model.fit {
        let [s0, s1] = fit.s_range_m;
        let mid = 0.5 * (s0 + s1);
        let shown: &[Point3<f64>] = if on_surface { points } else { &kept };
        let along: Vec<f64> = shown.iter().map(|p| fit.s_of(p)).collect();
        let band = ground
            .as_ref()
            .filter(|g| rests_on_ground(&kept, g, config.ground_band_m))
            .map(|g| (g, config.ground_band_m));
        let silhouette =
            |window| silhouette_radius_m(shown, &along, fit, &ctx.camera_in_world, window, band);
        if let Some(r) = silhouette((mid - 1.0, mid + 1.0)) {
            push_bounded(&mut model.silhouette_radii_m, r, SILHOUETTES);
        }
        // The taper from the two halves (each 1.25 m, their centres 1.75 m apart).
        let lower = silhouette((mid - 1.5, mid - 0.25));
        let upper = silhouette((mid + 0.25, mid + 1.5));
        if let (Some(a), Some(b)) = (lower, upper)
            && s1 - s0 > 3.0
        {
            if model.silhouette_tapers.is_empty() {
                model.taper_reference_axis = fit.axis.into_inner();
            }
            let taper = (b - a) / 1.75 * canonical_sign(&fit.axis, &model.taper_reference_axis);
            push_bounded(&mut model.silhouette_tapers, taper, SILHOUETTES);
        }
    }
    if !candidate {
        return out;
    }

    // 4. Whole-log model.
    let fit_points = model.fit_points(1000);
    let centroid = fit_points
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.point.coords)
        / fit_points.len().max(1) as f64;
    let towards = centroid - ctx.camera_in_world.coords;
    let start_axis = model.fit.map_or(Vector3::x(), |f| f.axis.into_inner());
    let (priors, taper_p_wrong) = model.shape_priors(
        &start_axis,
        config.nominal_taper,
        silhouette_taper_systematic(config.mask_grow_px),
    );
    let fit = match fit_cone_with(
        &fit_points,
        model.fit.as_ref(),
        &towards,
        ground.as_ref(),
        priors,
        &config.cone,
    ) {
        Ok(fit) => fit,
        Err(err) => {
            model.fit = None;
            out.skips.add(match err {
                ConeFitError::TooFewPoints { .. } => SkipReason::TooFewPoints,
                ConeFitError::Degenerate | ConeFitError::Diverged => SkipReason::DegenerateShape,
            });
            return out;
        }
    };
    // The extent along the axis from every voxel observed at least twice (the fit saw
    // a subsample; single hits are mostly noise).
    let mut fit = fit;
    if let Some(range) = model.extent_along(&fit) {
        fit.s_range_m = range;
    }
    model.fit = Some(fit);
    // A standing or steep "log", or a strongly conical one, is a misfit (logs lie on the
    // ground or on logs, and taper by a centimetre per metre or less).
    let up = ground.map_or(WORLD_UP, |g| g.normal);
    if fit.axis.dot(&up).abs() > config.max_axis_tilt_rad.sin()
        || fit.taper.abs() > config.max_taper
    {
        out.skips.add(SkipReason::DegenerateShape);
        return out;
    }
    observe_ends(model, &fit, &kept, input, pose);
    // Logs are bucked to the assortment's length: a model well past it is two logs (or a log
    // and what lies beyond it) in one mask, and its grip would be between them.
    if let Some(length) = config.nominal_length_m
        && fit.s_range_m[1] - fit.s_range_m[0] > length + config.max_length_excess_m
    {
        out.skips.add(SkipReason::TooLong);
        return out;
    }
    // The priors' taper is along `start_axis`; the fit may have turned the axis round.
    let prior_taper = priors
        .taper
        .map(|(taper, _)| taper * start_axis.dot(&fit.axis).signum());
    let (cog_taper, taper_p_wrong) =
        centre_of_gravity_taper(prior_taper, taper_p_wrong, fit.taper, fit.taper_sigma());
    let seen_ends: Vec<Point3<f64>> = model
        .seen_ends
        .iter()
        .filter(|e| e.frames >= END_SIGHTINGS)
        .map(|e| e.axis_point)
        .collect();
    let Some(whole) = whole_log(&fit, &seen_ends, &config, cog_taper) else {
        out.skips.add(SkipReason::DegenerateShape);
        return out;
    };

    // 5. Grip point and its uncertainty. A ground contact counts for the sigmas only when
    // the fit's top was checked against a silhouette radius: a new track's first fit can be
    // held to the ground with twice a top-layer log's radius.
    let contact_checked = fit.ground_contact && priors.radius_m.is_some();
    let Some(grip) = grip_of(
        &whole,
        &fit,
        ground.as_ref().filter(|_| contact_checked),
        taper_p_wrong,
        model.recent_grips_in_world.make_contiguous(),
        &ctx.camera_in_world,
        &config,
    ) else {
        out.skips.add(SkipReason::DegenerateShape);
        return out;
    };
    push_bounded(&mut model.recent_grips_in_world, grip.point, GRIP_HISTORY);
    let may_propose = model.may_propose(&config);
    let camera_from_world = pose.inverse();
    let grip_in_camera = camera_from_world * grip.point;
    let mut axis_in_camera = camera_from_world.rotation * fit.axis.into_inner();
    if axis_in_camera.x < 0.0 || (axis_in_camera.x == 0.0 && axis_in_camera.z < 0.0) {
        axis_in_camera = -axis_in_camera;
    }
    let axis_in_camera = Unit::new_normalize(axis_in_camera);
    let mean_radius = 0.5 * (whole.small_radius_m + whole.large_radius_m);
    out.estimate = Some(GripEstimate {
        instance: index,
        track_id: Some(track.track_id),
        candidate,
        score: instance.score,
        grip_point_in_camera: grip_in_camera,
        grip_point_in_world: grip.point,
        axis_point_in_world: Some(grip.axis_point),
        axis_in_camera,
        axis_in_world: pose.rotation * axis_in_camera,
        range_m: grip_in_camera.coords.norm(),
        point_count: fit_points.len(),
        centroid_in_camera: camera_from_world * Point3::from(centroid),
        centroid_in_world: Point3::from(centroid),
        extent_m: [
            (whole.large_end - whole.small_end).norm(),
            2.0 * mean_radius,
            2.0 * mean_radius,
        ],
        log_model: Some(whole),
        sigma_m: Some(grip.sigma_m),
        axial_gate_m: Some(grip.axial_gate_m),
        grasp_probability: Some(grip.probability),
    });
    out.may_propose = may_propose;
    out
}

/// Whether this frame sees through where `model` should be: at most of the samples along the
/// log (inside it, above the axis) that the image shows, the measured depth lies well beyond
/// the model's.
fn vanished(model: &LogModel, input: &GripInput<'_>) -> bool {
    /// Farther than the model by this much (m): 2.5 sigma of stereo noise at 5 m.
    const THROUGH_M: f64 = 0.2;
    const SAMPLES: usize = 9;
    let camera_from_world = input.frame.world_from_camera.inverse();
    let k = &input.frame.intrinsics;
    let (mut seen, mut through) = (0_usize, 0_usize);
    for i in 0..SAMPLES {
        let t = (i as f64 + 0.5) / SAMPLES as f64;
        let radius_m = model.small_radius_m + (model.large_radius_m - model.small_radius_m) * t;
        // Inside the log, half a radius above the axis: the ray to it meets the log's surface
        // first (nearer) from anywhere above, even with the radius misjudged.
        let top =
            model.small_end + (model.large_end - model.small_end) * t + WORLD_UP * (radius_m / 2.0);
        let p = camera_from_world * top;
        let Some((u, v)) = k.project(&p) else {
            continue;
        };
        if !(u >= 0.0 && v >= 0.0 && u < f64::from(k.width) && v < f64::from(k.height)) {
            continue;
        }
        let pixel = v as u32 * k.width + u as u32;
        let Some(depth_m) = input.cloud.depth_at(pixel) else {
            continue;
        };
        seen += 1;
        through += usize::from(depth_m > p.z + THROUGH_M);
    }
    seen >= 3 && 2 * through > seen
}

/// Whether `e`'s grasp probability and sigmas pass `config`'s thresholds (along the axis also
/// its `axial_gate_m`, when known).
fn certain(e: &GripEstimate, config: &FusedConfig) -> bool {
    e.grasp_probability
        .is_some_and(|p| p >= config.min_grasp_probability)
        && e.sigma_m.is_some_and(|[radial, axial, vertical]| {
            let axial = e.axial_gate_m.map_or(axial, |gate| gate.max(axial));
            [radial, axial, vertical]
                .iter()
                .zip(config.max_sigma_m)
                .all(|(s, max)| *s <= max)
        })
}

/// Records the ends of `fit` that this frame shows: inside the image, reached by this frame's
/// points, with background (farther than the log) beyond. Nine probes look beyond each end,
/// over the middle of the face the camera sees; most of them must show background and none
/// something nearer than the log (which may hide the end). An end counts as seen once
/// [`END_SIGHTINGS`] frames showed it.
fn observe_ends(
    model: &mut TrackModel,
    fit: &ConeFit,
    frame_points: &[Point3<f64>],
    input: &GripInput<'_>,
    world_from_camera: &Isometry3<f64>,
) {
    let k = &input.frame.intrinsics;
    let camera_from_world = world_from_camera.inverse();
    let camera_in_world = Point3::from(world_from_camera.translation.vector);
    let axis = fit.axis.into_inner();
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in frame_points {
        let s = fit.s_of(p);
        lo = lo.min(s);
        hi = hi.max(s);
    }
    let margin_px = 10.0;
    let inside = |(u, v): (f64, f64)| {
        u >= margin_px
            && v >= margin_px
            && u < f64::from(k.width) - margin_px
            && v < f64::from(k.height) - margin_px
    };
    for (end, outward, reached) in [
        (fit.s_range_m[0], -1.0, lo <= fit.s_range_m[0] + 0.1),
        (fit.s_range_m[1], 1.0, hi >= fit.s_range_m[1] - 0.1),
    ] {
        if !reached {
            continue;
        }
        let centre = fit.axis_point(end);
        let to_camera = camera_in_world - centre;
        let Some(facing) = (to_camera - axis * to_camera.dot(&axis)).try_normalize(1e-9) else {
            continue;
        };
        let across = axis.cross(&facing);
        let radius = fit.radius_at_m(end);
        let mut background = 0;
        let mut hidden = false;
        'probes: for along in END_PROBES_M {
            for side in END_PROBES_ACROSS {
                let probe =
                    centre + axis * (outward * along) + facing * radius + across * (side * radius);
                let probe_c = camera_from_world * probe;
                let Some(px) = k.project(&probe_c).filter(|&px| inside(px)) else {
                    // Beyond the image: the end is not in view.
                    hidden = true;
                    break 'probes;
                };
                match input
                    .cloud
                    .point_at(px.0.round() as u32, px.1.round() as u32)
                {
                    Some(p) if p.z > probe_c.z + 0.15 => background += 1,
                    // Something in front of where the log would go on may hide it.
                    Some(p) if p.z < probe_c.z - 0.1 => {
                        hidden = true;
                        break 'probes;
                    }
                    // The log going on, or no depth (sky, a stereo hole): no evidence.
                    _ => {}
                }
            }
        }
        if hidden || background < END_PROBES_BACKGROUND {
            continue;
        }
        if let Some(near) = model
            .seen_ends
            .iter_mut()
            .find(|e| (fit.s_of(&e.axis_point) - end).abs() < 0.3)
        {
            near.axis_point = centre;
            near.frames += 1;
        } else if model.seen_ends.len() < 4 {
            model.seen_ends.push(EndSighting {
                axis_point: centre,
                frames: 1,
            });
        }
    }
    // An end the model has grown past was an occlusion, not an end.
    let [s0, s1] = fit.s_range_m;
    model.seen_ends.retain(|e| {
        let s = fit.s_of(&e.axis_point);
        s > s0 - 0.15 && s < s1 + 0.15
    });
}

/// The taper (radius change per metre along the fit's axis) that places the centre of gravity,
/// and the probability that it puts the large end at the wrong end.
///
/// The taper is the prior's (its size nominal, its sign from the silhouettes; `prior_p_wrong`
/// the doubt about that sign) when the fit's taper has the same sign or is less than two of
/// its standard deviations (`fit_taper_sigma`) from zero, else the fit's (`None`: the fit's).
/// The fit itself holds a taper prior of that sign (`cone_fit`), so its sigma is at most the
/// prior's, and a fit that still comes out clearly of the other sign has been pulled back
/// toward the prior already.
///
/// A one-sided view lets a fit trade taper for the axis's tilt, and the fused fits flatten it:
/// on the dense pile's seed 7 (logs of 0.0082-0.0094 per metre), fits gave as little as 0.0025
/// against the prior's 0.007, and so put the centre of gravity up to 15 cm toward the small end
/// (a centimetre of radius difference moves it about 4.4 cm on a 4 m log). A fit's taper about
/// zero says nothing of which end is the large one, and taking its sign then swung one log's
/// centre of gravity 20 cm along its axis from frame to frame (docs/evaluation.md). A fit whose
/// taper is clearly of the other sign, or no prior at all, leaves the large end in doubt: the
/// fit's taper keeps the centre of gravity nearer the middle, and the doubt is an even chance.
fn centre_of_gravity_taper(
    prior_taper: Option<f64>,
    prior_p_wrong: f64,
    fit_taper: f64,
    fit_taper_sigma: f64,
) -> (Option<f64>, f64) {
    match prior_taper {
        Some(t) if t * fit_taper > 0.0 || fit_taper.abs() < 2.0 * fit_taper_sigma => {
            (Some(t), prior_p_wrong)
        }
        _ => (None, 0.5),
    }
}

/// The whole log from the fit and the ends seen; its end radii from the fit's radius at the
/// middle and `cog_taper` when given (see [`centre_of_gravity_taper`]), else the fit's taper.
fn whole_log(
    fit: &ConeFit,
    seen_ends: &[Point3<f64>],
    config: &FusedConfig,
    cog_taper: Option<f64>,
) -> Option<LogModel> {
    let [s_lo, s_hi] = fit.s_range_m;
    let seen = |s: f64| seen_ends.iter().any(|e| (fit.s_of(e) - s).abs() < 0.15);
    let (lo_seen, hi_seen) = (seen(s_lo), seen(s_hi));
    let observed = s_hi - s_lo;
    let (a, b, ends) = match config.nominal_length_m {
        Some(length) if observed < length - config.length_tolerance_m => match (lo_seen, hi_seen) {
            (true, false) => (s_lo, s_lo + length, [true, false]),
            (false, true) => (s_hi - length, s_hi, [false, true]),
            _ => (s_lo, s_hi, [lo_seen, hi_seen]),
        },
        // The whole nominal length was observed: both ends are where the points end.
        Some(_) => (s_lo, s_hi, [true, true]),
        None => (s_lo, s_hi, [lo_seen, hi_seen]),
    };
    let (ra, rb) = match cog_taper {
        Some(taper) => {
            let mid = 0.5 * (a + b);
            let r_mid = fit.radius_at_m(mid);
            (r_mid + taper * (a - mid), r_mid + taper * (b - mid))
        }
        None => (fit.radius_at_m(a), fit.radius_at_m(b)),
    };
    if !(ra > 0.0 && rb > 0.0 && b > a) {
        return None;
    }
    // ends_seen is [small, large].
    let (small, large, small_r, large_r, ends_seen) = if ra <= rb {
        (a, b, ra, rb, ends)
    } else {
        (b, a, rb, ra, [ends[1], ends[0]])
    };
    Some(LogModel {
        small_end: fit.axis_point(small),
        large_end: fit.axis_point(large),
        small_radius_m: small_r,
        large_radius_m: large_r,
        ends_seen,
    })
}

struct Grip {
    point: Point3<f64>,
    axis_point: Point3<f64>,
    /// Radial, axial, vertical (m): half-widths of the central 68.27 % of the errors.
    sigma_m: [f64; 3],
    /// What the proposal's limit along the axis bounds (m; `GripEstimate::axial_gate_m`).
    axial_gate_m: f64,
    probability: f64,
}

/// What the proposal's limit along the axis bounds (`GripEstimate::axial_gate_m`): the axial
/// sigma as it was reported until [`axial_two_modes`]'s half-width, for a grip whose large end
/// is the other one with probability `p`, the centre of gravity `offset_m` from the middle
/// give or take `offset_sigma_m` (the taper's size), and `other_var` the rest of the variance
/// (the fit, the seen ends).
fn axial_gate_m(p: f64, offset_m: f64, offset_sigma_m: f64, other_var: f64) -> f64 {
    let p = p.clamp(0.0, 1.0);
    (other_var
        + (1.0 - 2.0 * p).powi(2) * offset_sigma_m.powi(2)
        + 4.0 * p * (1.0 - p) * offset_m.powi(2))
    .max(0.0)
    .sqrt()
}

/// Share of a normal error within one standard deviation of its mean.
const ONE_SIGMA_SHARE: f64 = 0.682_689_492;

/// The error along the axis of a grip placed as [`grip_of`] places it, when the large end is
/// the other one with probability `p`: the centre of gravity lies `2 p offset_m` to one side
/// of the grip (the large end right), or `2 (1 - p) offset_m` to the other (wrong), each
/// spread normally by `spread_m` (the fit, the seen ends, the taper's size). Returns the
/// half-width of the central 68.27 % of that error.
///
/// Reported as one sigma, the root mean square (the taper's size counted (1 - 2p)^2 times in
/// it; the proposal's limit still bounds that, [`axial_gate_m`]) held too many errors: with the
/// oracle's masks on the 24 calibration worlds (docs/evaluation.md, "Calibration"), the
/// proposable grips whose large end was right and whose seen ends were within 10 cm of the
/// log's (86 % of them) were 4.1 cm off along the axis (root mean square) under sigmas of 6.1
/// cm, 84 % within one by log. A chance of a few per cent of an error of 25 cm adds
/// centimetres to the root mean square (3 cm in quadrature on the three scored runs and dense
/// 12, from a temporary build that printed the terms) and millimetres to the 68 % half-width.
fn axial_two_modes(p: f64, offset_m: f64, spread_m: f64) -> f64 {
    let p = p.clamp(0.0, 1.0);
    let flip_var = 4.0 * p * (1.0 - p) * offset_m * offset_m;
    if flip_var <= 0.0 || spread_m <= 0.0 {
        // One mode, or two points: the root mean square.
        return (spread_m * spread_m + flip_var).sqrt();
    }
    let (right, wrong) = (2.0 * p * offset_m, 2.0 * (1.0 - p) * offset_m);
    let within = |w: f64| {
        let mode = |centre: f64| {
            normal_cdf((w - centre) / spread_m) - normal_cdf((-w - centre) / spread_m)
        };
        (1.0 - p) * mode(right) + p * mode(wrong)
    };
    let (mut lo, mut hi) = (0.0, wrong + 6.0 * spread_m);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if within(mid) < ONE_SIGMA_SHARE {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    hi
}

/// World up made perpendicular to `axis` (unit); `None` for a vertical axis.
fn up_perpendicular(axis: &Vector3<f64>) -> Option<Vector3<f64>> {
    (WORLD_UP - axis * WORLD_UP.dot(axis)).try_normalize(1e-6)
}

/// How far from the middle a log of `length_m`, mean radius `mean_radius_m` and taper `taper`
/// (radius change per metre) has its centre of gravity (its small end's radius kept at a tenth
/// of the mean or more).
fn nominal_centre_of_gravity_offset_m(length_m: f64, mean_radius_m: f64, taper: f64) -> f64 {
    let mean = mean_radius_m;
    let half_change = 0.5 * taper.abs() * length_m;
    let small = (mean - half_change).max(0.1 * mean);
    let large = mean + half_change;
    (frustum_centroid_from_small_end_m(length_m, small, large) - 0.5 * length_m).abs()
}

/// The grip on the top surface above the centre of gravity, its uncertainty and probability.
/// `contact`: the ground `fit` rests on, when that contact was checked (else the unsupported
/// floors hold).
fn grip_of(
    whole: &LogModel,
    fit: &ConeFit,
    contact: Option<&GroundPlane>,
    taper_p_wrong: f64,
    earlier_grips_in_world: &[Point3<f64>],
    camera_in_world: &Point3<f64>,
    config: &FusedConfig,
) -> Option<Grip> {
    let along = whole.large_end - whole.small_end;
    let length = along.norm();
    let from_small =
        frustum_centroid_from_small_end_m(length, whole.small_radius_m, whole.large_radius_m);
    let s_small = fit.s_of(&whole.small_end);
    let direction = along / length;
    let sign = direction.dot(&fit.axis).signum();
    // Which end is the large one decides on which side of the middle the centre of gravity
    // lies. With probability `taper_p_wrong` the other end is: the centre of gravity is then
    // as far on the other side as a log of the nominal taper puts it (`nominal_offset`), else
    // that far on this side (the model's own offset when no nominal taper is set). The grip
    // goes to the mean of the two, (1 - 2p) times the offset from the middle, and the error
    // along the axis has two modes, 2 p and 2 (1 - p) times the offset to either side
    // ([`axial_two_modes`]): a log whose large end is an even chance is gripped at its
    // middle, as uncertain as the offset.
    // The nominal taper's size is a mean: a log that tapers one sigma more or less has its
    // centre of gravity `offset_sigma` farther from or nearer to the middle.
    let offset = (from_small - 0.5 * length).abs();
    let mean_radius = 0.5 * (whole.small_radius_m + whole.large_radius_m);
    let (nominal_offset, offset_sigma) =
        config.nominal_taper.map_or((offset, 0.0), |[size, sd]| {
            let at = |taper: f64| nominal_centre_of_gravity_offset_m(length, mean_radius, taper);
            (
                at(size),
                0.5 * (at(size + sd) - at((size - sd).max(0.0))).abs(),
            )
        });
    let p = taper_p_wrong.clamp(0.0, 1.0);
    let s_cog = s_small + sign * (0.5 * length + (1.0 - 2.0 * p) * nominal_offset);
    // The grip point as a function of the fit's parameters, for the uncertainty.
    let grip_at = |delta: &Vector6<f64>| -> Option<Point3<f64>> {
        let (c, d, r0, k) = fit.perturbed(delta);
        let up = up_perpendicular(&d)?;
        Some(c + d * s_cog + up * (r0 + k * s_cog))
    };
    let point = grip_at(&Vector6::zeros())?;
    let axis_point = fit.axis_point(s_cog);
    let mut jacobian = nalgebra::Matrix3x6::zeros();
    for j in 0..6 {
        let step = if j == 5 { 1e-4 } else { 1e-5 };
        let mut delta = Vector6::zeros();
        delta[j] = step;
        let plus = grip_at(&delta)?;
        delta[j] = -step;
        let minus = grip_at(&delta)?;
        jacobian.set_column(j, &((plus - minus) / (2.0 * step)));
    }
    let cov: Matrix3<f64> = jacobian * fit.covariance * jacobian.transpose();
    let axial = fit.axis.into_inner();
    let radial = WORLD_UP.cross(&axial).try_normalize(1e-6)?;
    let vertical = axial.cross(&radial);
    let var = |v: &Vector3<f64>| (v.transpose() * cov * v)[(0, 0)].max(0.0);
    let [radial_depth_m, end_depth_m] = depth_noise_m(config, &(point - camera_in_world));
    let seen_end = SIGMA_END_M.hypot(end_depth_m);
    let end_sigma = match whole.ends_seen {
        // Both ends seen, yet shorter or longer than a log of the assortment: one of them is
        // not where the log ends (a mask cut short where the model lost the log, an occluder
        // taken for background, or a mask run on over the next log's end or the ground beyond
        // it), and which one is not known. The centre of gravity is then half the difference
        // to one side or the other.
        [true, true] => {
            let off_m = config.nominal_length_m.map_or(0.0, |l| (l - length).abs());
            let in_doubt = if off_m > config.length_tolerance_m {
                off_m / 2.0
            } else {
                0.0
            };
            (seen_end / 2.0_f64.sqrt()).hypot(in_doubt)
        }
        [true, false] | [false, true] => seen_end.hypot(SIGMA_LENGTH_M) / 2.0,
        // Neither end: the centre of gravity is somewhere in the unseen part.
        [false, false] => {
            let missing = config
                .nominal_length_m
                .map_or(1.0, |l| (l - length).max(0.2));
            missing / 12.0_f64.sqrt()
        }
    };
    let [floor_r, floor_v] = match contact {
        Some(plane) => {
            // How far the fit still is from resting on the ground at the grip.
            let gap = plane.height_m(&axis_point) - fit.radius_at_m(s_cog);
            let [share_r, share_v] = CONTACT_GAP_SHARE;
            let [r, v] = SIGMA_FLOOR_M;
            [r.hypot(share_r * gap), v.hypot(share_v * gap)]
        }
        None => [SIGMA_FLOOR_UNSUPPORTED_M; 2],
    };
    let floor_r = floor_r.hypot(radial_depth_m);
    let scatter = scatter_m(earlier_grips_in_world, &point, [&radial, &axial, &vertical]);
    let other_var = var(&axial) + end_sigma * end_sigma;
    let spread = (other_var + offset_sigma * offset_sigma).sqrt();
    let gate = axial_gate_m(p, nominal_offset, offset_sigma, other_var);
    // At least as uncertain as the recent grips wander.
    let sigma_m = [
        (var(&radial) + floor_r * floor_r).sqrt().max(scatter[0]),
        axial_two_modes(p, nominal_offset, spread).max(scatter[1]),
        (var(&vertical) + floor_v * floor_v).sqrt().max(scatter[2]),
    ];
    // Axis direction uncertainty: the tilt parameters (a1, a2) projected on radial / vertical.
    let [e1, e2] = fit.basis;
    let tilt_cov = fit.covariance.fixed_view::<2, 2>(2, 2).into_owned();
    let tilt_var = |v: &Vector3<f64>| {
        let p = nalgebra::Vector2::new(e1.dot(v), e2.dot(v));
        (p.transpose() * tilt_cov * p)[(0, 0)].max(0.0)
    };
    let (sigma_yaw, sigma_roll) = (tilt_var(&radial).sqrt(), tilt_var(&vertical).sqrt());
    let radius = fit.radius_at_m(s_cog);
    let probability = grasp_probability(
        &config.grapple,
        radius,
        [sigma_m[0], sigma_m[2], sigma_roll, sigma_yaw],
    );
    Some(Grip {
        point,
        axis_point,
        sigma_m,
        axial_gate_m: gate.max(scatter[1]),
        probability,
    })
}

/// The standard deviation along each of `axes` of a track's recent grip points and this frame's
/// `point` (0 with fewer than 3 in all). A log at rest gives the same grip frame after frame
/// when its evidence is consistent; when the masks wander (another log's pixels one frame, the
/// road's the next) or the fit stops short of converging, the grip wanders too. The fit's
/// covariance, computed from one frame's model, cannot see that. A mask wrong in the same way
/// in every frame does not wander, so this catches only part of the error
/// (docs/evaluation.md).
fn scatter_m(earlier: &[Point3<f64>], point: &Point3<f64>, axes: [&Vector3<f64>; 3]) -> [f64; 3] {
    let n = earlier.len() + 1;
    if n < SCATTER_MIN_GRIPS {
        return [0.0; 3];
    }
    let mean = earlier.iter().fold(point.coords, |acc, p| acc + p.coords) / n as f64;
    axes.map(|axis| {
        let squares: f64 = earlier
            .iter()
            .chain(std::iter::once(point))
            .map(|p| (p.coords - mean).dot(axis).powi(2))
            .sum();
        (squares / (n - 1) as f64).sqrt()
    })
}

/// Fixed standard-normal samples (4 per row) for the grasp probability.
fn normal_samples() -> &'static [[f64; 4]] {
    static SAMPLES: OnceLock<Vec<[f64; 4]>> = OnceLock::new();
    SAMPLES.get_or_init(|| {
        let mut rng = SplitMix(0x5EED_6A5B);
        let mut unit = || ((rng.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
        (0..128)
            .map(|_| {
                let mut row = [0.0; 4];
                for pair in row.chunks_mut(2) {
                    let (a, b) = (unit(), unit());
                    let r = (-2.0 * a.ln()).sqrt();
                    let t = std::f64::consts::TAU * b;
                    pair[0] = r * t.cos();
                    pair[1] = r * t.sin();
                }
                row
            })
            .collect()
    })
}

/// Probability that the grapple placed at the estimate holds the log: the share of samples of
/// the log centre (radial, vertical) and axis (roll, yaw) errors, drawn from `sigmas`, for which
/// the centre is in the graspable range (`P_in`, METHOD.md).
pub fn grasp_probability(grapple: &Grapple, radius_m: f64, sigmas: [f64; 4]) -> f64 {
    let samples = normal_samples();
    let hits = samples
        .iter()
        .filter(|n| {
            let x = sigmas[0] * n[0];
            let y = -radius_m + sigmas[1] * n[1];
            grapple
                .conditions(x, y, sigmas[2] * n[2], sigmas[3] * n[3])
                .all()
        })
        .count();
    hits as f64 / samples.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{CameraIntrinsics, Frame, LogTruth};
    use crate::grip::estimate_frame;
    use crate::grip::synthetic::{self, Scene};
    use crate::track::TrackedInstance;

    fn intrinsics() -> CameraIntrinsics {
        CameraIntrinsics {
            width: 640,
            height: 360,
            fx: 560.0,
            fy: 560.0,
            cx: 319.5,
            cy: 179.5,
        }
    }

    fn track(instance: usize, id: u64, frame: u32) -> TrackedInstance {
        TrackedInstance {
            instance,
            track_id: TrackId(id),
            new_track: frame == 0,
            reported: true,
            matched_previous_frame: frame > 0,
            reported_previous_frame: frame > 0,
            hits: frame + 1,
            hit_streak: frame + 1,
            age_frames: frame,
        }
    }

    /// Stereo-like noise on the depth: sigma growing with z^2 (0.1 px disparity, 0.12 m baseline).
    fn add_noise(depth: &mut [f32], fx: f64, seed: u64) {
        let mut rng = SplitMix(seed);
        for z in depth.iter_mut().filter(|z| **z > 0.0) {
            let (a, b) = (
                ((rng.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64,
                (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64,
            );
            let n = (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos();
            let zf = f64::from(*z);
            *z = (zf + n * zf * zf * 0.1 / (fx * 0.12)) as f32;
        }
    }

    fn true_grip(log: &LogTruth) -> Point3<f64> {
        log.frustum().true_grip_point().expect("grip")
    }

    #[test]
    fn a_road_patch_segmented_as_a_log_is_rejected() {
        let log =
            synthetic::log_on_ground(1, (4.5, 0.3), std::f64::consts::FRAC_PI_2, 4.0, 0.26, 0.3);
        let scene = Scene {
            intrinsics: intrinsics(),
            world_from_camera: synthetic::camera_pose(Point3::new(0.0, 0.0, 2.0), 0.0, 0.35),
            logs: vec![log],
            ground: true,
        };
        let mut estimator = FusedEstimator::new(FusedConfig::default());
        for frame in 0..6_u32 {
            let mut rendered = synthetic::render(&scene, u64::from(frame));
            add_noise(&mut rendered.frame.depth_m, 560.0, u64::from(frame));
            // A "road" detection: a ground patch below the log, 80 x 40 pixels.
            let k = intrinsics();
            let road: Vec<u32> = (300..340)
                .flat_map(|v| (200..280).map(move |u| v * k.width + u))
                .collect();
            let mut instances = rendered.instances.clone();
            instances.push(Instance::from_pixels(0.9, road, k.width).expect("road"));
            let tracks = vec![Some(track(0, 1, frame)), Some(track(1, 2, frame))];
            let out = estimate_frame(&mut estimator, &rendered.frame, &instances, &tracks);
            assert_eq!(out.skips.get(SkipReason::GroundLike), 1, "frame {frame}");
            assert!(out.estimates.iter().all(|e| e.instance == 0));
            if frame > 0 {
                assert_eq!(out.estimates.len(), 1, "frame {frame}: {:?}", out.skips);
            }
        }
        // The paper's method takes the same patch for a log.
        let mut paper = crate::grip::paper::PaperEstimator::default();
        let rendered = synthetic::render(&scene, 0);
        let k = intrinsics();
        let road: Vec<u32> = (300..340)
            .flat_map(|v| (200..280).map(move |u| v * k.width + u))
            .collect();
        let instances = vec![Instance::from_pixels(0.9, road, k.width).expect("road")];
        let out = estimate_frame(
            &mut paper,
            &rendered.frame,
            &instances,
            &[Some(track(0, 2, 1))],
        );
        assert_eq!(out.estimates.len(), 1);
    }

    #[test]
    fn a_new_tracks_first_fit_is_not_trusted_to_rest_on_the_ground() {
        // A log on the ground, seen from a standing machine. A track's first fit has no
        // silhouette radius yet, so nothing to check its top against: its sigmas are those of
        // a log resting on others (the wide floor), and from the next frame on those of a log
        // resting on the ground.
        let log =
            synthetic::log_on_ground(1, (4.5, 0.0), std::f64::consts::FRAC_PI_2, 4.0, 0.24, 0.3);
        let mut estimator = FusedEstimator::new(FusedConfig::default());
        let mut radial_sigmas = Vec::new();
        for frame in 0..4_u32 {
            let (rendered, instances, tracks) = view(&[log], frame);
            let out = estimate_frame(&mut estimator, &rendered, &instances, &tracks);
            if let Some(sigma) = out.estimates.first().and_then(|e| e.sigma_m) {
                radial_sigmas.push(sigma[0]);
            }
        }
        // (A track's first frame is no candidate, as in the paper: it was not tracked in the
        // frame before. Its points start the model.)
        assert_eq!(radial_sigmas.len(), 3, "{radial_sigmas:?}");
        assert!(
            radial_sigmas[0] >= SIGMA_FLOOR_UNSUPPORTED_M,
            "{radial_sigmas:?}"
        );
        assert!(
            radial_sigmas[1..].iter().all(|s| *s < 0.04),
            "{radial_sigmas:?}"
        );
    }

    #[test]
    fn fusion_converges_while_the_machine_drives_by() {
        // A 4 m log broadside, 4.5 m away; the camera drives 6 m along it. The first frames see
        // only one end (the other is beyond the image border).
        let log =
            synthetic::log_on_ground(1, (4.5, 0.0), std::f64::consts::FRAC_PI_2, 4.0, 0.24, 0.3);
        let truth = true_grip(&log);
        let mut estimator = FusedEstimator::new(FusedConfig::default());
        // Per estimate: the error across the log (x, z: the log lies along y) and along it.
        let mut across = Vec::new();
        let mut along = Vec::new();
        let mut ends = Vec::new();
        for frame in 0..30_u32 {
            let y = -4.0 + 0.2 * f64::from(frame);
            let scene = Scene {
                intrinsics: intrinsics(),
                world_from_camera: synthetic::camera_pose(Point3::new(0.0, y, 2.0), 0.0, 0.35),
                logs: vec![log],
                ground: true,
            };
            let mut rendered = synthetic::render(&scene, u64::from(frame));
            add_noise(&mut rendered.frame.depth_m, 560.0, 100 + u64::from(frame));
            let tracks: Vec<Option<TrackedInstance>> = (0..rendered.instances.len())
                .map(|i| Some(track(i, 1, frame)))
                .collect();
            let out = estimate_frame(
                &mut estimator,
                &rendered.frame,
                &rendered.instances,
                &tracks,
            );
            if let Some(e) = out.estimates.first() {
                let d = e.grip_point_in_world - truth;
                across.push(d.x.hypot(d.z));
                along.push(d.y.abs());
                ends.push(e.log_model.expect("model").ends_seen);
            }
        }
        assert!(across.len() >= 12, "{} estimates", across.len());
        let mean = |e: &[f64]| e.iter().sum::<f64>() / e.len() as f64;
        let last_across = mean(&across[across.len() - 5..]);
        assert!(
            last_across < 0.02,
            "across the log: {last_across} m at the end: {across:?}"
        );
        // Along the log the centre of gravity is only as good as the taper: with the fit's own
        // (flattened) taper it stayed 0.13 m off, with the prior's it is under 2 cm (the docs).
        let last_along = mean(&along[along.len() - 5..]);
        assert!(last_along < 0.05, "along the log: {along:?}");
        assert_eq!(ends.last(), Some(&[true, true]));
        // Bounded memory: the map is voxels, not every point of every frame.
        assert!(estimator.fused_voxels(TrackId(1)) <= FusedConfig::default().max_voxels_per_log);
        assert!(estimator.fused_voxels(TrackId(1)) > 100);
        assert_eq!(estimator.tracked_logs(), 1);
    }

    /// A full-frame label grid: 1 under `mask`, 0 elsewhere.
    fn mask_grid(mask: &Instance, k: &CameraIntrinsics) -> Vec<u16> {
        let mut labels = vec![0_u16; k.pixel_count()];
        for &p in &mask.pixels {
            labels[p as usize] = 1;
        }
        labels
    }

    /// `instance`'s mask grown by `px` pixels in every direction (a square), within the image.
    fn dilated(instance: &Instance, px: u32, k: &CameraIntrinsics) -> Instance {
        let mut pixels = Vec::new();
        for &p in &instance.pixels {
            let (u, v) = (p % k.width, p / k.width);
            for vv in v.saturating_sub(px)..=(v + px).min(k.height - 1) {
                for uu in u.saturating_sub(px)..=(u + px).min(k.width - 1) {
                    pixels.push(vv * k.width + uu);
                }
            }
        }
        Instance::from_pixels(instance.score, pixels, k.width).expect("mask")
    }

    #[test]
    fn a_mask_run_past_the_logs_edges_does_not_widen_it() {
        // A 4 m log broadside, 4.5 m ahead; the segmenter's mask runs 3 pixels past its edges
        // all round, onto the ground behind it and in front of it (a learnt model's mask).
        let log =
            synthetic::log_on_ground(1, (4.5, 0.0), std::f64::consts::FRAC_PI_2, 4.0, 0.26, 0.3);
        let true_radius_m = 0.5 * (0.13 + 0.15);
        let k = intrinsics();
        let config = FusedConfig::default();
        let mut estimator = FusedEstimator::new(config);
        let mut radii = Vec::new();
        for frame in 0..12_u32 {
            let (f, instances, tracks) = view(&[log], frame);
            assert_eq!(instances.len(), 1);
            let wide = dilated(&instances[0], 3, &k);
            // The pixels added above the log's top see the ground 0.8 m behind it: off the log.
            let cloud = cloud_of(&f);
            let labels = mask_grid(&wide, &k);
            let in_mask = mask_grid(&instances[0], &k);
            let at = |u: u32, v: u32| in_mask[(v * k.width + u) as usize] == 1;
            // Added pixels with the log 4 rows below them, there and 4 columns to either side
            // (so not beside its ends, where the ground lies about as far as the log).
            let added_above = wide.pixels.iter().copied().filter(|&p| {
                let (u, v) = (p % k.width, p / k.width);
                in_mask[p as usize] == 0
                    && u >= 4
                    && u + 4 < k.width
                    && v + 4 < k.height
                    && at(u, v + 4)
                    && at(u - 4, v + 4)
                    && at(u + 4, v + 4)
            });
            let mut above = 0;
            for p in added_above {
                above += 1;
                let (u, v) = (p % k.width, p / k.width);
                let log_depth_m = cloud
                    .depth_at((v + 4) * k.width + u)
                    .expect("depth on the log");
                let smoothed =
                    smoothed_point(&cloud, &labels, 1, p, k.width, config.depth_sigma_at_1m_m);
                // Dropped, or left where its own depth puts it: not on the log.
                assert!(
                    smoothed.is_none_or(|q| q.z > log_depth_m + 0.3),
                    "frame {frame}: pixel ({u}, {v}) beyond the log's top taken onto it: \
                     {smoothed:?}, the log {log_depth_m} m"
                );
            }
            assert!(
                above > 50,
                "frame {frame}: {above} pixels added above the log"
            );
            if let Some(e) = estimate_frame(&mut estimator, &f, &[wide], &tracks)
                .estimates
                .first()
            {
                let m = e.log_model.expect("model");
                radii.push(0.5 * (m.small_radius_m + m.large_radius_m));
            }
        }
        assert!(radii.len() >= 6, "{radii:?}");
        let last = &radii[radii.len() - 4..];
        assert!(
            last.iter().all(|r| (r - true_radius_m).abs() < 0.01),
            "radii with the mask run 3 pixels past the log (true {true_radius_m} m): {radii:?}"
        );
    }

    #[test]
    fn a_mask_cut_short_of_its_log_sees_no_end_where_the_log_goes_on() {
        // A 4 m log broadside, 4.5 m ahead, wholly in view; a segmenter's mask covers only its
        // 2.6 m at +y (a model's mask that stops short, as on the unorganized pile).
        let log =
            synthetic::log_on_ground(1, (4.5, 0.0), std::f64::consts::FRAC_PI_2, 4.0, 0.26, 0.3);
        let k = intrinsics();
        let mut whole = FusedEstimator::new(FusedConfig::default());
        let mut cut = FusedEstimator::new(FusedConfig::default());
        let mut last = ([false, false], [false, false]);
        for frame in 0..8_u32 {
            let (f, instances, tracks) = view(&[log], frame);
            assert_eq!(instances.len(), 1);
            if let Some(e) = estimate_frame(&mut whole, &f, &instances, &tracks)
                .estimates
                .first()
            {
                last.0 = e.log_model.expect("model").ends_seen;
            }
            let pose = f.world_from_camera;
            let kept: Vec<u32> = instances[0]
                .pixels
                .iter()
                .copied()
                .filter(|&p| {
                    let (u, v) = (p % k.width, p / k.width);
                    let z = f64::from(f.depth_m[p as usize]);
                    (pose * k.unproject(f64::from(u), f64::from(v), z)).y > -0.6
                })
                .collect();
            let short = vec![Instance::from_pixels(0.9, kept, k.width).expect("mask")];
            if let Some(e) = estimate_frame(&mut cut, &f, &short, &tracks)
                .estimates
                .first()
            {
                let m = e.log_model.expect("model");
                // The cut end is at -y; ends_seen is [small, large] and the large end is at +y.
                assert!(m.small_end.y < m.large_end.y, "{m:?}");
                assert!(
                    !m.ends_seen[0],
                    "frame {frame}: a cut taken for an end: {m:?}"
                );
                last.1 = m.ends_seen;
            }
        }
        assert_eq!(last.0, [true, true], "the whole log's ends");
        assert_eq!(last.1, [false, true], "the cut log's ends");
    }

    #[test]
    fn a_mask_short_of_the_far_ends_top_edge_still_finds_the_large_end() {
        // A 4 m log at about 50 degrees to the line of sight, its large end (0.36 m) 6.5 m from
        // the camera and its small end (0.30 m) 4.3 m. The segmenter's mask misses a strip along
        // the log's top edge, 11 pixels wide at the far end and 1 at the near one: the trained
        // model's mask of log 11 on the unorganized pile (docs/evaluation.md). Grown 6 pixels
        // (the default before 12), the silhouettes left the large end in doubt and every grip
        // lay 0.13-0.16 m toward the small end.
        let log = synthetic::log_on_ground(1, (4.8, 0.0), 0.9, 4.0, 0.30, 0.36);
        let truth = true_grip(&log);
        let axis = (log.large_end - log.small_end).normalize();
        let k = intrinsics();
        let mut estimator = FusedEstimator::new(FusedConfig::default());
        let mut estimates = Vec::new();
        for frame in 0..14_u32 {
            let (f, instances, tracks) = view(&[log], frame);
            assert_eq!(instances.len(), 1);
            let mask = &instances[0];
            let in_mask = mask_grid(mask, &k);
            // The far end is to the left (world +y is image -u).
            let columns = mask.pixels.iter().map(|&p| p % k.width);
            let (u_far, u_near) = (
                columns.clone().min().expect("mask"),
                columns.max().expect("mask"),
            );
            let kept: Vec<u32> = mask
                .pixels
                .iter()
                .copied()
                .filter(|&p| {
                    let (u, v) = (p % k.width, p / k.width);
                    let far = f64::from(u_near - u) / f64::from(u_near - u_far);
                    let cut = (1.0 + 10.0 * far).round() as u32;
                    // Kept when the `cut` pixels above it are in the mask too.
                    (1..=cut).all(|d| v >= d && in_mask[((v - d) * k.width + u) as usize] == 1)
                })
                .collect();
            assert!(
                kept.len() < mask.pixels.len() * 9 / 10,
                "{} of {}",
                kept.len(),
                mask.pixels.len()
            );
            let short = vec![Instance::from_pixels(0.9, kept, k.width).expect("mask")];
            if let Some(e) = estimate_frame(&mut estimator, &f, &short, &tracks)
                .estimates
                .first()
            {
                let sigma_m = e.sigma_m.expect("sigmas");
                let gate_m = e.axial_gate_m.expect("an axial gate").max(sigma_m[1]);
                estimates.push((e.log_model.expect("model"), e.grip_point_in_world, gate_m));
            }
        }
        assert!(estimates.len() >= 6, "{} estimates", estimates.len());
        // Masks cut like these make the far end's silhouette the narrower in every frame, and
        // for masks that fall 12 pixels short the silhouettes' taper is in doubt by 0.006 a
        // metre (`silhouette_taper_systematic`): the large end keeps some chance of being the
        // other, so the grip lies between the two ends' centres of gravity, nearer the right
        // one, and the axial figure the proposal's limit bounds says how far off it may be (its
        // one sigma, the 68 % half-width of an error with two modes, was 1.6 mm short of the
        // 7.1 cm here).
        for (model, grip, gate_m) in &estimates[estimates.len() - 4..] {
            assert!(
                (model.large_end - log.large_end).norm() < (model.large_end - log.small_end).norm(),
                "the large end taken at the small one: {model:?}"
            );
            let along_m = (grip - truth).dot(&axis);
            assert!(
                along_m.abs() < 0.1 && along_m.abs() < *gate_m,
                "grip {along_m} m off along the log, axial gate {gate_m}: {model:?}",
            );
        }
    }

    #[test]
    fn the_growth_does_not_creep_over_the_ground_at_a_logs_foot() {
        // A 4 m log lying across the view 4.5 m ahead, its mask as rendered (exact depth). Beside
        // its foot the ground lies within the surface gate of the log for a strip of pixels:
        // without the ground plane the growth creeps over it.
        let log = synthetic::log_on_ground(1, (0.0, 4.5), 0.0, 4.0, 0.28, 0.28);
        let scene = Scene {
            intrinsics: intrinsics(),
            world_from_camera: synthetic::camera_pose(
                Point3::new(0.0, 0.0, 2.0),
                std::f64::consts::FRAC_PI_2,
                0.35,
            ),
            logs: vec![log],
            ground: true,
        };
        let rendered = synthetic::render(&scene, 0);
        assert_eq!(rendered.instances.len(), 1);
        let mask = &rendered.instances[0];
        let tracks = vec![Some(track(0, 1, 5))];
        let input = GripInput::new(&rendered.frame, &rendered.instances, &tracks).expect("input");
        let labels = mask_grid(mask, &intrinsics());
        let fit = ConeFit::along_x(Point3::new(0.0, 4.5, 0.14), 0.14, 0.0);
        let ground = GroundPlane {
            normal: Vector3::z(),
            offset_m: 0.0,
            inliers: 1000,
        };
        let config = FusedConfig::default();
        let heights = |plane: Option<&GroundPlane>| -> Vec<f64> {
            grow_onto_surface(
                mask,
                &labels,
                &fit,
                config.surface_gate_m,
                &input,
                &config,
                plane,
            )
            .iter()
            .map(|p| (rendered.frame.world_from_camera * p).z)
            .collect()
        };
        let in_band = |heights: &[f64]| {
            heights
                .iter()
                .filter(|&&z| z < config.ground_band_m)
                .count()
        };
        let free = heights(None);
        let held = heights(Some(&ground));
        assert!(
            in_band(&free) > 100,
            "{} of {} grown points in the band without the ground",
            in_band(&free),
            free.len()
        );
        assert_eq!(in_band(&held), 0, "grown into the ground band: {held:?}");
        assert!(
            held.len() + 100 < free.len(),
            "{} against {}",
            held.len(),
            free.len()
        );
    }

    #[test]
    fn a_silhouette_clipped_by_the_ground_band_gives_the_whole_radius() {
        // A cylinder of radius r resting on the ground along x, seen from 2.5 m up and 6 m
        // (8 m) away: sampled evenly across its silhouette, the points over the 6 cm band have
        // a 2nd-98th percentile half width of 0.1433 m (0.1397 m) for r = 0.16, and 0.0821 m
        // for r = 0.10 at 6 m (`python3 docs/scripts/silhouette_clip.py`).
        let up = Vector3::z();
        for (distance_m, r, half_width) in [
            (6.0, 0.16, 0.1433),
            (8.0, 0.16, 0.1397),
            (6.0, 0.10, 0.0821),
        ] {
            let sight = (Vector3::new(0.0, distance_m, r - 2.5)).normalize();
            let across = Vector3::x().cross(&sight).normalize();
            let radius = radius_clipped_by_ground(half_width, &across, &sight, &up, 0.06);
            assert!(
                (radius - r).abs() < 0.002,
                "{distance_m} m, r {r}: {radius}"
            );
            // Unclipped (a band at the ground itself), only the percentiles' 4 %.
            let unclipped = radius_clipped_by_ground(0.96 * r, &across, &sight, &up, 0.0);
            assert!((unclipped - r).abs() < 1e-3, "{unclipped}");
        }
    }

    /// Renders `logs` seen from 2 m up, 0.35 rad down, with stereo-like noise; every visible log
    /// tracked as its id.
    fn view(logs: &[LogTruth], frame: u32) -> (Frame, Vec<Instance>, Vec<Option<TrackedInstance>>) {
        let scene = Scene {
            intrinsics: intrinsics(),
            world_from_camera: synthetic::camera_pose(Point3::new(0.0, 0.0, 2.0), 0.0, 0.35),
            logs: logs.to_vec(),
            ground: true,
        };
        let mut rendered = synthetic::render(&scene, u64::from(frame));
        add_noise(&mut rendered.frame.depth_m, 560.0, 300 + u64::from(frame));
        let tracks = rendered
            .instance_log
            .iter()
            .enumerate()
            .map(|(i, &l)| Some(track(i, u64::from(logs[l].id), frame)))
            .collect();
        (rendered.frame, rendered.instances, tracks)
    }

    fn cloud_of(frame: &Frame) -> DepthCloud<'_> {
        DepthCloud::from_frame(frame).expect("cloud")
    }

    fn model_of(log: &LogTruth) -> LogModel {
        let f = log.frustum();
        LogModel {
            small_end: f.small_end,
            large_end: f.large_end,
            small_radius_m: f.small_radius_m,
            large_radius_m: f.large_radius_m,
            ends_seen: [true, true],
        }
    }

    #[test]
    fn a_log_that_is_gone_is_seen_through_and_an_occluded_one_is_not() {
        let half_pi = std::f64::consts::FRAC_PI_2;
        let log = synthetic::log_on_ground(1, (4.5, 0.0), half_pi, 4.0, 0.26, 0.3);
        let model = model_of(&log);
        // Whether frame `index` of `logs` sees through the model.
        let seen_through = |logs: &[LogTruth], index: u32| {
            let (frame, instances, tracks) = view(logs, index);
            let input = GripInput {
                frame: &frame,
                instances: &instances,
                tracks: &tracks,
                cloud: cloud_of(&frame),
            };
            vanished(&model, &input)
        };
        assert!(!seen_through(&[log], 0), "the log is there");
        assert!(seen_through(&[], 1), "the log was lifted");
        // A log in front hides where the model is: not evidence that it is gone.
        let wall = synthetic::log_on_ground(2, (3.2, 0.0), half_pi, 6.0, 0.9, 0.9);
        assert!(!seen_through(&[wall], 2), "occluded, not gone");
    }

    #[test]
    fn two_logs_side_by_side_become_a_bundle_and_a_lifted_pair_is_forgotten() {
        let half_pi = std::f64::consts::FRAC_PI_2;
        // Two 4 m logs of 26-30 cm, touching, broadside 4.3 and 4.6 m away.
        let near = synthetic::log_on_ground(1, (4.3, 0.0), half_pi, 4.0, 0.26, 0.3);
        let far = synthetic::log_on_ground(2, (4.6, 0.0), half_pi, 4.0, 0.26, 0.3);
        // The masks are exact: nothing to grow, and the silhouettes' taper as good as masks
        // get (with the shipped model's 12 pixels its doubt keeps these logs from a proposal
        // for longer than the ten frames).
        let mut estimator = FusedEstimator::new(FusedConfig {
            mask_grow_px: 0,
            ..FusedConfig::default()
        });
        let mut last = GripOutput::default();
        for frame in 0..10_u32 {
            let (f, instances, tracks) = view(&[near, far], frame);
            last = estimate_frame(&mut estimator, &f, &instances, &tracks);
        }
        let proposal = last.proposal().expect("a proposal");
        assert_eq!(proposal.track_id, Some(TrackId(1)), "the nearer log");
        let Some(b) = last.proposed_bundle.map(|i| &last.bundles[i]) else {
            panic!("no bundle proposed: {:?}", last.bundles);
        };
        let mut members = b.track_ids.clone();
        members.sort();
        assert_eq!(members, vec![TrackId(1), TrackId(2)]);
        assert!(b.grasp_probability >= 0.9);
        // The crane's own test, against the true logs: both are held.
        let target = crate::sim::crane::GripTarget::from_estimate(
            b.grip_point_in_world,
            b.axis_in_world.into_inner(),
        )
        .expect("target");
        for log in [&near, &far] {
            assert!(
                crate::sim::crane::frustum_held(&target, &log.frustum()),
                "log {} not held by {b:?}",
                log.id
            );
        }
        // Without bundles the same frames propose the single log.
        let mut single = FusedEstimator::new(FusedConfig {
            bundles: None,
            mask_grow_px: 0,
            ..FusedConfig::default()
        });
        for frame in 0..10_u32 {
            let (f, instances, tracks) = view(&[near, far], frame);
            last = estimate_frame(&mut single, &f, &instances, &tracks);
        }
        assert!(last.proposal().is_some() && last.bundles.is_empty());
        // Lifted: forgotten.
        estimator.forget(&[TrackId(1), TrackId(2)]);
        assert_eq!(estimator.tracked_logs(), 0);
        let (f, instances, tracks) = view(&[], 11);
        let out = estimate_frame(&mut estimator, &f, &instances, &tracks);
        assert!(out.bundles.is_empty() && out.proposal().is_none());
    }

    #[test]
    fn a_track_is_proposed_only_once_three_grips_measure_its_scatter() {
        // One log in full view. The frame rule is relaxed to one frame and any sigma and
        // probability pass, so that the grip rule is the only one that can hold the log back.
        let half_pi = std::f64::consts::FRAC_PI_2;
        let log = synthetic::log_on_ground(1, (4.5, 0.0), half_pi, 4.0, 0.26, 0.3);
        let mut estimator = FusedEstimator::new(FusedConfig {
            min_frames_fused: 1,
            min_grasp_probability: 0.0,
            max_sigma_m: [f64::INFINITY; 3],
            ..FusedConfig::default()
        });
        // Per frame: grips the track has given so far, and whether the frame proposed it.
        let mut history = Vec::new();
        for frame in 0..8_u32 {
            let (f, instances, tracks) = view(&[log], frame);
            let out = estimate_frame(&mut estimator, &f, &instances, &tracks);
            let grips = estimator
                .tracks
                .get(&TrackId(1))
                .map_or(0, |m| m.recent_grips_in_world.len());
            let proposed = out.proposal().and_then(|e| e.track_id) == Some(TrackId(1));
            if let Some(e) = out.estimates.first() {
                assert_eq!(estimator.proposable(e), proposed, "frame {frame}");
            }
            history.push((grips, proposed));
        }
        // A grip every frame from the second (the first has no estimate); proposed from the
        // third grip on.
        let expected: Vec<(usize, bool)> = (0..8).map(|g| (g, g >= SCATTER_MIN_GRIPS)).collect();
        assert_eq!(history, expected);
    }

    #[test]
    fn a_neighbour_merged_into_the_mask_stays_out_of_the_model() {
        let half_pi = std::f64::consts::FRAC_PI_2;
        // The near log of two touching ones; from frame 8 on the segmenter merges the far one
        // into its mask (one instance for both, as a detector does with touching logs).
        let near = synthetic::log_on_ground(1, (4.3, 0.0), half_pi, 4.0, 0.26, 0.3);
        let far = synthetic::log_on_ground(2, (4.6, 0.0), half_pi, 4.0, 0.26, 0.3);
        let truth = true_grip(&near);
        let run = |config: FusedConfig| {
            let mut estimator = FusedEstimator::new(config);
            let mut errors = Vec::new();
            for frame in 0..16_u32 {
                let (f, mut instances, mut tracks) = view(&[near, far], frame);
                let near_at = tracks
                    .iter()
                    .position(|t| t.as_ref().map(|t| t.track_id) == Some(TrackId(1)))
                    .expect("near log seen");
                if frame >= 8 {
                    let far_at = 1 - near_at;
                    let mut pixels = instances[near_at].pixels.clone();
                    pixels.extend(&instances[far_at].pixels);
                    let merged = Instance::from_pixels(0.9, pixels, f.intrinsics.width)
                        .expect("merged mask");
                    instances = vec![merged];
                    tracks = vec![tracks[near_at]];
                }
                let out = estimate_frame(&mut estimator, &f, &instances, &tracks);
                if frame >= 8
                    && let Some(e) = out
                        .estimates
                        .iter()
                        .find(|e| e.track_id == Some(TrackId(1)))
                {
                    // The log lies along y: across it (x, z), along it (y) and its sigma.
                    let d = e.grip_point_in_world - truth;
                    let sigma_axial = e.sigma_m.expect("a sigma")[1];
                    errors.push((d.x.hypot(d.z), d.y, sigma_axial));
                }
            }
            errors
        };
        let gated = run(FusedConfig::default());
        assert!(gated.len() >= 6, "{} estimates: {gated:?}", gated.len());
        // The far log's points stay out: the grip does not move across the log, and along it
        // it is off by no more than its own axial sigma says (a frame whose fit puts the
        // large end in doubt grips the middle, and says so).
        assert!(
            gated
                .iter()
                .all(|&(across, along, sigma)| across < 0.03 && along.abs() < sigma.min(0.15)),
            "grip errors (across, along, axial sigma; m) with the far log merged in: {gated:?}"
        );
        // Without the gate the far log's points enter the near one's map and move its grip.
        let ungated = run(FusedConfig {
            surface_gate_m: f64::INFINITY,
            ..FusedConfig::default()
        });
        let worst = ungated.iter().map(|e| e.0).fold(0.0, f64::max);
        assert!(worst > 0.06, "without the gate: {ungated:?}");
    }

    #[test]
    fn the_estimates_do_not_depend_on_the_threads() {
        let half_pi = std::f64::consts::FRAC_PI_2;
        let logs = [
            synthetic::log_on_ground(1, (4.3, 0.0), half_pi, 4.0, 0.26, 0.3),
            synthetic::log_on_ground(2, (4.6, 0.0), half_pi, 4.0, 0.26, 0.3),
            synthetic::log_on_ground(3, (5.5, 1.0), 1.3, 4.0, 0.2, 0.24),
            synthetic::log_on_ground(4, (3.6, -1.5), 1.8, 4.0, 0.18, 0.22),
        ];
        // `shared`: the tracker gives logs 1 and 2 one track (a tracker should not; their
        // instances then share the model in turn).
        let run = |threads: usize, shared: bool| {
            let mut estimator = FusedEstimator::new(FusedConfig {
                threads,
                ..FusedConfig::default()
            });
            (0..8_u32)
                .map(|frame| {
                    let (f, instances, mut tracks) = view(&logs, frame);
                    if shared {
                        for t in tracks.iter_mut().flatten() {
                            if t.track_id == TrackId(2) {
                                t.track_id = TrackId(1);
                            }
                        }
                    }
                    estimate_frame(&mut estimator, &f, &instances, &tracks)
                })
                .collect::<Vec<_>>()
        };
        for shared in [false, true] {
            let one = run(1, shared);
            assert!(
                // Two logs on one track's model fit worse, so fewer estimates there.
                one.last()
                    .is_some_and(|o| o.estimates.len() >= if shared { 2 } else { 3 }),
                "too few estimates to compare: {:?}",
                one.last().map(|o| &o.skips)
            );
            for threads in [2, 3, 8] {
                assert_eq!(
                    run(threads, shared),
                    one,
                    "{threads} threads, shared {shared}"
                );
            }
        }
    }

    #[test]
    fn only_certain_candidates_are_proposable() {
        let mut estimator = FusedEstimator::new(FusedConfig::default());
        let mut e = crate::grip::tests::estimate(0, 4.0, true);
        assert!(!estimator.proposable(&e), "no sigma, no probability");
        e.sigma_m = Some([0.02, 0.05, 0.01]);
        e.grasp_probability = Some(0.99);
        let track = e.track_id.expect("a tracked estimate");
        assert!(
            !estimator.proposable(&e),
            "a track the method has no model of"
        );
        let young = TrackModel {
            frames: estimator.config.min_frames_fused - 1,
            ..TrackModel::default()
        };
        estimator.tracks.insert(track, young);
        assert!(!estimator.proposable(&e), "too few frames fused");
        let model = estimator.tracks.get_mut(&track).expect("inserted");
        model.frames += 1;
        for _ in 1..SCATTER_MIN_GRIPS {
            model.recent_grips_in_world.push_back(e.grip_point_in_world);
        }
        assert!(!estimator.proposable(&e), "too few grips for their scatter");
        let model = estimator.tracks.get_mut(&track).expect("inserted");
        model.recent_grips_in_world.push_back(e.grip_point_in_world);
        assert!(estimator.proposable(&e));
        e.sigma_m = Some([0.02, 0.2, 0.01]);
        assert!(!estimator.proposable(&e), "axial sigma over 10 cm");
        e.sigma_m = Some([0.02, 0.05, 0.01]);
        // Most of the time 5 cm off, now and then far more: the limit bounds the gate's figure.
        e.axial_gate_m = Some(0.12);
        assert!(!estimator.proposable(&e), "axial gate over 10 cm");
        e.axial_gate_m = Some(0.08);
        assert!(estimator.proposable(&e));
        e.grasp_probability = Some(0.5);
        assert!(!estimator.proposable(&e), "probability under 0.9");
        e.grasp_probability = Some(0.99);
        e.candidate = false;
        assert!(!estimator.proposable(&e));
    }

    #[test]
    fn masks_that_fall_further_short_leave_the_large_end_more_in_doubt() {
        // Forty silhouettes that all agree on a taper of 0.004 a metre: their spread says
        // nothing of the error every frame shares.
        let model = TrackModel {
            silhouette_radii_m: [0.12; 3].into(),
            silhouette_tapers: [0.004; SILHOUETTES].into(),
            taper_reference_axis: Vector3::x(),
            ..TrackModel::default()
        };
        let nominal = Some([0.007, 0.002]);
        let p_wrong = |shortfall_px: u32| {
            let systematic = silhouette_taper_systematic(shortfall_px);
            let (priors, p) = model.shape_priors(&Vector3::x(), nominal, systematic);
            assert_eq!(
                priors.taper,
                Some((0.007, 0.002)),
                "the sign is the silhouettes'"
            );
            p
        };
        // Perfect masks and the oracle's (4 px) share the least systematic error, 0.002 a
        // metre: the sign is two of its sigmas from zero.
        assert!((silhouette_taper_systematic(0) - SILHOUETTE_TAPER_SYSTEMATIC).abs() < 1e-12);
        assert!(
            (p_wrong(0) - normal_cdf(-2.0)).abs() < 1e-3,
            "{}",
            p_wrong(0)
        );
        assert!((p_wrong(4) - p_wrong(0)).abs() < 1e-12);
        // The shipped model's masks (12 px): 0.006 a metre, two thirds of a sigma, a one in
        // four chance that the other end is the large one.
        let model_p = p_wrong(crate::segment::onnx::MASK_SHORTFALL_PX);
        assert!((model_p - normal_cdf(-2.0 / 3.0)).abs() < 1e-3, "{model_p}");
        assert!(model_p > 0.2 && model_p < 0.3, "{model_p}");
    }

    #[test]
    fn the_default_taper_prior_is_the_simulated_assortments() {
        // The simulator draws a log's loss of diameter per metre uniformly: in radius that is
        // half of it, whose mean and standard deviation the default prior states. Its sigma
        // is how far from the nominal one the centre of gravity may lie, so a wider prior
        // makes every axial sigma larger than the logs' spread warrants.
        let sizes = crate::sim::scenario::LogSizes::default();
        let [low, high] = sizes.taper_m_per_m.map(|diameter_loss| 0.5 * diameter_loss);
        let mean = 0.5 * (low + high);
        let sd = (high - low) / 12.0_f64.sqrt();
        let [size, sigma] = FusedConfig::default()
            .nominal_taper
            .expect("a default taper prior");
        assert!((size - mean).abs() < 1e-4, "{size} against {mean}");
        assert!((sigma - sd).abs() < 1e-4, "{sigma} against {sd}");
    }

    #[test]
    fn a_flattened_fit_takes_the_priors_taper_for_the_centre_of_gravity() {
        // A 4 m log along x whose fit flattened its taper to 0.002 per metre.
        let mut fit = ConeFit::along_x(Point3::new(1.0, 2.0, 0.3), 0.12, 0.002);
        fit.covariance[(5, 5)] = 0.0005_f64.powi(2);
        let config = FusedConfig::default();
        let seen = [fit.axis_point(-2.0), fit.axis_point(2.0)];
        let cog_x = |taper: Option<f64>| {
            let m = whole_log(&fit, &seen, &config, taper).unwrap();
            let length = (m.large_end - m.small_end).norm();
            let from_small =
                frustum_centroid_from_small_end_m(length, m.small_radius_m, m.large_radius_m);
            (
                m,
                m.small_end.x + from_small * (m.large_end.x - m.small_end.x).signum(),
            )
        };
        // The prior agrees in sign: its taper sets the radii (the radius at the middle kept)
        // and moves the centre of gravity further toward the large end.
        let (taper, p_wrong) =
            centre_of_gravity_taper(Some(0.007), 0.1, fit.taper, fit.taper_sigma());
        assert_eq!((taper, p_wrong), (Some(0.007), 0.1));
        let (with_prior, cog_prior) = cog_x(taper);
        assert!((with_prior.large_radius_m - with_prior.small_radius_m - 0.028).abs() < 1e-9);
        assert!((with_prior.large_radius_m + with_prior.small_radius_m - 0.24).abs() < 1e-9);
        assert!(
            (with_prior.large_end.x - 3.0).abs() < 1e-9,
            "{with_prior:?}"
        );
        let (as_fitted, cog_fitted) = cog_x(None);
        assert!((as_fitted.large_radius_m - as_fitted.small_radius_m - 0.008).abs() < 1e-9);
        assert!(
            cog_fitted > 1.0 && cog_prior > cog_fitted + 0.05,
            "{cog_prior} {cog_fitted}"
        );
        // The prior disagrees with a fit's taper well clear of zero (0.002 against a standard
        // deviation of 0.0005): the large end is in doubt (an even chance), the fit's taper
        // stays. So without a prior, whatever doubt is passed in.
        assert!((fit.taper_sigma() - 0.0005).abs() < 1e-12);
        assert_eq!(
            centre_of_gravity_taper(Some(-0.007), 0.1, fit.taper, fit.taper_sigma()),
            (None, 0.5)
        );
        assert_eq!(
            centre_of_gravity_taper(None, 0.1, fit.taper, fit.taper_sigma()),
            (None, 0.5)
        );
    }

    #[test]
    fn a_fit_taper_about_zero_does_not_overrule_the_priors_sign() {
        // The fit's taper is -0.001 against a standard deviation of 0.003: it does not say
        // which end is the large one, so the silhouettes' sign stands.
        let mut fit = ConeFit::along_x(Point3::new(1.0, 2.0, 0.3), 0.12, -0.001);
        fit.covariance[(5, 5)] = 0.003_f64.powi(2);
        let sigma = fit.taper_sigma();
        assert_eq!(
            centre_of_gravity_taper(Some(0.007), 0.02, fit.taper, sigma),
            (Some(0.007), 0.02)
        );
        let config = FusedConfig::default();
        let seen = [fit.axis_point(-2.0), fit.axis_point(2.0)];
        let with_prior = whole_log(&fit, &seen, &config, Some(0.007)).unwrap();
        assert!(
            with_prior.large_end.x > with_prior.small_end.x,
            "{with_prior:?}"
        );
        let as_fitted = whole_log(&fit, &seen, &config, None).unwrap();
        assert!(
            as_fitted.large_end.x < as_fitted.small_end.x,
            "{as_fitted:?}"
        );
        // The same taper with a tight fit (standard deviation 0.0002) is clearly of the other
        // sign: the fit's taper stays, and the large end is in doubt.
        fit.covariance[(5, 5)] = 0.0002_f64.powi(2);
        assert_eq!(
            centre_of_gravity_taper(Some(0.007), 0.02, fit.taper, fit.taper_sigma()),
            (None, 0.5)
        );
        // Nor does a NaN variance make a prior certain or uncertain by accident: it reads as
        // zero spread, so only the sign test decides.
        fit.covariance[(5, 5)] = f64::NAN;
        assert_eq!(
            centre_of_gravity_taper(Some(0.007), 0.02, fit.taper, fit.taper_sigma()),
            (None, 0.5)
        );
    }

    /// A 4 m log of radius 0.12 m along x, its axis 0.3 m up, both ends seen from a camera
    /// 5 m away: the fit, the default config, the camera and the seen ends.
    fn four_metre_log_seen_whole() -> (ConeFit, FusedConfig, Point3<f64>, [Point3<f64>; 2]) {
        let fit = ConeFit::along_x(Point3::new(1.0, 2.0, 0.3), 0.12, 0.0005);
        let seen = [fit.axis_point(-2.0), fit.axis_point(2.0)];
        (
            fit,
            FusedConfig::default(),
            Point3::new(1.0, -3.0, 2.0),
            seen,
        )
    }

    #[test]
    fn a_large_end_in_doubt_makes_the_grip_uncertain_along_the_axis() {
        // A 4 m log of radius 0.12 m, both ends seen, its fit's taper about zero.
        let (fit, config, camera, seen) = four_metre_log_seen_whole();
        // A nominal log (0.007 a metre) has its centre of gravity 10-20 cm off the middle.
        let offset = nominal_centre_of_gravity_offset_m(4.0, 0.12, 0.007);
        assert!(offset > 0.1 && offset < 0.2, "{offset}");
        // The silhouettes' sign, certain: the seen ends and the taper's spread around the
        // nominal one decide the axial sigma.
        let known = whole_log(&fit, &seen, &config, Some(0.007)).unwrap();
        let sure = grip_of(&known, &fit, None, 0.0, &[], &camera, &config).unwrap();
        assert!(sure.sigma_m[1] < 0.06, "{:?}", sure.sigma_m);
        // Seen from 12 m instead of 5 m, the depth noise makes the ends and the axis's depth
        // more uncertain.
        let far = grip_of(
            &known,
            &fit,
            None,
            0.0,
            &[],
            &Point3::new(1.0, -10.0, 2.0),
            &config,
        )
        .unwrap();
        // (The fit has no ground contact: 8 cm across at any range, 12 cm from 12 m.)
        assert!(far.sigma_m[1] > sure.sigma_m[1] + 0.02, "{:?}", far.sigma_m);
        let (far, near) = (far.sigma_m, sure.sigma_m);
        assert!(far[0] > 0.11 && near[0] < 0.085, "{far:?} {near:?}");
        // No sign: the model about the middle, the truth a nominal offset to either side.
        let flat = whole_log(&fit, &seen, &config, None).unwrap();
        let unsure = grip_of(&flat, &fit, None, 0.5, &[], &camera, &config).unwrap();
        assert!(unsure.sigma_m[1] >= offset, "{:?}", unsure.sigma_m);
        // Over the proposal's limit (10 cm): such a log waits until its large end is known.
        assert!(
            unsure.sigma_m[1] > config.max_sigma_m[1],
            "{:?}",
            unsure.sigma_m
        );
        assert!(sure.sigma_m[1] < config.max_sigma_m[1]);
        // The radial and vertical sigmas do not depend on it.
        assert!((unsure.sigma_m[0] - sure.sigma_m[0]).abs() < 1e-3);
    }

    #[test]
    fn a_log_seen_whole_but_short_of_or_longer_than_the_assortment_is_in_doubt_along_the_axis() {
        let (fit, config, camera, _) = four_metre_log_seen_whole();
        // The same log's fit and model with both ends seen `half_m` from its middle.
        let seen_whole = |half_m: f64, config: &FusedConfig| {
            let mut cut = fit;
            cut.s_range_m = [-half_m, half_m];
            let ends = [cut.axis_point(-half_m), cut.axis_point(half_m)];
            let model = whole_log(&cut, &ends, config, Some(0.007)).unwrap();
            assert_eq!(model.ends_seen, [true, true]);
            (cut, model)
        };
        let axial_sigma_m = |half_m: f64| {
            let (cut, model) = seen_whole(half_m, &config);
            grip_of(&model, &cut, None, 0.0, &[], &camera, &config)
                .unwrap()
                .sigma_m[1]
        };
        // Both ends seen, 4 m: only the seen ends' error along the axis.
        let sure = axial_sigma_m(2.0);
        assert!(sure < 0.06, "{sure}");
        // Both "seen", 3 m of a 4 m assortment (a mask cut short): the centre of gravity is
        // half a metre to one side or the other, far over the proposal's limit.
        let doubt = axial_sigma_m(1.5);
        assert!(doubt >= 0.5 && doubt > config.max_sigma_m[1], "{doubt}");
        // Both "seen", 4.4 m (a mask run on over the next log's end): one end is 0.4 m past
        // the log's, which one is not known, so the centre of gravity is 0.2 m in doubt.
        let run_on = axial_sigma_m(2.2);
        assert!(run_on >= 0.2 && run_on > config.max_sigma_m[1], "{run_on}");
        // Within the length tolerance (3.85 m, 4.15 m): no doubt added.
        for half_m in [1.925, 2.075] {
            let fine = axial_sigma_m(half_m);
            assert!(
                (fine - sure).abs() < 0.01,
                "{half_m}: {fine} against {sure}"
            );
        }
        // Without a nominal length nothing is known to be missing.
        let free = FusedConfig {
            nominal_length_m: None,
            ..config
        };
        let (short, cut) = seen_whole(1.5, &free);
        let unknown = grip_of(&cut, &short, None, 0.0, &[], &camera, &free).unwrap();
        assert!(unknown.sigma_m[1] < 0.06, "{:?}", unknown.sigma_m);
    }

    #[test]
    fn two_logs_end_to_end_in_one_mask_are_refused_as_too_long() {
        // Two 4 m logs on one line, 10 cm apart, across the view 6 m ahead; the segmenter
        // gives them one mask.
        let yaw = std::f64::consts::FRAC_PI_2;
        let scene = Scene {
            intrinsics: intrinsics(),
            world_from_camera: synthetic::camera_pose(Point3::new(0.0, 0.0, 2.0), 0.0, 0.3),
            logs: vec![
                synthetic::log_on_ground(1, (6.0, -2.05), yaw, 4.0, 0.26, 0.3),
                synthetic::log_on_ground(2, (6.0, 2.05), yaw, 4.0, 0.3, 0.26),
            ],
            ground: true,
        };
        let k = intrinsics();
        let mut merged = FusedEstimator::new(FusedConfig::default());
        let mut apart = FusedEstimator::new(FusedConfig::default());
        let mut too_long = 0;
        for frame in 0..8_u32 {
            let mut rendered = synthetic::render(&scene, u64::from(frame));
            add_noise(&mut rendered.frame.depth_m, 560.0, u64::from(frame));
            assert_eq!(rendered.instances.len(), 2, "both logs in view");
            let pixels: Vec<u32> = rendered
                .instances
                .iter()
                .flat_map(|i| i.pixels.iter().copied())
                .collect();
            let one = vec![Instance::from_pixels(0.9, pixels, k.width).expect("mask")];
            let out = estimate_frame(
                &mut merged,
                &rendered.frame,
                &one,
                &[Some(track(0, 1, frame))],
            );
            assert!(
                out.estimates.is_empty(),
                "frame {frame}: {:?}",
                out.estimates
            );
            too_long += out.skips.get(SkipReason::TooLong);
            // Each log in its own mask is a log.
            let tracks = vec![Some(track(0, 1, frame)), Some(track(1, 2, frame))];
            let out = estimate_frame(&mut apart, &rendered.frame, &rendered.instances, &tracks);
            assert_eq!(out.skips.get(SkipReason::TooLong), 0, "frame {frame}");
            if frame > 0 {
                assert_eq!(out.estimates.len(), 2, "frame {frame}: {:?}", out.skips);
            }
        }
        // From the second frame on (the extent counts voxels seen twice).
        assert!(too_long >= 6, "{too_long}");
    }

    #[test]
    fn a_fit_held_to_the_ground_but_not_resting_on_it_is_uncertain_across() {
        // A 4 m log of radius 0.12 m, its axis 0.3 m up, its large end known, 5 m away.
        let (fit, config, camera, seen) = four_metre_log_seen_whole();
        let known = whole_log(&fit, &seen, &config, Some(0.007)).unwrap();
        let plane = |below_axis_m: f64| GroundPlane {
            normal: Vector3::z(),
            offset_m: 0.3 - below_axis_m,
            inliers: 100,
        };
        let sigmas = |contact: Option<&GroundPlane>| {
            grip_of(&known, &fit, contact, 0.0, &[], &camera, &config)
                .unwrap()
                .sigma_m
        };
        // Resting on the ground (axis one radius up): the contact's floors.
        let resting = sigmas(Some(&plane(0.12)));
        assert!(resting[0] < 0.03 && resting[2] < 0.01, "{resting:?}");
        // 8 cm above it (the points pulled the fit off the prior, or the log lies on others):
        // half the gap across, a tenth of it up.
        let floating = sigmas(Some(&plane(0.20)));
        assert!(
            (floating[0] - resting[0].hypot(0.04)).abs() < 2e-3,
            "{floating:?}"
        );
        assert!(
            (floating[2] - resting[2].hypot(0.008)).abs() < 1e-3,
            "{floating:?}"
        );
        // Sunk 8 cm into it alike (to the taper's 0.05 mm at the grip); along the axis nothing
        // changes.
        let sunk = sigmas(Some(&plane(0.04)));
        assert!((sunk[0] - floating[0]).abs() < 1e-4 && (sunk[2] - floating[2]).abs() < 1e-4);
        assert!((sunk[1] - resting[1]).abs() < 1e-9);
        // Without a checked contact: the unsupported floor (8 cm), over the proposal's limit.
        let unsupported = sigmas(None);
        assert!(
            unsupported[0] >= SIGMA_FLOOR_UNSUPPORTED_M,
            "{unsupported:?}"
        );
        assert!(unsupported[0] > config.max_sigma_m[0]);
    }

    #[test]
    fn masks_grown_less_let_less_of_the_depth_noise_into_the_radial_and_end_sigmas() {
        // The shares measured with the shipped model's 12 pixels hold there to the bit (its
        // sigmas do not change); the oracle's 4 pixels and whole masks get the least; farther
        // growth more.
        let bits = |shares: [f64; 2]| shares.map(f64::to_bits);
        let model_px = crate::segment::onnx::MASK_SHORTFALL_PX;
        assert_eq!(
            bits(depth_shares(model_px)),
            bits([RADIAL_DEPTH_SHARE, END_DEPTH_SHARE])
        );
        let least = bits([RADIAL_DEPTH_SHARE_LEAST, END_DEPTH_SHARE_LEAST]);
        assert_eq!(bits(depth_shares(4)), least);
        assert_eq!(bits(depth_shares(0)), least);
        let twice = depth_shares(2 * model_px);
        assert!((twice[0] - 0.4).abs() < 1e-12 && (twice[1] - 1.0).abs() < 1e-12);
        // The 4 m log resting on the ground, seen whole from 8 m.
        let (fit, _, _, seen) = four_metre_log_seen_whole();
        let camera = Point3::new(1.0, -6.0, 2.0);
        let plane = GroundPlane {
            normal: Vector3::z(),
            offset_m: 0.3 - 0.12,
            inliers: 100,
        };
        let grip = |mask_grow_px: u32| {
            let config = FusedConfig {
                mask_grow_px,
                ..FusedConfig::default()
            };
            let known = whole_log(&fit, &seen, &config, Some(0.007)).unwrap();
            grip_of(&known, &fit, Some(&plane), 0.0, &[], &camera, &config).unwrap()
        };
        let (model, oracle) = (grip(model_px), grip(4));
        assert_eq!(model.point, oracle.point, "the grip does not move");
        let config = FusedConfig::default();
        let depth_sigma = config.depth_sigma_at_1m_m * (model.point - camera).norm_squared();
        assert!(depth_sigma > 0.1, "{depth_sigma}");
        // Across: the floor's depth part, and nothing else, differs.
        let radial_gap = model.sigma_m[0].powi(2) - oracle.sigma_m[0].powi(2);
        let expected =
            (RADIAL_DEPTH_SHARE.powi(2) - RADIAL_DEPTH_SHARE_LEAST.powi(2)) * depth_sigma.powi(2);
        assert!(
            (radial_gap - expected).abs() < 1e-9,
            "{radial_gap} against {expected}"
        );
        // Along the axis both seen ends are surer, by their depth part.
        let seen_end = |share: f64| SIGMA_END_M.hypot(share * depth_sigma) / 2.0_f64.sqrt();
        let axial_gap = model.sigma_m[1].powi(2) - oracle.sigma_m[1].powi(2);
        let expected = seen_end(END_DEPTH_SHARE).powi(2) - seen_end(END_DEPTH_SHARE_LEAST).powi(2);
        assert!(
            (axial_gap - expected).abs() < 1e-9,
            "{axial_gap} against {expected}"
        );
        assert!(
            oracle.sigma_m[1] < model.sigma_m[1] - 0.01,
            "{:?}",
            oracle.sigma_m
        );
        // Up: the same.
        assert!((model.sigma_m[2] - oracle.sigma_m[2]).abs() < 1e-12);
    }

    #[test]
    fn a_fragment_inside_a_better_mask_is_a_duplicate_and_a_shared_pixel_the_better_ones() {
        let width = 100;
        let instance = |score: f32, pixels: std::ops::Range<u32>| {
            Instance::from_pixels(score, pixels.collect(), width).expect("pixels")
        };
        // Not in score order: the lower half of the whole log (B) lies inside it (A); D shares
        // a sixth of its pixels with A; C is apart.
        let instances = [
            instance(0.8, 550..600),  // B: 50 of 50 inside A
            instance(0.9, 500..600),  // A
            instance(0.7, 590..650),  // D: 10 of 60 inside A
            instance(0.95, 800..900), // C
        ];
        let mut fused = FusedEstimator::new(FusedConfig::default());
        let duplicates = fused.label_pixels(&instances, 100 * 10);
        assert_eq!(duplicates, [true, false, false, false]);
        let label = |p: usize| fused.labels[p];
        assert_eq!(label(560), 2, "B's pixels are A's");
        assert_eq!(
            label(595),
            2,
            "a pixel A and D share is A's, the better one"
        );
        assert_eq!(label(620), 3);
        assert_eq!(label(850), 4);
        assert_eq!(label(0), 0);
        // Above 1 nothing is a duplicate, and a shared pixel still goes to the better one.
        let mut all = FusedEstimator::new(FusedConfig {
            max_mask_overlap: 1.5,
            ..FusedConfig::default()
        });
        assert_eq!(all.label_pixels(&instances, 1000), [false; 4]);
        assert_eq!(all.labels[560], 2);
        assert_eq!(all.labels[595], 2);
        assert_eq!(all.labels[620], 3);
    }

    #[test]
    fn a_full_map_keeps_its_newest_then_its_most_observed_voxels() {
        let config = FusedConfig {
            max_voxels_per_log: 3,
            voxel_m: 1.0,
            ..FusedConfig::default()
        };
        let mut model = TrackModel::default();
        let at = |x: f64| Point3::new(x + 0.5, 0.5, 0.5);
        // Frame 1: voxel 0 observed three times, voxel 1 once, voxel 2 twice (the map is full).
        let first = [at(0.0), at(0.0), at(0.0), at(1.0), at(2.0), at(2.0)];
        model.add(&first, 1, &config);
        assert_eq!(model.voxels.len(), 3);
        // Frame 2: voxel 3, the newest; the least observed of the older ones goes.
        model.add(&[at(3.0)], 2, &config);
        let mut kept: Vec<i64> = model
            .voxels
            .values()
            .map(|v| (v.sum.x / f64::from(v.count)).floor() as i64)
            .collect();
        kept.sort_unstable();
        assert_eq!(kept, [0, 2, 3]);
    }

    #[test]
    fn the_sorting_network_sorts_any_window() {
        // A network that sorts every 0-1 input sorts every input (the 0-1 principle).
        for bits in 0..=u16::MAX {
            let mut values: [f64; 16] = std::array::from_fn(|i| f64::from((bits >> i) & 1));
            sort16(&mut values);
            assert!(values.is_sorted(), "0-1 input {bits:#06x}");
        }
        let mut rng = SplitMix(11);
        for trial in 0..2000 {
            let n = trial % 17;
            let mut values = [f64::INFINITY; 16];
            for v in values.iter_mut().take(n) {
                // Few distinct values, so ties are common.
                *v = 4.0 + (rng.next_u64() % 7) as f64 * 0.01;
            }
            let mut expected = values;
            expected.sort_by(f64::total_cmp);
            sort16(&mut values);
            assert_eq!(
                values.map(f64::to_bits),
                expected.map(f64::to_bits),
                "window of {n}"
            );
        }
    }

    #[test]
    fn a_wandering_grip_counts_as_uncertain_and_a_steady_one_does_not() {
        let axes = [Vector3::x(), Vector3::y(), Vector3::z()];
        let axes = [&axes[0], &axes[1], &axes[2]];
        let here = Point3::new(1.0, 2.0, 0.3);
        let zero = [0.0_f64.to_bits(); 3];
        // Too few estimates to measure a scatter, however far apart.
        let far = here + Vector3::new(1.0, 1.0, 1.0);
        assert_eq!(scatter_m(&[far], &here, axes).map(f64::to_bits), zero);
        // A steady grip.
        let steady = scatter_m(&[here; 9], &here, axes);
        assert!(steady.iter().all(|s| s.abs() < 1e-12), "{steady:?}");
        // Radially 0.2 m back and forth, steady along the axis and vertically.
        let earlier: Vec<Point3<f64>> = (0..9)
            .map(|i| here + Vector3::x() * if i % 2 == 0 { 0.2 } else { -0.2 })
            .collect();
        let [radial, axial, vertical] = scatter_m(&earlier, &(here - Vector3::x() * 0.2), axes);
        // Ten points, five at each side of the mean: a sample deviation of 0.2 * sqrt(10 / 9).
        assert!(
            (radial - 0.2 * (10.0_f64 / 9.0).sqrt()).abs() < 1e-12,
            "{radial}"
        );
        assert!(axial.abs() < 1e-12 && vertical.abs() < 1e-12);
    }

    /// Share of `p`'s two-mode error (as [`axial_two_modes`] describes it) within `w`, by
    /// sampling: 200 000 draws of a fixed generator.
    fn sampled_share_within(p: f64, offset_m: f64, spread_m: f64, w: f64) -> f64 {
        let mut state = 0x9e37_79b9_7f4a_7c15_u64;
        let mut uniform = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let n = 200_000;
        let mut within = 0;
        for _ in 0..n {
            // Box-Muller.
            let (u1, u2) = (uniform().max(1e-300), uniform());
            let z = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
            let centre = if uniform() < p {
                -2.0 * (1.0 - p) * offset_m
            } else {
                2.0 * p * offset_m
            };
            within += usize::from((centre + spread_m * z).abs() <= w);
        }
        within as f64 / f64::from(n)
    }

    #[test]
    fn the_axial_sigma_holds_68_percent_of_an_error_with_two_modes() {
        // No doubt about the large end: a normal error, its sigma the spread.
        assert_eq!(
            axial_two_modes(0.0, 0.12, 0.04).to_bits(),
            0.04_f64.to_bits()
        );
        assert_eq!(
            axial_two_modes(0.3, 0.0, 0.04).to_bits(),
            0.04_f64.to_bits()
        );
        // The gate's figure is the half-width's spread without doubt, and with an even chance
        // the offset and what else there is.
        assert!((axial_gate_m(0.0, 0.12, 0.03, 0.0016) - 0.05).abs() < 1e-12);
        assert!((axial_gate_m(0.5, 0.12, 0.03, 0.0025) - 0.13).abs() < 1e-12);
        for (p, offset, spread) in [
            (0.01, 0.12, 0.04),
            (0.05, 0.12, 0.04),
            (0.2, 0.12, 0.045),
            (0.5, 0.12, 0.03),
            (0.9, 0.15, 0.02),
        ] {
            let sigma = axial_two_modes(p, offset, spread);
            // The mixture's root mean square.
            let rms = (spread * spread + 4.0 * p * (1.0 - p) * offset * offset).sqrt();
            // The half-width holds 68.27 % of the draws (sampling error about 0.1 %).
            let share = sampled_share_within(p, offset, spread, sigma);
            assert!(
                (share - ONE_SIGMA_SHARE).abs() < 0.005,
                "{p}: {share} within {sigma}"
            );
            // Never under the spread of a mode; under the root mean square while the doubt is
            // small (an even chance of an offset much larger than the spread puts most errors
            // near the offset, and the half-width past it).
            assert!(sigma >= spread * 0.99, "{p}: {sigma} {spread}");
            assert!(p > 0.25 || sigma <= rms, "{p}: {sigma} {rms}");
        }
        // A few per cent of doubt adds centimetres to the root mean square, millimetres to
        // the half-width.
        let sigma = axial_two_modes(0.03, 0.12, 0.04);
        let rms = (0.04_f64.powi(2) + 4.0 * 0.03 * 0.97 * 0.12_f64.powi(2)).sqrt();
        assert!(sigma < 0.045 && rms > 0.055, "{sigma} {rms}");
        // An even chance: the error is the offset to either side.
        let sigma = axial_two_modes(0.5, 0.12, 0.01);
        assert!((sigma - 0.12).abs() < 0.01, "{sigma}");
    }

    #[test]
    fn probability_falls_with_uncertainty() {
        let g = Grapple::default();
        let sure = grasp_probability(&g, 0.15, [0.01, 0.01, 0.01, 0.01]);
        let unsure = grasp_probability(&g, 0.15, [0.5, 0.3, 0.3, 0.3]);
        assert!((sure - 1.0).abs() < 1e-12, "{sure}");
        assert!(unsure < 0.6, "{unsure}");
    }
}

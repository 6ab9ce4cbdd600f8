//! Bundle grips: one grip around two or more adjacent, near-parallel logs (the paper's future
//! work, "grip several logs at once"; issue 8).
//!
//! Input: the fused method's candidates with a seasoned whole-log model (a truncated cone) and
//! one-sigma errors, this frame's or remembered. Two logs are *adjacent* when their axes are
//! near-parallel, lie side by side (the gap between their surfaces, across the axes, is small),
//! rest in the same layer (axis heights close) and overlap along the axis by at least
//! [`BundleConfig::min_overlap_m`]. A bundle is a chain of adjacent logs in lateral order, up to
//! [`BundleConfig::max_logs`].
//!
//! Placement: the grapple's centre goes above the bundle's combined centre of gravity (the
//! volume-weighted mean of the members' frustum centroids; one wood density), its z axis along
//! the members' mean axis, at the bundle's top surface or lower (a single log's grip point is
//! on its top surface; a pair of thick logs fits the arms only when the grapple closes deeper,
//! as long as every top stays under the jaws' upper limit `H/2`): the depth that gives the
//! highest probability. The bundle is graspable when every member's cross-section centre at the
//! grip station lies in the graspable range `P_in` (METHOD.md) and the station lies on every
//! member. A known log lying on the bundle between the open arms forbids it.
//!
//! Probability: the share of fixed normal samples of every member's centre errors (its own
//! radial and vertical sigma, independent between members) and of the axis angles for which
//! every member stays in `P_in`. A bundle is proposed only above
//! [`BundleConfig::min_grasp_probability`].
//!
//! What it does not know: the crane's payload (two 4 m cedar logs of 30 cm weigh about 300 kg;
//! the loader lifts more), and logs that the segmenter merged into one instance (a "bundle" the
//! method cannot tell from a thick log).

use loggrip_common::graspable::{self, CrossSection, Frustum, Grapple};
use nalgebra::{Point3, Unit, Vector3};

use super::GripEstimate;
use super::ground::SplitMix;
use crate::track::TrackId;

/// When logs count as one bundle.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BundleConfig {
    /// Most logs in one bundle.
    pub max_logs: usize,
    /// Largest gap between neighbouring surfaces across the axes (m); a small negative gap is
    /// the members' model error.
    pub max_gap_m: f64,
    /// Largest angle between neighbouring axes (rad).
    pub max_angle_rad: f64,
    /// Largest difference between neighbouring axis heights (m): the same layer.
    pub max_layer_step_m: f64,
    /// Smallest overlap of neighbours along the axis (m).
    pub min_overlap_m: f64,
    /// Lowest grasp probability of a proposed bundle.
    pub min_grasp_probability: f64,
    /// Frames a log's model is remembered as a partner (a static log's model stays valid; a log
    /// lifted meanwhile is forgotten when a frame sees through it, or after this many frames).
    pub memory_frames: u64,
}

impl Default for BundleConfig {
    fn default() -> Self {
        Self {
            max_logs: 3,
            max_gap_m: 0.08,
            max_angle_rad: 0.12,
            max_layer_step_m: 0.1,
            min_overlap_m: 1.0,
            min_grasp_probability: 0.9,
            memory_frames: 150,
        }
    }
}

/// A grip around several logs.
#[derive(Clone, Debug, PartialEq)]
pub struct BundleEstimate {
    /// The members' tracks, in lateral order.
    pub track_ids: Vec<TrackId>,
    /// The largest member sigma along radial, axial and vertical (m).
    pub sigma_m: [f64; 3],
    /// The grapple's centre: above the bundle's centre of gravity, at its top surface or lower.
    pub grip_point_in_world: Point3<f64>,
    /// The combined centre of gravity.
    pub centre_of_gravity_in_world: Point3<f64>,
    /// The members' mean axis.
    pub axis_in_world: Unit<Vector3<f64>>,
    /// Distance from the camera to the grip point (m).
    pub range_m: f64,
    /// Probability that the grapple closes around every member.
    pub grasp_probability: f64,
    /// Combined volume (m³).
    pub volume_m3: f64,
}

/// A member's model as a frustum.
fn frustum(e: &GripEstimate) -> Option<Frustum> {
    e.log_model.map(|m| m.frustum())
}

/// Volume of a frustum (m³).
fn volume_m3(f: &Frustum) -> f64 {
    let (a, b) = (f.small_radius_m, f.large_radius_m);
    std::f64::consts::PI * f.length_m() / 3.0 * (a * a + a * b + b * b)
}

/// Whether logs `a` and `b` lie side by side in one layer.
fn adjacent(a: &Frustum, b: &Frustum, config: &BundleConfig) -> bool {
    let (Some(ua), Some(ub)) = (a.axis_unit(), b.axis_unit()) else {
        return false;
    };
    let ub = if ua.dot(&ub) < 0.0 { -ub } else { ub };
    if ua.dot(&ub) < config.max_angle_rad.cos() {
        return false;
    }
    // Overlap along a's axis.
    let along = |p: &Point3<f64>| (p - a.small_end).dot(&ua);
    let (b0, b1) = (along(&b.small_end), along(&b.large_end));
    let overlap_m = b0.max(b1).min(a.length_m()) - b0.min(b1).max(0.0);
    if overlap_m < config.min_overlap_m {
        return false;
    }
    // Across, at the middle of the overlap: the horizontal distance between the axes and the
    // height step.
    let mid = f64::midpoint(b0.min(b1).max(0.0), b0.max(b1).min(a.length_m()));
    let on_a = a.small_end + ua * mid;
    let on_b = {
        let t = (on_a - b.small_end).dot(&ub);
        b.small_end + ub * t
    };
    let d = on_b - on_a;
    let across = d - ua * d.dot(&ua);
    let step_m = across.z.abs();
    let lateral_m = across.x.hypot(across.y);
    let gap_m = lateral_m
        - a.radius_at_m(mid.clamp(0.0, a.length_m()))
        - b.radius_at_m(((on_b - b.small_end).dot(&ub)).clamp(0.0, b.length_m()));
    step_m <= config.max_layer_step_m && gap_m <= config.max_gap_m && gap_m >= -0.05
}

/// A fixed standard-normal sample for the bundle probability (Box-Muller on two `SplitMix` draws).
fn normal(seed: u64) -> f64 {
    let mut rng = SplitMix(seed.wrapping_add(0x9E37_79B9_7F4A_7C15));
    let a = ((rng.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
    let b = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
}

/// Samples of the grasp probability.
const SAMPLES: u64 = 128;
/// Steps of the grapple's depth below the bundle's top (m), and how far under the jaws' upper
/// limit a member's top must stay.
const DEPTH_STEP_M: f64 = 0.02;
const DEPTH_MARGIN_M: f64 = 0.03;

/// Places the grapple around `members` (indices into `estimates`, lateral order) and judges it;
/// `None` when a member is unmodelled, the bundle does not fit the grapple, or another known log
/// (`obstacles`) rests on it inside the grapple's opening.
fn place(
    estimates: &[GripEstimate],
    members: &[usize],
    obstacles: &[(TrackId, Frustum)],
    camera_in_world: &Point3<f64>,
    grapple: &Grapple,
) -> Option<BundleEstimate> {
    let logs: Vec<Frustum> = members
        .iter()
        .map(|&i| frustum(&estimates[i]))
        .collect::<Option<_>>()?;
    let first_axis = logs[0].axis_unit()?;
    let mut axis_sum = Vector3::zeros();
    let mut centre = Vector3::zeros();
    let mut volume = 0.0;
    for f in &logs {
        let u = f.axis_unit()?;
        axis_sum += if u.dot(&first_axis) < 0.0 { -u } else { u };
        let v = volume_m3(f);
        centre += f.centroid()?.coords * v;
        volume += v;
    }
    if volume.is_nan() || volume <= 0.0 {
        return None;
    }
    let cog = Point3::from(centre / volume);
    let axis = Unit::try_new(axis_sum, 1e-9)?;
    // First at the centre of gravity, then raised to the top of the bundle there.
    let pose = graspable::world_from_grapple(&cog, &axis)?;
    let mut top_m = f64::NEG_INFINITY;
    for f in &logs {
        let s = graspable::cross_section_in_grapple(&pose, f)?;
        top_m = top_m.max(s.centre_in_grapple.y + s.radius_m);
    }
    let up = pose.rotation * Vector3::y();
    let grip = cog + up * top_m;
    let pose = graspable::world_from_grapple(&grip, &axis)?;
    let half_w = grapple.arm_width_m / 2.0;
    let mut sections = Vec::with_capacity(logs.len());
    for (f, &i) in logs.iter().zip(members) {
        let s = graspable::cross_section_in_grapple(&pose, f)?;
        // The station must lie on the log, give or take half the arm width.
        let u = f.axis_unit()?;
        let station = pose * s.centre_in_grapple;
        let t = (station - f.small_end).dot(&u);
        if t < -half_w || t > f.length_m() + half_w {
            return None;
        }
        let sigma = estimates[i].sigma_m?;
        sections.push((s, sigma));
    }
    if blocked(&pose, &sections, estimates, members, obstacles, grapple) {
        return None;
    }
    // The grapple may close lower than the bundle's top, as long as every member's top stays
    // under the jaws' upper limit (D: y < H/2): the depth of the most probable placement, the
    // shallowest of equals. The nominal placement must hold every member, and the samples
    // decide the probability.
    // Per sample, per member: its four normal draws (radial, vertical, roll, yaw), drawn once
    // for every depth.
    let draws: Vec<[f64; 4]> = (0..SAMPLES)
        .flat_map(|k| {
            (0..sections.len() as u64)
                .map(move |m| std::array::from_fn(|j| normal(k * 64 + m * 4 + j as u64)))
        })
        .collect();
    let all_in = |depth_m: f64, k: u64, perturb: bool| {
        sections.iter().enumerate().all(|(m, (s, sigma))| {
            let row = &draws[k as usize * sections.len() + m];
            let n = |j: usize| if perturb { row[j] } else { 0.0 };
            let x = s.centre_in_grapple.x + sigma[0] * n(0);
            let y = s.centre_in_grapple.y + depth_m + sigma[2] * n(1);
            // Angle errors: the sigmas across over the half length along which they act.
            let roll = s.roll_error_rad + n(2) * sigma[2] / 2.0;
            let yaw = s.yaw_error_rad + n(3) * sigma[0] / 2.0;
            grapple.conditions(x, y, roll, yaw).all()
        })
    };
    let deepest_m = (grapple.max_grip_height_m / 2.0 - DEPTH_MARGIN_M).max(0.0);
    let mut best: Option<(f64, usize)> = None;
    let steps = (deepest_m / DEPTH_STEP_M).floor() as usize;
    for step in 0..=steps {
        let depth_m = step as f64 * DEPTH_STEP_M;
        if !all_in(depth_m, 0, false) {
            continue;
        }
        let hits = (0..SAMPLES).filter(|&k| all_in(depth_m, k, true)).count();
        if best.is_none_or(|(_, h)| hits > h) {
            best = Some((depth_m, hits));
        }
    }
    let (depth_m, hits) = best?;
    let grip = grip - up * depth_m;
    let grasp_probability = hits as f64 / SAMPLES as f64;
    let mut sigma_m = [0.0f64; 3];
    for (_, s) in &sections {
        for (acc, v) in sigma_m.iter_mut().zip(s) {
            *acc = acc.max(*v);
        }
    }
    Some(BundleEstimate {
        sigma_m,
        track_ids: members
            .iter()
            .map(|&i| estimates[i].track_id)
            .collect::<Option<_>>()?,
        grip_point_in_world: grip,
        centre_of_gravity_in_world: cog,
        axis_in_world: axis,
        range_m: (grip - camera_in_world).norm(),
        grasp_probability,
        volume_m3: volume,
    })
}

/// Whether a known log other than the members (`obstacles`) lies on the bundle between the open
/// arms: it would be in the way (or lifted too); the top layer goes first.
fn blocked(
    pose: &nalgebra::Isometry3<f64>,
    sections: &[(CrossSection, [f64; 3])],
    estimates: &[GripEstimate],
    members: &[usize],
    obstacles: &[(TrackId, Frustum)],
    grapple: &Grapple,
) -> bool {
    let member_tracks: Vec<Option<TrackId>> =
        members.iter().map(|&i| estimates[i].track_id).collect();
    let highest_m = sections
        .iter()
        .map(|(s, _)| s.centre_in_grapple.y)
        .fold(f64::NEG_INFINITY, f64::max);
    for (track, f) in obstacles {
        if member_tracks.contains(&Some(*track)) {
            continue;
        }
        let Some(s) = graspable::cross_section_in_grapple(pose, f) else {
            continue;
        };
        let on = s.station_on_log
            && s.centre_in_grapple.x.abs() < grapple.max_opening_m / 2.0 + s.radius_m;
        if on && s.centre_in_grapple.y > highest_m + 0.05 {
            return true;
        }
    }
    false
}

/// Every bundle of `estimates` (the candidates `eligible` says may join one) that fits the
/// grapple and has no other log of `obstacles` lying on it, most logs first, then by grasp
/// probability.
pub fn find_bundles(
    estimates: &[GripEstimate],
    eligible: &dyn Fn(&GripEstimate) -> bool,
    obstacles: &[(TrackId, Frustum)],
    camera_in_world: &Point3<f64>,
    grapple: &Grapple,
    config: &BundleConfig,
) -> Vec<BundleEstimate> {
    let pool: Vec<(usize, Frustum)> = estimates
        .iter()
        .enumerate()
        .filter(|(_, e)| e.candidate && e.track_id.is_some() && eligible(e))
        .filter_map(|(i, e)| Some((i, frustum(e)?)))
        .collect();
    if pool.len() < 2 || config.max_logs < 2 {
        return Vec::new();
    }
    // Lateral order: along the horizontal perpendicular of the first log's axis.
    let Some(u) = pool[0].1.axis_unit() else {
        return Vec::new();
    };
    let across = Vector3::new(-u.y, u.x, 0.0);
    let lateral = |f: &Frustum| f.centroid().map_or(0.0, |c| c.coords.dot(&across));
    let mut order: Vec<usize> = (0..pool.len()).collect();
    order.sort_by(|&a, &b| lateral(&pool[a].1).total_cmp(&lateral(&pool[b].1)));

    // Chains of adjacent logs: start at each log and extend to the next adjacent one in
    // lateral order.
    let mut found = Vec::new();
    for (start, &first) in order.iter().enumerate() {
        let mut chain = vec![first];
        for &next in &order[start + 1..] {
            if chain.len() == config.max_logs {
                break;
            }
            let last = *chain.last().unwrap_or(&first);
            if !adjacent(&pool[last].1, &pool[next].1, config) {
                continue;
            }
            chain.push(next);
            let members: Vec<usize> = chain.iter().map(|&k| pool[k].0).collect();
            if let Some(b) = place(estimates, &members, obstacles, camera_in_world, grapple) {
                found.push(b);
            }
        }
    }
    found.sort_by(|a, b| {
        b.track_ids
            .len()
            .cmp(&a.track_ids.len())
            .then(b.grasp_probability.total_cmp(&a.grasp_probability))
    });
    found
}

/// The bundle to grip instead of the single log of track `proposed`: the one with the most
/// logs (then the highest probability) that contains it, is in the working range and is certain
/// enough.
pub fn bundle_for(
    bundles: &[BundleEstimate],
    proposed: TrackId,
    in_range: &dyn Fn(f64) -> bool,
    config: &BundleConfig,
) -> Option<usize> {
    bundles.iter().position(|b| {
        b.track_ids.contains(&proposed)
            && in_range(b.range_m)
            && b.grasp_probability >= config.min_grasp_probability
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grip::fused::LogModel;
    use crate::grip::tests::estimate;

    /// A certain candidate of a level log along x, centre (`y_m` across), radius `r_m`.
    fn log(index: usize, y_m: f64, r_m: f64, length_m: f64) -> GripEstimate {
        let mut e = estimate(index, 4.0, true);
        e.log_model = Some(LogModel {
            small_end: Point3::new(3.0, y_m, r_m),
            large_end: Point3::new(3.0 + length_m, y_m, r_m),
            small_radius_m: r_m,
            large_radius_m: r_m,
            ends_seen: [true, true],
        });
        e.sigma_m = Some([0.02, 0.05, 0.01]);
        e.grasp_probability = Some(1.0);
        e
    }

    fn find(estimates: &[GripEstimate]) -> Vec<BundleEstimate> {
        find_bundles(
            estimates,
            &|_| true,
            &[],
            &Point3::new(0.0, 0.0, 2.0),
            &Grapple::default(),
            &BundleConfig::default(),
        )
    }

    #[test]
    fn two_touching_logs_make_a_bundle_at_their_combined_centre_of_gravity() {
        // 30 cm and 24 cm logs touching side by side.
        let estimates = [log(0, 0.0, 0.15, 4.0), log(1, 0.27, 0.12, 4.0)];
        let bundles = find(&estimates);
        assert_eq!(bundles.len(), 1, "{bundles:?}");
        let b = &bundles[0];
        assert_eq!(b.track_ids, vec![TrackId(0), TrackId(1)]);
        assert!(b.grasp_probability >= 0.9, "{}", b.grasp_probability);
        // Volume-weighted: 0.15² against 0.12² of cross-section.
        let (v0, v1) = (0.15f64.powi(2), 0.12f64.powi(2));
        let y = (0.0 * v0 + 0.27 * v1) / (v0 + v1);
        let cog = b.centre_of_gravity_in_world;
        assert!(
            (cog.x - 5.0).abs() < 1e-9 && (cog.y - y).abs() < 1e-9,
            "{cog}"
        );
        // The grapple's centre sits on the top of the thicker log above the CoG.
        let grip = b.grip_point_in_world;
        assert!((grip.y - y).abs() < 1e-9, "{grip}");
        assert!((grip.z - 0.30).abs() < 1e-9, "{grip}");
    }

    #[test]
    fn logs_apart_crossed_stacked_or_too_many_make_no_bundle() {
        // 40 cm apart surface to surface.
        assert!(find(&[log(0, 0.0, 0.15, 4.0), log(1, 0.7, 0.15, 4.0)]).is_empty());
        // Crossed.
        let mut crossed = log(1, 0.3, 0.15, 4.0);
        let m = crossed.log_model.as_mut().expect("model");
        m.small_end = Point3::new(5.0, -1.7, 0.15);
        m.large_end = Point3::new(5.0, 2.3, 0.15);
        assert!(find(&[log(0, 0.0, 0.15, 4.0), crossed]).is_empty());
        // End to end: no overlap along the axis.
        let mut behind = log(1, 0.0, 0.15, 4.0);
        let m = behind.log_model.as_mut().expect("model");
        m.small_end.x += 4.2;
        m.large_end.x += 4.2;
        assert!(find(&[log(0, 0.0, 0.15, 4.0), behind]).is_empty());
        // Two 40 cm logs fit when the grapple closes a little deeper than their tops; two 70 cm
        // logs are wider than the arms reach at any depth.
        let deep = find(&[log(0, 0.0, 0.2, 4.0), log(1, 0.4, 0.2, 4.0)]);
        assert_eq!(deep.len(), 1);
        assert!(deep[0].grip_point_in_world.z < 0.4 - 0.01, "{deep:?}");
        assert!(find(&[log(0, 0.0, 0.35, 4.0), log(1, 0.7, 0.35, 4.0)]).is_empty());
        // Three 40 cm logs side by side: only the pairs fit (the outer centres are beyond the
        // arms' reach at any depth).
        let three = [
            log(0, 0.0, 0.2, 4.0),
            log(1, 0.4, 0.2, 4.0),
            log(2, 0.8, 0.2, 4.0),
        ];
        let bundles = find(&three);
        assert_eq!(bundles.len(), 2, "{bundles:?}");
        assert!(
            bundles.iter().all(|b| b.track_ids.len() == 2),
            "{bundles:?}"
        );
        // Three thin logs fit at once, and come first.
        let thin = [
            log(0, 0.0, 0.09, 4.0),
            log(1, 0.18, 0.09, 4.0),
            log(2, 0.36, 0.09, 4.0),
        ];
        let bundles = find(&thin);
        assert_eq!(bundles[0].track_ids.len(), 3, "{bundles:?}");
    }

    #[test]
    fn uncertain_members_lower_the_probability_and_the_proposal_needs_the_proposed_log() {
        let mut a = log(0, 0.0, 0.15, 4.0);
        let mut b = log(1, 0.3, 0.15, 4.0);
        a.sigma_m = Some([0.15, 0.2, 0.1]);
        b.sigma_m = Some([0.15, 0.2, 0.1]);
        let bundles = find(&[a, b]);
        assert_eq!(bundles.len(), 1);
        assert!(bundles[0].grasp_probability < 0.9, "{bundles:?}");
        let config = BundleConfig::default();
        assert_eq!(bundle_for(&bundles, TrackId(0), &|_| true, &config), None);
        let sure = find(&[log(0, 0.0, 0.15, 4.0), log(1, 0.3, 0.15, 4.0)]);
        assert_eq!(bundle_for(&sure, TrackId(1), &|_| true, &config), Some(0));
        assert_eq!(bundle_for(&sure, TrackId(2), &|_| true, &config), None);
        assert_eq!(bundle_for(&sure, TrackId(1), &|_| false, &config), None);
        // A log resting on the pair, between the arms, forbids the bundle.
        let pair = [log(0, 0.0, 0.15, 4.0), log(1, 0.3, 0.15, 4.0)];
        let top = frustum(&log(2, 0.15, 0.15, 4.0)).map(|mut f| {
            f.small_end.z += 0.26;
            f.large_end.z += 0.26;
            f
        });
        let obstacles = [(TrackId(2), top.expect("frustum"))];
        let blocked = find_bundles(
            &pair,
            &|_| true,
            &obstacles,
            &Point3::new(0.0, 0.0, 2.0),
            &Grapple::default(),
            &BundleConfig::default(),
        );
        assert!(blocked.is_empty(), "{blocked:?}");
    }
}

//! Frame sources: the [`FrameSource`] trait the pipeline reads from, the live simulator
//! ([`SimSource`]), and [`open_source`], which turns a source spec into one of them.
//!
//! A spec is `sim:sparse`, `sim:dense`, `sim:unorganized`, `sim:FILE.toml` / `sim:FILE.json`
//! (a scenario file), or a directory holding a recording (format v1, `docs/recording.md`),
//! read by [`crate::recording::RecordingSource`].

use std::path::{Path, PathBuf};

use nalgebra::Isometry3;

use super::crane::{GraspTest, GripReport, GripTarget, execute_grip};
use super::parallel::default_threads;
use super::render::{RenderBuffers, Renderer, Scene, frame_seed};
use super::scenario::{Resolution, Scenario, ScenarioError};
use super::stereo::measure_depth;
use super::texture::Textures;
use super::trajectory::{RoutePath, Trajectory};
use super::world::World;
use crate::frame::{CameraIntrinsics, Frame, FrameTruth, LogTruth};

/// Where frames come from: the simulator or a recording. Object safe; sources are `Send` so
/// the pipeline can read them on its own thread.
pub trait FrameSource: Send {
    /// The camera's intrinsics (the same for every frame).
    fn intrinsics(&self) -> CameraIntrinsics;
    /// The next frame, `None` at the end, `Some(Err(..))` for a frame that could not be read
    /// (the source can go on after an error).
    fn next_frame(&mut self) -> Option<Result<Frame, SourceError>>;
    /// The logs currently in the world, when the source knows them (sorted by id).
    fn logs_truth(&self) -> Option<Vec<LogTruth>>;
    /// Nominal frame rate.
    fn frame_rate_hz(&self) -> f64;
    /// Frames in the source, when known.
    fn len_hint(&self) -> Option<u64>;
    /// The crane hook: grip at `target`; sources that are not a live world answer `None`.
    fn execute_grip(&mut self, _target: &GripTarget) -> Option<GripReport> {
        None
    }
}

/// Why a source could not be opened or a frame could not be read. Every variant names the
/// file and, where there is one, the line.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error(
        "unknown source `{spec}`: expected sim:sparse, sim:dense, sim:unorganized, sim:FILE.toml, \
         sim:FILE.json, mcap:FILE (a ROS 2 bag), ros2: (live ROS 2 topics over Zenoh) or a \
         recording directory"
    )]
    UnknownSpec { spec: String },
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    #[error("{}: missing (required by loggrip-recording/1)", path.display())]
    MissingFile { path: PathBuf },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}:{line}: {message}", path.display())]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{}:{line}: {}: {message}", list.display(), image.display())]
    Image {
        list: PathBuf,
        line: usize,
        image: PathBuf,
        message: String,
    },
    #[error(
        "{}:{line}: {}: image is {found_w}x{found_h}, camera.json says {expected_w}x{expected_h}",
        list.display(),
        image.display()
    )]
    WrongSize {
        list: PathBuf,
        line: usize,
        image: PathBuf,
        found_w: u32,
        found_h: u32,
        expected_w: u32,
        expected_h: u32,
    },
    #[error("{}: {detail}", dir.display())]
    NoFrames { dir: PathBuf, detail: String },
    #[error("source `{spec}`: {detail}")]
    BadSpec { spec: String, detail: String },
    /// A message stream (an MCAP bag, ROS 2 topics) could not be read or assembled into frames.
    #[error("{}: {detail}", path.display())]
    Stream { path: PathBuf, detail: String },
}

/// Options for [`open_source`] and [`SimSource::new`]; `None` = the scenario's own value.
#[derive(Clone, Debug, Default)]
pub struct SourceOptions {
    /// Overrides the scenario's seed.
    pub seed: Option<u64>,
    /// Stops after this many frames.
    pub frames: Option<u64>,
    /// Overrides the scenario's camera resolution.
    pub resolution: Option<Resolution>,
    /// Render threads (default: the machine's cores, at most 8).
    pub threads: Option<usize>,
}

/// Opens `spec` (see the module docs).
pub fn open_source(
    spec: &str,
    options: &SourceOptions,
) -> Result<Box<dyn FrameSource>, SourceError> {
    if let Some(text) = spec.strip_prefix("mcap:") {
        let ros2 = crate::ros2::spec::Ros2Spec::parse(spec, text, true)?;
        let file = ros2.file.clone().unwrap_or_default();
        let source =
            crate::ros2::bag::McapSource::open(&file, ros2.assemble, ros2.truth.as_deref())?;
        return Ok(Box::new(source));
    }
    if let Some(text) = spec.strip_prefix("ros2:") {
        let ros2 = crate::ros2::spec::Ros2Spec::parse(spec, text, false)?;
        return Ok(Box::new(crate::ros2::live::Ros2Source::open(&ros2)?));
    }
    if let Some(name) = spec.strip_prefix("sim:") {
        let scenario = Scenario::load(name)?;
        return Ok(Box::new(SimSource::new(scenario, options)));
    }
    let dir = Path::new(spec);
    if dir.is_dir() {
        let mut source = crate::recording::RecordingSource::open(dir)?;
        if let Some(n) = options.frames {
            source.truncate(n);
        }
        return Ok(Box::new(source));
    }
    Err(SourceError::UnknownSpec {
        spec: spec.to_owned(),
    })
}

/// ZED2i-like rectified intrinsics (approximate factory calibration): HD720 f = 530 px, 2K
/// (2208x1242) f = 1060 px, principal point at the image centre.
pub fn zed2i_intrinsics(resolution: Resolution) -> CameraIntrinsics {
    match resolution {
        Resolution::Hd720 => CameraIntrinsics {
            width: 1280,
            height: 720,
            fx: 530.0,
            fy: 530.0,
            cx: 640.0,
            cy: 360.0,
        },
        Resolution::Hd2k => CameraIntrinsics {
            width: 2208,
            height: 1242,
            fx: 1060.0,
            fy: 1060.0,
            cx: 1104.0,
            cy: 621.0,
        },
    }
}

/// One simulated frame with everything the simulator knows about it.
#[derive(Clone, Debug)]
pub struct SimFrame {
    /// The frame as the pipeline sees it (measured depth, SLAM pose, truth attached).
    pub frame: Frame,
    /// True depth along the optical axis (m), `0` = sky.
    pub depth_true_m: Vec<f32>,
    /// The true camera pose (also in `frame.truth`).
    pub world_from_camera_true: Isometry3<f64>,
}

/// The live simulator as a frame source.
pub struct SimSource {
    scenario: Scenario,
    seed: u64,
    intrinsics: CameraIntrinsics,
    world: World,
    scene: Scene,
    trajectory: Trajectory,
    renderer: Renderer,
    buffers: RenderBuffers,
    next: u64,
    frames: u64,
}

impl SimSource {
    /// Builds the world, the drive and the renderer of `scenario`.
    pub fn new(scenario: Scenario, options: &SourceOptions) -> Self {
        let seed = options.seed.unwrap_or(scenario.seed);
        let resolution = options.resolution.unwrap_or(scenario.camera.resolution);
        let intrinsics = zed2i_intrinsics(resolution);
        let route = RoutePath::new(&scenario.route);
        let world = World::build(&scenario, &route, seed);
        let scene = Scene::new(&world);
        let trajectory = Trajectory::new(&scenario, &route, &world.ground, seed);
        let renderer = Renderer::new(
            Textures::new(seed),
            options.threads.unwrap_or_else(default_threads),
        );
        let frames = options
            .frames
            .map_or(scenario.frames, |n| n.min(scenario.frames));
        Self {
            scenario,
            seed,
            intrinsics,
            world,
            scene,
            trajectory,
            renderer,
            buffers: RenderBuffers::default(),
            next: 0,
            frames,
        }
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    pub fn trajectory(&self) -> &Trajectory {
        &self.trajectory
    }

    /// Frames this source will produce.
    pub fn frame_count(&self) -> u64 {
        self.frames
    }

    /// Renders frame `index` (any order; `None` past the end) with the world as it is now.
    pub fn render_frame(&mut self, index: u64) -> Option<SimFrame> {
        let i = usize::try_from(index).ok()?;
        if index >= self.frames {
            return None;
        }
        let true_pose = *self.trajectory.world_from_camera_true.get(i)?;
        let slam_pose = *self.trajectory.world_from_camera_slam.get(i)?;
        if self.scene.version != self.world.version {
            self.scene = Scene::new(&self.world);
        }
        let fseed = frame_seed(self.seed, index);
        self.renderer.render(
            &self.world,
            &self.scene,
            &self.intrinsics,
            &true_pose,
            fseed,
            &mut self.buffers,
        );
        let mut depth_m = vec![0.0f32; self.intrinsics.pixel_count()];
        measure_depth(
            &self.scenario.stereo,
            &self.intrinsics,
            &self.buffers.depth_true_m,
            &self.buffers.matchability,
            self.renderer.textures(),
            fseed,
            self.renderer.threads,
            &mut depth_m,
        );
        // The frame takes the rendered buffers instead of copies (about 8 MB per 720p frame
        // that need not be copied); the next render allocates new ones, and `matchability`,
        // which the frame does not carry, is reused.
        let frame = Frame {
            index,
            stamp_s: self.trajectory.stamps_s[i],
            intrinsics: self.intrinsics,
            rgb: std::mem::take(&mut self.buffers.rgb),
            depth_m,
            world_from_camera: slam_pose,
            truth: Some(FrameTruth {
                instance_mask: Some(std::mem::take(&mut self.buffers.mask)),
                world_from_camera: Some(true_pose),
            }),
        };
        Some(SimFrame {
            frame,
            depth_true_m: std::mem::take(&mut self.buffers.depth_true_m),
            world_from_camera_true: true_pose,
        })
    }

    /// The crane hook with an explicit graspable-range test.
    pub fn execute_grip_with(&mut self, target: &GripTarget, test: GraspTest) -> GripReport {
        execute_grip(&mut self.world, target, test)
    }
}

impl FrameSource for SimSource {
    fn intrinsics(&self) -> CameraIntrinsics {
        self.intrinsics
    }

    fn next_frame(&mut self) -> Option<Result<Frame, SourceError>> {
        let f = self.render_frame(self.next)?;
        self.next += 1;
        Some(Ok(f.frame))
    }

    fn logs_truth(&self) -> Option<Vec<LogTruth>> {
        Some(self.world.logs_truth())
    }

    fn frame_rate_hz(&self) -> f64 {
        self.scenario.frame_rate_hz()
    }

    fn len_hint(&self) -> Option<u64> {
        Some(self.frames)
    }

    fn execute_grip(&mut self, target: &GripTarget) -> Option<GripReport> {
        Some(execute_grip(
            &mut self.world,
            target,
            super::crane::default_grasp_test,
        ))
    }
}

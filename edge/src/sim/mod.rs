//! The simulator: the paper's three field experiments as a synthetic world seen by a ZED2i-like
//! stereo camera on a loader's upper body. It is the edge's default frame source, the data
//! behind the published accuracy figures, and the renderer for segmentation training data.
//!
//! Data path of one frame:
//!
//! ```text
//! Scenario (+ seed) ──► World (ground, road, logs, trees, sun) ──► Scene (objects + sun shadow map)
//!        │                                                         │
//!        └──► Trajectory (route, speed, camera mount, SLAM drift)  │
//!                     │ true pose                                  ▼
//!                     └─────────────────────────────► render: RGB, true depth, mask, matchability
//!                                                                  │
//!                                 stereo model (noise, holes, flying pixels, range) ──► Frame
//! ```
//!
//! - [`scenario`]: the built-in `sparse` / `dense` / `unorganized` experiments and scenario
//!   files (TOML/JSON overriding a built-in).
//! - [`world`]: ground heightfield, gravel road, logs as truncated cones, standing trees.
//! - [`trajectory`]: the loader's drive with the upper body turned 90 degrees to the direction
//!   of travel, and a SLAM-like pose whose error grows with distance.
//! - [`render`]: the ray caster (screen-space rectangles, analytic cones, sun shadow map).
//! - [`stereo`]: the depth error model, one parameter struct with documented defaults.
//! - [`crane`]: the crane hook (grip at a target, remove the log if it is in the graspable range).
//! - [`source`]: [`FrameSource`] (what the pipeline reads), [`SimSource`], [`open_source`].
//! - [`cli`]: `loggrip-edge sim export | render`.
//!
//! Determinism: every random choice comes from a `ChaCha` RNG or a hash seeded by (seed, purpose,
//! frame index, band); nothing depends on time, thread count or hash-map order, so the same
//! scenario and seed give byte-identical exports. What the simulator does not model is listed
//! in `docs/simulator.md`.

pub mod cli;
pub mod crane;
pub mod geometry;
pub mod parallel;
pub mod render;
pub mod scenario;
pub mod source;
pub mod stereo;
pub mod texture;
pub mod trajectory;
pub mod world;

pub use crane::{GraspTest, GripOutcome, GripReport, GripTarget};
pub use scenario::{Resolution, Scenario};
pub use source::{
    FrameSource, SimFrame, SimSource, SourceError, SourceOptions, open_source, zed2i_intrinsics,
};
pub use stereo::StereoParams;

//! Scenarios: the paper's three field experiments (`sparse`, `dense`, `unorganized`) as data,
//! and scenario files (TOML or JSON) that start from a built-in one and override fields.
//!
//! A scenario file is the built-in scenario named by `base` (default `sparse`) deep-merged with
//! the file's tables, so a file only says what differs:
//!
//! ```toml
//! base = "unorganized"
//! name = "unorganized-short"
//! frames = 300
//! duration_s = 80.0
//! distance_m = 38.0
//! [camera]
//! tilt_rad = 0.30
//! ```
//!
//! Every field is documented in `docs/simulator.md`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::stereo::StereoParams;

/// Which side of the direction of travel the upper body (and camera) faces.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    Left,
    Right,
}

/// Camera image size: the ZED's `HD720` or the `ZED2i`'s 2K mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Resolution {
    /// 1280x720.
    Hd720,
    /// 2208x1242.
    Hd2k,
}

/// The stereo camera on the loader's upper body.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraMount {
    /// Downward tilt of the optical axis below horizontal (rad).
    pub tilt_rad: f64,
    /// Height of the optical centre above the ground under the machine (m).
    pub height_m: f64,
    /// The upper body is turned 90 degrees to this side of the direction of travel.
    pub side: Side,
    pub resolution: Resolution,
    /// Amplitude of the machine's slow roll/pitch sway (rad).
    pub sway_rad: f64,
}

impl Default for CameraMount {
    fn default() -> Self {
        Self {
            tilt_rad: 0.35,
            height_m: 2.0,
            side: Side::Left,
            resolution: Resolution::Hd720,
            sway_rad: 0.01,
        }
    }
}

/// The loader's route: a smoothed polyline through waypoints (world x, y in metres), closed
/// (driven round and round) or open (driven forwards, then in reverse, and so on).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Route {
    pub waypoints: Vec<[f64; 2]>,
    pub closed: bool,
    /// Relative speed variation (0 = constant speed, 0.8 = nearly stops now and then).
    #[serde(default = "default_speed_variation")]
    pub speed_variation: f64,
}

fn default_speed_variation() -> f64 {
    0.6
}

/// Log sizes (the paper: 4 m Japanese cedar; diameters not given, about 0.16-0.40 m).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogSizes {
    /// Length range (m), drawn uniformly.
    pub length_m: [f64; 2],
    /// Large-end diameter range (m), drawn uniformly.
    pub large_diameter_m: [f64; 2],
    /// Diameter loss per metre of length (taper, m/m), drawn uniformly.
    pub taper_m_per_m: [f64; 2],
    /// Small-end diameters never fall below this (m).
    pub min_small_diameter_m: f64,
}

impl Default for LogSizes {
    fn default() -> Self {
        Self {
            length_m: [4.0, 4.1],
            large_diameter_m: [0.22, 0.40],
            taper_m_per_m: [0.008, 0.02],
            min_small_diameter_m: 0.16,
        }
    }
}

/// One explicitly placed log (axis end centres in the world frame, metres).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LogSpec {
    pub small_end: [f64; 3],
    pub large_end: [f64; 3],
    pub small_diameter_m: f64,
    pub large_diameter_m: f64,
}

/// How the logs are laid out.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum LogLayout {
    /// Parallel logs spaced apart in a row (the sparse experiment).
    Row {
        count: u16,
        /// Centre of the row (world x, y).
        centre: [f64; 2],
        /// Direction of the log axes from large end to small end (rad from world x).
        axis_yaw_rad: f64,
        /// Distance between neighbouring axes (m).
        spacing_m: f64,
        /// Random position jitter (m) and yaw jitter (rad).
        jitter_m: f64,
        jitter_yaw_rad: f64,
    },
    /// Logs side by side, touching, with an optional second layer in the grooves (the dense
    /// experiment; a stack or a forwarder bed).
    Pile {
        bottom: u16,
        top: u16,
        centre: [f64; 2],
        axis_yaw_rad: f64,
        /// Probability that a log lies the other way round (butt ends alternate in stacks).
        flip_probability: f64,
        /// How far each log's ends stick out or in relative to the pile (m, uniform +-).
        stagger_m: f64,
    },
    /// Logs strewn at random yaw over a rectangle, not overlapping (the unorganized experiment).
    Random {
        count: u16,
        min: [f64; 2],
        max: [f64; 2],
        /// Minimum clearance between log surfaces (m).
        min_gap_m: f64,
    },
    /// Exactly these logs; ids are 1, 2, ... in this order.
    Explicit { logs: Vec<LogSpec> },
}

/// The ground surface.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GroundSpec {
    /// Amplitude of the gentle heightfield (m); 0 = flat.
    pub amplitude_m: f64,
    /// Heightfield lattice spacing (m).
    pub cell_m: f64,
    /// `soil` (a cleared landing) or `forest` (needles, moss, litter).
    pub surface: Surface,
}

/// Ground material away from the road.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Surface {
    Soil,
    Forest,
}

impl Default for GroundSpec {
    fn default() -> Self {
        Self {
            amplitude_m: 0.0,
            cell_m: 2.0,
            surface: Surface::Soil,
        }
    }
}

/// A straight gravel road / strip.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoadSpec {
    pub from: [f64; 2],
    pub to: [f64; 2],
    pub width_m: f64,
}

/// Standing trees (trunk + crown), placed at random.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TreesSpec {
    pub count: u32,
    pub min: [f64; 2],
    pub max: [f64; 2],
    /// No tree closer than this to the route, a log or the road centre line (m).
    pub clearance_m: f64,
}

impl Default for TreesSpec {
    fn default() -> Self {
        Self {
            count: 0,
            min: [-30.0, -30.0],
            max: [30.0, 30.0],
            clearance_m: 3.0,
        }
    }
}

/// The sun (azimuth from world x towards y, elevation above the horizon).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SunSpec {
    pub azimuth_rad: f64,
    pub elevation_rad: f64,
    /// Direct sun relative to sky light (overcast about 0.3, clear sky about 2.5).
    pub strength: f64,
}

impl Default for SunSpec {
    fn default() -> Self {
        Self {
            azimuth_rad: 2.3,
            elevation_rad: 0.8,
            strength: 2.0,
        }
    }
}

/// The SLAM-like pose error (see `docs/simulator.md`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlamSpec {
    /// Translation drift: RMSE over the run as a fraction of the distance travelled
    /// (paper: 0.237 m over 288.231 m = 0.082 %).
    pub drift_fraction: f64,
    /// Heading drift (rad per metre travelled, random sign).
    pub yaw_drift_rad_per_m: f64,
    /// Frame-to-frame tracking jitter, translation (m) and rotation (rad), 1 sigma.
    pub jitter_m: f64,
    pub jitter_rad: f64,
}

impl Default for SlamSpec {
    fn default() -> Self {
        Self {
            drift_fraction: 0.0008,
            yaw_drift_rad_per_m: 0.000_05,
            jitter_m: 0.005,
            jitter_rad: 0.001,
        }
    }
}

/// A complete simulated experiment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    /// Seed of every random choice (placement, sizes, noise); `--seed` overrides it.
    #[serde(default)]
    pub seed: u64,
    pub duration_s: f64,
    pub frames: u64,
    pub distance_m: f64,
    #[serde(default)]
    pub camera: CameraMount,
    pub route: Route,
    pub logs: LogLayout,
    #[serde(default)]
    pub log_sizes: LogSizes,
    #[serde(default)]
    pub ground: GroundSpec,
    #[serde(default)]
    pub road: Option<RoadSpec>,
    #[serde(default)]
    pub trees: TreesSpec,
    #[serde(default)]
    pub sun: SunSpec,
    #[serde(default)]
    pub slam: SlamSpec,
    #[serde(default)]
    pub stereo: StereoParams,
}

/// Why a scenario could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error(
        "unknown scenario `{name}` (built-in: sparse, dense, unorganized; or a .toml/.json file)"
    )]
    Unknown { name: String },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {message}", path.display())]
    Parse { path: PathBuf, message: String },
    #[error("{}: invalid scenario: {message}", path.display())]
    Invalid { path: PathBuf, message: String },
}

/// Names of the built-in scenarios.
pub const BUILT_IN: [&str; 3] = ["sparse", "dense", "unorganized"];

impl Scenario {
    /// A built-in scenario by name.
    pub fn built_in(name: &str) -> Option<Self> {
        match name {
            "sparse" => Some(sparse()),
            "dense" => Some(dense()),
            "unorganized" | "unorganised" => Some(unorganized()),
            _ => None,
        }
    }

    /// A built-in name, or a path to a `.toml` / `.json` scenario file.
    pub fn load(name_or_path: &str) -> Result<Self, ScenarioError> {
        if let Some(s) = Self::built_in(name_or_path) {
            return Ok(s);
        }
        let path = Path::new(name_or_path);
        let is_file_like = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("toml") || e.eq_ignore_ascii_case("json"));
        if !is_file_like && !path.exists() {
            return Err(ScenarioError::Unknown {
                name: name_or_path.to_owned(),
            });
        }
        Self::from_file(path)
    }

    /// Reads a scenario file (TOML, or JSON when the extension is `.json`).
    pub fn from_file(path: &Path) -> Result<Self, ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Io {
            path: path.to_owned(),
            source,
        })?;
        let is_json = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("json"));
        Self::from_text(&text, is_json, path)
    }

    /// Parses scenario text; `path` only names the source in errors.
    pub fn from_text(text: &str, is_json: bool, path: &Path) -> Result<Self, ScenarioError> {
        let parse_err = |message: String| ScenarioError::Parse {
            path: path.to_owned(),
            message,
        };
        let overrides: serde_json::Value = if is_json {
            serde_json::from_str(text).map_err(|e| parse_err(e.to_string()))?
        } else {
            toml::from_str(text).map_err(|e| parse_err(e.to_string()))?
        };
        let serde_json::Value::Object(mut overrides) = overrides else {
            return Err(parse_err("the top level must be a table/object".to_owned()));
        };
        let base_name = match overrides.remove("base") {
            None => "sparse".to_owned(),
            Some(serde_json::Value::String(s)) => s,
            Some(other) => return Err(parse_err(format!("`base` must be a string, not {other}"))),
        };
        let base = Self::built_in(&base_name).ok_or_else(|| ScenarioError::Invalid {
            path: path.to_owned(),
            message: format!("unknown base scenario `{base_name}`"),
        })?;
        let mut merged = serde_json::to_value(&base).map_err(|e| parse_err(e.to_string()))?;
        // A replaced `logs` or `route` table replaces the base one entirely (different kinds
        // have different fields).
        if let serde_json::Value::Object(m) = &mut merged {
            for key in ["logs", "route", "road"] {
                if let Some(v) = overrides.remove(key) {
                    m.insert(key.to_owned(), v);
                }
            }
        }
        merge(&mut merged, serde_json::Value::Object(overrides));
        let scenario: Self =
            serde_json::from_value(merged).map_err(|e| ScenarioError::Invalid {
                path: path.to_owned(),
                message: e.to_string(),
            })?;
        scenario
            .validate()
            .map_err(|message| ScenarioError::Invalid {
                path: path.to_owned(),
                message,
            })?;
        Ok(scenario)
    }

    /// Checks the ranges the simulator relies on.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("duration_s", self.duration_s),
            ("distance_m", self.distance_m),
            ("camera.height_m", self.camera.height_m),
            ("ground.cell_m", self.ground.cell_m),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} must be positive and finite, not {v}"));
            }
        }
        if self.frames == 0 {
            return Err("frames must be at least 1".to_owned());
        }
        if self.route.waypoints.len() < 2 {
            return Err("route.waypoints needs at least 2 points".to_owned());
        }
        if !(0.0..1.0).contains(&self.route.speed_variation) {
            return Err("route.speed_variation must be in 0..1".to_owned());
        }
        if self.sun.elevation_rad <= 0.05 || self.sun.elevation_rad > std::f64::consts::FRAC_PI_2 {
            return Err("sun.elevation_rad must be in 0.05..=pi/2".to_owned());
        }
        let s = &self.log_sizes;
        for (name, r) in [
            ("log_sizes.length_m", s.length_m),
            ("log_sizes.large_diameter_m", s.large_diameter_m),
        ] {
            if !(r[0] > 0.0 && r[1] >= r[0] && r[1].is_finite()) {
                return Err(format!(
                    "{name} must be a range [min, max] with 0 < min <= max"
                ));
            }
        }
        if let LogLayout::Explicit { logs } = &self.logs
            && logs.len() > usize::from(u16::MAX - 1)
        {
            return Err("too many logs".to_owned());
        }
        self.stereo.validate()
    }

    /// Frames per second implied by `frames / duration_s`.
    pub fn frame_rate_hz(&self) -> f64 {
        self.frames as f64 / self.duration_s
    }
}

/// Deep merge: objects merge key by key, everything else is replaced.
fn merge(base: &mut serde_json::Value, over: serde_json::Value) {
    match (base, over) {
        (serde_json::Value::Object(b), serde_json::Value::Object(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

/// Sparse: 5 logs spaced apart on flat ground, large ends towards the loader at the start;
/// 170 s, 2289 frames, 35.154 m driven, tilt 0.504 rad.
pub fn sparse() -> Scenario {
    Scenario {
        name: "sparse".to_owned(),
        seed: 1,
        duration_s: 170.0,
        frames: 2289,
        distance_m: 35.154,
        camera: CameraMount {
            tilt_rad: 0.504,
            ..CameraMount::default()
        },
        // Starts 4.5 m beyond the large ends (at -x), looking along the logs (end-on), then
        // drives counter-clockwise round three sides of the row (upper body turned left).
        route: Route {
            waypoints: vec![
                [-6.5, 3.0],
                [-6.5, -2.0],
                [-4.5, -7.0],
                [0.0, -8.0],
                [4.5, -7.0],
                [7.0, -3.0],
                [7.0, 2.0],
                [5.0, 6.5],
                [0.0, 8.0],
            ],
            closed: false,
            speed_variation: 0.6,
        },
        logs: LogLayout::Row {
            count: 5,
            centre: [0.0, 0.0],
            axis_yaw_rad: 0.0,
            spacing_m: 1.6,
            jitter_m: 0.25,
            jitter_yaw_rad: 0.08,
        },
        log_sizes: LogSizes::default(),
        ground: GroundSpec {
            amplitude_m: 0.0,
            cell_m: 3.0,
            surface: Surface::Soil,
        },
        road: Some(RoadSpec {
            from: [-30.0, -11.0],
            to: [30.0, -11.0],
            width_m: 4.0,
        }),
        trees: TreesSpec {
            count: 25,
            min: [-30.0, -30.0],
            max: [30.0, 30.0],
            clearance_m: 4.0,
        },
        sun: SunSpec::default(),
        slam: SlamSpec::default(),
        stereo: StereoParams::default(),
    }
}

/// Dense: 10 logs side by side, touching (7 below, 3 on top) on flat ground; 59 s, 524 frames,
/// 6.893 m driven along the pile, tilt 0.241 rad.
pub fn dense() -> Scenario {
    Scenario {
        name: "dense".to_owned(),
        seed: 2,
        duration_s: 59.0,
        frames: 524,
        distance_m: 6.893,
        camera: CameraMount {
            tilt_rad: 0.241,
            ..CameraMount::default()
        },
        // Drives along the pile (parallel to the log axes, +x) 3.5 m from its near edge,
        // upper body turned left towards the pile.
        route: Route {
            waypoints: vec![[-3.6, -4.6], [3.6, -4.6]],
            closed: false,
            speed_variation: 0.7,
        },
        logs: LogLayout::Pile {
            bottom: 7,
            top: 3,
            centre: [0.0, 0.0],
            axis_yaw_rad: 0.0,
            flip_probability: 0.3,
            stagger_m: 0.25,
        },
        log_sizes: LogSizes::default(),
        ground: GroundSpec {
            amplitude_m: 0.0,
            cell_m: 3.0,
            surface: Surface::Soil,
        },
        road: Some(RoadSpec {
            from: [-30.0, -6.5],
            to: [30.0, -6.5],
            width_m: 4.0,
        }),
        trees: TreesSpec {
            count: 30,
            min: [-30.0, -25.0],
            max: [30.0, 30.0],
            clearance_m: 4.0,
        },
        sun: SunSpec {
            azimuth_rad: 1.2,
            elevation_rad: 0.9,
            strength: 1.6,
        },
        slam: SlamSpec::default(),
        stereo: StereoParams::default(),
    }
}

/// Unorganized: 16 logs at random on the forest floor among standing trees with a road beside
/// them; 600 s, 2259 frames, 288.231 m driven (about six laps), tilt 0.346 rad.
pub fn unorganized() -> Scenario {
    Scenario {
        name: "unorganized".to_owned(),
        seed: 3,
        duration_s: 600.0,
        frames: 2259,
        distance_m: 288.231,
        camera: CameraMount {
            tilt_rad: 0.346,
            sway_rad: 0.02,
            ..CameraMount::default()
        },
        // A lap round the log area, partly on the road (y = -9).
        route: Route {
            waypoints: vec![
                [-12.0, -9.0],
                [0.0, -9.5],
                [12.0, -9.0],
                [14.0, 0.0],
                [10.0, 9.5],
                [0.0, 11.0],
                [-10.0, 9.5],
                [-14.0, 0.0],
            ],
            closed: true,
            speed_variation: 0.7,
        },
        logs: LogLayout::Random {
            count: 16,
            min: [-8.0, -6.5],
            max: [8.0, 6.5],
            min_gap_m: 0.15,
        },
        log_sizes: LogSizes::default(),
        ground: GroundSpec {
            amplitude_m: 0.18,
            cell_m: 2.5,
            surface: Surface::Forest,
        },
        road: Some(RoadSpec {
            from: [-40.0, -8.8],
            to: [40.0, -7.2],
            width_m: 4.5,
        }),
        trees: TreesSpec {
            count: 70,
            min: [-35.0, -35.0],
            max: [35.0, 35.0],
            clearance_m: 3.0,
        },
        sun: SunSpec {
            azimuth_rad: 3.6,
            elevation_rad: 0.7,
            strength: 2.2,
        },
        slam: SlamSpec::default(),
        stereo: StereoParams::default(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn built_ins_are_valid_and_match_the_paper() {
        for name in BUILT_IN {
            let s = Scenario::built_in(name).unwrap();
            s.validate().unwrap();
        }
        let s = sparse();
        assert_eq!(
            (s.frames, s.camera.tilt_rad, s.distance_m),
            (2289, 0.504, 35.154)
        );
        let d = dense();
        assert_eq!(
            (d.frames, d.camera.tilt_rad, d.distance_m),
            (524, 0.241, 6.893)
        );
        let u = unorganized();
        assert_eq!(
            (u.frames, u.camera.tilt_rad, u.distance_m),
            (2259, 0.346, 288.231)
        );
        assert!((u.duration_s - 600.0).abs() < 1e-12);
    }

    #[test]
    fn toml_file_overrides_a_base() {
        let text = "base = \"dense\"\nname = \"mine\"\nframes = 10\n[camera]\ntilt_rad = 0.3\n";
        let s = Scenario::from_text(text, false, Path::new("x.toml")).unwrap();
        assert_eq!(s.name, "mine");
        assert_eq!(s.frames, 10);
        assert!((s.camera.tilt_rad - 0.3).abs() < 1e-12);
        assert!(
            (s.camera.height_m - 2.0).abs() < 1e-12,
            "untouched fields keep the base"
        );
        assert!(matches!(s.logs, LogLayout::Pile { bottom: 7, .. }));
    }

    #[test]
    fn json_file_with_explicit_logs() {
        let text = r#"{"name": "two", "logs": {"kind": "explicit", "logs": [
            {"small_end": [0, 0, 0.1], "large_end": [4, 0, 0.15],
             "small_diameter_m": 0.2, "large_diameter_m": 0.3}]}}"#;
        let s = Scenario::from_text(text, true, Path::new("x.json")).unwrap();
        assert!(matches!(&s.logs, LogLayout::Explicit { logs } if logs.len() == 1));
    }

    #[test]
    fn bad_files_name_the_problem() {
        let e = Scenario::from_text("frames = \n", false, Path::new("bad.toml")).unwrap_err();
        assert!(e.to_string().starts_with("bad.toml:"), "{e}");
        let e = Scenario::from_text("framez = 3\n", false, Path::new("bad.toml")).unwrap_err();
        assert!(e.to_string().contains("framez"), "{e}");
        let e = Scenario::from_text("frames = 0\n", false, Path::new("bad.toml")).unwrap_err();
        assert!(e.to_string().contains("frames"), "{e}");
        let e = Scenario::from_text("base = \"nope\"\n", false, Path::new("b.toml")).unwrap_err();
        assert!(e.to_string().contains("nope"), "{e}");
        assert!(matches!(
            Scenario::load("no-such-scenario"),
            Err(ScenarioError::Unknown { .. })
        ));
        assert!(matches!(
            Scenario::load("/nonexistent/x.toml"),
            Err(ScenarioError::Io { .. })
        ));
    }
}

//! The options of `--source ros2:...` and `--source mcap:FILE,...`: comma-separated
//! `key=value` pairs after the prefix (for MCAP, after the file).
//!
//! | key | meaning | default |
//! |---|---|---|
//! | `colour`, `depth`, `info`, `pose` | the topics | the ZED ROS 2 wrapper's ([`Topics`]) |
//! | `pose_type` | `pose_stamped` or `odometry`, where the transport does not name the type | `pose_stamped` |
//! | `offset` | the optical centre in the pose's body frame, `x:y:z` metres | `0:0:0` |
//! | `domain` | the ROS domain id (live) | `ROS_DOMAIN_ID`, else 0 |
//! | `connect` | a Zenoh endpoint to connect to (live; repeat for several) | `tcp/127.0.0.1:7447` (the `rmw_zenoh` router) |
//! | `wait` | seconds to wait for the first camera info (live) | 10 |
//! | `truth` | a recording directory with truth files (MCAP) | `FILE.truth/` when it exists |

use std::path::PathBuf;

use super::assemble::{AssembleConfig, PoseType, Topics};
use crate::sim::source::SourceError;

/// Everything a ROS 2 source spec can say.
#[derive(Clone, Debug, PartialEq)]
pub struct Ros2Spec {
    /// The MCAP file (`mcap:`), `None` for live topics.
    pub file: Option<PathBuf>,
    pub assemble: AssembleConfig,
    pub domain: u32,
    pub connect: Vec<String>,
    pub wait_s: f64,
    pub truth: Option<PathBuf>,
}

impl Ros2Spec {
    /// Parses what follows `ros2:` (`file = false`) or `mcap:` (`file = true`).
    pub fn parse(spec: &str, text: &str, file: bool) -> Result<Self, SourceError> {
        let bad = |detail: String| SourceError::BadSpec {
            spec: spec.to_owned(),
            detail,
        };
        let mut parts = text.split(',').filter(|p| !p.is_empty());
        let file = if file {
            Some(PathBuf::from(
                parts
                    .next()
                    .ok_or_else(|| bad("no MCAP file named".into()))?,
            ))
        } else {
            None
        };
        let domain = std::env::var("ROS_DOMAIN_ID")
            .ok()
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or(0);
        let mut out = Self {
            file,
            assemble: AssembleConfig::default(),
            domain,
            connect: Vec::new(),
            wait_s: 10.0,
            truth: None,
        };
        for part in parts {
            let (key, value) = part
                .split_once('=')
                .ok_or_else(|| bad(format!("`{part}` is not KEY=VALUE")))?;
            let topic = |v: &str| {
                if v.starts_with('/') && v.len() > 1 && !v.contains(['*', '$', '?', '#']) {
                    Ok(v.to_owned())
                } else {
                    Err(bad(format!(
                        "{key}: `{v}` is not a ROS 2 topic name (/a/b)"
                    )))
                }
            };
            let t: &mut Topics = &mut out.assemble.topics;
            match key {
                "colour" | "color" => t.colour = topic(value)?,
                "depth" => t.depth = topic(value)?,
                "info" => t.camera_info = topic(value)?,
                "pose" => t.pose = topic(value)?,
                "pose_type" => {
                    out.assemble.pose_type = Some(match value {
                        "pose_stamped" => PoseType::PoseStamped,
                        "odometry" => PoseType::Odometry,
                        _ => {
                            return Err(bad(format!(
                                "pose_type `{value}`: pose_stamped or odometry"
                            )));
                        }
                    });
                }
                "offset" => {
                    let v: Vec<f64> = value
                        .split(':')
                        .map(|x| x.parse::<f64>().ok().filter(|x| x.is_finite()))
                        .collect::<Option<_>>()
                        .filter(|v: &Vec<f64>| v.len() == 3)
                        .ok_or_else(|| bad(format!("offset `{value}`: expected x:y:z metres")))?;
                    out.assemble.optical_offset_in_body_m = [v[0], v[1], v[2]];
                }
                "domain" => {
                    out.domain = value
                        .parse()
                        .ok()
                        .filter(|d| *d <= 232)
                        .ok_or_else(|| bad(format!("domain `{value}`: 0..=232")))?;
                }
                "connect" => out.connect.push(value.to_owned()),
                "wait" => {
                    out.wait_s = value
                        .parse()
                        .ok()
                        .filter(|s: &f64| s.is_finite() && *s > 0.0 && *s <= 600.0)
                        .ok_or_else(|| bad(format!("wait `{value}`: seconds in 0..=600")))?;
                }
                "truth" => out.truth = Some(PathBuf::from(value)),
                _ => return Err(bad(format!("unknown option `{key}`"))),
            }
        }
        if out.connect.is_empty() {
            out.connect.push("tcp/127.0.0.1:7447".into());
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    // Decoded values are compared with what was written: exact equality is the point.
    #![allow(clippy::float_cmp)]

    use super::*;

    #[test]
    fn options_override_the_zed_defaults() {
        let s = Ros2Spec::parse(
            "x",
            "domain=3,connect=tcp/127.0.0.1:7000,pose=/odom,pose_type=odometry,offset=0:0.06:0,wait=2",
            false,
        )
        .unwrap();
        assert_eq!(s.domain, 3);
        assert_eq!(s.connect, ["tcp/127.0.0.1:7000"]);
        assert_eq!(s.assemble.topics.pose, "/odom");
        assert_eq!(s.assemble.topics.colour, Topics::default().colour);
        assert_eq!(s.assemble.pose_type, Some(PoseType::Odometry));
        assert_eq!(s.assemble.optical_offset_in_body_m, [0.0, 0.06, 0.0]);
        assert_eq!(s.wait_s, 2.0);
        let m = Ros2Spec::parse("x", "bag.mcap,truth=t", true).unwrap();
        assert_eq!(m.file, Some(PathBuf::from("bag.mcap")));
        assert_eq!(m.truth, Some(PathBuf::from("t")));
    }

    #[test]
    fn bad_options_are_named() {
        for text in [
            "colour=rgb",
            "colour=/a/*",
            "domain=999",
            "offset=1:2",
            "pose_type=twist",
            "wait=-1",
            "frobnicate=1",
            "novalue",
        ] {
            let e = Ros2Spec::parse("ros2:", text, false).unwrap_err();
            assert!(matches!(e, SourceError::BadSpec { .. }), "{text}: {e}");
        }
        assert!(Ros2Spec::parse("mcap:", "", true).is_err());
    }
}

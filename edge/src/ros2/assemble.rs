//! ROS 2 messages of the camera's topics into the edge's frames: decoding, conversion and the
//! stamp matching of [`super::sync`], with every message that cannot be used counted by reason.
//! The live source (`rmw_zenoh`) and the recorded one (MCAP) feed the same [`Assembler`].

use std::collections::BTreeMap;

use super::cdr::CdrError;
use super::convert::{self, ConvertError};
use super::msgs::{CameraInfo, Image, Odometry, Pose, PoseStamped};
use super::sync::{SyncConfig, SyncStats, Synchroniser};
use crate::frame::{CameraIntrinsics, Frame};

/// The topics of one camera. The defaults are the ZED ROS 2 wrapper's.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Topics {
    pub colour: String,
    pub depth: String,
    pub camera_info: String,
    pub pose: String,
}

impl Default for Topics {
    fn default() -> Self {
        Self {
            colour: "/zed/zed_node/rgb/image_rect_color".into(),
            depth: "/zed/zed_node/depth/depth_registered".into(),
            camera_info: "/zed/zed_node/rgb/camera_info".into(),
            pose: "/zed/zed_node/pose".into(),
        }
    }
}

/// The message type of the pose topic.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoseType {
    /// `geometry_msgs/msg/PoseStamped`.
    PoseStamped,
    /// `nav_msgs/msg/Odometry`.
    Odometry,
}

impl PoseType {
    /// From a type name as ROS 2 bags (`nav_msgs/msg/Odometry`) or `rmw_zenoh` keys
    /// (`nav_msgs::msg::dds_::Odometry_`) spell it; `None` for other types.
    pub fn from_type_name(name: &str) -> Option<Self> {
        let plain = name.replace("::dds_::", "::").replace("::", "/");
        let plain = plain.trim_end_matches('_');
        match plain {
            "geometry_msgs/msg/PoseStamped" => Some(Self::PoseStamped),
            "nav_msgs/msg/Odometry" => Some(Self::Odometry),
            _ => None,
        }
    }
}

/// How frames are assembled.
#[derive(Clone, Debug, PartialEq)]
pub struct AssembleConfig {
    pub topics: Topics,
    /// The pose topic's type when the transport does not say (default: `PoseStamped`).
    pub pose_type: Option<PoseType>,
    /// The optical centre in the pose's body frame (m): see [`convert`].
    pub optical_offset_in_body_m: [f64; 3],
    pub sync: SyncConfig,
}

impl Default for AssembleConfig {
    fn default() -> Self {
        Self {
            topics: Topics::default(),
            pose_type: None,
            optical_offset_in_body_m: [0.0; 3],
            sync: SyncConfig::default(),
        }
    }
}

/// Why a message or a frame could not be used. Each names the topic (or the frame's stamp).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Ros2Error {
    #[error("{topic}: {source}")]
    Decode { topic: String, source: CdrError },
    #[error("{topic}: {source}")]
    Convert { topic: String, source: ConvertError },
    #[error("{topic}: type `{type_name}` is not a pose (PoseStamped or Odometry)")]
    PoseType { topic: String, type_name: String },
    #[error("{topic}: stamp {stamp_ns} ns is not after the topic's newest; message dropped")]
    OutOfOrder { topic: String, stamp_ns: i64 },
    #[error("frame stamped {stamp_ns} ns: no camera info received yet; frame dropped")]
    NoCameraInfo { stamp_ns: i64 },
}

/// What the assembler received and what it dropped.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct AssembleStats {
    /// Messages per topic (all topics seen, used or not).
    pub messages: BTreeMap<String, u64>,
    /// Messages per topic that could not be decoded or converted.
    pub errors: BTreeMap<String, u64>,
    pub sync: SyncStats,
    /// Frames dropped because no camera info had come.
    pub no_camera_info: u64,
}

/// Colour, depth, camera info and pose messages in; frames out.
#[derive(Debug)]
pub struct Assembler {
    config: AssembleConfig,
    sync: Synchroniser<Image, Image, Pose>,
    intrinsics: Option<CameraIntrinsics>,
    stats: AssembleStats,
    next_index: u64,
}

impl Assembler {
    pub fn new(config: AssembleConfig) -> Self {
        Self {
            sync: Synchroniser::new(config.sync),
            config,
            intrinsics: None,
            stats: AssembleStats::default(),
            next_index: 0,
        }
    }

    pub fn topics(&self) -> &Topics {
        &self.config.topics
    }

    /// Starts with known intrinsics (a later camera info replaces them).
    pub fn set_intrinsics(&mut self, k: CameraIntrinsics) {
        self.intrinsics = Some(k);
    }

    /// The camera's intrinsics, once a camera info message came.
    pub fn intrinsics(&self) -> Option<CameraIntrinsics> {
        self.intrinsics
    }

    pub fn stats(&self) -> AssembleStats {
        let mut stats = self.stats.clone();
        stats.sync = self.sync.stats();
        stats
    }

    fn count_error(&mut self, topic: &str) {
        *self.stats.errors.entry(topic.to_owned()).or_default() += 1;
    }

    /// One message of `topic` (`type_name` when the transport gives one). Messages of other
    /// topics are counted and ignored.
    pub fn push(
        &mut self,
        topic: &str,
        type_name: Option<&str>,
        payload: &[u8],
    ) -> Result<(), Ros2Error> {
        *self.stats.messages.entry(topic.to_owned()).or_default() += 1;
        let result = self.push_inner(topic, type_name, payload);
        if result.is_err() {
            self.count_error(topic);
        }
        result
    }

    fn push_inner(
        &mut self,
        topic: &str,
        type_name: Option<&str>,
        payload: &[u8],
    ) -> Result<(), Ros2Error> {
        let decode = |source| Ros2Error::Decode {
            topic: topic.to_owned(),
            source,
        };
        let out_of_order = |stamp_ns| Ros2Error::OutOfOrder {
            topic: topic.to_owned(),
            stamp_ns,
        };
        let t = &self.config.topics;
        if topic == t.colour || topic == t.depth {
            let img = Image::decode(payload).map_err(decode)?;
            let stamp = img.header.stamp_ns;
            let accepted = if topic == t.colour {
                self.sync.push_colour(stamp, img)
            } else {
                self.sync.push_depth(stamp, img)
            };
            return if accepted {
                Ok(())
            } else {
                Err(out_of_order(stamp))
            };
        }
        if topic == t.camera_info {
            let info = CameraInfo::decode(payload).map_err(decode)?;
            let k = convert::intrinsics_from_camera_info(&info).map_err(|source| {
                Ros2Error::Convert {
                    topic: topic.to_owned(),
                    source,
                }
            })?;
            self.intrinsics = Some(k);
            return Ok(());
        }
        if topic == t.pose {
            let kind = match type_name {
                Some(name) => {
                    PoseType::from_type_name(name).ok_or_else(|| Ros2Error::PoseType {
                        topic: topic.to_owned(),
                        type_name: name.to_owned(),
                    })?
                }
                None => self.config.pose_type.unwrap_or(PoseType::PoseStamped),
            };
            let (stamp, pose) = match kind {
                PoseType::PoseStamped => {
                    let p = PoseStamped::decode(payload).map_err(decode)?;
                    (p.header.stamp_ns, p.pose)
                }
                PoseType::Odometry => {
                    let o = Odometry::decode(payload).map_err(decode)?;
                    (o.header.stamp_ns, o.pose)
                }
            };
            return if self.sync.push_pose(stamp, pose) {
                Ok(())
            } else {
                Err(out_of_order(stamp))
            };
        }
        Ok(())
    }

    /// The next frame that can be assembled now: `None` until one is complete; an error for a
    /// frame whose parts do not fit together (counted; the next call goes on).
    pub fn next_frame(&mut self) -> Option<Result<Frame, Ros2Error>> {
        let (stamp_ns, colour, depth, pose) = self.sync.pop()?;
        Some(self.frame(stamp_ns, &colour, &depth, &pose))
    }

    fn frame(
        &mut self,
        stamp_ns: i64,
        colour: &Image,
        depth: &Image,
        pose: &Pose,
    ) -> Result<Frame, Ros2Error> {
        let Some(k) = self.intrinsics else {
            self.stats.no_camera_info += 1;
            return Err(Ros2Error::NoCameraInfo { stamp_ns });
        };
        let topics = self.config.topics.clone();
        let fail = |this: &mut Self, topic: &str, source: ConvertError| {
            this.count_error(topic);
            Ros2Error::Convert {
                topic: topic.to_owned(),
                source,
            }
        };
        for (img, topic, what) in [
            (colour, &topics.colour, "colour"),
            (depth, &topics.depth, "depth"),
        ] {
            if img.width != k.width || img.height != k.height {
                let e = ConvertError::WrongSize {
                    what,
                    found_w: img.width,
                    found_h: img.height,
                    expected_w: k.width,
                    expected_h: k.height,
                };
                return Err(fail(self, topic, e));
            }
        }
        let rgb = convert::rgb_from_image(colour).map_err(|e| fail(self, &topics.colour, e))?;
        let depth_m = convert::depth_from_image(depth).map_err(|e| fail(self, &topics.depth, e))?;
        let world_from_camera =
            convert::world_from_optical(pose, self.config.optical_offset_in_body_m)
                .map_err(|e| fail(self, &topics.pose, e))?;
        let index = self.next_index;
        self.next_index += 1;
        Ok(Frame {
            index,
            stamp_s: stamp_ns as f64 * 1e-9,
            intrinsics: k,
            rgb,
            depth_m,
            world_from_camera,
            truth: None,
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    // Decoded values are compared with what was written: exact equality is the point.
    #![allow(clippy::float_cmp)]

    use super::*;
    use crate::ros2::msgs::Header;

    pub(crate) fn header(stamp_ns: i64) -> Header {
        Header {
            stamp_ns,
            frame_id: "zed_left_camera_frame_optical".into(),
        }
    }

    pub(crate) fn camera_info(w: u32, h: u32) -> Vec<u8> {
        CameraInfo {
            header: header(0),
            height: h,
            width: w,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [2.0, 0.0, 1.0, 0.0, 2.0, 1.0, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [0.0; 12],
        }
        .encode()
    }

    pub(crate) fn colour(stamp_ns: i64, w: u32, h: u32) -> Vec<u8> {
        Image {
            header: header(stamp_ns),
            height: h,
            width: w,
            encoding: "bgra8".into(),
            is_bigendian: false,
            step: 4 * w,
            data: vec![7; (4 * w * h) as usize],
        }
        .encode()
    }

    pub(crate) fn depth(stamp_ns: i64, w: u32, h: u32) -> Vec<u8> {
        let data = (0..w * h).flat_map(|_| 3.0f32.to_le_bytes()).collect();
        Image {
            header: header(stamp_ns),
            height: h,
            width: w,
            encoding: "32FC1".into(),
            is_bigendian: false,
            step: 4 * w,
            data,
        }
        .encode()
    }

    pub(crate) fn pose(stamp_ns: i64) -> Vec<u8> {
        PoseStamped {
            header: header(stamp_ns),
            pose: Pose {
                position: [1.0, 2.0, 3.0],
                orientation_xyzw: [0.0, 0.0, 0.0, 1.0],
            },
        }
        .encode()
    }

    #[test]
    fn topics_become_frames_and_bad_messages_are_counted() {
        let mut a = Assembler::new(AssembleConfig::default());
        let t = a.topics().clone();
        // A frame before any camera info: dropped with a typed error.
        a.push(&t.colour, None, &colour(0, 4, 3)).unwrap();
        a.push(&t.depth, None, &depth(0, 4, 3)).unwrap();
        a.push(&t.pose, None, &pose(0)).unwrap();
        assert!(matches!(
            a.next_frame(),
            Some(Err(Ros2Error::NoCameraInfo { stamp_ns: 0 }))
        ));
        a.push(&t.camera_info, None, &camera_info(4, 3)).unwrap();
        let ms = 1_000_000;
        a.push(&t.colour, None, &colour(66 * ms, 4, 3)).unwrap();
        a.push(&t.depth, None, &depth(66 * ms, 4, 3)).unwrap();
        a.push(
            &t.pose,
            Some("geometry_msgs/msg/PoseStamped"),
            &pose(66 * ms),
        )
        .unwrap();
        let f = a.next_frame().unwrap().unwrap();
        assert_eq!((f.index, f.intrinsics.width, f.rgb.len()), (0, 4, 36));
        assert!(f.depth_m.iter().all(|&d| d == 3.0));
        // The optical axis of an identity body pose points along map +x.
        let forward = f.world_from_camera.rotation * nalgebra::Vector3::z();
        assert!((forward - nalgebra::Vector3::x()).norm() < 1e-12);
        // Truncated CDR, an old stamp, a wrong type, a wrong image size: typed, counted.
        let cut = colour(132 * ms, 4, 3);
        assert!(matches!(
            a.push(&t.colour, None, &cut[..cut.len() - 1]),
            Err(Ros2Error::Decode { .. })
        ));
        assert!(matches!(
            a.push(&t.colour, None, &colour(10 * ms, 4, 3)),
            Err(Ros2Error::OutOfOrder { .. })
        ));
        assert!(matches!(
            a.push(&t.pose, Some("std_msgs/msg/String"), &pose(200 * ms)),
            Err(Ros2Error::PoseType { .. })
        ));
        a.push(&t.colour, None, &colour(200 * ms, 5, 3)).unwrap();
        a.push(&t.depth, None, &depth(200 * ms, 5, 3)).unwrap();
        a.push(&t.pose, None, &pose(200 * ms)).unwrap();
        assert!(matches!(
            a.next_frame(),
            Some(Err(Ros2Error::Convert { .. }))
        ));
        assert!(a.next_frame().is_none());
        let stats = a.stats();
        assert_eq!(stats.no_camera_info, 1);
        assert_eq!(stats.errors[&t.colour], 3);
        assert_eq!(stats.errors[&t.pose], 1);
        assert_eq!(stats.sync.frames, 3);
        assert_eq!(stats.sync.out_of_order, 1);
        // Other topics are counted, not used.
        a.push("/tf", None, b"\x00\x01\x00\x00").unwrap();
        assert_eq!(a.stats().messages["/tf"], 1);
    }

    #[test]
    fn pose_types_are_read_from_either_spelling() {
        for name in ["nav_msgs/msg/Odometry", "nav_msgs::msg::dds_::Odometry_"] {
            assert_eq!(PoseType::from_type_name(name), Some(PoseType::Odometry));
        }
        assert_eq!(
            PoseType::from_type_name("geometry_msgs::msg::dds_::PoseStamped_"),
            Some(PoseType::PoseStamped)
        );
        assert_eq!(PoseType::from_type_name("sensor_msgs/msg/Image"), None);
    }
}

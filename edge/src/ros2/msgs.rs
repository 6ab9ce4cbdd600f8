//! The ROS 2 messages the edge reads and writes, decoded from and encoded to CDR field by field
//! in their `.msg` order: `std_msgs/Header`, `sensor_msgs/Image`, `sensor_msgs/CameraInfo`,
//! `geometry_msgs/PoseStamped`, `nav_msgs/Odometry` (read) and `geometry_msgs/PoseArray` (written).

use super::cdr::{CdrError, CdrReader, CdrWriter};

/// `std_msgs/msg/Header`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Header {
    /// `stamp.sec * 1e9 + stamp.nanosec`.
    pub stamp_ns: i64,
    pub frame_id: String,
}

impl Header {
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let sec = r.i32("header.stamp.sec")?;
        let offset = r.position();
        let nanosec = r.u32("header.stamp.nanosec")?;
        if nanosec >= 1_000_000_000 {
            return Err(CdrError::Invalid {
                what: "header.stamp.nanosec",
                offset,
                detail: format!("{nanosec} is not under 1e9"),
            });
        }
        Ok(Self {
            stamp_ns: i64::from(sec) * 1_000_000_000 + i64::from(nanosec),
            frame_id: r.string("header.frame_id")?,
        })
    }

    fn write(&self, w: &mut CdrWriter) {
        w.i32(self.stamp_ns.div_euclid(1_000_000_000) as i32)
            .u32(self.stamp_ns.rem_euclid(1_000_000_000) as u32)
            .string(&self.frame_id);
    }

    /// The stamp in seconds.
    pub fn stamp_s(&self) -> f64 {
        self.stamp_ns as f64 * 1e-9
    }
}

/// `sensor_msgs/msg/Image`.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: bool,
    /// Bytes per row.
    pub step: u32,
    pub data: Vec<u8>,
}

impl Image {
    pub fn decode(payload: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(payload)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            height: r.u32("height")?,
            width: r.u32("width")?,
            encoding: r.string("encoding")?,
            is_bigendian: r.bool("is_bigendian")?,
            step: r.u32("step")?,
            data: r.bytes("data")?.to_vec(),
        })
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.header.write(&mut w);
        w.u32(self.height)
            .u32(self.width)
            .string(&self.encoding)
            .u8(u8::from(self.is_bigendian))
            .u32(self.step)
            .bytes(&self.data);
        w.finish()
    }
}

/// `sensor_msgs/msg/CameraInfo` (the fields the edge uses and those before them).
#[derive(Clone, Debug, PartialEq)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    /// Intrinsics of the raw image, row-major 3x3.
    pub k: [f64; 9],
    pub r: [f64; 9],
    /// Projection of the rectified image, row-major 3x4.
    pub p: [f64; 12],
}

impl CameraInfo {
    pub fn decode(payload: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(payload)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            height: r.u32("height")?,
            width: r.u32("width")?,
            distortion_model: r.string("distortion_model")?,
            d: r.f64_seq("d")?,
            k: r.f64_array("k")?,
            r: r.f64_array("r")?,
            p: r.f64_array("p")?,
        })
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.header.write(&mut w);
        w.u32(self.height)
            .u32(self.width)
            .string(&self.distortion_model)
            .u32(self.d.len() as u32);
        for v in self.d.iter().chain(&self.k).chain(&self.r).chain(&self.p) {
            w.f64(*v);
        }
        // binning_x, binning_y, roi (x_offset, y_offset, height, width, do_rectify).
        w.u32(0).u32(0).u32(0).u32(0).u32(0).u32(0).u8(0);
        w.finish()
    }
}

/// `geometry_msgs/msg/Pose`: position (m) and orientation (quaternion x, y, z, w).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub position: [f64; 3],
    pub orientation_xyzw: [f64; 4],
}

impl Pose {
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            position: r.f64_array("pose.position")?,
            orientation_xyzw: r.f64_array("pose.orientation")?,
        })
    }

    fn write(&self, w: &mut CdrWriter) {
        for v in self.position.iter().chain(&self.orientation_xyzw) {
            w.f64(*v);
        }
    }
}

/// `geometry_msgs/msg/PoseStamped`.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}

impl PoseStamped {
    pub fn decode(payload: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(payload)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            pose: Pose::read(&mut r)?,
        })
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.header.write(&mut w);
        self.pose.write(&mut w);
        w.finish()
    }
}

/// `nav_msgs/msg/Odometry`: the pose part (the twist after it is not read).
#[derive(Clone, Debug, PartialEq)]
pub struct Odometry {
    pub header: Header,
    pub child_frame_id: String,
    pub pose: Pose,
}

impl Odometry {
    pub fn decode(payload: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(payload)?;
        let header = Header::read(&mut r)?;
        let child_frame_id = r.string("child_frame_id")?;
        let pose = Pose::read(&mut r)?;
        // The pose covariance must be there: a payload cut inside it is truncated.
        r.f64_array::<36>("pose.covariance")?;
        Ok(Self {
            header,
            child_frame_id,
            pose,
        })
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.header.write(&mut w);
        w.string(&self.child_frame_id);
        self.pose.write(&mut w);
        // Pose covariance, twist (linear, angular), twist covariance: zeros.
        for _ in 0..(36 + 6 + 36) {
            w.f64(0.0);
        }
        w.finish()
    }
}

/// `geometry_msgs/msg/PoseArray`.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseArray {
    pub header: Header,
    pub poses: Vec<Pose>,
}

impl PoseArray {
    pub fn decode(payload: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(payload)?;
        let header = Header::read(&mut r)?;
        let n = r.u32("poses")? as usize;
        // 56 bytes a pose: a corrupt count is refused before any allocation.
        let mut poses = Vec::with_capacity(n.min(payload.len() / 56));
        for _ in 0..n {
            poses.push(Pose::read(&mut r)?);
        }
        Ok(Self { header, poses })
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.header.write(&mut w);
        w.u32(self.poses.len() as u32);
        for p in &self.poses {
            p.write(&mut w);
        }
        w.finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> Header {
        Header {
            stamp_ns: 1_700_000_000_123_456_789,
            frame_id: "zed_left_camera_optical_frame".into(),
        }
    }

    #[test]
    fn messages_round_trip_through_cdr() {
        let image = Image {
            header: header(),
            height: 2,
            width: 3,
            encoding: "bgra8".into(),
            is_bigendian: false,
            step: 12,
            data: (0..24).collect(),
        };
        assert_eq!(Image::decode(&image.encode()).unwrap(), image);
        let info = CameraInfo {
            header: header(),
            height: 720,
            width: 1280,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [530.0, 0.0, 640.0, 0.0, 530.0, 360.0, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                530.0, 0.0, 640.0, 0.0, 0.0, 530.0, 360.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
        };
        assert_eq!(CameraInfo::decode(&info.encode()).unwrap(), info);
        let pose = Pose {
            position: [1.0, -2.0, 3.5],
            orientation_xyzw: [0.0, 0.0, 0.6, 0.8],
        };
        let stamped = PoseStamped {
            header: header(),
            pose,
        };
        assert_eq!(PoseStamped::decode(&stamped.encode()).unwrap(), stamped);
        let odom = Odometry {
            header: header(),
            child_frame_id: "zed_camera_link".into(),
            pose,
        };
        assert_eq!(Odometry::decode(&odom.encode()).unwrap(), odom);
        let array = PoseArray {
            header: header(),
            poses: vec![pose, pose],
        };
        assert_eq!(PoseArray::decode(&array.encode()).unwrap(), array);
    }

    #[test]
    fn every_truncation_of_a_message_is_an_error_not_a_panic() {
        let odom = Odometry {
            header: header(),
            child_frame_id: "base_link".into(),
            pose: Pose {
                position: [0.0; 3],
                orientation_xyzw: [0.0, 0.0, 0.0, 1.0],
            },
        }
        .encode();
        // Decoding reads up to the end of the pose covariance; the twist after it is not read.
        let needed = odom.len() - (6 + 36) * 8;
        for cut in 0..needed {
            assert!(Odometry::decode(&odom[..cut]).is_err(), "cut at {cut}");
        }
        assert!(Odometry::decode(&odom[..needed]).is_ok());
        let image = Image {
            header: header(),
            height: 1,
            width: 1,
            encoding: "rgb8".into(),
            is_bigendian: false,
            step: 3,
            data: vec![1, 2, 3],
        }
        .encode();
        for cut in 0..image.len() {
            assert!(Image::decode(&image[..cut]).is_err(), "cut at {cut}");
        }
    }

    #[test]
    fn negative_stamps_round_trip() {
        let h = Header {
            stamp_ns: -1_500_000_000,
            frame_id: String::new(),
        };
        let p = PoseStamped {
            header: h,
            pose: Pose {
                position: [0.0; 3],
                orientation_xyzw: [0.0, 0.0, 0.0, 1.0],
            },
        };
        assert_eq!(PoseStamped::decode(&p.encode()).unwrap(), p);
    }
}

//! ROS 2 messages into the edge's frame parts, with the frame conventions made explicit.
//!
//! - Images and depth are in the camera's **optical** frame (x right, y down, z forward), as
//!   the edge's [`Frame`](crate::frame::Frame) is.
//! - The pose topic (ZED ROS 2 wrapper: `/zed/zed_node/pose`, or an odometry topic) gives the
//!   camera's **body** frame (REP 103: x forward, y left, z up) in the map frame (z up, the
//!   edge's world). `world_from_optical = map_from_body * body_from_optical`, where
//!   `body_from_optical` rotates optical z onto body x, optical x onto body -y and optical y
//!   onto body -z, then shifts by the optical centre's offset in the body frame (zero unless
//!   configured; on a ZED2i the left camera sits 6 cm to the left of the camera centre).

use nalgebra::{Isometry3, Matrix3, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3};

use super::msgs::{CameraInfo, Image, Pose};
use crate::frame::CameraIntrinsics;

/// Why a message's content cannot become part of a frame.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ConvertError {
    #[error("{what} image encoding `{encoding}` is not supported (expected {expected})")]
    Encoding {
        what: &'static str,
        encoding: String,
        expected: &'static str,
    },
    #[error("{what} image {width}x{height}, step {step}: {len} data bytes, needs at least {need}")]
    Size {
        what: &'static str,
        width: u32,
        height: u32,
        step: u32,
        len: usize,
        need: usize,
    },
    #[error("{what} image is {found_w}x{found_h}, the camera info says {expected_w}x{expected_h}")]
    WrongSize {
        what: &'static str,
        found_w: u32,
        found_h: u32,
        expected_w: u32,
        expected_h: u32,
    },
    #[error("camera info: {detail}")]
    Intrinsics { detail: String },
    #[error("pose: {detail}")]
    Pose { detail: String },
}

/// Checks `step` and the data length of an image with `channels` samples of `bytes` each.
fn check_layout(
    what: &'static str,
    img: &Image,
    pixel_bytes: usize,
) -> Result<(usize, usize, usize), ConvertError> {
    let (w, h, step) = (img.width as usize, img.height as usize, img.step as usize);
    let row = w.checked_mul(pixel_bytes);
    let need = step.checked_mul(h);
    match (row, need) {
        (Some(row), Some(need)) if step >= row && img.data.len() >= need && w > 0 && h > 0 => {
            Ok((w, h, step))
        }
        _ => Err(ConvertError::Size {
            what,
            width: img.width,
            height: img.height,
            step: img.step,
            len: img.data.len(),
            need: need.unwrap_or(usize::MAX).max(row.unwrap_or(usize::MAX)),
        }),
    }
}

/// An `rgb8`, `bgr8`, `rgba8` or `bgra8` image as packed RGB.
pub fn rgb_from_image(img: &Image) -> Result<Vec<u8>, ConvertError> {
    let (channels, order): (usize, [usize; 3]) = match img.encoding.as_str() {
        "rgb8" => (3, [0, 1, 2]),
        "bgr8" => (3, [2, 1, 0]),
        "rgba8" => (4, [0, 1, 2]),
        "bgra8" => (4, [2, 1, 0]),
        _ => {
            return Err(ConvertError::Encoding {
                what: "colour",
                encoding: img.encoding.clone(),
                expected: "rgb8, bgr8, rgba8 or bgra8",
            });
        }
    };
    let (w, h, step) = check_layout("colour", img, channels)?;
    let mut rgb = Vec::with_capacity(w * h * 3);
    for row in img.data.chunks_exact(step).take(h) {
        for px in row[..w * channels].chunks_exact(channels) {
            rgb.extend_from_slice(&[px[order[0]], px[order[1]], px[order[2]]]);
        }
    }
    Ok(rgb)
}

/// A `32FC1` (metres) or `16UC1` (millimetres) depth image as metres along the optical axis;
/// no depth (0, NaN, infinite, negative) becomes `0.0`, the edge's "no depth".
pub fn depth_from_image(img: &Image) -> Result<Vec<f32>, ConvertError> {
    let bytes = match img.encoding.as_str() {
        "32FC1" => 4,
        "16UC1" | "mono16" => 2,
        _ => {
            return Err(ConvertError::Encoding {
                what: "depth",
                encoding: img.encoding.clone(),
                expected: "32FC1 (m) or 16UC1 (mm)",
            });
        }
    };
    let (w, h, step) = check_layout("depth", img, bytes)?;
    let big = img.is_bigendian;
    let mut depth = Vec::with_capacity(w * h);
    for row in img.data.chunks_exact(step).take(h) {
        for px in row[..w * bytes].chunks_exact(bytes) {
            let m = if bytes == 4 {
                let b = [px[0], px[1], px[2], px[3]];
                if big {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                }
            } else {
                let b = [px[0], px[1]];
                let mm = if big {
                    u16::from_be_bytes(b)
                } else {
                    u16::from_le_bytes(b)
                };
                // Divided in f64, then rounded once: 1500 mm is exactly 1.5 m.
                (f64::from(mm) / 1000.0) as f32
            };
            depth.push(if m.is_finite() && m > 0.0 { m } else { 0.0 });
        }
    }
    Ok(depth)
}

/// The pinhole intrinsics of the image the camera info describes: the rectified projection
/// `P` when it is set (rectified topics such as `image_rect_color`), else `K`.
pub fn intrinsics_from_camera_info(info: &CameraInfo) -> Result<CameraIntrinsics, ConvertError> {
    let (fx, fy, cx, cy) = if info.p[0] > 0.0 && info.p[5] > 0.0 {
        (info.p[0], info.p[5], info.p[2], info.p[6])
    } else {
        (info.k[0], info.k[4], info.k[2], info.k[5])
    };
    if info.width == 0 || info.height == 0 {
        return Err(ConvertError::Intrinsics {
            detail: format!("image size {}x{}", info.width, info.height),
        });
    }
    let usable = fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0;
    if !usable || !cx.is_finite() || !cy.is_finite() {
        return Err(ConvertError::Intrinsics {
            detail: format!("focal lengths {fx}, {fy} and centre {cx}, {cy} are not usable"),
        });
    }
    Ok(CameraIntrinsics {
        width: info.width,
        height: info.height,
        fx,
        fy,
        cx,
        cy,
    })
}

/// The rotation from the optical frame (x right, y down, z forward) into the body frame
/// (x forward, y left, z up).
pub fn body_from_optical_rotation() -> UnitQuaternion<f64> {
    // Columns: optical x, y, z in body coordinates.
    let m = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// `world_from_optical` from a body-frame pose in the map frame and the optical centre's
/// offset in the body frame (m).
pub fn world_from_optical(
    pose: &Pose,
    optical_offset_in_body_m: [f64; 3],
) -> Result<Isometry3<f64>, ConvertError> {
    let [x, y, z, w] = pose.orientation_xyzw;
    let norm = (x * x + y * y + z * z + w * w).sqrt();
    if !norm.is_finite() || (norm - 1.0).abs() > 1e-3 {
        return Err(ConvertError::Pose {
            detail: format!("orientation [{x}, {y}, {z}, {w}] is not a unit quaternion"),
        });
    }
    if !pose.position.iter().all(|v| v.is_finite()) {
        return Err(ConvertError::Pose {
            detail: format!("position {:?} is not finite", pose.position),
        });
    }
    let map_from_body = Isometry3::from_parts(
        Translation3::from(Vector3::from(pose.position)),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    );
    let body_from_optical = Isometry3::from_parts(
        Translation3::from(Vector3::from(optical_offset_in_body_m)),
        body_from_optical_rotation(),
    );
    Ok(map_from_body * body_from_optical)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros2::msgs::Header;

    fn image(encoding: &str, w: u32, h: u32, step: u32, data: Vec<u8>) -> Image {
        Image {
            header: Header {
                stamp_ns: 0,
                frame_id: String::new(),
            },
            height: h,
            width: w,
            encoding: encoding.into(),
            is_bigendian: false,
            step,
            data,
        }
    }

    #[test]
    fn colour_encodings_become_rgb_and_row_padding_is_skipped() {
        // 2x1 pixels, step 8 (2 bytes of padding after each row of bgr8).
        let bgr = image(
            "bgr8",
            2,
            2,
            8,
            vec![3, 2, 1, 6, 5, 4, 0, 0, 9, 8, 7, 12, 11, 10, 0, 0],
        );
        assert_eq!(
            rgb_from_image(&bgr).unwrap(),
            [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]
        );
        let bgra = image("bgra8", 1, 1, 4, vec![3, 2, 1, 255]);
        assert_eq!(rgb_from_image(&bgra).unwrap(), [1, 2, 3]);
        let rgba = image("rgba8", 1, 1, 4, vec![1, 2, 3, 255]);
        assert_eq!(rgb_from_image(&rgba).unwrap(), [1, 2, 3]);
        let rgb = image("rgb8", 1, 1, 3, vec![1, 2, 3]);
        assert_eq!(rgb_from_image(&rgb).unwrap(), [1, 2, 3]);
    }

    #[test]
    fn unknown_encodings_and_short_data_are_named_errors() {
        let yuv = image("yuv422", 2, 2, 4, vec![0; 8]);
        assert!(matches!(
            rgb_from_image(&yuv),
            Err(ConvertError::Encoding { what: "colour", .. })
        ));
        let short = image("rgb8", 4, 4, 12, vec![0; 40]);
        assert!(matches!(
            rgb_from_image(&short),
            Err(ConvertError::Size { need: 48, .. })
        ));
        let narrow_step = image("rgb8", 4, 1, 8, vec![0; 12]);
        assert!(rgb_from_image(&narrow_step).is_err());
        let huge = image("32FC1", u32::MAX, u32::MAX, u32::MAX, vec![0; 4]);
        assert!(depth_from_image(&huge).is_err());
        let empty = image("32FC1", 0, 0, 0, vec![]);
        assert!(depth_from_image(&empty).is_err());
        let mono8 = image("mono8", 1, 1, 1, vec![0]);
        assert!(matches!(
            depth_from_image(&mono8),
            Err(ConvertError::Encoding { what: "depth", .. })
        ));
    }

    #[test]
    fn depth_in_metres_or_millimetres_with_invalid_values_as_no_depth() {
        let mut data = Vec::new();
        for v in [2.5f32, f32::NAN, f32::INFINITY, -1.0] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        let f = image("32FC1", 4, 1, 16, data);
        assert_eq!(depth_from_image(&f).unwrap(), [2.5, 0.0, 0.0, 0.0]);
        let mut data = Vec::new();
        for v in [1500u16, 0] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        let mm = image("16UC1", 2, 1, 4, data);
        assert_eq!(depth_from_image(&mm).unwrap(), [1.5, 0.0]);
        let mut big = image("16UC1", 1, 1, 2, 1500u16.to_be_bytes().to_vec());
        big.is_bigendian = true;
        assert_eq!(depth_from_image(&big).unwrap(), [1.5]);
    }

    #[test]
    fn a_body_pose_puts_the_optical_axis_forward() {
        // The body 2 m up, turned 90 degrees left (yaw): body x points along map +y.
        let half = std::f64::consts::FRAC_PI_4;
        let pose = Pose {
            position: [1.0, 0.0, 2.0],
            orientation_xyzw: [0.0, 0.0, half.sin(), half.cos()],
        };
        let world_from_camera = world_from_optical(&pose, [0.0, 0.06, 0.0]).unwrap();
        let forward = world_from_camera.rotation * Vector3::z();
        let right = world_from_camera.rotation * Vector3::x();
        let down = world_from_camera.rotation * Vector3::y();
        assert!((forward - Vector3::y()).norm() < 1e-12, "{forward}");
        assert!((right - Vector3::x()).norm() < 1e-12, "{right}");
        assert!((down + Vector3::z()).norm() < 1e-12, "{down}");
        // The optical centre 6 cm to the body's left: map -x here.
        let centre = world_from_camera.translation.vector;
        assert!(
            (centre - Vector3::new(0.94, 0.0, 2.0)).norm() < 1e-12,
            "{centre}"
        );
        let bad = Pose {
            position: [0.0; 3],
            orientation_xyzw: [0.0, 0.0, 0.0, 0.0],
        };
        assert!(matches!(
            world_from_optical(&bad, [0.0; 3]),
            Err(ConvertError::Pose { .. })
        ));
    }

    #[test]
    fn intrinsics_come_from_the_rectified_projection_when_set() {
        let mut info = CameraInfo {
            header: Header {
                stamp_ns: 0,
                frame_id: String::new(),
            },
            height: 720,
            width: 1280,
            distortion_model: "plumb_bob".into(),
            d: vec![0.1; 5],
            k: [531.0, 0.0, 641.0, 0.0, 532.0, 361.0, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                530.0, 0.0, 640.0, 0.0, 0.0, 530.5, 360.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
        };
        let i = intrinsics_from_camera_info(&info).unwrap();
        assert_eq!((i.fx, i.fy, i.cx, i.cy), (530.0, 530.5, 640.0, 360.0));
        info.p = [0.0; 12];
        let i = intrinsics_from_camera_info(&info).unwrap();
        assert_eq!((i.fx, i.fy, i.cx, i.cy), (531.0, 532.0, 641.0, 361.0));
        info.k[0] = f64::NAN;
        assert!(intrinsics_from_camera_info(&info).is_err());
    }
}

//! Ideal synthetic log scenes for tests and benchmarks: truncated cones (with end caps) on a flat
//! ground plane, ray-cast into an exact depth image and exact instance masks.
//!
//! This is not the simulator (`crate::sim`, with its sensor and detector error models); it is a
//! small, dependency-free renderer whose output has a known answer, so the grip estimator's
//! geometry (PCA axis, nearest surface point) can be checked against it.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::frame::{CameraIntrinsics, Frame, FrameTruth, Instance, LogTruth};

/// A scene to render.
#[derive(Clone, Debug)]
pub struct Scene {
    pub intrinsics: CameraIntrinsics,
    pub world_from_camera: Isometry3<f64>,
    pub logs: Vec<LogTruth>,
    /// Render the ground plane `z = 0` (depth only, no instance) when `true`.
    pub ground: bool,
}

/// A rendered scene.
#[derive(Clone, Debug)]
pub struct Rendered {
    /// Depth, truth mask and pose filled in; RGB is grey.
    pub frame: Frame,
    /// One instance per visible log, in log order, score 1.
    pub instances: Vec<Instance>,
    /// For each instance, the index of its log in [`Scene::logs`].
    pub instance_log: Vec<usize>,
}

/// The ZED's 1280x720 mode with a ~85 degree horizontal field of view.
pub fn zed_720p() -> CameraIntrinsics {
    CameraIntrinsics {
        width: 1280,
        height: 720,
        fx: 700.0,
        fy: 700.0,
        cx: 639.5,
        cy: 359.5,
    }
}

/// A camera at `position` (world, z up) looking horizontally along heading `heading_rad`
/// (0 = world +x, counter-clockwise), tilted down by `tilt_down_rad`.
pub fn camera_pose(position: Point3<f64>, heading_rad: f64, tilt_down_rad: f64) -> Isometry3<f64> {
    let (st, ct) = tilt_down_rad.sin_cos();
    // Heading 0: optical x = world -y (right), y = down-ish, z = forward-and-down.
    let x = Vector3::new(0.0, -1.0, 0.0);
    let y = Vector3::new(-st, 0.0, -ct);
    let z = Vector3::new(ct, 0.0, -st);
    let tilted = Rotation3::from_basis_unchecked(&[x, y, z]);
    let heading = Rotation3::from_axis_angle(&Vector3::z_axis(), heading_rad);
    Isometry3::from_parts(
        Translation3::from(position.coords),
        UnitQuaternion::from_rotation_matrix(&(heading * tilted)),
    )
}

/// A log lying on the ground (`z = 0`): its axis centre at `(x, y)`, horizontal heading
/// `yaw_rad`, ends resting on the ground (so the axis is slightly inclined by the taper).
pub fn log_on_ground(
    id: u16,
    centre_xy: (f64, f64),
    yaw_rad: f64,
    length_m: f64,
    small_diameter_m: f64,
    large_diameter_m: f64,
) -> LogTruth {
    let dir = Vector3::new(yaw_rad.cos(), yaw_rad.sin(), 0.0);
    let centre = Point3::new(centre_xy.0, centre_xy.1, 0.0);
    let small = centre - dir * (length_m / 2.0);
    let large = centre + dir * (length_m / 2.0);
    LogTruth {
        id,
        small_end: Point3::new(small.x, small.y, small_diameter_m / 2.0),
        large_end: Point3::new(large.x, large.y, large_diameter_m / 2.0),
        small_diameter_m,
        large_diameter_m,
    }
}

/// The benchmark scene: 16 four-metre logs in 8 rows of 2, 3 m to 6 m ahead of a camera 2 m up,
/// tilted down 0.346 rad (the paper's unorganized experiment), 1280x720.
pub fn sixteen_logs() -> Scene {
    let mut logs = Vec::with_capacity(16);
    for row in 0..8_u16 {
        for side in 0..2_u16 {
            let k = f64::from(row * 2 + side);
            let x = 3.0 + 0.45 * f64::from(row);
            let y = if side == 0 { -2.3 } else { 2.3 };
            let yaw = std::f64::consts::FRAC_PI_2 + 0.12 * (k * 1.7).sin();
            let d_small = 0.18 + 0.01 * f64::from((row * 3 + side * 5) % 8);
            let d_large = d_small + 0.06;
            logs.push(log_on_ground(
                row * 2 + side + 1,
                (x, y),
                yaw,
                4.0,
                d_small,
                d_large,
            ));
        }
    }
    Scene {
        intrinsics: zed_720p(),
        world_from_camera: camera_pose(Point3::new(0.0, 0.0, 2.0), 0.0, 0.346),
        logs,
        ground: true,
    }
}

/// A log expressed in the camera frame, prepared for ray casting.
struct ConeInCamera {
    small_end: Vector3<f64>,
    axis: Vector3<f64>,
    length_m: f64,
    r_small_m: f64,
    taper: f64,
}

impl ConeInCamera {
    fn new(log: &LogTruth, camera_from_world: &Isometry3<f64>) -> Option<Self> {
        let small = camera_from_world * log.small_end;
        let large = camera_from_world * log.large_end;
        let axis = large - small;
        let length_m = axis.norm();
        (length_m > 1e-9).then(|| Self {
            small_end: small.coords,
            axis: axis / length_m,
            length_m,
            r_small_m: log.small_diameter_m / 2.0,
            taper: (log.large_diameter_m - log.small_diameter_m) / 2.0 / length_m,
        })
    }

    /// Smallest positive ray parameter `t` (point `t * ray`, `ray.z == 1`, so `t` is the depth)
    /// where the ray meets the cone's side or end caps.
    fn hit(&self, ray: &Vector3<f64>) -> Option<f64> {
        let da = ray.dot(&self.axis);
        let aa = self.small_end.dot(&self.axis);
        let d_perp = ray - self.axis * da;
        let a_perp = self.small_end - self.axis * aa;
        // |t d_perp - a_perp|^2 = (c0 + c1 t)^2 with r(s) = r_small + taper * s, s = t da - aa.
        let c0 = self.r_small_m - self.taper * aa;
        let c1 = self.taper * da;
        let qa = d_perp.norm_squared() - c1 * c1;
        let qb = -2.0 * (d_perp.dot(&a_perp) + c0 * c1);
        let qc = a_perp.norm_squared() - c0 * c0;
        let mut best: Option<f64> = None;
        let mut consider = |t: f64| {
            if t > 1e-6 && best.is_none_or(|b| t < b) {
                best = Some(t);
            }
        };
        let disc = qb * qb - 4.0 * qa * qc;
        if qa.abs() > 1e-12 && disc >= 0.0 {
            let sq = disc.sqrt();
            for t in [(-qb - sq) / (2.0 * qa), (-qb + sq) / (2.0 * qa)] {
                let s = t * da - aa;
                if (0.0..=self.length_m).contains(&s) && c0 + c1 * t > 0.0 {
                    consider(t);
                }
            }
        }
        if da.abs() > 1e-12 {
            for (s, r) in [
                (0.0, self.r_small_m),
                (self.length_m, self.r_small_m + self.taper * self.length_m),
            ] {
                let t = (s + aa) / da;
                if (ray * t - (self.small_end + self.axis * s)).norm_squared() <= r * r {
                    consider(t);
                }
            }
        }
        best
    }
}

/// Ray-casts `scene`: per pixel the nearest log (or the ground, or nothing).
pub fn render(scene: &Scene, index: u64) -> Rendered {
    let k = scene.intrinsics;
    let camera_from_world = scene.world_from_camera.inverse();
    let cones: Vec<Option<ConeInCamera>> = scene
        .logs
        .iter()
        .map(|log| ConeInCamera::new(log, &camera_from_world))
        .collect();
    let rotation: Matrix3<f64> = scene
        .world_from_camera
        .rotation
        .to_rotation_matrix()
        .into_inner();
    let camera_height_m = scene.world_from_camera.translation.vector.z;
    let mut depth_m = vec![0.0_f32; k.pixel_count()];
    let mut ids = vec![0_u16; k.pixel_count()];
    for v in 0..k.height {
        for u in 0..k.width {
            let ray = Vector3::new(
                (f64::from(u) - k.cx) / k.fx,
                (f64::from(v) - k.cy) / k.fy,
                1.0,
            );
            let mut best: Option<(f64, u16)> = None;
            for (i, cone) in cones.iter().enumerate() {
                if let Some(t) = cone.as_ref().and_then(|c| c.hit(&ray))
                    && best.is_none_or(|(b, _)| t < b)
                {
                    best = Some((t, i as u16 + 1));
                }
            }
            if best.is_none() && scene.ground {
                let down = (rotation * ray).z;
                if down < -1e-9 {
                    best = Some((camera_height_m / -down, 0));
                }
            }
            if let Some((t, id)) = best {
                let pixel = (v * k.width + u) as usize;
                depth_m[pixel] = t as f32;
                ids[pixel] = id;
            }
        }
    }
    let mut pixels_by_log: Vec<Vec<u32>> = vec![Vec::new(); scene.logs.len()];
    for (pixel, &id) in ids.iter().enumerate() {
        if id > 0 {
            pixels_by_log[usize::from(id) - 1].push(pixel as u32);
        }
    }
    let mut instances = Vec::new();
    let mut instance_log = Vec::new();
    for (log, pixels) in pixels_by_log.into_iter().enumerate() {
        if let Some(instance) = Instance::from_pixels(1.0, pixels, k.width) {
            instances.push(instance);
            instance_log.push(log);
        }
    }
    let frame = Frame {
        index,
        stamp_s: index as f64 / 15.0,
        intrinsics: k,
        rgb: vec![128; k.pixel_count() * 3],
        depth_m,
        world_from_camera: scene.world_from_camera,
        truth: Some(FrameTruth {
            instance_mask: Some(ids),
            world_from_camera: Some(scene.world_from_camera),
        }),
    };
    Rendered {
        frame,
        instances,
        instance_log,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_pose_looks_forward_and_down() {
        let pose = camera_pose(Point3::new(0.0, 0.0, 2.0), 0.0, 0.3);
        let forward = pose.rotation * Vector3::z();
        assert!((forward - Vector3::new(0.3_f64.cos(), 0.0, -0.3_f64.sin())).norm() < 1e-12);
        let right = pose.rotation * Vector3::x();
        assert!((right - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
        let turned = camera_pose(Point3::origin(), std::f64::consts::FRAC_PI_2, 0.0);
        assert!((turned.rotation * Vector3::z() - Vector3::y()).norm() < 1e-12);
    }

    #[test]
    fn rendered_depth_lies_on_the_log_surface() {
        let mut scene = sixteen_logs();
        scene.intrinsics = CameraIntrinsics {
            width: 320,
            height: 180,
            fx: 175.0,
            fy: 175.0,
            cx: 159.5,
            cy: 89.5,
        };
        let r = render(&scene, 0);
        assert!(r.instances.len() >= 10, "{} visible", r.instances.len());
        let k = scene.intrinsics;
        for (instance, &log_index) in r.instances.iter().zip(&r.instance_log) {
            let log = &scene.logs[log_index];
            let length = (log.large_end - log.small_end).norm();
            let axis = (log.large_end - log.small_end) / length;
            for &pixel in instance.pixels.iter().step_by(7) {
                let (u, v) = (pixel % k.width, pixel / k.width);
                let z = f64::from(r.frame.depth_m[pixel as usize]);
                let p = scene.world_from_camera * k.unproject(f64::from(u), f64::from(v), z);
                let s = (p - log.small_end).dot(&axis);
                let radial = ((p - log.small_end) - axis * s).norm();
                let radius = log.small_diameter_m / 2.0
                    + (log.large_diameter_m - log.small_diameter_m) / 2.0 * s / length;
                // On the side (radial = radius) or on a cap (s = 0 or s = length).
                let on_side = (radial - radius).abs() < 1e-4;
                let on_cap = s.abs() < 1e-4 || (s - length).abs() < 1e-4;
                assert!(on_side || on_cap, "log {log_index}: s {s} radial {radial}");
            }
        }
    }
}

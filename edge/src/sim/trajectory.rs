//! The loader's drive: a smoothed route, a stop-and-go speed profile, the camera on the upper
//! body (turned 90 degrees to the direction of travel, tilted down), and a SLAM-like pose whose
//! error grows with the distance travelled.

use std::f64::consts::{FRAC_PI_2, TAU};

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::geometry::derive_seed;
use super::scenario::{Route, Scenario, Side};
use super::world::Ground;

/// A smoothed route: a dense polyline with cumulative arc length.
#[derive(Clone, Debug)]
pub struct RoutePath {
    points: Vec<[f64; 2]>,
    /// Arc length from the start at each point (m).
    cum_m: Vec<f64>,
    closed: bool,
}

impl RoutePath {
    /// Catmull-Rom smoothing through the waypoints, 24 samples per segment.
    pub fn new(route: &Route) -> Self {
        let wp = &route.waypoints;
        let n = wp.len();
        let get = |i: isize| -> [f64; 2] {
            if route.closed {
                wp[i.rem_euclid(n as isize) as usize]
            } else {
                wp[i.clamp(0, n as isize - 1) as usize]
            }
        };
        let segments = if route.closed { n } else { n - 1 };
        let mut points = Vec::with_capacity(segments * 24 + 1);
        for s in 0..segments as isize {
            let (p0, p1, p2, p3) = (get(s - 1), get(s), get(s + 1), get(s + 2));
            for k in 0..24 {
                let t = f64::from(k) / 24.0;
                let (t2, t3) = (t * t, t * t * t);
                let c = |a: f64, b: f64, c: f64, d: f64| {
                    0.5 * (2.0 * b
                        + (-a + c) * t
                        + (2.0 * a - 5.0 * b + 4.0 * c - d) * t2
                        + (-a + 3.0 * b - 3.0 * c + d) * t3)
                };
                points.push([c(p0[0], p1[0], p2[0], p3[0]), c(p0[1], p1[1], p2[1], p3[1])]);
            }
        }
        points.push(if route.closed { wp[0] } else { wp[n - 1] });
        let mut cum_m = Vec::with_capacity(points.len());
        let mut acc = 0.0;
        for (i, p) in points.iter().enumerate() {
            if i > 0 {
                let q = points[i - 1];
                acc += (p[0] - q[0]).hypot(p[1] - q[1]);
            }
            cum_m.push(acc);
        }
        Self {
            points,
            cum_m,
            closed: route.closed,
        }
    }

    /// Total length of one pass (m).
    pub fn length_m(&self) -> f64 {
        self.cum_m.last().copied().unwrap_or(0.0)
    }

    /// Position and forward heading (rad from world x) after driving `driven_m`: closed routes
    /// loop; open routes are driven forwards, then in reverse (the heading stays the forward
    /// one: the machine reverses, it does not turn round).
    pub fn pose_after(&self, driven_m: f64) -> ([f64; 2], f64) {
        let len = self.length_m();
        if len <= 0.0 || self.points.len() < 2 {
            return (self.points.first().copied().unwrap_or([0.0, 0.0]), 0.0);
        }
        let s = if self.closed {
            driven_m.rem_euclid(len)
        } else {
            let m = driven_m.rem_euclid(2.0 * len);
            if m <= len { m } else { 2.0 * len - m }
        };
        let i = match self.cum_m.binary_search_by(|c| c.total_cmp(&s)) {
            Ok(i) | Err(i) => i.clamp(1, self.points.len() - 1),
        };
        let (a, b) = (self.points[i - 1], self.points[i]);
        let seg = (self.cum_m[i] - self.cum_m[i - 1]).max(1e-12);
        let t = ((s - self.cum_m[i - 1]) / seg).clamp(0.0, 1.0);
        let p = [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t];
        (p, (b[1] - a[1]).atan2(b[0] - a[0]))
    }

    /// Shortest distance from `p` to the route (m).
    pub fn distance_to(&self, p: [f64; 2]) -> f64 {
        self.points
            .windows(2)
            .map(|w| segment_distance(p, w[0], w[1]))
            .fold(f64::INFINITY, f64::min)
    }
}

/// Distance from point `p` to segment `ab` in the plane.
pub fn segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p[0] - a[0] - t * dx).hypot(p[1] - a[1] - t * dy)
}

/// Every frame's time, distance driven, true camera pose and SLAM-like pose.
#[derive(Clone, Debug)]
pub struct Trajectory {
    pub stamps_s: Vec<f64>,
    pub driven_m: Vec<f64>,
    pub world_from_camera_true: Vec<Isometry3<f64>>,
    pub world_from_camera_slam: Vec<Isometry3<f64>>,
}

/// The optical frame (x right, y down, z forward) in the body frame (x forward, y left, z up).
fn body_from_optical() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(
        0.0, 0.0, 1.0, //
        -1.0, 0.0, 0.0, //
        0.0, -1.0, 0.0,
    ))
}

impl Trajectory {
    /// Computes all frames of `scenario` over `ground`.
    pub fn new(scenario: &Scenario, route: &RoutePath, ground: &Ground, seed: u64) -> Self {
        let n = scenario.frames as usize;
        let total_s = scenario.duration_s;
        let a = scenario.route.speed_variation;
        let cycles = (total_s / 25.0).round().max(1.0);
        let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, &[0x7A17]));
        let sway_phase: [f64; 2] = [
            rand::RngExt::random::<f64>(&mut rng) * TAU,
            rand::RngExt::random::<f64>(&mut rng) * TAU,
        ];
        let side = match scenario.camera.side {
            Side::Left => FRAC_PI_2,
            Side::Right => -FRAC_PI_2,
        };
        let tilt = Rotation3::from_axis_angle(&Vector3::y_axis(), scenario.camera.tilt_rad);
        let mut out = Self {
            stamps_s: Vec::with_capacity(n),
            driven_m: Vec::with_capacity(n),
            world_from_camera_true: Vec::with_capacity(n),
            world_from_camera_slam: Vec::with_capacity(n),
        };
        for i in 0..n {
            let t = i as f64 * total_s / n as f64;
            let x = t / total_s;
            // Speed D/T (1 - a cos(2 pi k x)): stop-and-go, monotone, ends at D.
            let driven = scenario.distance_m * (x - a * (TAU * cycles * x).sin() / (TAU * cycles));
            let (p, heading) = route.pose_after(driven);
            let z = ground.height_m(p[0], p[1]) + scenario.camera.height_m;
            let yaw = heading + side;
            // Terrain slope under the machine plus a slow sway.
            let (gx, gy) = ground.gradient(p[0], p[1]);
            let (c, s) = (yaw.cos(), yaw.sin());
            let slope_fwd = gx * c + gy * s;
            let slope_left = -gx * s + gy * c;
            let sway = scenario.camera.sway_rad;
            let pitch = -slope_fwd.atan() + sway * (0.7 * t + sway_phase[0]).sin();
            let roll = slope_left.atan() + sway * (0.45 * t + sway_phase[1]).sin();
            let world_from_body = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw)
                * Rotation3::from_axis_angle(&Vector3::y_axis(), pitch)
                * Rotation3::from_axis_angle(&Vector3::x_axis(), roll);
            let rot = world_from_body * tilt * body_from_optical();
            out.stamps_s.push(t);
            out.driven_m.push(driven);
            out.world_from_camera_true.push(Isometry3::from_parts(
                Translation3::new(p[0], p[1], z),
                UnitQuaternion::from_rotation_matrix(&rot),
            ));
        }
        out.world_from_camera_slam = slam_poses(scenario, &out, seed);
        out
    }
}

/// Drift: a translation error integrated along the distance driven in a slowly wandering
/// direction, scaled so its RMSE over the whole run is `drift_fraction * distance`; a heading
/// error growing with distance (rotating about the start); white per-frame jitter.
fn slam_poses(scenario: &Scenario, traj: &Trajectory, seed: u64) -> Vec<Isometry3<f64>> {
    let slam = &scenario.slam;
    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, &[0x51A4]));
    let mut uniform = || rand::RngExt::random::<f64>(&mut rng);
    let (phi0, psi0, wander) = (uniform() * TAU, uniform() * TAU, 20.0 + 40.0 * uniform());
    let yaw_sign = if uniform() < 0.5 { -1.0 } else { 1.0 };
    let n = traj.stamps_s.len();
    let mut raw = Vec::with_capacity(n);
    let mut e = Vector3::zeros();
    let mut last = 0.0;
    for &d in &traj.driven_m {
        let step = d - last;
        last = d;
        let phi = phi0 + 1.5 * (d / wander).sin();
        let psi = psi0 + d / (0.7 * wander);
        e += Vector3::new(phi.cos(), phi.sin(), 0.3 * psi.sin()) * step;
        raw.push(e);
    }
    let start = traj
        .world_from_camera_true
        .first()
        .map_or_else(Point3::origin, |p| Point3::from(p.translation.vector));
    let yaw_at = |d: f64| yaw_sign * slam.yaw_drift_rad_per_m * d;
    // Position error from the heading drift alone, per frame.
    let from_yaw: Vec<Vector3<f64>> = traj
        .world_from_camera_true
        .iter()
        .zip(&traj.driven_m)
        .map(|(p, &d)| {
            let rel = p.translation.vector - start.coords;
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_at(d)) * rel - rel
        })
        .collect();
    // Scale the translation drift so the combined position RMSE is drift_fraction * distance:
    // sum |s e + y|^2 = n target^2, solved for s >= 0.
    let total = traj.driven_m.last().copied().unwrap_or(0.0);
    let target2 = (slam.drift_fraction * total).powi(2) * n as f64;
    let a: f64 = raw.iter().map(Vector3::norm_squared).sum();
    let b: f64 = raw.iter().zip(&from_yaw).map(|(e, y)| e.dot(y)).sum();
    let c: f64 = from_yaw.iter().map(Vector3::norm_squared).sum();
    let disc = b * b - a * (c - target2);
    let scale = if a > 1e-12 && disc >= 0.0 {
        ((-b + disc.sqrt()) / a).max(0.0)
    } else {
        0.0
    };
    let mut jitter_rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, &[0x717E]));
    let mut normal = || -> f64 { StandardNormal.sample(&mut jitter_rng) };
    traj.world_from_camera_true
        .iter()
        .zip(&raw)
        .zip(&traj.driven_m)
        .map(|((truth, e), &d)| {
            let yaw = yaw_at(d) + slam.jitter_rad * normal();
            let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
            let jitter = Vector3::new(normal(), normal(), normal()) * slam.jitter_m;
            let about_start = Isometry3::from_parts(Translation3::from(start.coords), rot)
                * Isometry3::from_parts(
                    Translation3::from(-start.coords),
                    UnitQuaternion::identity(),
                );
            Isometry3::from_parts(
                Translation3::from(e * scale + jitter),
                UnitQuaternion::identity(),
            ) * about_start
                * truth
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scenario;

    #[test]
    fn route_is_driven_with_the_scenario_distance_and_frame_count() {
        for s in [
            scenario::sparse(),
            scenario::dense(),
            scenario::unorganized(),
        ] {
            let route = RoutePath::new(&s.route);
            let ground = Ground::flat();
            let traj = Trajectory::new(&s, &route, &ground, 1);
            assert_eq!(traj.stamps_s.len() as u64, s.frames);
            // Distance along the frames (sum of steps) ~ the scenario's distance.
            let last = traj.driven_m.last().copied().unwrap();
            let step = s.distance_m / s.frames as f64;
            assert!(
                (last - s.distance_m).abs() < 3.0 * step,
                "{}: {last}",
                s.name
            );
            let mut path_len = 0.0;
            for w in traj.world_from_camera_true.windows(2) {
                path_len += (w[1].translation.vector - w[0].translation.vector).norm();
            }
            assert!(
                (path_len - s.distance_m).abs() / s.distance_m < 0.03,
                "{}: travelled {path_len}",
                s.name
            );
        }
    }

    #[test]
    fn camera_looks_sideways_and_down() {
        let s = scenario::sparse();
        let route = RoutePath::new(&s.route);
        let traj = Trajectory::new(&s, &route, &Ground::flat(), 1);
        let pose = traj.world_from_camera_true[0];
        let forward = pose.rotation * Vector3::z();
        // Start heading is -y; the upper body turned left looks along +x, tilted 0.504 rad.
        assert!(forward.x > 0.8, "{forward:?}");
        assert!((forward.z + (0.504f64).sin()).abs() < 0.03, "{forward:?}");
        let down = pose.rotation * Vector3::y();
        assert!(down.z < -0.8);
        assert!((pose.translation.vector.z - 2.0).abs() < 1e-9);
    }

    #[test]
    fn slam_drift_rmse_matches_the_fraction() {
        let s = scenario::unorganized();
        let route = RoutePath::new(&s.route);
        let traj = Trajectory::new(&s, &route, &Ground::flat(), 5);
        let n = traj.stamps_s.len() as f64;
        let mse: f64 = traj
            .world_from_camera_true
            .iter()
            .zip(&traj.world_from_camera_slam)
            .map(|(a, b)| (a.translation.vector - b.translation.vector).norm_squared())
            .sum::<f64>()
            / n;
        let frac = mse.sqrt() / s.distance_m;
        // Drift is scaled to 0.08 %; the per-frame jitter adds a little.
        assert!(frac > 0.00078 && frac < 0.00085, "{frac}");
    }
}

//! The crane hook: execute a grip at a target pose; the world removes the log if (and only if)
//! the target has the true log inside the grapple's graspable range, and reports the result.
//!
//! The graspable-range test is a function `fn(&GripTarget, &LogTruth) -> bool` so the one in
//! `loggrip_common::graspable` (METHOD.md eq. 1-11) can be plugged in; [`default_grasp_test`]
//! is this module's own reading of the same equations, used until then.

use nalgebra::{Matrix3, Point3, Rotation3, UnitQuaternion, Vector3};

use super::geometry::frustum_centroid_from_small_end_m;
use super::world::World;
use crate::frame::LogTruth;

/// Where and how the grapple closes: its centre (the centre of the graspable area) and its
/// orientation. Grapple frame (METHOD.md): x across the jaws, y up, z along the log.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GripTarget {
    pub position_world: Point3<f64>,
    pub world_from_grapple: UnitQuaternion<f64>,
}

impl GripTarget {
    /// A level grapple at `position_world` with its z axis along the horizontal part of
    /// `log_axis_world` and y up.
    pub fn level(position_world: Point3<f64>, log_axis_world: Vector3<f64>) -> Self {
        let z = Vector3::new(log_axis_world.x, log_axis_world.y, 0.0);
        let z = if z.norm() > 1e-9 {
            z.normalize()
        } else {
            Vector3::x()
        };
        let y = Vector3::z();
        let x = y.cross(&z);
        let m = Matrix3::from_columns(&[x, y, z]);
        Self {
            position_world,
            world_from_grapple: UnitQuaternion::from_rotation_matrix(
                &Rotation3::from_matrix_unchecked(m),
            ),
        }
    }
}

/// Decides whether a grip at a target holds a given true log.
pub type GraspTest = fn(&GripTarget, &LogTruth) -> bool;

/// What a grip did.
#[derive(Clone, Debug, PartialEq)]
pub enum GripOutcome {
    /// The log was gripped and removed from the world.
    Gripped { log_id: u16 },
    /// Nothing was gripped; `nearest_log_id` is the log whose axis passes closest to the
    /// target (`None` when the world has no logs left).
    Missed {
        nearest_log_id: Option<u16>,
        distance_m: f64,
    },
}

/// The result of [`execute_grip`].
#[derive(Clone, Debug, PartialEq)]
pub struct GripReport {
    pub outcome: GripOutcome,
    pub logs_left: usize,
}

/// Grapple dimensions (Nansei BHS10MMR-3, METHOD.md).
pub mod grapple {
    pub const R: f64 = 0.660;
    pub const L: f64 = 1.430;
    pub const H: f64 = 0.458;
    pub const HC: f64 = 0.035;
    pub const W: f64 = 0.402;
}

/// The true log's cross-section centre at the grip station (the axis point nearest the
/// target), in the grapple frame, and the log axis in the grapple frame (pointing along +z);
/// `None` when the station lies beyond the log's ends by more than half the grapple width.
pub fn log_in_grapple(target: &GripTarget, log: &LogTruth) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let axis = log.large_end - log.small_end;
    let len = axis.norm();
    if len < 1e-9 {
        return None;
    }
    let e = axis / len;
    let s = (target.position_world - log.small_end).dot(&e);
    if s < -grapple::W / 2.0 || s > len + grapple::W / 2.0 {
        return None;
    }
    let centre = log.small_end + e * s.clamp(0.0, len);
    let inv = target.world_from_grapple.inverse();
    let c = inv * (centre - target.position_world);
    let mut a = inv * e;
    if a.z < 0.0 {
        a = -a;
    }
    Some((c, a))
}

/// METHOD.md `P_in` = A and B and C and D and E and F and G for the log's cross-section centre.
pub fn default_grasp_test(target: &GripTarget, log: &LogTruth) -> bool {
    use grapple::{H, HC, L, R, W};
    let Some((c, a)) = log_in_grapple(target, log) else {
        return false;
    };
    let (x, y) = (c.x, c.y);
    let b = H / 2.0 + HC;
    let a1 = -L / 2.0 + (R * R - (H + HC) * (H + HC)).sqrt();
    let a2 = -a1;
    let in_a = (x - a1).powi(2) + (y - b).powi(2) <= R * R;
    let in_b = (x - a2).powi(2) + (y - b).powi(2) <= R * R;
    let in_c = -L / 2.0 < x && x < L / 2.0;
    let in_d = y < H / 2.0;
    // E: the trapezoid from the bottom edge (y = b - R, |x| <= L/2) up to the pivots.
    let in_e = y >= b - R && y <= b && {
        let frac = (y - (b - R)) / R;
        let half = L / 2.0 + (a2 - L / 2.0) * frac;
        x.abs() <= half
    };
    let roll = a.y.atan2(a.z).abs();
    let yaw = a.x.atan2(a.z).abs();
    let in_f = H - 2.0 * y > 0.0 && roll < ((H - 2.0 * y) / (2.0 * W)).atan();
    let in_g = L - 2.0 * x.abs() > 0.0 && yaw < ((L - 2.0 * x.abs()) / (2.0 * W)).atan();
    in_a && in_b && in_c && in_d && in_e && in_f && in_g
}

/// Executes a grip: among the logs that `test` says are held, removes the one whose
/// cross-section centre is nearest the grapple centre.
pub fn execute_grip(world: &mut World, target: &GripTarget, test: GraspTest) -> GripReport {
    let mut held: Option<(u16, f64)> = None;
    let mut nearest: Option<(u16, f64)> = None;
    for log in &world.logs {
        let t = &log.truth;
        let d = axis_distance(&target.position_world, t);
        if nearest.is_none_or(|(_, best)| d < best) {
            nearest = Some((t.id, d));
        }
        if test(target, t) && held.is_none_or(|(_, best)| d < best) {
            held = Some((t.id, d));
        }
    }
    let outcome = match held {
        Some((id, _)) => {
            world.remove_log(id);
            GripOutcome::Gripped { log_id: id }
        }
        None => GripOutcome::Missed {
            nearest_log_id: nearest.map(|n| n.0),
            distance_m: nearest.map_or(f64::INFINITY, |n| n.1),
        },
    };
    GripReport {
        outcome,
        logs_left: world.logs.len(),
    }
}

/// Distance from `p` to a log's axis segment (m).
fn axis_distance(p: &Point3<f64>, log: &LogTruth) -> f64 {
    let ab = log.large_end - log.small_end;
    let len2 = ab.norm_squared();
    let t = if len2 > 0.0 {
        ((p - log.small_end).dot(&ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p - (log.small_end + ab * t)).norm()
}

/// The paper's true grip point: on the log's top surface above its centre of gravity.
pub fn true_grip_point(log: &LogTruth) -> Point3<f64> {
    let ab = log.large_end - log.small_end;
    let len = ab.norm();
    let (r1, r2) = (log.small_diameter_m / 2.0, log.large_diameter_m / 2.0);
    let s = frustum_centroid_from_small_end_m(len, r1, r2);
    let centre = log.small_end + ab * (s / len.max(1e-12));
    let r = r1 + (r2 - r1) * s / len.max(1e-12);
    centre + Vector3::z() * r
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scenario;
    use crate::sim::trajectory::RoutePath;

    fn log() -> LogTruth {
        LogTruth {
            id: 1,
            small_end: Point3::new(0.0, 0.0, 0.15),
            large_end: Point3::new(4.0, 0.0, 0.15),
            small_diameter_m: 0.3,
            large_diameter_m: 0.3,
        }
    }

    #[test]
    fn grip_on_the_top_surface_is_graspable() {
        let l = log();
        let top = true_grip_point(&l);
        assert!((top - Point3::new(2.0, 0.0, 0.3)).norm() < 1e-9);
        // Grapple centre on the top surface: the log centre is 0.15 m below (y = -0.15).
        assert!(default_grasp_test(&GripTarget::level(top, Vector3::x()), &l));
        // 0.5 m to the side along x of the grapple: outside C / arms.
        let side = GripTarget::level(top + Vector3::new(0.0, 0.8, 0.0), Vector3::x());
        assert!(!default_grasp_test(&side, &l));
        // Too high above the log: the centre is below the sweep (E).
        let high = GripTarget::level(top + Vector3::new(0.0, 0.0, 0.6), Vector3::x());
        assert!(!default_grasp_test(&high, &l));
        // Across the log (yaw error 90 degrees): not graspable.
        let across = GripTarget::level(top, Vector3::y());
        assert!(!default_grasp_test(&across, &l));
        // Beyond the log's end.
        let beyond = GripTarget::level(Point3::new(4.6, 0.0, 0.3), Vector3::x());
        assert!(!default_grasp_test(&beyond, &l));
    }

    #[test]
    fn hand_computed_pivot_position() {
        use grapple::{H, HC, L, R};
        let a1 = -L / 2.0 + (R * R - (H + HC) * (H + HC)).sqrt();
        assert!((a1 + 0.276).abs() < 0.002, "{a1}");
    }

    #[test]
    fn executing_a_grip_removes_the_log_only_when_graspable() {
        let s = scenario::sparse();
        let mut world = World::build(&s, &RoutePath::new(&s.route), 1);
        let target_log = world.logs[2].truth;
        let axis = target_log.large_end - target_log.small_end;
        let miss = GripTarget::level(true_grip_point(&target_log) + Vector3::z() * 1.0, axis);
        let report = execute_grip(&mut world, &miss, default_grasp_test);
        assert!(matches!(
            report.outcome,
            GripOutcome::Missed { nearest_log_id: Some(3), .. }
        ));
        assert_eq!(report.logs_left, 5);
        let hit = GripTarget::level(true_grip_point(&target_log), axis);
        let report = execute_grip(&mut world, &hit, default_grasp_test);
        assert_eq!(report.outcome, GripOutcome::Gripped { log_id: 3 });
        assert_eq!(report.logs_left, 4);
        assert!(world.logs.iter().all(|l| l.truth.id != 3));
        assert_eq!(world.version, 1);
    }
}

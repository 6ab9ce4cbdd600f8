//! The crane hook: execute a grip at a target pose; the world removes every log the target has
//! inside the grapple's graspable range (one, or several for a bundle grip, or two logs so thin
//! and close that one grip holds both), and reports the result: the hook counts the logs lifted.
//!
//! The graspable-range test is a plain function `fn(&GripTarget, &LogTruth) -> bool`
//! ([`GraspTest`]); the default, [`default_grasp_test`], is `loggrip_common::graspable`
//! (METHOD.md eq. 1-11, with its documented reconstructions): the true log's cross-section centre
//! at the grip station must be in `P_in` ("on the border" does not hold a log). In addition the
//! station must lie on the log, give or take half the arm width: a grapple closing beyond a log's
//! end holds nothing (the paper's verdict ignores this; a crane cannot).

use loggrip_common::graspable::{self, Frustum, Grapple, GraspClass};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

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
    /// The grapple for an estimate (grip point + log axis), as `loggrip_common::graspable`
    /// places it: z along the axis, y world up made orthogonal to it. `None` for a vertical or
    /// zero axis or a non-finite point.
    pub fn from_estimate(grip_point_world: Point3<f64>, axis_world: Vector3<f64>) -> Option<Self> {
        let pose = graspable::world_from_grapple(&grip_point_world, &axis_world)?;
        Some(Self {
            position_world: grip_point_world,
            world_from_grapple: pose.rotation,
        })
    }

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

    /// The grapple pose as an isometry.
    pub fn world_from_grapple_pose(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(self.position_world.coords),
            self.world_from_grapple,
        )
    }
}

/// Decides whether a grip at a target holds a given true log.
pub type GraspTest = fn(&GripTarget, &LogTruth) -> bool;

/// What a grip did.
#[derive(Clone, Debug, PartialEq)]
pub enum GripOutcome {
    /// The logs held (nearest the grapple centre first), removed from the world.
    Gripped { log_ids: Vec<u16> },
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

/// `loggrip_common::graspable`'s verdict is `Graspable` and the grip station lies on the log
/// (within half the arm width beyond an end).
pub fn default_grasp_test(target: &GripTarget, log: &LogTruth) -> bool {
    frustum_held(target, &log.frustum())
}

/// [`default_grasp_test`] for a log given as a frustum.
pub fn frustum_held(target: &GripTarget, f: &Frustum) -> bool {
    let grapple = Grapple::default();
    let Some(section) = graspable::cross_section_in_grapple(&target.world_from_grapple_pose(), f)
    else {
        return false;
    };
    let Some(axis) = f.axis_unit() else {
        return false;
    };
    let station = target.world_from_grapple_pose() * section.centre_in_grapple;
    let s = (station - f.small_end).dot(&axis);
    let on_log = s >= -grapple.arm_width_m / 2.0 && s <= f.length_m() + grapple.arm_width_m / 2.0;
    on_log && grapple.verdict(&section).class == GraspClass::Graspable
}

/// Executes a grip: removes every log that `test` says is held, and counts them.
pub fn execute_grip(world: &mut World, target: &GripTarget, test: GraspTest) -> GripReport {
    let mut held: Vec<(u16, f64)> = Vec::new();
    let mut nearest: Option<(u16, f64)> = None;
    for log in &world.logs {
        let t = &log.truth;
        let d = axis_distance(&target.position_world, t);
        if nearest.is_none_or(|(_, best)| d < best) {
            nearest = Some((t.id, d));
        }
        if test(target, t) {
            held.push((t.id, d));
        }
    }
    held.sort_by(|a, b| a.1.total_cmp(&b.1));
    let outcome = if held.is_empty() {
        GripOutcome::Missed {
            nearest_log_id: nearest.map(|n| n.0),
            distance_m: nearest.map_or(f64::INFINITY, |n| n.1),
        }
    } else {
        for (id, _) in &held {
            world.remove_log(*id);
        }
        GripOutcome::Gripped {
            log_ids: held.into_iter().map(|(id, _)| id).collect(),
        }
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
pub fn true_grip_point(log: &LogTruth) -> Option<Point3<f64>> {
    log.frustum().true_grip_point()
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
        let top = true_grip_point(&l).unwrap();
        assert!((top - Point3::new(2.0, 0.0, 0.3)).norm() < 1e-9);
        // Grapple centre on the top surface: the log centre is 0.15 m below (y = -0.15).
        assert!(default_grasp_test(
            &GripTarget::level(top, Vector3::x()),
            &l
        ));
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
    fn estimate_targets_match_level_targets_for_level_logs() {
        let a = GripTarget::from_estimate(Point3::new(1.0, 2.0, 0.3), Vector3::new(3.0, 1.0, 0.0))
            .unwrap();
        let b = GripTarget::level(Point3::new(1.0, 2.0, 0.3), Vector3::new(3.0, 1.0, 0.0));
        assert!(a.world_from_grapple.angle_to(&b.world_from_grapple) < 1e-9);
        assert!(GripTarget::from_estimate(Point3::origin(), Vector3::z()).is_none());
    }

    /// Bundles of the dense pile's bottom layer, placed from the true logs as if the fused
    /// method had modelled them perfectly: the hook lifts every member.
    #[test]
    fn a_bundle_grip_on_the_pile_lifts_every_member() {
        use crate::grip::bundle::{BundleConfig, find_bundles};
        use crate::grip::fused::LogModel;
        use crate::grip::tests::estimate;

        let s = scenario::dense();
        let mut world = World::build(&s, &RoutePath::new(&s.route), 1);
        let bottom: Vec<LogTruth> = world
            .logs
            .iter()
            .map(|l| l.truth)
            .filter(|t| f64::midpoint(t.small_end.z, t.large_end.z) < 0.3)
            .collect();
        assert!(bottom.len() >= 5, "{}", bottom.len());
        let estimates: Vec<_> = bottom
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let mut e = estimate(i, 4.0, true);
                e.log_model = Some(LogModel {
                    small_end: t.small_end,
                    large_end: t.large_end,
                    small_radius_m: t.small_diameter_m / 2.0,
                    large_radius_m: t.large_diameter_m / 2.0,
                    ends_seen: [true, true],
                });
                e.sigma_m = Some([0.02, 0.05, 0.01]);
                e
            })
            .collect();
        let bundles = find_bundles(
            &estimates,
            &|_| true,
            &[],
            &Point3::new(0.0, -4.6, 2.0),
            &Grapple::default(),
            &BundleConfig::default(),
        );
        assert!(!bundles.is_empty(), "no bundle in the pile's bottom layer");
        let b = &bundles[0];
        let target = GripTarget::from_estimate(b.grip_point_in_world, b.axis_in_world.into_inner())
            .expect("target");
        let before = world.logs.len();
        let report = execute_grip(&mut world, &target, default_grasp_test);
        let GripOutcome::Gripped { log_ids } = &report.outcome else {
            panic!("missed: {:?} ({b:?})", report.outcome);
        };
        let members: Vec<u16> = b
            .track_ids
            .iter()
            .map(|t| bottom[t.0 as usize].id)
            .collect();
        for id in &members {
            assert!(log_ids.contains(id), "{log_ids:?} lacks member {id}");
        }
        assert_eq!(report.logs_left, before - log_ids.len());
        assert!(log_ids.len() >= 2);
    }

    #[test]
    fn executing_a_grip_removes_the_log_only_when_graspable() {
        let s = scenario::sparse();
        let mut world = World::build(&s, &RoutePath::new(&s.route), 1);
        let target_log = world.logs[2].truth;
        let axis = target_log.large_end - target_log.small_end;
        let miss = GripTarget::level(
            true_grip_point(&target_log).unwrap() + Vector3::z() * 1.0,
            axis,
        );
        let report = execute_grip(&mut world, &miss, default_grasp_test);
        assert!(matches!(
            report.outcome,
            GripOutcome::Missed {
                nearest_log_id: Some(3),
                ..
            }
        ));
        assert_eq!(report.logs_left, 5);
        let hit = GripTarget::level(true_grip_point(&target_log).unwrap(), axis);
        let report = execute_grip(&mut world, &hit, default_grasp_test);
        assert_eq!(report.outcome, GripOutcome::Gripped { log_ids: vec![3] });
        assert_eq!(report.logs_left, 4);
        assert!(world.logs.iter().all(|l| l.truth.id != 3));
        assert_eq!(world.version, 1);
    }
}

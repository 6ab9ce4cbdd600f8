//! The crane the edge drives: the [`Crane`] trait, and [`SimCrane`], the simulator's crane hook
//! behind it. A real crane controller implements the same trait.
//!
//! The pipeline thread ([`crate::feed`]) owns the crane. It hands it the authority's
//! [`CraneDirective`]s as they come and polls it once per camera frame; the crane's
//! [`CraneReport`]s go back to the authority (`grip_started`, `grip_finished`). A crane never
//! moves but on a [`CraneDirective::Grip`]: the authority issues one only for an accepted,
//! fresh approval (docs/safety.md).

use std::time::Duration;

use nalgebra::{Point3, Vector3};

use crate::control::{CraneDirective, CraneOrder, GripResult};
use crate::sim::crane::{GripOutcome, GripTarget};
use crate::sim::source::FrameSource;

/// What a crane tells the authority.
#[derive(Clone, Debug, PartialEq)]
pub enum CraneReport {
    /// The grip began.
    Started { order: CraneOrder },
    /// The grip is over: done, missed, stopped, or impossible.
    Finished {
        order: CraneOrder,
        result: GripResult,
        /// Logs left in the world afterwards, when the crane can know (the simulator).
        logs_left: Option<usize>,
    },
}

/// A crane driven by the authority's directives.
pub trait Crane: Send {
    /// Obeys one directive: starts a grip, or stops the one named. Returns what it can report
    /// at once (a start, or the end of a stopped or refused grip).
    fn obey(&mut self, directive: CraneDirective) -> Vec<CraneReport>;

    /// Called once per camera frame, after that frame's directives. `world` is the source the
    /// frames come from: a simulated crane acts on its world, a real controller ignores it.
    /// Returns the grips that ended.
    fn poll(&mut self, world: &mut dyn FrameSource) -> Vec<CraneReport>;
}

/// A grip in progress: the order and the frame at which it completes.
struct Swing {
    order: CraneOrder,
    frames_left: u64,
}

/// The simulator's crane: a grip takes a fixed number of camera frames (the crane swings
/// while the camera keeps looking), a stop before the end aborts it with the log left where it
/// lies, and only a grip that ran to its end closes the grapple on the world
/// ([`FrameSource::execute_grip`]), which decides from the true log whether it holds.
pub struct SimCrane {
    grip_frames: u64,
    swing: Option<Swing>,
}

impl SimCrane {
    /// A crane whose grips take `grip_duration` of frames at `frame_rate_hz`.
    pub fn new(grip_duration: Duration, frame_rate_hz: f64) -> Self {
        let frames = (grip_duration.as_secs_f64() * frame_rate_hz).ceil();
        Self {
            grip_frames: if frames.is_finite() && frames > 0.0 {
                frames as u64
            } else {
                0
            },
            swing: None,
        }
    }

    /// The grip in progress, if any.
    pub fn busy_with(&self) -> Option<&CraneOrder> {
        self.swing.as_ref().map(|s| &s.order)
    }
}

impl Crane for SimCrane {
    fn obey(&mut self, directive: CraneDirective) -> Vec<CraneReport> {
        match directive {
            CraneDirective::Grip(order) => {
                if let Some(busy) = &self.swing {
                    // The authority orders one grip at a time; a second is refused, not queued.
                    let reason = format!("crane busy with {}", busy.order.candidate);
                    return vec![CraneReport::Finished {
                        order,
                        result: GripResult::Failed { reason },
                        logs_left: None,
                    }];
                }
                self.swing = Some(Swing {
                    order: order.clone(),
                    frames_left: self.grip_frames,
                });
                vec![CraneReport::Started { order }]
            }
            CraneDirective::Stop { candidate, reason } => self
                .swing
                .take_if(|s| s.order.candidate == candidate)
                .map(|s| CraneReport::Finished {
                    order: s.order,
                    result: GripResult::Failed {
                        reason: format!("stopped: {reason}"),
                    },
                    logs_left: None,
                })
                .into_iter()
                .collect(),
        }
    }

    fn poll(&mut self, world: &mut dyn FrameSource) -> Vec<CraneReport> {
        let Some(swing) = self.swing.as_mut() else {
            return Vec::new();
        };
        if swing.frames_left > 0 {
            swing.frames_left -= 1;
            return Vec::new();
        }
        let Some(swing) = self.swing.take() else {
            return Vec::new();
        };
        let (result, logs_left) = close_grapple(world, &swing.order);
        vec![CraneReport::Finished {
            order: swing.order,
            result,
            logs_left,
        }]
    }
}

/// Closes the grapple at the approved pose on the source's world; also returns how many logs
/// the world has left, when the source knows.
fn close_grapple(source: &mut dyn FrameSource, order: &CraneOrder) -> (GripResult, Option<usize>) {
    let point = Point3::from(order.grip_surface_world_m);
    let axis = Vector3::from(order.axis_world);
    let Some(target) = GripTarget::from_estimate(point, axis) else {
        let result = GripResult::Failed {
            reason: "the approved grip pose is degenerate".into(),
        };
        return (result, None);
    };
    let Some(report) = source.execute_grip(&target) else {
        let result = GripResult::Failed {
            reason: "this source has no crane (a recording)".into(),
        };
        return (result, None);
    };
    let result = match report.outcome {
        GripOutcome::Gripped { log_ids } => GripResult::Done {
            logs_lifted: u32::try_from(log_ids.len()).unwrap_or(u32::MAX),
        },
        GripOutcome::Missed {
            nearest_log_id,
            distance_m,
        } => GripResult::Failed {
            reason: match nearest_log_id {
                Some(id) => {
                    format!(
                        "missed: the nearest log ({id}) is {distance_m:.2} m from the grip point"
                    )
                }
                None => "missed: no logs left".into(),
            },
        },
    };
    (result, Some(report.logs_left))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::StopReason;
    use crate::sim::crane::true_grip_point;
    use crate::sim::source::{SourceOptions, open_source};
    use loggrip_common::protocol::{CandidateId, OperatorId};

    fn order(candidate: u64, at: Point3<f64>, axis: Vector3<f64>) -> CraneOrder {
        CraneOrder {
            candidate: CandidateId(candidate),
            track_ids: Vec::new(),
            grip_surface_world_m: at.coords.into(),
            grip_axis_world_m: None,
            axis_world: axis.into(),
            approved_by: OperatorId::new("anna").unwrap(),
        }
    }

    fn sparse() -> Box<dyn FrameSource> {
        open_source(
            "sim:sparse",
            &SourceOptions {
                frames: Some(1),
                threads: Some(1),
                ..SourceOptions::default()
            },
        )
        .unwrap()
    }

    #[test]
    fn a_grip_takes_its_frames_then_lifts_the_true_log() {
        let mut world = sparse();
        let log = world.logs_truth().unwrap()[0];
        let at = true_grip_point(&log).unwrap();
        let axis = (log.large_end - log.small_end).normalize();
        // 0.3 s at 10 Hz: three frames of swing.
        let mut crane = SimCrane::new(Duration::from_millis(300), 10.0);
        let started = crane.obey(CraneDirective::Grip(order(1, at, axis)));
        assert!(matches!(started.as_slice(), [CraneReport::Started { .. }]));
        // A second grip while busy is refused, not queued.
        let refused = crane.obey(CraneDirective::Grip(order(2, at, axis)));
        assert!(matches!(
            refused.as_slice(),
            [CraneReport::Finished {
                result: GripResult::Failed { .. },
                ..
            }]
        ));
        for _ in 0..3 {
            assert!(crane.poll(world.as_mut()).is_empty());
        }
        let done = crane.poll(world.as_mut());
        let [
            CraneReport::Finished {
                result, logs_left, ..
            },
        ] = done.as_slice()
        else {
            panic!("{done:?}");
        };
        assert_eq!(*result, GripResult::Done { logs_lifted: 1 });
        assert_eq!(*logs_left, Some(4));
        assert!(crane.busy_with().is_none());
    }

    #[test]
    fn a_stopped_grip_leaves_the_log_and_a_missed_one_says_by_how_much() {
        let mut world = sparse();
        let log = world.logs_truth().unwrap()[0];
        let at = true_grip_point(&log).unwrap();
        let axis = (log.large_end - log.small_end).normalize();
        let mut crane = SimCrane::new(Duration::from_secs(1), 10.0);
        crane.obey(CraneDirective::Grip(order(1, at, axis)));
        // A stop for another candidate does nothing; for this one it ends the grip.
        assert!(
            crane
                .obey(CraneDirective::Stop {
                    candidate: CandidateId(9),
                    reason: StopReason::Hold,
                })
                .is_empty()
        );
        let stopped = crane.obey(CraneDirective::Stop {
            candidate: CandidateId(1),
            reason: StopReason::Watchdog,
        });
        assert!(
            matches!(stopped.as_slice(), [CraneReport::Finished { result: GripResult::Failed { reason }, .. }] if reason.contains("watchdog"))
        );
        assert!(crane.poll(world.as_mut()).is_empty());
        assert_eq!(world.logs_truth().unwrap().len(), 5);
        // Two metres beside the log: missed, and the report says which log was nearest.
        let mut crane = SimCrane::new(Duration::ZERO, 10.0);
        crane.obey(CraneDirective::Grip(order(
            2,
            at + Vector3::z().cross(&axis).normalize() * 2.0,
            axis,
        )));
        let missed = crane.poll(world.as_mut());
        assert!(
            matches!(missed.as_slice(), [CraneReport::Finished { result: GripResult::Failed { reason }, logs_left: Some(5), .. }] if reason.starts_with("missed")),
            "{missed:?}"
        );
    }
}

//! The pipeline's own thread: reads the source at its frame rate, runs [`Pipeline::process`],
//! and hands finished frames to the async side through a bounded tokio channel (back-pressure:
//! when the network side falls behind, the pipeline waits instead of queueing frames).
//!
//! The thread also drives the source's crane hook (the simulator's), because the crane acts on
//! the world the frames come from. It obeys [`CraneDirective`]s only: a grip takes
//! [`Pacing::grip_duration`] of frames (the crane swings while the camera keeps looking), a
//! `Stop` before the end aborts it with the log left where it lies, and only a grip that ran to
//! its end reaches the world.

use std::time::{Duration, Instant};

use loggrip_common::protocol::unix_now_ns;

use nalgebra::{Point3, Vector3};

use crate::control::{CraneDirective, CraneOrder, GripResult};
use crate::pipeline::{FrameOutput, Pipeline};
use crate::sim::crane::{GripOutcome, GripTarget};
use crate::sim::source::FrameSource;

/// What the pipeline thread sends.
#[derive(Debug)]
pub enum Feed {
    Frame(Box<FrameOutput>),
    /// A frame the source or the segmenter could not deliver; the feed goes on.
    Skipped {
        frame: Option<u64>,
        reason: String,
    },
    /// The crane began the ordered grip.
    GripStarted {
        order: CraneOrder,
    },
    /// The grip is over: done, missed, stopped, or impossible on this source.
    GripFinished {
        order: CraneOrder,
        result: GripResult,
    },
    /// The last log of the source's world was loaded (sent before [`Feed::End`] when
    /// [`Pacing::until_cleared`] is set).
    Cleared,
    /// The source has no more frames.
    End,
}

/// Pacing of the pipeline thread.
#[derive(Clone, Copy, Debug)]
pub struct Pacing {
    /// Frames per second to deliver; `None` = as fast as the pipeline runs.
    pub rate_hz: Option<f64>,
    /// Stop after this many frames.
    pub max_frames: Option<u64>,
    /// How long a grip takes, counted in source frames at the source's rate.
    pub grip_duration: Duration,
    /// End the feed when a grip leaves the source's world without logs (simulator demos).
    pub until_cleared: bool,
}

/// The two ends the async side holds.
pub struct FeedHandle {
    pub feed: tokio::sync::mpsc::Receiver<Feed>,
    pub crane: tokio::sync::mpsc::Sender<CraneDirective>,
}

/// Starts the pipeline thread. It stops at the end of the source, after `max_frames`, or when
/// the receiver is dropped.
pub fn spawn(
    mut source: Box<dyn FrameSource>,
    mut pipeline: Pipeline,
    pacing: Pacing,
) -> std::io::Result<FeedHandle> {
    let (tx, rx) = tokio::sync::mpsc::channel::<Feed>(4);
    let (crane_tx, mut crane_rx) = tokio::sync::mpsc::channel::<CraneDirective>(8);
    std::thread::Builder::new()
        .name("loggrip-pipeline".into())
        .spawn(move || run(source.as_mut(), &mut pipeline, pacing, &tx, &mut crane_rx))?;
    Ok(FeedHandle {
        feed: rx,
        crane: crane_tx,
    })
}

/// A grip in progress: the order and the frame at which it completes.
struct Swing {
    order: CraneOrder,
    done_at_frame: u64,
}

/// Applies the directives that arrived; returns what to report.
fn steer(
    crane_rx: &mut tokio::sync::mpsc::Receiver<CraneDirective>,
    swing: &mut Option<Swing>,
    delivered: u64,
    grip_frames: u64,
) -> Vec<Feed> {
    let mut reports = Vec::new();
    while let Ok(directive) = crane_rx.try_recv() {
        match directive {
            CraneDirective::Grip(order) => {
                if let Some(busy) = swing.as_ref() {
                    // The authority orders one grip at a time; a second is refused, not queued.
                    reports.push(Feed::GripFinished {
                        order,
                        result: GripResult::Failed {
                            reason: format!("crane busy with {}", busy.order.candidate),
                        },
                    });
                    continue;
                }
                reports.push(Feed::GripStarted {
                    order: order.clone(),
                });
                *swing = Some(Swing {
                    order,
                    done_at_frame: delivered + grip_frames,
                });
            }
            CraneDirective::Stop { candidate, reason } => {
                if let Some(s) = swing.take_if(|s| s.order.candidate == candidate) {
                    reports.push(Feed::GripFinished {
                        order: s.order,
                        result: GripResult::Failed {
                            reason: format!("stopped: {reason}"),
                        },
                    });
                }
            }
        }
    }
    reports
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
        GripOutcome::Gripped { .. } => GripResult::Done { logs_lifted: 1 },
        GripOutcome::Missed {
            nearest_log_id,
            distance_m,
        } => GripResult::Failed {
            reason: match nearest_log_id {
                Some(id) => format!(
                    "missed: the nearest log ({id}) is {distance_m:.2} m from the grip point"
                ),
                None => "missed: no logs left".into(),
            },
        },
    };
    (result, Some(report.logs_left))
}

fn run(
    source: &mut dyn FrameSource,
    pipeline: &mut Pipeline,
    pacing: Pacing,
    tx: &tokio::sync::mpsc::Sender<Feed>,
    crane_rx: &mut tokio::sync::mpsc::Receiver<CraneDirective>,
) {
    let grip_frames = (pacing.grip_duration.as_secs_f64() * source.frame_rate_hz()).ceil() as u64;
    let mut swing: Option<Swing> = None;
    let period = pacing
        .rate_hz
        .filter(|r| r.is_finite() && *r > 0.0)
        .map(|r| Duration::from_secs_f64(1.0 / r));
    let start = Instant::now();
    let mut delivered: u64 = 0;
    loop {
        if pacing.max_frames.is_some_and(|n| delivered >= n) {
            let _ = tx.blocking_send(Feed::End);
            return;
        }
        if let Some(period) = period {
            let due = start + period.mul_f64(delivered as f64);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
        let mut reports = steer(crane_rx, &mut swing, delivered, grip_frames);
        let mut cleared = false;
        if let Some(s) = swing.take_if(|s| delivered >= s.done_at_frame) {
            let (result, logs_left) = close_grapple(source, &s.order);
            cleared = logs_left == Some(0);
            reports.push(Feed::GripFinished {
                order: s.order,
                result,
            });
        }
        if cleared && pacing.until_cleared {
            reports.push(Feed::Cleared);
            reports.push(Feed::End);
        }
        for report in reports {
            let end = matches!(report, Feed::End);
            if tx.blocking_send(report).is_err() || end {
                return;
            }
        }
        let item = match source.next_frame() {
            None => {
                let _ = tx.blocking_send(Feed::End);
                return;
            }
            Some(Err(e)) => Feed::Skipped {
                frame: None,
                reason: e.to_string(),
            },
            Some(Ok(frame)) => match pipeline.process(&frame, unix_now_ns()) {
                Ok(out) => Feed::Frame(Box::new(out)),
                Err(e) => Feed::Skipped {
                    frame: Some(frame.index),
                    reason: e.to_string(),
                },
            },
        };
        delivered += 1;
        // Back-pressure: wait for the network side rather than drop a frame silently.
        if tx.blocking_send(item).is_err() {
            return;
        }
    }
}

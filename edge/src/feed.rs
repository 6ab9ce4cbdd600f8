//! The pipeline's own thread: reads the source at its frame rate, runs [`Pipeline::process`],
//! and hands finished frames to the async side through a bounded tokio channel (back-pressure:
//! when the network side falls behind, the pipeline waits instead of queueing frames).
//!
//! The thread also drives the [`Crane`] (the simulator's acts on the world the frames come
//! from): it hands it the authority's [`CraneDirective`]s as they arrive and polls it once per
//! frame, and sends its reports on with the frames.

use std::time::{Duration, Instant};

use loggrip_common::protocol::unix_now_ns;

use crate::control::{Choices, CraneDirective, CraneOrder, GripResult};
use crate::crane::{Crane, CraneReport};
use crate::pipeline::{FrameOutput, Pipeline};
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
    /// End the feed when a grip leaves the source's world without logs (simulator demos).
    pub until_cleared: bool,
}

/// The two ends the async side holds.
pub struct FeedHandle {
    pub feed: tokio::sync::mpsc::Receiver<Feed>,
    pub crane: tokio::sync::mpsc::Sender<CraneDirective>,
    /// The operator's choices, read by the pipeline before each frame.
    pub choices: tokio::sync::watch::Sender<Choices>,
}

/// Starts the pipeline thread. It stops at the end of the source, after `max_frames`, or when
/// the receiver is dropped.
pub fn spawn(
    mut source: Box<dyn FrameSource>,
    mut pipeline: Pipeline,
    mut crane: Box<dyn Crane>,
    pacing: Pacing,
) -> std::io::Result<FeedHandle> {
    let (tx, rx) = tokio::sync::mpsc::channel::<Feed>(4);
    let (crane_tx, mut crane_rx) = tokio::sync::mpsc::channel::<CraneDirective>(8);
    let (choices_tx, mut choices_rx) = tokio::sync::watch::channel(Choices::default());
    std::thread::Builder::new()
        .name("loggrip-pipeline".into())
        .spawn(move || {
            run(
                source.as_mut(),
                &mut pipeline,
                crane.as_mut(),
                pacing,
                &tx,
                &mut crane_rx,
                &mut choices_rx,
            );
        })?;
    Ok(FeedHandle {
        feed: rx,
        crane: crane_tx,
        choices: choices_tx,
    })
}

fn run(
    source: &mut dyn FrameSource,
    pipeline: &mut Pipeline,
    crane: &mut dyn Crane,
    pacing: Pacing,
    tx: &tokio::sync::mpsc::Sender<Feed>,
    crane_rx: &mut tokio::sync::mpsc::Receiver<CraneDirective>,
    choices_rx: &mut tokio::sync::watch::Receiver<Choices>,
) {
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
        let mut crane_reports = Vec::new();
        while let Ok(directive) = crane_rx.try_recv() {
            crane_reports.extend(crane.obey(directive));
        }
        crane_reports.extend(crane.poll(source));
        let mut cleared = false;
        let mut reports = Vec::new();
        for report in crane_reports {
            reports.push(match report {
                CraneReport::Started { order } => Feed::GripStarted { order },
                CraneReport::Finished {
                    order,
                    result,
                    logs_left,
                } => {
                    cleared |= logs_left == Some(0);
                    if matches!(result, GripResult::Done { .. }) {
                        pipeline.forget(&order.track_ids);
                    }
                    Feed::GripFinished { order, result }
                }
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
        if choices_rx.has_changed().unwrap_or(false) {
            pipeline.set_choices(choices_rx.borrow_and_update().clone());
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

//! The pipeline's own thread: reads the source at its frame rate, runs [`Pipeline::process`],
//! and hands finished frames to the async side through a bounded tokio channel (back-pressure:
//! when the network side falls behind, the pipeline waits instead of queueing frames).

use std::time::{Duration, Instant};

use loggrip_common::protocol::unix_now_ns;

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
}

/// Starts the pipeline thread. It stops at the end of the source, after `max_frames`, or when
/// the receiver is dropped.
pub fn spawn(
    mut source: Box<dyn FrameSource>,
    mut pipeline: Pipeline,
    pacing: Pacing,
) -> std::io::Result<tokio::sync::mpsc::Receiver<Feed>> {
    let (tx, rx) = tokio::sync::mpsc::channel::<Feed>(2);
    std::thread::Builder::new()
        .name("loggrip-pipeline".into())
        .spawn(move || run(source.as_mut(), &mut pipeline, pacing, &tx))?;
    Ok(rx)
}

fn run(
    source: &mut dyn FrameSource,
    pipeline: &mut Pipeline,
    pacing: Pacing,
    tx: &tokio::sync::mpsc::Sender<Feed>,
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

//! `--source ros2:...`: live ROS 2 topics read straight from Zenoh, as `rmw_zenoh` publishes them,
//! without a ROS installation. `rmw_zenoh` puts a topic's CDR messages on the key
//! `<domain>/<topic without its leading slash>/<DDS type name>/<type hash>`, e.g.
//! `0/zed/zed_node/pose/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_...`; the edge
//! subscribes with a wildcard for the hash (and, for the pose, the type), so it matches any
//! ROS 2 distribution's type hashes.
//!
//! Messages arrive on Zenoh's threads and wait in a bounded queue; when the pipeline falls
//! behind, the newest messages are dropped and counted rather than memory growing.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::time::{Duration, Instant};

use loggrip_common::cli::{SessionMode, ZenohArgs};
use zenoh::Wait as _;

use super::assemble::{AssembleStats, Assembler};
use super::spec::Ros2Spec;
use crate::frame::{CameraIntrinsics, Frame, LogTruth};
use crate::sim::source::{FrameSource, SourceError};

/// The DDS type names `rmw_zenoh` puts in its keys.
pub const IMAGE_TYPE: &str = "sensor_msgs::msg::dds_::Image_";
pub const CAMERA_INFO_TYPE: &str = "sensor_msgs::msg::dds_::CameraInfo_";

/// Messages waiting for the pipeline, at most.
const QUEUE: usize = 64;
/// The source logs what it received and dropped every this many frames.
const REPORT_EVERY: u64 = 150;
/// With no message for this long, `next_frame` reports it (and goes on waiting).
const SILENCE: Duration = Duration::from_secs(5);

/// One received message: topic, DDS type name, CDR payload.
type Received = (String, String, Vec<u8>);

/// The key expression of `topic` of type `type_name` (`*` = any) in `domain`, any type hash.
pub fn topic_key(domain: u32, topic: &str, type_name: &str) -> String {
    format!("{domain}/{}/{type_name}/*", topic.trim_start_matches('/'))
}

/// The topic and type name of an `rmw_zenoh` key (`<domain>/<topic...>/<type>/<hash>`).
pub fn parse_key(key: &str) -> Option<(String, String)> {
    let mut chunks: Vec<&str> = key.split('/').collect();
    if chunks.len() < 4 {
        return None;
    }
    chunks.pop(); // the type hash
    let type_name = chunks.pop()?.to_owned();
    Some((format!("/{}", chunks[1..].join("/")), type_name))
}

/// Live ROS 2 topics as a frame source.
pub struct Ros2Source {
    label: PathBuf,
    _session: zenoh::Session,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    rx: Receiver<Received>,
    dropped: Arc<AtomicU64>,
    assembler: Assembler,
    intrinsics: CameraIntrinsics,
    frames: u64,
}

impl Ros2Source {
    /// Connects, subscribes to the four topics and waits (up to `spec.wait_s`) for the first
    /// camera info.
    pub fn open(spec: &Ros2Spec) -> Result<Self, SourceError> {
        let label = PathBuf::from(format!("ros2 domain {}", spec.domain));
        let fail = |detail: String| SourceError::Stream {
            path: label.clone(),
            detail,
        };
        let args = ZenohArgs {
            config: None,
            mode: Some(SessionMode::Client),
            connect: spec.connect.clone(),
            listen: Vec::new(),
        };
        let config = loggrip_net::zenoh_config(&args).map_err(|e| fail(e.to_string()))?;
        let session = zenoh::open(config).wait().map_err(|e| {
            fail(format!(
                "cannot open a Zenoh session to {:?}: {e}",
                spec.connect
            ))
        })?;
        let (tx, rx) = std::sync::mpsc::sync_channel::<Received>(QUEUE);
        let dropped = Arc::new(AtomicU64::new(0));
        let t = &spec.assemble.topics;
        let keys = [
            topic_key(spec.domain, &t.colour, IMAGE_TYPE),
            topic_key(spec.domain, &t.depth, IMAGE_TYPE),
            topic_key(spec.domain, &t.camera_info, CAMERA_INFO_TYPE),
            topic_key(spec.domain, &t.pose, "*"),
        ];
        let mut subscribers = Vec::new();
        for key in keys {
            let (tx, dropped): (SyncSender<Received>, _) = (tx.clone(), dropped.clone());
            let subscriber = session
                .declare_subscriber(key.clone())
                .callback(move |sample| {
                    let Some((topic, type_name)) = parse_key(sample.key_expr().as_str()) else {
                        return;
                    };
                    let payload = sample.payload().to_bytes().into_owned();
                    if let Err(TrySendError::Full(_)) = tx.try_send((topic, type_name, payload)) {
                        dropped.fetch_add(1, Ordering::Relaxed);
                    }
                })
                .wait()
                .map_err(|e| fail(format!("cannot subscribe to {key}: {e}")))?;
            subscribers.push(subscriber);
        }
        let mut assembler = Assembler::new(spec.assemble.clone());
        let deadline = Instant::now() + Duration::from_secs_f64(spec.wait_s);
        while assembler.intrinsics().is_none() {
            let left = deadline.saturating_duration_since(Instant::now());
            match rx.recv_timeout(left) {
                Ok((topic, type_name, payload)) => {
                    let _ = assembler.push(&topic, Some(&type_name), &payload);
                }
                Err(_) => {
                    return Err(fail(format!(
                        "no camera info on {} within {} s (messages seen: {:?})",
                        topic_key(spec.domain, &t.camera_info, CAMERA_INFO_TYPE),
                        spec.wait_s,
                        assembler.stats().messages
                    )));
                }
            }
        }
        let intrinsics = assembler.intrinsics().expect("checked above");
        Ok(Self {
            label,
            _session: session,
            _subscribers: subscribers,
            rx,
            dropped,
            assembler,
            intrinsics,
            frames: 0,
        })
    }

    /// What was received and dropped so far, and the messages lost to a full queue.
    pub fn stats(&self) -> (AssembleStats, u64) {
        (self.assembler.stats(), self.dropped.load(Ordering::Relaxed))
    }

    /// Logs [`Self::stats`] (every [`REPORT_EVERY`] frames, and at the end).
    fn report(&self) {
        let (stats, queue_dropped) = self.stats();
        tracing::info!(
            "{}: {} frames; queue dropped {queue_dropped}; {}",
            self.label.display(),
            self.frames,
            serde_json::to_string(&stats).unwrap_or_default()
        );
    }
}

impl FrameSource for Ros2Source {
    fn intrinsics(&self) -> CameraIntrinsics {
        self.intrinsics
    }

    fn next_frame(&mut self) -> Option<Result<Frame, SourceError>> {
        loop {
            if let Some(frame) = self.assembler.next_frame() {
                self.frames += 1;
                if self.frames.is_multiple_of(REPORT_EVERY) {
                    self.report();
                }
                return Some(frame.map_err(|e| SourceError::Stream {
                    path: self.label.clone(),
                    detail: e.to_string(),
                }));
            }
            match self.rx.recv_timeout(SILENCE) {
                Ok((topic, type_name, payload)) => {
                    if let Err(e) = self.assembler.push(&topic, Some(&type_name), &payload) {
                        tracing::debug!("{}: {e}", self.label.display());
                    }
                }
                Err(RecvTimeoutError::Timeout) => {
                    return Some(Err(SourceError::Stream {
                        path: self.label.clone(),
                        detail: format!(
                            "no ROS 2 message for {} s (received so far: {:?})",
                            SILENCE.as_secs(),
                            self.assembler.stats().messages
                        ),
                    }));
                }
                Err(RecvTimeoutError::Disconnected) => {
                    self.report();
                    return None;
                }
            }
        }
    }

    fn logs_truth(&self) -> Option<Vec<LogTruth>> {
        None
    }

    fn frame_rate_hz(&self) -> f64 {
        15.0
    }

    fn len_hint(&self) -> Option<u64> {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_follow_rmw_zenoh() {
        assert_eq!(
            topic_key(0, "/zed/zed_node/rgb/image_rect_color", IMAGE_TYPE),
            "0/zed/zed_node/rgb/image_rect_color/sensor_msgs::msg::dds_::Image_/*"
        );
        let key = "7/zed/zed_node/pose/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_abc";
        assert_eq!(
            parse_key(key),
            Some((
                "/zed/zed_node/pose".to_owned(),
                "geometry_msgs::msg::dds_::PoseStamped_".to_owned()
            ))
        );
        assert_eq!(parse_key("0/chatter"), None);
    }
}

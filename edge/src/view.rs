//! What the edge sends for people to look at, beside detections and candidates: a downsampled
//! JPEG of the camera image and a quantized, downsampled point cloud of the tracked logs, each at
//! its own rate (capture time, so a replay at another speed keeps the same frames).
//!
//! The JPEG carries no overlay: viewers draw masks from `Detections` of the same frame. Both
//! products are built in the pipeline thread from the frame, the instances and the tracks; no
//! network here.

use loggrip_common::protocol::edge_to_operator::{CameraFrame, LogCloud, TrackCloud};
use loggrip_common::protocol::{MAX_POINTS_PER_LOG, TrackId};

use crate::frame::{Frame, Instance};
use crate::track::TrackFrame;

/// Rates and sizes of the view products. `Default` fits a cellular link's 2 Mbit/s with room
/// to spare (docs/protocol.md has the measured figures).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewConfig {
    /// Camera frames per second of capture time; 0 = none.
    pub camera_hz: f64,
    /// Width of the JPEG (pixels); the height keeps the aspect ratio. Never upscaled.
    pub camera_width_px: u32,
    /// JPEG quality, 1..=100.
    pub jpeg_quality: u8,
    /// Point clouds per second of capture time; 0 = none.
    pub cloud_hz: f64,
    /// Quantization step of the cloud (m).
    pub cloud_step_m: f32,
    /// Most points per log (evenly subsampled).
    pub cloud_points_per_log: usize,
}

impl Default for ViewConfig {
    fn default() -> Self {
        Self {
            camera_hz: 2.0,
            camera_width_px: 640,
            jpeg_quality: 70,
            cloud_hz: 2.0,
            cloud_step_m: 0.01,
            cloud_points_per_log: 400,
        }
    }
}

/// Why a view product could not be built.
#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    #[error("frame {frame}: the RGB image has {found} bytes, {expected} expected")]
    WrongRgbSize {
        frame: u64,
        found: usize,
        expected: usize,
    },
    #[error("frame {frame}: JPEG encoding failed: {detail}")]
    Jpeg { frame: u64, detail: String },
}

/// The view products of one frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ViewProducts {
    pub camera: Option<CameraFrame>,
    pub cloud: Option<LogCloud>,
}

/// Builds the view products at their rates.
#[derive(Clone, Debug)]
pub struct Views {
    config: ViewConfig,
    last_camera_s: Option<f64>,
    last_cloud_s: Option<f64>,
}

/// `true` when a product at `rate_hz` is due at `now_s`, given the last one at `last_s`.
fn due(rate_hz: f64, last_s: Option<f64>, now_s: f64) -> bool {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return false;
    }
    // A little slack, so that 2 Hz from a 13.5 Hz camera is every 7th frame, not every 8th.
    last_s.is_none_or(|last| now_s < last || now_s - last >= 0.95 / rate_hz)
}

impl Views {
    pub fn new(config: ViewConfig) -> Self {
        Self {
            config,
            last_camera_s: None,
            last_cloud_s: None,
        }
    }

    pub fn config(&self) -> &ViewConfig {
        &self.config
    }

    /// The products due at this frame. `capture_time_ns` is stamped on them.
    pub fn frame(
        &mut self,
        frame: &Frame,
        capture_time_ns: i64,
        instances: &[Instance],
        tracks: &TrackFrame,
    ) -> Result<ViewProducts, ViewError> {
        let mut out = ViewProducts::default();
        let now_s = frame.stamp_s;
        if due(self.config.camera_hz, self.last_camera_s, now_s) {
            self.last_camera_s = Some(now_s);
            out.camera = Some(camera_frame(frame, capture_time_ns, &self.config)?);
        }
        if due(self.config.cloud_hz, self.last_cloud_s, now_s) {
            self.last_cloud_s = Some(now_s);
            out.cloud = Some(log_cloud(
                frame,
                capture_time_ns,
                instances,
                tracks,
                &self.config,
            ));
        }
        Ok(out)
    }
}

/// The frame's RGB image, box-filtered down to `camera_width_px` and JPEG-encoded.
pub fn camera_frame(
    frame: &Frame,
    capture_time_ns: i64,
    config: &ViewConfig,
) -> Result<CameraFrame, ViewError> {
    let k = frame.intrinsics;
    let (sw, sh) = (k.width as usize, k.height as usize);
    if frame.rgb.len() != sw * sh * 3 || sw == 0 || sh == 0 {
        return Err(ViewError::WrongRgbSize {
            frame: frame.index,
            found: frame.rgb.len(),
            expected: sw * sh * 3,
        });
    }
    let w = (config.camera_width_px as usize).clamp(1, sw);
    let h = ((sh * w + sw / 2) / sw).max(1);
    let small = if w == sw {
        frame.rgb.clone()
    } else {
        downsample(&frame.rgb, sw, sh, w, h)
    };
    let mut jpeg = Vec::with_capacity(w * h / 4);
    let encoder = image::codecs::jpeg::JpegEncoder::new_with_quality(
        &mut jpeg,
        config.jpeg_quality.clamp(1, 100),
    );
    image::ImageEncoder::write_image(
        encoder,
        &small,
        w as u32,
        h as u32,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| ViewError::Jpeg {
        frame: frame.index,
        detail: e.to_string(),
    })?;
    Ok(CameraFrame {
        frame_id: frame.index,
        capture_time_ns,
        source_width: k.width,
        source_height: k.height,
        source_intrinsics_px: [k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32],
        width: w as u32,
        height: h as u32,
        jpeg,
    })
}

/// Area-average downsampling of an RGB8 image from `sw`x`sh` to `w`x`h` (`w <= sw`, `h <= sh`).
fn downsample(rgb: &[u8], sw: usize, sh: usize, w: usize, h: usize) -> Vec<u8> {
    let mut out = vec![0u8; w * h * 3];
    for y in 0..h {
        let (y0, y1) = (y * sh / h, ((y + 1) * sh / h).max(y * sh / h + 1));
        for x in 0..w {
            let (x0, x1) = (x * sw / w, ((x + 1) * sw / w).max(x * sw / w + 1));
            let mut sum = [0u32; 3];
            for row in rgb[y0 * sw * 3..y1 * sw * 3].chunks_exact(sw * 3) {
                for px in row[x0 * 3..x1 * 3].chunks_exact(3) {
                    sum[0] += u32::from(px[0]);
                    sum[1] += u32::from(px[1]);
                    sum[2] += u32::from(px[2]);
                }
            }
            let n = ((y1 - y0) * (x1 - x0)) as u32;
            let o = (y * w + x) * 3;
            for c in 0..3 {
                out[o + c] = ((sum[c] + n / 2) / n) as u8;
            }
        }
    }
    out
}

/// The world points under each reported track's mask (valid depth only), evenly subsampled to
/// `cloud_points_per_log` and quantized relative to the camera position.
pub fn log_cloud(
    frame: &Frame,
    capture_time_ns: i64,
    instances: &[Instance],
    tracks: &TrackFrame,
    config: &ViewConfig,
) -> LogCloud {
    let k = frame.intrinsics;
    let origin = frame.world_from_camera.translation.vector;
    let step = f64::from(config.cloud_step_m.max(1e-4));
    let limit = config.cloud_points_per_log.clamp(1, MAX_POINTS_PER_LOG);
    let mut logs: Vec<TrackCloud> = Vec::new();
    for t in tracks.per_instance.iter().flatten().filter(|t| t.reported) {
        let Some(instance) = instances.get(t.instance) else {
            continue;
        };
        let valid: Vec<u32> = instance
            .pixels
            .iter()
            .copied()
            .filter(|&p| {
                frame
                    .depth_m
                    .get(p as usize)
                    .is_some_and(|z| z.is_finite() && *z > 0.0)
            })
            .collect();
        if valid.is_empty() {
            continue;
        }
        let stride = valid.len().div_ceil(limit);
        let mut points = Vec::with_capacity(valid.len() / stride + 1);
        for &p in valid.iter().step_by(stride) {
            let (u, v) = (p % k.width, p / k.width);
            let z = f64::from(frame.depth_m[p as usize]);
            let world = frame.world_from_camera * k.unproject(f64::from(u), f64::from(v), z);
            let q = (world.coords - origin) / step;
            if q.iter()
                .all(|c| c.is_finite() && c.abs() <= f64::from(i16::MAX))
            {
                points.push([q.x.round() as i16, q.y.round() as i16, q.z.round() as i16]);
            }
        }
        push_points(&mut logs, t.track_id, points);
    }
    LogCloud {
        frame_id: frame.index,
        capture_time_ns,
        origin_world_m: origin.into(),
        step_m: step as f32,
        logs,
    }
}

/// Adds `points` to the track's entry (one track can own two instances only by mistake; their
/// points then share one entry).
fn push_points(logs: &mut Vec<TrackCloud>, track_id: TrackId, points: Vec<[i16; 3]>) {
    if let Some(entry) = logs.iter_mut().find(|l| l.track_id == track_id) {
        entry.points.extend(points);
        entry.points.truncate(MAX_POINTS_PER_LOG);
    } else {
        logs.push(TrackCloud { track_id, points });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::Segmenter;
    use crate::segment::oracle::{DetectorErrorModel, OracleSegmenter};
    use crate::sim::source::{SourceOptions, open_source};
    use crate::track::{SortTracker, TrackerConfig};
    use loggrip_common::protocol::{MachineId, Sender, SessionEpoch, SiteId, decode};

    #[test]
    fn views_come_at_their_rates_and_decode() {
        let mut source = open_source(
            "sim:sparse",
            &SourceOptions {
                frames: Some(30),
                threads: Some(1),
                ..SourceOptions::default()
            },
        )
        .unwrap();
        let mut segmenter = OracleSegmenter::new(DetectorErrorModel::perfect());
        let mut tracker = SortTracker::new(TrackerConfig::default());
        let mut views = Views::new(ViewConfig::default());
        let mut sender = Sender::new(
            SiteId::new("t").unwrap(),
            MachineId::new("m").unwrap(),
            SessionEpoch(1),
        );
        let (mut cameras, mut clouds, mut points) = (0, 0, 0);
        let mut first_time_s = None;
        let mut last_time_s = 0.0;
        while let Some(frame) = source.next_frame() {
            let frame = frame.unwrap();
            first_time_s.get_or_insert(frame.stamp_s);
            last_time_s = frame.stamp_s;
            let instances = segmenter.segment(&frame).unwrap();
            let tracks = tracker.update(&instances);
            let out = views.frame(&frame, 7, &instances, &tracks).unwrap();
            if let Some(c) = out.camera {
                cameras += 1;
                assert_eq!((c.width, c.height), (640, 360));
                assert_eq!((c.source_width, c.source_height), (1280, 720));
                let bytes = sender.encode(c.clone(), 0).unwrap();
                assert_eq!(decode::<CameraFrame>(&bytes).unwrap().body, c);
                let img = image::load_from_memory(&c.jpeg).unwrap();
                assert_eq!((img.width(), img.height()), (640, 360));
            }
            if let Some(cloud) = out.cloud {
                clouds += 1;
                for log in &cloud.logs {
                    assert!(log.points.len() <= 400);
                    points += log.points.len();
                    // Points lie near the ground (logs are at most 0.5 m thick).
                    for q in &log.points {
                        let p = cloud.point_world_m(*q);
                        assert!((-0.5..1.0).contains(&p[2]), "{p:?}");
                    }
                }
                let bytes = sender.encode(cloud.clone(), 0).unwrap();
                assert_eq!(decode::<LogCloud>(&bytes).unwrap().body, cloud);
            }
        }
        let span_s = last_time_s - first_time_s.unwrap();
        // 2 Hz over about 2.1 s of capture time: the first frame and then every 0.5 s.
        let expected = (span_s * 2.0).floor() as usize + 1;
        assert_eq!(cameras, expected, "over {span_s:.2} s");
        assert_eq!(clouds, expected);
        assert!(points > 100, "{points} points");
    }

    #[test]
    fn downsampling_averages_areas() {
        // 4x2 image: left half black, right half white -> 2x1: black, white.
        let mut rgb = vec![0u8; 4 * 2 * 3];
        for y in 0..2 {
            for x in 2..4 {
                rgb[(y * 4 + x) * 3..(y * 4 + x) * 3 + 3].copy_from_slice(&[255, 255, 255]);
            }
        }
        assert_eq!(downsample(&rgb, 4, 2, 2, 1), vec![0, 0, 0, 255, 255, 255]);
        // Odd sizes keep every output pixel covered.
        let out = downsample(&[100u8; 5 * 3 * 3], 5, 3, 2, 2);
        assert!(out.iter().all(|&v| v == 100));
    }

    #[test]
    fn rates_of_zero_send_nothing() {
        assert!(!due(0.0, None, 1.0));
        assert!(!due(f64::NAN, None, 1.0));
        assert!(due(2.0, None, 0.0));
        assert!(!due(2.0, Some(0.0), 0.4));
        assert!(due(2.0, Some(0.0), 0.48));
        // Time going back (a looped recording) starts over.
        assert!(due(2.0, Some(5.0), 1.0));
    }
}

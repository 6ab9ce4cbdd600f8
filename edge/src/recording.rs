//! Recording format v1 (`loggrip-recording/1`): a directory in the TUM RGB-D layout plus a
//! `camera.json`; the writer ([`RecordingWriter`]) and the reader ([`RecordingSource`], a
//! [`FrameSource`]). The contract is in `docs/recording.md`; other tools write it too.
//!
//! ```text
//! DIR/camera.json          {"format": "loggrip-recording/1", width, height, fx, fy, cx, cy,
//!                            depth_scale, baseline_m?}
//! DIR/rgb.txt, depth.txt   TUM lists: `TIMESTAMP PATH`, `#` comments
//! DIR/groundtruth.txt      TUM trajectory `TIMESTAMP tx ty tz qx qy qz qw` = world_from_camera
//!                            (the pose the edge uses)
//! DIR/logs.json            optional truth: logs as truncated cones
//! DIR/mask.txt             optional truth: 16-bit instance PNGs (0 = background, k = log id)
//! DIR/truth_poses.txt      optional truth (loggrip extension): the true world_from_camera
//! ```
//!
//! RGB, depth, pose (and the optional files) are associated by nearest timestamp within 20 ms;
//! RGB frames without a depth image and a pose in that window are skipped (counted in
//! [`RecordingSource::skipped`]). The reader never panics: every problem comes back as a
//! [`SourceError`] naming the file and the line.

use std::fmt::Write as _;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{DynamicImage, ImageBuffer, Luma, Rgb};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

use crate::frame::{CameraIntrinsics, Frame, FrameTruth, LogTruth};
use crate::sim::source::{FrameSource, SourceError};

/// The `format` value of a v1 recording.
pub const FORMAT_V1: &str = "loggrip-recording/1";
/// Association window (s).
pub const MAX_TIME_DIFF_S: f64 = 0.02;
/// Depth PNG units per metre written by [`RecordingWriter`] (1000 = millimetres).
pub const DEFAULT_DEPTH_SCALE: f64 = 1000.0;

/// `camera.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraFile {
    pub format: String,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// PNG units per metre (1000 = mm).
    pub depth_scale: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub baseline_m: Option<f64>,
}

impl CameraFile {
    pub fn new(intrinsics: &CameraIntrinsics, depth_scale: f64, baseline_m: Option<f64>) -> Self {
        Self {
            format: FORMAT_V1.to_owned(),
            width: intrinsics.width,
            height: intrinsics.height,
            fx: intrinsics.fx,
            fy: intrinsics.fy,
            cx: intrinsics.cx,
            cy: intrinsics.cy,
            depth_scale,
            baseline_m,
        }
    }

    pub fn intrinsics(&self) -> CameraIntrinsics {
        CameraIntrinsics {
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
        }
    }
}

/// `logs.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LogsFile {
    pub logs: Vec<LogTruth>,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SourceError + '_ {
    move |source| SourceError::Io {
        path: path.to_owned(),
        source,
    }
}

/// Writes a v1 recording; frames are numbered in the order written.
pub struct RecordingWriter {
    dir: PathBuf,
    intrinsics: CameraIntrinsics,
    depth_scale: f64,
    rgb: BufWriter<File>,
    depth: BufWriter<File>,
    poses: BufWriter<File>,
    mask: Option<BufWriter<File>>,
    truth_poses: Option<BufWriter<File>>,
    frames: u64,
}

impl RecordingWriter {
    /// Creates `dir` (and its `rgb/`, `depth/`, `mask/` folders) and writes `camera.json`.
    /// With `with_truth`, frames' instance masks and true poses are written too.
    pub fn create(
        dir: &Path,
        intrinsics: &CameraIntrinsics,
        baseline_m: Option<f64>,
        with_truth: bool,
    ) -> Result<Self, SourceError> {
        let mut folders = vec!["rgb", "depth"];
        if with_truth {
            folders.push("mask");
        }
        for sub in folders {
            let p = dir.join(sub);
            std::fs::create_dir_all(&p).map_err(io_err(&p))?;
        }
        let camera = CameraFile::new(intrinsics, DEFAULT_DEPTH_SCALE, baseline_m);
        let path = dir.join("camera.json");
        let mut text = serde_json::to_string_pretty(&camera).map_err(|e| SourceError::Parse {
            path: path.clone(),
            line: 0,
            message: e.to_string(),
        })?;
        text.push('\n');
        std::fs::write(&path, text).map_err(io_err(&path))?;
        let list = |name: &str, header: &str| -> Result<BufWriter<File>, SourceError> {
            let p = dir.join(name);
            let mut f = BufWriter::new(File::create(&p).map_err(io_err(&p))?);
            f.write_all(header.as_bytes()).map_err(io_err(&p))?;
            Ok(f)
        };
        let fmt = format!("# {FORMAT_V1}\n");
        Ok(Self {
            dir: dir.to_owned(),
            intrinsics: *intrinsics,
            depth_scale: DEFAULT_DEPTH_SCALE,
            rgb: list(
                "rgb.txt",
                &format!("# color images\n{fmt}# timestamp filename\n"),
            )?,
            depth: list(
                "depth.txt",
                &format!("# depth maps\n{fmt}# timestamp filename\n"),
            )?,
            poses: list(
                "groundtruth.txt",
                &format!(
                    "# world_from_camera (the pose the edge uses)\n{fmt}# timestamp tx ty tz qx qy qz qw\n"
                ),
            )?,
            mask: with_truth
                .then(|| {
                    list(
                        "mask.txt",
                        &format!("# instance masks\n{fmt}# timestamp filename\n"),
                    )
                })
                .transpose()?,
            truth_poses: with_truth
                .then(|| {
                    list(
                        "truth_poses.txt",
                        &format!(
                            "# true world_from_camera\n{fmt}# timestamp tx ty tz qx qy qz qw\n"
                        ),
                    )
                })
                .transpose()?,
            frames: 0,
        })
    }

    /// Writes one frame: RGB, depth, pose, and (with truth) its mask and true pose.
    pub fn write_frame(&mut self, frame: &Frame) -> Result<(), SourceError> {
        let k = &self.intrinsics;
        let n = k.pixel_count();
        if frame.intrinsics.width != k.width
            || frame.intrinsics.height != k.height
            || frame.rgb.len() != n * 3
            || frame.depth_m.len() != n
        {
            return Err(SourceError::WrongSize {
                list: self.dir.join("rgb.txt"),
                line: 0,
                image: PathBuf::from(format!("frame {}", frame.index)),
                found_w: frame.intrinsics.width,
                found_h: frame.intrinsics.height,
                expected_w: k.width,
                expected_h: k.height,
            });
        }
        let name = format!("{:06}.png", self.frames);
        let stamp = format!("{:.6}", frame.stamp_s);
        let rgb_rel = format!("rgb/{name}");
        let rgb_img: ImageBuffer<Rgb<u8>, &[u8]> =
            ImageBuffer::from_raw(k.width, k.height, frame.rgb.as_slice()).ok_or_else(|| {
                SourceError::NoFrames {
                    dir: self.dir.clone(),
                    detail: "rgb buffer size".to_owned(),
                }
            })?;
        write_png(&self.dir.join(&rgb_rel), &rgb_img)?;
        let scale = self.depth_scale;
        let depth: Vec<u16> = frame
            .depth_m
            .iter()
            .map(|&z| {
                if z.is_finite() && z > 0.0 {
                    (f64::from(z) * scale).round().clamp(0.0, 65535.0) as u16
                } else {
                    0
                }
            })
            .collect();
        let depth_rel = format!("depth/{name}");
        write_png(&self.dir.join(&depth_rel), &luma16(k, depth)?)?;
        let p = self.dir.join("rgb.txt");
        writeln!(self.rgb, "{stamp} {rgb_rel}").map_err(io_err(&p))?;
        let p = self.dir.join("depth.txt");
        writeln!(self.depth, "{stamp} {depth_rel}").map_err(io_err(&p))?;
        let p = self.dir.join("groundtruth.txt");
        writeln!(self.poses, "{stamp} {}", tum_pose(&frame.world_from_camera))
            .map_err(io_err(&p))?;
        let truth = frame.truth.as_ref();
        if let (Some(list), Some(mask)) = (
            self.mask.as_mut(),
            truth.and_then(|t| t.instance_mask.as_ref()),
        ) && mask.len() == n
        {
            let rel = format!("mask/{name}");
            write_png(&self.dir.join(&rel), &luma16(k, mask.clone())?)?;
            let p = self.dir.join("mask.txt");
            writeln!(list, "{stamp} {rel}").map_err(io_err(&p))?;
        }
        if let (Some(list), Some(pose)) = (
            self.truth_poses.as_mut(),
            truth.and_then(|t| t.world_from_camera.as_ref()),
        ) {
            let p = self.dir.join("truth_poses.txt");
            writeln!(list, "{stamp} {}", tum_pose(pose)).map_err(io_err(&p))?;
        }
        self.frames += 1;
        Ok(())
    }

    /// Writes `logs.json` (axis end centres, world frame).
    pub fn write_logs(&self, logs: &[LogTruth]) -> Result<(), SourceError> {
        let path = self.dir.join("logs.json");
        let mut text = serde_json::to_string_pretty(&LogsFile {
            logs: logs.to_vec(),
        })
        .map_err(|e| SourceError::Parse {
            path: path.clone(),
            line: 0,
            message: e.to_string(),
        })?;
        text.push('\n');
        std::fs::write(&path, text).map_err(io_err(&path))
    }

    /// Flushes the lists; returns the number of frames written.
    pub fn finish(mut self) -> Result<u64, SourceError> {
        let names = ["rgb.txt", "depth.txt", "groundtruth.txt"];
        for (f, name) in [&mut self.rgb, &mut self.depth, &mut self.poses]
            .into_iter()
            .zip(names)
        {
            f.flush().map_err(io_err(&self.dir.join(name)))?;
        }
        if let Some(f) = self.mask.as_mut() {
            f.flush().map_err(io_err(&self.dir.join("mask.txt")))?;
        }
        if let Some(f) = self.truth_poses.as_mut() {
            f.flush()
                .map_err(io_err(&self.dir.join("truth_poses.txt")))?;
        }
        Ok(self.frames)
    }
}

fn luma16(
    k: &CameraIntrinsics,
    data: Vec<u16>,
) -> Result<ImageBuffer<Luma<u16>, Vec<u16>>, SourceError> {
    ImageBuffer::from_raw(k.width, k.height, data).ok_or_else(|| SourceError::NoFrames {
        dir: PathBuf::new(),
        detail: "image buffer size".to_owned(),
    })
}

/// PNG with fixed settings (fast deflate, Sub filter), so exports are byte-identical.
fn write_png<P>(
    path: &Path,
    img: &ImageBuffer<P, impl std::ops::Deref<Target = [P::Subpixel]>>,
) -> Result<(), SourceError>
where
    P: image::Pixel + image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
{
    let file = File::create(path).map_err(io_err(path))?;
    let mut w = BufWriter::new(file);
    img.write_with_encoder(PngEncoder::new_with_quality(
        &mut w,
        CompressionType::Fast,
        FilterType::Sub,
    ))
    .map_err(|e| SourceError::Io {
        path: path.to_owned(),
        source: std::io::Error::other(e.to_string()),
    })?;
    w.flush().map_err(io_err(path))
}

/// `tx ty tz qx qy qz qw` with fixed precision.
fn tum_pose(pose: &Isometry3<f64>) -> String {
    let t = pose.translation.vector;
    let q = pose.rotation.quaternion();
    let mut s = String::new();
    let _ = write!(
        s,
        "{:.6} {:.6} {:.6} {:.9} {:.9} {:.9} {:.9}",
        t.x, t.y, t.z, q.i, q.j, q.k, q.w
    );
    s
}

/// One entry of a TUM file list.
#[derive(Clone, Debug)]
struct ListEntry {
    stamp_s: f64,
    path: PathBuf,
    line: usize,
}

/// One entry of a TUM trajectory.
#[derive(Clone, Debug)]
struct PoseEntry {
    stamp_s: f64,
    pose: Isometry3<f64>,
}

/// An associated frame: which files make it.
#[derive(Clone, Debug)]
struct FrameFiles {
    stamp_s: f64,
    rgb: ListEntry,
    depth: ListEntry,
    pose: Isometry3<f64>,
    mask: Option<ListEntry>,
    true_pose: Option<Isometry3<f64>>,
}

/// Reads a v1 recording as a frame source.
#[derive(Debug)]
pub struct RecordingSource {
    dir: PathBuf,
    camera: CameraFile,
    frames: Vec<FrameFiles>,
    logs: Option<Vec<LogTruth>>,
    next: usize,
    skipped: usize,
}

impl RecordingSource {
    /// Opens and checks the directory's text files (images are read frame by frame).
    pub fn open(dir: &Path) -> Result<Self, SourceError> {
        let camera = read_camera(&dir.join("camera.json"))?;
        let rgb = read_list(dir, "rgb.txt", true)?.unwrap_or_default();
        let depth = read_list(dir, "depth.txt", true)?.unwrap_or_default();
        let poses = read_trajectory(&dir.join("groundtruth.txt"), true)?.unwrap_or_default();
        let masks = read_list(dir, "mask.txt", false)?;
        let true_poses = read_trajectory(&dir.join("truth_poses.txt"), false)?;
        let logs = read_logs(&dir.join("logs.json"))?;
        let mut frames = Vec::with_capacity(rgb.len());
        let mut skipped = 0;
        for entry in &rgb {
            let t = entry.stamp_s;
            let depth = nearest(&depth, t, |e| e.stamp_s);
            let pose = nearest(&poses, t, |e| e.stamp_s);
            let (Some(depth), Some(pose)) = (depth, pose) else {
                skipped += 1;
                continue;
            };
            frames.push(FrameFiles {
                stamp_s: t,
                rgb: entry.clone(),
                depth: depth.clone(),
                pose: pose.pose,
                mask: masks
                    .as_ref()
                    .and_then(|m| nearest(m, t, |e| e.stamp_s))
                    .cloned(),
                true_pose: true_poses
                    .as_ref()
                    .and_then(|p| nearest(p, t, |e| e.stamp_s))
                    .map(|p| p.pose),
            });
        }
        if frames.is_empty() {
            return Err(SourceError::NoFrames {
                dir: dir.to_owned(),
                detail: format!(
                    "no RGB frame has a depth image and a pose within {} ms ({} RGB, {} depth, {} poses)",
                    MAX_TIME_DIFF_S * 1000.0,
                    rgb.len(),
                    depth.len(),
                    poses.len()
                ),
            });
        }
        if skipped > 0 {
            tracing::warn!(
                dir = %dir.display(),
                skipped,
                "RGB frames without depth or pose within 20 ms were skipped"
            );
        }
        Ok(Self {
            dir: dir.to_owned(),
            camera,
            frames,
            logs,
            next: 0,
            skipped,
        })
    }

    /// RGB frames that had no depth or pose within 20 ms.
    pub fn skipped(&self) -> usize {
        self.skipped
    }

    /// The recording's `camera.json`.
    pub fn camera(&self) -> &CameraFile {
        &self.camera
    }

    /// Keeps at most `n` frames.
    pub fn truncate(&mut self, n: u64) {
        self.frames
            .truncate(usize::try_from(n).unwrap_or(usize::MAX));
    }

    fn read_frame(&self, index: usize) -> Result<Frame, SourceError> {
        let files = &self.frames[index];
        let k = self.camera.intrinsics();
        let rgb_list = self.dir.join("rgb.txt");
        let rgb_img = load_image(&rgb_list, &files.rgb, &k)?;
        let rgb = rgb_img.to_rgb8().into_raw();
        let depth_list = self.dir.join("depth.txt");
        let depth_img = load_image(&depth_list, &files.depth, &k)?;
        let DynamicImage::ImageLuma16(depth_raw) = depth_img else {
            return Err(SourceError::Image {
                list: depth_list,
                line: files.depth.line,
                image: files.depth.path.clone(),
                message: format!(
                    "depth must be a 16-bit single-channel PNG, found {:?}",
                    depth_img.color()
                ),
            });
        };
        let scale = self.camera.depth_scale;
        let depth_m = depth_raw
            .into_raw()
            .into_iter()
            .map(|v| {
                if v == 0 {
                    0.0
                } else {
                    (f64::from(v) / scale) as f32
                }
            })
            .collect();
        let instance_mask = match &files.mask {
            None => None,
            Some(entry) => Some(load_mask(&self.dir.join("mask.txt"), entry, &k)?),
        };
        let has_truth = instance_mask.is_some() || files.true_pose.is_some();
        let truth = has_truth.then_some(FrameTruth {
            instance_mask,
            world_from_camera: files.true_pose,
        });
        Ok(Frame {
            index: index as u64,
            stamp_s: files.stamp_s,
            intrinsics: k,
            rgb,
            depth_m,
            world_from_camera: files.pose,
            truth,
        })
    }
}

impl FrameSource for RecordingSource {
    fn intrinsics(&self) -> CameraIntrinsics {
        self.camera.intrinsics()
    }

    fn next_frame(&mut self) -> Option<Result<Frame, SourceError>> {
        if self.next >= self.frames.len() {
            return None;
        }
        let i = self.next;
        self.next += 1;
        Some(self.read_frame(i))
    }

    fn logs_truth(&self) -> Option<Vec<LogTruth>> {
        self.logs.clone()
    }

    fn frame_rate_hz(&self) -> f64 {
        match (self.frames.first(), self.frames.last()) {
            (Some(a), Some(b)) if self.frames.len() > 1 && b.stamp_s > a.stamp_s => {
                (self.frames.len() - 1) as f64 / (b.stamp_s - a.stamp_s)
            }
            _ => 15.0,
        }
    }

    fn len_hint(&self) -> Option<u64> {
        Some(self.frames.len() as u64)
    }
}

/// The truth files of a recording directory without its images: what `eval` needs beside a
/// source that carries no truth (an MCAP bag made from a recording). Each part is optional:
/// `mask.txt` (instance masks), `truth_poses.txt` (true camera poses), `logs.json`.
#[derive(Debug)]
pub struct RecordingTruth {
    dir: PathBuf,
    masks: Option<Vec<ListEntry>>,
    poses: Option<Vec<PoseEntry>>,
    logs: Option<Vec<LogTruth>>,
}

impl RecordingTruth {
    pub fn open(dir: &Path) -> Result<Self, SourceError> {
        if !dir.is_dir() {
            return Err(SourceError::MissingFile {
                path: dir.to_owned(),
            });
        }
        let logs = read_logs(&dir.join("logs.json"))?;
        Ok(Self {
            dir: dir.to_owned(),
            masks: read_list(dir, "mask.txt", false)?,
            poses: read_trajectory(&dir.join("truth_poses.txt"), false)?,
            logs,
        })
    }

    /// The logs of `logs.json`, when there is one.
    pub fn logs(&self) -> Option<Vec<LogTruth>> {
        self.logs.clone()
    }

    /// The truth of the frame stamped `stamp_s` (within 20 ms), `None` when there is none.
    pub fn at(
        &self,
        stamp_s: f64,
        k: &CameraIntrinsics,
    ) -> Result<Option<FrameTruth>, SourceError> {
        let mask = self
            .masks
            .as_deref()
            .and_then(|m| nearest(m, stamp_s, |e| e.stamp_s));
        let instance_mask = match mask {
            Some(entry) => Some(load_mask(&self.dir.join("mask.txt"), entry, k)?),
            None => None,
        };
        let world_from_camera = self
            .poses
            .as_deref()
            .and_then(|p| nearest(p, stamp_s, |e| e.stamp_s))
            .map(|p| p.pose);
        Ok(
            (instance_mask.is_some() || world_from_camera.is_some()).then_some(FrameTruth {
                instance_mask,
                world_from_camera,
            }),
        )
    }
}

/// The logs of a `logs.json`, `None` when the file does not exist.
fn read_logs(path: &Path) -> Result<Option<Vec<LogTruth>>, SourceError> {
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let file: LogsFile = serde_json::from_str(&text).map_err(|e| SourceError::Parse {
        path: path.to_owned(),
        line: e.line(),
        message: e.to_string(),
    })?;
    Ok(Some(file.logs))
}

/// A 16-bit instance mask image of a list.
fn load_mask(
    list: &Path,
    entry: &ListEntry,
    k: &CameraIntrinsics,
) -> Result<Vec<u16>, SourceError> {
    let img = load_image(list, entry, k)?;
    let DynamicImage::ImageLuma16(m) = img else {
        return Err(SourceError::Image {
            list: list.to_owned(),
            line: entry.line,
            image: entry.path.clone(),
            message: format!(
                "masks must be 16-bit single-channel PNGs, found {:?}",
                img.color()
            ),
        });
    };
    Ok(m.into_raw())
}

/// The entry nearest `t` within the association window (`entries` sorted by time).
fn nearest<T>(entries: &[T], t: f64, stamp: impl Fn(&T) -> f64) -> Option<&T> {
    let i = entries.partition_point(|e| stamp(e) < t);
    let mut best: Option<(&T, f64)> = None;
    for j in [i.wrapping_sub(1), i] {
        if let Some(e) = entries.get(j) {
            let d = (stamp(e) - t).abs();
            if d <= MAX_TIME_DIFF_S + 1e-9 && best.is_none_or(|(_, bd)| d < bd) {
                best = Some((e, d));
            }
        }
    }
    best.map(|b| b.0)
}

fn read_camera(path: &Path) -> Result<CameraFile, SourceError> {
    if !path.exists() {
        return Err(SourceError::MissingFile {
            path: path.to_owned(),
        });
    }
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let parse = |line: usize, message: String| SourceError::Parse {
        path: path.to_owned(),
        line,
        message,
    };
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| parse(e.line(), e.to_string()))?;
    let line_of = |key: &str| {
        text.lines()
            .position(|l| l.contains(&format!("\"{key}\"")))
            .map_or(1, |i| i + 1)
    };
    match value.get("format").and_then(serde_json::Value::as_str) {
        Some(FORMAT_V1) => {}
        Some(other) => {
            return Err(parse(
                line_of("format"),
                format!("format is `{other}`, this reader reads `{FORMAT_V1}`"),
            ));
        }
        None => return Err(parse(1, format!("no \"format\": \"{FORMAT_V1}\""))),
    }
    let camera: CameraFile = serde_json::from_value(value).map_err(|e| parse(1, e.to_string()))?;
    let checks = [
        ("width", camera.width > 0 && camera.width <= 16384),
        ("height", camera.height > 0 && camera.height <= 16384),
        ("fx", camera.fx.is_finite() && camera.fx > 0.0),
        ("fy", camera.fy.is_finite() && camera.fy > 0.0),
        ("cx", camera.cx.is_finite()),
        ("cy", camera.cy.is_finite()),
        (
            "depth_scale",
            camera.depth_scale.is_finite() && camera.depth_scale > 0.0,
        ),
        (
            "baseline_m",
            camera.baseline_m.is_none_or(|b| b.is_finite() && b > 0.0),
        ),
    ];
    for (key, ok) in checks {
        if !ok {
            return Err(parse(line_of(key), format!("`{key}` is out of range")));
        }
    }
    Ok(camera)
}

/// Lines of a text file that carry data: (1-based line number, trimmed text).
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

fn read_text(path: &Path, required: bool) -> Result<Option<String>, SourceError> {
    if !path.exists() {
        return if required {
            Err(SourceError::MissingFile {
                path: path.to_owned(),
            })
        } else {
            Ok(None)
        };
    }
    std::fs::read_to_string(path)
        .map(Some)
        .map_err(io_err(path))
}

fn parse_stamp(path: &Path, line: usize, token: &str) -> Result<f64, SourceError> {
    token
        .parse::<f64>()
        .ok()
        .filter(|t| t.is_finite())
        .ok_or_else(|| SourceError::Parse {
            path: path.to_owned(),
            line,
            message: format!("`{token}` is not a timestamp (seconds)"),
        })
}

fn read_list(
    dir: &Path,
    name: &str,
    required: bool,
) -> Result<Option<Vec<ListEntry>>, SourceError> {
    let path = dir.join(name);
    let Some(text) = read_text(&path, required)? else {
        return Ok(None);
    };
    let mut out = Vec::new();
    for (line, l) in data_lines(&text) {
        let mut parts = l.split_whitespace();
        let (Some(stamp), Some(file)) = (parts.next(), parts.next()) else {
            return Err(SourceError::Parse {
                path,
                line,
                message: "expected `TIMESTAMP PATH`".to_owned(),
            });
        };
        out.push(ListEntry {
            stamp_s: parse_stamp(&path, line, stamp)?,
            path: dir.join(file),
            line,
        });
    }
    out.sort_by(|a, b| a.stamp_s.total_cmp(&b.stamp_s));
    Ok(Some(out))
}

fn read_trajectory(path: &Path, required: bool) -> Result<Option<Vec<PoseEntry>>, SourceError> {
    let Some(text) = read_text(path, required)? else {
        return Ok(None);
    };
    let mut out = Vec::new();
    for (line, l) in data_lines(&text) {
        let tokens: Vec<&str> = l.split_whitespace().collect();
        let bad = |message: String| SourceError::Parse {
            path: path.to_owned(),
            line,
            message,
        };
        if tokens.len() != 8 {
            return Err(bad(format!(
                "expected `TIMESTAMP tx ty tz qx qy qz qw` (8 numbers), found {}",
                tokens.len()
            )));
        }
        let mut v = [0.0f64; 8];
        for (slot, tok) in v.iter_mut().zip(&tokens) {
            *slot = tok
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| bad(format!("`{tok}` is not a number")))?;
        }
        let q = Quaternion::new(v[7], v[4], v[5], v[6]);
        if q.norm() < 1e-6 {
            return Err(bad("the quaternion is zero".to_owned()));
        }
        out.push(PoseEntry {
            stamp_s: v[0],
            pose: Isometry3::from_parts(
                Translation3::new(v[1], v[2], v[3]),
                UnitQuaternion::from_quaternion(q),
            ),
        });
    }
    out.sort_by(|a, b| a.stamp_s.total_cmp(&b.stamp_s));
    Ok(Some(out))
}

fn load_image(
    list: &Path,
    entry: &ListEntry,
    k: &CameraIntrinsics,
) -> Result<DynamicImage, SourceError> {
    let err = |message: String| SourceError::Image {
        list: list.to_owned(),
        line: entry.line,
        image: entry.path.clone(),
        message,
    };
    let reader = image::ImageReader::open(&entry.path)
        .map_err(|e| err(e.to_string()))?
        .with_guessed_format()
        .map_err(|e| err(e.to_string()))?;
    let img = reader.decode().map_err(|e| err(e.to_string()))?;
    if img.width() != k.width || img.height() != k.height {
        return Err(SourceError::WrongSize {
            list: list.to_owned(),
            line: entry.line,
            image: entry.path.clone(),
            found_w: img.width(),
            found_h: img.height(),
            expected_w: k.width,
            expected_h: k.height,
        });
    }
    Ok(img)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("loggrip-rec-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn intr() -> CameraIntrinsics {
        CameraIntrinsics {
            width: 8,
            height: 6,
            fx: 5.0,
            fy: 5.0,
            cx: 4.0,
            cy: 3.0,
        }
    }

    fn frame(i: u64) -> Frame {
        let k = intr();
        let n = k.pixel_count();
        Frame {
            index: i,
            stamp_s: i as f64 / 15.0,
            intrinsics: k,
            rgb: (0..n * 3).map(|j| (j as u64 * 7 + i) as u8).collect(),
            depth_m: (0..n)
                .map(|j| {
                    if j % 5 == 0 {
                        0.0
                    } else {
                        1.0 + j as f32 * 0.01
                    }
                })
                .collect(),
            world_from_camera: Isometry3::from_parts(
                Translation3::new(1.0, 2.0 + i as f64, 3.0),
                UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3 + i as f64 * 0.01),
            ),
            truth: Some(FrameTruth {
                instance_mask: Some((0..n).map(|j| (j % 3) as u16).collect()),
                world_from_camera: Some(Isometry3::identity()),
            }),
        }
    }

    fn write(dir: &Path, frames: u64) {
        let mut w = RecordingWriter::create(dir, &intr(), Some(0.12), true).unwrap();
        for i in 0..frames {
            w.write_frame(&frame(i)).unwrap();
        }
        w.write_logs(&[LogTruth {
            id: 1,
            small_end: Point3::new(0.0, 0.0, 0.1),
            large_end: Point3::new(4.0, 0.0, 0.2),
            small_diameter_m: 0.2,
            large_diameter_m: 0.4,
        }])
        .unwrap();
        assert_eq!(w.finish().unwrap(), frames);
    }

    #[test]
    fn round_trip() {
        let dir = tmp("rt");
        write(&dir, 3);
        let mut src = RecordingSource::open(&dir).unwrap();
        assert_eq!(src.len_hint(), Some(3));
        assert_eq!(src.intrinsics(), intr());
        assert!((src.frame_rate_hz() - 15.0).abs() < 1e-3);
        assert_eq!(src.logs_truth().unwrap().len(), 1);
        for i in 0..3 {
            let got = src.next_frame().unwrap().unwrap();
            let want = frame(i);
            assert_eq!(got.rgb, want.rgb);
            for (a, b) in got.depth_m.iter().zip(&want.depth_m) {
                assert!((a - b).abs() <= 0.0005 + 1e-6, "{a} vs {b}");
            }
            let dp = got.world_from_camera.translation.vector
                - want.world_from_camera.translation.vector;
            assert!(dp.norm() < 1e-5);
            assert!(
                got.world_from_camera
                    .rotation
                    .angle_to(&want.world_from_camera.rotation)
                    < 1e-6
            );
            let truth = got.truth.unwrap();
            assert_eq!(truth.instance_mask, want.truth.unwrap().instance_mask);
            assert!(truth.world_from_camera.is_some());
            assert!((got.stamp_s - want.stamp_s).abs() < 1e-6);
        }
        assert!(src.next_frame().is_none());
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn expect_open_error(dir: &Path) -> String {
        let e = RecordingSource::open(dir).unwrap_err();
        e.to_string()
    }

    fn expect_frame_error(dir: &Path) -> String {
        let mut src = RecordingSource::open(dir).unwrap();
        src.next_frame().unwrap().unwrap_err().to_string()
    }

    #[test]
    fn missing_files_are_named() {
        for name in ["camera.json", "rgb.txt", "depth.txt", "groundtruth.txt"] {
            let dir = tmp(&format!("missing-{name}"));
            write(&dir, 2);
            std::fs::remove_file(dir.join(name)).unwrap();
            let e = expect_open_error(&dir);
            assert!(e.contains(name) && e.contains("missing"), "{e}");
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    #[test]
    fn bad_camera_json_names_file_and_line() {
        let cases = [
            (
                "{\n  \"format\": \"loggrip-recording/1\",\n  \"width\": \n}",
                "camera.json:4",
            ),
            ("{\n\"format\": \"tum\"\n}", "camera.json:2"),
            (
                "{\"format\": \"loggrip-recording/1\", \"width\": 8, \"height\": 6, \"fx\": 5,\n\"fy\": 5, \"cx\": 4, \"cy\": 3}",
                "depth_scale",
            ),
            (
                "{\"format\": \"loggrip-recording/1\", \"width\": 8, \"height\": 6, \"fx\": 5,\n\"fy\": 5, \"cx\": 4, \"cy\": 3,\n\"depth_scale\": -1}",
                "camera.json:3",
            ),
        ];
        for (i, (text, want)) in cases.iter().enumerate() {
            let dir = tmp(&format!("cam{i}"));
            write(&dir, 1);
            std::fs::write(dir.join("camera.json"), text).unwrap();
            let e = expect_open_error(&dir);
            assert!(e.contains(want), "case {i}: {e}");
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    #[test]
    fn unparsable_lines_name_file_and_line() {
        let cases = [
            ("rgb.txt", "# c\n0.0\n", "rgb.txt:2"),
            ("rgb.txt", "# c\nabc rgb/000000.png\n", "rgb.txt:2"),
            (
                "depth.txt",
                "\n\n0.0 depth/000000.png\nnan x\n",
                "depth.txt:4",
            ),
            (
                "groundtruth.txt",
                "# x\n0.0 1 2 3 0 0 0\n",
                "groundtruth.txt:2",
            ),
            (
                "groundtruth.txt",
                "0.0 1 2 3 0 0 0 x\n",
                "groundtruth.txt:1",
            ),
            (
                "groundtruth.txt",
                "0.0 1 2 3 0 0 0 0\n",
                "groundtruth.txt:1",
            ),
            ("mask.txt", "0.0\n", "mask.txt:1"),
            ("logs.json", "{\"logs\": [\n{\"id\": 1}\n]}", "logs.json:2"),
        ];
        for (i, (name, text, want)) in cases.iter().enumerate() {
            let dir = tmp(&format!("line{i}"));
            write(&dir, 1);
            std::fs::write(dir.join(name), text).unwrap();
            let e = expect_open_error(&dir);
            assert!(e.contains(want), "case {i}: {e}");
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    #[test]
    fn bad_images_name_list_line_and_image() {
        // Not a PNG.
        let dir = tmp("badpng");
        write(&dir, 1);
        std::fs::write(dir.join("rgb/000000.png"), b"not a png").unwrap();
        let e = expect_frame_error(&dir);
        assert!(e.contains("rgb.txt:4") && e.contains("000000.png"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
        // Missing image file.
        let dir = tmp("noimg");
        write(&dir, 1);
        std::fs::remove_file(dir.join("depth/000000.png")).unwrap();
        let e = expect_frame_error(&dir);
        assert!(e.contains("depth.txt:4") && e.contains("000000.png"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
        // Wrong size.
        let dir = tmp("size");
        write(&dir, 1);
        let small: ImageBuffer<Rgb<u8>, Vec<u8>> = ImageBuffer::new(4, 4);
        small.save(dir.join("rgb/000000.png")).unwrap();
        let e = expect_frame_error(&dir);
        assert!(e.contains("4x4") && e.contains("8x6"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
        // 8-bit depth.
        let dir = tmp("depth8");
        write(&dir, 1);
        let d8: ImageBuffer<Luma<u8>, Vec<u8>> = ImageBuffer::new(8, 6);
        d8.save(dir.join("depth/000000.png")).unwrap();
        let e = expect_frame_error(&dir);
        assert!(e.contains("16-bit"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
        // 8-bit mask.
        let dir = tmp("mask8");
        write(&dir, 1);
        d8.save(dir.join("mask/000000.png")).unwrap();
        let e = expect_frame_error(&dir);
        assert!(e.contains("mask.txt:4") && e.contains("16-bit"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn association_window_is_20_ms() {
        let dir = tmp("assoc");
        write(&dir, 3);
        // Depth shifted by 30 ms for frame 1 only: frame 1 is skipped.
        std::fs::write(
            dir.join("depth.txt"),
            "0.000000 depth/000000.png\n0.096667 depth/000001.png\n0.133333 depth/000002.png\n",
        )
        .unwrap();
        let src = RecordingSource::open(&dir).unwrap();
        assert_eq!((src.len_hint(), src.skipped()), (Some(2), 1));
        // Nothing associates: a clear error.
        std::fs::write(dir.join("groundtruth.txt"), "100 0 0 0 0 0 0 1\n").unwrap();
        let e = expect_open_error(&dir);
        assert!(e.contains("no RGB frame"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn other_tools_may_write_jpeg_and_omit_truth() {
        let dir = tmp("jpeg");
        write(&dir, 1);
        let img: ImageBuffer<Rgb<u8>, Vec<u8>> = ImageBuffer::from_pixel(8, 6, Rgb([10, 200, 30]));
        img.save(dir.join("rgb/000000.jpg")).unwrap();
        std::fs::write(dir.join("rgb.txt"), "0.0 rgb/000000.jpg\n").unwrap();
        for f in ["mask.txt", "truth_poses.txt", "logs.json"] {
            std::fs::remove_file(dir.join(f)).unwrap();
        }
        let mut src = RecordingSource::open(&dir).unwrap();
        assert!(src.logs_truth().is_none());
        let f = src.next_frame().unwrap().unwrap();
        assert!(f.truth.is_none());
        assert!(f.rgb[1] > 150);
        let _ = std::fs::remove_dir_all(&dir);
    }
}

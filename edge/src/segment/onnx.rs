//! Instance segmentation by an ONNX model in the common YOLO-seg layout, run through `ort`
//! (models/README.md has the contract):
//!
//! - input `[1, 3, H, W]`, float RGB in 0..=1, the frame letterboxed into `W x H` (scaled to fit,
//!   centred, grey 114 padding);
//! - `output0 = [1, 4 + C + 32, N]`: per candidate box `cx, cy, w, h` (input pixels), `C` class
//!   scores (already in 0..=1) and 32 mask coefficients;
//! - `output1 = [1, 32, H/4, W/4]`: the mask prototypes.
//!
//! Decoding: best class and its score per candidate, score threshold (0.4 by default, the
//! paper's finding), class-aware non-maximum suppression of the best 300 candidates (by the
//! overlap of their masks on the prototype grid by default, so parallel logs of a pile whose
//! boxes nearly coincide both survive; by box overlap on request), then each kept box's mask =
//! sigmoid(coefficients x prototypes), cropped to its box and sampled back to the frame's
//! pixels. Every class counts as a log (a log model has one class).
//!
//! Two backends behind the one `ort` API: tract (pure Rust, no native library; the default) and
//! ONNX Runtime, loaded at run time from `ORT_DYLIB_PATH` or a given path (the library of the
//! `onnxruntime` PyPI wheel works). The backend is chosen once per process.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::frame::{Frame, Instance, SegmentError, Segmenter};

/// Prototype channels of the YOLO-seg layout.
pub const MASK_COEFFICIENTS: usize = 32;
/// The prototypes' resolution is the input's divided by this.
pub const PROTO_STRIDE: usize = 4;
/// Letterbox padding (YOLO's grey), in 0..=1.
const PAD_VALUE: f32 = 114.0 / 255.0;
/// How far (pixels) the shipped model's masks stop short of a log's silhouette, for the fused
/// method's growth ([`Segmenter::mask_shortfall_px`]). Measured with
/// `docs/scripts/mask_widths.py` on the unorganized pile (docs/evaluation.md): a log's mask misses
/// its top edge by up to 11 pixels at the far end 6 m away (up to 19 in some frames), and its
/// masks cover about 84 % of a log's pixels on the sparse row. Twelve met the accuracy goals on
/// all three scenarios; six left a large end taken for the small one.
pub const MASK_SHORTFALL_PX: u32 = 12;

/// Which runtime executes the model.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Backend {
    /// tract, compiled in: no native library needed.
    Tract,
    /// ONNX Runtime's shared library: this path, else `ORT_DYLIB_PATH`.
    OnnxRuntime { library: Option<PathBuf> },
}

impl Backend {
    pub fn name(&self) -> &'static str {
        match self {
            Self::Tract => "tract",
            Self::OnnxRuntime { .. } => "onnxruntime",
        }
    }

    /// `tract` or `onnxruntime`.
    pub fn parse(name: &str) -> Result<Self, OnnxError> {
        match name {
            "tract" => Ok(Self::Tract),
            "onnxruntime" | "ort" => Ok(Self::OnnxRuntime { library: None }),
            other => Err(OnnxError::UnknownBackend {
                name: other.to_owned(),
            }),
        }
    }
}

/// What non-maximum suppression compares.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Suppression {
    /// The candidates' masks on the prototype grid, each cut to its box: two parallel logs of a
    /// pile, whose boxes overlap almost entirely, keep one instance each.
    Mask,
    /// The candidates' boxes (what YOLO exports' usual decoders do).
    Box,
}

/// Decoding thresholds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DecodeConfig {
    /// Lowest class score kept (the paper: a threshold of 0.4 removes its worst false positives).
    pub score_threshold: f32,
    /// What the suppression compares.
    pub suppression: Suppression,
    /// Candidates of one class overlapping a better one by more than this IoU are dropped.
    pub iou_threshold: f32,
    /// Only this many candidates (best first) enter the suppression.
    pub max_candidates: usize,
    /// Mask probability above which a pixel belongs to the instance.
    pub mask_threshold: f32,
    /// At most this many instances per frame (best first).
    pub max_instances: usize,
}

impl Default for DecodeConfig {
    fn default() -> Self {
        Self {
            score_threshold: 0.4,
            suppression: Suppression::Mask,
            iou_threshold: 0.5,
            max_candidates: 300,
            mask_threshold: 0.5,
            max_instances: 100,
        }
    }
}

/// Why a model could not be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum OnnxError {
    #[error("unknown ONNX backend `{name}`: expected tract or onnxruntime")]
    UnknownBackend { name: String },
    #[error(
        "the ONNX backend is already {active} in this process; {requested} cannot be used as well"
    )]
    BackendConflict {
        active: &'static str,
        requested: &'static str,
    },
    #[error(
        "loading ONNX Runtime from {}: {detail} (set ORT_DYLIB_PATH to libonnxruntime.so, e.g. the one in the onnxruntime PyPI wheel: onnxruntime/capi/)",
        path.display()
    )]
    Library { path: PathBuf, detail: String },
    #[error("model {}: {detail}", path.display())]
    Model { path: PathBuf, detail: String },
    #[error("model {}: not in the YOLO-seg layout (models/README.md): {detail}", path.display())]
    Layout { path: PathBuf, detail: String },
}

/// The backend chosen for this process (set once it loaded; a failed load leaves it unset).
static BACKEND: std::sync::Mutex<Option<&'static str>> = std::sync::Mutex::new(None);

/// Sets `ort`'s backend for this process. The first backend that loads stays: asking for the
/// same one again is fine, for another one an error.
pub fn init_backend(backend: &Backend) -> Result<(), OnnxError> {
    let requested = backend.name();
    let mut active = BACKEND
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    match *active {
        Some(name) if name == requested => return Ok(()),
        Some(name) => {
            return Err(OnnxError::BackendConflict {
                active: name,
                requested,
            });
        }
        None => {}
    }
    match backend {
        Backend::Tract => {
            ort::set_api(ort_tract::api());
        }
        Backend::OnnxRuntime { library } => load_onnxruntime(library.as_deref())?,
    }
    *active = Some(requested);
    Ok(())
}

/// The process's one `ort` environment (the runtime allows no second one, even after the first
/// is dropped), made on first use.
fn environment() -> Result<&'static ort::environment::Environment, String> {
    static ENVIRONMENT: OnceLock<Result<ort::environment::Environment, String>> = OnceLock::new();
    ENVIRONMENT
        .get_or_init(|| {
            ort::init()
                .with_name("loggrip")
                .build()
                .map_err(|e| format!("the ONNX backend did not start: {e}"))
        })
        .as_ref()
        .map_err(Clone::clone)
}

/// Opens ONNX Runtime's shared library and hands its API table to `ort`.
fn load_onnxruntime(library: Option<&Path>) -> Result<(), OnnxError> {
    let path = library.map_or_else(
        || {
            std::env::var_os("ORT_DYLIB_PATH")
                .filter(|p| !p.is_empty())
                .map_or_else(|| PathBuf::from("libonnxruntime.so"), PathBuf::from)
        },
        Path::to_path_buf,
    );
    let fail = |detail: String| OnnxError::Library {
        path: path.clone(),
        detail,
    };
    let api = onnxruntime_api(&path).map_err(fail)?;
    ort::set_api(api);
    Ok(())
}

/// The `OrtApi` table of the library at `path` (which stays loaded for the process).
// The one unsafe block of the edge: the C entry point of ONNX Runtime's shared library. The
// library is never unloaded, so the table's function pointers stay valid.
#[allow(unsafe_code)]
fn onnxruntime_api(path: &Path) -> Result<ort::sys::OrtApi, String> {
    type GetApiBase = unsafe extern "C" fn() -> *const ort::sys::OrtApiBase;
    // SAFETY: loading a library runs its initialisers; ONNX Runtime's are benign.
    let lib = unsafe { libloading::Library::new(path) }.map_err(|e| e.to_string())?;
    let lib: &'static libloading::Library = Box::leak(Box::new(lib));
    // SAFETY: the symbol has this signature in every ONNX Runtime release.
    let get_base = unsafe { lib.get::<GetApiBase>(b"OrtGetApiBase\0") }
        .map_err(|_| "the library does not export OrtGetApiBase: not ONNX Runtime".to_owned())?;
    // SAFETY: OrtGetApiBase returns a pointer to a static struct, or null.
    let base = unsafe { get_base() };
    if base.is_null() {
        return Err("OrtGetApiBase returned null".into());
    }
    // SAFETY: `base` is non-null and static; GetVersionString returns a static C string.
    let version = unsafe { std::ffi::CStr::from_ptr(((*base).GetVersionString)()) }
        .to_string_lossy()
        .into_owned();
    // SAFETY: GetApi returns a static table for a supported version, else null.
    let api = unsafe { ((*base).GetApi)(ort::sys::ORT_API_VERSION) };
    if api.is_null() {
        return Err(format!(
            "ONNX Runtime {version} does not offer API version {} (1.{} or newer needed)",
            ort::sys::ORT_API_VERSION,
            ort::sys::ORT_API_VERSION
        ));
    }
    tracing::info!("ONNX Runtime {version} loaded from {}", path.display());
    // SAFETY: non-null, aligned, static.
    Ok(unsafe { (*api).clone() })
}

/// How the frame was fitted into the model's input.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Letterbox {
    /// Input pixels per frame pixel.
    pub scale: f32,
    /// Padding left and top (input pixels).
    pub pad_x: f32,
    pub pad_y: f32,
    pub input_w: usize,
    pub input_h: usize,
}

impl Letterbox {
    pub fn new(frame_w: usize, frame_h: usize, input_w: usize, input_h: usize) -> Self {
        let scale =
            (input_w as f32 / frame_w.max(1) as f32).min(input_h as f32 / frame_h.max(1) as f32);
        let (new_w, new_h) = (frame_w as f32 * scale, frame_h as f32 * scale);
        Self {
            scale,
            pad_x: ((input_w as f32 - new_w) / 2.0).floor(),
            pad_y: ((input_h as f32 - new_h) / 2.0).floor(),
            input_w,
            input_h,
        }
    }
}

/// The model's input tensor (CHW, 0..=1) for an RGB frame, by bilinear resampling.
pub fn letterbox(rgb: &[u8], frame_w: usize, frame_h: usize, lb: &Letterbox) -> Vec<f32> {
    let (iw, ih) = (lb.input_w, lb.input_h);
    let plane = iw * ih;
    let mut out = vec![PAD_VALUE; 3 * plane];
    if frame_w == 0 || frame_h == 0 || rgb.len() < frame_w * frame_h * 3 {
        return out;
    }
    let inv = 1.0 / lb.scale;
    let x0 = lb.pad_x as usize;
    let y0 = lb.pad_y as usize;
    let x1 = ((lb.pad_x + frame_w as f32 * lb.scale).round() as usize).min(iw);
    let y1 = ((lb.pad_y + frame_h as f32 * lb.scale).round() as usize).min(ih);
    // Source column of each input column: left index and weight.
    let cols: Vec<(usize, usize, f32)> = (x0..x1)
        .map(|x| {
            let sx = ((x as f32 + 0.5 - lb.pad_x) * inv - 0.5).clamp(0.0, (frame_w - 1) as f32);
            let l = sx.floor() as usize;
            (l, (l + 1).min(frame_w - 1), sx - l as f32)
        })
        .collect();
    for y in y0..y1 {
        let sy = ((y as f32 + 0.5 - lb.pad_y) * inv - 0.5).clamp(0.0, (frame_h - 1) as f32);
        let t = sy.floor() as usize;
        let b = (t + 1).min(frame_h - 1);
        let fy = sy - t as f32;
        let (row_t, row_b) = (&rgb[t * frame_w * 3..], &rgb[b * frame_w * 3..]);
        for (x, &(l, r, fx)) in (x0..x1).zip(&cols) {
            for c in 0..3 {
                let p = |row: &[u8], u: usize| f32::from(row[u * 3 + c]);
                let top = p(row_t, l) + (p(row_t, r) - p(row_t, l)) * fx;
                let bottom = p(row_b, l) + (p(row_b, r) - p(row_b, l)) * fx;
                out[c * plane + y * iw + x] = (top + (bottom - top) * fy) * (1.0 / 255.0);
            }
        }
    }
    out
}

/// One box after thresholding, in input pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct Detection {
    pub class: usize,
    pub score: f32,
    /// `[x_min, y_min, x_max, y_max]`, input pixels.
    pub box_in: [f32; 4],
    pub coefficients: [f32; MASK_COEFFICIENTS],
}

fn iou(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let area = |r: &[f32; 4]| (r[2] - r[0]).max(0.0) * (r[3] - r[1]).max(0.0);
    let union = area(a) + area(b) - inter;
    if union > 0.0 { inter / union } else { 0.0 }
}

/// The kept candidates of `output0` (`[4 + classes + 32, n]`, row-major): above the score
/// threshold, the best `max_candidates`, after class-aware non-maximum suppression as
/// `config.suppression` says (masks compared on `protos`, the grid of an input of `input_w x
/// input_h` pixels), best first.
pub fn decode(
    output0: &[f32],
    classes: usize,
    n: usize,
    protos: Protos<'_>,
    (input_w, input_h): (usize, usize),
    config: &DecodeConfig,
) -> Vec<Detection> {
    match config.suppression {
        Suppression::Box => decode_boxes(output0, classes, n, config),
        Suppression::Mask => {
            let found = candidates(output0, classes, n, config);
            suppress_by_mask(found, protos, input_w, input_h, config)
        }
    }
}

/// [`decode`] with box suppression, whatever `config.suppression` says.
pub fn decode_boxes(
    output0: &[f32],
    classes: usize,
    n: usize,
    config: &DecodeConfig,
) -> Vec<Detection> {
    let mut kept: Vec<Detection> = Vec::new();
    for d in candidates(output0, classes, n, config) {
        if kept.len() == config.max_instances {
            break;
        }
        if kept
            .iter()
            .any(|k| k.class == d.class && iou(&k.box_in, &d.box_in) > config.iou_threshold)
        {
            continue;
        }
        kept.push(d);
    }
    kept
}

/// A candidate's mask on the prototype grid: the cells whose centres lie inside its box and
/// whose logit is above the threshold, as a bitmap over the box's cells.
struct GridMask {
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
    on: Vec<bool>,
    area: usize,
}

impl GridMask {
    fn new(
        det: &Detection,
        protos: Protos<'_>,
        (input_w, input_h): (usize, usize),
        logit_threshold: f32,
    ) -> Self {
        let (mh, mw) = (protos.height, protos.width);
        // Cell g's centre, input pixels; the cells with centres in [lo, hi).
        let centre =
            |g: usize, cells: usize, size: usize| ((g as f32 + 0.5) * size as f32) / cells as f32;
        let range = |lo: f32, hi: f32, cells: usize, size: usize| {
            let a = (0..cells)
                .find(|&g| centre(g, cells, size) >= lo)
                .unwrap_or(cells);
            let b = (a..cells)
                .find(|&g| centre(g, cells, size) >= hi)
                .unwrap_or(cells);
            (a, b)
        };
        let (x0, x1) = range(det.box_in[0], det.box_in[2], mw, input_w);
        let (y0, y1) = range(det.box_in[1], det.box_in[3], mh, input_h);
        let (w, h) = (x1 - x0, y1 - y0);
        let mut logits = vec![0.0f32; w * h];
        let plane = mh * mw;
        for (k, &coef) in det.coefficients.iter().enumerate() {
            let p = &protos.values[k * plane..(k + 1) * plane];
            for y in y0..y1 {
                let src = &p[y * mw + x0..y * mw + x1];
                for (d, s) in logits[(y - y0) * w..(y - y0 + 1) * w].iter_mut().zip(src) {
                    *d += coef * s;
                }
            }
        }
        let on: Vec<bool> = logits.iter().map(|&l| l > logit_threshold).collect();
        let area = on.iter().filter(|&&b| b).count();
        Self {
            x0,
            y0,
            x1,
            y1,
            on,
            area,
        }
    }

    fn get(&self, x: usize, y: usize) -> bool {
        self.on[(y - self.y0) * (self.x1 - self.x0) + (x - self.x0)]
    }

    fn iou(&self, other: &Self) -> f32 {
        let (x0, x1) = (self.x0.max(other.x0), self.x1.min(other.x1));
        let (y0, y1) = (self.y0.max(other.y0), self.y1.min(other.y1));
        let mut inter = 0usize;
        for y in y0..y1 {
            for x in x0..x1 {
                inter += usize::from(self.get(x, y) && other.get(x, y));
            }
        }
        let union = self.area + other.area - inter;
        if union > 0 {
            inter as f32 / union as f32
        } else {
            0.0
        }
    }
}

/// Greedy suppression by mask IoU, best first; a candidate whose mask is empty on the grid is
/// dropped.
fn suppress_by_mask(
    found: Vec<Detection>,
    protos: Protos<'_>,
    input_w: usize,
    input_h: usize,
    config: &DecodeConfig,
) -> Vec<Detection> {
    let (mh, mw) = (protos.height, protos.width);
    if mh == 0
        || mw == 0
        || input_w == 0
        || input_h == 0
        || protos.values.len() < MASK_COEFFICIENTS * mh * mw
    {
        return Vec::new();
    }
    let t = config.mask_threshold.clamp(1e-6, 1.0 - 1e-6);
    let logit_threshold = (t / (1.0 - t)).ln();
    let mut kept: Vec<(Detection, GridMask)> = Vec::new();
    for d in found {
        if kept.len() == config.max_instances {
            break;
        }
        let mask = GridMask::new(&d, protos, (input_w, input_h), logit_threshold);
        if mask.area == 0
            || kept
                .iter()
                .any(|(k, m)| k.class == d.class && m.iou(&mask) > config.iou_threshold)
        {
            continue;
        }
        kept.push((d, mask));
    }
    kept.into_iter().map(|(d, _)| d).collect()
}

/// The candidates above the score threshold with finite, positive boxes, best first, at most
/// `config.max_candidates`.
fn candidates(output0: &[f32], classes: usize, n: usize, config: &DecodeConfig) -> Vec<Detection> {
    let rows = 4 + classes + MASK_COEFFICIENTS;
    if classes == 0 || output0.len() < rows * n {
        return Vec::new();
    }
    let at = |row: usize, i: usize| output0[row * n + i];
    let mut found: Vec<Detection> = Vec::new();
    for i in 0..n {
        let (mut class, mut score) = (0, f32::NEG_INFINITY);
        for c in 0..classes {
            let s = at(4 + c, i);
            if s > score {
                (class, score) = (c, s);
            }
        }
        if score.is_nan() || score < config.score_threshold {
            continue;
        }
        let (cx, cy, w, h) = (at(0, i), at(1, i), at(2, i), at(3, i));
        if !(cx.is_finite()
            && cy.is_finite()
            && w > 0.0
            && h > 0.0
            && w.is_finite()
            && h.is_finite())
        {
            continue;
        }
        let mut coefficients = [0.0; MASK_COEFFICIENTS];
        for (k, c) in coefficients.iter_mut().enumerate() {
            *c = at(4 + classes + k, i);
        }
        found.push(Detection {
            class,
            score: score.min(1.0),
            box_in: [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0],
            coefficients,
        });
    }
    found.sort_by(|a, b| b.score.total_cmp(&a.score));
    found.truncate(config.max_candidates);
    found
}

/// The mask prototypes, `[32, height, width]` row-major.
#[derive(Clone, Copy, Debug)]
pub struct Protos<'a> {
    pub values: &'a [f32],
    pub height: usize,
    pub width: usize,
}

/// The instance of one detection in frame pixels: its mask logits (coefficients x prototypes,
/// bilinear in the prototype grid) above the threshold, inside its box.
pub fn instance_mask(
    det: &Detection,
    protos: Protos<'_>,
    lb: &Letterbox,
    frame_w: usize,
    frame_h: usize,
    mask_threshold: f32,
) -> Option<Instance> {
    let (mh, mw) = (protos.height, protos.width);
    let plane = mh * mw;
    if mh == 0
        || mw == 0
        || protos.values.len() < MASK_COEFFICIENTS * plane
        || frame_w == 0
        || frame_h == 0
    {
        return None;
    }
    // The box in frame pixels.
    let to_frame_x = |x: f32| (x - lb.pad_x) / lb.scale;
    let to_frame_y = |y: f32| (y - lb.pad_y) / lb.scale;
    let u0 = to_frame_x(det.box_in[0]).floor().max(0.0) as usize;
    let v0 = to_frame_y(det.box_in[1]).floor().max(0.0) as usize;
    let u1 = (to_frame_x(det.box_in[2]).ceil().max(0.0) as usize).min(frame_w);
    let v1 = (to_frame_y(det.box_in[3]).ceil().max(0.0) as usize).min(frame_h);
    if u0 >= u1 || v0 >= v1 {
        return None;
    }
    // Logits on the prototype cells the box covers (one pass over the 32 planes).
    let sx = mw as f32 / lb.input_w as f32;
    let sy = mh as f32 / lb.input_h as f32;
    let cell = |u: usize, v: usize| {
        let x = ((u as f32 + 0.5) * lb.scale + lb.pad_x) * sx - 0.5;
        let y = ((v as f32 + 0.5) * lb.scale + lb.pad_y) * sy - 0.5;
        (x.clamp(0.0, (mw - 1) as f32), y.clamp(0.0, (mh - 1) as f32))
    };
    let (cx0, cy0) = cell(u0, v0);
    let (cx1, cy1) = cell(u1 - 1, v1 - 1);
    let (gx0, gy0) = (cx0.floor() as usize, cy0.floor() as usize);
    let (gx1, gy1) = (
        (cx1.floor() as usize + 1).min(mw - 1),
        (cy1.floor() as usize + 1).min(mh - 1),
    );
    let gw = gx1 - gx0 + 1;
    let mut logits = vec![0.0f32; gw * (gy1 - gy0 + 1)];
    for (k, &coef) in det.coefficients.iter().enumerate() {
        if coef == 0.0 {
            continue;
        }
        let p = &protos.values[k * plane..(k + 1) * plane];
        for gy in gy0..=gy1 {
            let src = &p[gy * mw + gx0..=gy * mw + gx1];
            let dst = &mut logits[(gy - gy0) * gw..(gy - gy0 + 1) * gw];
            for (d, s) in dst.iter_mut().zip(src) {
                *d += coef * s;
            }
        }
    }
    let threshold = (mask_threshold / (1.0 - mask_threshold)).ln();
    let mut pixels = Vec::new();
    for v in v0..v1 {
        let (_, y) = cell(u0, v);
        let ty = (y.floor() as usize).clamp(gy0, gy1);
        let by = (ty + 1).min(gy1);
        let fy = y - ty as f32;
        for u in u0..u1 {
            let (x, _) = cell(u, v);
            let lx = (x.floor() as usize).clamp(gx0, gx1);
            let rx = (lx + 1).min(gx1);
            let fx = x - lx as f32;
            let at = |gx: usize, gy: usize| logits[(gy - gy0) * gw + (gx - gx0)];
            let top = at(lx, ty) + (at(rx, ty) - at(lx, ty)) * fx;
            let bottom = at(lx, by) + (at(rx, by) - at(lx, by)) * fx;
            if top + (bottom - top) * fy > threshold {
                pixels.push((v * frame_w + u) as u32);
            }
        }
    }
    Instance::from_pixels(det.score, pixels, frame_w as u32)
}

/// The model's input and output sizes, read from the model and checked against the layout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ModelLayout {
    pub input_w: usize,
    pub input_h: usize,
    pub classes: usize,
}

/// Where the time of one [`OnnxSegmenter::infer_timed`] went (ms).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct InferTimes {
    /// Resampling the frame into the input tensor.
    pub letterbox_ms: f64,
    /// The model itself (the backend's run).
    pub model_ms: f64,
    /// Boxes, NMS and masks.
    pub decode_ms: f64,
}

/// A segmenter running an ONNX model.
pub struct OnnxSegmenter {
    session: ort::session::Session,
    layout: ModelLayout,
    config: DecodeConfig,
    path: PathBuf,
    backend: &'static str,
}

impl OnnxSegmenter {
    /// Loads `model` on `backend` (initialising the backend for this process) and checks its
    /// layout. `threads` = intra-op threads (0 = the backend's default).
    pub fn load(
        model: &Path,
        backend: &Backend,
        config: DecodeConfig,
        threads: usize,
    ) -> Result<Self, OnnxError> {
        init_backend(backend)?;
        let fail = |detail: String| OnnxError::Model {
            path: model.to_path_buf(),
            detail,
        };
        let bytes = std::fs::read(model).map_err(|e| fail(format!("cannot read it: {e}")))?;
        let environment = environment().map_err(|e| fail(e.clone()))?;
        let mut builder =
            ort::session::Session::builder(environment).map_err(|e| fail(e.to_string()))?;
        if threads > 0 {
            builder = builder
                .with_intra_threads(threads)
                .map_err(|e| fail(e.to_string()))?;
        }
        if let Backend::OnnxRuntime { .. } = backend {
            // ONNX Runtime's pool threads spin after each run, waiting for more work, and so
            // take the cores the grip stage runs on next (measured: 13.4 ms for the fused
            // method's grip stage on 2 cores beside spinning threads, 10.6 ms without;
            // docs/evaluation.md).
            builder = builder
                .with_intra_op_spinning(false)
                .map_err(|e| fail(e.to_string()))?
                .with_inter_op_spinning(false)
                .map_err(|e| fail(e.to_string()))?;
        }
        let session = builder
            .commit_from_memory(&bytes)
            .map_err(|e| fail(format!("not a loadable ONNX model: {e}")))?;
        let layout = layout_of(&session).map_err(|detail| OnnxError::Layout {
            path: model.to_path_buf(),
            detail,
        })?;
        Ok(Self {
            session,
            layout,
            config,
            path: model.to_path_buf(),
            backend: backend.name(),
        })
    }

    pub fn layout(&self) -> ModelLayout {
        self.layout
    }

    pub fn backend(&self) -> &'static str {
        self.backend
    }

    /// Runs the model on a frame: the instances and the raw outputs' shapes.
    pub fn infer(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<Vec<Instance>, String> {
        self.infer_timed(rgb, width, height).map(|(found, _)| found)
    }

    /// [`Self::infer`], with the time of each step.
    pub fn infer_timed(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<(Vec<Instance>, InferTimes), String> {
        let t0 = std::time::Instant::now();
        let ModelLayout {
            input_w,
            input_h,
            classes,
        } = self.layout;
        let lb = Letterbox::new(width, height, input_w, input_h);
        let input = letterbox(rgb, width, height, &lb);
        let tensor = ort::value::Tensor::from_array(([1usize, 3, input_h, input_w], input))
            .map_err(|e| e.to_string())?;
        let t1 = std::time::Instant::now();
        let outputs = self
            .session
            .run(ort::inputs![tensor])
            .map_err(|e| format!("inference failed: {e}"))?;
        if outputs.len() < 2 {
            return Err(format!(
                "the model gave {} outputs, expected 2",
                outputs.len()
            ));
        }
        let (shape0, out0) = outputs[0]
            .try_extract_tensor::<f32>()
            .map_err(|e| format!("output0: {e}"))?;
        let (shape1, out1) = outputs[1]
            .try_extract_tensor::<f32>()
            .map_err(|e| format!("output1: {e}"))?;
        let rows = 4 + classes + MASK_COEFFICIENTS;
        if shape0.len() != 3 || shape0[0] != 1 || shape0[1] != rows as i64 {
            return Err(format!(
                "output0 is {:?}, expected [1, {rows}, N]",
                &shape0[..]
            ));
        }
        if shape1.len() != 4 || shape1[0] != 1 || shape1[1] != MASK_COEFFICIENTS as i64 {
            return Err(format!(
                "output1 is {:?}, expected [1, {MASK_COEFFICIENTS}, H/4, W/4]",
                &shape1[..]
            ));
        }
        let t2 = std::time::Instant::now();
        let n = shape0[2] as usize;
        let (mh, mw) = (shape1[2] as usize, shape1[3] as usize);
        let protos = Protos {
            values: out1,
            height: mh,
            width: mw,
        };
        let detections = decode(out0, classes, n, protos, (input_w, input_h), &self.config);
        let threshold = self.config.mask_threshold;
        let found = detections
            .iter()
            .filter_map(|d| instance_mask(d, protos, &lb, width, height, threshold))
            .collect();
        let ms =
            |a: std::time::Instant, b: std::time::Instant| b.duration_since(a).as_secs_f64() * 1e3;
        let times = InferTimes {
            letterbox_ms: ms(t0, t1),
            model_ms: ms(t1, t2),
            decode_ms: ms(t2, std::time::Instant::now()),
        };
        Ok((found, times))
    }
}

/// Input `[1, 3, H, W]` with fixed H and W, two outputs, `output0` rows = 4 + C + 32.
fn layout_of(session: &ort::session::Session) -> Result<ModelLayout, String> {
    let dims = |t: &ort::value::ValueType| match t {
        ort::value::ValueType::Tensor { shape, .. } => Some(shape.to_vec()),
        _ => None,
    };
    let inputs = session.inputs();
    if inputs.len() != 1 {
        return Err(format!(
            "{} inputs, expected 1 ([1, 3, H, W])",
            inputs.len()
        ));
    }
    let input = dims(inputs[0].dtype()).ok_or("the input is not a tensor")?;
    let [_, 3, h, w] = input[..] else {
        return Err(format!("input {input:?}, expected [1, 3, H, W]"));
    };
    if h <= 0 || w <= 0 {
        return Err(format!(
            "input {input:?}: H and W must be fixed (export with a fixed image size)"
        ));
    }
    let outputs = session.outputs();
    if outputs.len() != 2 {
        return Err(format!(
            "{} outputs, expected 2 (output0, output1)",
            outputs.len()
        ));
    }
    let out0 = dims(outputs[0].dtype()).ok_or("output0 is not a tensor")?;
    let rows = match out0[..] {
        [_, rows, _] if rows > 0 => rows as usize,
        _ => {
            return Err(format!(
                "output0 {out0:?}, expected [1, 4 + classes + 32, N]"
            ));
        }
    };
    if rows <= 4 + MASK_COEFFICIENTS {
        return Err(format!(
            "output0 has {rows} rows: no room for a class (4 box + classes + 32 coefficients)"
        ));
    }
    let out1 = dims(outputs[1].dtype()).ok_or("output1 is not a tensor")?;
    match out1[..] {
        [_, 32, _, _] => {}
        _ => return Err(format!("output1 {out1:?}, expected [1, 32, H/4, W/4]")),
    }
    Ok(ModelLayout {
        input_w: w as usize,
        input_h: h as usize,
        classes: rows - 4 - MASK_COEFFICIENTS,
    })
}

impl Segmenter for OnnxSegmenter {
    fn name(&self) -> &'static str {
        "onnx"
    }

    fn mask_shortfall_px(&self) -> u32 {
        MASK_SHORTFALL_PX
    }

    fn segment(&mut self, frame: &Frame) -> Result<Vec<Instance>, SegmentError> {
        let (w, h) = (
            frame.intrinsics.width as usize,
            frame.intrinsics.height as usize,
        );
        if frame.rgb.len() != w * h * 3 {
            return Err(SegmentError::Backend {
                frame: frame.index,
                detail: format!(
                    "RGB buffer of {} bytes for a {w}x{h} image",
                    frame.rgb.len()
                ),
            });
        }
        self.infer(&frame.rgb, w, h)
            .map_err(|detail| SegmentError::Backend {
                frame: frame.index,
                detail: format!("{} ({}): {detail}", self.path.display(), self.backend),
            })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::path::PathBuf;

    /// `models/tiny/`: the fixed model and golden outputs of `make_tiny.py`.
    pub(crate) fn tiny(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../models/tiny")
            .join(name)
    }

    fn floats(name: &str) -> Vec<f32> {
        std::fs::read(tiny(name))
            .unwrap()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    }

    /// The tiny model's prototype grid (16 x 24).
    fn protos(values: &[f32]) -> Protos<'_> {
        Protos {
            values,
            height: 16,
            width: 24,
        }
    }

    pub(crate) struct Golden {
        pub json: serde_json::Value,
        pub rgb: Vec<u8>,
        pub width: usize,
        pub height: usize,
    }

    pub(crate) fn golden() -> Golden {
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(tiny("golden.json")).unwrap()).unwrap();
        let img = image::open(tiny("frame.png")).unwrap().to_rgb8();
        Golden {
            width: img.width() as usize,
            height: img.height() as usize,
            rgb: img.into_raw(),
            json,
        }
    }

    /// The instances match the golden ones of `key` (`instances`: box suppression,
    /// `instances_mask_suppression`: mask suppression): same count, order, class-free score and
    /// box (via the score), masks with IoU >= 0.99 (float rounding may flip a pixel at the edge).
    pub(crate) fn assert_matches_golden(found: &[Instance], golden: &Golden, key: &str) {
        let want = golden.json[key].as_array().unwrap();
        assert_eq!(found.len(), want.len(), "instances: {found:?}");
        for (f, w) in found.iter().zip(want) {
            let score = w["score"].as_f64().unwrap() as f32;
            assert!(
                (f.score - score).abs() < 1e-4,
                "score {} vs {score}",
                f.score
            );
            let pixels: std::collections::BTreeSet<u32> = w["pixels"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| p.as_u64().unwrap() as u32)
                .collect();
            let mine: std::collections::BTreeSet<u32> = f.pixels.iter().copied().collect();
            let inter = mine.intersection(&pixels).count() as f64;
            let union = mine.union(&pixels).count() as f64;
            assert!(
                inter / union >= 0.99,
                "mask IoU {:.4} ({} vs {} pixels)",
                inter / union,
                mine.len(),
                pixels.len()
            );
        }
    }

    #[test]
    fn letterbox_fits_and_pads_like_the_reference() {
        let g = golden();
        let lb = Letterbox::new(g.width, g.height, 96, 64);
        let want = &g.json["letterbox"];
        assert!((f64::from(lb.scale) - want["scale"].as_f64().unwrap()).abs() < 1e-6);
        assert!((f64::from(lb.pad_x) - want["pad_x"].as_f64().unwrap()).abs() < 1e-9);
        assert!((f64::from(lb.pad_y) - want["pad_y"].as_f64().unwrap()).abs() < 1e-9);
        let input = letterbox(&g.rgb, g.width, g.height, &lb);
        let sum: f64 = input.iter().map(|&x| f64::from(x)).sum();
        let want_sum = g.json["input_checksum"].as_f64().unwrap();
        assert!(
            (sum - want_sum).abs() < 1e-2,
            "input sum {sum} vs {want_sum}"
        );
        // Padding rows are grey, the image rows are not.
        assert!((input[0] - PAD_VALUE).abs() < 1e-6);
        assert!((input[4 * 96] - PAD_VALUE).abs() > 1e-3);
    }

    #[test]
    fn decoder_matches_the_golden_outputs() {
        let g = golden();
        let out0 = floats("output0.f32");
        let out1 = floats("output1.f32");
        let lb = Letterbox::new(g.width, g.height, 96, 64);
        let config = DecodeConfig::default();
        let dets = decode_boxes(&out0, 2, 8, &config);
        // 8 candidates: one below the threshold, one suppressed by its own class; the
        // overlapping box of the other class survives.
        assert_eq!(dets.len(), 6, "{dets:?}");
        assert!(dets.windows(2).all(|w| w[0].score >= w[1].score));
        let instances: Vec<Instance> = dets
            .iter()
            .filter_map(|d| instance_mask(d, protos(&out1), &lb, g.width, g.height, 0.5))
            .collect();
        assert_matches_golden(&instances, &g, "instances");
        // Masks stay inside the frame and their boxes.
        for i in &instances {
            assert!(i.pixels.iter().all(|&p| (p as usize) < g.width * g.height));
        }
    }

    /// `output0` of one class for the given candidates (box, score, coefficients).
    fn output0(cands: &[([f32; 4], f32, [f32; MASK_COEFFICIENTS])]) -> Vec<f32> {
        let n = cands.len();
        let mut out = vec![0.0; (5 + MASK_COEFFICIENTS) * n];
        for (i, (b, score, coef)) in cands.iter().enumerate() {
            let row = [
                f32::midpoint(b[0], b[2]),
                f32::midpoint(b[1], b[3]),
                b[2] - b[0],
                b[3] - b[1],
                *score,
            ];
            for (r, v) in row.iter().chain(coef.iter()).enumerate() {
                out[r * n + i] = *v;
            }
        }
        out
    }

    #[test]
    fn mask_suppression_keeps_parallel_logs_that_box_suppression_merges() {
        // Prototypes on the 24 x 16 grid of a 96 x 64 input: plane 0 is a diagonal band, plane
        // 1 the parallel band beside it, plane 2 the first band again (a duplicate).
        let (mw, mh) = (24, 16);
        let mut values = vec![-1.0f32; MASK_COEFFICIENTS * mw * mh];
        for y in 0..mh {
            for x in 0..mw {
                let d = x as i32 - y as i32;
                if (0..3).contains(&d) {
                    values[y * mw + x] = 1.0;
                    values[2 * mw * mh + y * mw + x] = 1.0;
                }
                if (4..7).contains(&d) {
                    values[mw * mh + y * mw + x] = 1.0;
                }
            }
        }
        let protos = Protos {
            values: &values,
            height: mh,
            width: mw,
        };
        let plane = |k: usize| {
            let mut c = [0.0; MASK_COEFFICIENTS];
            c[k] = 1.0;
            c
        };
        let whole = [0.0, 0.0, 96.0, 64.0];
        let shifted = [4.0, 0.0, 96.0, 64.0];
        let out0 = output0(&[
            (whole, 0.9, plane(0)),
            (shifted, 0.8, plane(1)),
            (whole, 0.7, plane(2)),
            // All-negative logits: an empty mask, dropped.
            (whole, 0.6, plane(3)),
        ]);
        let config = DecodeConfig::default();
        assert_eq!(config.suppression, Suppression::Mask);
        let by_mask = decode(&out0, 1, 4, protos, (96, 64), &config);
        let scores: Vec<f32> = by_mask.iter().map(|d| d.score).collect();
        assert_eq!(scores, [0.9, 0.8], "{by_mask:?}");
        let by_box = decode(
            &out0,
            1,
            4,
            protos,
            (96, 64),
            &DecodeConfig {
                suppression: Suppression::Box,
                ..config
            },
        );
        let scores: Vec<f32> = by_box.iter().map(|d| d.score).collect();
        assert_eq!(scores, [0.9], "{by_box:?}");
        // Only the best `max_candidates` enter: with one, the rest is gone.
        let one = DecodeConfig {
            max_candidates: 1,
            ..config
        };
        assert_eq!(decode(&out0, 1, 4, protos, (96, 64), &one).len(), 1);
        // Prototypes too short for the grid: nothing, no panic.
        let short = Protos {
            values: &values[..100],
            height: mh,
            width: mw,
        };
        assert!(decode(&out0, 1, 4, short, (96, 64), &config).is_empty());
    }

    #[test]
    fn mask_suppression_matches_the_golden_outputs() {
        let g = golden();
        let out0 = floats("output0.f32");
        let out1 = floats("output1.f32");
        let lb = Letterbox::new(g.width, g.height, 96, 64);
        let dets = decode(
            &out0,
            2,
            8,
            protos(&out1),
            (96, 64),
            &DecodeConfig::default(),
        );
        let instances: Vec<Instance> = dets
            .iter()
            .filter_map(|d| instance_mask(d, protos(&out1), &lb, g.width, g.height, 0.5))
            .collect();
        // The box that box suppression removes (its class's best box overlaps it) has a mask of
        // its own and stays.
        assert_eq!(
            instances.len(),
            g.json["instances"].as_array().unwrap().len() + 1
        );
        assert_matches_golden(&instances, &g, "instances_mask_suppression");
    }

    #[test]
    fn decoder_survives_garbage_outputs() {
        let config = DecodeConfig::default();
        let rows = 4 + 1 + MASK_COEFFICIENTS;
        // NaN and infinite scores and boxes, zero and negative sizes: nothing comes out.
        let mut out0 = vec![f32::NAN; rows * 4];
        for (i, v) in [0.0, -5.0, f32::INFINITY, 1.0].iter().enumerate() {
            out0[2 * 4 + i] = *v; // w
            out0[3 * 4 + i] = 10.0; // h
            out0[4 * 4 + i] = 0.9; // score
        }
        assert!(decode_boxes(&out0, 1, 4, &config).is_empty());
        // Too short a buffer for the claimed shape, or no classes: nothing, no panic.
        assert!(decode_boxes(&out0[..10], 1, 4, &config).is_empty());
        assert!(decode_boxes(&out0, 0, 4, &config).is_empty());
        let det = Detection {
            class: 0,
            score: 0.9,
            box_in: [-50.0, -50.0, -10.0, -10.0],
            coefficients: [1.0; MASK_COEFFICIENTS],
        };
        let lb = Letterbox::new(120, 70, 96, 64);
        let ones = vec![1.0; MASK_COEFFICIENTS * 16 * 24];
        assert!(instance_mask(&det, protos(&ones), &lb, 120, 70, 0.5).is_none());
        assert!(instance_mask(&det, protos(&ones[..100]), &lb, 120, 70, 0.5).is_none());
    }

    #[test]
    fn the_tract_backend_runs_the_tiny_model_like_onnx_runtime() {
        let g = golden();
        let mut seg = OnnxSegmenter::load(
            &tiny("tiny-yoloseg.onnx"),
            &Backend::Tract,
            DecodeConfig::default(),
            1,
        )
        .unwrap();
        assert_eq!(
            seg.layout(),
            ModelLayout {
                input_w: 96,
                input_h: 64,
                classes: 2
            }
        );
        let found = seg.infer(&g.rgb, g.width, g.height).unwrap();
        assert_matches_golden(&found, &g, "instances_mask_suppression");
    }

    #[test]
    fn bad_model_files_are_named_errors() {
        let config = DecodeConfig::default();
        let missing =
            OnnxSegmenter::load(Path::new("/nonexistent/m.onnx"), &Backend::Tract, config, 1);
        let e = missing.err().unwrap().to_string();
        assert!(
            e.contains("/nonexistent/m.onnx") && e.contains("cannot read"),
            "{e}"
        );
        let dir = std::env::temp_dir().join(format!("loggrip-onnx-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let corrupt = dir.join("corrupt.onnx");
        std::fs::write(&corrupt, b"\x08\x07garbage, not protobuf").unwrap();
        let e = OnnxSegmenter::load(&corrupt, &Backend::Tract, config, 1)
            .err()
            .unwrap();
        assert!(matches!(e, OnnxError::Model { .. }), "{e}");
        assert!(e.to_string().contains("corrupt.onnx"), "{e}");
        // A truncated copy of a real model.
        let bytes = std::fs::read(tiny("tiny-yoloseg.onnx")).unwrap();
        let cut = dir.join("cut.onnx");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let e = OnnxSegmenter::load(&cut, &Backend::Tract, config, 1)
            .err()
            .unwrap();
        assert!(matches!(e, OnnxError::Model { .. }), "{e}");
        // A valid model in another layout.
        let e = OnnxSegmenter::load(&tiny("wrong-layout.onnx"), &Backend::Tract, config, 1)
            .err()
            .unwrap();
        assert!(matches!(e, OnnxError::Layout { .. }), "{e}");
        assert!(e.to_string().contains("YOLO-seg"), "{e}");
        // The backend is tract for this process: ONNX Runtime cannot join it.
        let e = init_backend(&Backend::OnnxRuntime { library: None }).unwrap_err();
        assert!(matches!(e, OnnxError::BackendConflict { .. }), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}

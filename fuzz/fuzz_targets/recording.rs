//! The recording reader (`--source DIR`, docs/recording.md): the input is cut at [`SEPARATOR`] into a
//! recording's files (camera.json, rgb.txt, depth.txt, groundtruth.txt, logs.json, mask.txt,
//! and three images the lists may name: rgb/0.png, depth/0.png, mask/0.png), written to a
//! scratch directory, opened and read to the end. Every failure must be a typed `SourceError`;
//! a panic, an abort or an allocation far beyond the files' size is a bug. The seed corpus
//! (`fuzz/corpus/recording/`) holds a real two-frame recording packed the same way.
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use loggrip_edge::recording::RecordingSource;
use loggrip_edge::sim::source::FrameSource as _;

const FILES: [&str; 9] = [
    "camera.json",
    "rgb.txt",
    "depth.txt",
    "groundtruth.txt",
    "logs.json",
    "mask.txt",
    "rgb/0.png",
    "depth/0.png",
    "mask/0.png",
];

fn scratch() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("loggrip-fuzz-recording-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("scratch dir");
        dir
    })
}

fuzz_target!(|data: &[u8]| {
    let dir = scratch();
    for sub in ["rgb", "depth", "mask"] {
        let _ = std::fs::create_dir_all(dir.join(sub));
    }
    let mut parts = split(data).into_iter();
    for name in FILES {
        let path = dir.join(name);
        match parts.next() {
            Some(bytes) => std::fs::write(&path, bytes).expect("write scratch file"),
            None => {
                let _ = std::fs::remove_file(&path);
            }
        }
    }
    if let Ok(mut source) = RecordingSource::open(dir) {
        let _ = source.intrinsics();
        let _ = source.frame_rate_hz();
        let _ = source.logs_truth();
        // A recording can list a file many times; 64 reads are plenty to reach every path.
        for _ in 0..64 {
            match source.next_frame() {
                None => break,
                Some(_) => {}
            }
        }
    }
});

/// Between two files of the input: bytes no PNG or text file of a seed contains.
const SEPARATOR: &[u8] = b"\xffLGF\xff";

/// `data` cut at each [`SEPARATOR`].
fn split(data: &[u8]) -> Vec<&[u8]> {
    let mut out = Vec::new();
    let mut start = 0;
    let mut i = 0;
    while i + SEPARATOR.len() <= data.len() {
        if &data[i..i + SEPARATOR.len()] == SEPARATOR {
            out.push(&data[start..i]);
            i += SEPARATOR.len();
            start = i;
        } else {
            i += 1;
        }
    }
    out.push(&data[start..]);
    out
}

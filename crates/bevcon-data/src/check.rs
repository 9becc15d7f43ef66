//! `bevcon data check`: walk a whole dataset and report every problem at once — the tables
//! (dangling tokens, broken chains, duplicates, missing key frames, sweeps and radar included)
//! and the files (every key-frame image and point cloud, the map files).

use crate::error::{Problem, Result};
use crate::index::{build, NuScenes};
use rayon::prelude::*;
use std::collections::HashSet;
use std::path::Path;

/// What to check beyond the tables.
#[derive(Debug, Clone, Copy)]
pub struct CheckOptions {
    /// Check that key-frame sensor files exist and are well-formed (JPEG header and size
    /// against the table's width/height; point cloud length a multiple of 5 x f32).
    pub sensor_files: bool,
    /// Fully decode every JPEG (slower; finds truncated files).
    pub decode_images: bool,
}

impl Default for CheckOptions {
    fn default() -> Self {
        CheckOptions { sensor_files: true, decode_images: false }
    }
}

/// The result of a check.
#[derive(Debug, Clone)]
pub struct CheckReport {
    /// Samples indexed.
    pub samples: usize,
    /// Annotations indexed.
    pub annotations: usize,
    /// Sensor files checked.
    pub files_checked: usize,
    /// Every problem found (empty when the dataset is clean).
    pub problems: Vec<Problem>,
}

/// Checks `DATAROOT/VERSION`. Errors only when a table is missing or not parseable at all;
/// everything else is a [`Problem`] in the report.
pub fn check(dataroot: &Path, version: &str, opts: CheckOptions) -> Result<CheckReport> {
    let (index, mut problems) = build(dataroot, version, true)?;
    let mut files_checked = 0;
    if opts.sensor_files {
        let (n, mut p) = check_files(&index, opts.decode_images);
        files_checked = n;
        problems.append(&mut p);
    }
    // Map coverage: the devkit expects every log to be covered by some map record.
    let covered: HashSet<_> = index.maps.iter().flat_map(|m| m.log_tokens.iter().copied()).collect();
    for log in &index.logs {
        if !covered.contains(&log.token) {
            problems.push(Problem {
                file: index.version_dir().join("log.json").display().to_string(),
                token: log.token.to_string(),
                message: "no map record covers this log".into(),
            });
        }
    }
    Ok(CheckReport { samples: index.samples.len(), annotations: index.annotations.len(), files_checked, problems })
}

fn check_files(index: &NuScenes, decode: bool) -> (usize, Vec<Problem>) {
    struct Item<'a> {
        token: String,
        file: &'a str,
        image: Option<(u32, u32)>,
    }
    let mut items: Vec<Item> = Vec::new();
    for s in &index.samples {
        items.push(Item { token: s.lidar.token.to_string(), file: &s.lidar.filename, image: None });
        for c in &s.cameras {
            items.push(Item { token: c.frame.token.to_string(), file: &c.frame.filename, image: Some((c.width, c.height)) });
        }
    }
    for m in &index.maps {
        items.push(Item { token: m.token.to_string(), file: &m.filename, image: None });
    }
    let problems: Vec<Problem> = items
        .par_iter()
        .filter_map(|it| {
            let path = index.path(it.file);
            let problem = |message: String| Problem { file: path.display().to_string(), token: it.token.clone(), message };
            let meta = match std::fs::metadata(&path) {
                Ok(m) => m,
                Err(e) => return Some(problem(format!("missing sensor file ({e})"))),
            };
            if let Some((w, h)) = it.image {
                let bytes = match std::fs::read(&path) {
                    Ok(b) => b,
                    Err(e) => return Some(problem(format!("unreadable ({e})"))),
                };
                match image_size(&bytes) {
                    None => return Some(problem("not a JPEG image (no SOF marker)".into())),
                    Some((iw, ih)) if (iw, ih) != (w, h) => {
                        return Some(problem(format!("image is {iw}x{ih} but sample_data says {w}x{h}")))
                    }
                    _ => {}
                }
                if decode {
                    let mut d = zune_jpeg::JpegDecoder::new(zune_jpeg::zune_core::bytestream::ZCursor::new(&bytes));
                    if let Err(e) = d.decode() {
                        return Some(problem(format!("corrupt JPEG: {e:?}")));
                    }
                }
            } else if it.file.ends_with(".pcd.bin") && meta.len() % 20 != 0 {
                return Some(problem(format!("point cloud of {} bytes is not a multiple of 5 x f32", meta.len())));
            }
            None
        })
        .collect();
    (items.len(), problems)
}

/// Width and height from a JPEG's first SOF marker, without decoding.
pub fn image_size(bytes: &[u8]) -> Option<(u32, u32)> {
    if bytes.len() < 4 || bytes[0] != 0xFF || bytes[1] != 0xD8 {
        return None;
    }
    let mut i = 2;
    while i + 9 < bytes.len() {
        if bytes[i] != 0xFF {
            i += 1;
            continue;
        }
        let marker = bytes[i + 1];
        if marker == 0xFF {
            i += 1;
            continue;
        }
        if matches!(marker, 0xD8 | 0x01 | 0xD0..=0xD7) {
            i += 2;
            continue;
        }
        let len = u16::from_be_bytes([bytes[i + 2], bytes[i + 3]]) as usize;
        if matches!(marker, 0xC0..=0xC3 | 0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF) {
            let h = u16::from_be_bytes([bytes[i + 5], bytes[i + 6]]) as u32;
            let w = u16::from_be_bytes([bytes[i + 7], bytes[i + 8]]) as u32;
            return Some((w, h));
        }
        i += 2 + len;
    }
    None
}

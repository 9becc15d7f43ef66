//! `bevcon data check`: walk a whole dataset and report every problem at once — the tables
//! (dangling tokens, broken chains, duplicates, missing key frames, sweeps and radar included)
//! the files (every key-frame image and point cloud, the map files) and the custom splits of
//! `splits.json` (every scene they name exists).
//!
//! The default file check reads, per camera image, one stat, the head (the SOF marker: size
//! against the table) and the last bytes (the end-of-image marker FF D9 that a truncated file
//! lacks); point clouds and maps are stat'ed. Measured on a synthetic dataset of 2,803 files
//! (2,400 images of 1600x900, page cache warm, 2 cores): 15 us per file over the tables-only
//! check, so real nuScenes v1.0-trainval (about 205,000 key-frame images and 34,000 point
//! clouds) takes about 4 s beyond the table index; from a cold cache each file costs two
//! small random reads (seconds to a minute on an SSD, tens of minutes on a spinning disk).
//! `--decode` ([`CheckOptions::decode_images`]) reads every byte and decodes with the loader's
//! strict decoder: 8.4 ms per 1600x900 image on the same 2 cores, about 30 minutes for
//! trainval (less with more cores).

use crate::error::{Problem, Result};
use crate::index::{build, NuScenes};
use crate::pipeline::image::decode_jpeg;
use crate::splits::read_custom_splits;
use rayon::prelude::*;
use std::collections::HashSet;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

/// What to check beyond the tables.
#[derive(Debug, Clone, Copy)]
pub struct CheckOptions {
    /// Check that key-frame sensor files exist and are well-formed: a JPEG's header and size
    /// against the table's width/height and its end-of-image marker (a truncated file lacks
    /// it), reading only the file's head and last bytes; a point cloud's length a multiple of
    /// 5 x f32.
    pub sensor_files: bool,
    /// Also decode every JPEG fully with the loader's strict decoder (reads every byte; finds
    /// corrupt data inside a file whose ends look right).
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
    problems.extend(split_problems(&index));
    Ok(CheckReport { samples: index.samples.len(), annotations: index.annotations.len(), files_checked, problems })
}

/// The custom splits of `splits.json` must name scenes of this version: the devkit (and the
/// loader) would silently give a split with a misspelt or missing scene fewer samples.
fn split_problems(index: &NuScenes) -> Vec<Problem> {
    let version_dir = index.version_dir();
    let problem = |message: String| Problem { file: version_dir.join("splits.json").display().to_string(), token: String::new(), message };
    let custom = match read_custom_splits(&version_dir) {
        Ok(Some(custom)) => custom,
        Ok(None) => return Vec::new(),
        Err(e) => return vec![problem(e.to_string())],
    };
    let scenes: HashSet<&str> = index.scenes.iter().map(|s| s.name.as_str()).collect();
    let mut problems = Vec::new();
    for (split, names) in &custom {
        let unknown: Vec<&str> = names.iter().map(String::as_str).filter(|n| !scenes.contains(n)).collect();
        if unknown.is_empty() {
            continue;
        }
        const SHOWN: usize = 10;
        let more = if unknown.len() > SHOWN { format!(" and {} more", unknown.len() - SHOWN) } else { String::new() };
        problems.push(problem(format!(
            "split `{split}` names {} scene(s) that scene.json does not have: {}{more}",
            unknown.len(),
            unknown[..unknown.len().min(SHOWN)].join(", ")
        )));
    }
    problems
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
            if let Some(expect) = it.image {
                return check_image(&path, meta.len(), expect, decode).err().map(problem);
            } else if it.file.ends_with(".pcd.bin") && meta.len() % 20 != 0 {
                return Some(problem(format!("point cloud of {} bytes is not a multiple of 5 x f32", meta.len())));
            }
            None
        })
        .collect();
    (items.len(), problems)
}

/// The end-of-image marker a complete JPEG ends with.
const JPEG_EOI: [u8; 2] = [0xFF, 0xD9];

/// Checks one camera image of `len` bytes against the table's `(width, height)`. Without
/// `decode` it reads only the head (the SOF marker, usually in the first 4 KiB) and the last
/// bytes (the end-of-image marker: a truncated file lacks it); with `decode` it reads the whole
/// file and decodes it with the loader's strict decoder ([`decode_jpeg`]), so a file the
/// check passes is one the loader reads.
fn check_image(path: &Path, len: u64, (w, h): (u32, u32), decode: bool) -> std::result::Result<(), String> {
    let unreadable = |e: std::io::Error| format!("unreadable ({e})");
    let mut f = File::open(path).map_err(unreadable)?;
    let (size, tail) = if decode {
        let mut bytes = Vec::with_capacity(len as usize);
        f.read_to_end(&mut bytes).map_err(unreadable)?;
        if let Err(e) = decode_jpeg(&bytes) {
            // A file without any header is "not a JPEG" below; everything else is corrupt.
            if image_size(&bytes).is_some() {
                return Err(format!("corrupt JPEG (the loader's decoder: {e})"));
            }
        }
        let tail = bytes[bytes.len().saturating_sub(TAIL_BYTES)..].to_vec();
        (image_size(&bytes), tail)
    } else {
        (jpeg_head_size(&mut f, len).map_err(unreadable)?, read_tail(&mut f, len).map_err(unreadable)?)
    };
    match size {
        None => return Err("not a JPEG image (no SOF marker)".into()),
        Some((iw, ih)) if (iw, ih) != (w, h) => return Err(format!("image is {iw}x{ih} but sample_data says {w}x{h}")),
        _ => {}
    }
    if !ends_with_eoi(&tail) {
        return Err(format!("truncated JPEG: the file ({len} bytes) does not end with the end-of-image marker FF D9"));
    }
    Ok(())
}

/// Bytes read at the end of a file for the end-of-image test (the marker, after any NUL
/// padding some writers add).
const TAIL_BYTES: usize = 16;

fn ends_with_eoi(tail: &[u8]) -> bool {
    let end = tail.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    tail[..end].ends_with(&JPEG_EOI)
}

fn read_tail(f: &mut File, len: u64) -> std::io::Result<Vec<u8>> {
    let n = len.min(TAIL_BYTES as u64);
    f.seek(SeekFrom::End(-(n as i64)))?;
    let mut tail = vec![0; n as usize];
    f.read_exact(&mut tail)?;
    Ok(tail)
}

/// The SOF size from the file's head: the first 4 KiB, then 64 KiB, then the whole file
/// (large EXIF blocks push the SOF marker back).
fn jpeg_head_size(f: &mut File, len: u64) -> std::io::Result<Option<(u32, u32)>> {
    let mut head = Vec::new();
    for n in [4096u64, 65536, len] {
        let n = n.min(len);
        if n as usize <= head.len() {
            continue;
        }
        f.seek(SeekFrom::Start(head.len() as u64))?;
        f.by_ref().take(n - head.len() as u64).read_to_end(&mut head)?;
        if let Some(size) = image_size(&head) {
            return Ok(Some(size));
        }
    }
    Ok(None)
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

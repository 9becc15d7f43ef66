//! k-means anchors for the Sparse4D family: the training split's ground-truth boxes in the BEV
//! frame ([`training_boxes`]), k-means on their centres ([`kmeans`], [`kmeans_anchors`]), and
//! the `[K, 11]` float32 `.npy` file the family reads ([`write_anchors`], [`read_anchors`]).
//!
//! An anchor row is [`ANCHOR_DIM`] values
//! `[x, y, z, log w, log l, log h, sin yaw, cos yaw, vx, vy, vz]` in the BEV frame (the ego
//! frame at the sample's LIDAR_TOP key frame), `z` the gravity centre, `w, l, h` as in
//! [`BevBox::wlh`] (`l` along the heading).
//!
//! # What comes from where
//! The reference is Sparse4D's `tools/anchor_generator.py` (HorizonRobotics/Sparse4D), which
//! writes `nuscenes_kmeans900.npy`:
//! - **centre** `x, y, z`: the k-means cluster centres of the boxes' centres (as the
//!   reference, which fits scikit-learn's `KMeans(n_clusters=900)` on the `X, Y, Z` columns;
//!   scikit-learn's default seeding is greedy k-means++ with `2 + floor(ln k)` candidates per
//!   centre, followed by Lloyd iterations; both are done here, keyed by a ChaCha8 stream of
//!   the seed, where the reference leaves its random state unset).
//! - **size**: the same for every anchor, the log of the **mean** size of all boxes used
//!   (mean first, then log, as the reference's `np.log(gt[:, [W, L, H]].mean(axis=0))`).
//!   The reference's info files store sizes in mmdet3d's order `(l, w, h)` (`x_size` first,
//!   its `W` column) with yaw the heading of `x_size`, so its column 3 is the log mean
//!   *length*; here column 3 is the log mean *width* (bevcon's `[w, l, h]`). Both describe the
//!   same physical yaw-0 box; a reference file read with [`read_anchors`] has columns 3 and 4
//!   swapped with respect to this convention.
//! - **yaw**: 0 (`sin 0`, `cos 1`), as the reference (`anchor[:, COS_YAW] = 1`).
//! - **velocity**: 0, as the reference (the array starts as zeros).
//! - **boxes used**: the reference clusters every box of its train info file whose centre
//!   lies within `detection_range = 55` m (the 3D norm in the LIDAR_TOP sensor frame), of any
//!   category and with or without lidar points. [`training_boxes`] keeps the 10 detection
//!   classes only, measures the range in the xy plane of the BEV frame (the training
//!   pipeline's `CircleObjectRangeFilter` convention; the frames' origins differ in height
//!   only, which at 55 m changes the radius by centimetres), and optionally drops the boxes
//!   without lidar and radar points like the training targets
//!   ([`crate::pipeline::GtConfig::drop_empty`]).
//! - **file**: the reference saves the float64 array `np.zeros((K, 11))` filled in; the
//!   family's file is float32. [`read_anchors`] reads both.
//!
//! k > number of boxes is an error ([`AnchorError::TooFewPoints`]). With fewer *distinct*
//! centres than k, some anchors coincide (k-means++ then draws uniformly among the points,
//! and an emptied cluster is moved to the point farthest from its centre).

use crate::boxes::BevBox;
use crate::index::NuScenes;
use crate::pipeline::{select_gt_boxes, GtConfig, PipelineError};
use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Values per anchor row.
pub const ANCHOR_DIM: usize = 11;

/// The range filter of the reference's training pipeline and anchor generator, metres.
pub const DEFAULT_MAX_RANGE: f64 = 55.0;

/// The reference's maximum number of Lloyd iterations (scikit-learn's `max_iter`).
pub const DEFAULT_ITERS: usize = 300;

/// One anchor row, see the module docs.
pub type Anchor = [f32; ANCHOR_DIM];

/// Points per chunk of the parallel reductions (fixed, so sums do not depend on threads).
const CHUNK: usize = 4096;

/// Errors of anchor generation and anchor files.
#[derive(Debug, thiserror::Error)]
pub enum AnchorError {
    /// k = 0.
    #[error("k-means: the number of clusters must be at least 1")]
    NoClusters,
    /// More clusters than points.
    #[error("k-means: {k} clusters asked for but only {n} boxes to cluster (ask for at most {n}, or widen the range filter / split)")]
    TooFewPoints {
        /// Clusters asked for.
        k: usize,
        /// Points given.
        n: usize,
    },
    /// A point with a NaN or infinite coordinate.
    #[error("k-means: point {index} is not finite: {point:?}")]
    NonFinite {
        /// Index of the point.
        index: usize,
        /// Its coordinates.
        point: [f64; 3],
    },
    /// A bad argument (range filter), with what is wrong.
    #[error("{0}")]
    Argument(String),
    /// Reading the dataset's boxes failed.
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    /// An anchor file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// An anchor file that is not a `[K, 11]` float `.npy` array.
    #[error("{path}: not an anchor file (a [K, 11] float32 C-order .npy array): {message}")]
    Npy {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

impl From<crate::error::DataError> for AnchorError {
    fn from(e: crate::error::DataError) -> Self {
        AnchorError::Pipeline(PipelineError::Data(e))
    }
}

/// Result alias of this module.
pub type AnchorResult<T> = std::result::Result<T, AnchorError>;

/// Which ground-truth boxes [`training_boxes`] keeps (always: the 10 detection classes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxSelection {
    /// Keep boxes whose centre is at most this far from the BEV frame's origin in the xy
    /// plane (metres); `None` keeps all. The reference uses [`DEFAULT_MAX_RANGE`].
    pub max_range: Option<f64>,
    /// Drop boxes without lidar and radar points (as the training targets do by default);
    /// the reference's anchor generator keeps them.
    pub drop_empty: bool,
}

impl Default for BoxSelection {
    fn default() -> Self {
        BoxSelection { max_range: Some(DEFAULT_MAX_RANGE), drop_empty: false }
    }
}

/// The ground-truth boxes of the detection classes of every sample of `split`, each in its
/// sample's BEV frame (what the loader's targets are built from, [`select_gt_boxes`], before
/// augmentation), in sample and annotation table order, filtered by `sel`.
pub fn training_boxes(nusc: &NuScenes, split: &str, sel: &BoxSelection) -> AnchorResult<Vec<BevBox>> {
    if let Some(r) = sel.max_range {
        if !(r > 0.0) {
            return Err(AnchorError::Argument(format!("the range filter must be positive metres, not {r}")));
        }
    }
    let gt = GtConfig { drop_empty: sel.drop_empty };
    let mut out = Vec::new();
    for i in nusc.split_samples(split)? {
        for b in select_gt_boxes(nusc, i, &gt)? {
            let c = b.bev.center;
            if sel.max_range.is_none_or(|r| c.x.hypot(c.y) <= r) {
                out.push(b.bev);
            }
        }
    }
    Ok(out)
}

/// The result of [`kmeans`].
#[derive(Debug, Clone, PartialEq)]
pub struct KMeans {
    /// The k cluster centres.
    pub centres: Vec<[f64; 3]>,
    /// Each point's cluster (its nearest centre at the last assignment step).
    pub assignment: Vec<usize>,
    /// Lloyd iterations run (centre updates).
    pub iterations: usize,
    /// Whether the assignments stopped changing within the iteration limit.
    pub converged: bool,
}

fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    dx * dx + dy * dy + dz * dz
}

/// Nearest and second-nearest centre of `p`: (index, distance, second distance); ties go to
/// the lower index. The second distance is infinite with one centre.
fn nearest2(p: &[f64; 3], centres: &[[f64; 3]]) -> (usize, f64, f64) {
    let (mut best, mut d1, mut d2) = (0, f64::INFINITY, f64::INFINITY);
    for (j, c) in centres.iter().enumerate() {
        let d = dist2(p, c);
        if d < d1 {
            d2 = d1;
            d1 = d;
            best = j;
        } else if d < d2 {
            d2 = d;
        }
    }
    (best, d1.sqrt(), d2.sqrt())
}

/// Sum of `f` over `0..n` in fixed chunks (deterministic whatever the thread count).
fn chunked_sum(n: usize, f: impl Fn(usize) -> f64 + Sync) -> f64 {
    let parts: Vec<f64> = (0..n.div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| (c * CHUNK..((c + 1) * CHUNK).min(n)).map(&f).sum())
        .collect();
    parts.iter().sum()
}

/// For each target, the index of the first point whose cumulative weight exceeds it (the
/// last point with positive weight when rounding leaves none): one pass for all targets.
fn draw_by_weight(weights: &[f64], targets: &[f64]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..targets.len()).collect();
    order.sort_by(|&a, &b| targets[a].total_cmp(&targets[b]));
    let mut out = vec![0; targets.len()];
    let (mut acc, mut last_positive, mut next) = (0.0, 0, 0);
    for (i, &w) in weights.iter().enumerate() {
        if next == order.len() {
            break;
        }
        if w > 0.0 {
            acc += w;
            last_positive = i;
            while next < order.len() && acc > targets[order[next]] {
                out[order[next]] = i;
                next += 1;
            }
        }
    }
    for &t in &order[next..] {
        out[t] = last_positive;
    }
    out
}

/// Greedy k-means++ seeding (scikit-learn's `_kmeans_plusplus`): the first centre uniform, each
/// next one the best, by the resulting potential, of `2 + floor(ln k)` candidates drawn with
/// probability proportional to the squared distance to the nearest centre so far.
fn kmeans_plusplus(points: &[[f64; 3]], k: usize, rng: &mut ChaCha8Rng) -> Vec<[f64; 3]> {
    let n = points.len();
    let trials = 2 + (k as f64).ln().floor() as usize;
    let mut centres = Vec::with_capacity(k);
    let first = points[rng.random_range(0..n)];
    centres.push(first);
    let mut closest: Vec<f64> = points.par_iter().map(|p| dist2(p, &first)).collect();
    let mut potential = chunked_sum(n, |i| closest[i]);
    while centres.len() < k {
        if !(potential > 0.0) {
            // Every point sits on a centre: fewer distinct points than k.
            centres.push(points[rng.random_range(0..n)]);
            continue;
        }
        let targets: Vec<f64> = (0..trials).map(|_| rng.random::<f64>() * potential).collect();
        let candidates = draw_by_weight(&closest, &targets);
        // The potential of every candidate in one pass (fixed chunks: deterministic sums).
        let cps: Vec<[f64; 3]> = candidates.iter().map(|&c| points[c]).collect();
        let parts: Vec<Vec<f64>> = (0..n.div_ceil(CHUNK))
            .into_par_iter()
            .map(|ch| {
                let mut acc = vec![0.0; cps.len()];
                for i in ch * CHUNK..((ch + 1) * CHUNK).min(n) {
                    for (a, cp) in acc.iter_mut().zip(&cps) {
                        *a += closest[i].min(dist2(&points[i], cp));
                    }
                }
                acc
            })
            .collect();
        let mut best: Option<(f64, usize)> = None;
        for (t, &c) in candidates.iter().enumerate() {
            let pot: f64 = parts.iter().map(|p| p[t]).sum();
            if best.is_none_or(|(b, _)| pot < b) {
                best = Some((pot, c));
            }
        }
        let Some((pot, c)) = best else { break };
        let cp = points[c];
        closest.par_iter_mut().zip(points.par_iter()).for_each(|(d, p)| *d = d.min(dist2(p, &cp)));
        potential = pot;
        centres.push(cp);
    }
    centres
}

/// k-means of 3D points: greedy k-means++ seeding from a ChaCha8 stream of `seed`, then Lloyd
/// iterations (centre = mean of its points, each point to its nearest centre, computed
/// exactly with Hamerly's distance bounds to skip most distance evaluations) until the
/// assignments stop changing or `iters` centre updates. A cluster left empty is moved to the
/// point farthest from its own centre. Deterministic for a seed (any thread count).
///
/// Errors: `k == 0`, `k > points.len()`, a non-finite coordinate.
pub fn kmeans(points: &[[f64; 3]], k: usize, seed: u64, iters: usize) -> AnchorResult<KMeans> {
    let n = points.len();
    if k == 0 {
        return Err(AnchorError::NoClusters);
    }
    if k > n {
        return Err(AnchorError::TooFewPoints { k, n });
    }
    if let Some(index) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        return Err(AnchorError::NonFinite { index, point: points[index] });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut centres = kmeans_plusplus(points, k, &mut rng);

    // Initial assignment with Hamerly's bounds: upper = distance to the own centre, lower =
    // distance to the second nearest.
    let mut state: Vec<(usize, f64, f64)> = points.par_iter().map(|p| nearest2(p, &centres)).collect();
    let mut iterations = 0;
    let mut converged = false;
    while iterations < iters {
        // Update step.
        let mut sums = vec![[0.0f64; 3]; k];
        let mut counts = vec![0usize; k];
        for (p, &(a, _, _)) in points.iter().zip(&state) {
            counts[a] += 1;
            for d in 0..3 {
                sums[a][d] += p[d];
            }
        }
        let mut moved = centres.clone();
        for j in 0..k {
            if counts[j] > 0 {
                let c = counts[j] as f64;
                moved[j] = [sums[j][0] / c, sums[j][1] / c, sums[j][2] / c];
            }
        }
        if counts.contains(&0) {
            // Relocate empty clusters to the points farthest from their centres.
            let far: Vec<f64> = points.par_iter().zip(&state).map(|(p, &(a, _, _))| dist2(p, &moved[a])).collect();
            let mut order: Vec<usize> = (0..n).collect();
            order.sort_by(|&x, &y| far[y].total_cmp(&far[x]).then(x.cmp(&y)));
            let mut next = order.into_iter();
            for j in 0..k {
                if counts[j] == 0 {
                    if let Some(i) = next.next() {
                        moved[j] = points[i];
                    }
                }
            }
        }
        let delta: Vec<f64> = centres.iter().zip(&moved).map(|(a, b)| dist2(a, b).sqrt()).collect();
        centres = moved;
        iterations += 1;
        // The largest and second-largest movement (the lower bound falls by the largest
        // movement of any other centre).
        let (mut m1, mut m1j, mut m2) = (0.0f64, usize::MAX, 0.0f64);
        for (j, &d) in delta.iter().enumerate() {
            if d > m1 {
                m2 = m1;
                m1 = d;
                m1j = j;
            } else if d > m2 {
                m2 = d;
            }
        }
        // Half the distance of each centre to its nearest other centre.
        let half: Vec<f64> = (0..k)
            .into_par_iter()
            .map(|j| {
                let m = (0..k).filter(|&o| o != j).map(|o| dist2(&centres[j], &centres[o])).fold(f64::INFINITY, f64::min);
                0.5 * m.sqrt()
            })
            .collect();
        // Assignment step.
        let changed: usize = state
            .par_iter_mut()
            .zip(points.par_iter())
            .map(|(st, p)| {
                let (a, mut upper, mut lower) = *st;
                upper += delta[a];
                lower -= if a == m1j { m2 } else { m1 };
                let bound = half[a].max(lower);
                if upper <= bound {
                    *st = (a, upper, lower);
                    return 0;
                }
                upper = dist2(p, &centres[a]).sqrt();
                if upper <= bound {
                    *st = (a, upper, lower);
                    return 0;
                }
                let (b, d1, d2) = nearest2(p, &centres);
                // Keep the own centre on an exact tie.
                let b = if d1 == upper { a } else { b };
                *st = (b, d1, d2);
                usize::from(b != a)
            })
            .sum();
        if changed == 0 {
            converged = true;
            break;
        }
    }
    Ok(KMeans { centres, assignment: state.into_iter().map(|s| s.0).collect(), iterations, converged })
}

/// The anchors of the given cluster centres for the given boxes: centre = the cluster centre,
/// `log w, log l, log h` = the log of the boxes' mean size (the same for every anchor),
/// yaw 0 (`sin 0, cos 1`), velocity 0 (see the module docs for the reference). With no boxes
/// the size is that of a 1 m cube (log 0).
pub fn anchors_from_centres(centres: &[[f64; 3]], boxes: &[BevBox]) -> Vec<Anchor> {
    let mut mean = [0.0f64; 3];
    for b in boxes {
        mean[0] += b.wlh.x;
        mean[1] += b.wlh.y;
        mean[2] += b.wlh.z;
    }
    let n = boxes.len().max(1) as f64;
    let log_size = if boxes.is_empty() { [0.0; 3] } else { mean.map(|m| (m / n).ln()) };
    centres
        .iter()
        .map(|c| {
            let mut a = [0.0f32; ANCHOR_DIM];
            a[0] = c[0] as f32;
            a[1] = c[1] as f32;
            a[2] = c[2] as f32;
            a[3] = log_size[0] as f32;
            a[4] = log_size[1] as f32;
            a[5] = log_size[2] as f32;
            a[7] = 1.0;
            a
        })
        .collect()
}

/// The boxes' gravity centres, the points [`kmeans_anchors`] clusters.
pub fn box_centres(boxes: &[BevBox]) -> Vec<[f64; 3]> {
    boxes.iter().map(|b| b.center.to_array()).collect()
}

/// `k` anchors of `boxes` (BEV frame): [`kmeans`] of their centres with `seed` and at most
/// `iters` Lloyd iterations, then [`anchors_from_centres`]. Errors as [`kmeans`].
pub fn kmeans_anchors(boxes: &[BevBox], k: usize, seed: u64, iters: usize) -> AnchorResult<Vec<Anchor>> {
    let km = kmeans(&box_centres(boxes), k, seed, iters)?;
    Ok(anchors_from_centres(&km.centres, boxes))
}

/// Mean Euclidean distance of each point to its nearest centre (0 with no points).
pub fn mean_nearest_distance(points: &[[f64; 3]], centres: &[[f64; 3]]) -> f64 {
    if points.is_empty() || centres.is_empty() {
        return 0.0;
    }
    chunked_sum(points.len(), |i| nearest2(&points[i], centres).1) / points.len() as f64
}

const NPY_MAGIC: &[u8; 6] = b"\x93NUMPY";

/// The bytes of a NumPy format v1.0 `.npy` file holding `anchors` as a little-endian float32
/// C-order array of shape `(K, 11)` (header padded with spaces to a multiple of 64 bytes and
/// ended by a newline, as `np.save` writes it).
pub fn anchors_npy_bytes(anchors: &[Anchor]) -> Vec<u8> {
    let dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {}), }}", anchors.len(), ANCHOR_DIM);
    let unpadded = NPY_MAGIC.len() + 2 + 2 + dict.len() + 1;
    let pad = unpadded.div_ceil(64) * 64 - unpadded;
    let header_len = dict.len() + pad + 1;
    let mut out = Vec::with_capacity(unpadded + pad + anchors.len() * ANCHOR_DIM * 4);
    out.extend_from_slice(NPY_MAGIC);
    out.extend_from_slice(&[1, 0]);
    // header_len < 64 KiB: the dictionary is short.
    out.extend_from_slice(&(header_len as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.extend(std::iter::repeat_n(b' ', pad));
    out.push(b'\n');
    for a in anchors {
        for v in a {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Writes `anchors` to `path` as a `[K, 11]` float32 `.npy` file ([`anchors_npy_bytes`]),
/// atomically (a temporary file beside it, then a rename).
pub fn write_anchors(path: &Path, anchors: &[Anchor]) -> AnchorResult<()> {
    let io = |p: &Path, e| AnchorError::Io { path: p.to_path_buf(), source: e };
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp).map_err(|e| io(&tmp, e))?;
        f.write_all(&anchors_npy_bytes(anchors)).map_err(|e| io(&tmp, e))?;
        f.sync_all().map_err(|e| io(&tmp, e))?;
        std::fs::rename(&tmp, path).map_err(|e| io(path, e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// The value of `key` in a NumPy header dictionary (`{'descr': '<f4', 'fortran_order': False,
/// 'shape': (3, 11), }`), as its source text.
fn header_value<'a>(dict: &'a str, key: &str) -> Option<&'a str> {
    let start = ["'", "\""].iter().find_map(|q| dict.find(&format!("{q}{key}{q}")))? + key.len() + 2;
    let rest = dict[start..].trim_start().strip_prefix(':')?.trim_start();
    let end = if rest.starts_with('(') {
        rest.find(')')? + 1
    } else if let Some(q) = rest.chars().next().filter(|c| *c == '\'' || *c == '"') {
        rest[1..].find(q)? + 2
    } else {
        rest.find([',', '}']).unwrap_or(rest.len())
    };
    Some(rest[..end].trim())
}

/// Parses `.npy` bytes into anchor rows; errors as plain messages.
fn parse_anchors_npy(bytes: &[u8]) -> Result<Vec<Anchor>, String> {
    if bytes.len() < 10 || &bytes[..6] != NPY_MAGIC {
        return Err("no NumPy magic string (\\x93NUMPY) at the start".into());
    }
    let (major, minor) = (bytes[6], bytes[7]);
    let (header_len, header_start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
        _ => return Err(format!("unsupported .npy format version {major}.{minor}")),
    };
    let data_start = header_start + header_len;
    let header = bytes.get(header_start..data_start).ok_or("the header is cut short")?;
    let dict = std::str::from_utf8(header).map_err(|_| "the header is not text")?.trim();
    let descr = header_value(dict, "descr").ok_or("the header has no 'descr'")?.trim_matches(['\'', '"']);
    let itemsize = match descr {
        "<f4" => 4,
        "<f8" => 8,
        other => {
            return Err(format!("dtype '{other}', expected little-endian float32 '<f4' (float64 '<f8' is read too)"))
        }
    };
    match header_value(dict, "fortran_order") {
        Some("False") => {}
        Some("True") => return Err("Fortran-order array; save a C-order one (np.ascontiguousarray)".into()),
        _ => return Err("the header has no 'fortran_order'".into()),
    }
    let shape_text = header_value(dict, "shape").ok_or("the header has no 'shape'")?;
    let shape: Vec<usize> = shape_text
        .trim_matches(['(', ')'])
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| format!("bad shape {shape_text}")))
        .collect::<Result<_, _>>()?;
    if shape.len() != 2 || shape[1] != ANCHOR_DIM {
        return Err(format!("shape {shape_text}, expected (K, {ANCHOR_DIM})"));
    }
    if shape[0] == 0 {
        return Err("shape (0, 11): no anchors".into());
    }
    let data = &bytes[data_start..];
    let want = shape[0] * ANCHOR_DIM * itemsize;
    if data.len() != want {
        return Err(format!("{} data bytes for shape {shape_text} of {descr}, expected {want}", data.len()));
    }
    let values: Vec<f32> = if itemsize == 4 {
        data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
    } else {
        data.chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32)
            .collect()
    };
    let rows: Vec<Anchor> = values.chunks_exact(ANCHOR_DIM).map(|r| std::array::from_fn(|i| r[i])).collect();
    if let Some(i) = rows.iter().position(|r| r.iter().any(|v| !v.is_finite())) {
        return Err(format!("anchor {i} has a non-finite value: {:?}", rows[i]));
    }
    Ok(rows)
}

/// Reads a `[K, 11]` anchor file: what [`write_anchors`] writes, and what `np.save` writes for
/// a C-order float32 (or float64, converted) array of shape `(K, 11)` (format versions 1.0 to
/// 3.0). Any other file is an [`AnchorError::Npy`] naming it and what is wrong; non-finite
/// values are refused.
pub fn read_anchors(path: &Path) -> AnchorResult<Vec<Anchor>> {
    let bytes = std::fs::read(path).map_err(|e| AnchorError::Io { path: path.to_path_buf(), source: e })?;
    parse_anchors_npy(&bytes).map_err(|message| AnchorError::Npy { path: path.to_path_buf(), message })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DVec2, DVec3};

    /// `per` points around each of `centres`, deterministic jitter of at most `spread`.
    fn blobs(centres: &[[f64; 3]], per: usize, spread: f64) -> Vec<[f64; 3]> {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut pts = Vec::new();
        for _ in 0..per {
            for c in centres {
                pts.push(std::array::from_fn(|d| c[d] + spread * (2.0 * rng.random::<f64>() - 1.0)));
            }
        }
        pts
    }

    const BLOBS: [[f64; 3]; 3] = [[20.0, 5.0, 1.0], [-15.0, -10.0, 0.5], [3.0, 30.0, 2.0]];

    #[test]
    fn anchors_kmeans_finds_three_separated_blobs() {
        let pts = blobs(&BLOBS, 200, 1.0);
        for seed in 0..5 {
            let km = kmeans(&pts, 3, seed, 100).unwrap();
            assert!(km.converged, "seed {seed}");
            for b in &BLOBS {
                let d = km.centres.iter().map(|c| dist2(c, b).sqrt()).fold(f64::INFINITY, f64::min);
                assert!(d < 0.15, "seed {seed}: blob {b:?} is {d} m from the nearest centre {:?}", km.centres);
            }
            // every point sits in its own blob's cluster
            for (i, p) in pts.iter().enumerate() {
                let nearest = km.centres.iter().enumerate().min_by(|a, b| dist2(a.1, p).total_cmp(&dist2(b.1, p))).unwrap().0;
                assert_eq!(km.assignment[i], nearest);
                assert_eq!(km.assignment[i], km.assignment[i % 3], "point {i}");
            }
        }
    }

    #[test]
    fn anchors_kmeans_is_deterministic_for_a_seed_and_equals_plain_lloyd() {
        let pts = blobs(&[[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 1.0], [30.0, -20.0, 0.0]], 300, 6.0);
        let a = kmeans(&pts, 17, 3, 300).unwrap();
        let b = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| kmeans(&pts, 17, 3, 300).unwrap());
        assert_eq!(a, b);
        let c = kmeans(&pts, 17, 4, 300).unwrap();
        assert_ne!(a.centres, c.centres);
        // Hamerly's bounds change nothing: the fixed point of plain Lloyd.
        assert!(a.converged);
        for (i, p) in pts.iter().enumerate() {
            let (j, _, _) = nearest2(p, &a.centres);
            assert_eq!(a.assignment[i], j, "point {i}");
        }
        for (j, c) in a.centres.iter().enumerate() {
            let mine: Vec<&[f64; 3]> = pts.iter().zip(&a.assignment).filter(|(_, &x)| x == j).map(|(p, _)| p).collect();
            assert!(!mine.is_empty());
            for d in 0..3 {
                let m = mine.iter().map(|p| p[d]).sum::<f64>() / mine.len() as f64;
                assert!((m - c[d]).abs() < 1e-9, "centre {j} dim {d}: {m} vs {}", c[d]);
            }
        }
    }

    #[test]
    fn anchors_kmeans_errors_and_edge_cases() {
        let pts = blobs(&BLOBS, 1, 0.0);
        let e = kmeans(&pts, 4, 0, 10).unwrap_err();
        assert!(matches!(e, AnchorError::TooFewPoints { k: 4, n: 3 }), "{e}");
        assert!(e.to_string().contains("4 clusters asked for but only 3 boxes"), "{e}");
        assert!(matches!(kmeans(&pts, 0, 0, 10), Err(AnchorError::NoClusters)));
        let mut bad = pts.clone();
        bad[1][2] = f64::NAN;
        assert!(matches!(kmeans(&bad, 2, 0, 10), Err(AnchorError::NonFinite { index: 1, .. })));
        // k = n: every point its own centre
        let km = kmeans(&pts, 3, 0, 10).unwrap();
        let mut got = km.centres.clone();
        got.sort_by(|a, b| a[0].total_cmp(&b[0]));
        let mut want = BLOBS.to_vec();
        want.sort_by(|a, b| a[0].total_cmp(&b[0]));
        assert_eq!(got, want);
        // fewer distinct points than k: finite, coinciding centres
        let dup = vec![[1.0, 2.0, 3.0]; 5];
        let km = kmeans(&dup, 3, 0, 10).unwrap();
        assert!(km.centres.iter().all(|c| *c == [1.0, 2.0, 3.0]));
        // iters = 0: the k-means++ seeds, each a data point
        let km = kmeans(&blobs(&BLOBS, 50, 1.0), 3, 1, 0).unwrap();
        assert_eq!((km.iterations, km.converged), (0, false));
    }

    #[test]
    fn anchors_rows_follow_the_reference_layout() {
        let bx = |x: f64, wlh: [f64; 3]| BevBox {
            center: DVec3::new(x, 1.0, 0.8),
            wlh: DVec3::from_array(wlh),
            yaw: 1.0,
            velocity: DVec2::new(3.0, 0.0),
        };
        let boxes = [bx(10.0, [2.0, 4.0, 1.5]), bx(10.2, [1.0, 2.0, 2.5]), bx(-5.0, [0.6, 0.6, 1.8])];
        let a = kmeans_anchors(&boxes, 2, 0, 50).unwrap();
        assert_eq!(a.len(), 2);
        let mut xs: Vec<f32> = a.iter().map(|r| r[0]).collect();
        xs.sort_by(f32::total_cmp);
        assert!((xs[0] + 5.0).abs() < 1e-6 && (xs[1] - 10.1).abs() < 1e-5, "{xs:?}");
        for r in &a {
            assert!((r[1] - 1.0).abs() < 1e-6 && (r[2] - 0.8).abs() < 1e-6);
            // log of the mean size, not the mean of the logs
            assert!((r[3] - (3.6f32 / 3.0).ln()).abs() < 1e-6, "{r:?}");
            assert!((r[4] - (6.6f32 / 3.0).ln()).abs() < 1e-6, "{r:?}");
            assert!((r[5] - (5.8f32 / 3.0).ln()).abs() < 1e-6, "{r:?}");
            assert_eq!(&r[6..], &[0.0, 1.0, 0.0, 0.0, 0.0]);
        }
    }

    #[test]
    fn anchors_npy_round_trip_and_header_layout() {
        let dir = tempfile::tempdir().unwrap();
        let rows: Vec<Anchor> = (0..5).map(|i| std::array::from_fn(|j| (i * 11 + j) as f32 * 0.25 - 3.0)).collect();
        let p = dir.path().join("a.npy");
        write_anchors(&p, &rows).unwrap();
        assert_eq!(read_anchors(&p).unwrap(), rows);
        let bytes = std::fs::read(&p).unwrap();
        let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + header_len) % 64, 0);
        assert_eq!(bytes[10 + header_len - 1], b'\n');
        assert_eq!(bytes.len(), 10 + header_len + 5 * 11 * 4);
        assert!(std::str::from_utf8(&bytes[10..10 + header_len]).unwrap().starts_with("{'descr': '<f4', 'fortran_order': False, 'shape': (5, 11), }"));
        // no temporary file is left behind
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
    }

    /// Written by numpy 2.4.6:
    /// `a = (np.arange(33, dtype=np.float32).reshape(3, 11) - 5) / 4;`
    /// `np.save("anchors_3x11_f4.npy", a); np.save("anchors_3x11_f8.npy", a.astype(np.float64))`
    /// (float64 is what the reference's generator saves).
    #[test]
    fn anchors_read_files_written_by_numpy() {
        let want: Vec<Anchor> = (0..3).map(|i| std::array::from_fn(|j| ((i * 11 + j) as f32 - 5.0) / 4.0)).collect();
        assert_eq!(read_anchors(&fixture("anchors_3x11_f4.npy")).unwrap(), want);
        assert_eq!(read_anchors(&fixture("anchors_3x11_f8.npy")).unwrap(), want);
        // our bytes equal numpy's
        assert_eq!(anchors_npy_bytes(&want), std::fs::read(fixture("anchors_3x11_f4.npy")).unwrap());
    }

    #[test]
    fn anchors_bad_files_are_named_with_the_reason() {
        let dir = tempfile::tempdir().unwrap();
        let case = |name: &str, bytes: Vec<u8>, why: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, bytes).unwrap();
            let e = read_anchors(&p).unwrap_err().to_string();
            assert!(e.contains(&p.display().to_string()) && e.contains(why), "{name}: {e}");
        };
        let good = anchors_npy_bytes(&[[0.5; 11], [1.5; 11]]);
        let with_header = |dict: &str, data: usize| {
            let mut b = NPY_MAGIC.to_vec();
            b.extend_from_slice(&[1, 0]);
            b.extend_from_slice(&((dict.len() + 1) as u16).to_le_bytes());
            b.extend_from_slice(dict.as_bytes());
            b.push(b'\n');
            b.extend(std::iter::repeat_n(0u8, data));
            b
        };
        case("text.npy", b"hello world, not numpy".to_vec(), "no NumPy magic");
        case("cut.npy", good[..good.len() - 4].to_vec(), "84 data bytes for shape (2, 11) of <f4, expected 88");
        case("i4.npy", with_header("{'descr': '<i4', 'fortran_order': False, 'shape': (2, 11), }", 88), "dtype '<i4'");
        case("f2.npy", with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 10), }", 80), "shape (2, 10), expected (K, 11)");
        case("f3.npy", with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 11, 1), }", 88), "expected (K, 11)");
        case("fo.npy", with_header("{'descr': '<f4', 'fortran_order': True, 'shape': (2, 11), }", 88), "Fortran-order");
        case("nan.npy", anchors_npy_bytes(&[[0.5; 11], [f32::NAN; 11]]), "anchor 1 has a non-finite value");
        let missing = dir.path().join("missing.npy");
        let e = read_anchors(&missing).unwrap_err().to_string();
        assert!(e.contains(&missing.display().to_string()), "{e}");
    }

    /// Speed on the reference's scale: 100k boxes, k = 900 (run with `--ignored --nocapture`).
    #[test]
    #[ignore]
    fn anchors_kmeans_100k_points_900_clusters() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let pts: Vec<[f64; 3]> = (0..100_000)
            .map(|_| {
                let r = 55.0 * rng.random::<f64>().sqrt();
                let t = std::f64::consts::TAU * rng.random::<f64>();
                [r * t.cos(), r * t.sin(), 2.0 * rng.random::<f64>() - 1.0]
            })
            .collect();
        let t = std::time::Instant::now();
        let seeds = kmeans(&pts, 900, 0, 0).unwrap();
        println!("k-means++ seeding: {:.1} s, mean distance {:.3} m", t.elapsed().as_secs_f64(), mean_nearest_distance(&pts, &seeds.centres));
        let t = std::time::Instant::now();
        let km = kmeans(&pts, 900, 0, 300).unwrap();
        println!(
            "100k points, k=900: {} iterations, converged {}, {:.1} s, mean distance {:.3} m",
            km.iterations,
            km.converged,
            t.elapsed().as_secs_f64(),
            mean_nearest_distance(&pts, &km.centres)
        );
    }
}

//! Image-guided queries (**not Sparse4D v1**; the idea of Far3D and MV2D: 2D detections lifted
//! by their depth become 3D queries), `model.sparse4d.image_queries` ([`ImageQueriesConfig`]).
//!
//! In every forward, training and inference alike, the perspective head's outputs of the
//! current frame (`bevcon_heads::aux_perspective`, one FPN level, per camera) give per sample
//! the `K = num` best heatmap peaks over all cameras (sigmoid, max over classes, a
//! `nms_kernel`-window max-pool peak test, at least `min_score`), each lifted at its predicted
//! depth into the BEV frame: the anchor `[x, y, z, log w, log l, log h, 0, 1, 0, 0, 0]` with
//! the class's size from `class_sizes`, yaw 0, velocity 0. Everything here is computed from
//! detached values on the host: no gradient flows into the proposal (the perspective head learns
//! from its own loss alone). The view ([`crate::view::Sparse4dView::run_with`]) puts them in the
//! last `K` slots of the instance bank.

use bevcon_core::rig::{mat4_inv, RigTensors};
use bevcon_heads::aux_perspective::AuxPerspectiveOutputs;
use candle_core::{DType, Tensor};

use crate::config::{ImageQueriesConfig, ANCHOR_SIZE};
use crate::error::{check_dims, config_err, Result};

/// The largest depth a query is lifted to, metres: the predicted depth is clamped to
/// `[aux_perspective.min_depth, MAX_QUERY_DEPTH]` so that an untrained head's wild log depth
/// cannot give a non-finite anchor.
pub const MAX_QUERY_DEPTH: f64 = 1000.0;

/// One heatmap peak that became a query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImagePeak {
    /// Camera of the sample.
    pub camera: usize,
    /// Cell row on the perspective head's level.
    pub row: usize,
    /// Cell column.
    pub col: usize,
    /// The class of the largest heatmap value of the cell.
    pub class: usize,
    /// Its sigmoid score.
    pub score: f32,
    /// The cell centre `(u, v)` in network-input pixels (`(col + 0.5) x stride`,
    /// `(row + 0.5) x stride`).
    pub pixel: [f64; 2],
    /// The depth it is lifted at, metres (`exp(log depth)`, clamped; see [`MAX_QUERY_DEPTH`]).
    pub depth: f64,
}

/// The image-guided queries of a batch.
#[derive(Debug, Clone)]
pub struct ImageQueries {
    /// `[B, K, 11]` anchors, best peak first; row `j >= counts[s]` of sample `s` is a neutral
    /// filler (centre 0, log size 0, yaw 0) that the view does not use.
    pub anchor: Tensor,
    /// Per sample, how many rows are peaks (at most `K`).
    pub counts: Vec<usize>,
    /// Per sample, the peaks in row order.
    pub peaks: Vec<Vec<ImagePeak>>,
}

/// The flat indices (row-major into `[h, w]`) of the cells of `scores` `[h * w]` that equal the
/// maximum of their `kernel x kernel` window (clipped at the borders, as a max-pool padded with
/// `-inf`); non-finite cells are never peaks. `kernel` odd.
#[allow(clippy::manual_is_multiple_of)]
pub fn window_peaks(scores: &[f32], h: usize, w: usize, kernel: usize) -> Result<Vec<usize>> {
    if scores.len() != h * w {
        return Err(config_err("image_queries", format!("{} scores for a {h} x {w} map", scores.len())));
    }
    if kernel == 0 || kernel % 2 == 0 {
        return Err(config_err("image_queries.nms_kernel", format!("{kernel} must be odd and positive")));
    }
    let r = kernel / 2;
    let mut out = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let v = scores[y * w + x];
            if !v.is_finite() {
                continue;
            }
            let mut peak = true;
            'win: for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
                for xx in x.saturating_sub(r)..(x + r + 1).min(w) {
                    if scores[yy * w + xx] > v {
                        peak = false;
                        break 'win;
                    }
                }
            }
            if peak {
                out.push(y * w + x);
            }
        }
    }
    Ok(out)
}

/// The image-guided queries of a batch of `b` samples of `n` cameras from the perspective
/// head's outputs `out` (`heatmap` `[B * N, classes, H, W]` logits, `log_depth`
/// `[B * N, 1, H, W]`, entry `sample * N + camera`; read detached) on a level of `stride`
/// network-input pixels per cell, lifted through `rig.bev_to_img` `[B, N, 4, 4]` (BEV frame ->
/// `[u d, v d, d, 1]`), the depth clamped to `[min_depth, MAX_QUERY_DEPTH]`. Per sample: the
/// peaks of every camera ([`window_peaks`] of the sigmoid's max over classes) scoring at least
/// `cfg.min_score`, best first (ties: lower camera, then lower cell index), the first
/// `cfg.num`. Returns anchors `[B, cfg.num, 11]` (see [`ImageQueries`]). Errors on a bad
/// shape, a class without a size, or a singular camera matrix.
pub fn build_image_queries(cfg: &ImageQueriesConfig, out: &AuxPerspectiveOutputs, b: usize, n: usize, stride: usize, rig: &RigTensors, min_depth: f64) -> Result<ImageQueries> {
    let hm = out.heatmap.detach();
    let (bn, ncls, h, w) = hm.dims4()?;
    check_dims(&hm, "image queries heatmap", &[b * n, ncls, h, w])?;
    let ld = out.log_depth.detach();
    check_dims(&ld, "image queries log depth", &[b * n, 1, h, w])?;
    check_dims(&rig.bev_to_img, "image queries bev_to_img", &[b, n, 4, 4])?;
    if bn == 0 || ncls == 0 || h == 0 || w == 0 || stride == 0 {
        return Err(config_err("image_queries", format!("an empty perspective map [{bn}, {ncls}, {h}, {w}] (stride {stride})")));
    }
    if ncls > cfg.class_sizes.len() {
        return Err(config_err("image_queries.class_sizes", format!("{} rows for a heatmap of {ncls} classes", cfg.class_sizes.len())));
    }
    let k = cfg.num;
    let (dev, dtype) = (out.heatmap.device(), out.heatmap.dtype());
    // max over classes on the device (sigmoid is monotone: the max of the logits, then sigmoid)
    let best = hm.max(1)?; // [B N, H, W]
    let scores: Vec<f32> = candle_nn::ops::sigmoid(&best)?.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let classes: Vec<u32> = hm.argmax(1)?.flatten_all()?.to_vec1()?;
    let log_depth: Vec<f32> = ld.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let mats: Vec<f64> = rig.bev_to_img.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
    let (lo, hi) = (min_depth.max(1e-6).ln(), MAX_QUERY_DEPTH.ln());
    let cells = h * w;
    let mut rows = Vec::with_capacity(b * k * ANCHOR_SIZE);
    let mut counts = Vec::with_capacity(b);
    let mut peaks = Vec::with_capacity(b);
    for s in 0..b {
        // (score, camera, cell) of every peak of the sample's cameras
        let mut cand: Vec<(f32, usize, usize)> = Vec::new();
        for cam in 0..n {
            let plane = (s * n + cam) * cells;
            let sc = &scores[plane..plane + cells];
            for i in window_peaks(sc, h, w, cfg.nms_kernel)? {
                if (sc[i] as f64) >= cfg.min_score && log_depth[plane + i].is_finite() {
                    cand.push((sc[i], cam, i));
                }
            }
        }
        cand.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)).then(x.2.cmp(&y.2)));
        cand.truncate(k);
        let mut inv: Vec<Option<[f64; 16]>> = vec![None; n];
        let mut ps = Vec::with_capacity(cand.len());
        for &(score, cam, i) in &cand {
            let m = match inv[cam] {
                Some(m) => m,
                None => {
                    let o = (s * n + cam) * 16;
                    let m = mat4_inv(&mats[o..o + 16]).ok_or_else(|| config_err("image_queries", format!("the bev_to_img of sample {s}, camera {cam} is singular")))?;
                    inv[cam] = Some(m);
                    m
                }
            };
            let (row, col) = (i / w, i % w);
            let class = classes[(s * n + cam) * cells + i] as usize;
            let size = cfg.class_sizes.get(class).ok_or_else(|| config_err("image_queries.class_sizes", format!("no size for class {class}")))?;
            let depth = (log_depth[(s * n + cam) * cells + i] as f64).clamp(lo, hi).exp();
            let (u, v) = ((col as f64 + 0.5) * stride as f64, (row as f64 + 0.5) * stride as f64);
            let hom = [u * depth, v * depth, depth, 1.0];
            let p: [f64; 4] = std::array::from_fn(|r| (0..4).map(|c| m[r * 4 + c] * hom[c]).sum());
            let q = if p[3].abs() > 1e-12 { p[3] } else { 1.0 };
            let centre = [p[0] / q, p[1] / q, p[2] / q];
            if !centre.iter().all(|x| x.is_finite()) {
                return Err(config_err("image_queries", format!("sample {s}, camera {cam}: the peak at ({row}, {col}) lifts to a non-finite point")));
            }
            rows.extend([centre[0] as f32, centre[1] as f32, centre[2] as f32, size[0].ln() as f32, size[1].ln() as f32, size[2].ln() as f32, 0.0, 1.0, 0.0, 0.0, 0.0]);
            ps.push(ImagePeak { camera: cam, row, col, class, score, pixel: [u, v], depth });
        }
        for _ in ps.len()..k {
            rows.extend([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
        }
        counts.push(ps.len());
        peaks.push(ps);
    }
    // anchors are geometry: f32 whatever the heatmap's dtype
    let anchor = Tensor::from_vec(rows, (b, k, ANCHOR_SIZE), dev)?.to_dtype(bevcon_layers::sampling::coord_dtype(dtype))?;
    Ok(ImageQueries { anchor, counts, peaks })
}

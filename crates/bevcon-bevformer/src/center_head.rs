//! The dense CenterPoint head (`model.bevformer.head: center`; not BEVFormer's reference head,
//! which is [`crate::head::BevFormerHead`]): on the final BEV map a shared 3x3 conv, then one
//! small conv branch per output predicts, for every BEV cell, one centre heatmap per class and
//! a box code `[dx, dy, z, log w, log l, log h, sin yaw, cos yaw, vx, vy]` relative to the cell.
//! Trained as CenterPoint: Gaussian focal loss against CenterNet Gaussians at the objects'
//! centre cells, L1 on the codes read at those cells; decoded by max-pool NMS on the heatmaps and
//! top-k. Every BEV cell gets a target and nothing is matched, which is what makes a detector
//! trained from scratch on a short schedule learn (BEVDet's head is this one). With
//! `center_head.upsample` = u > 1 the outputs, targets and decoding live on a u times finer grid
//! ([`crate::config::CenterHeadConfig::output_grid`]): each output conv predicts u^2 times its
//! channels on the BEV map, rearranged by [`pixel_shuffle`].
//!
//! Names under `pts_bbox_head.` (mmdet3d's `CenterHead` with one task): `shared_conv.{conv,bn}`,
//! `task_heads.0.{reg,height,dim,rot,vel,heatmap}.{i}.{conv,bn}` for the hidden convs and
//! `task_heads.0.{..}.{num_convs - 1}.{weight,bias}` for the output conv.

use bevcon_core::detector::{Detection, DetectionHead, LossTerms};
use bevcon_core::rig::BevGrid;
use bevcon_core::targets::BoxTargets;
use bevcon_core::view::ViewOutput;
use bevcon_layers::conv::{Conv2d, Conv2dConfig};
use bevcon_layers::losses::{clip_sigmoid, gaussian_focal_loss, l1_loss, FocalConfig, Reduction};
use bevcon_layers::norm::{BatchNorm2d, BatchNormConfig};
use candle_core::{DType, Tensor};
use candle_nn::VarBuilder;

use crate::aux_heatmap::{draw_gaussians, HEATMAP_INIT_BIAS};
use crate::box_code::{decode_box, encode_box, target_rows};
use crate::config::{BevFormerConfig, CODE_SIZE};
use crate::error::{check_dims, config_err, Result};
use crate::head::final_bev_map;
use crate::profile::timed;

/// The regression branches and their widths, in code order (sum = [`CODE_SIZE`]).
pub const BRANCHES: [(&str, usize); 5] = [("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2)];

/// Where `[log w, log l, log h]` sit in the code of [`encode_center`].
const SIZE_CODE: std::ops::Range<usize> = 3..6;

/// Adds `sign` times the log size prior `[log w_c, log l_c, log h_c]` to the size entries of a
/// code (-1: absolute -> relative to the class, the targets; +1: back, the decoding).
fn shift_sizes(code: &mut [f32; CODE_SIZE], log_prior: [f32; 3], sign: f32) {
    for (v, p) in code[SIZE_CODE].iter_mut().zip(log_prior) {
        *v += sign * p;
    }
}

/// The centre cell (`row * W + col`) and code of one target row `[cx, cy, cz, w, l, h, yaw,
/// vx, vy]` (gravity centre) on `grid`, or `None` when the centre lies outside the grid or a
/// value is not finite. Code: `[cx_cell - col, cy_cell - row, cz, log w, log l, log h, sin yaw,
/// cos yaw, vx, vy]` (sizes clamped to >= 1e-3 m before the log).
pub fn encode_center(grid: &BevGrid, b: &[f32; 9]) -> Option<(usize, [f32; CODE_SIZE])> {
    if b.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let (fc, fr) = grid.to_cell(b[0] as f64, b[1] as f64);
    if !(fc >= 0.0 && fr >= 0.0 && fc < grid.w as f64 && fr < grid.h as f64) {
        return None;
    }
    let (col, row) = (fc.floor(), fr.floor());
    // BEVFormer's code [cx, cy, log w, log l, cz, log h, sin, cos, vx, vy], centre made relative
    let c = encode_box(b);
    let code = [(fc - col) as f32, (fr - row) as f32, c[4], c[2], c[3], c[5], c[6], c[7], c[8], c[9]];
    Some((row as usize * grid.w + col as usize, code))
}

/// The box `[cx, cy, cz, w, l, h, yaw, vx, vy]` of a code predicted at `cell` (inverse of
/// [`encode_center`]; `yaw = atan2(sin, cos)`).
pub fn decode_center(grid: &BevGrid, cell: usize, c: &[f32; CODE_SIZE]) -> [f32; 9] {
    let (col, row) = ((cell % grid.w) as f64, (cell / grid.w) as f64);
    let x = grid.x_min + (col + c[0] as f64) * grid.dx();
    let y = grid.y_min + (row + c[1] as f64) * grid.dy();
    decode_box(&[x as f32, y as f32, c[3], c[4], c[2], c[5], c[6], c[7], c[8], c[9]])
}

/// PyTorch's `PixelShuffle(u)`: `[B, C * u * u, H, W]` -> `[B, C, H * u, W * u]`, input channel
/// `c * u * u + i * u + j` going to output cell `(h * u + i, w * u + j)` of channel `c`. Only
/// reshapes and a permute (their backward is exact).
pub fn pixel_shuffle(x: &Tensor, u: usize) -> Result<Tensor> {
    let (b, cuu, h, w) = x.dims4()?;
    if u == 0 || cuu % (u * u) != 0 {
        return Err(config_err("center_head.upsample", format!("{u} does not divide the {cuu} channels into u^2 groups")));
    }
    if u == 1 {
        return Ok(x.clone());
    }
    let c = cuu / (u * u);
    Ok(x.reshape((b, c, u, u, h, w))?.permute((0, 1, 4, 2, 5, 3))?.reshape((b, c, h * u, w * u))?)
}

/// 3x3 conv (no bias) -> BN -> ReLU (mmcv `ConvModule`, names `conv`, `bn`).
#[derive(Debug, Clone)]
struct ConvBnRelu {
    conv: Conv2d,
    bn: BatchNorm2d,
}

impl ConvBnRelu {
    fn new(cin: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { conv: Conv2d::new(Conv2dConfig::new(cin, cout, 3, 1, 1).no_bias(), vb.pp("conv"))?, bn: BatchNorm2d::new(cout, BatchNormConfig::default(), vb.pp("bn"))? })
    }
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        Ok(self.bn.forward_relu_t(&self.conv.forward(x)?, None, train)?)
    }
}

/// `num_convs - 1` hidden [`ConvBnRelu`] then an output 3x3 conv with bias.
#[derive(Debug, Clone)]
struct Branch {
    hidden: Vec<ConvBnRelu>,
    out: Conv2d,
}

impl Branch {
    fn new(cin: usize, head_conv: usize, cout: usize, num_convs: usize, out_bias: Option<f64>, vb: VarBuilder) -> Result<Self> {
        let mut hidden = Vec::with_capacity(num_convs.saturating_sub(1));
        let mut c = cin;
        for i in 0..num_convs.saturating_sub(1) {
            hidden.push(ConvBnRelu::new(c, head_conv, vb.pp(i.to_string()))?);
            c = head_conv;
        }
        let ovb = vb.pp((num_convs.max(1) - 1).to_string());
        if let Some(bias) = out_bias {
            // created first so that the conv below finds it: the output bias starts at the
            // heatmap prior (an initial value only; a loaded checkpoint wins)
            ovb.get_with_hints(cout, "bias", candle_nn::Init::Const(bias))?;
        }
        let out = Conv2d::new(Conv2dConfig::new(c, cout, 3, 1, 1), ovb)?;
        Ok(Self { hidden, out })
    }
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut x = x.clone();
        for h in &self.hidden {
            x = h.forward(&x, train)?;
        }
        Ok(self.out.forward(&x)?)
    }
}

/// The head's dense outputs.
#[derive(Debug, Clone)]
pub struct CenterOutputs {
    /// `[B, num_classes, H, W]` heatmap logits (`H, W` = the output grid's, the BEV map's times
    /// `center_head.upsample`).
    pub heatmap: Tensor,
    /// `[B, 10, H, W]` per-cell codes of the output grid (see [`encode_center`]).
    pub boxes: Tensor,
}

/// The dense CenterPoint head; see the module docs.
#[derive(Debug, Clone)]
pub struct CenterHead {
    cfg: BevFormerConfig,
    /// The output grid (`center_head.output_grid` of the BEV grid).
    grid: BevGrid,
    shared: ConvBnRelu,
    branches: Vec<Branch>,
    heatmap: Branch,
}

impl CenterHead {
    /// Builds the head from `vb` = the `pts_bbox_head` node.
    pub fn new(cfg: &BevFormerConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let ch = &cfg.center_head;
        let s = ch.share_conv_channels;
        let uu = ch.upsample * ch.upsample;
        let tvb = vb.pp("task_heads.0");
        let branches = BRANCHES.iter().map(|(name, n)| Branch::new(s, ch.head_conv, n * uu, ch.num_convs, None, tvb.pp(*name))).collect::<Result<_>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            grid: ch.output_grid(cfg.grid()),
            shared: ConvBnRelu::new(cfg.embed_dims, s, vb.pp("shared_conv"))?,
            branches,
            heatmap: Branch::new(s, ch.head_conv, cfg.num_classes * uu, ch.num_convs, Some(HEATMAP_INIT_BIAS), tvb.pp("heatmap"))?,
        })
    }

    /// The grid the head predicts and decodes on (the BEV grid times `center_head.upsample`).
    pub fn grid(&self) -> BevGrid {
        self.grid
    }

    /// `bev`: `[B, C, H, W]` (the final encoder layer, `bev_h x bev_w`) -> heatmap logits
    /// `[B, num_classes, uH, uW]` and codes `[B, 10, uH, uW]` (u = `center_head.upsample`).
    /// `train` selects BatchNorm's batch statistics.
    pub fn forward(&self, bev: &Tensor, train: bool) -> Result<CenterOutputs> {
        let b = bev.dim(0)?;
        check_dims(bev, "CenterHead bev", &[b, self.cfg.embed_dims, self.cfg.bev_h, self.cfg.bev_w])?;
        let u = self.cfg.center_head.upsample;
        let x = self.shared.forward(bev, train)?;
        let parts = self.branches.iter().map(|br| pixel_shuffle(&br.forward(&x, train)?, u)).collect::<Result<Vec<_>>>()?;
        Ok(CenterOutputs { heatmap: pixel_shuffle(&self.heatmap.forward(&x, train)?, u)?, boxes: Tensor::cat(&parts, 1)? })
    }

    /// Losses of given outputs: `center.hm` = `hm_weight * GaussianFocal(clip_sigmoid(heatmap),
    /// Gaussians) / max(objects, 1)` and `center.bbox` = `bbox_weight * sum |code - target| *
    /// code_weight / (objects + 1e-4)` over the objects' centre cells (velocity weights 0 where
    /// the target's velocity is unknown). Objects = the targets whose centre lies in the grid.
    /// With `size_prior` the size targets are relative to the target class's prior.
    pub fn losses_of(&self, out: &CenterOutputs, targets: &[BoxTargets]) -> Result<LossTerms> {
        let ncls = self.cfg.num_classes;
        let (h, w) = (self.grid.h, self.grid.w);
        let hw = h * w;
        let b = targets.len();
        check_dims(&out.heatmap, "CenterOutputs heatmap", &[b, ncls, h, w])?;
        check_dims(&out.boxes, "CenterOutputs boxes", &[b, CODE_SIZE, h, w])?;
        let cw = &self.cfg.loss.code_weights;
        let ch = &self.cfg.center_head;
        let mut heat = Vec::with_capacity(b * hw * ncls);
        let (mut rows, mut codes, mut wts) = (Vec::new(), Vec::new(), Vec::new());
        let mut peaks = 0;
        for (s, t) in targets.iter().enumerate() {
            t.check()?;
            if let Some(&l) = t.labels.iter().find(|&&l| l as usize >= ncls) {
                return Err(config_err("targets.labels", format!("label {l} >= num_classes {ncls}")));
            }
            let boxes = target_rows(t)?;
            let (hm, p) = draw_gaussians(&self.grid, &boxes, &t.labels, ncls, ch.min_radius, ch.min_overlap);
            heat.extend(hm);
            peaks += p;
            for (j, bx) in boxes.iter().enumerate() {
                if let Some((cell, mut code)) = encode_center(&self.grid, bx) {
                    shift_sizes(&mut code, ch.log_size_prior(t.labels[j] as usize), -1.0);
                    rows.push((s * hw + cell) as u32);
                    codes.extend(code);
                    wts.extend((0..CODE_SIZE).map(|k| if k < 8 || t.velocity_valid[j] { cw[k] as f32 } else { 0.0 }));
                }
            }
        }
        let dev = out.heatmap.device();
        let dt = out.heatmap.dtype();
        let logits = out.heatmap.permute((0, 2, 3, 1))?.reshape((b, hw, ncls))?;
        let target = Tensor::from_vec(heat, (b, hw, ncls), dev)?.to_dtype(dt)?;
        let focal = FocalConfig { loss_weight: ch.hm_weight, ..FocalConfig::gaussian_default() };
        let hm = gaussian_focal_loss(&clip_sigmoid(&logits, 1e-4)?, &target, None, &focal, Some(peaks.max(1) as f64))?;
        let n = rows.len();
        let bbox = if n == 0 {
            (out.boxes.sum_all()? * 0.0)?
        } else {
            let pred = out.boxes.permute((0, 2, 3, 1))?.reshape((b * hw, CODE_SIZE))?.index_select(&Tensor::from_vec(rows, n, dev)?, 0)?;
            let tgt = Tensor::from_vec(codes, (n, CODE_SIZE), dev)?.to_dtype(dt)?;
            let wt = Tensor::from_vec(wts, (n, CODE_SIZE), dev)?.to_dtype(dt)?;
            (l1_loss(&pred, &tgt, Some(&wt), Reduction::Mean, Some(n as f64 + 1e-4))? * ch.bbox_weight)?
        };
        let mut terms = LossTerms::default();
        terms.push("center.hm", hm);
        terms.push("center.bbox", bbox);
        Ok(terms)
    }

    /// Decodes given outputs: per class, the cells whose heatmap score is the maximum of their
    /// max-pool window (`nms_kernel`, or the class's `nms_kernel_per_class`; ties kept, as
    /// CenterNet's `hmax == heat`), best first over classes and cells, then (with
    /// `circle_nms_radius`) without boxes within their class's radius of a better kept box of
    /// the class, at most `decode.max_per_class` boxes of a class and `decode.max_num` in all,
    /// at least `decode.score_threshold`, centre inside `decode.post_center_range`. With
    /// `size_prior` the predicted sizes are relative to the decoded class's prior.
    pub fn decode_of(&self, out: &CenterOutputs) -> Result<Vec<Vec<Detection>>> {
        let ncls = self.cfg.num_classes;
        let (h, w) = (self.grid.h, self.grid.w);
        let hw = h * w;
        let b = out.heatmap.dim(0)?;
        check_dims(&out.heatmap, "decode heatmap", &[b, ncls, h, w])?;
        check_dims(&out.boxes, "decode boxes", &[b, CODE_SIZE, h, w])?;
        let heat: Vec<f32> = candle_nn::ops::sigmoid(&out.heatmap.detach())?.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
        let code: Vec<f32> = out.boxes.detach().flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
        let ch = &self.cfg.center_head;
        let dc = &self.cfg.decode;
        let pr = dc.post_center_range;
        let mut all = Vec::with_capacity(b);
        for s in 0..b {
            let hs = &heat[s * ncls * hw..(s + 1) * ncls * hw];
            let mut cand: Vec<(f32, usize, usize)> = Vec::new();
            for c in 0..ncls {
                let k = ch.nms_kernel_of(c) as i64 / 2;
                let m = &hs[c * hw..(c + 1) * hw];
                for r in 0..h as i64 {
                    for q in 0..w as i64 {
                        let v = m[(r * w as i64 + q) as usize];
                        if dc.score_threshold.is_some_and(|t| (v as f64) < t) {
                            continue;
                        }
                        let peak = (-k..=k).all(|dr| {
                            (-k..=k).all(|dq| {
                                let (rr, qq) = (r + dr, q + dq);
                                rr < 0 || qq < 0 || rr >= h as i64 || qq >= w as i64 || m[(rr * w as i64 + qq) as usize] <= v
                            })
                        });
                        if peak {
                            cand.push((v, c, (r * w as i64 + q) as usize));
                        }
                    }
                }
            }
            cand.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap_or(std::cmp::Ordering::Equal).then((a.1, a.2).cmp(&(b.1, b.2))));
            let mut dets = Vec::new();
            // kept centres per class, for the circle NMS
            let mut kept: Vec<Vec<(f32, f32)>> = vec![Vec::new(); ncls];
            let mut per_class = vec![0usize; ncls];
            let mut taken = 0;
            for &(score, c, cell) in &cand {
                if taken == dc.max_num {
                    break;
                }
                if dc.max_per_class.is_some_and(|m| per_class[c] >= m) {
                    continue;
                }
                let mut cs: [f32; CODE_SIZE] = std::array::from_fn(|i| code[(s * CODE_SIZE + i) * hw + cell]);
                shift_sizes(&mut cs, ch.log_size_prior(c), 1.0);
                let bx = decode_center(&self.grid, cell, &cs);
                if let Some(r) = ch.circle_nms_radius.as_ref().and_then(|r| r.get(c)).map(|r| *r as f32).filter(|r| *r > 0.0) {
                    if kept[c].iter().any(|&(x, y)| (bx[0] - x).powi(2) + (bx[1] - y).powi(2) <= r * r) {
                        continue;
                    }
                    kept[c].push((bx[0], bx[1]));
                }
                per_class[c] += 1;
                taken += 1;
                if (0..3).all(|i| (bx[i] as f64) >= pr[i] && (bx[i] as f64) <= pr[i + 3]) {
                    dets.push(Detection { bev_box: bx, label: c as u32, score });
                }
            }
            all.push(dets);
        }
        Ok(all)
    }
}

impl DetectionHead for CenterHead {
    fn losses(&self, view: &ViewOutput, targets: &[BoxTargets], train: bool) -> bevcon_core::Result<LossTerms> {
        let bev = final_bev_map(view, Some(targets.len()))?;
        let out = timed("center_head", || self.forward(bev, train))?;
        Ok(timed("loss", || self.losses_of(&out, targets))?)
    }

    fn decode(&self, view: &ViewOutput) -> bevcon_core::Result<Vec<Vec<Detection>>> {
        let bev = final_bev_map(view, None)?;
        Ok(self.decode_of(&self.forward(bev, false)?)?)
    }
}

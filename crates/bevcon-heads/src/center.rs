//! The dense CenterPoint head (BEVDet's, CenterPoint's; BEVFormer's `head: center`): on a BEV map
//! a shared 3x3 conv, then per **task group** one small conv branch per output predicts, for
//! every BEV cell, one centre heatmap per class of the group and a box code `[dx, dy, z, log w,
//! log l, log h, sin yaw, cos yaw, vx, vy]` relative to the cell. Trained as CenterPoint:
//! Gaussian focal loss against CenterNet Gaussians at the objects' centre cells, L1 on the codes
//! read at those cells, per task; decoded by max-pool NMS on the heatmaps, top-k, then
//! optionally rotated BEV NMS per task and circle NMS per class. With `upsample` = u > 1 the
//! outputs, targets and decoding live on a u times finer grid ([`CenterHeadConfig::output_grid`]):
//! each output conv predicts u^2 times its channels, rearranged by [`pixel_shuffle`].
//!
//! Names (mmdet3d's `CenterHead`): `shared_conv.{conv,bn}`, `task_heads.{t}.{reg,height,dim,rot,
//! vel,heatmap}.{i}.{conv,bn}` for the hidden convs and `task_heads.{t}.{..}.{num_convs -
//! 1}.{weight,bias}` for the output conv, t = the task group.

use bevcon_core::detector::{Detection, LossTerms};
use bevcon_core::rig::BevGrid;
use bevcon_core::targets::BoxTargets;
use bevcon_layers::conv::{Conv2d, Conv2dConfig, ConvBnRelu};
use bevcon_layers::losses::{clip_sigmoid, gaussian_focal_loss, l1_loss, FocalConfig, Reduction};
use bevcon_layers::ops::widen;
use candle_core::{DType, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::box_code::{decode_box, encode_box, target_rows, CODE_SIZE};
use crate::decode::{nms_bev, Admit, BevRect, Caps, DecodeConfig, RotatedNmsConfig};
use crate::error::{check_dims, config_err, Result};
use crate::gaussian::{draw_gaussians, HEATMAP_INIT_BIAS};
use crate::CLASS_NAMES;

/// The regression branches and their widths, in code order (sum = [`CODE_SIZE`]).
pub const BRANCHES: [(&str, usize); 5] = [("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2)];

/// Where `[log w, log l, log h]` sit in the code of [`encode_center`].
const SIZE_CODE: std::ops::Range<usize> = 3..6;

/// BEVDet's and CenterPoint's six nuScenes task groups.
pub const NUSCENES_TASK_GROUPS: [&[&str]; 6] =
    [&["car"], &["truck", "construction_vehicle"], &["bus", "trailer"], &["barrier"], &["motorcycle", "bicycle"], &["pedestrian", "traffic_cone"]];

/// The head's own config section (`center_head` of a family's YAML). Defaults are CenterPoint's
/// / BEVDet's nuScenes head, with one task group of all classes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CenterHeadConfig {
    /// Channels of the shared conv. Default 64 (`share_conv_channel`).
    #[serde(default = "d64")]
    pub share_conv_channels: usize,
    /// Channels of every branch's hidden convs. Default 64 (`head_conv`).
    #[serde(default = "d64")]
    pub head_conv: usize,
    /// Convs per branch, the last one the output conv (`num_heatmap_convs` and the common
    /// heads' 2). Default 2.
    #[serde(default = "d2")]
    pub num_convs: usize,
    /// Smallest Gaussian radius of the target heatmaps, in BEV cells. Default 2 (CenterPoint's
    /// `min_radius`, for 0.8 m cells; BEV cells of several metres want 1).
    #[serde(default = "d2")]
    pub min_radius: usize,
    /// CenterNet's `min_overlap` of the radius formula. Default 0.1 (`gaussian_overlap`).
    #[serde(default = "p01")]
    pub min_overlap: f64,
    /// Weight of the heatmap terms `center.hm*` (Gaussian focal loss over the number of
    /// objects of the task). Default 1.0.
    #[serde(default = "p1")]
    pub hm_weight: f64,
    /// Weight of the box terms `center.bbox*` (L1 at the objects' centre cells, weighted by the
    /// code weights on `[dx, dy, z, log w, log l, log h, sin, cos, vx, vy]`, over the number of
    /// objects of the task). Default 0.25.
    #[serde(default = "p025")]
    pub bbox_weight: f64,
    /// Decoding keeps a cell of a class heatmap only where it is the maximum of its
    /// `nms_kernel x nms_kernel` window (CenterNet's max-pool NMS; odd; 1 = keep every cell).
    /// Default 3.
    #[serde(default = "d3")]
    pub nms_kernel: usize,
    /// Optional max-pool window per class (one odd entry per class, label order: car, truck,
    /// bus, trailer, construction_vehicle, pedestrian, motorcycle, bicycle, traffic_cone,
    /// barrier), replacing `nms_kernel` class by class. Default none.
    #[serde(default)]
    pub nms_kernel_per_class: Option<Vec<usize>>,
    /// Optional circle NMS per class (one radius in metres per class, label order; 0 = none for
    /// that class), after the max-pool: best first, a box whose BEV centre lies within its
    /// class's radius of an already kept box of the same class is dropped (CenterPoint's
    /// `circle_nms`). Suppressed boxes do not count towards `decode.max_num`. Default none.
    #[serde(default)]
    pub circle_nms_radius: Option<Vec<f64>>,
    /// Optional rotated BEV NMS within each task group (BEVDet's `rotate` NMS with its
    /// class-wise scale factors), after the max-pool and before the caps; classes with a circle
    /// radius > 0 are left to the circle NMS. Default none.
    #[serde(default)]
    pub rotated_nms: Option<RotatedNmsConfig>,
    /// The head's output grid is `upsample` times finer than the BEV map along each axis: every
    /// output conv predicts `upsample^2` times its channels on the BEV map, rearranged into the
    /// finer grid (sub-pixel convolution). Targets, `min_radius`, the NMS windows and the decoded
    /// cells are on the finer grid. Not in CenterPoint. Default 1.
    #[serde(default = "d1")]
    pub upsample: usize,
    /// Optional size prior per class (one `[w, l, h]` in metres per class, label order): the
    /// size code becomes `log(w / w_c), ...` for the target's class c, and decoding multiplies
    /// the predicted sizes by the decoded class's prior. Not in CenterPoint. Default none.
    #[serde(default)]
    pub size_prior: Option<Vec<[f64; 3]>>,
    /// The task groups: lists of class names (see [`CLASS_NAMES`]), each class in exactly one
    /// group; each group has its own heatmap and regression branches and its own loss terms
    /// (`center.hm.t{t}`, `center.bbox.t{t}`). Default none = one group of every class (loss
    /// terms `center.hm`, `center.bbox`). BEVDet's six: [`NUSCENES_TASK_GROUPS`].
    #[serde(default)]
    pub task_groups: Option<Vec<Vec<String>>>,
    /// What each task group's heatmap loss is divided by: `per_task` (CenterPoint's and
    /// BEVDet's: the group's own number of objects, at least 1) or `all_tasks` (the number of
    /// objects of every group together, at least 1, as one group of all classes has). With few
    /// samples per step a rare group's objects are often 0 or 1, so under `per_task` its
    /// negatives (every cell of the map) weigh up to as much as every object of a common group
    /// together. Not written into a saved config at its default. Default `per_task`.
    #[serde(default, skip_serializing_if = "HmNormalizer::is_per_task")]
    pub hm_normalizer: HmNormalizer,
}

/// The divisor of a task group's heatmap loss (`center_head.hm_normalizer`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HmNormalizer {
    /// The group's own number of objects (at least 1): CenterPoint, BEVDet.
    #[default]
    PerTask,
    /// The number of objects of all groups together (at least 1).
    AllTasks,
}

impl HmNormalizer {
    fn is_per_task(&self) -> bool {
        *self == HmNormalizer::PerTask
    }
}

fn d1() -> usize {
    1
}
fn d2() -> usize {
    2
}
fn d3() -> usize {
    3
}
fn d64() -> usize {
    64
}
fn p01() -> f64 {
    0.1
}
fn p025() -> f64 {
    0.25
}
fn p1() -> f64 {
    1.0
}

impl Default for CenterHeadConfig {
    fn default() -> Self {
        Self {
            share_conv_channels: 64,
            head_conv: 64,
            num_convs: 2,
            min_radius: 2,
            min_overlap: 0.1,
            hm_weight: 1.0,
            bbox_weight: 0.25,
            nms_kernel: 3,
            nms_kernel_per_class: None,
            circle_nms_radius: None,
            rotated_nms: None,
            upsample: 1,
            size_prior: None,
            task_groups: None,
            hm_normalizer: HmNormalizer::PerTask,
        }
    }
}

impl CenterHeadConfig {
    /// The max-pool window of class `c` (`nms_kernel_per_class` or `nms_kernel`).
    pub fn nms_kernel_of(&self, c: usize) -> usize {
        self.nms_kernel_per_class.as_ref().and_then(|k| k.get(c).copied()).unwrap_or(self.nms_kernel)
    }

    /// The log size prior `[log w_c, log l_c, log h_c]` of class `c` (zeros without
    /// `size_prior`).
    pub fn log_size_prior(&self, c: usize) -> [f32; 3] {
        self.size_prior.as_ref().and_then(|p| p.get(c)).map_or([0.0; 3], |s| s.map(|v| v.ln() as f32))
    }

    /// The grid the head predicts and decodes on: `bev` with `upsample` times the rows and
    /// columns over the same extent.
    pub fn output_grid(&self, bev: BevGrid) -> BevGrid {
        BevGrid { h: bev.h * self.upsample, w: bev.w * self.upsample, ..bev }
    }

    /// The circle NMS radius of class `c`, when it has one (> 0).
    pub fn circle_radius_of(&self, c: usize) -> Option<f32> {
        self.circle_nms_radius.as_ref().and_then(|r| r.get(c)).map(|r| *r as f32).filter(|r| *r > 0.0)
    }

    /// The task groups as class indices (label order within a group as written), for
    /// `num_classes` classes: the configured groups, or one group `0..num_classes`.
    pub fn groups(&self, num_classes: usize) -> Result<Vec<Vec<usize>>> {
        let Some(groups) = &self.task_groups else { return Ok(vec![(0..num_classes).collect()]) };
        let key = "center_head.task_groups";
        if groups.is_empty() {
            return Err(config_err(key, "must name at least one group (or be null = one group of every class)"));
        }
        let mut seen = vec![None::<usize>; num_classes];
        let mut out = Vec::with_capacity(groups.len());
        for (t, g) in groups.iter().enumerate() {
            if g.is_empty() {
                return Err(config_err(key, format!("group {t} is empty")));
            }
            let mut ids = Vec::with_capacity(g.len());
            for name in g {
                let c = CLASS_NAMES.iter().position(|n| n == name).filter(|&c| c < num_classes).ok_or_else(|| {
                    config_err(key, format!("group {t}: `{name}` is not one of the {num_classes} classes {:?}", &CLASS_NAMES[..num_classes.min(CLASS_NAMES.len())]))
                })?;
                if let Some(other) = seen[c] {
                    return Err(config_err(key, format!("`{name}` is in group {other} and group {t}")));
                }
                seen[c] = Some(t);
                ids.push(c);
            }
            out.push(ids);
        }
        if let Some(c) = seen.iter().position(|s| s.is_none()) {
            return Err(config_err(key, format!("`{}` is in no group (every class needs one)", CLASS_NAMES[c])));
        }
        Ok(out)
    }

    /// Checks every key for `num_classes` classes (keys prefixed `center_head.`).
    // `%` rather than `is_multiple_of` (Rust 1.87): the workspace's rust-version is 1.85.
    #[allow(clippy::manual_is_multiple_of)]
    pub fn validate(&self, num_classes: usize) -> Result<()> {
        for (k, v) in [
            ("center_head.share_conv_channels", self.share_conv_channels),
            ("center_head.head_conv", self.head_conv),
            ("center_head.num_convs", self.num_convs),
            ("center_head.upsample", self.upsample),
        ] {
            if v == 0 {
                return Err(config_err(k, "must be positive"));
            }
        }
        if num_classes == 0 || num_classes > CLASS_NAMES.len() {
            return Err(config_err("num_classes", format!("{num_classes}: the head knows the {} detection classes", CLASS_NAMES.len())));
        }
        if self.nms_kernel % 2 == 0 {
            return Err(config_err("center_head.nms_kernel", format!("{} must be odd (1 = no NMS)", self.nms_kernel)));
        }
        if let Some(ks) = &self.nms_kernel_per_class {
            if ks.len() != num_classes {
                return Err(config_err("center_head.nms_kernel_per_class", format!("{} entries for num_classes {num_classes}", ks.len())));
            }
            if let Some((c, k)) = ks.iter().enumerate().find(|(_, k)| *k % 2 == 0) {
                return Err(config_err("center_head.nms_kernel_per_class", format!("class {c}: {k} must be odd (1 = no NMS)")));
            }
        }
        if let Some(rs) = &self.circle_nms_radius {
            if rs.len() != num_classes {
                return Err(config_err("center_head.circle_nms_radius", format!("{} entries for num_classes {num_classes}", rs.len())));
            }
            if let Some((c, r)) = rs.iter().enumerate().find(|(_, r)| !(r.is_finite() && **r >= 0.0)) {
                return Err(config_err("center_head.circle_nms_radius", format!("class {c}: {r} must be finite and >= 0 metres")));
            }
        }
        if let Some(ps) = &self.size_prior {
            if ps.len() != num_classes {
                return Err(config_err("center_head.size_prior", format!("{} entries for num_classes {num_classes}", ps.len())));
            }
            if let Some((c, p)) = ps.iter().enumerate().find(|(_, p)| !p.iter().all(|v| v.is_finite() && *v > 0.0)) {
                return Err(config_err("center_head.size_prior", format!("class {c}: {p:?} must be three finite positive sizes [w, l, h] in metres")));
            }
        }
        if !(self.min_overlap > 0.0 && self.min_overlap < 1.0) {
            return Err(config_err("center_head.min_overlap", format!("{} must lie in (0, 1)", self.min_overlap)));
        }
        for (k, v) in [("center_head.hm_weight", self.hm_weight), ("center_head.bbox_weight", self.bbox_weight)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(config_err(k, format!("{v} must be finite and >= 0")));
            }
        }
        if let Some(r) = &self.rotated_nms {
            r.validate("center_head.rotated_nms", num_classes)?;
        }
        self.groups(num_classes)?;
        Ok(())
    }
}

/// Everything the head is built from: its section and the facts of the family's model.
#[derive(Debug, Clone, PartialEq)]
pub struct CenterHeadSpec {
    /// The head's own section.
    pub cfg: CenterHeadConfig,
    /// Channels of the BEV map the head reads.
    pub in_channels: usize,
    /// The BEV map's grid (the output grid is this times `cfg.upsample`).
    pub grid: BevGrid,
    /// Classes (label order, at most [`CLASS_NAMES`]).
    pub num_classes: usize,
    /// Per-value weights of the box code (10).
    pub code_weights: Vec<f64>,
    /// Decoding.
    pub decode: DecodeConfig,
}

impl CenterHeadSpec {
    /// Checks the section and the facts.
    pub fn validate(&self) -> Result<()> {
        self.cfg.validate(self.num_classes)?;
        if self.in_channels == 0 || self.grid.h == 0 || self.grid.w == 0 {
            return Err(config_err("center_head", format!("a BEV map of {} channels on {} x {} cells", self.in_channels, self.grid.h, self.grid.w)));
        }
        if self.code_weights.len() != CODE_SIZE {
            return Err(config_err("code_weights", format!("{} values, want {CODE_SIZE}", self.code_weights.len())));
        }
        self.decode.validate("decode")
    }
}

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
    // the box code [cx, cy, log w, log l, cz, log h, sin, cos, vx, vy], centre made relative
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
    // `%` rather than `is_multiple_of`: rust-version 1.85
    #[allow(clippy::manual_is_multiple_of)]
    let divides = u != 0 && cuu % (u * u) == 0;
    if !divides {
        return Err(config_err("center_head.upsample", format!("{u} does not divide the {cuu} channels into u^2 groups")));
    }
    if u == 1 {
        return Ok(x.clone());
    }
    let c = cuu / (u * u);
    Ok(x.reshape((b, c, u, u, h, w))?.permute((0, 1, 4, 2, 5, 3))?.reshape((b, c, h * u, w * u))?)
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

/// One task group's branches.
#[derive(Debug, Clone)]
struct Task {
    /// The group's classes (label indices), in heatmap channel order.
    classes: Vec<usize>,
    branches: Vec<Branch>,
    heatmap: Branch,
}

/// One task group's dense outputs.
#[derive(Debug, Clone)]
pub struct TaskOutputs {
    /// `[B, n_t, H, W]` heatmap logits of the group's classes (`H, W` = the output grid's).
    pub heatmap: Tensor,
    /// `[B, 10, H, W]` per-cell codes of the output grid (see [`encode_center`]).
    pub boxes: Tensor,
}

/// The head's dense outputs, one entry per task group.
#[derive(Debug, Clone)]
pub struct CenterOutputs {
    /// Per task group, in group order.
    pub tasks: Vec<TaskOutputs>,
}

/// The dense CenterPoint head; see the module docs.
#[derive(Debug, Clone)]
pub struct CenterHead {
    spec: CenterHeadSpec,
    /// The output grid (`output_grid` of the BEV grid).
    grid: BevGrid,
    shared: ConvBnRelu,
    tasks: Vec<Task>,
}

impl CenterHead {
    /// Builds the head from `vb` = its node (`pts_bbox_head` in the references).
    pub fn new(spec: &CenterHeadSpec, vb: VarBuilder) -> Result<Self> {
        spec.validate()?;
        let ch = &spec.cfg;
        let s = ch.share_conv_channels;
        let uu = ch.upsample * ch.upsample;
        let mut tasks = Vec::new();
        for (t, classes) in ch.groups(spec.num_classes)?.into_iter().enumerate() {
            let tvb = vb.pp(format!("task_heads.{t}"));
            let branches = BRANCHES.iter().map(|(name, n)| Branch::new(s, ch.head_conv, n * uu, ch.num_convs, None, tvb.pp(*name))).collect::<Result<_>>()?;
            let heatmap = Branch::new(s, ch.head_conv, classes.len() * uu, ch.num_convs, Some(HEATMAP_INIT_BIAS), tvb.pp("heatmap"))?;
            tasks.push(Task { classes, branches, heatmap });
        }
        Ok(Self { spec: spec.clone(), grid: ch.output_grid(spec.grid), shared: ConvBnRelu::new(spec.in_channels, s, vb.pp("shared_conv"))?, tasks })
    }

    /// The spec it was built from.
    pub fn spec(&self) -> &CenterHeadSpec {
        &self.spec
    }

    /// The grid the head predicts and decodes on (the BEV grid times `upsample`).
    pub fn grid(&self) -> BevGrid {
        self.grid
    }

    /// The task groups (label indices per group).
    pub fn task_classes(&self) -> Vec<Vec<usize>> {
        self.tasks.iter().map(|t| t.classes.clone()).collect()
    }

    /// `bev`: `[B, in_channels, grid.h, grid.w]` -> per task heatmap logits `[B, n_t, uH, uW]`
    /// and codes `[B, 10, uH, uW]` (u = `upsample`). `train` selects BatchNorm's batch
    /// statistics.
    pub fn forward(&self, bev: &Tensor, train: bool) -> Result<CenterOutputs> {
        let b = bev.dim(0)?;
        check_dims(bev, "CenterHead bev", &[b, self.spec.in_channels, self.spec.grid.h, self.spec.grid.w])?;
        let u = self.spec.cfg.upsample;
        let x = self.shared.forward(bev, train)?;
        let mut tasks = Vec::with_capacity(self.tasks.len());
        for t in &self.tasks {
            let parts = t.branches.iter().map(|br| pixel_shuffle(&br.forward(&x, train)?, u)).collect::<Result<Vec<_>>>()?;
            tasks.push(TaskOutputs { heatmap: pixel_shuffle(&t.heatmap.forward(&x, train)?, u)?, boxes: Tensor::cat(&parts, 1)? });
        }
        Ok(CenterOutputs { tasks })
    }

    /// The name of a loss term of task `t`: `center.{what}` with one group, else
    /// `center.{what}.t{t}`.
    fn term(&self, what: &str, t: usize) -> String {
        if self.tasks.len() == 1 {
            format!("center.{what}")
        } else {
            format!("center.{what}.t{t}")
        }
    }

    /// Losses of given outputs, per task group t: `center.hm[.t{t}]` = `hm_weight *
    /// GaussianFocal(clip_sigmoid(heatmap), Gaussians) / max(objects_t, 1)` (objects of every group with `hm_normalizer: all_tasks`) and
    /// `center.bbox[.t{t}]` = `bbox_weight * sum |code - target| * code_weight / (objects_t +
    /// 1e-4)` over the group's objects' centre cells (velocity weights 0 where the target's
    /// velocity is unknown). Objects = the targets of the group's classes whose centre lies in
    /// the grid. With `size_prior` the size targets are relative to the target class's prior.
    pub fn losses_of(&self, out: &CenterOutputs, targets: &[BoxTargets]) -> Result<LossTerms> {
        let ncls = self.spec.num_classes;
        let (h, w) = (self.grid.h, self.grid.w);
        let hw = h * w;
        let b = targets.len();
        if out.tasks.len() != self.tasks.len() {
            return Err(config_err("center_head.task_groups", format!("outputs of {} tasks for a head of {}", out.tasks.len(), self.tasks.len())));
        }
        let cw = &self.spec.code_weights;
        let ch = &self.spec.cfg;
        let mut rows_of = Vec::with_capacity(b);
        for t in targets {
            t.check()?;
            if let Some(&l) = t.labels.iter().find(|&&l| l as usize >= ncls) {
                return Err(config_err("targets.labels", format!("label {l} >= num_classes {ncls}")));
            }
            rows_of.push(target_rows(t)?);
        }
        // targets of every group first: `all_tasks` divides by the objects of all groups
        struct TaskTargets {
            heat: Vec<f32>,
            peaks: usize,
            rows: Vec<u32>,
            codes: Vec<f32>,
            wts: Vec<f32>,
        }
        let mut per_task = Vec::with_capacity(self.tasks.len());
        for (task, to) in self.tasks.iter().zip(&out.tasks) {
            let nt = task.classes.len();
            check_dims(&to.heatmap, "CenterOutputs heatmap", &[b, nt, h, w])?;
            check_dims(&to.boxes, "CenterOutputs boxes", &[b, CODE_SIZE, h, w])?;
            // label -> channel of this task's heatmap
            let mut local = vec![None::<u32>; ncls];
            for (k, &c) in task.classes.iter().enumerate() {
                local[c] = Some(k as u32);
            }
            let mut tt = TaskTargets { heat: Vec::with_capacity(b * hw * nt), peaks: 0, rows: Vec::new(), codes: Vec::new(), wts: Vec::new() };
            for (s, t) in targets.iter().enumerate() {
                let mine: Vec<usize> = (0..t.len()).filter(|&j| local[t.labels[j] as usize].is_some()).collect();
                let boxes: Vec<[f32; 9]> = mine.iter().map(|&j| rows_of[s][j]).collect();
                let labels: Vec<u32> = mine.iter().filter_map(|&j| local[t.labels[j] as usize]).collect();
                let (hm, p) = draw_gaussians(&self.grid, &boxes, &labels, nt, ch.min_radius, ch.min_overlap);
                tt.heat.extend(hm);
                tt.peaks += p;
                for (bx, &j) in boxes.iter().zip(&mine) {
                    if let Some((cell, mut code)) = encode_center(&self.grid, bx) {
                        shift_sizes(&mut code, ch.log_size_prior(t.labels[j] as usize), -1.0);
                        tt.rows.push((s * hw + cell) as u32);
                        tt.codes.extend(code);
                        tt.wts.extend((0..CODE_SIZE).map(|k| if k < 8 || t.velocity_valid[j] { cw[k] as f32 } else { 0.0 }));
                    }
                }
            }
            per_task.push(tt);
        }
        let all_peaks: usize = per_task.iter().map(|t| t.peaks).sum();
        let mut terms = LossTerms::default();
        for (ti, ((task, to), tt)) in self.tasks.iter().zip(&out.tasks).zip(per_task).enumerate() {
            let nt = task.classes.len();
            // In f32 whatever the outputs' dtype (half-precision outputs cast here; the targets
            // are built in f32).
            let (heatmap, boxes) = (widen(&to.heatmap)?, widen(&to.boxes)?);
            let dev = heatmap.device();
            let dt = heatmap.dtype();
            let logits = heatmap.permute((0, 2, 3, 1))?.reshape((b, hw, nt))?;
            let target = Tensor::from_vec(tt.heat, (b, hw, nt), dev)?.to_dtype(dt)?;
            let focal = FocalConfig { loss_weight: ch.hm_weight, ..FocalConfig::gaussian_default() };
            let divisor = match ch.hm_normalizer {
                HmNormalizer::PerTask => tt.peaks,
                HmNormalizer::AllTasks => all_peaks,
            };
            let hm = gaussian_focal_loss(&clip_sigmoid(&logits, 1e-4)?, &target, None, &focal, Some(divisor.max(1) as f64))?;
            let n = tt.rows.len();
            let bbox = if n == 0 {
                (boxes.sum_all()? * 0.0)?
            } else {
                let pred = boxes.permute((0, 2, 3, 1))?.reshape((b * hw, CODE_SIZE))?.index_select(&Tensor::from_vec(tt.rows, n, dev)?, 0)?;
                let tgt = Tensor::from_vec(tt.codes, (n, CODE_SIZE), dev)?.to_dtype(dt)?;
                let wt = Tensor::from_vec(tt.wts, (n, CODE_SIZE), dev)?.to_dtype(dt)?;
                (l1_loss(&pred, &tgt, Some(&wt), Reduction::Mean, Some(n as f64 + 1e-4))? * ch.bbox_weight)?
            };
            terms.push(self.term("hm", ti), hm);
            terms.push(self.term("bbox", ti), bbox);
        }
        Ok(terms)
    }

    /// Decodes given outputs: per class, the cells whose heatmap score is the maximum of their
    /// max-pool window (`nms_kernel`, or the class's `nms_kernel_per_class`; ties kept, as
    /// CenterNet's `hmax == heat`), best first over classes and cells; with `rotated_nms`, per
    /// task the best `pre_max` candidates go through rotated BEV NMS (classes with a circle
    /// radius left out of it) and at most `post_max` stay; then (with `circle_nms_radius`)
    /// without boxes within their class's radius of a better kept box of the class, at most
    /// `decode.max_per_class` boxes of a class and `decode.max_num` in all, at least
    /// `decode.score_threshold`, centre inside `decode.post_center_range`. With `size_prior` the
    /// predicted sizes are relative to the decoded class's prior.
    pub fn decode_of(&self, out: &CenterOutputs) -> Result<Vec<Vec<Detection>>> {
        let ncls = self.spec.num_classes;
        let (h, w) = (self.grid.h, self.grid.w);
        let hw = h * w;
        if out.tasks.len() != self.tasks.len() || out.tasks.is_empty() {
            return Err(config_err("center_head.task_groups", format!("outputs of {} tasks for a head of {}", out.tasks.len(), self.tasks.len())));
        }
        let b = out.tasks[0].heatmap.dim(0)?;
        let mut heats = Vec::with_capacity(self.tasks.len());
        let mut codes = Vec::with_capacity(self.tasks.len());
        for (task, to) in self.tasks.iter().zip(&out.tasks) {
            check_dims(&to.heatmap, "decode heatmap", &[b, task.classes.len(), h, w])?;
            check_dims(&to.boxes, "decode boxes", &[b, CODE_SIZE, h, w])?;
            heats.push(candle_nn::ops::sigmoid(&to.heatmap.detach())?.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?);
            codes.push(to.boxes.detach().flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?);
        }
        let ch = &self.spec.cfg;
        let dc = &self.spec.decode;
        // the task of every class, and its channel there
        let mut where_of = vec![(0usize, 0usize); ncls];
        for (ti, task) in self.tasks.iter().enumerate() {
            for (k, &c) in task.classes.iter().enumerate() {
                where_of[c] = (ti, k);
            }
        }
        let decode_at = |s: usize, c: usize, cell: usize| -> [f32; 9] {
            let (ti, _) = where_of[c];
            let mut cs: [f32; CODE_SIZE] = std::array::from_fn(|i| codes[ti][(s * CODE_SIZE + i) * hw + cell]);
            shift_sizes(&mut cs, ch.log_size_prior(c), 1.0);
            decode_center(&self.grid, cell, &cs)
        };
        let mut all = Vec::with_capacity(b);
        for s in 0..b {
            let mut cand: Vec<(f32, usize, usize)> = Vec::new();
            for c in 0..ncls {
                let (ti, k_ch) = where_of[c];
                let nt = self.tasks[ti].classes.len();
                let hs = &heats[ti][s * nt * hw..(s + 1) * nt * hw];
                let k = ch.nms_kernel_of(c) as i64 / 2;
                let m = &hs[k_ch * hw..(k_ch + 1) * hw];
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
            if let Some(rn) = &ch.rotated_nms {
                cand = self.rotated_nms(&cand, rn, &|c, cell| decode_at(s, c, cell), &where_of);
            }
            let mut dets = Vec::new();
            // kept centres per class, for the circle NMS
            let mut kept: Vec<Vec<(f32, f32)>> = vec![Vec::new(); ncls];
            let mut caps = Caps::new(dc, ncls);
            for &(score, c, cell) in &cand {
                // the circle NMS runs before the budget counts the box (suppressed boxes take
                // no slot): check first, take after
                match caps.check(c) {
                    Admit::Stop => break,
                    Admit::Skip => continue,
                    Admit::Take => {}
                }
                let bx = decode_at(s, c, cell);
                if let Some(r) = ch.circle_radius_of(c) {
                    if kept[c].iter().any(|&(x, y)| (bx[0] - x).powi(2) + (bx[1] - y).powi(2) <= r * r) {
                        continue;
                    }
                    kept[c].push((bx[0], bx[1]));
                }
                caps.take(c);
                if dc.in_range(&bx) {
                    dets.push(Detection { bev_box: bx, label: c as u32, score });
                }
            }
            all.push(dets);
        }
        Ok(all)
    }

    /// Rotated BEV NMS per task on candidates sorted best first: per task the best `pre_max` of
    /// the classes without a circle radius, greedy NMS at `iou_threshold` on footprints scaled by
    /// their class's factor, at most `post_max` kept; candidates of circle classes pass through.
    /// Returns the kept candidates in their original order.
    fn rotated_nms(&self, cand: &[(f32, usize, usize)], rn: &RotatedNmsConfig, decode: &dyn Fn(usize, usize) -> [f32; 9], where_of: &[(usize, usize)]) -> Vec<(f32, usize, usize)> {
        let ch = &self.spec.cfg;
        let mut keep = vec![false; cand.len()];
        for ti in 0..self.tasks.len() {
            let idx: Vec<usize> = (0..cand.len()).filter(|&i| where_of[cand[i].1].0 == ti && ch.circle_radius_of(cand[i].1).is_none()).take(rn.pre_max).collect();
            let rects: Vec<BevRect> = idx.iter().map(|&i| BevRect::of_box(&decode(cand[i].1, cand[i].2), rn.scale_of(cand[i].1))).collect();
            for k in nms_bev(&rects, rn.iou_threshold, rn.post_max) {
                keep[idx[k]] = true;
            }
        }
        for (i, &(_, c, _)) in cand.iter().enumerate() {
            if ch.circle_radius_of(c).is_some() {
                keep[i] = true;
            }
        }
        cand.iter().zip(&keep).filter(|(_, &k)| k).map(|(c, _)| *c).collect()
    }
}

/// The final map `[B, C, H, W]` of a dense view output; with `batch`, checks that there is one
/// per sample.
pub fn final_dense_map(view: &bevcon_core::view::ViewOutput, batch: Option<usize>) -> bevcon_core::Result<&Tensor> {
    use bevcon_core::view::SceneRepr;
    let bev = match &view.repr {
        SceneRepr::Dense(d) => d.layers.last(),
        SceneRepr::Sparse(_) => None,
    }
    .ok_or_else(|| bevcon_core::CoreError::Contract("the CenterPoint head needs a dense BEV representation with at least one layer".into()))?;
    if let Some(n) = batch {
        if n != bev.dim(0)? {
            return Err(bevcon_core::CoreError::Contract(format!("{n} targets for a batch of {}", bev.dim(0)?)));
        }
    }
    Ok(bev)
}

impl bevcon_core::detector::DetectionHead for CenterHead {
    fn losses(&self, view: &bevcon_core::view::ViewOutput, targets: &[BoxTargets], train: bool) -> bevcon_core::Result<LossTerms> {
        let bev = final_dense_map(view, Some(targets.len()))?;
        Ok(self.losses_of(&self.forward(bev, train)?, targets)?)
    }

    fn decode(&self, view: &bevcon_core::view::ViewOutput) -> bevcon_core::Result<Vec<Vec<Detection>>> {
        let bev = final_dense_map(view, None)?;
        Ok(self.decode_of(&self.forward(bev, false)?)?)
    }
}

//! Decoding settings shared by the heads, and rotated BEV IoU / NMS (BEVDet's and CenterPoint's
//! `nms_bev`, on the host, on detached values).

use serde::{Deserialize, Serialize};

use crate::error::{config_err, Result};

/// Decoding of a head's outputs into boxes (the `decode` section of a family's config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecodeConfig {
    /// At most this many boxes per sample, best first. Default 300.
    #[serde(default = "d300")]
    pub max_num: usize,
    /// Keep boxes whose gravity centre lies in `[x_min, y_min, z_min, x_max, y_max, z_max]`.
    /// Default `[-61.2, -61.2, -10, 61.2, 61.2, 10]`.
    #[serde(default = "default_post_range")]
    pub post_center_range: [f64; 6],
    /// Optional score threshold. Default none.
    #[serde(default)]
    pub score_threshold: Option<f64>,
    /// Optional cap on the boxes of one class per sample: best first, a box of a class that has
    /// its `max_per_class` already is skipped and does not count towards `max_num`, so a class
    /// with many candidates (no NMS for small objects) cannot take every slot. Default none.
    #[serde(default)]
    pub max_per_class: Option<usize>,
}

fn d300() -> usize {
    300
}

fn default_post_range() -> [f64; 6] {
    [-61.2, -61.2, -10.0, 61.2, 61.2, 10.0]
}

impl Default for DecodeConfig {
    fn default() -> Self {
        Self { max_num: 300, post_center_range: default_post_range(), score_threshold: None, max_per_class: None }
    }
}

impl DecodeConfig {
    /// Checks the values; keys are prefixed with `prefix` (e.g. `decode`).
    pub fn validate(&self, prefix: &str) -> Result<()> {
        if self.max_num == 0 {
            return Err(config_err(&format!("{prefix}.max_num"), "must be positive"));
        }
        if self.max_per_class == Some(0) {
            return Err(config_err(&format!("{prefix}.max_per_class"), "must be positive"));
        }
        let r = self.post_center_range;
        if !(r.iter().all(|v| v.is_finite()) && r[3] >= r[0] && r[4] >= r[1] && r[5] >= r[2]) {
            return Err(config_err(&format!("{prefix}.post_center_range"), format!("{r:?} must be finite with max >= min on every axis")));
        }
        if let Some(t) = self.score_threshold {
            if !t.is_finite() {
                return Err(config_err(&format!("{prefix}.score_threshold"), format!("{t} must be finite")));
            }
        }
        Ok(())
    }
}

/// What [`Caps::admit`] says of the next candidate, best first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admit {
    /// `max_num` boxes are taken: stop.
    Stop,
    /// Its class has `max_per_class` boxes: skip it (it takes no slot).
    Skip,
    /// Take it (it is counted).
    Take,
}

/// The per-sample box budget of [`DecodeConfig`] (`max_num`, `max_per_class`), shared by every
/// head's decoding.
#[derive(Debug, Clone)]
pub struct Caps {
    max_num: usize,
    max_per_class: Option<usize>,
    per_class: Vec<usize>,
    taken: usize,
}

impl Caps {
    /// An empty budget for `num_classes` classes.
    pub fn new(cfg: &DecodeConfig, num_classes: usize) -> Self {
        Self { max_num: cfg.max_num, max_per_class: cfg.max_per_class, per_class: vec![0; num_classes], taken: 0 }
    }
    /// Whether the next candidate (of `class`) could take a slot, without counting it.
    pub fn check(&self, class: usize) -> Admit {
        if self.taken == self.max_num {
            return Admit::Stop;
        }
        if self.max_per_class.is_some_and(|m| self.per_class.get(class).is_some_and(|&n| n >= m)) {
            return Admit::Skip;
        }
        Admit::Take
    }
    /// Counts a box of `class`.
    pub fn take(&mut self, class: usize) {
        if let Some(n) = self.per_class.get_mut(class) {
            *n += 1;
        }
        self.taken += 1;
    }
    /// [`Caps::check`], counting the candidate when it is [`Admit::Take`].
    pub fn admit(&mut self, class: usize) -> Admit {
        let a = self.check(class);
        if a == Admit::Take {
            self.take(class);
        }
        a
    }
}

impl DecodeConfig {
    /// Whether a box `[cx, cy, cz, ...]`'s centre lies inside `post_center_range` (bounds
    /// included).
    pub fn in_range(&self, b: &[f32; 9]) -> bool {
        let pr = self.post_center_range;
        (0..3).all(|i| (b[i] as f64) >= pr[i] && (b[i] as f64) <= pr[i + 3])
    }
}

/// Rotated BEV NMS within each task group (BEVDet's `nms_type: rotate`): best first, a box
/// whose BEV footprint overlaps a kept box of the same task with IoU above `iou_threshold` is
/// dropped. Runs after the heatmap peaks are found and before the per-class cap, `max_num` and
/// the range filter; classes with a `circle_nms_radius` > 0 take the circle NMS instead.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RotatedNmsConfig {
    /// BEV IoU above which the lower-scored box is dropped. Default 0.2 (BEVDet).
    #[serde(default = "p02")]
    pub iou_threshold: f64,
    /// Candidates of a task considered, best first (`pre_max_size`). Default 1000.
    #[serde(default = "d1000")]
    pub pre_max: usize,
    /// Boxes of a task kept (`post_max_size`). Default 83 (BEVDet).
    #[serde(default = "d83")]
    pub post_max: usize,
    /// Per class (label order), the factor both BEV sides of a box are multiplied by for the
    /// IoU only (BEVDet's class-wise "scale NMS": small objects are enlarged so that their
    /// duplicates overlap). Default none (1 for every class).
    #[serde(default)]
    pub scale_per_class: Option<Vec<f64>>,
}

fn p02() -> f64 {
    0.2
}
fn d1000() -> usize {
    1000
}
fn d83() -> usize {
    83
}

impl Default for RotatedNmsConfig {
    fn default() -> Self {
        Self { iou_threshold: 0.2, pre_max: 1000, post_max: 83, scale_per_class: None }
    }
}

impl RotatedNmsConfig {
    /// Checks the values for `num_classes` classes; keys prefixed with `prefix`.
    pub fn validate(&self, prefix: &str, num_classes: usize) -> Result<()> {
        if !(0.0..=1.0).contains(&self.iou_threshold) {
            return Err(config_err(&format!("{prefix}.iou_threshold"), format!("{} must lie in [0, 1]", self.iou_threshold)));
        }
        if self.pre_max == 0 || self.post_max == 0 {
            return Err(config_err(&format!("{prefix}.pre_max / post_max"), "must be positive"));
        }
        if let Some(s) = &self.scale_per_class {
            if s.len() != num_classes {
                return Err(config_err(&format!("{prefix}.scale_per_class"), format!("{} entries for {num_classes} classes", s.len())));
            }
            if let Some((c, v)) = s.iter().enumerate().find(|(_, v)| !(v.is_finite() && **v > 0.0)) {
                return Err(config_err(&format!("{prefix}.scale_per_class"), format!("class {c}: {v} must be finite and > 0")));
            }
        }
        Ok(())
    }

    /// The IoU scale of class `c`.
    pub fn scale_of(&self, c: usize) -> f64 {
        self.scale_per_class.as_ref().and_then(|s| s.get(c).copied()).unwrap_or(1.0)
    }
}

/// A box's BEV footprint: centre, length along the heading, width across, yaw (counter-clockwise
/// from +x), metres and radians.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BevRect {
    /// Centre x.
    pub cx: f64,
    /// Centre y.
    pub cy: f64,
    /// Length along the heading (`l` of `[w, l, h]`).
    pub length: f64,
    /// Width across the heading (`w`).
    pub width: f64,
    /// Yaw.
    pub yaw: f64,
}

impl BevRect {
    /// From a box `[cx, cy, cz, w, l, h, yaw, ...]`, both sides multiplied by `scale`.
    pub fn of_box(b: &[f32; 9], scale: f64) -> Self {
        Self { cx: b[0] as f64, cy: b[1] as f64, length: b[4] as f64 * scale, width: b[3] as f64 * scale, yaw: b[6] as f64 }
    }

    /// The four corners, counter-clockwise.
    pub fn corners(&self) -> [(f64, f64); 4] {
        let (s, c) = self.yaw.sin_cos();
        let (hl, hw) = (self.length / 2.0, self.width / 2.0);
        [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)].map(|(x, y)| (self.cx + c * x - s * y, self.cy + s * x + c * y))
    }

    /// Area, m^2.
    pub fn area(&self) -> f64 {
        self.length.max(0.0) * self.width.max(0.0)
    }
}

/// Area of a simple polygon (shoelace; positive when counter-clockwise).
fn polygon_area(p: &[(f64, f64)]) -> f64 {
    let n = p.len();
    (0..n).map(|i| p[i].0 * p[(i + 1) % n].1 - p[(i + 1) % n].0 * p[i].1).sum::<f64>() / 2.0
}

/// The intersection of convex polygon `subject` with convex counter-clockwise polygon `clip`
/// (Sutherland-Hodgman).
fn clip_convex(subject: &[(f64, f64)], clip: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut out: Vec<(f64, f64)> = subject.to_vec();
    let n = clip.len();
    for i in 0..n {
        if out.is_empty() {
            break;
        }
        let (a, b) = (clip[i], clip[(i + 1) % n]);
        // inside = left of (or on) the edge a -> b
        let side = |p: (f64, f64)| (b.0 - a.0) * (p.1 - a.1) - (b.1 - a.1) * (p.0 - a.0);
        let input = std::mem::take(&mut out);
        let m = input.len();
        for k in 0..m {
            let (p, q) = (input[k], input[(k + 1) % m]);
            let (sp, sq) = (side(p), side(q));
            if sp >= 0.0 {
                out.push(p);
            }
            if (sp >= 0.0) != (sq >= 0.0) {
                let t = sp / (sp - sq);
                out.push((p.0 + t * (q.0 - p.0), p.1 + t * (q.1 - p.1)));
            }
        }
    }
    out
}

/// The IoU of two rotated BEV rectangles (0 when either has no area).
pub fn bev_iou(a: &BevRect, b: &BevRect) -> f64 {
    let (aa, ab) = (a.area(), b.area());
    if aa <= 0.0 || ab <= 0.0 {
        return 0.0;
    }
    // quick reject: centres farther apart than the half-diagonals
    let ra = (a.length.hypot(a.width)) / 2.0;
    let rb = (b.length.hypot(b.width)) / 2.0;
    if (a.cx - b.cx).hypot(a.cy - b.cy) > ra + rb {
        return 0.0;
    }
    let inter = clip_convex(&a.corners(), &b.corners());
    let i = if inter.len() < 3 { 0.0 } else { polygon_area(&inter).abs() };
    (i / (aa + ab - i)).clamp(0.0, 1.0)
}

/// Greedy NMS over `rects` sorted best first: the indices kept (ascending), at most `max_keep`;
/// a rectangle is dropped when its IoU with a kept one exceeds `iou_threshold`.
pub fn nms_bev(rects: &[BevRect], iou_threshold: f64, max_keep: usize) -> Vec<usize> {
    let mut kept: Vec<usize> = Vec::new();
    for (i, r) in rects.iter().enumerate() {
        if kept.len() == max_keep {
            break;
        }
        if kept.iter().all(|&k| bev_iou(&rects[k], r) <= iou_threshold) {
            kept.push(i);
        }
    }
    kept
}

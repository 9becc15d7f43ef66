//! CenterNet / CenterPoint heatmap targets: the Gaussian radius of a box and the drawing of
//! max-merged Gaussians at the boxes' centre cells.

use bevcon_core::rig::BevGrid;

/// CenterPoint's initial heatmap bias (`init_bias = -2.19`, prior ~0.1).
pub const HEATMAP_INIT_BIAS: f64 = -2.19;

/// CenterNet's Gaussian radius of a `height x width` box (any unit) such that a box whose
/// corner is displaced by the radius keeps IoU >= `min_overlap` with it: the smallest root of
/// the three corner cases.
pub fn gaussian_radius(height: f64, width: f64, min_overlap: f64) -> f64 {
    let root = |a: f64, b: f64, c: f64| (b + (b * b - 4.0 * a * c).max(0.0).sqrt()) / 2.0;
    let (h, w, m) = (height, width, min_overlap);
    let r1 = root(1.0, h + w, w * h * (1.0 - m) / (1.0 + m));
    let r2 = root(4.0, 2.0 * (h + w), (1.0 - m) * w * h);
    let r3 = root(4.0 * m, -2.0 * m * (h + w), (m - 1.0) * w * h);
    r1.min(r2).min(r3)
}

/// The target heatmaps of one sample, `[H * W, num_classes]` row-major (cell `row * W + col`,
/// row = y, col = x, as the BEV map), and the number of peaks. Each box in the grid puts a
/// Gaussian `exp(-(dc^2 + dr^2) / (2 sigma^2))`, `sigma = (2 r + 1) / 6`, around the cell that
/// holds its centre, `r = max(min_radius, floor(gaussian_radius(l / dx, w / dy)))` cells; where
/// Gaussians of a class overlap the larger value wins. Boxes with a centre outside the grid,
/// non-finite values or a label `>= num_classes` are skipped.
pub fn draw_gaussians(grid: &BevGrid, boxes: &[[f32; 9]], labels: &[u32], num_classes: usize, min_radius: usize, min_overlap: f64) -> (Vec<f32>, usize) {
    let (h, w) = (grid.h, grid.w);
    let mut hm = vec![0f32; h * w * num_classes];
    let mut peaks = 0;
    for (b, &lab) in boxes.iter().zip(labels) {
        let k = lab as usize;
        if k >= num_classes || b.iter().any(|v| !v.is_finite()) {
            continue;
        }
        let (fc, fr) = grid.to_cell(b[0] as f64, b[1] as f64);
        if !(fc >= 0.0 && fr >= 0.0 && fc < w as f64 && fr < h as f64) {
            continue;
        }
        let (c0, r0) = (fc.floor() as i64, fr.floor() as i64);
        let rad = gaussian_radius(b[4] as f64 / grid.dx(), b[3] as f64 / grid.dy(), min_overlap).floor().max(min_radius as f64) as i64;
        splat_gaussian(&mut hm[k..], num_classes, (h, w), (r0, c0), rad);
        peaks += 1;
    }
    (hm, peaks)
}

/// Draws CenterNet's Gaussian `exp(-(dc^2 + dr^2) / (2 sigma^2))`, `sigma = (2 rad + 1) / 6`, over
/// the cells within `rad` of `(row, col)` of an `h x w` map whose cell `(r, c)` is
/// `plane[(r * w + c) * step]` (`step` 1 for a plane of its own, `num_classes` for one class of
/// interleaved maps); where it overlaps a value already there the larger one wins. Cells outside
/// the map are skipped.
pub fn splat_gaussian(plane: &mut [f32], step: usize, (h, w): (usize, usize), (r0, c0): (i64, i64), rad: i64) {
    let sigma = (2 * rad + 1) as f64 / 6.0;
    for dr in -rad..=rad {
        for dc in -rad..=rad {
            let (r, c) = (r0 + dr, c0 + dc);
            if r < 0 || c < 0 || r >= h as i64 || c >= w as i64 {
                continue;
            }
            let g = (-((dc * dc + dr * dr) as f64) / (2.0 * sigma * sigma)).exp() as f32;
            let cell = &mut plane[(r as usize * w + c as usize) * step];
            *cell = cell.max(g);
        }
    }
}


//! Bit-exact ports of the numpy operations and devkit helpers the evaluation's numbers depend
//! on: `numpy.interp`, numpy's pairwise summation (`np.sum` / `np.mean`), `np.nanmean`, the
//! devkit's `cummean`, `center_distance` (numpy's `norm` = `sqrt(dot)` with a fused
//! multiply-add, as OpenBLAS computes it), `scale_iou`, `quaternion_yaw` (pyquaternion's
//! normalisation) and `angle_diff` (Python's floor modulo).

/// `numpy.interp(x, xp, fp, left, right)`.
///
/// Requires `xp` non-decreasing and `xp.len() == fp.len() >= 1` (callers guarantee it; with an
/// empty `xp` every output is NaN). Semantics: for `x` below `xp[0]` → `left` (default
/// `fp[0]`), above `xp[-1]` → `right` (default `fp[-1]`); otherwise `j` = the last index with
/// `xp[j] <= x`; `x == xp[j]` (or `j` the last index) gives `fp[j]`, else linear
/// interpolation `slope * (x - xp[j]) + fp[j]` with numpy's NaN fallbacks. A NaN `x` gives NaN.
pub fn interp(x: &[f64], xp: &[f64], fp: &[f64], left: Option<f64>, right: Option<f64>) -> Vec<f64> {
    let n = xp.len().min(fp.len());
    if n == 0 {
        return vec![f64::NAN; x.len()];
    }
    let lval = left.unwrap_or(fp[0]);
    let rval = right.unwrap_or(fp[n - 1]);
    if n == 1 {
        let (xv0, fv0) = (xp[0], fp[0]);
        return x
            .iter()
            .map(|&v| if v < xv0 { lval } else if v > xv0 { rval } else { fv0 })
            .collect();
    }
    x.iter()
        .map(|&v| {
            if v.is_nan() {
                return v;
            }
            if v > xp[n - 1] {
                return rval;
            }
            if v < xp[0] {
                return lval;
            }
            let j = xp[..n].partition_point(|&a| a <= v) - 1;
            if j == n - 1 || xp[j] == v {
                return fp[j];
            }
            let slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]);
            let mut r = slope * (v - xp[j]) + fp[j];
            if r.is_nan() {
                r = slope * (v - xp[j + 1]) + fp[j + 1];
                if r.is_nan() && fp[j] == fp[j + 1] {
                    r = fp[j];
                }
            }
            r
        })
        .collect()
}

/// numpy's pairwise summation of a float64 array (`np.add.reduce`, hence `np.sum` and
/// `np.mean`): plain loop below 8 elements, 8 accumulators up to 128, halves above.
pub fn pairwise_sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        let mut res = 0.0;
        for &v in a {
            res += v;
        }
        res
    } else if n <= 128 {
        let mut r = [0.0f64; 8];
        r.copy_from_slice(&a[..8]);
        let mut i = 8;
        while i < n - (n % 8) {
            for j in 0..8 {
                r[j] += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        while i < n {
            res += a[i];
            i += 1;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        pairwise_sum(&a[..n2]) + pairwise_sum(&a[n2..])
    }
}

/// `np.sum` of a float64 array: the reduction starts from 0 and adds the pairwise sum.
pub fn sum(a: &[f64]) -> f64 {
    0.0 + pairwise_sum(a)
}

/// `np.mean` (NaN for an empty array, as numpy returns with a warning).
pub fn mean(a: &[f64]) -> f64 {
    sum(a) / a.len() as f64
}

/// `np.nanmean`: NaNs replaced by 0, summed, divided by the count of non-NaN values (NaN when
/// all are NaN).
pub fn nanmean(a: &[f64]) -> f64 {
    let cleaned: Vec<f64> = a.iter().map(|&v| if v.is_nan() { 0.0 } else { v }).collect();
    let count = a.iter().filter(|v| !v.is_nan()).count();
    sum(&cleaned) / count as f64
}

/// The devkit's `cummean`: all NaN → all ones; otherwise the running sum of the non-NaN values
/// divided by their running count, 0 while the count is 0.
pub fn cummean(x: &[f64]) -> Vec<f64> {
    if x.iter().all(|v| v.is_nan()) {
        return vec![1.0; x.len()];
    }
    let mut s = 0.0;
    let mut c = 0usize;
    x.iter()
        .map(|&v| {
            if !v.is_nan() {
                s += v;
                c += 1;
            }
            if c == 0 {
                0.0
            } else {
                s / c as f64
            }
        })
        .collect()
}

/// `np.linalg.norm([a, b])` as numpy computes it: `sqrt(dot)` where OpenBLAS' `ddot` fuses
/// the second product: `sqrt(fma(b, b, a * a))`.
pub fn norm2(a: f64, b: f64) -> f64 {
    b.mul_add(b, a * a).sqrt()
}

/// The devkit's `center_distance(gt, pred)`: xy distance of the centres.
pub fn center_distance(gt: &[f64; 3], pred: &[f64; 3]) -> f64 {
    norm2(pred[0] - gt[0], pred[1] - gt[1])
}

/// The devkit's `velocity_l2(gt, pred)` (NaN if either velocity has a NaN).
pub fn velocity_l2(gt: &[f64; 2], pred: &[f64; 2]) -> f64 {
    norm2(pred[0] - gt[0], pred[1] - gt[1])
}

/// The devkit's `scale_iou`: 3D IoU of the two sizes with centres and orientations aligned.
pub fn scale_iou(gt_size: &[f64; 3], pred_size: &[f64; 3]) -> f64 {
    let prod = |s: [f64; 3]| (s[0] * s[1]) * s[2];
    let min = [
        gt_size[0].min(pred_size[0]),
        gt_size[1].min(pred_size[1]),
        gt_size[2].min(pred_size[2]),
    ];
    let intersection = prod(min);
    let union = prod(*gt_size) + prod(*pred_size) - intersection;
    intersection / union
}

/// The devkit's `quaternion_yaw(Quaternion(q))` for `q = [w, x, y, z]`: pyquaternion
/// normalises `q` when its squared norm differs from 1 by 1e-14 or more (and is non-zero),
/// then the yaw is `atan2(R[1][0], R[0][0])` of its rotation matrix.
pub fn quaternion_yaw(q: &[f64; 4]) -> f64 {
    let [mut w, mut x, mut y, mut z] = *q;
    let ss = z.mul_add(z, y.mul_add(y, x.mul_add(x, w * w)));
    if (1.0 - ss).abs() >= 1e-14 {
        let n = ss.sqrt();
        if n > 0.0 {
            w /= n;
            x /= n;
            y /= n;
            z /= n;
        }
    }
    let r00 = ((x * x + w * w) - z * z) - y * y;
    let r10 = ((y * x + z * w) + w * z) + x * y;
    r10.atan2(r00)
}

/// Python's float `%` (floor modulo: the result takes the sign of `p`).
pub fn py_mod(a: f64, p: f64) -> f64 {
    let m = a % p;
    if m != 0.0 {
        if (p < 0.0) != (m < 0.0) {
            m + p
        } else {
            m
        }
    } else {
        0.0f64.copysign(p)
    }
}

/// The devkit's `angle_diff(x, y, period)`: the signed smallest angle from `y` to `x`.
pub fn angle_diff(x: f64, y: f64, period: f64) -> f64 {
    let mut diff = py_mod(x - y + period / 2.0, period) - period / 2.0;
    if diff > std::f64::consts::PI {
        diff -= 2.0 * std::f64::consts::PI;
    }
    diff
}

/// The devkit's `yaw_diff(gt, pred, period)`: `|angle_diff(yaw_gt, yaw_pred, period)|`.
pub fn yaw_diff(gt_rotation: &[f64; 4], pred_rotation: &[f64; 4], period: f64) -> f64 {
    angle_diff(quaternion_yaw(gt_rotation), quaternion_yaw(pred_rotation), period).abs()
}

/// Python's `round()` (half to even) of `100 * min_recall`, plus one: the first curve index
/// the devkit's AP and TP metrics use.
pub fn first_index(min_recall: f64) -> usize {
    let r = (100.0 * min_recall).round_ties_even();
    if r.is_nan() || r < 0.0 {
        1
    } else {
        r as usize + 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // Expected values below were printed by numpy 1.26 / the devkit 1.2.0.
    #[test]
    fn interp_matches_numpy_on_duplicates_and_bounds() {
        let xp = [0.0, 0.5, 0.5, 1.0];
        let fp = [1.0, 2.0, 3.0, 4.0];
        let x = [-1.0, 0.0, 0.25, 0.5, 0.75, 1.0, 2.0];
        // np.interp(x, xp, fp) -> [1, 1, 1.5, 3, 3.5, 4, 4]
        assert_eq!(interp(&x, &xp, &fp, None, None), vec![1.0, 1.0, 1.5, 3.0, 3.5, 4.0, 4.0]);
        // right=0 only changes x > xp[-1].
        assert_eq!(interp(&[1.0, 1.5], &xp, &fp, None, Some(0.0)), vec![4.0, 0.0]);
        // One-point xp.
        assert_eq!(interp(&[0.0, 1.0, 2.0], &[1.0], &[7.0], None, Some(0.0)), vec![7.0, 7.0, 0.0]);
        // Duplicates at the start: x == xp[0] takes the last duplicate's value.
        assert_eq!(interp(&[0.0], &[0.0, 0.0, 1.0], &[5.0, 6.0, 7.0], None, None), vec![6.0]);
    }

    #[test]
    fn cummean_follows_devkit_nan_rules() {
        assert_eq!(cummean(&[f64::NAN, f64::NAN]), vec![1.0, 1.0]);
        assert_eq!(cummean(&[f64::NAN, 2.0, f64::NAN, 4.0]), vec![0.0, 2.0, 2.0, 3.0]);
        assert_eq!(cummean(&[]), Vec::<f64>::new());
    }

    #[test]
    fn nanmean_ignores_nan_and_pairwise_sum_matches_numpy() {
        assert_eq!(nanmean(&[1.0, f64::NAN, 3.0]), 2.0);
        assert!(nanmean(&[f64::NAN]).is_nan());
        // np.mean(np.arange(200) * 0.1) == 9.95 in numpy 1.26 (a plain loop gives 9.950000000000001)
        let a: Vec<f64> = (0..200).map(|i| i as f64 * 0.1).collect();
        assert_eq!(mean(&a), 9.95);
        assert_ne!(a.iter().sum::<f64>() / 200.0, 9.95);
        assert!(mean(&[]).is_nan());
    }

    #[test]
    fn angle_diff_uses_floor_modulo_and_barrier_period() {
        use std::f64::consts::PI;
        assert!((angle_diff(0.1, -0.1, 2.0 * PI) - 0.2).abs() < 1e-15);
        assert!((angle_diff(3.0, -3.0, 2.0 * PI) - (6.0 - 2.0 * PI)).abs() < 1e-12);
        // Barrier: a flip by pi is no error.
        assert!(angle_diff(PI / 2.0, -PI / 2.0, PI).abs() < 1e-12);
        assert_eq!(py_mod(-1.0, 3.0), 2.0);
        assert_eq!(py_mod(1.0, -3.0), -2.0);
        assert_eq!(py_mod(-3.0, 3.0), 0.0);
    }

    #[test]
    fn quaternion_yaw_handles_zero_and_unnormalised_quaternions() {
        assert_eq!(quaternion_yaw(&[0.0, 0.0, 0.0, 0.0]), 0.0);
        let h = (0.5f64).sqrt();
        assert!((quaternion_yaw(&[h, 0.0, 0.0, h]) - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
        assert!((quaternion_yaw(&[2.0 * h, 0.0, 0.0, 2.0 * h]) - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
    }

    #[test]
    fn scale_iou_of_aligned_sizes() {
        assert_eq!(scale_iou(&[1.0, 1.0, 1.0], &[1.0, 1.0, 1.0]), 1.0);
        // [2,4,2] vs [2,2,2]: 8 / (16 + 8 - 8)
        assert_eq!(scale_iou(&[2.0, 4.0, 2.0], &[2.0, 2.0, 2.0]), 0.5);
    }

    #[test]
    fn first_index_rounds_like_python() {
        assert_eq!(first_index(0.1), 11);
        assert_eq!(first_index(0.0), 1);
        assert_eq!(first_index(1.0), 101);
        assert_eq!(first_index(0.125), 13); // round(12.5) == 12 in Python
    }
}

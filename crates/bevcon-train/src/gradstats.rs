//! Gradient interference between loss branches: which parameters each branch moves, how hard,
//! and whether the branches pull the shared parameters the same way.
//!
//! For every sample each branch's loss (e.g. the detection terms, the instance-contrast terms,
//! the perspective-contrast terms) is back-propagated on its own; the gradients are grouped by
//! parameter name (e.g. backbone, neck, each encoder layer, head). Per group and branch
//! [`GradComparison`] reports the L2 norm of the gradient (the mean over samples of each
//! sample's norm, and the norm of the mean gradient) and per pair of branches the cosine of
//! their gradients (the mean over samples of the per-sample cosine, and the cosine of the mean
//! gradients, the direction plain SGD follows over the samples). A negative cosine on a group
//! means the branches pull its parameters against each other (gradient conflict, as PCGrad's
//! diagnosis); a zero norm means the branch does not reach the group. All sums are in f64, in the
//! order the variables are given.

// Branch x branch x group tables are indexed together; index loops read clearer than zips.
#![allow(clippy::needless_range_loop)]

use crate::error::{Result, TrainError};
use candle_core::{DType, Tensor, Var};
use serde::Serialize;

/// Back-propagates each branch loss on its own and returns, per branch, the gradient of every
/// variable (`None`: the branch does not reach that variable). `branches`: `(name, scalar loss)`.
pub fn branch_gradients(branches: &[(String, Tensor)], vars: &[(String, Var)]) -> Result<Vec<Vec<Option<Tensor>>>> {
    let mut out = Vec::with_capacity(branches.len());
    for (name, loss) in branches {
        if loss.elem_count() != 1 {
            return Err(TrainError::GradProbe(format!("branch `{name}`: the loss is not a scalar (shape {:?})", loss.dims())));
        }
        let grads = loss.backward()?;
        out.push(vars.iter().map(|(_, v)| grads.get(v.as_tensor()).cloned()).collect());
    }
    Ok(out)
}

/// Accumulates per-sample branch gradients and compares them per parameter group.
#[derive(Debug)]
pub struct GradComparison {
    branches: Vec<String>,
    groups: Vec<String>,
    /// Group index of every variable (`None`: not compared).
    group_of: Vec<Option<usize>>,
    /// Sum over samples of each branch's gradient of each variable (`[branch][var]`).
    sums: Vec<Vec<Option<Tensor>>>,
    /// Elements of every variable (counted once it received a gradient).
    reached: Vec<Option<usize>>,
    /// Sum over samples of the per-sample norm (`[group][branch]`).
    sample_norm: Vec<Vec<f64>>,
    /// Sum over samples of the per-sample cosine and how many samples defined it
    /// (`[group][pair]`; both norms > 0).
    sample_cos: Vec<Vec<(f64, usize)>>,
    samples: usize,
}

/// One parameter group's row of a [`GradReport`].
#[derive(Debug, Clone, Serialize)]
pub struct GroupRow {
    /// Group name (`all`: every compared variable).
    pub group: String,
    /// Elements of the variables of the group that received a gradient from any branch.
    pub params: usize,
    /// Per branch: the mean over samples of the per-sample gradient norm.
    pub norm: Vec<f64>,
    /// Per branch: the norm of the mean gradient over samples.
    pub mean_grad_norm: Vec<f64>,
    /// Per pair (in [`GradReport::pairs`] order): the mean per-sample cosine (`None` when no
    /// sample had both gradients non-zero).
    pub cos: Vec<Option<f64>>,
    /// Per pair: the cosine of the two mean gradients (`None` when either is zero).
    pub mean_grad_cos: Vec<Option<f64>>,
}

/// What [`GradComparison::report`] returns.
#[derive(Debug, Clone, Serialize)]
pub struct GradReport {
    /// Branch names.
    pub branches: Vec<String>,
    /// Branch pairs `(i, j)`, `i < j`, in row order.
    pub pairs: Vec<(usize, usize)>,
    /// Samples accumulated.
    pub samples: usize,
    /// One row per group (in the order given), then `all`.
    pub rows: Vec<GroupRow>,
}

fn pairs_of(n: usize) -> Vec<(usize, usize)> {
    (0..n).flat_map(|i| (i + 1..n).map(move |j| (i, j))).collect()
}

fn dot(a: &Tensor, b: &Tensor) -> Result<f64> {
    Ok((a.to_dtype(DType::F64)? * b.to_dtype(DType::F64)?)?.sum_all()?.to_scalar::<f64>()?)
}

fn cosine(ab: f64, aa: f64, bb: f64) -> Option<f64> {
    (aa > 0.0 && bb > 0.0).then(|| (ab / (aa.sqrt() * bb.sqrt())).clamp(-1.0, 1.0))
}

impl GradComparison {
    /// `branches`: branch names; `vars`: the variables' names (in the order of
    /// [`branch_gradients`]' `vars`); `group_of(name)`: the group of a variable (`None`: not
    /// compared). Groups appear in the order first returned.
    pub fn new(branches: Vec<String>, var_names: &[String], group_of: impl Fn(&str) -> Option<String>) -> Result<Self> {
        if branches.is_empty() {
            return Err(TrainError::GradProbe("no branch to compare".into()));
        }
        let mut groups: Vec<String> = Vec::new();
        let group_idx: Vec<Option<usize>> = var_names
            .iter()
            .map(|n| {
                group_of(n).map(|g| match groups.iter().position(|x| *x == g) {
                    Some(i) => i,
                    None => {
                        groups.push(g);
                        groups.len() - 1
                    }
                })
            })
            .collect();
        if groups.is_empty() {
            return Err(TrainError::GradProbe("no variable belongs to any group".into()));
        }
        let (nb, ng, nv) = (branches.len(), groups.len(), var_names.len());
        let np = pairs_of(nb).len();
        Ok(Self {
            branches,
            groups,
            group_of: group_idx,
            sums: vec![vec![None; nv]; nb],
            reached: vec![None; nv],
            sample_norm: vec![vec![0.0; nb]; ng + 1],
            sample_cos: vec![vec![(0.0, 0); np]; ng + 1],
            samples: 0,
        })
    }

    /// The branch names, in report order.
    pub fn branches(&self) -> &[String] {
        &self.branches
    }

    /// The group names (without `all`).
    pub fn groups(&self) -> &[String] {
        &self.groups
    }

    /// Adds one sample's gradients (`[branch][var]`, as [`branch_gradients`] returns them).
    pub fn add_sample(&mut self, grads: &[Vec<Option<Tensor>>]) -> Result<()> {
        let (nb, nv, ng) = (self.branches.len(), self.group_of.len(), self.groups.len());
        if grads.len() != nb || grads.iter().any(|g| g.len() != nv) {
            return Err(TrainError::GradProbe(format!(
                "add_sample: expected {nb} branches x {nv} variables, got {} x {:?}",
                grads.len(),
                grads.iter().map(|g| g.len()).collect::<Vec<_>>()
            )));
        }
        // Per-sample dot products [group][branch a][branch b] (the last group is `all`).
        let mut dots = vec![vec![vec![0.0; nb]; nb]; ng + 1];
        for v in 0..nv {
            let Some(g) = self.group_of[v] else { continue };
            for a in 0..nb {
                let Some(ga) = &grads[a][v] else { continue };
                self.reached[v] = Some(ga.elem_count());
                for b in a..nb {
                    let Some(gb) = &grads[b][v] else { continue };
                    let d = dot(ga, gb)?;
                    dots[g][a][b] += d;
                    dots[ng][a][b] += d;
                }
                let sum = match self.sums[a][v].take() {
                    Some(s) => (s + ga.to_dtype(DType::F64)?)?,
                    None => ga.to_dtype(DType::F64)?,
                };
                self.sums[a][v] = Some(sum);
            }
        }
        let pairs = pairs_of(nb);
        for (g, d) in dots.iter().enumerate() {
            for a in 0..nb {
                self.sample_norm[g][a] += d[a][a].sqrt();
            }
            for (p, &(a, b)) in pairs.iter().enumerate() {
                if let Some(c) = cosine(d[a][b], d[a][a], d[b][b]) {
                    self.sample_cos[g][p].0 += c;
                    self.sample_cos[g][p].1 += 1;
                }
            }
        }
        self.samples += 1;
        Ok(())
    }

    /// The comparison over the samples added so far.
    pub fn report(&self) -> Result<GradReport> {
        if self.samples == 0 {
            return Err(TrainError::GradProbe("report before any sample".into()));
        }
        let (nb, ng) = (self.branches.len(), self.groups.len());
        let pairs = pairs_of(nb);
        let n = self.samples as f64;
        // Dot products of the summed gradients [group][a][b].
        let mut dots = vec![vec![vec![0.0; nb]; nb]; ng + 1];
        let mut params = vec![0usize; ng + 1];
        for (v, g) in self.group_of.iter().enumerate() {
            let Some(g) = *g else { continue };
            if let Some(e) = self.reached[v] {
                params[g] += e;
                params[ng] += e;
            }
            for a in 0..nb {
                let Some(sa) = &self.sums[a][v] else { continue };
                for b in a..nb {
                    let Some(sb) = &self.sums[b][v] else { continue };
                    let d = dot(sa, sb)?;
                    dots[g][a][b] += d;
                    dots[ng][a][b] += d;
                }
            }
        }
        let rows = (0..=ng)
            .map(|g| GroupRow {
                group: if g == ng { "all".to_string() } else { self.groups[g].clone() },
                params: params[g],
                norm: self.sample_norm[g].iter().map(|s| s / n).collect(),
                mean_grad_norm: (0..nb).map(|a| dots[g][a][a].sqrt() / n).collect(),
                cos: self.sample_cos[g].iter().map(|&(s, k)| (k > 0).then(|| s / k as f64)).collect(),
                mean_grad_cos: pairs.iter().map(|&(a, b)| cosine(dots[g][a][b], dots[g][a][a], dots[g][b][b])).collect(),
            })
            .collect();
        Ok(GradReport { branches: self.branches.clone(), pairs, samples: self.samples, rows })
    }
}

impl GradReport {
    /// A Markdown table: per group the parameters, each branch's gradient norm (per-sample
    /// mean) and each pair's cosines (per-sample mean / of the mean gradients).
    pub fn markdown(&self) -> String {
        let fmt_cos = |c: &Option<f64>| c.map_or("-".to_string(), |c| format!("{c:+.3}"));
        let mut s = String::from("| group | params |");
        for b in &self.branches {
            s += &format!(" \\|g_{b}\\| |");
        }
        for &(a, b) in &self.pairs {
            s += &format!(" cos({}, {}) |", self.branches[a], self.branches[b]);
        }
        s += "\n|---|---|";
        s += &"---|".repeat(self.branches.len() + self.pairs.len());
        s += "\n";
        for r in &self.rows {
            s += &format!("| {} | {} |", r.group, r.params);
            for x in &r.norm {
                s += &format!(" {x:.3e} |");
            }
            for (c, m) in r.cos.iter().zip(&r.mean_grad_cos) {
                s += &format!(" {} / {} |", fmt_cos(c), fmt_cos(m));
            }
            s += "\n";
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn var(v: &[f32]) -> Var {
        Var::from_tensor(&Tensor::new(v, &Device::Cpu).unwrap()).unwrap()
    }

    fn lin(v: &Var, c: &[f32]) -> Tensor {
        (v.as_tensor() * Tensor::new(c, &Device::Cpu).unwrap()).unwrap().sum_all().unwrap()
    }

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-6, "{a} vs {b}");
    }

    /// Linear losses have the coefficient vectors as gradients, so every norm and cosine is
    /// known by hand.
    #[test]
    fn norms_and_cosines_per_group_equal_the_hand_computed_values() {
        let (x, y, z) = (var(&[1.0, 2.0]), var(&[0.5, 0.5, 0.5]), var(&[3.0]));
        let vars = vec![("enc.x".to_string(), x.clone()), ("enc.y".to_string(), y.clone()), ("head.z".to_string(), z.clone())];
        let names: Vec<String> = vars.iter().map(|(n, _)| n.clone()).collect();
        let mut cmp = GradComparison::new(vec!["det".into(), "con".into()], &names, |n| n.split('.').next().map(str::to_string)).unwrap();
        // sample 1: det = (1, 0 | 0, 2, 0 | 4), con = (0, 3 | 0, 2, 0 | -)  (con does not reach z)
        let s1 = [
            ("det".to_string(), (lin(&x, &[1.0, 0.0]) + lin(&y, &[0.0, 2.0, 0.0]) + lin(&z, &[4.0])).unwrap()),
            ("con".to_string(), (lin(&x, &[0.0, 3.0]) + lin(&y, &[0.0, 2.0, 0.0])).unwrap()),
        ];
        // sample 2: det = (1, 0 | 0, 0, 0 | 4), con = (0, -3 | 0, 2, 0 | -)
        let s2 = [
            ("det".to_string(), (lin(&x, &[1.0, 0.0]) + lin(&y, &[0.0, 0.0, 0.0]) + lin(&z, &[4.0])).unwrap()),
            ("con".to_string(), (lin(&x, &[0.0, -3.0]) + lin(&y, &[0.0, 2.0, 0.0])).unwrap()),
        ];
        for s in [&s1, &s2] {
            cmp.add_sample(&branch_gradients(s, &vars).unwrap()).unwrap();
        }
        let r = cmp.report().unwrap();
        assert_eq!(r.pairs, vec![(0, 1)]);
        assert_eq!(r.samples, 2);
        let groups: Vec<&str> = r.rows.iter().map(|r| r.group.as_str()).collect();
        assert_eq!(groups, ["enc", "head", "all"]);
        let (enc, head, all) = (&r.rows[0], &r.rows[1], &r.rows[2]);
        assert_eq!((enc.params, head.params, all.params), (5, 1, 6));
        // enc, sample 1: det (1,0,0,2,0) |5^.5|, con (0,3,0,2,0) |13^.5|, dot 4
        // enc, sample 2: det (1,0,0,0,0) 1, con (0,-3,0,2,0) 13^.5, dot 0
        close(enc.norm[0], (5f64.sqrt() + 1.0) / 2.0);
        close(enc.norm[1], 13f64.sqrt());
        close(enc.cos[0].unwrap(), (4.0 / (5f64.sqrt() * 13f64.sqrt()) + 0.0) / 2.0);
        // mean gradients: det (1,0,0,1,0), con (0,0,0,2,0): norms 2^.5 and 2, cosine 1/2^.5
        close(enc.mean_grad_norm[0], 2f64.sqrt());
        close(enc.mean_grad_norm[1], 2.0);
        close(enc.mean_grad_cos[0].unwrap(), 1.0 / 2f64.sqrt());
        // head: con never reaches z: norm 0, cosine undefined
        close(head.norm[0], 4.0);
        close(head.norm[1], 0.0);
        assert_eq!(head.cos[0], None);
        assert_eq!(head.mean_grad_cos[0], None);
        // all, sample 1: det (1,0,0,2,0,4) 21^.5, con 13^.5, dot 4; sample 2: det 17^.5, dot 0
        close(all.norm[0], (21f64.sqrt() + 17f64.sqrt()) / 2.0);
        close(all.cos[0].unwrap(), 4.0 / (21f64.sqrt() * 13f64.sqrt()) / 2.0);
        // mean: det (1,0,0,1,0,4) 18^.5, con (0,0,0,2,0,0) 2, dot 2
        close(all.mean_grad_cos[0].unwrap(), 2.0 / (18f64.sqrt() * 2.0));
        let md = r.markdown();
        assert!(md.contains("| head | 1 | 4.000e0 | 0.000e0 | - / - |"), "{md}");
    }

    #[test]
    fn ungrouped_variables_are_left_out_and_bad_input_is_named() {
        let (x, y) = (var(&[1.0]), var(&[1.0]));
        let vars = vec![("a.x".to_string(), x.clone()), ("b.y".to_string(), y.clone())];
        let names: Vec<String> = vars.iter().map(|(n, _)| n.clone()).collect();
        let mut cmp = GradComparison::new(vec!["det".into()], &names, |n| n.starts_with("a.").then(|| "a".to_string())).unwrap();
        let loss = [("det".to_string(), (lin(&x, &[2.0]) + lin(&y, &[5.0])).unwrap())];
        cmp.add_sample(&branch_gradients(&loss, &vars).unwrap()).unwrap();
        let r = cmp.report().unwrap();
        assert_eq!(r.rows.len(), 2);
        close(r.rows[1].norm[0], 2.0); // `all` = group a only
        assert!(r.pairs.is_empty());
        // not a scalar
        let bad = [("det".to_string(), Tensor::new(&[1f32, 2.0], &Device::Cpu).unwrap())];
        assert!(branch_gradients(&bad, &vars).unwrap_err().to_string().contains("branch `det`"));
        // wrong shape of the gradient table
        assert!(cmp.add_sample(&[]).unwrap_err().to_string().contains("expected 1 branches x 2 variables"));
        // nothing to compare
        assert!(GradComparison::new(vec!["det".into()], &names, |_| None).is_err());
        assert!(GradComparison::new(vec![], &names, |_| Some("g".into())).is_err());
        let empty = GradComparison::new(vec!["det".into()], &names, |_| Some("g".into())).unwrap();
        assert!(empty.report().is_err());
    }
}

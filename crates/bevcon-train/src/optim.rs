//! AdamW with parameter groups and exportable state.
//!
//! PyTorch `torch.optim.AdamW` semantics (the non-`amsgrad`, non-`foreach`-specific maths):
//! for every parameter with a gradient, `step += 1`, then
//!
//! ```text
//! p  <- p * (1 - lr * wd)                       (decoupled weight decay)
//! m  <- beta1 * m + (1 - beta1) * g
//! v  <- beta2 * v + (1 - beta2) * g^2
//! p  <- p - lr * (m / (1 - beta1^step)) / (sqrt(v / (1 - beta2^step)) + eps)
//! ```
//!
//! `eps` is added outside the square root. A parameter without a gradient in a step is skipped
//! entirely (no decay, no moment update, its step count stays), as PyTorch skips `p.grad is None`.
//! The op sequence is the one `candle_nn::AdamW` uses, so with one group the two agree bit for
//! bit.
//!
//! Groups are built from variable names by [`ParamGroupsConfig`] rules: a learning-rate
//! multiplier for backbone variables (name prefixes), no weight decay for norms and biases (name
//! substrings), and frozen variables (name prefixes) that the optimizer never sees.

use crate::error::{Result, TrainError};
use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

/// Rules that split named variables into parameter groups.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ParamGroupsConfig {
    /// Variables whose name starts with one of these prefixes form the backbone groups; a prefix
    /// that matches no variable is an error. Default `["img_backbone."]` (every family's image
    /// backbone).
    pub backbone_prefixes: Vec<String>,
    /// Learning-rate multiplier of the backbone groups. Default `0.1` (BEVFormer, Sparse4D).
    pub backbone_lr_mult: f64,
    /// Variables whose name contains one of these substrings get no weight decay. Default
    /// `[".bias", "bn", "norm", "ln"]`. The mmcv reference configs decay everything: use `[]`
    /// to reproduce them exactly.
    pub no_decay_patterns: Vec<String>,
    /// Variables whose name starts with one of these prefixes are frozen: excluded from the
    /// optimizer (and from gradient clipping); a prefix that matches no variable is an error.
    /// Default `[]`.
    pub frozen_prefixes: Vec<String>,
    /// Variables whose whole name matches one of these globs (`*` = any run of characters,
    /// e.g. `"backbone.*.bn*"` for frozen backbone BatchNorm) are frozen too; a glob that
    /// matches no variable is an error, except the default buffer globs (a model may have no
    /// BatchNorm). Default `["*running_mean", "*running_var", "*num_batches_tracked"]`:
    /// BatchNorm buffers live in the `VarMap` (so they are checkpointed with the model) but are
    /// not parameters.
    pub frozen_globs: Vec<String>,
}

impl Default for ParamGroupsConfig {
    fn default() -> Self {
        Self {
            backbone_prefixes: vec!["img_backbone.".to_string()],
            backbone_lr_mult: 0.1,
            no_decay_patterns: [".bias", "bn", "norm", "ln"].iter().map(|s| s.to_string()).collect(),
            frozen_prefixes: Vec::new(),
            frozen_globs: BUFFER_GLOBS.iter().map(|s| s.to_string()).collect(),
        }
    }
}

/// The default frozen globs (BatchNorm buffers), which may match nothing.
const BUFFER_GLOBS: [&str; 3] = ["*running_mean", "*running_var", "*num_batches_tracked"];

impl ParamGroupsConfig {
    /// Checks that every backbone prefix, frozen prefix and (non-default) frozen glob names at
    /// least one of `names`; the error names the rule and shows how the names begin.
    pub fn check_rules_match(&self, names: &[&str]) -> Result<()> {
        let heads = || {
            let mut h: Vec<&str> = names.iter().map(|n| n.split('.').next().unwrap_or(n)).collect();
            h.sort_unstable();
            h.dedup();
            h.iter().map(|x| format!("{x}.")).collect::<Vec<_>>().join(", ")
        };
        for (key, rules) in [("optimizer.groups.backbone_prefixes", &self.backbone_prefixes), ("optimizer.groups.frozen_prefixes", &self.frozen_prefixes)] {
            if let Some(p) = rules.iter().find(|p| !names.iter().any(|n| n.starts_with(p.as_str()))) {
                return Err(TrainError::config(key, format!("`{p}` matches no parameter (the model's names begin with {})", heads())));
            }
        }
        if let Some(g) = self.frozen_globs.iter().find(|g| !BUFFER_GLOBS.contains(&g.as_str()) && !names.iter().any(|n| glob_match(g, n))) {
            return Err(TrainError::config("optimizer.groups.frozen_globs", format!("`{g}` matches no parameter (the model's names begin with {})", heads())));
        }
        Ok(())
    }

    /// A single group: no backbone multiplier, weight decay on everything, nothing frozen (not
    /// even BatchNorm buffers).
    pub fn single_group() -> Self {
        Self {
            backbone_prefixes: Vec::new(),
            backbone_lr_mult: 1.0,
            no_decay_patterns: Vec::new(),
            frozen_prefixes: Vec::new(),
            frozen_globs: Vec::new(),
        }
    }

    /// Whether `name` is frozen by these rules.
    pub fn is_frozen(&self, name: &str) -> bool {
        self.frozen_prefixes.iter().any(|p| name.starts_with(p.as_str())) || self.frozen_globs.iter().any(|g| glob_match(g, name))
    }

    /// Whether `name` is a backbone variable by these rules.
    pub fn is_backbone(&self, name: &str) -> bool {
        self.backbone_prefixes.iter().any(|p| name.starts_with(p.as_str()))
    }

    /// Whether `name` is exempt from weight decay by these rules.
    pub fn is_no_decay(&self, name: &str) -> bool {
        self.no_decay_patterns.iter().any(|p| name.contains(p.as_str()))
    }
}

/// Whether `name` matches `pattern` as a whole, `*` matching any (possibly empty) run of
/// characters; every other character matches itself.
pub fn glob_match(pattern: &str, name: &str) -> bool {
    let mut parts = pattern.split('*');
    let first = parts.next().unwrap_or("");
    let Some(mut rest) = name.strip_prefix(first) else { return false };
    let parts: Vec<&str> = parts.collect();
    let Some((last, middle)) = parts.split_last() else {
        return rest.is_empty();
    };
    for part in middle {
        match rest.find(part) {
            Some(i) => rest = &rest[i + part.len()..],
            None => return false,
        }
    }
    rest.len() >= last.len() && rest.ends_with(last)
}

/// AdamW hyper-parameters and grouping rules (the config; [`AdamW`] is what it builds).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamWConfig {
    /// Base learning rate (the schedule scales it). Default `2e-4`.
    pub lr: f64,
    /// First-moment decay. Default `0.9`.
    pub beta1: f64,
    /// Second-moment decay. Default `0.999`.
    pub beta2: f64,
    /// Added to the denominator outside the square root. Default `1e-8`.
    pub eps: f64,
    /// Decoupled weight decay. Default `0.01`.
    pub weight_decay: f64,
    /// How variables are split into groups.
    pub groups: ParamGroupsConfig,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self { lr: 2e-4, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01, groups: ParamGroupsConfig::default() }
    }
}

impl AdamWConfig {
    /// Checks the values.
    pub fn validate(&self) -> Result<()> {
        let bad = |k: &str, m: &str| Err(TrainError::config(format!("optimizer.{k}"), m));
        if !(self.lr.is_finite() && self.lr >= 0.0) {
            return bad("lr", "must be finite and >= 0");
        }
        if !(0.0..1.0).contains(&self.beta1) {
            return bad("beta1", "must be in [0, 1)");
        }
        if !(0.0..1.0).contains(&self.beta2) {
            return bad("beta2", "must be in [0, 1)");
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return bad("eps", "must be finite and > 0");
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return bad("weight_decay", "must be finite and >= 0");
        }
        if !(self.groups.backbone_lr_mult.is_finite() && self.groups.backbone_lr_mult >= 0.0) {
            return bad("groups.backbone_lr_mult", "must be finite and >= 0");
        }
        Ok(())
    }

    /// Builds the optimizer over named variables (e.g. [`named_vars`] of a `VarMap`).
    ///
    /// Non-float variables and frozen variables are left out. Groups, in this order, each only
    /// when non-empty: `backbone`, `backbone.no_decay`, `default`, `default.no_decay`. Variables
    /// keep the order they were given in within a group.
    pub fn build(&self, vars: &[(String, Var)]) -> Result<AdamW> {
        self.validate()?;
        let mut seen = BTreeSet::new();
        for (n, _) in vars {
            if !seen.insert(n.as_str()) {
                return Err(TrainError::DuplicateVariable(n.clone()));
            }
        }
        let g = &self.groups;
        g.check_rules_match(&vars.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>())?;
        let specs = [
            ("backbone", g.backbone_lr_mult, self.weight_decay, true, false),
            ("backbone.no_decay", g.backbone_lr_mult, 0.0, true, true),
            ("default", 1.0, self.weight_decay, false, false),
            ("default.no_decay", 1.0, 0.0, false, true),
        ];
        let mut groups = Vec::new();
        for (gname, lr_mult, wd, backbone, no_decay) in specs {
            let mut params = Vec::new();
            for (name, var) in vars {
                if !var.dtype().is_float() || g.is_frozen(name) {
                    continue;
                }
                if g.is_backbone(name) != backbone || g.is_no_decay(name) != no_decay {
                    continue;
                }
                params.push(ParamState {
                    name: name.clone(),
                    var: var.clone(),
                    m: var.as_tensor().zeros_like()?,
                    v: var.as_tensor().zeros_like()?,
                    step: 0,
                });
            }
            if !params.is_empty() {
                groups.push(ParamGroup { name: gname.to_string(), lr_mult, weight_decay: wd, params });
            }
        }
        Ok(AdamW { beta1: self.beta1, beta2: self.beta2, eps: self.eps, groups })
    }
}

/// The named variables of a `candle_nn::VarMap`, sorted by name (a deterministic order).
pub fn named_vars(map: &candle_nn::VarMap) -> Vec<(String, Var)> {
    let data = match map.data().lock() {
        Ok(d) => d,
        Err(poisoned) => poisoned.into_inner(),
    };
    let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[derive(Debug)]
struct ParamState {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
    step: u64,
}

/// One parameter group: variables sharing a learning-rate multiplier and a weight decay.
#[derive(Debug)]
pub struct ParamGroup {
    name: String,
    lr_mult: f64,
    weight_decay: f64,
    params: Vec<ParamState>,
}

impl ParamGroup {
    /// The group's name.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// Its learning-rate multiplier.
    pub fn lr_mult(&self) -> f64 {
        self.lr_mult
    }
    /// Its weight decay.
    pub fn weight_decay(&self) -> f64 {
        self.weight_decay
    }
    /// The names of its variables.
    pub fn var_names(&self) -> impl Iterator<Item = &str> {
        self.params.iter().map(|p| p.name.as_str())
    }
}

/// The moments and step count of one variable.
#[derive(Clone, Debug)]
pub struct ParamMoments {
    /// Number of optimizer steps this variable has taken.
    pub step: u64,
    /// First moment (`exp_avg`).
    pub m: Tensor,
    /// Second moment (`exp_avg_sq`).
    pub v: Tensor,
}

/// The optimizer state, keyed by variable name.
#[derive(Clone, Debug, Default)]
pub struct OptimizerState {
    /// Per-variable moments.
    pub params: BTreeMap<String, ParamMoments>,
}

/// AdamW over parameter groups (built by [`AdamWConfig::build`]).
#[derive(Debug)]
pub struct AdamW {
    beta1: f64,
    beta2: f64,
    eps: f64,
    groups: Vec<ParamGroup>,
}

impl AdamW {
    /// The parameter groups.
    pub fn groups(&self) -> &[ParamGroup] {
        &self.groups
    }

    /// Every optimised variable with its name, group by group.
    pub fn vars(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.groups.iter().flat_map(|g| g.params.iter().map(|p| (p.name.as_str(), &p.var)))
    }

    /// The learning rate of every group for a base learning rate `lr`.
    pub fn group_lrs(&self, lr: f64) -> Vec<(String, f64)> {
        self.groups.iter().map(|g| (g.name.clone(), lr * g.lr_mult)).collect()
    }

    /// One optimizer step with base learning rate `lr` (each group uses `lr * lr_mult`).
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        let (beta1, beta2, eps) = (self.beta1, self.beta2, self.eps);
        for group in self.groups.iter_mut() {
            let glr = lr * group.lr_mult;
            let lr_lambda = glr * group.weight_decay;
            for p in group.params.iter_mut() {
                let Some(g) = grads.get(p.var.as_tensor()) else { continue };
                p.step += 1;
                let t = i32::try_from(p.step).unwrap_or(i32::MAX);
                let scale_m = 1f64 / (1f64 - beta1.powi(t));
                let scale_v = 1f64 / (1f64 - beta2.powi(t));
                let theta = p.var.as_tensor();
                let next_m = ((&p.m * beta1)? + (g * (1.0 - beta1))?)?;
                let next_v = ((&p.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
                let m_hat = (&next_m * scale_m)?;
                let v_hat = (&next_v * scale_v)?;
                let next_theta = (theta * (1f64 - lr_lambda))?;
                let adjusted_grad = (m_hat / (v_hat.sqrt()? + eps)?)?;
                let next_theta = (next_theta - (adjusted_grad * glr)?)?;
                p.var.set(&next_theta)?;
                p.m = next_m;
                p.v = next_v;
            }
        }
        Ok(())
    }

    /// Copies the state out (moments are cheap reference-counted tensor handles, never mutated
    /// in place).
    pub fn state(&self) -> OptimizerState {
        let mut params = BTreeMap::new();
        for g in &self.groups {
            for p in &g.params {
                params.insert(p.name.clone(), ParamMoments { step: p.step, m: p.m.clone(), v: p.v.clone() });
            }
        }
        OptimizerState { params }
    }

    /// Loads a state exported by [`AdamW::state`] (possibly from a checkpoint). The variable
    /// names must match exactly, and every moment must have its variable's shape; the moments
    /// are moved to the variable's device and dtype. On an error nothing is changed.
    pub fn load_state(&mut self, state: &OptimizerState) -> Result<()> {
        let mine: BTreeSet<&str> = self.vars().map(|(n, _)| n).collect();
        let theirs: BTreeSet<&str> = state.params.keys().map(|s| s.as_str()).collect();
        if mine != theirs {
            let missing: Vec<_> = mine.difference(&theirs).collect();
            let unexpected: Vec<_> = theirs.difference(&mine).collect();
            return Err(TrainError::OptimizerState(format!("missing {missing:?}, unexpected {unexpected:?}")));
        }
        // Check and convert everything before changing anything.
        let mut loaded = Vec::new();
        for g in &self.groups {
            for p in &g.params {
                let Some(s) = state.params.get(&p.name) else { continue };
                let shape = p.var.as_tensor().dims();
                if s.m.dims() != shape || s.v.dims() != shape {
                    return Err(TrainError::OptimizerState(format!(
                        "`{}`: variable shape {:?}, moments {:?} / {:?}",
                        p.name,
                        shape,
                        s.m.dims(),
                        s.v.dims()
                    )));
                }
                let (dev, dt) = (p.var.device(), p.var.dtype());
                loaded.push((s.m.to_device(dev)?.to_dtype(dt)?, s.v.to_device(dev)?.to_dtype(dt)?, s.step));
            }
        }
        let mut it = loaded.into_iter();
        for g in self.groups.iter_mut() {
            for p in g.params.iter_mut() {
                if let Some((m, v, step)) = it.next() {
                    p.m = m;
                    p.v = v;
                    p.step = step;
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::glob_match;

    #[test]
    fn glob_matches_whole_names_with_stars() {
        assert!(glob_match("backbone.*.bn*", "backbone.layer1.0.bn1.weight"));
        assert!(!glob_match("backbone.*.bn*", "neck.bn1.weight"));
        assert!(glob_match("a", "a"));
        assert!(!glob_match("a", "ab"));
        assert!(glob_match("*", ""));
        assert!(glob_match("a*b*c", "abc"));
        assert!(glob_match("a*b*c", "aXbYbZc"));
        assert!(!glob_match("a*b*c", "acb"));
        assert!(!glob_match("ab*ba", "aba"), "prefix and suffix must not overlap");
        assert!(glob_match("*.bias", "head.fc.bias"));
    }
}

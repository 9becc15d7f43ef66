//! The joint model: a detector + BEVCon's two contrast modules + the EMA twin encoder.
//!
//! `L = L_det + lambda_in L_in + lambda_pers L_pers` (paper §III-E; both weights times the factor
//! of `weight_schedule` at the step's training progress, 1 throughout by default). Per step:
//!
//! 1. online view `I`: the detector's own encoder and view transform ([`Detector::lift`]), the
//!    head's losses on it and the detector's image losses (`L_det`);
//! 2. EMA view `I'`: the [`EmaTwin`] (detached), then the **same** view-transform instance
//!    (gradient from this branch reaches the view transform, never a backbone);
//! 3. `L_in` ([`InstanceContrast`]) on the two representations, `L_pers`
//!    ([`PerspectiveContrast`]) on the two image features.
//!
//! BEVCon off ([`BevconConfig::active`] false: `enabled: false`, or both lambdas 0) builds no
//! module and no twin, and [`Bevcon::losses`] is exactly [`Detector::losses`] of the online view.

pub mod config;
pub mod projection;

use candle_core::Tensor;
use candle_nn::VarBuilder;

pub use config::{BevconConfig, InGridRule, InstanceConfig, LayerWeighting, NearRule, PerspectiveConfig, PoolKind, ScheduleKind, ShrinkCenter, WeightSchedule};

use crate::detector::{Detector, DetectorInput, LossTerms};
use crate::ema::EmaTwin;
use crate::error::{CoreError, Result};
use crate::instance::InstanceContrast;
use crate::perspective::PerspectiveContrast;
use crate::targets::{Box2d, BoxTargets};

/// One view of a contrastive pair: the detector input, its 3D targets (in this view's augmented
/// BEV frame, with instance ids shared across the two views) and its 2D boxes.
#[derive(Debug, Clone, Copy)]
pub struct PairView<'a> {
    /// Images, rig and (temporal families) previous frames of this view.
    pub input: &'a DetectorInput,
    /// One [`BoxTargets`] per sample.
    pub targets: &'a [BoxTargets],
    /// The 2D boxes of every sample and camera of this view (network-input pixels).
    pub boxes2d: &'a [Box2d],
}

/// What [`Bevcon::losses`] returns.
#[derive(Debug, Clone)]
pub struct BevconLosses {
    /// The terms to optimise; their sum ([`LossTerms::total`]) is `L`. The detector's own terms
    /// (unchanged names), then `ins.l{layer}` = `f lambda_in * w_l * L_in^l` for every
    /// contrasted layer, then `pers.p{level}` = `f lambda_pers * L_pers^j / n_levels` for every
    /// contrasted level (absent when the module is off; f is the schedule's factor).
    pub terms: LossTerms,
    /// Detached scalars for logging only (never summed): `bevcon.weight` (the schedule's factor
    /// f, which multiplies both lambdas below), `ins` (= f lambda_in * L_in), `ins.raw`
    /// (L_in), `ins.raw.l{layer}` (L_in^l), `ins.pairs`, `ins.out_of_grid`, `ins.near`; `pers`
    /// (= f lambda_pers * L_pers), `pers.raw`, `pers.raw.p{level}`, `pers.pairs`, `pers.dropped`,
    /// `pers.masked`.
    pub logs: Vec<(String, f64)>,
}

/// BEVCon around any [`Detector`]: the contrast modules (their variables live in the online
/// `VarBuilder` given to [`Bevcon::new`], so the optimizer trains them) and the EMA twin.
#[derive(Debug)]
pub struct Bevcon {
    cfg: BevconConfig,
    ins: Option<InstanceContrast>,
    pers: Option<PerspectiveContrast>,
    ema: Option<EmaTwin>,
}

impl Bevcon {
    /// Builds BEVCon for `detector`.
    ///
    /// - `image_channels`: channels of every neck level (the encoder's output, finest first);
    /// - `ema`: the EMA twin of the detector's encoder (build it with
    ///   `EmaTwin::new(online_varmap, .., cfg.ema_momentum, cfg.ema_train_mode, constructor)`);
    ///   required when `cfg.active()`, must be `None` otherwise;
    /// - `vb`: where the projection heads' variables go (the online map, e.g. `vb.pp("bevcon")`):
    ///   `ins.proj.*`, `pers.proj.*`. Nothing is created when BEVCon is off.
    pub fn new(cfg: BevconConfig, detector: &dyn Detector, image_channels: &[usize], ema: Option<EmaTwin>, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        if !cfg.active() {
            if ema.is_some() {
                return Err(CoreError::Config { key: "enabled".into(), message: "BEVCon is off (no module built) but an EMA twin was given: build none".into() });
            }
            return Ok(Self { cfg, ins: None, pers: None, ema: None });
        }
        let ema = ema.ok_or_else(|| CoreError::Contract("BEVCon is on but no EMA twin was given".into()))?;
        if (ema.momentum() - cfg.ema_momentum).abs() > 0.0 {
            return Err(CoreError::Config { key: "ema_momentum".into(), message: format!("the twin was built with m = {}, the config says {}", ema.momentum(), cfg.ema_momentum) });
        }
        let vt = detector.view_transform();
        let ins = if cfg.builds_ins() {
            Some(InstanceContrast::new(&cfg.ins, cfg.proj_dim, &vt.layer_channels(), vb.pp("ins"))?)
        } else {
            None
        };
        let pers = if cfg.builds_pers() { Some(PerspectiveContrast::new(&cfg.pers, cfg.proj_dim, image_channels, vb.pp("pers"))?) } else { None };
        Ok(Self { cfg, ins, pers, ema: Some(ema) })
    }

    /// The configuration.
    pub fn config(&self) -> &BevconConfig {
        &self.cfg
    }
    /// The instance-contrast module, when built.
    pub fn instance(&self) -> Option<&InstanceContrast> {
        self.ins.as_ref()
    }
    /// The perspective-contrast module, when built.
    pub fn perspective(&self) -> Option<&PerspectiveContrast> {
        self.pers.as_ref()
    }
    /// The EMA twin, when BEVCon is on (checkpoint it with [`EmaTwin::named_tensors`]).
    pub fn ema(&self) -> Option<&EmaTwin> {
        self.ema.as_ref()
    }

    /// To call after every optimizer step: the EMA update (no-op when BEVCon is off).
    pub fn after_step(&self) -> Result<()> {
        match &self.ema {
            Some(e) => e.update(),
            None => Ok(()),
        }
    }

    /// The training losses of a contrastive pair at the start of training (progress 0: the
    /// weights `lambda_in`, `lambda_pers` themselves); see [`Bevcon::losses_at`].
    pub fn losses(&self, detector: &dyn Detector, a: &PairView<'_>, b: &PairView<'_>) -> Result<BevconLosses> {
        self.losses_at(detector, a, b, 0.0)
    }

    /// The training losses of a contrastive pair at training progress `progress` (= step /
    /// total steps, in [0, 1]; it sets the weights through `weight_schedule`): view `a` is the
    /// online view (the detector's losses run on it), view `b` the EMA view. Shapes: see
    /// [`PairView`], [`DetectorInput`] (both views with the same B and N).
    pub fn losses_at(&self, detector: &dyn Detector, a: &PairView<'_>, b: &PairView<'_>, progress: f64) -> Result<BevconLosses> {
        let ema = match (&self.ema, self.cfg.active()) {
            (Some(e), true) => e,
            _ => return Ok(BevconLosses { terms: detector.losses(a.input, a.targets)?, logs: Vec::new() }),
        };
        let (ba, na) = a.input.current.rig.check()?;
        let (bb, nb) = b.input.current.rig.check()?;
        if (ba, na) != (bb, nb) || a.targets.len() != ba || b.targets.len() != bb {
            return Err(CoreError::Contract(format!(
                "Bevcon::losses: view a has B = {ba}, N = {na}, {} targets; view b has B = {bb}, N = {nb}, {} targets",
                a.targets.len(),
                b.targets.len()
            )));
        }
        let factor = self.cfg.weight_schedule.factor(progress);
        let vt = detector.view_transform();
        let probes = self.ins.is_some() && vt.answers_probes();
        // Online branch: encoder + view transform + head.
        let (feat_a, view_a) = detector.lift(a.input, if probes { Some(a.targets) } else { None }, true)?;
        let mut terms = detector.detection_losses(&feat_a, &view_a, a.input, a.targets)?;
        let mut logs = vec![("bevcon.weight".to_string(), factor)];
        // EMA branch: detached twin features through the shared view transform.
        let feat_b = ema.forward(&b.input.current.images)?;
        if let Some(ins) = &self.ins {
            let history_b = detector.history(b.input)?;
            let view_b = detector.lift_features(&feat_b, &b.input.current, history_b.as_ref(), if probes { Some(b.targets) } else { None }, true)?;
            let l = ins.forward(&view_a, &view_b, a.targets, b.targets)?;
            let lam = self.cfg.lambda_in * factor;
            for ll in &l.layers {
                terms.push(format!("ins.l{}", ll.layer), (&ll.loss * (lam * ll.weight))?);
                logs.push((format!("ins.raw.l{}", ll.layer), scalar(&ll.loss)?));
            }
            let raw = scalar(&l.total)?;
            logs.push(("ins".into(), lam * raw));
            logs.push(("ins.raw".into(), raw));
            logs.push(("ins.pairs".into(), l.pairs as f64));
            logs.push(("ins.out_of_grid".into(), l.out_of_grid as f64));
            logs.push(("ins.near".into(), l.near as f64));
        }
        if let Some(pers) = &self.pers {
            let l = pers.forward(&feat_a, &feat_b, a.boxes2d, b.boxes2d)?;
            let lam = self.cfg.lambda_pers * factor;
            let nl = l.levels.len() as f64;
            for (j, t) in &l.levels {
                terms.push(format!("pers.p{j}"), (t * (lam / nl))?);
                logs.push((format!("pers.raw.p{j}"), scalar(t)?));
            }
            let raw = scalar(&l.total)?;
            logs.push(("pers".into(), lam * raw));
            logs.push(("pers.raw".into(), raw));
            logs.push(("pers.pairs".into(), l.pairs as f64));
            logs.push(("pers.dropped".into(), l.dropped as f64));
            logs.push(("pers.masked".into(), l.masked as f64));
        }
        Ok(BevconLosses { terms, logs })
    }
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.detach().to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?)
}

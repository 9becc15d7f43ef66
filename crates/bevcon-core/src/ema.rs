//! The EMA twin of the image encoder (backbone + neck).
//!
//! The twin is built by the same constructor as the online encoder, from a **separate**
//! [`VarMap`] with identical variable names (the optimizer never sees it), initialised as a copy
//! of the online weights, and after every optimizer step updated as
//! `ema = m * ema + (1 - m) * online` for **every** variable of its map. The layers crate's
//! `BatchNorm2d` keeps its running statistics (`running_mean`, `running_var`) as variables of the
//! map it was built from, so they are covered like parameters (a test pins this). The twin runs
//! on detached inputs and detaches its outputs: it never receives gradient.
//!
//! **Half precision.** Built in f16 / bf16 (mixed-precision training), the twin keeps an f32
//! copy of each of its half-precision variables: the average is taken in f32 on that copy (the
//! online side read from the working variable, i.e. the f32 master rounded) and cast into the
//! variable the twin's forward reads. In bf16 itself `(1 - m) online` at m = 0.999 falls below
//! `m ema`'s last mantissa bit and the twin would never move. Checkpoints get the f32 copies.
//! (BatchNorm statistics are f32 in every precision: they are averaged directly.)

use std::collections::HashMap;
use std::sync::MutexGuard;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

use crate::detector::ImageEncoder;
use crate::error::{CoreError, Result};
use crate::view::ImageFeatures;

/// The EMA copy of an image encoder.
pub struct EmaTwin {
    online: VarMap,
    ema: VarMap,
    encoder: Box<dyn ImageEncoder>,
    names: Vec<String>,
    /// The f32 average of each half-precision twin variable (by name); none for f32 / f64 ones.
    shadow: HashMap<String, Var>,
    momentum: f64,
    train_mode: bool,
}

impl std::fmt::Debug for EmaTwin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EmaTwin").field("variables", &self.names.len()).field("momentum", &self.momentum).field("train_mode", &self.train_mode).finish()
    }
}

fn lock(m: &VarMap) -> Result<MutexGuard<'_, HashMap<String, Var>>> {
    m.data().lock().map_err(|_| CoreError::Contract("a VarMap's lock is poisoned".into()))
}

impl EmaTwin {
    /// Builds the twin.
    ///
    /// - `online`: the online model's `VarMap` (holding, among others, the online encoder's
    ///   variables, BatchNorm running statistics included);
    /// - `build`: the online encoder's constructor, given a `VarBuilder` over the twin's own map
    ///   at the root: it must apply the same prefixes as the online build (e.g.
    ///   `|vb| Encoder::new(&cfg, vb.pp("backbone"))`), so that every twin variable has the
    ///   name of its online counterpart;
    /// - `momentum`: m in `[0, 1]` (`ema_momentum`, default 0.999);
    /// - `train_mode`: the `train` flag of the twin's forwards (`ema_train_mode`).
    ///
    /// Errors when a twin variable has no online counterpart of the same shape and dtype.
    pub fn new<E, F>(online: &VarMap, dtype: DType, device: &Device, momentum: f64, train_mode: bool, build: F) -> Result<Self>
    where
        E: ImageEncoder + 'static,
        F: FnOnce(VarBuilder) -> Result<E>,
    {
        if !(0.0..=1.0).contains(&momentum) {
            return Err(CoreError::Config { key: "ema_momentum".into(), message: format!("must be in [0, 1], got {momentum}") });
        }
        let ema = VarMap::new();
        let encoder = build(VarBuilder::from_varmap(&ema, dtype, device))?;
        let mut names: Vec<String> = lock(&ema)?.keys().cloned().collect();
        names.sort();
        if names.is_empty() {
            return Err(CoreError::Contract("EmaTwin: the encoder constructor created no variable in the twin's VarMap".into()));
        }
        let mut shadow = HashMap::new();
        for (name, v) in lock(&ema)?.iter() {
            if matches!(v.dtype(), DType::F16 | DType::BF16) {
                shadow.insert(name.clone(), Var::zeros(v.shape(), DType::F32, v.device())?);
            }
        }
        let twin = Self { online: online.clone(), ema, encoder: Box::new(encoder), names, shadow, momentum, train_mode };
        twin.copy_from_online()?;
        Ok(twin)
    }

    /// Sets every twin variable to its online value (the initialisation; also usable to reset).
    pub fn copy_from_online(&self) -> Result<()> {
        self.blend(0.0)
    }

    /// The EMA step, to call after every optimizer step: `ema = m * ema + (1 - m) * online` for
    /// every variable (parameters and BatchNorm running statistics).
    pub fn update(&self) -> Result<()> {
        self.blend(self.momentum)
    }

    fn blend(&self, m: f64) -> Result<()> {
        let online = lock(&self.online)?;
        let ema = lock(&self.ema)?;
        for name in &self.names {
            let e = ema.get(name).ok_or_else(|| CoreError::Contract(format!("EmaTwin: `{name}` left the twin's map")))?;
            let o = online.get(name).ok_or_else(|| CoreError::Contract(format!("EmaTwin: twin variable `{name}` has no online counterpart")))?;
            if o.shape() != e.shape() || o.dtype() != e.dtype() {
                return Err(CoreError::Shape {
                    what: format!("online variable `{name}`"),
                    expected: format!("{:?} {:?} (the twin's)", e.dims(), e.dtype()),
                    got: format!("{:?} {:?}", o.dims(), o.dtype()),
                });
            }
            // A half-precision variable is averaged in f32 on its shadow, then cast into it.
            let shadow = self.shadow.get(name);
            let (acc, ov) = match shadow {
                Some(sh) => (sh, o.as_tensor().detach().to_dtype(DType::F32)?),
                None => (e, o.as_tensor().detach()),
            };
            let new = if m == 0.0 { ov.copy()? } else { ((acc.as_tensor().detach() * m)? + (ov * (1.0 - m))?)? };
            acc.set(&new)?;
            if shadow.is_some() {
                e.set(&new.to_dtype(e.dtype())?)?;
            }
        }
        Ok(())
    }

    /// Runs the twin on `images` (`[B, N, 3, H, W]`, detached first), returning detached
    /// features (levels `[B, N, C, H_l, W_l]`). Uses the configured train mode.
    pub fn forward(&self, images: &Tensor) -> Result<ImageFeatures> {
        crate::error::expect_dims(images, "EmaTwin::forward images", &[usize::MAX, usize::MAX, 3, usize::MAX, usize::MAX])?;
        let mut f = self.encoder.forward(&images.detach(), self.train_mode)?;
        f.check()?;
        for l in f.levels.iter_mut() {
            *l = l.detach();
        }
        Ok(f)
    }

    /// The twin's encoder (its forwards are not detached: prefer [`Self::forward`]).
    pub fn encoder(&self) -> &dyn ImageEncoder {
        self.encoder.as_ref()
    }
    /// The twin's own variables (never give them to an optimizer).
    pub fn varmap(&self) -> &VarMap {
        &self.ema
    }
    /// The twin's variable names, sorted (identical to the online encoder's).
    pub fn names(&self) -> &[String] {
        &self.names
    }
    /// The momentum m.
    pub fn momentum(&self) -> f64 {
        self.momentum
    }

    /// The twin's variables as `name -> tensor` (detached copies), for checkpoints; a
    /// half-precision variable's f32 average (see the module doc), so checkpoints hold f32.
    pub fn named_tensors(&self) -> Result<HashMap<String, Tensor>> {
        let ema = lock(&self.ema)?;
        let mut out = HashMap::with_capacity(self.names.len());
        for name in &self.names {
            let v = ema.get(name).ok_or_else(|| CoreError::Contract(format!("EmaTwin: `{name}` left the twin's map")))?;
            let v = self.shadow.get(name).unwrap_or(v);
            out.insert(name.clone(), v.as_tensor().detach().copy()?);
        }
        Ok(out)
    }

    /// Loads a checkpoint written from [`Self::named_tensors`]: every twin variable must be
    /// present with its shape (converted to the variable's dtype and device; a half-precision
    /// variable's f32 average set from it too); extra names are an error too.
    pub fn load_named(&self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        let ema = lock(&self.ema)?;
        let mut missing: Vec<&str> = self.names.iter().filter(|n| !tensors.contains_key(*n)).map(|n| n.as_str()).collect();
        let mut extra: Vec<&str> = tensors.keys().filter(|k| !ema.contains_key(*k)).map(|k| k.as_str()).collect();
        if !missing.is_empty() || !extra.is_empty() {
            missing.sort_unstable();
            extra.sort_unstable();
            return Err(CoreError::Contract(format!("EmaTwin::load_named: missing {missing:?}, unexpected {extra:?}")));
        }
        for name in &self.names {
            let (v, t) = match (ema.get(name), tensors.get(name)) {
                (Some(v), Some(t)) => (v, t),
                _ => return Err(CoreError::Contract(format!("EmaTwin::load_named: `{name}` vanished"))),
            };
            if t.dims() != v.dims() {
                return Err(CoreError::Shape { what: format!("EMA checkpoint `{name}`"), expected: format!("{:?}", v.dims()), got: format!("{:?}", t.dims()) });
            }
            let t = t.detach().to_device(v.device())?;
            if let Some(sh) = self.shadow.get(name) {
                sh.set(&t.to_dtype(DType::F32)?)?;
            }
            v.set(&t.to_dtype(v.dtype())?)?;
        }
        Ok(())
    }
}

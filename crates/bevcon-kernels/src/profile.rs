//! The one opt-in profiler of the workspace: per-op timers of this crate's CPU kernels and
//! per-module timers of the models ([`timed`]), in one table, behind one switch: the
//! environment (`BEVCON_PROFILE=1`, or the older `BEVCON_KERNELS_PROFILE=1`, read once) or
//! [`enable`] at run time (the timing examples). Off, a timer costs one relaxed load.
//!
//! candle's CPU backend is eager, so the wall time around a module's forward is the time of
//! its forward ops; backward time is not split per module (it runs in one `backward()` call).
//! Names nest by convention (`sca.deform_attn` is inside `encoder.sca`).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::Instant;

static RUNTIME: AtomicBool = AtomicBool::new(false);

fn env_on() -> bool {
    static ON: OnceLock<bool> = OnceLock::new();
    *ON.get_or_init(|| ["BEVCON_PROFILE", "BEVCON_KERNELS_PROFILE"].iter().any(|k| std::env::var(k).is_ok_and(|v| v != "0" && !v.is_empty())))
}

/// Whether the timers are on (the environment or [`enable`]).
pub fn enabled() -> bool {
    RUNTIME.load(Ordering::Relaxed) || env_on()
}

/// Turns the timers on or off at run time (process-wide; the environment keeps them on).
pub fn enable(on: bool) {
    RUNTIME.store(on, Ordering::Relaxed);
}

/// `name -> (total seconds, calls)`.
fn table() -> &'static Mutex<BTreeMap<&'static str, (f64, u64)>> {
    static T: OnceLock<Mutex<BTreeMap<&'static str, (f64, u64)>>> = OnceLock::new();
    T.get_or_init(|| Mutex::new(BTreeMap::new()))
}

fn record(name: &'static str, secs: f64) {
    if let Ok(mut m) = table().lock() {
        let e = m.entry(name).or_insert((0.0, 0));
        e.0 += secs;
        e.1 += 1;
    }
}

/// Records the time from its creation to its drop under `name` (when the timers are on).
pub(crate) struct Timer {
    name: &'static str,
    start: Option<Instant>,
}

/// Starts a timer for op `name`.
pub(crate) fn timer(name: &'static str) -> Timer {
    Timer { name, start: enabled().then(Instant::now) }
}

impl Drop for Timer {
    fn drop(&mut self) {
        if let Some(t) = self.start {
            record(self.name, t.elapsed().as_secs_f64());
        }
    }
}

/// Runs `f`, adding its wall time to timer `name` when the timers are on.
pub fn timed<T, E>(name: &'static str, f: impl FnOnce() -> Result<T, E>) -> Result<T, E> {
    if !enabled() {
        return f();
    }
    let t0 = Instant::now();
    let r = f();
    record(name, t0.elapsed().as_secs_f64());
    r
}

/// Clears the accumulated times.
pub fn reset() {
    if let Ok(mut m) = table().lock() {
        m.clear();
    }
}

/// `(name, total seconds, calls)` per timer, sorted by name (the table is kept).
pub fn report() -> Vec<(String, f64, usize)> {
    match table().lock() {
        Ok(m) => m.iter().map(|(k, (s, n))| (k.to_string(), *s, *n as usize)).collect(),
        Err(_) => Vec::new(),
    }
}

/// Whether the timers are on ([`enabled`]; the name the kernel benchmarks use).
pub fn profile_enabled() -> bool {
    enabled()
}

/// Takes (and resets) the totals: `(name, total ms, calls)`, sorted by name. Empty when the
/// timers are off.
pub fn profile_take() -> Vec<(&'static str, f64, u64)> {
    match table().lock() {
        Ok(mut m) => std::mem::take(&mut *m).into_iter().map(|(k, (s, n))| (k, s * 1e3, n)).collect(),
        Err(_) => Vec::new(),
    }
}

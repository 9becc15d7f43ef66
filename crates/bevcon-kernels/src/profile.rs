//! Opt-in per-op timers for the CPU kernels: set `BEVCON_KERNELS_PROFILE=1` (read once) and
//! every CustomOp `cpu_fwd` of this crate adds its wall time to a global table.

use std::collections::BTreeMap;
use std::sync::{Mutex, OnceLock};
use std::time::Instant;

fn enabled() -> bool {
    static ON: OnceLock<bool> = OnceLock::new();
    *ON.get_or_init(|| std::env::var("BEVCON_KERNELS_PROFILE").is_ok_and(|v| v != "0" && !v.is_empty()))
}

fn table() -> &'static Mutex<BTreeMap<&'static str, (f64, u64)>> {
    static T: OnceLock<Mutex<BTreeMap<&'static str, (f64, u64)>>> = OnceLock::new();
    T.get_or_init(|| Mutex::new(BTreeMap::new()))
}

/// Records the time from its creation to its drop under `name` (when profiling is on).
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
            let ms = t.elapsed().as_secs_f64() * 1e3;
            if let Ok(mut m) = table().lock() {
                let e = m.entry(self.name).or_insert((0.0, 0));
                e.0 += ms;
                e.1 += 1;
            }
        }
    }
}

/// Whether `BEVCON_KERNELS_PROFILE` turned the per-op timers on.
pub fn profile_enabled() -> bool {
    enabled()
}

/// Takes (and resets) the per-op totals: `(op name, total ms, calls)`, sorted by name.
/// Empty when profiling is off.
pub fn profile_take() -> Vec<(&'static str, f64, u64)> {
    match table().lock() {
        Ok(mut m) => std::mem::take(&mut *m).into_iter().map(|(k, (ms, n))| (k, ms, n)).collect(),
        Err(_) => Vec::new(),
    }
}

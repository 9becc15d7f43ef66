//! Opt-in per-module forward timers (off by default; the timing example turns them on).
//!
//! candle's CPU backend is eager, so the wall time around a module's forward is the time of
//! its forward ops. Backward time is not split per module (it runs in one `backward()` call).
//! Names nest by convention (`sca.deform_attn` is inside `encoder.sca`).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

static ENABLED: AtomicBool = AtomicBool::new(false);
static TIMES: Mutex<BTreeMap<&'static str, (Duration, usize)>> = Mutex::new(BTreeMap::new());

/// Turns the timers on or off (process-wide).
pub fn enable(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

/// Clears the accumulated times.
pub fn reset() {
    if let Ok(mut t) = TIMES.lock() {
        t.clear();
    }
}

/// `(name, total seconds, calls)` per timer, sorted by name.
pub fn report() -> Vec<(String, f64, usize)> {
    match TIMES.lock() {
        Ok(t) => t.iter().map(|(k, (d, n))| (k.to_string(), d.as_secs_f64(), *n)).collect(),
        Err(_) => Vec::new(),
    }
}

/// Runs `f`, adding its wall time to timer `name` when the timers are on.
pub fn timed<T, E>(name: &'static str, f: impl FnOnce() -> Result<T, E>) -> Result<T, E> {
    if !ENABLED.load(Ordering::Relaxed) {
        return f();
    }
    let t0 = Instant::now();
    let r = f();
    let dt = t0.elapsed();
    if let Ok(mut t) = TIMES.lock() {
        let e = t.entry(name).or_insert((Duration::ZERO, 0));
        e.0 += dt;
        e.1 += 1;
    }
    r
}

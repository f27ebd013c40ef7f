//! Fault injection for tests, in debug builds only. `point("mapping.worker")` panics when the
//! environment variable `CAIRN_FAULT` lists that point, as `name` (at once) or `name:ms` (once
//! the point has been reached for that many milliseconds, so that a test can let the service come
//! up first). `delay("mapping.scan")` sleeps each time it is reached when `CAIRN_DELAY` lists it
//! as `name:ms` (a slow consumer, for the lockstep test). Release builds compile both to nothing:
//! no input, file or message can trigger them in the field.

#[cfg(debug_assertions)]
pub fn point(name: &str) {
    use std::collections::HashMap;
    use std::sync::{Mutex, OnceLock};
    use std::time::{Duration, Instant};

    static ARMED: OnceLock<HashMap<String, Duration>> = OnceLock::new();
    static FIRST_REACHED: OnceLock<Mutex<HashMap<String, Instant>>> = OnceLock::new();
    let armed = ARMED.get_or_init(|| {
        let spec = std::env::var("CAIRN_FAULT").unwrap_or_default();
        spec.split(',')
            .filter(|p| !p.trim().is_empty())
            .map(|p| match p.trim().split_once(':') {
                Some((point, ms)) => (point.to_string(), Duration::from_millis(ms.parse().unwrap_or(0))),
                None => (p.trim().to_string(), Duration::ZERO),
            })
            .collect()
    });
    let Some(delay) = armed.get(name) else { return };
    let reached = FIRST_REACHED.get_or_init(Default::default);
    let first = match reached.lock() {
        Ok(mut map) => *map.entry(name.to_string()).or_insert_with(Instant::now),
        Err(_) => Instant::now(),
    };
    if first.elapsed() >= *delay {
        // The panic is the fault under test.
        #[allow(clippy::panic)]
        {
            panic!("fault injected at {name} (CAIRN_FAULT)");
        }
    }
}

#[cfg(not(debug_assertions))]
#[inline(always)]
pub fn point(_name: &str) {}

#[cfg(debug_assertions)]
pub fn delay(name: &str) {
    use std::collections::HashMap;
    use std::sync::OnceLock;
    use std::time::Duration;

    static ARMED: OnceLock<HashMap<String, Duration>> = OnceLock::new();
    let armed = ARMED.get_or_init(|| {
        let spec = std::env::var("CAIRN_DELAY").unwrap_or_default();
        spec.split(',')
            .filter_map(|p| p.trim().split_once(':'))
            .filter_map(|(point, ms)| Some((point.to_string(), Duration::from_millis(ms.parse().ok()?))))
            .collect()
    });
    if let Some(pause) = armed.get(name) {
        std::thread::sleep(*pause);
    }
}

#[cfg(not(debug_assertions))]
#[inline(always)]
pub fn delay(_name: &str) {}

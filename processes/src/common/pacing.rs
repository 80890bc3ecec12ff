//! Keeping a rate: a frame source (the file camera, `gatelight bench ipc`'s publisher)
//! fills each frame's loan a little ahead of its moment and sleeps until then.

use std::time::{Duration, Instant};

/// How long before its moment a frame is written into its loan: half a period, at most
/// 5 ms.
pub fn fill_lead(period: Duration) -> Duration {
    (period / 2).min(Duration::from_millis(5))
}

pub fn sleep_until(when: Instant) {
    if let Some(wait) = when.checked_duration_since(Instant::now()) {
        std::thread::sleep(wait);
    }
}

//! Misbehaving stages for the supervisor's tests, as dora-rs tests its daemon with
//! misbehaving nodes. Compiled only with the `fault-injection` feature, which the tests
//! turn on: a binary built for flight has no such code, so a stray variable on the drone
//! changes nothing.

use std::time::Duration;

/// A misbehaviour injected by `GATELIGHT_FAULT=STAGE:crash|hang:AFTER_MS`,
/// `STAGE:slow:MS` (every wake-up takes that much longer), `STAGE:slow-start:MS` (the
/// stage opens that much later, each time it starts) or `STAGE:leak:KIB` (every wake-up
/// keeps that much memory for good) for the supervisor's and the soak's tests,
/// as dora-rs tests its daemon with misbehaving nodes.
#[derive(Debug, Clone, Copy)]
pub struct Fault {
    kind: FaultKind,
    /// Milliseconds (crash, hang, slow) or KiB (leak).
    amount: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum FaultKind {
    Crash,
    Hang,
    Slow,
    SlowStart,
    Leak,
}

impl Fault {
    pub fn from_env(stage: &str) -> Option<Self> {
        let spec = std::env::var("GATELIGHT_FAULT").ok()?;
        let mut parts = spec.split(':');
        let (name, kind, amount) = (parts.next()?, parts.next()?, parts.next()?);
        if name != stage {
            return None;
        }
        let kind = match kind {
            "crash" => FaultKind::Crash,
            "hang" => FaultKind::Hang,
            "slow" => FaultKind::Slow,
            "slow-start" => FaultKind::SlowStart,
            "leak" => FaultKind::Leak,
            _ => return None,
        };
        Some(Self {
            kind,
            amount: amount.parse().ok()?,
        })
    }

    /// Sleeps before the stage opens, for `slow-start`.
    pub fn delay_start(self) {
        if self.kind == FaultKind::SlowStart {
            std::thread::sleep(Duration::from_millis(self.amount));
        }
    }

    pub fn strike(self, since: std::time::Instant) {
        let ms = Duration::from_millis(self.amount);
        match self.kind {
            FaultKind::SlowStart => return,
            FaultKind::Slow => return std::thread::sleep(ms),
            FaultKind::Leak => {
                // Written, so that the pages are resident.
                std::mem::forget(vec![1u8; self.amount as usize * 1024]);
                return;
            }
            FaultKind::Crash | FaultKind::Hang if since.elapsed() < ms => return,
            FaultKind::Crash | FaultKind::Hang => {}
        }
        tracing::warn!("injected fault: {:?}", self.kind);
        if self.kind == FaultKind::Hang {
            loop {
                std::thread::sleep(Duration::from_secs(3600));
            }
        }
        std::process::abort();
    }
}

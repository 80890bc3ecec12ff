//! Misbehaving stages for the supervisor's tests, as dora-rs tests its daemon with
//! misbehaving nodes. Compiled only with the `fault-injection` feature, which the tests
//! turn on: a binary built for flight has no such code, so a stray variable on the drone
//! changes nothing.

use std::time::Duration;

/// A misbehaviour injected by `GATELIGHT_FAULT=STAGE:crash|hang:AFTER_MS` or
/// `STAGE:slow:MS` (every wake-up takes that much longer) for the supervisor's tests, as
/// dora-rs tests its daemon with misbehaving nodes.
#[derive(Debug, Clone, Copy)]
pub struct Fault {
    kind: FaultKind,
    after: Duration,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum FaultKind {
    Crash,
    Hang,
    Slow,
}

impl Fault {
    pub fn from_env(stage: &str) -> Option<Self> {
        let spec = std::env::var("GATELIGHT_FAULT").ok()?;
        let mut parts = spec.split(':');
        let (name, kind, ms) = (parts.next()?, parts.next()?, parts.next()?);
        if name != stage {
            return None;
        }
        let after = Duration::from_millis(ms.parse().ok()?);
        let kind = match kind {
            "crash" => FaultKind::Crash,
            "hang" => FaultKind::Hang,
            "slow" => FaultKind::Slow,
            _ => return None,
        };
        Some(Self { kind, after })
    }

    pub fn strike(self, since: std::time::Instant) {
        if self.kind == FaultKind::Slow {
            std::thread::sleep(self.after);
            return;
        }
        if since.elapsed() < self.after {
            return;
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

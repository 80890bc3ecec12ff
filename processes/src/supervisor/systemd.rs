//! Telling systemd how the supervisor is doing (sd_notify): READY=1 once every stage is
//! ready, WATCHDOG=1 from the supervisor's loop at half the unit's `WatchdogSec` (so a
//! supervisor that hangs is killed and restarted by systemd), a STATUS= line, and
//! STOPPING=1 on the way out. Outside systemd (no NOTIFY_SOCKET) all of it does nothing.

use std::time::{Duration, Instant};

use sd_notify::NotifyState;

pub struct Notifier {
    watchdog: Option<Duration>,
    last_ping: Instant,
}

impl Notifier {
    pub fn from_env() -> Self {
        let watchdog = sd_notify::watchdog_enabled();
        if let Some(w) = watchdog {
            tracing::info!("systemd watchdog every {} ms", w.as_millis());
        }
        Self {
            watchdog,
            last_ping: Instant::now(),
        }
    }

    pub fn ready(&mut self, status: &str) {
        send(&[NotifyState::Ready, NotifyState::Status(status)]);
        self.ping();
    }

    /// Called from the supervisor's loop: pets the watchdog when half its period is over.
    pub fn tick(&mut self) {
        if let Some(w) = self.watchdog
            && self.last_ping.elapsed() >= w / 2
        {
            self.ping();
        }
    }

    pub fn status(&self, status: &str) {
        send(&[NotifyState::Status(status)]);
    }

    pub fn stopping(&self) {
        send(&[NotifyState::Stopping]);
    }

    fn ping(&mut self) {
        if self.watchdog.is_some() {
            send(&[NotifyState::Watchdog]);
        }
        self.last_ping = Instant::now();
    }
}

fn send(state: &[NotifyState]) {
    if let Err(e) = sd_notify::notify(state) {
        tracing::warn!("telling systemd (NOTIFY_SOCKET): {e}");
    }
}

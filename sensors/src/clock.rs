//! The autopilot's clock on the companion's (docs/SENSORS.md, "Clocks"). The offset is
//! `remote - local`, estimated two ways:
//!
//! - TIMESYNC round trips (preferred): the companion sends its time `ts1`, the autopilot
//!   answers with its own `tc1`; with the reply's arrival `t2`, the offset is
//!   `tc1 - (ts1 + t2) / 2`, exact when both legs take as long. Of a window of round
//!   trips the one with the shortest round trip is kept (NTP's clock filter): a leg that
//!   waited in a queue makes its round trip long and is passed over.
//! - Arrival (fallback, for an autopilot that does not answer TIMESYNC): each stamped
//!   message arrives after it was stamped, so `stamp - arrival` is the offset less the
//!   message's delay; its largest value in a window is the offset less the smallest
//!   delay, late by that delay (a serial link's transfer time of one message).
//!
//! A reboot of the autopilot restarts its clock: an estimate that jumps by more than
//! [`JUMP_NS`] drops the window and starts again.

use std::collections::VecDeque;

/// An offset change beyond which the remote clock is taken to have restarted.
pub const JUMP_NS: u64 = 1_000_000_000;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    Timesync,
    Arrival,
}

/// Where the alignment stands.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockReport {
    pub method: Method,
    /// `remote - local`, ns.
    pub offset_ns: i64,
    /// Root mean square of the window's offsets about the estimate, ns.
    pub jitter_ns: u64,
    /// The round trip of the sample kept (TIMESYNC only), ns.
    pub round_trip_ns: Option<u64>,
    pub samples: usize,
    /// Restarts of the remote clock seen.
    pub jumps: u64,
}

#[derive(Debug, Clone, Copy)]
struct RoundTrip {
    offset_ns: i64,
    round_trip_ns: u64,
}

/// The offset between one remote clock and the local one.
#[derive(Debug, Clone)]
pub struct ClockSync {
    round_trips: VecDeque<RoundTrip>,
    arrivals: VecDeque<i64>,
    window: usize,
    jumps: u64,
}

impl ClockSync {
    /// Keeps the last `window` round trips and the last `4 * window` arrivals.
    pub fn new(window: usize) -> Self {
        Self {
            round_trips: VecDeque::new(),
            arrivals: VecDeque::new(),
            window: window.max(1),
            jumps: 0,
        }
    }

    /// A TIMESYNC reply: the local time the request left (`sent_ns`), the autopilot's
    /// time in the reply (`remote_ns`) and the local time the reply arrived. Returns
    /// false for a reply that cannot be ours (it came back before it left).
    pub fn round_trip(&mut self, sent_ns: u64, remote_ns: u64, received_ns: u64) -> bool {
        if received_ns < sent_ns {
            return false;
        }
        let round_trip_ns = received_ns - sent_ns;
        let midpoint = sent_ns as i128 + round_trip_ns as i128 / 2;
        let offset_ns = (remote_ns as i128 - midpoint) as i64;
        if let Some(now) = self.timesync_offset()
            && now.abs_diff(offset_ns) > JUMP_NS
        {
            self.restart();
        }
        self.round_trips.push_back(RoundTrip {
            offset_ns,
            round_trip_ns,
        });
        if self.round_trips.len() > self.window {
            self.round_trips.pop_front();
        }
        true
    }

    /// A message stamped `remote_ns` by the autopilot arrived at `received_ns`.
    pub fn arrival(&mut self, remote_ns: u64, received_ns: u64) {
        let lag = (remote_ns as i128 - received_ns as i128) as i64;
        if let Some(now) = self.arrival_offset()
            && now.abs_diff(lag) > JUMP_NS
        {
            self.restart();
        }
        self.arrivals.push_back(lag);
        if self.arrivals.len() > 4 * self.window {
            self.arrivals.pop_front();
        }
    }

    fn restart(&mut self) {
        self.round_trips.clear();
        self.arrivals.clear();
        self.jumps += 1;
    }

    fn best_round_trip(&self) -> Option<RoundTrip> {
        self.round_trips
            .iter()
            .copied()
            .min_by_key(|r| r.round_trip_ns)
    }

    fn timesync_offset(&self) -> Option<i64> {
        self.best_round_trip().map(|r| r.offset_ns)
    }

    fn arrival_offset(&self) -> Option<i64> {
        self.arrivals.iter().copied().max()
    }

    /// `remote - local` by the best method at hand.
    pub fn offset_ns(&self) -> Option<i64> {
        self.timesync_offset().or_else(|| self.arrival_offset())
    }

    /// A remote time on the local clock.
    pub fn to_local(&self, remote_ns: u64) -> Option<u64> {
        let local = remote_ns as i128 - self.offset_ns()? as i128;
        u64::try_from(local).ok()
    }

    pub fn report(&self) -> Option<ClockReport> {
        let rms = |offsets: &mut dyn Iterator<Item = i64>, at: i64| {
            let (mut sum, mut n) = (0.0, 0usize);
            for o in offsets {
                let d = (o - at) as f64;
                sum += d * d;
                n += 1;
            }
            (sum / n.max(1) as f64).sqrt() as u64
        };
        if let Some(best) = self.best_round_trip() {
            return Some(ClockReport {
                method: Method::Timesync,
                offset_ns: best.offset_ns,
                jitter_ns: rms(
                    &mut self.round_trips.iter().map(|r| r.offset_ns),
                    best.offset_ns,
                ),
                round_trip_ns: Some(best.round_trip_ns),
                samples: self.round_trips.len(),
                jumps: self.jumps,
            });
        }
        let offset = self.arrival_offset()?;
        Some(ClockReport {
            method: Method::Arrival,
            offset_ns: offset,
            jitter_ns: rms(&mut self.arrivals.iter().copied(), offset),
            round_trip_ns: None,
            samples: self.arrivals.len(),
            jumps: self.jumps,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const OFFSET: i64 = 5_000_000_000;

    #[test]
    fn the_shortest_round_trip_gives_the_offset() {
        let mut c = ClockSync::new(8);
        // Symmetric 1 ms legs: exact. A request that waited 30 ms on the way out: off by
        // 15 ms, and passed over.
        c.round_trip(
            1_000_000,
            (1_000_000 + OFFSET + 1_000_000) as u64,
            3_000_000,
        );
        c.round_trip(
            10_000_000,
            (10_000_000 + OFFSET + 31_000_000) as u64,
            42_000_000,
        );
        let r = c.report().unwrap();
        assert_eq!(r.method, Method::Timesync);
        assert_eq!(r.offset_ns, OFFSET);
        assert_eq!(r.round_trip_ns, Some(2_000_000));
        assert_eq!(r.jitter_ns, 10_606_601, "rms of 0 and 15 ms");
        assert_eq!(c.to_local((7_000_000 + OFFSET) as u64), Some(7_000_000));
        assert!(!c.round_trip(5, 6, 4), "a reply before its request");
    }

    #[test]
    fn without_timesync_the_least_delayed_arrival_gives_the_offset() {
        let mut c = ClockSync::new(4);
        for (i, delay) in [3_000_000u64, 800_000, 5_000_000].iter().enumerate() {
            let stamped = 1_000_000_000 + i as u64 * 10_000_000;
            c.arrival((stamped as i64 + OFFSET) as u64, stamped + delay);
        }
        let r = c.report().unwrap();
        assert_eq!(r.method, Method::Arrival);
        assert_eq!(r.offset_ns, OFFSET - 800_000);
        assert_eq!(r.round_trip_ns, None);
    }

    #[test]
    fn a_rebooted_autopilot_restarts_the_estimate() {
        let mut c = ClockSync::new(8);
        c.round_trip(0, (OFFSET + 1_000) as u64, 2_000);
        // The autopilot rebooted: its clock is near zero again.
        c.round_trip(60_000_000_000, 3_000_000 + 500, 60_000_001_000);
        let r = c.report().unwrap();
        assert_eq!(r.jumps, 1);
        assert_eq!(r.samples, 1);
        assert_eq!(r.offset_ns, 3_000_000 - 60_000_000_000);
    }

    #[test]
    fn nothing_known_says_nothing() {
        let c = ClockSync::new(8);
        assert_eq!(c.offset_ns(), None);
        assert_eq!(c.report(), None);
        assert_eq!(c.to_local(10), None);
    }
}

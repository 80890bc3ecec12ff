//! A fixed-bucket latency histogram: recording never allocates, percentiles are read off
//! the buckets (after copper-rs's monitors).

/// Buckets of 1 µs up to 1 ms, then 10 µs up to 10 ms, then 1 ms up to 1 s; beyond,
/// the last bucket. Percentiles are the upper edge of their bucket (at most 1 % high
/// where latency matters).
const FINE: usize = 1000;
const MID: usize = 900;
const COARSE: usize = 990;
pub const BUCKETS: usize = FINE + MID + COARSE + 1;

#[derive(Clone)]
pub struct Histogram {
    counts: Box<[u64; BUCKETS]>,
    total: u64,
    max_ns: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

impl std::fmt::Debug for Histogram {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Histogram(n={}, p50={}ns, p99={}ns, max={}ns)",
            self.total,
            self.percentile_ns(0.5),
            self.percentile_ns(0.99),
            self.max_ns
        )
    }
}

fn bucket(ns: u64) -> usize {
    let us = ns / 1000;
    if us < FINE as u64 {
        us as usize
    } else if us < 10_000 {
        FINE + ((us - 1000) / 10) as usize
    } else if us < 1_000_000 {
        FINE + MID + ((us - 10_000) / 1000) as usize
    } else {
        BUCKETS - 1
    }
}

/// The upper edge of bucket `b`, ns.
fn edge(b: usize) -> u64 {
    if b < FINE {
        (b as u64 + 1) * 1000
    } else if b < FINE + MID {
        (1000 + (b - FINE) as u64 * 10 + 10) * 1000
    } else if b < BUCKETS - 1 {
        (10_000 + (b - FINE - MID) as u64 * 1000 + 1000) * 1000
    } else {
        u64::MAX
    }
}

impl Histogram {
    /// The only allocation: the buckets, once.
    pub fn new() -> Self {
        Self {
            counts: Box::new([0; BUCKETS]),
            total: 0,
            max_ns: 0,
        }
    }

    pub fn record(&mut self, ns: u64) {
        self.counts[bucket(ns)] += 1;
        self.total += 1;
        self.max_ns = self.max_ns.max(ns);
    }

    pub fn count(&self) -> u64 {
        self.total
    }

    pub fn max_ns(&self) -> u64 {
        self.max_ns
    }

    /// The `q` quantile (0..=1), as the upper edge of its bucket capped at the maximum;
    /// 0 when empty.
    pub fn percentile_ns(&self, q: f64) -> u64 {
        if self.total == 0 {
            return 0;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.total as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (b, c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return edge(b).min(self.max_ns);
            }
        }
        self.max_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_a_known_spread() {
        let mut h = Histogram::new();
        for us in 1..=100u64 {
            h.record(us * 1000 - 1);
        }
        assert_eq!(h.count(), 100);
        // The 50th value is 49.999 µs: bucket 49, upper edge 50 µs.
        assert_eq!(h.percentile_ns(0.5), 50_000);
        assert_eq!(h.percentile_ns(0.99), 99_000);
        assert_eq!(h.percentile_ns(1.0), 99_999);
        assert_eq!(h.max_ns(), 99_999);
    }

    #[test]
    fn coarse_buckets_and_the_overflow_bucket() {
        let mut h = Histogram::new();
        // 5.4321 ms: its bucket's edge is 5.44 ms, capped at the maximum seen.
        h.record(5_432_100);
        assert_eq!(h.percentile_ns(0.5), 5_432_100);
        h.record(250_000_000); // 250 ms
        assert_eq!(h.percentile_ns(0.5), 5_440_000);
        h.record(3_000_000_000); // 3 s: the last bucket
        assert_eq!(h.percentile_ns(1.0), 3_000_000_000);
        assert_eq!(h.percentile_ns(0.6), 251_000_000);
        assert_eq!(h.count(), 3);
        assert_eq!(Histogram::new().percentile_ns(0.5), 0);
    }

    #[test]
    fn every_bucket_edge_is_above_its_values() {
        for ns in [
            0,
            999,
            1000,
            999_999,
            1_000_000,
            9_999_999,
            10_000_000,
            999_999_999,
        ] {
            assert!(edge(bucket(ns)) > ns, "{ns}");
        }
    }
}

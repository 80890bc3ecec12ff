//! The rehearsal memory: a reservoir (Vitter's Algorithm R) with the global counter of
//! the DER authors' implementation (docs/STUDY.md, "Methods").

use rand::Rng;
use rand::SeedableRng;
use rand::seq::index;
use rand_chacha::ChaCha8Rng;

/// What happened to an offered item.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Offer {
    Stored { slot: usize },
    Rejected,
}

/// A fixed-capacity uniform sample of everything ever offered.
#[derive(Debug, Clone)]
pub struct Reservoir<T> {
    capacity: usize,
    /// Items offered so far, accepted or not; never reset between tasks.
    seen: u64,
    items: Vec<T>,
    rng: ChaCha8Rng,
}

impl<T> Reservoir<T> {
    pub fn new(capacity: usize, seed: u64) -> Self {
        Self {
            capacity,
            seen: 0,
            items: Vec::with_capacity(capacity),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x0E5E_4F01_4B0F),
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Items offered so far.
    pub fn seen(&self) -> u64 {
        self.seen
    }

    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    pub fn items(&self) -> &[T] {
        &self.items
    }

    /// Algorithm R: while `seen < capacity` the item takes slot `seen`; after that it
    /// replaces slot `j`, `j` uniform in `0..=seen`, when `j < capacity`.
    pub fn offer(&mut self, item: T) -> Offer {
        let n = self.seen;
        self.seen += 1;
        if (n as usize) < self.capacity {
            self.items.push(item);
            return Offer::Stored { slot: n as usize };
        }
        let j = self.rng.random_range(0..=n);
        if (j as usize) < self.capacity {
            self.items[j as usize] = item;
            Offer::Stored { slot: j as usize }
        } else {
            Offer::Rejected
        }
    }

    /// Keeps the newest `capacity` items instead of a sample of all: the item replaces the
    /// oldest (slot `seen % capacity`), so the slots hold a sliding window of the stream.
    pub fn offer_newest(&mut self, item: T) -> Offer {
        let slot = (self.seen % self.capacity.max(1) as u64) as usize;
        self.seen += 1;
        if self.capacity == 0 {
            return Offer::Rejected;
        }
        if self.items.len() < self.capacity {
            self.items.push(item);
        } else {
            self.items[slot] = item;
        }
        Offer::Stored { slot }
    }

    /// Everything that decides the reservoir's future: counter, items and generator.
    pub fn parts(&self) -> (u64, &[T], RngState) {
        (self.seen, &self.items, RngState::of(&self.rng))
    }

    /// A reservoir continuing exactly where the one that gave these parts stood.
    pub fn from_parts(
        capacity: usize,
        seen: u64,
        items: Vec<T>,
        rng: &RngState,
    ) -> Result<Self, String> {
        if items.len() > capacity || items.len() as u64 != seen.min(capacity as u64) {
            return Err(format!(
                "{} items for capacity {capacity} after {seen} offers",
                items.len()
            ));
        }
        Ok(Self {
            capacity,
            seen,
            items,
            rng: rng.restore()?,
        })
    }

    /// `k` distinct slots, uniform without replacement, clamped to the filled part.
    pub fn sample(&mut self, k: usize) -> Vec<usize> {
        let k = k.min(self.items.len());
        index::sample(&mut self.rng, self.items.len(), k).into_vec()
    }
}

/// A ChaCha generator's position: seed, stream and word position.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RngState {
    pub seed: [u8; 32],
    pub stream: u64,
    /// As a decimal string: JSON numbers do not hold 128 bits everywhere.
    pub word_pos: String,
}

impl RngState {
    pub fn of(rng: &ChaCha8Rng) -> Self {
        Self {
            seed: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    pub fn restore(&self) -> Result<ChaCha8Rng, String> {
        let pos: u128 = self
            .word_pos
            .parse()
            .map_err(|e| format!("word position `{}`: {e}", self.word_pos))?;
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(pos);
        Ok(rng)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reservoir_rebuilt_from_its_parts_continues_identically() {
        let mut a = Reservoir::new(5, 3);
        for i in 0..40 {
            a.offer(i);
        }
        let (seen, items, rng) = a.parts();
        let mut b = Reservoir::from_parts(5, seen, items.to_vec(), &rng).unwrap();
        for i in 40..80 {
            assert_eq!(a.offer(i), b.offer(i));
        }
        assert_eq!(a.sample(3), b.sample(3));
        assert_eq!(a.items(), b.items());
        assert!(Reservoir::from_parts(5, 2, vec![1, 2, 3], &rng).is_err());
    }

    #[test]
    fn offering_the_newest_keeps_a_sliding_window_that_resumes_from_its_parts() {
        let mut r = Reservoir::new(4, 1);
        for i in 0..10 {
            assert_eq!(r.offer_newest(i), Offer::Stored { slot: i % 4 });
        }
        let mut kept = r.items().to_vec();
        kept.sort();
        assert_eq!(kept, [6, 7, 8, 9]);
        assert_eq!(r.seen(), 10);
        let (seen, items, rng) = r.parts();
        let mut back = Reservoir::from_parts(4, seen, items.to_vec(), &rng).unwrap();
        for i in 10..13 {
            assert_eq!(r.offer_newest(i), back.offer_newest(i));
        }
        assert_eq!(back.items(), r.items());
        let mut kept = back.items().to_vec();
        kept.sort();
        assert_eq!(kept, [9, 10, 11, 12]);
        assert_eq!(Reservoir::new(0, 1).offer_newest(1), Offer::Rejected);
    }

    #[test]
    fn the_first_offers_fill_slots_in_order() {
        let mut r = Reservoir::new(4, 1);
        for i in 0..4 {
            assert_eq!(r.offer(i), Offer::Stored { slot: i });
        }
        assert_eq!(r.items(), &[0, 1, 2, 3]);
        assert_eq!(r.len(), 4);
    }

    #[test]
    fn the_counter_counts_rejected_offers_and_the_buffer_holds_min_n_m() {
        let mut r = Reservoir::new(5, 2);
        let mut rejected = 0;
        for i in 0..100 {
            if r.offer(i) == Offer::Rejected {
                rejected += 1;
            }
            assert_eq!(r.len(), (i + 1).min(5));
        }
        assert_eq!(r.seen(), 100);
        assert!(rejected > 0 && rejected < 95, "{rejected} rejected");
    }

    /// Over many seeds each of N = 20 items is kept with frequency M / N = 0.1. With
    /// 4,000 trials one item's frequency has a standard deviation of
    /// sqrt(0.1 * 0.9 / 4000) = 0.0047; the tolerance 0.025 is 5.3 of them, so the test
    /// fails by chance with a probability below 1e-5 across all 20 items.
    const TOLERANCE: f64 = 0.025;

    fn keep_frequencies(offer: impl Fn(&mut Reservoir<usize>, usize)) -> Vec<f64> {
        let (m, n, trials) = (2, 20, 4000);
        let mut kept = vec![0usize; n];
        for seed in 0..trials {
            let mut r = Reservoir::new(m, seed);
            for i in 0..n {
                offer(&mut r, i);
            }
            for &i in r.items() {
                kept[i] += 1;
            }
        }
        kept.iter().map(|&k| k as f64 / trials as f64).collect()
    }

    #[test]
    fn every_item_is_kept_with_frequency_m_over_n() {
        for (i, f) in keep_frequencies(|r, i| {
            r.offer(i);
        })
        .iter()
        .enumerate()
        {
            assert!(
                (f - 0.1).abs() < TOLERANCE,
                "item {i} kept with frequency {f}"
            );
        }
    }

    /// Drawing `j` from `0..n` instead of `0..=n` (the classic off-by-one) keeps the
    /// first items with frequency (M - 1) / (N - 1) = 0.053 instead of 0.1; the same
    /// check catches it.
    #[test]
    fn the_off_by_one_draw_breaks_uniformity_and_is_caught() {
        let freq = keep_frequencies(|r, i| {
            let n = r.seen;
            r.seen += 1;
            if (n as usize) < r.capacity {
                r.items.push(i);
            } else {
                let j = r.rng.random_range(0..n.max(1));
                if (j as usize) < r.capacity {
                    r.items[j as usize] = i;
                }
            }
        });
        assert!(
            freq.iter().any(|f| (f - 0.1).abs() >= TOLERANCE),
            "the off-by-one reservoir looked uniform: {freq:?}"
        );
    }

    #[test]
    fn a_draw_has_no_duplicates_and_is_clamped_to_the_filled_part() {
        let mut r = Reservoir::new(50, 3);
        for i in 0..7 {
            r.offer(i);
        }
        let s = r.sample(32);
        assert_eq!(s.len(), 7);
        let mut sorted = s.clone();
        sorted.sort();
        sorted.dedup();
        assert_eq!(sorted.len(), 7);
        for i in 0..40 {
            r.offer(i);
        }
        for _ in 0..100 {
            let mut s = r.sample(20);
            assert_eq!(s.len(), 20);
            assert!(s.iter().all(|&i| i < r.len()));
            s.sort();
            s.dedup();
            assert_eq!(s.len(), 20);
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_buffer() {
        let fill = |seed| {
            let mut r = Reservoir::new(8, seed);
            for i in 0..100 {
                r.offer(i);
            }
            (r.items().to_vec(), r.sample(4))
        };
        assert_eq!(fill(9), fill(9));
        assert_ne!(fill(9), fill(10));
    }
}

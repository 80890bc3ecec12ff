//! A detector's errors at stated rates, laid over a frame's detections: the centre off
//! by Gaussian pixels, the distance off by Gaussian metres, each detection missed with
//! a probability, and false detections at a rate a frame, anywhere in the image. With a perfect detector (the recording's labels)
//! underneath it shows how the map degrades with each kind of error (`gatelight map
//! --detector oracle --noise-...`). Seeded: the same seed gives the same detections.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::grid::{Detection, GridSpec};

/// The rates; zero everywhere is the detector as it is.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct NoiseRates {
    /// Standard deviation of the centre, model-input pixels, on u and v alike.
    pub centre_px: f64,
    /// Standard deviation of the distance, metres.
    pub distance_m: f64,
    /// Probability that a detection is missed (dropped), each independently.
    pub miss_rate: f64,
    /// False detections a frame on average (Poisson).
    pub false_per_frame: f64,
}

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("detection noise {key}: {why}")]
pub struct NoiseError {
    pub key: &'static str,
    pub why: &'static str,
}

impl NoiseRates {
    pub fn validate(&self) -> Result<(), NoiseError> {
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        for (key, v) in [
            ("centre_px", self.centre_px),
            ("distance_m", self.distance_m),
            ("miss_rate", self.miss_rate),
            ("false_per_frame", self.false_per_frame),
        ] {
            if !ok(v) {
                return Err(NoiseError {
                    key,
                    why: "must be a finite number, 0 or more",
                });
            }
        }
        if self.miss_rate > 1.0 {
            return Err(NoiseError {
                key: "miss_rate",
                why: "must be at most 1",
            });
        }
        if self.false_per_frame > 100.0 {
            return Err(NoiseError {
                key: "false_per_frame",
                why: "must be at most 100",
            });
        }
        Ok(())
    }

    pub fn is_none(&self) -> bool {
        *self == Self::default()
    }
}

/// False detections lie this near or far, metres: the map's range window and a little
/// on each side.
const FALSE_RANGE_M: (f32, f32) = (0.5, 5.0);

pub struct DetectionNoise {
    rates: NoiseRates,
    rng: ChaCha8Rng,
}

impl DetectionNoise {
    pub fn new(rates: NoiseRates, seed: u64) -> Result<Self, NoiseError> {
        rates.validate()?;
        Ok(Self {
            rates,
            rng: ChaCha8Rng::seed_from_u64(seed),
        })
    }

    /// Drops the missed detections, perturbs the rest and adds the frame's false ones.
    pub fn apply(&mut self, cells: &mut Vec<Detection>, spec: &GridSpec) {
        let r = self.rates;
        // Drawn only when asked for, so that the other rates' draws stay as they were.
        if r.miss_rate > 0.0 {
            cells.retain(|_| self.rng.random::<f64>() >= r.miss_rate);
        }
        let (w, h) = (spec.width as f32, spec.height as f32);
        let gauss = |sd: f64, rng: &mut ChaCha8Rng| -> f32 {
            // A standard deviation of 0 adds nothing; validate() keeps it finite.
            Normal::new(0.0, sd).map_or(0.0, |n| n.sample(rng) as f32)
        };
        for c in cells.iter_mut() {
            if r.centre_px > 0.0 {
                c.u = (c.u + gauss(r.centre_px, &mut self.rng)).clamp(0.0, w - 1e-3);
                c.v = (c.v + gauss(r.centre_px, &mut self.rng)).clamp(0.0, h - 1e-3);
                c.col = ((c.u / spec.cell_width() as f32) as usize).min(spec.cols - 1);
                c.row = ((c.v / spec.cell_height() as f32) as usize).min(spec.rows - 1);
            }
            if r.distance_m > 0.0 {
                c.distance = (c.distance + gauss(r.distance_m, &mut self.rng)).max(0.05);
            }
        }
        for _ in 0..self.poisson(r.false_per_frame) {
            let (u, v) = (self.rng.random_range(0.0..w), self.rng.random_range(0.0..h));
            cells.push(Detection {
                row: ((v / spec.cell_height() as f32) as usize).min(spec.rows - 1),
                col: ((u / spec.cell_width() as f32) as usize).min(spec.cols - 1),
                confidence: self.rng.random_range(0.5..1.0),
                u,
                v,
                distance: self.rng.random_range(FALSE_RANGE_M.0..FALSE_RANGE_M.1),
                orientation: self
                    .rng
                    .random_range(-std::f32::consts::FRAC_PI_2..std::f32::consts::FRAC_PI_2),
            });
        }
    }

    /// Knuth's method: exact, and fast for the small means used here.
    fn poisson(&mut self, mean: f64) -> usize {
        if mean <= 0.0 {
            return 0;
        }
        let limit = (-mean).exp();
        let (mut k, mut p) = (0, self.rng.random::<f64>());
        while p > limit {
            k += 1;
            p *= self.rng.random::<f64>();
        }
        k
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cell() -> Detection {
        Detection {
            row: 5,
            col: 5,
            confidence: 1.0,
            u: 80.0,
            v: 60.0,
            distance: 3.0,
            orientation: 0.1,
        }
    }

    #[test]
    fn no_noise_leaves_the_detections_as_they_are() {
        let mut n = DetectionNoise::new(NoiseRates::default(), 1).unwrap();
        let mut cells = vec![cell()];
        n.apply(&mut cells, &GridSpec::default());
        assert_eq!(cells, vec![cell()]);
    }

    #[test]
    fn the_rates_are_what_was_asked_and_the_seed_repeats_them() {
        let rates = NoiseRates {
            centre_px: 2.0,
            distance_m: 0.5,
            miss_rate: 0.0,
            false_per_frame: 0.25,
        };
        let spec = GridSpec::default();
        let run = |seed| {
            let mut n = DetectionNoise::new(rates, seed).unwrap();
            (0..4000)
                .map(|_| {
                    let mut cells = vec![cell()];
                    n.apply(&mut cells, &spec);
                    cells
                })
                .collect::<Vec<_>>()
        };
        let frames = run(7);
        assert_eq!(frames, run(7));
        assert_ne!(frames, run(8));
        let sd = |f: fn(&Detection) -> f32, mean: f32| {
            let v: Vec<f32> = frames.iter().map(|c| f(&c[0]) - mean).collect();
            (v.iter().map(|x| x * x).sum::<f32>() / v.len() as f32).sqrt()
        };
        assert!((sd(|c| c.u, 80.0) - 2.0).abs() < 0.1);
        assert!((sd(|c| c.distance, 3.0) - 0.5).abs() < 0.03);
        let false_ones: usize = frames.iter().map(|c| c.len() - 1).sum();
        let rate = false_ones as f64 / frames.len() as f64;
        assert!((rate - 0.25).abs() < 0.03, "{rate}");
        for c in frames.iter().flatten() {
            assert!(c.row < spec.rows && c.col < spec.cols);
            assert!(c.u >= 0.0 && c.u < spec.width as f32);
        }
    }

    #[test]
    fn a_miss_rate_drops_that_share_of_the_detections_and_adds_none() {
        let rates = NoiseRates {
            miss_rate: 0.4,
            ..NoiseRates::default()
        };
        let spec = GridSpec::default();
        let mut n = DetectionNoise::new(rates, 3).unwrap();
        let mut kept = 0;
        for _ in 0..5000 {
            let mut cells = vec![cell(), cell()];
            n.apply(&mut cells, &spec);
            assert!(
                cells.iter().all(|c| *c == cell()),
                "kept ones are unchanged"
            );
            kept += cells.len();
        }
        let missed = 1.0 - kept as f64 / 10_000.0;
        assert!((missed - 0.4).abs() < 0.02, "{missed}");
        let all = NoiseRates {
            miss_rate: 1.0,
            ..NoiseRates::default()
        };
        let mut cells = vec![cell()];
        DetectionNoise::new(all, 3)
            .unwrap()
            .apply(&mut cells, &spec);
        assert!(cells.is_empty());
    }

    #[test]
    fn bad_rates_are_refused_by_name() {
        let bad = NoiseRates {
            distance_m: f64::NAN,
            ..NoiseRates::default()
        };
        assert_eq!(DetectionNoise::new(bad, 0).err().unwrap().key, "distance_m");
        let over = NoiseRates {
            miss_rate: 1.5,
            ..NoiseRates::default()
        };
        assert_eq!(DetectionNoise::new(over, 0).err().unwrap().key, "miss_rate");
    }
}

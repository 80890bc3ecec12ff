//! The camera sensor: light level scales the scene radiance before the sensor; the sensor
//! collects electrons with shot noise, adds read noise, applies analogue gain, gamma and
//! 8-bit quantisation. A dark frame is therefore both darker and noisier.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorModel {
    /// Electrons collected for a scene radiance of 1.0 at full light and fixed exposure.
    pub electrons_per_unit: f32,
    /// Full-well capacity: electrons at which a pixel clips.
    pub full_well: f32,
    /// Read noise, electrons (standard deviation).
    pub read_noise: f32,
    /// Analogue gain applied before the ADC.
    pub gain: f32,
    /// Display gamma of the camera's output (2.2 for sRGB-like).
    pub gamma: f32,
}

impl Default for SensorModel {
    fn default() -> Self {
        Self {
            electrons_per_unit: 1400.0,
            full_well: 2000.0,
            read_noise: 5.0,
            gain: 1.0,
            gamma: 2.2,
        }
    }
}

impl SensorModel {
    /// The 8-bit value of one channel for linear scene radiance `radiance` under light
    /// `level` (1.0 = 100 %).
    pub fn expose(&self, radiance: f32, level: f32, rng: &mut impl Rng) -> u8 {
        let mean = (radiance * level * self.electrons_per_unit).max(0.0);
        // Shot noise is Poisson; at these counts (tens and more) a normal with the same
        // variance is indistinguishable and far cheaper.
        let shot: f32 = StandardNormal.sample(rng);
        let read: f32 = StandardNormal.sample(rng);
        let electrons =
            (mean + shot * mean.sqrt() + read * self.read_noise).clamp(0.0, self.full_well);
        let signal = (electrons * self.gain / self.full_well).min(1.0);
        (signal.powf(1.0 / self.gamma) * 255.0 + 0.5) as u8
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn stats(level: f32) -> (f32, f32) {
        let s = SensorModel::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let v: Vec<f32> = (0..20000)
            .map(|_| s.expose(0.5, level, &mut rng) as f32)
            .collect();
        let mean = v.iter().sum::<f32>() / v.len() as f32;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / v.len() as f32;
        (mean, var.sqrt())
    }

    #[test]
    fn darker_light_is_darker_and_relatively_noisier() {
        let (m100, s100) = stats(1.0);
        let (m10, s10) = stats(0.1);
        assert!(m10 < 0.5 * m100, "{m10} vs {m100}");
        assert!(
            s10 / m10 > 1.5 * s100 / m100,
            "relative noise {} vs {}",
            s10 / m10,
            s100 / m100
        );
        assert!(s10 > 0.5, "dark frames must show noise: {s10}");
    }

    #[test]
    fn bright_things_clip_to_255() {
        let s = SensorModel::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        assert_eq!(s.expose(10.0, 1.0, &mut rng), 255);
        assert!(s.expose(0.0, 1.0, &mut rng) < 10);
    }
}

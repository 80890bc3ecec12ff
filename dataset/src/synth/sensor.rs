//! The camera sensor: the scene radiance reaching a pixel becomes electrons over the
//! exposure time (shot noise), plus dark current (hot pixels), read noise and row noise;
//! the analogue gain amplifies all of it before the ADC, white balance scales the
//! channels, bloom spreads what over-exposed pixels cannot hold, then gamma and 8-bit
//! quantisation. Longer exposures and higher gain in dim light therefore show as blur
//! and noise, as on a real camera.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::exposure::Shot;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorModel {
    /// Electrons per second of exposure for a scene radiance of 1.0.
    pub electrons_per_unit_s: f32,
    /// Full-well capacity: electrons at which a pixel clips.
    pub full_well: f32,
    /// Read noise, electrons (standard deviation).
    pub read_noise: f32,
    /// Row noise: one offset per row and frame, electrons (standard deviation).
    pub row_noise: f32,
    /// Share of pixels with a high dark current, and that current (electrons per
    /// second); the same pixels in every frame of a camera (the seed's).
    pub hot_pixel_share: f32,
    pub hot_pixel_current: f32,
    /// Display gamma of the camera's output (2.2 for sRGB-like).
    pub gamma: f32,
}

impl Default for SensorModel {
    fn default() -> Self {
        Self {
            electrons_per_unit_s: 0.6e6,
            full_well: 2000.0,
            read_noise: 5.0,
            row_noise: 1.5,
            hot_pixel_share: 3e-4,
            hot_pixel_current: 4e4,
            gamma: 2.2,
        }
    }
}

/// One frame's sensor readout in linear units of the full well (1.0 = clipped).
pub struct Readout<'a> {
    sensor: &'a SensorModel,
    shot: Shot,
    /// The camera's identity for its fixed pattern (hot pixels).
    camera_seed: u64,
}

impl<'a> Readout<'a> {
    pub fn new(sensor: &'a SensorModel, shot: Shot, camera_seed: u64) -> Self {
        Self {
            sensor,
            shot,
            camera_seed,
        }
    }

    /// The row offset of one row, electrons; drawn once per row.
    pub fn row_offset(&self, rng: &mut impl Rng) -> f32 {
        let z: f32 = StandardNormal.sample(rng);
        z * self.sensor.row_noise
    }

    /// The signal of one channel of pixel `index` for linear `radiance`, before bloom and
    /// clipping: electrons times gain and white balance, over the full well.
    pub fn signal(
        &self,
        radiance: f32,
        channel: usize,
        index: usize,
        row_offset: f32,
        rng: &mut impl Rng,
    ) -> f32 {
        let s = self.sensor;
        let mut mean = (radiance * s.electrons_per_unit_s * self.shot.exposure_s as f32).max(0.0);
        if s.hot_pixel_share > 0.0 {
            let h = splitmix(self.camera_seed ^ (index as u64).wrapping_mul(0x9E37_79B9));
            if ((h >> 40) as f32 / (1u64 << 24) as f32) < s.hot_pixel_share {
                let strength = 0.2 + 0.8 * ((h & 0xffff) as f32 / 65535.0);
                mean += s.hot_pixel_current * strength * self.shot.exposure_s as f32;
            }
        }
        // Shot noise is Poisson; at these counts (tens and more) a normal with the same
        // variance is indistinguishable and far cheaper.
        let shot: f32 = StandardNormal.sample(rng);
        let read: f32 = StandardNormal.sample(rng);
        let electrons =
            (mean + shot * mean.sqrt() + read * s.read_noise + row_offset).clamp(0.0, s.full_well);
        electrons * self.shot.gain * self.shot.white_balance[channel] / s.full_well
    }

    /// The 8-bit value of a linear signal.
    pub fn encode(&self, signal: f32) -> u8 {
        (signal.clamp(0.0, 1.0).powf(1.0 / self.sensor.gamma) * 255.0 + 0.5) as u8
    }
}

/// Spreads the part of each channel above 1.0 over its neighbourhood (three box blurs of
/// `radius` pixels, near a Gaussian), adding `strength` of it back: the glow around
/// lamps that the lens and sensor give.
pub fn bloom(signal: &mut [f32], width: usize, height: usize, radius: usize, strength: f32) {
    let mut excess: Vec<f32> = signal.iter().map(|&s| (s - 1.0).max(0.0)).collect();
    if excess.iter().all(|&e| e == 0.0) {
        return;
    }
    let mut scratch = vec![0.0f32; excess.len()];
    for _ in 0..3 {
        box_blur(&excess, &mut scratch, width, height, radius, true);
        box_blur(&scratch, &mut excess, width, height, radius, false);
    }
    for (s, e) in signal.iter_mut().zip(&excess) {
        *s += strength * e;
    }
}

/// One pass of a running-sum box blur over interleaved RGB, along rows or columns.
fn box_blur(src: &[f32], dst: &mut [f32], width: usize, height: usize, r: usize, rows: bool) {
    let (lines, len) = if rows {
        (height, width)
    } else {
        (width, height)
    };
    let at = |line: usize, i: usize| {
        if rows {
            (line * width + i) * 3
        } else {
            (i * width + line) * 3
        }
    };
    let norm = 1.0 / (2 * r + 1) as f32;
    for line in 0..lines {
        for c in 0..3 {
            let mut sum = 0.0f32;
            for i in 0..=r.min(len - 1) {
                sum += src[at(line, i) + c];
            }
            for i in 0..len {
                dst[at(line, i) + c] = sum * norm;
                if i + r + 1 < len {
                    sum += src[at(line, i + r + 1) + c];
                }
                if i >= r {
                    sum -= src[at(line, i - r) + c];
                }
            }
        }
    }
}

fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn shot(exposure_s: f64, gain: f32) -> Shot {
        Shot {
            exposure_s,
            gain,
            white_balance: [1.0; 3],
        }
    }

    fn stats(radiance: f32, shot: Shot) -> (f32, f32) {
        let s = SensorModel {
            hot_pixel_share: 0.0,
            ..SensorModel::default()
        };
        let r = Readout::new(&s, shot, 0);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let v: Vec<f32> = (0..20000)
            .map(|i| r.encode(r.signal(radiance, 0, i, 0.0, &mut rng)) as f32)
            .collect();
        let mean = v.iter().sum::<f32>() / v.len() as f32;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / v.len() as f32;
        (mean, var.sqrt())
    }

    #[test]
    fn fixed_exposure_dim_light_is_darker_and_relatively_noisier() {
        let (m100, s100) = stats(0.5, shot(0.0025, 1.0));
        let (m10, s10) = stats(0.05, shot(0.0025, 1.0));
        assert!(m10 < 0.5 * m100, "{m10} vs {m100}");
        assert!(
            s10 / m10 > 1.5 * s100 / m100,
            "{} vs {}",
            s10 / m10,
            s100 / m100
        );
        assert!(s10 > 0.5, "dark frames must show noise: {s10}");
    }

    #[test]
    fn gain_restores_brightness_but_not_the_noise() {
        let (bright, bright_sd) = stats(0.5, shot(0.0025, 1.0));
        let (gained, gained_sd) = stats(0.05, shot(0.0025, 10.0));
        assert!(
            (gained - bright).abs() < 0.1 * bright,
            "{gained} vs {bright}"
        );
        assert!(gained_sd > 2.0 * bright_sd, "{gained_sd} vs {bright_sd}");
    }

    #[test]
    fn bright_things_clip_and_hot_pixels_stay_put() {
        let s = SensorModel {
            hot_pixel_share: 0.01,
            ..SensorModel::default()
        };
        let long = Readout::new(&s, shot(0.012, 16.0), 7);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        assert_eq!(long.encode(long.signal(10.0, 0, 0, 0.0, &mut rng)), 255);
        let hot: Vec<usize> = (0..20000)
            .filter(|&i| long.signal(0.0, 0, i, 0.0, &mut rng) > 0.5)
            .collect();
        assert!(hot.len() > 100 && hot.len() < 400, "{}", hot.len());
        let again: Vec<usize> = (0..20000)
            .filter(|&i| long.signal(0.0, 0, i, 0.0, &mut rng) > 0.5)
            .collect();
        assert_eq!(hot, again, "hot pixels are the camera's, not the frame's");
        let short = Readout::new(&s, shot(0.0001, 1.0), 7);
        assert!(
            hot.iter()
                .all(|&i| short.signal(0.0, 0, i, 0.0, &mut rng) < 0.05)
        );
    }

    #[test]
    fn bloom_spreads_only_what_is_over_full() {
        let (w, h) = (41, 41);
        let mut s = vec![0.5f32; w * h * 3];
        let mut plain = s.clone();
        bloom(&mut plain, w, h, 3, 0.5);
        assert!(plain.iter().all(|&v| v == 0.5));
        let centre = (20 * w + 20) * 3;
        s[centre] = 50.0;
        bloom(&mut s, w, h, 3, 0.5);
        let near = (20 * w + 23) * 3;
        let far = (2 * w + 2) * 3;
        assert!(s[near] > 0.6 && s[far] == 0.5, "{} {}", s[near], s[far]);
        assert_eq!(s[near + 1], 0.5, "other channels untouched");
    }
}

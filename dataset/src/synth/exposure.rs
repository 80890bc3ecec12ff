//! The camera's exposure and white-balance control, as a machine-vision camera runs it.
//!
//! Auto-exposure meters each frame and moves the product of exposure time and gain
//! towards the value that brings the metered mean to its target, with a first-order lag
//! (a real controller takes a fraction of a second to settle after the light changes).
//! Exposure time rises first, up to its limit (and never beyond the frame period), then
//! the analogue gain, up to its own; a scene darker than both allow comes out dark.
//! Auto white balance scales the channels so that the metered scene averages grey (the
//! grey-world rule), with the same kind of lag.

use serde::{Deserialize, Serialize};

/// How exposure is set.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Exposure {
    /// The same exposure time and gain for every frame.
    Fixed {
        exposure_s: f64,
        gain: f32,
    },
    Auto(AutoExposure),
}

/// Fixed exposure's default time at night.
pub const FIXED_EXPOSURE_S: f64 = 0.0025;

impl Default for Exposure {
    fn default() -> Self {
        Exposure::Auto(AutoExposure::default())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AutoExposure {
    /// The metered mean the controller holds, as a share of the full well (linear; 0.18
    /// is mid-grey, about 117 of 255 after gamma 2.2).
    pub target: f32,
    pub min_exposure_s: f64,
    /// The longest exposure (racing cameras cap it to bound motion blur).
    pub max_exposure_s: f64,
    pub max_gain: f32,
    /// The controller's time constant.
    pub time_constant_s: f64,
}

impl Default for AutoExposure {
    fn default() -> Self {
        Self {
            target: 0.18,
            min_exposure_s: 50e-6,
            max_exposure_s: 0.005,
            max_gain: 8.0,
            time_constant_s: 0.25,
        }
    }
}

/// How the channels are balanced.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "kebab-case", deny_unknown_fields)]
pub enum WhiteBalance {
    /// Unit gains: the scene's colour cast stays.
    Fixed,
    /// Grey world with a lag; each channel's gain within `[1 / max_gain, max_gain]`.
    Auto { time_constant_s: f64, max_gain: f32 },
}

impl Default for WhiteBalance {
    fn default() -> Self {
        WhiteBalance::Auto {
            time_constant_s: 0.5,
            max_gain: 2.5,
        }
    }
}

/// What the camera metered in one frame: mean linear radiance reaching the sensor per
/// channel (lamps and other over-bright spots left out, as a real meter's histogram
/// does).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Metering {
    pub mean_rgb: [f32; 3],
}

impl Metering {
    pub fn luminance(&self) -> f32 {
        let [r, g, b] = self.mean_rgb;
        0.2126 * r + 0.7152 * g + 0.0722 * b
    }

    /// The mean of `samples` (linear RGB) after leaving out the brightest `clip_share`
    /// by luminance.
    pub fn from_samples(samples: &mut [[f32; 3]], clip_share: f32) -> Self {
        let lum = |c: &[f32; 3]| 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2];
        samples.sort_by(|a, b| lum(a).total_cmp(&lum(b)));
        let keep = ((samples.len() as f32 * (1.0 - clip_share)).ceil() as usize).min(samples.len());
        let mut sum = [0.0f64; 3];
        for s in &samples[..keep] {
            for c in 0..3 {
                sum[c] += s[c] as f64;
            }
        }
        let n = keep.max(1) as f64;
        Self {
            mean_rgb: sum.map(|s| (s / n) as f32),
        }
    }
}

/// The settings a frame was taken with.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Shot {
    pub exposure_s: f64,
    pub gain: f32,
    /// Per-channel white-balance gains.
    pub white_balance: [f32; 3],
}

/// The controller's state through one continuous recording.
#[derive(Debug, Clone)]
pub struct ExposureControl {
    exposure: Exposure,
    white_balance: WhiteBalance,
    /// Electrons per second of exposure for radiance 1.0, and the full well.
    electrons_per_unit_s: f32,
    full_well: f32,
    frame_period_s: f64,
    /// log(exposure time x gain) and the white-balance gains; `None` until the first
    /// frame, which they start settled on.
    log_total: Option<f64>,
    wb: Option<[f32; 3]>,
}

impl ExposureControl {
    pub fn new(
        exposure: Exposure,
        white_balance: WhiteBalance,
        electrons_per_unit_s: f32,
        full_well: f32,
        frame_period_s: f64,
    ) -> Self {
        Self {
            exposure,
            white_balance,
            electrons_per_unit_s,
            full_well,
            frame_period_s,
            log_total: None,
            wb: None,
        }
    }

    /// The settings for the frame that `metering` describes, `dt_s` after the last one.
    /// The first frame of a recording starts settled, as a camera that has been running.
    pub fn next(&mut self, metering: &Metering, dt_s: f64) -> Shot {
        let (exposure_s, gain) = match self.exposure {
            Exposure::Fixed { exposure_s, gain } => (exposure_s, gain),
            Exposure::Auto(ae) => {
                let lum = metering.luminance().max(1e-6) as f64;
                let wanted = (ae.target as f64 * self.full_well as f64
                    / (lum * self.electrons_per_unit_s as f64))
                    .ln();
                let log_total = match self.log_total {
                    Some(now) => now + lag(dt_s, ae.time_constant_s) * (wanted - now),
                    None => wanted,
                };
                let max_exposure = ae.max_exposure_s.min(self.frame_period_s);
                let max_total = (max_exposure * ae.max_gain as f64).ln();
                let min_total = ae.min_exposure_s.ln();
                let log_total = log_total.clamp(min_total, max_total);
                self.log_total = Some(log_total);
                let total = log_total.exp();
                let exposure_s = total.clamp(ae.min_exposure_s, max_exposure);
                let gain = (total / exposure_s).clamp(1.0, ae.max_gain as f64) as f32;
                (exposure_s, gain)
            }
        };
        if let WhiteBalance::Auto {
            time_constant_s,
            max_gain,
        } = self.white_balance
        {
            let lum = metering.luminance().max(1e-9);
            let wanted: [f32; 3] = std::array::from_fn(|c| {
                (lum / metering.mean_rgb[c].max(1e-9)).clamp(1.0 / max_gain, max_gain)
            });
            let a = lag(dt_s, time_constant_s) as f32;
            self.wb = Some(match self.wb {
                Some(now) => std::array::from_fn(|c| {
                    (now[c].ln() + a * (wanted[c].ln() - now[c].ln())).exp()
                }),
                None => wanted,
            });
        }
        Shot {
            exposure_s,
            gain,
            white_balance: self.wb.unwrap_or([1.0; 3]),
        }
    }
}

/// The share of the remaining error a first-order lag removes in `dt_s`.
fn lag(dt_s: f64, time_constant_s: f64) -> f64 {
    if time_constant_s <= 0.0 {
        1.0
    } else {
        1.0 - (-dt_s.max(0.0) / time_constant_s).exp()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn control() -> ExposureControl {
        ExposureControl::new(
            Exposure::default(),
            WhiteBalance::default(),
            5.6e5,
            2000.0,
            1.0 / 30.0,
        )
    }

    fn grey(v: f32) -> Metering {
        Metering { mean_rgb: [v; 3] }
    }

    #[test]
    fn darker_scenes_get_longer_exposure_then_gain() {
        let mut bright = control();
        let b = bright.next(&grey(0.3), 0.0);
        let mut dim = control();
        let d = dim.next(&grey(0.03), 0.0);
        let mut dark = control();
        let k = dark.next(&grey(0.002), 0.0);
        assert!(b.exposure_s < d.exposure_s, "{b:?} {d:?}");
        assert_eq!(b.gain, 1.0);
        // Exposure is capped before gain rises.
        assert!((k.exposure_s - 0.005).abs() < 1e-9 && k.gain > 4.0, "{k:?}");
        // Settled: the metered mean lands on the target.
        let signal = 0.3 * 5.6e5 * b.exposure_s as f32 * b.gain / 2000.0;
        assert!((signal - 0.18).abs() < 1e-3, "{signal}");
    }

    #[test]
    fn the_controller_lags_a_change_of_light() {
        let mut c = control();
        let before = c.next(&grey(0.3), 0.0);
        let dt = 1.0 / 30.0;
        let first = c.next(&grey(0.03), dt);
        assert!(first.exposure_s < 2.0 * before.exposure_s, "{first:?}");
        let mut last = first;
        for _ in 0..60 {
            last = c.next(&grey(0.03), dt);
        }
        // Two seconds later it has settled at ten times the exposure, the time capped
        // and the gain making up the rest.
        let total = |s: &Shot| s.exposure_s * s.gain as f64;
        assert!(
            (total(&last) / total(&before) - 10.0).abs() < 0.1,
            "{last:?}"
        );
        assert!(last.exposure_s == 0.005 && last.gain > 1.0, "{last:?}");
    }

    #[test]
    fn fixed_exposure_stays_and_grey_world_balances_a_warm_light() {
        let mut c = ExposureControl::new(
            Exposure::Fixed {
                exposure_s: 0.01,
                gain: 2.0,
            },
            WhiteBalance::default(),
            5.6e5,
            2000.0,
            0.1,
        );
        let warm = Metering {
            mean_rgb: [0.3, 0.2, 0.1],
        };
        let s = c.next(&warm, 0.0);
        assert_eq!((s.exposure_s, s.gain), (0.01, 2.0));
        let balanced: Vec<f32> = (0..3)
            .map(|i| warm.mean_rgb[i] * s.white_balance[i])
            .collect();
        assert!((balanced[0] - balanced[2]).abs() < 1e-4, "{balanced:?}");
    }

    #[test]
    fn the_meter_ignores_lamps() {
        let mut samples: Vec<[f32; 3]> = (0..100).map(|_| [0.1; 3]).collect();
        samples[3] = [50.0; 3];
        let m = Metering::from_samples(&mut samples, 0.02);
        assert!((m.luminance() - 0.1).abs() < 1e-5, "{m:?}");
    }
}

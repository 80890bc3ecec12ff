//! Where the hall's light comes from and how a light level sets it.
//!
//! The paper's levels were made at night with the lab's own lamps as the only light, by
//! dimming them. At night (the default) the skylights and windows are dark and a level
//! sets the dimmers of the three lamp banks; below half light one bank is switched off
//! and the others carry what is left, so the light changes shape as well as strength
//! (the far side of the hall falls dark). Daylight keeps the look of renderer version 2:
//! sky through the roof and windows, its lamps (white, shining alike in every
//! direction), no bounce, and a level that scales every source alike.

use serde::{Deserialize, Serialize};

/// Lamp banks: the rows of strip lights along x, south (y < 0) to north.
pub const BANKS: usize = 3;

/// The light sources of the hall.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LightingMode {
    /// The lamps are the only light; a level dims and switches the banks.
    Night,
    /// Sky through skylights and windows as well; a level scales every source.
    Daylight,
}

/// How the hall is lit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightingConfig {
    pub mode: LightingMode,
    /// Shadows of gates, poles and clutter from the two strongest lamps at each point.
    pub shadows: bool,
    /// Light that spills around over-exposed pixels (lamps in view).
    pub bloom: bool,
}

impl Default for LightingConfig {
    fn default() -> Self {
        Self {
            mode: LightingMode::Night,
            shadows: true,
            bloom: true,
        }
    }
}

/// The light in the hall at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LightState {
    /// Each bank's output relative to its full output.
    pub banks: [f32; BANKS],
    /// Daylight through the roof and windows, relative to a bright day.
    pub daylight: f32,
    /// Renderer version 2's lamps: white, shining alike in every direction, no bounce.
    pub version2_lamps: bool,
}

impl LightState {
    /// The light at `percent` of full light.
    pub fn at(percent: f64, mode: LightingMode) -> Self {
        let level = (percent / 100.0).clamp(0.0, 1.0) as f32;
        match mode {
            LightingMode::Daylight => Self {
                banks: [level; BANKS],
                daylight: level,
                version2_lamps: true,
            },
            LightingMode::Night => Self {
                banks: bank_dimmers(level),
                daylight: 0.0,
                version2_lamps: false,
            },
        }
    }
}

/// The banks' dimmer settings (south, centre, north) at `level` (1.0 = full light): at
/// half light and above every bank is dimmed alike; below, the north bank is off and the
/// same total output (three banks times the level) comes from the centre bank first,
/// then the south one. 40 % is centre full and south at a fifth; 10 % the centre bank at
/// 30 %.
pub fn bank_dimmers(level: f32) -> [f32; BANKS] {
    if level >= 0.5 {
        return [level; BANKS];
    }
    let total = BANKS as f32 * level;
    let centre = total.min(1.0);
    let south = (total - centre).min(1.0);
    [south, centre, 0.0]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_dim_and_switch_banks() {
        assert_eq!(bank_dimmers(1.0), [1.0; 3]);
        assert_eq!(bank_dimmers(0.5), [0.5; 3]);
        let forty = bank_dimmers(0.4);
        assert!((forty[0] - 0.2).abs() < 1e-6 && forty[1] == 1.0 && forty[2] == 0.0);
        let ten = bank_dimmers(0.1);
        assert!(ten[0] == 0.0 && (ten[1] - 0.3).abs() < 1e-6 && ten[2] == 0.0);
        // The total output is the level's share of the full output at every level.
        for l in [0.05f32, 0.1, 0.2, 0.33, 0.4, 0.49, 0.5, 0.8, 1.0] {
            let sum: f32 = bank_dimmers(l).iter().sum();
            assert!((sum - 3.0 * l).abs() < 1e-5, "{l}: {sum}");
        }
    }

    #[test]
    fn night_has_no_daylight_and_daylight_scales_everything() {
        let night = LightState::at(40.0, LightingMode::Night);
        assert_eq!(night.daylight, 0.0);
        let day = LightState::at(40.0, LightingMode::Daylight);
        assert_eq!(day.banks, [0.4; 3]);
        assert!((day.daylight - 0.4).abs() < 1e-6);
    }
}

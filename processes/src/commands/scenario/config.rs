//! A scenario file (config/scenarios/*.toml): the recording to fly, the held-out set
//! that measures what is remembered, the runs to compare and the learner's settings.

use std::path::{Path, PathBuf};

use gatelight_dataset::sequence::LightStep;
use gatelight_dataset::synth::SynthConfig;
use gatelight_learning::loss::LossWeights;
use gatelight_sensors::vio_drift::DriftRates;
use serde::{Deserialize, Serialize};

/// Scenarios built into the binary, by name.
const BUILT_IN: [(&str, &str); 1] = [(
    "lights-down",
    include_str!("../../../../config/scenarios/lights-down.toml"),
)];

#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
    #[error("reading {path}: {source}", path = path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("no scenario `{0}`: give a file, or one of: {names}", names = built_in_names())]
    Unknown(String),
}

fn built_in_names() -> String {
    BUILT_IN.map(|(n, _)| n).join(", ")
}

/// One stack run of a scenario.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// No learner: the starting weights throughout.
    Frozen,
    /// Online fine-tuning on the newest frames only.
    Naive,
    /// Experience replay from the reservoir.
    Er,
    /// DER++ (replayed labels and stored outputs).
    Derpp,
    /// DER++ without motion capture, labelled from the gate map (self-training): the
    /// drone pose carries a VIO drift, the stack maps with it, the learner projects the
    /// map into each frame with it.
    DerppMap,
    /// DER++ without motion capture, labelled from a surveyed track (the gates' known
    /// positions) projected with the drifting VIO pose.
    DerppSurvey,
}

impl Variant {
    pub fn key(self) -> &'static str {
        match self {
            Variant::Frozen => "frozen",
            Variant::Naive => "naive",
            Variant::Er => "er",
            Variant::Derpp => "derpp",
            Variant::DerppMap => "derpp-map",
            Variant::DerppSurvey => "derpp-survey",
        }
    }

    /// Flown on a drifting VIO pose rather than motion capture.
    pub fn drifts(self) -> bool {
        matches!(self, Variant::DerppMap | Variant::DerppSurvey)
    }

    pub fn label(self) -> &'static str {
        match self {
            Variant::Frozen => "frozen detector",
            Variant::Naive => "naive fine-tuning",
            Variant::Er => "ER online",
            Variant::Derpp => "DER++ online",
            Variant::DerppMap => "DER++, map labels, VIO",
            Variant::DerppSurvey => "DER++, surveyed track, VIO",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    /// Seconds per scoring window.
    pub window_s: f64,
    pub runs: Vec<Variant>,
    pub recording: RecordingSpec,
    pub held_out: SetSpec,
    /// What the learners' replay memory starts with (DER++, ER): samples like those the
    /// starting weights were trained on, with the starting model's outputs.
    pub memory: SetSpec,
    #[serde(default)]
    pub learner: LearnerSpec,
    /// Starting weights, relative to the scenario file [default: the built-in model
    /// trained at 100 % light only].
    #[serde(default)]
    pub weights: Option<PathBuf>,
    /// The VIO drift of the runs flown without motion capture (`derpp-map`,
    /// `derpp-survey`).
    #[serde(default)]
    pub vio_drift: DriftSpec,
}

/// A VIO's drift on the recording's poses (`gatelight stage camera --vio-drift-*`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriftSpec {
    pub seed: u64,
    /// Position walk per axis, m per square-root metre flown.
    pub position_m_per_sqrt_m: f64,
    /// Yaw walk, degrees per square-root metre flown.
    pub yaw_deg_per_sqrt_m: f64,
    /// Standard deviation of the scale error.
    pub scale_sigma: f64,
}

impl Default for DriftSpec {
    fn default() -> Self {
        let r = DriftRates::default();
        Self {
            seed: 0,
            position_m_per_sqrt_m: r.position_m_per_sqrt_m,
            yaw_deg_per_sqrt_m: r.yaw_rad_per_sqrt_m.to_degrees(),
            scale_sigma: r.scale_sigma,
        }
    }
}

impl DriftSpec {
    /// The camera stage's arguments that put this drift on its poses.
    pub fn camera_args(&self) -> Vec<String> {
        vec![
            "--vio-drift-seed".into(),
            self.seed.to_string(),
            "--vio-drift-position".into(),
            self.position_m_per_sqrt_m.to_string(),
            "--vio-drift-yaw-deg".into(),
            self.yaw_deg_per_sqrt_m.to_string(),
            "--vio-drift-scale".into(),
            self.scale_sigma.to_string(),
        ]
    }

    fn rates(&self) -> DriftRates {
        DriftRates::with_yaw_deg(
            self.position_m_per_sqrt_m,
            self.yaw_deg_per_sqrt_m,
            self.scale_sigma,
        )
    }
}

/// The flight: one continuous racing flight through the arena while the light steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordingSpec {
    pub seed: u64,
    pub frame_rate_hz: f64,
    pub duration_s: f64,
    /// The first step starts at 0 s.
    pub light_steps: Vec<LightStep>,
}

/// Frames of other flights at one light level (the dataset's kind of short clips),
/// never streamed: the held-out set, and the learners' starting memory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetSpec {
    pub seed: u64,
    pub frames: usize,
    pub light_percent: f64,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LearnerSpec {
    /// Arguments added to `gatelight stage learner` (batch, buffer, budget, rate, ...).
    #[serde(default)]
    pub args: Vec<String>,
    /// The weights of the learner's loss terms (given to it as `--loss-from`) [default:
    /// the learner's own, the paper's].
    #[serde(default)]
    pub loss: Option<LossWeights>,
    /// The learner process's niceness (-20 to 19) [default: the supervisor's].
    #[serde(default)]
    pub nice: Option<i32>,
}

impl Scenario {
    /// A scenario file, or a built-in scenario by name. Returns it with the folder that
    /// relative paths in it start from.
    pub fn load(name_or_path: &str) -> Result<(Self, Option<PathBuf>), ScenarioError> {
        let path = Path::new(name_or_path);
        if path.is_file() {
            let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Io {
                path: path.to_path_buf(),
                source,
            })?;
            let s = Self::parse(&text, &path.display().to_string())?;
            return Ok((s, path.parent().map(Path::to_path_buf)));
        }
        let (_, text) = BUILT_IN
            .iter()
            .find(|(n, _)| *n == name_or_path)
            .ok_or_else(|| ScenarioError::Unknown(name_or_path.to_string()))?;
        let s = Self::parse(text, &format!("config/scenarios/{name_or_path}.toml"))?;
        Ok((s, None))
    }

    pub fn parse(text: &str, path: &str) -> Result<Self, ScenarioError> {
        let bad = |message: String| ScenarioError::Invalid {
            path: path.to_string(),
            message,
        };
        let s: Scenario = toml::from_str(text).map_err(|e| bad(e.to_string()))?;
        let r = &s.recording;
        if !(s.window_s.is_finite() && s.window_s > 0.0) {
            return Err(bad("key `window_s`: must be positive".into()));
        }
        if s.runs.is_empty() {
            return Err(bad("key `runs`: name at least one run".into()));
        }
        if !(r.duration_s.is_finite() && r.duration_s >= s.window_s) {
            return Err(bad(
                "key `recording.duration_s`: must be at least one window".into(),
            ));
        }
        if !(r.frame_rate_hz.is_finite() && r.frame_rate_hz > 0.0) {
            return Err(bad("key `recording.frame_rate_hz`: must be positive".into()));
        }
        if r.light_steps.first().map(|l| l.from_s) != Some(0.0) {
            return Err(bad(
                "key `recording.light_steps`: the first step starts at from_s = 0".into(),
            ));
        }
        if s.held_out.frames == 0 || s.memory.frames == 0 {
            return Err(bad(
                "keys `held_out.frames`, `memory.frames`: must be positive".into(),
            ));
        }
        if s.held_out.seed == s.memory.seed {
            return Err(bad(
                "keys `held_out.seed`, `memory.seed`: the held-out set must not be the memory"
                    .into(),
            ));
        }
        let synth = [
            s.live_synth(),
            s.set_synth(&s.held_out),
            s.set_synth(&s.memory),
        ];
        for (key, c) in ["recording", "held_out", "memory"].iter().zip(&synth) {
            c.validate().map_err(|e| bad(format!("key `{key}`: {e}")))?;
        }
        if let Some(n) = s.learner.nice
            && !crate::supervisor::config::NICE.contains(&n)
        {
            return Err(bad(format!(
                "key `learner.nice`: {n} is not within -20 to 19"
            )));
        }
        s.vio_drift
            .rates()
            .check()
            .map_err(|e| bad(format!("table `vio_drift`: {e}")))?;
        Ok(s)
    }

    pub fn frames(&self) -> usize {
        (self.recording.duration_s * self.recording.frame_rate_hz).round() as usize
    }

    /// The flight as the renderer's settings: one racing clip, the light stepping.
    pub fn live_synth(&self) -> SynthConfig {
        let r = &self.recording;
        let frames = self.frames().max(1);
        SynthConfig {
            samples: frames,
            levels: vec![r.light_steps.first().map_or(100.0, |l| l.percent)],
            seed: r.seed,
            frame_rate_hz: r.frame_rate_hz,
            clip_frames: frames,
            race_share: 1.0,
            light_steps: r.light_steps.clone(),
            ..SynthConfig::default()
        }
    }

    /// A set's renderer settings: the dataset's kind of short clips, at one level.
    pub fn set_synth(&self, set: &SetSpec) -> SynthConfig {
        SynthConfig {
            samples: set.frames,
            levels: vec![set.light_percent],
            seed: set.seed,
            ..SynthConfig::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_built_in_scenario_parses() {
        let (s, dir) = Scenario::load("lights-down").unwrap();
        assert!(dir.is_none());
        assert_eq!(s.name, "lights-down");
        let levels: Vec<f64> = s.recording.light_steps.iter().map(|l| l.percent).collect();
        assert_eq!(levels, [100.0, 50.0, 20.0, 10.0]);
        assert_eq!(
            s.runs,
            [
                Variant::Frozen,
                Variant::Naive,
                Variant::Derpp,
                Variant::DerppMap,
                Variant::DerppSurvey
            ]
        );
        assert_eq!(s.vio_drift.seed, 24);
        assert_eq!(s.learner.nice, Some(10));
        let loss = s.learner.loss.unwrap();
        assert_eq!((loss.noobj, loss.distance), (5.0, 1.0));
    }

    #[test]
    fn bad_scenarios_name_the_key() {
        let good = BUILT_IN[0].1;
        let cases = [
            ("window_s = 10.0", "window_s = 0.0", "window_s"),
            (
                "runs = [\"frozen\", \"naive\", \"derpp\", \"derpp-map\", \"derpp-survey\"]",
                "runs = [\"frozen\", \"dream\"]",
                "dream",
            ),
            ("from_s = 0.0", "from_s = 1.0", "light_steps"),
            ("name = ", "colour = \"red\"\nname = ", "colour"),
            ("distance = 1.0", "distanse = 1.0", "distanse"),
            ("scale_sigma = 0.005", "scale_sigma = -1.0", "vio_drift"),
            ("nice = 10", "nice = 42", "learner.nice"),
        ];
        for (from, to, key) in cases {
            assert!(good.contains(from), "{from}");
            let e = Scenario::parse(&good.replacen(from, to, 1), "x.toml")
                .unwrap_err()
                .to_string();
            assert!(e.contains(key) && e.contains("x.toml"), "{e}");
        }
        assert!(matches!(
            Scenario::load("lights-up"),
            Err(ScenarioError::Unknown(_))
        ));
    }
}

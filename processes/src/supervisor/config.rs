//! config/pipeline.toml: the stages, their arguments and restart policies.

use std::path::Path;

use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    Never,
    OnFailure,
    Always,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageConfig {
    /// One of camera, pencil, infer, pose, mapper, learner.
    pub name: String,
    #[serde(default)]
    pub args: Vec<String>,
    pub restart: Restart,
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    #[serde(default = "default_window_s")]
    pub window_s: u64,
    #[serde(default = "default_backoff_ms")]
    pub backoff_ms: u64,
    #[serde(default = "default_backoff_max_ms")]
    pub backoff_max_ms: u64,
    /// The CPUs the stage may run on (its affinity); empty: the supervisor's.
    #[serde(default)]
    pub cpus: Vec<usize>,
    /// Run under SCHED_FIFO at this priority (1 to 99), for the camera → pencil → infer
    /// chain on the drone; needs CAP_SYS_NICE or an RLIMIT_RTPRIO (docs/DEPLOY.md).
    #[serde(default)]
    pub realtime_priority: Option<i32>,
    /// Run at this niceness (-20 to 19; below 0 needs CAP_SYS_NICE): the shipped
    /// pipelines run the learner at 10, below the chain (docs/BENCHMARKS.md).
    #[serde(default)]
    pub nice: Option<i32>,
    /// Run under SCHED_IDLE: only on CPU time that no other process wants, so that a
    /// stage of the chain that wakes takes the core from it at once (sched(7)). For the
    /// learner on a drone whose cores the chain needs first; on a loaded machine it may
    /// get little time, so give it a long `heartbeat_timeout_ms`.
    #[serde(default)]
    pub sched_idle: bool,
    /// This stage's own heartbeat timeout [default: the supervisor's]: a stage whose
    /// work comes in long pieces (the learner's training steps) may beat less often.
    #[serde(default)]
    pub heartbeat_timeout_ms: Option<u64>,
}

fn default_max_restarts() -> u32 {
    3
}
fn default_window_s() -> u64 {
    60
}
fn default_backoff_ms() -> u64 {
    100
}
fn default_backoff_max_ms() -> u64 {
    5000
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SupervisorConfig {
    pub heartbeat_timeout_ms: u64,
    pub ready_timeout_ms: u64,
    /// After SIGTERM, how long a stage may take before SIGKILL.
    pub grace_ms: u64,
    /// After the camera's last frame, how long the others get to finish theirs.
    pub drain_ms: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pipeline {
    pub supervisor: SupervisorConfig,
    #[serde(rename = "stage")]
    pub stages: Vec<StageConfig>,
}

/// The CPUs an affinity mask can name.
pub const MAX_CPUS: usize = libc::CPU_SETSIZE as usize;

/// The nicenesses a stage may ask for (setpriority(2)'s range).
pub const NICE: std::ops::RangeInclusive<i32> = -20..=19;

pub const STAGES: [&str; 9] = [
    "camera", "odometry", "pencil", "infer", "pose", "mapper", "learner", "record", "ros2",
];

impl Pipeline {
    pub fn parse(text: &str, path: &Path) -> Result<Self, PipelineError> {
        let err = |message: String| PipelineError::Invalid {
            path: path.display().to_string(),
            message,
        };
        let p: Pipeline = toml::from_str(text).map_err(|e| err(e.to_string()))?;
        for s in &p.stages {
            if !STAGES.contains(&s.name.as_str()) {
                return Err(err(format!(
                    "stage `{}` is not one of {}",
                    s.name,
                    STAGES.join(", ")
                )));
            }
        }
        for (i, s) in p.stages.iter().enumerate() {
            if p.stages[..i].iter().any(|t| t.name == s.name) {
                return Err(err(format!("stage `{}` is listed twice", s.name)));
            }
        }
        let mut parsed = Vec::new();
        for s in &p.stages {
            parsed.push(
                check_args(s).map_err(|m| err(format!("stage `{}`: its `args`: {m}", s.name)))?,
            );
        }
        check_calibration(&parsed).map_err(err)?;
        if !p.stages.iter().any(|s| s.name == "camera") {
            return Err(err("no `camera` stage: nothing would produce frames".into()));
        }
        for s in &p.stages {
            if let Some(prio) = s.realtime_priority
                && !(1..=99).contains(&prio)
            {
                return Err(err(format!(
                    "stage `{}`: `realtime_priority` {prio} is not within 1 to 99",
                    s.name
                )));
            }
            if let Some(nice) = s.nice {
                if !NICE.contains(&nice) {
                    return Err(err(format!(
                        "stage `{}`: `nice` {nice} is not within -20 to 19",
                        s.name
                    )));
                }
                if s.realtime_priority.is_some() {
                    return Err(err(format!(
                        "stage `{}`: `nice` and `realtime_priority` together: SCHED_FIFO \
                         ignores niceness, give one",
                        s.name
                    )));
                }
            }
            if s.sched_idle && (s.nice.is_some() || s.realtime_priority.is_some()) {
                return Err(err(format!(
                    "stage `{}`: `sched_idle` with `nice` or `realtime_priority`: a stage \
                     has one scheduling policy, give one",
                    s.name
                )));
            }
            if let Some(cpu) = s.cpus.iter().find(|&&c| c >= MAX_CPUS) {
                return Err(err(format!(
                    "stage `{}`: cpu {cpu} in `cpus` is beyond the {MAX_CPUS} an affinity \
                     mask holds",
                    s.name
                )));
            }
        }
        if let Some(st) = p.stages.iter().find(|s| s.heartbeat_timeout_ms == Some(0)) {
            return Err(err(format!(
                "stage `{}`: `heartbeat_timeout_ms` must be positive",
                st.name
            )));
        }
        if p.supervisor.heartbeat_timeout_ms == 0 {
            return Err(err(
                "`supervisor.heartbeat_timeout_ms` must be positive".into()
            ));
        }
        Ok(p)
    }

    pub fn load(path: &Path) -> Result<Self, PipelineError> {
        let text = std::fs::read_to_string(path).map_err(|e| PipelineError::Invalid {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::parse(&text, path)
    }

    /// The shipped pipeline (config/pipeline.toml, built in).
    pub fn shipped() -> Self {
        Self::parse(
            include_str!("../../../config/pipeline.toml"),
            Path::new("config/pipeline.toml"),
        )
        .unwrap_or_else(|e| panic!("the shipped pipeline is invalid: {e}"))
    }
}

/// The stage's command line parses as `gatelight stage` will parse it (placeholders
/// such as `{recording}` stand for paths): a bad argument stops the run before anything
/// starts, instead of failing one stage after the others started.
fn check_args(stage: &StageConfig) -> Result<crate::stages::StageCommand, String> {
    parse_stage(&stage.name, &stage.args)
}

/// A stage's command line (`gatelight stage NAME ARGS`), parsed as the stage will parse it.
pub fn parse_stage(name: &str, args: &[String]) -> Result<crate::stages::StageCommand, String> {
    use clap::Parser;
    let line = ["gatelight", "stage", name, "--domain", "check"]
        .into_iter()
        .chain(args.iter().map(String::as_str));
    let cli = crate::cli::Cli::try_parse_from(line).map_err(|e| {
        let text = e.render().to_string();
        text.lines()
            .next()
            .unwrap_or("")
            .trim_start_matches("error: ")
            .to_string()
    })?;
    let crate::cli::Command::Stage(stage) = cli.command else {
        return Err("not a stage's command line".into());
    };
    match &stage {
        crate::stages::StageCommand::Camera(a) => a.validate()?,
        crate::stages::StageCommand::Ros2(a) => a.validate()?,
        _ => {}
    }
    Ok(stage)
}

/// A live camera's frames and the calibration files of the stages that project or label
/// them (pose, learner): each file must load and describe frames of the camera's aspect
/// ratio (a calibration made at another resolution of the same sensor is scaled; one of
/// another shape cannot be).
fn check_calibration(stages: &[crate::stages::StageCommand]) -> Result<(), String> {
    use crate::stages::StageCommand;
    use crate::stages::camera::Source;
    let camera = stages.iter().find_map(|s| match s {
        StageCommand::Camera(a) if a.source != Source::Recording => Some(a),
        _ => None,
    });
    let Some(camera) = camera else {
        return Ok(());
    };
    let calibrations = stages.iter().filter_map(|s| match s {
        StageCommand::Pose(p) => p.model.calibration.as_ref(),
        StageCommand::Learner(l) => l.model.calibration.as_ref(),
        _ => None,
    });
    for path in calibrations {
        if path.to_string_lossy().contains('{') {
            continue;
        }
        let cal = gatelight_vision::camera::Calibration::load(path).map_err(|e| e.to_string())?;
        if !cal.camera.fits(camera.live.width, camera.live.height) {
            return Err(format!(
                "{}: a {}x{} calibration cannot describe the camera's {}x{} frames (another \
                 aspect ratio); calibrate at the camera's size, or scale with `gatelight \
                 calib --scale`",
                path.display(),
                cal.camera.width,
                cal.camera.height,
                camera.live.width,
                camera.live.height
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_pipeline_parses() {
        let p = Pipeline::shipped();
        assert_eq!(p.stages.len(), 5);
        assert_eq!(p.stages[4].name, "camera");
        assert_eq!(p.stages[0].max_restarts, 3);
    }

    #[test]
    fn bad_pipelines_name_the_key() {
        let shipped = include_str!("../../../config/pipeline.toml");
        for (bad, needle) in [
            (shipped.replace("grace_ms", "grace"), "grace"),
            (
                shipped.replace("name = \"pose\"", "name = \"poser\""),
                "poser",
            ),
            (
                shipped.replace("\"on-failure\"", "\"sometimes\""),
                "sometimes",
            ),
            (
                shipped.replace("name = \"pose\"", "name = \"mapper\""),
                "twice",
            ),
            (
                shipped.replace(
                    "name = \"infer\"",
                    "name = \"infer\"\nrealtime_priority = 100",
                ),
                "realtime_priority",
            ),
            (
                shipped.replace("name = \"infer\"", "name = \"infer\"\nnice = 20"),
                "stage `infer`: `nice` 20 is not within -20 to 19",
            ),
            (
                shipped.replace(
                    "name = \"infer\"",
                    "name = \"infer\"\nnice = 5\nsched_idle = true",
                ),
                "stage `infer`: `sched_idle` with `nice` or `realtime_priority`",
            ),
            (
                shipped.replace(
                    "name = \"infer\"",
                    "name = \"infer\"\nnice = 5\nrealtime_priority = 50",
                ),
                "`nice` and `realtime_priority` together",
            ),
            (
                shipped.replace("name = \"infer\"", "name = \"infer\"\ncpus = [1, 4096]"),
                "4096",
            ),
            (
                shipped.replace("name = \"infer\"", "name = \"infer\"\ncpus = 3"),
                "cpus",
            ),
            (
                shipped.replace(
                    "name = \"infer\"",
                    "name = \"infer\"\nheartbeat_timeout_ms = 0",
                ),
                "stage `infer`: `heartbeat_timeout_ms` must be positive",
            ),
            (
                shipped.replace("\"{weights}\"]", "\"{weights}\", \"--treshold\", \"0.5\"]"),
                "--treshold",
            ),
            (
                shipped.replace("\"{weights}\"]", "\"{weights}\", \"--threads\", \"0\"]"),
                "--threads",
            ),
            (
                shipped.replace(
                    "\"realtime\"]",
                    "\"realtime\", \"--vio-drift-seed\", \"1\", \"--vio-drift-scale\", \"-1\"]",
                ),
                "scale_sigma",
            ),
        ] {
            let e = Pipeline::parse(&bad, Path::new("p.toml"))
                .unwrap_err()
                .to_string();
            assert!(e.contains("p.toml") && e.contains(needle), "{e}");
        }
    }

    /// config/pipeline-live.toml with its calibration named by an absolute path (unit
    /// tests run in the package's folder).
    fn live_pipeline() -> String {
        let cal = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/cameras/");
        include_str!("../../../config/pipeline-live.toml").replace("config/cameras/", cal)
    }

    #[test]
    fn the_live_pipeline_parses_where_gstreamer_is_built_in() {
        let r = Pipeline::parse(&live_pipeline(), Path::new("live.toml"));
        if cfg!(feature = "gstreamer") {
            let p = r.unwrap();
            let names: Vec<_> = p.stages.iter().map(|s| s.name.as_str()).collect();
            assert_eq!(
                names,
                ["mapper", "pose", "infer", "pencil", "odometry", "camera"]
            );
        } else {
            let e = r.unwrap_err().to_string();
            assert!(
                e.contains("live.toml") && e.contains("`gstreamer` feature"),
                "{e}"
            );
        }
    }
}

//! `gatelight run`: the onboard stack under its supervisor. With no arguments it runs the
//! embedded default: a short synthetic recording (rendered once and cached) through every
//! stage with the shipped weights, then prints a per-stage table and the map against the
//! truth.

use crate::common::render_cache::{cache_dir_or, cached_render, shipped_weights_in};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use gatelight_dataset::synth::SynthConfig;

use super::scenario::{self, Scenario, ScenarioRun};
use crate::supervisor::{self, Pipeline, RunSpec, RunSummary};

/// The shipped Offline weights, built in so that the default run needs no files.

#[derive(Debug, Args)]
pub struct RunArgs {
    /// The pipeline (stages, arguments, restart policies) [default: the built-in
    /// config/pipeline.toml].
    #[arg(long)]
    pub pipeline: Option<PathBuf>,
    /// A recorded sequence to replay [default: a synthetic recording, rendered once into
    /// the cache folder].
    #[arg(long)]
    pub recording: Option<PathBuf>,
    /// PencilNet weights [default: the shipped models/pencilnet-synth-night.safetensors];
    /// with `--scenario`, the weights every run starts from [default: the scenario's
    /// `weights`, or models/pencilnet-synth-night-100.safetensors].
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// The iceoryx2 domain [default: one of its own for this run].
    #[arg(long)]
    pub domain: Option<String>,
    /// Frames of the default recording (30 Hz, full light).
    #[arg(long, default_value_t = 150)]
    pub frames: usize,
    /// Where the default recording and weights are cached [default:
    /// $XDG_CACHE_HOME/gatelight or ~/.cache/gatelight].
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Also write the summary as JSON.
    #[arg(long)]
    pub summary_json: Option<PathBuf>,
    /// Check the pipeline (every stage's arguments, a live camera's calibration) and
    /// exit without starting anything.
    #[arg(long, conflicts_with = "scenario")]
    pub check: bool,
    /// End the run after this long, cleanly (seconds, or with a unit: 90s, 10m, 1h; a
    /// live camera has no end of recording; without it a live run goes on until SIGINT
    /// or SIGTERM).
    #[arg(long, value_parser = crate::cli::parse_duration)]
    pub duration: Option<std::time::Duration>,
    /// Sample each process's resident memory, open descriptors and threads, and the
    /// domain's shared-memory files, once a second into this CSV (`gatelight soak` reads
    /// it back).
    #[arg(long)]
    pub resources: Option<PathBuf>,
    /// Where stages keep what outlives a run ({state} in the pipeline's arguments: the
    /// learner's checkpoint on the drone) [default: the cache folder's `state`].
    #[arg(long)]
    pub state_dir: Option<PathBuf>,
    /// Fly a scenario instead (a built-in name such as `lights-down`, or a TOML file like
    /// config/scenarios/lights-down.toml): the stack once per run the scenario names,
    /// scored per time window on the live frames and on a held-out set, with a plot.
    #[arg(long, conflicts_with_all = ["pipeline", "recording"])]
    pub scenario: Option<String>,
    /// The scenario's runs to fly, in this order, instead of those it names (comma
    /// separated).
    #[arg(long, requires = "scenario", value_delimiter = ',')]
    pub runs: Vec<scenario::Variant>,
    /// Where a scenario's traces, published weights, per-run summaries and plot go
    /// [default: ./scenario-NAME].
    #[arg(long, requires = "scenario")]
    pub out: Option<PathBuf>,
}

fn cache_dir(args: &RunArgs) -> PathBuf {
    cache_dir_or(args.cache.as_deref())
}

/// The default recording: one continuous flight at full light in the night lab, 30 Hz.
fn default_recording(cache: &Path, frames: usize) -> anyhow::Result<PathBuf> {
    let config = SynthConfig {
        samples: frames,
        levels: vec![100.0],
        seed: 7,
        frame_rate_hz: 30.0,
        clip_frames: frames,
        ..SynthConfig::default()
    };
    cached_render(cache, "recording", &config)
}

/// The recording and weights a pipeline flies: those given, else the cached defaults. A
/// pipeline that names no recording (a live camera) has none rendered for it.
pub(crate) fn flight_inputs(
    pipeline: &Pipeline,
    cache: &Path,
    recording: Option<&Path>,
    weights: Option<&Path>,
    frames: usize,
) -> anyhow::Result<(PathBuf, PathBuf)> {
    let names_recording = pipeline
        .stages
        .iter()
        .any(|s| s.args.iter().any(|a| a.contains("{recording}")));
    let recording = match recording {
        Some(r) => r.to_path_buf(),
        None if names_recording => default_recording(cache, frames)?,
        None => PathBuf::new(),
    };
    let weights = match weights {
        Some(w) => w.to_path_buf(),
        None => shipped_weights_in(cache)?,
    };
    Ok((recording, weights))
}

pub fn run(args: &RunArgs) -> anyhow::Result<ExitCode> {
    if let Some(name) = &args.scenario {
        return run_scenario(args, name);
    }
    let pipeline = match &args.pipeline {
        Some(p) => Pipeline::load(p)?,
        None => Pipeline::shipped(),
    };
    if args.check {
        let names: Vec<&str> = pipeline.stages.iter().map(|s| s.name.as_str()).collect();
        println!("pipeline ok: {} stages ({})", names.len(), names.join(", "));
        return Ok(ExitCode::SUCCESS);
    }
    let cache = cache_dir(args);
    let (recording, weights) = flight_inputs(
        &pipeline,
        &cache,
        args.recording.as_deref(),
        args.weights.as_deref(),
        args.frames,
    )?;
    let state = args
        .state_dir
        .clone()
        .unwrap_or_else(|| cache.join("state"));
    std::fs::create_dir_all(&state).with_context(|| format!("creating {}", state.display()))?;
    let spec = RunSpec {
        state,
        domain: args
            .domain
            .clone()
            .unwrap_or_else(|| format!("run-{}", std::process::id())),
        recording,
        weights,
        duration: args.duration,
        resources: args
            .resources
            .clone()
            .map(|path| supervisor::resources::Sampling {
                path,
                every: std::time::Duration::from_secs(1),
            }),
    };
    let summary = supervisor::run(&pipeline, &spec)?;
    print_table(&summary);
    if let Some(path) = &args.summary_json {
        gatelight_dataset::sequence::write_atomic(
            path,
            serde_json::to_string_pretty(&summary)?.as_bytes(),
        )
        .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(if summary.given_up.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

/// A scenario with the command line's start weights and runs in place of its own. A
/// weights file from the command line is the caller's path, not the scenario file's.
fn with_overrides(
    mut scenario: Scenario,
    base: Option<PathBuf>,
    args: &RunArgs,
) -> anyhow::Result<(Scenario, Option<PathBuf>)> {
    if let Some(w) = &args.weights {
        anyhow::ensure!(w.is_file(), "--weights {}: no such file", w.display());
        let w = std::path::absolute(w).with_context(|| format!("--weights {}", w.display()))?;
        scenario.weights = Some(w);
    }
    if !args.runs.is_empty() {
        scenario.runs = args.runs.clone();
    }
    Ok((scenario, base))
}

fn run_scenario(args: &RunArgs, name: &str) -> anyhow::Result<ExitCode> {
    // A bad scenario stops before anything is rendered or started.
    let (scenario, base) = Scenario::load(name)?;
    let (scenario, base) = with_overrides(scenario, base, args)?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("scenario-{}", scenario.name)));
    let prefix = args
        .domain
        .clone()
        .unwrap_or_else(|| format!("scn-{}", std::process::id()));
    let summary = ScenarioRun {
        scenario: &scenario,
        base: base.as_deref(),
        cache: &cache_dir(args),
        out: &out,
        domain_prefix: &prefix,
    }
    .run()?;
    scenario::print_table(&summary);
    if let Some(path) = &args.summary_json {
        scenario::write_json(path, &summary)?;
    }
    let given_up = summary.runs.iter().any(|r| !r.stack.given_up.is_empty());
    Ok(if given_up {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}

fn print_table(s: &RunSummary) {
    println!(
        "{:<8} {:>8} {:>8} {:>8} {:>5} {:>9} {:>10} {:>10} {:>9}",
        "stage", "in", "out", "dropped", "bad", "p50 µs", "p99 µs", "max µs", "restarts"
    );
    for name in supervisor::config::STAGES {
        if let Some(st) = s.stages.get(name) {
            println!(
                "{:<8} {:>8} {:>8} {:>8} {:>5} {:>9.0} {:>10.0} {:>10.0} {:>9}",
                name,
                st.frames_in,
                st.frames_out,
                st.dropped,
                st.bad,
                st.latency_us.p50,
                st.latency_us.p99,
                st.latency_us.max,
                st.restarts
            );
        }
    }
    if let Some(p) = s.stages.get("pose")
        && p.no_pose > 0
    {
        println!(
            "pose: {} frames had no drone pose within the allowed gap (detected, not mapped)",
            p.no_pose
        );
    }
    if let Some(o) = s.stages.get("odometry") {
        println!(
            "odometry: {} poses from {} messages, {} bad, {} silences; clock offset {:.3} ms, jitter {:.3} ms",
            o.frames_out,
            o.frames_in,
            o.bad,
            o.stalls,
            o.clock_offset_ns as f64 / 1e6,
            o.clock_jitter_ns as f64 / 1e6
        );
    }
    println!(
        "end to end (capture to map): p50 {:.0} µs, p99 {:.0} µs, max {:.0} µs; {} frames captured",
        s.end_to_end_us.p50, s.end_to_end_us.p99, s.end_to_end_us.max, s.frames_captured
    );
    let (w, l) = (&s.weights, &s.infer_latency_us);
    if w.published + w.swapped + w.rejected > 0 {
        println!(
            "weights: {} published, {} swapped in, {} rejected; infer p50/p99/max {:.0}/{:.0}/{:.0} µs steady, {:.0}/{:.0}/{:.0} µs during swaps ({} frames)",
            w.published,
            w.swapped,
            w.rejected,
            l.steady.p50,
            l.steady.p99,
            l.steady.max,
            l.during_swap.p50,
            l.during_swap.p99,
            l.during_swap.max,
            l.swap_frames
        );
    }
    println!("map: {} gates", s.map.len());
    for g in &s.map {
        println!(
            "  gate {:>2}: ({:6.2}, {:6.2}, {:5.2}) m ± ({:.2}, {:.2}, {:.2}), yaw {:5.2} ± {:.2} rad, {} observations",
            g.id,
            g.x,
            g.y,
            g.z,
            g.sigma_m[0],
            g.sigma_m[1],
            g.sigma_m[2],
            g.yaw,
            g.sigma_yaw_rad,
            g.observations
        );
    }
    match &s.map_error_m {
        Some(e) => println!(
            "map against the truth: mean {:.2} m, max {:.2} m",
            e.mean, e.max
        ),
        None => println!("map against the truth: no gate mapped"),
    }
    for g in &s.given_up {
        println!("stage {g} was given up after too many restarts");
    }
}

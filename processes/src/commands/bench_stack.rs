//! `gatelight bench stack`: each stage's latency in the stack against the same work done
//! warm, in one run. The default flight goes through the shipped pipeline (`gatelight
//! run` without arguments: five processes at 30 Hz), or through `--pipeline` (such as
//! config/pipeline-soak.toml: the learner beside the chain, the flight looped, for
//! `--duration`), `--runs` times; then its frames go
//! through the same library calls in this one process, back to back, so that caches and
//! the CPU stay warm: the pencil filter, the detector on one thread, the range fit and
//! back-projection of the pose stage, the map update. The ratio of the two is what the
//! stack costs beyond the work. A learner in the pipeline changes infer's weights during
//! a run, and with them the detections the pose stage fits: then the warm work is also
//! measured with the weights the last run ended with.

use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use gatelight_dataset::sequence::{Sequence, load_frame};
use gatelight_learning::online::published_path;
use gatelight_network::inference::InferenceNet;
use gatelight_network::spec::{PencilNetConfig, normalise_input};
use gatelight_vision::gate_fit::{FitConfig, FrameObserver};
use gatelight_vision::map::{GateMap, MapConfig, Observation};
use gatelight_vision::pencil::{FrameView, PencilPipeline, PixelFormat};
use serde::Serialize;

use crate::commands::run::flight_inputs;
use crate::common::render_cache::cache_dir_or;
use crate::supervisor::{self, Pipeline, RunSpec};

#[derive(Debug, Args)]
pub struct StackBenchArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Runs of the stack.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..=100))]
    pub runs: u64,
    /// Frames of the default flight (30 Hz, full light), as `gatelight run --frames`.
    #[arg(long, default_value_t = 150, value_parser = clap::value_parser!(u64).range(10..=100_000))]
    pub frames: u64,
    /// Passes over the flight's frames for the warm figures.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..=1000))]
    pub warm_passes: u64,
    /// Where the flight and the weights are cached [default: $XDG_CACHE_HOME/gatelight].
    #[arg(long)]
    pub cache: Option<std::path::PathBuf>,
    /// The stages to run, as `gatelight run --pipeline` [default: the shipped
    /// config/pipeline.toml]; it must have the pencil, infer, pose and mapper stages.
    #[arg(long)]
    pub pipeline: Option<std::path::PathBuf>,
    /// End each run after this long (seconds, or with a unit: 30s, 2m): for a pipeline
    /// whose camera loops its recording.
    #[arg(long, value_parser = crate::cli::parse_duration)]
    pub duration: Option<std::time::Duration>,
}

/// The stages whose work is measured warm, in the pipeline's order.
const STAGES: [&str; 4] = ["pencil", "infer", "pose", "mapper"];

#[derive(Debug, Serialize)]
struct StageRow {
    stage: &'static str,
    /// The stage's own p50 in each run of the stack, µs.
    in_stack_p50_us: Vec<f64>,
    in_stack_p99_us: Vec<f64>,
    /// The same work back to back in one process, µs.
    warm_p50_us: f64,
    /// The median run's in-stack p50 over the warm p50.
    ratio: f64,
    /// With a learner that published: the warm p50 with the weights infer ran at the end
    /// of the last run, and the ratio against it.
    #[serde(skip_serializing_if = "Option::is_none")]
    warm_last_weights_p50_us: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    ratio_last_weights: Option<f64>,
}

#[derive(Debug, Serialize)]
struct Report {
    /// The pipeline file, or `shipped`.
    pipeline: String,
    recording: String,
    frames: u64,
    stages: Vec<StageRow>,
    /// Capture to map, each run: p50 and p99, µs.
    end_to_end_p50_us: Vec<f64>,
    end_to_end_p99_us: Vec<f64>,
    /// The warm stages' p50s added up: the end-to-end time the work alone would take.
    warm_sum_us: f64,
    /// The weights infer ran at the end of the last run, when a learner gave it any.
    #[serde(skip_serializing_if = "Option::is_none")]
    last_weights: Option<String>,
}

pub fn run(args: &StackBenchArgs) -> anyhow::Result<ExitCode> {
    let cache = cache_dir_or(args.cache.as_deref());
    let pipeline = match &args.pipeline {
        Some(p) => Pipeline::load(p)?,
        None => Pipeline::shipped(),
    };
    for stage in STAGES {
        anyhow::ensure!(
            pipeline.stages.iter().any(|s| s.name == stage),
            "the pipeline has no {stage} stage: bench stack measures pencil, infer, pose and mapper"
        );
    }
    let (recording, weights) = flight_inputs(&pipeline, &cache, None, None, args.frames as usize)?;
    let state = tempfile::tempdir().context("creating a state folder")?;
    let mut summaries = Vec::new();
    let mut last_weights = None;
    for run in 0..args.runs {
        let kept = state.path().join(format!("published-{run}"));
        let mut pipeline = pipeline.clone();
        if let Some(learner) = pipeline.stages.iter_mut().find(|s| s.name == "learner") {
            learner.args.push("--keep-published".into());
            learner.args.push(kept.display().to_string());
        }
        let spec = RunSpec {
            domain: format!("bench-stack-{}-{run}", std::process::id()),
            recording: recording.clone(),
            weights: weights.clone(),
            state: state.path().to_path_buf(),
            duration: args.duration,
            resources: None,
        };
        let summary = supervisor::run(&pipeline, &spec)?;
        anyhow::ensure!(
            summary.given_up.is_empty(),
            "run {}: stages given up: {}",
            run + 1,
            summary.given_up.join(", ")
        );
        // The weights infer ran at the end: the learner's copy of that version.
        last_weights = summary
            .stages
            .get("infer")
            .map(|s| s.model_version)
            .filter(|&v| v > 0)
            .map(|v| published_path(&kept, v))
            .filter(|p| p.is_file());
        summaries.push(summary);
    }
    let warm = warm_work(&recording, &weights, args.warm_passes as usize)?;
    let warm_last = match &last_weights {
        Some(w) => Some(warm_work(&recording, w, args.warm_passes as usize)?),
        None => None,
    };
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let mut stages = Vec::new();
    for (i, (stage, warm_p50_us)) in STAGES.into_iter().zip(warm).enumerate() {
        let of = |f: fn(&supervisor::StageSummary) -> f64| -> anyhow::Result<Vec<f64>> {
            summaries
                .iter()
                .map(|s| {
                    s.stages
                        .get(stage)
                        .map(f)
                        .with_context(|| format!("the pipeline has no {stage} stage"))
                })
                .collect()
        };
        let p50 = of(|s| s.latency_us.p50)?;
        let mid = median(p50.clone());
        let last = warm_last.map(|w| w[i]);
        stages.push(StageRow {
            stage,
            ratio: mid / warm_p50_us.max(f64::MIN_POSITIVE),
            warm_last_weights_p50_us: last,
            ratio_last_weights: last.map(|w| mid / w.max(f64::MIN_POSITIVE)),
            in_stack_p50_us: p50,
            in_stack_p99_us: of(|s| s.latency_us.p99)?,
            warm_p50_us,
        });
    }
    let report = Report {
        pipeline: args
            .pipeline
            .as_ref()
            .map_or("shipped".into(), |p| p.display().to_string()),
        recording: recording.display().to_string(),
        frames: args.frames,
        warm_sum_us: stages.iter().map(|s| s.warm_p50_us).sum(),
        stages,
        end_to_end_p50_us: summaries.iter().map(|s| s.end_to_end_us.p50).collect(),
        end_to_end_p99_us: summaries.iter().map(|s| s.end_to_end_us.p99).collect(),
        last_weights: last_weights.map(|w| w.display().to_string()),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    let list = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.0}"))
            .collect::<Vec<_>>()
            .join(" / ")
    };
    let last_head = match report.last_weights {
        Some(_) => format!(" {:>14} {:>11}", "warm, last µs", "stack/last"),
        None => String::new(),
    };
    println!(
        "{:<8} {:>24} {:>24} {:>10} {:>12}{last_head}",
        "stage", "in stack p50 µs", "in stack p99 µs", "warm µs", "stack/warm"
    );
    for s in &report.stages {
        let last = match (s.warm_last_weights_p50_us, s.ratio_last_weights) {
            (Some(w), Some(r)) => format!(" {w:>14.1} {r:>10.2}x"),
            _ => String::new(),
        };
        println!(
            "{:<8} {:>24} {:>24} {:>10.1} {:>11.2}x{last}",
            s.stage,
            list(&s.in_stack_p50_us),
            list(&s.in_stack_p99_us),
            s.warm_p50_us,
            s.ratio
        );
    }
    println!(
        "end to end (capture to map): p50 {} µs, p99 {} µs; the warm stages add up to {:.0} µs",
        list(&report.end_to_end_p50_us),
        list(&report.end_to_end_p99_us),
        report.warm_sum_us
    );
    println!(
        "{} runs of the {} pipeline on {} frames at 30 Hz; warm: {} passes in one process, one thread",
        args.runs, report.pipeline, args.frames, args.warm_passes
    );
    if let Some(w) = &report.last_weights {
        println!("warm, last: with {w}, the weights infer ran at the end of the last run");
    }
    Ok(ExitCode::SUCCESS)
}

/// The p50 of each stage's work in [`STAGES`] order, µs, over `passes` passes of the
/// recording's frames, each stage fed the previous one's output as in the stack.
fn warm_work(recording: &Path, weights: &Path, passes: usize) -> anyhow::Result<[f64; 4]> {
    let seq =
        Sequence::open(recording).with_context(|| format!("opening {}", recording.display()))?;
    let poses = seq
        .poses
        .as_ref()
        .with_context(|| format!("{}: no drone poses (poses.csv)", recording.display()))?;
    let config = PencilNetConfig::default();
    let spec = config.grid;
    let bytes = std::fs::read(weights).with_context(|| format!("reading {}", weights.display()))?;
    let mut net = InferenceNet::from_safetensors(&bytes, &config)
        .with_context(|| format!("loading {}", weights.display()))?;
    let camera = seq
        .meta
        .camera
        .scaled(spec.width as u32, spec.height as u32);
    let fit_config = FitConfig {
        shape: seq
            .meta
            .gate
            .shape()
            .with_context(|| format!("{}: [gate]", recording.display()))?,
        ..FitConfig::default()
    };
    let mut observer = FrameObserver::new(camera, seq.extrinsics, Some(fit_config));
    let frames: Vec<(usize, image::RgbImage)> = (0..seq.frame_count)
        .filter(|f| !seq.bad_frames.contains(f))
        .map(|f| {
            let path = seq.frame_path(f);
            load_frame(&path, &seq.meta.camera)
                .map(|rgb| (f, rgb))
                .with_context(|| format!("reading {}", path.display()))
        })
        .collect::<anyhow::Result<_>>()?;
    let mut pencil = PencilPipeline::new(spec.width, spec.height);
    let (mut pixels, mut x) = (
        vec![0u8; pencil.output_len()],
        vec![0f32; spec.width * spec.height],
    );
    let (mut y, mut cells) = (vec![0f32; spec.len()], Vec::new());
    let mut obs: Vec<Observation> = Vec::new();
    let mut times: [Vec<f64>; 4] = Default::default();
    let mut lap = |i: usize, started: Instant| times[i].push(started.elapsed().as_secs_f64() * 1e6);
    for _ in 0..passes {
        // A new map each pass, as each run of the stack starts one.
        let mut map = GateMap::new(MapConfig::default());
        for (frame, rgb) in &frames {
            let t = Instant::now();
            let view = FrameView::new(
                rgb.as_raw(),
                rgb.width() as usize,
                rgb.height() as usize,
                PixelFormat::Rgb8,
            )?;
            pencil.process(&view, &mut pixels)?;
            lap(0, t);
            let t = Instant::now();
            normalise_input(&pixels, &mut x);
            net.forward(&x, &mut y)?;
            spec.decode_into(&y, 0.5, &mut cells)?;
            lap(1, t);
            let Some(pose) = poses.get(*frame) else {
                continue;
            };
            let t = Instant::now();
            let camera_at = observer.observe(&cells, Some(pixels.as_slice()), &pose.pose, &mut obs);
            lap(2, t);
            let t = Instant::now();
            map.update(Some(&camera_at), &obs);
            lap(3, t);
        }
    }
    let p50 = |v: &mut Vec<f64>| -> anyhow::Result<f64> {
        anyhow::ensure!(
            !v.is_empty(),
            "{}: no frame with a pose",
            recording.display()
        );
        v.sort_by(f64::total_cmp);
        Ok(v[v.len() / 2])
    };
    let [a, b, c, d] = &mut times;
    Ok([p50(a)?, p50(b)?, p50(c)?, p50(d)?])
}

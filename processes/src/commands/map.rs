//! `gatelight map`: the stack's perception chain on one recording without its processes
//! (pencil, PencilNet, back-projection, the gate map), frame by frame in recorded order,
//! and the map against the recording's gates. Deterministic, so the mapper's settings can
//! be compared run against run; `gatelight run` gives the same map up to the frames its
//! latest-wins streams drop.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use gatelight_dataset::collection::SplitFractions;
use gatelight_dataset::sequence::Sequence;
use gatelight_ipc::messages::MAX_DETECTIONS;
use gatelight_learning::data::{SampleSet, SplitPart, open_split};
use gatelight_perception::detection_noise::{DetectionNoise, NoiseRates};
use gatelight_perception::detector::Detector;
use gatelight_perception::mapping::{GateMap, Observation, back_project, map_error};
use gatelight_perception::pencilnet::PencilNetConfig;
use nalgebra::Vector3;
use serde::Serialize;

use crate::stages::mapper::MapOptions;
use crate::supervisor::MapGateSummary;

#[derive(Debug, Args)]
pub struct MapArgs {
    /// One recorded sequence (with poses.csv and gates.csv).
    #[arg(long)]
    pub recording: PathBuf,
    /// PencilNet weights (safetensors) [default: the shipped ones].
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Cells with a confidence above this are detections (as `stage infer`).
    #[arg(long, default_value_t = 0.5)]
    pub threshold: f32,
    #[command(flatten)]
    pub map: MapOptions,
    /// Where the detections come from: PencilNet, or the recording's labels (a perfect
    /// detector, to see the mapper alone; needs labels.jsonl).
    #[arg(long, value_enum, default_value = "net")]
    pub detector: DetectorKind,
    /// Detector errors laid over the detections (most useful with `--detector oracle`):
    /// the centre off by this standard deviation, model-input pixels ...
    #[arg(long, default_value_t = 0.0)]
    pub noise_centre_px: f64,
    /// ... the distance off by this standard deviation, metres ...
    #[arg(long, default_value_t = 0.0)]
    pub noise_distance_m: f64,
    /// ... and this many false detections a frame on average, anywhere in the image.
    #[arg(long, default_value_t = 0.0)]
    pub false_per_frame: f64,
    /// Seed of the detector errors.
    #[arg(long, default_value_t = 0)]
    pub noise_seed: u64,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DetectorKind {
    Net,
    Oracle,
}

#[derive(Debug, Serialize)]
pub struct MapGateReport {
    #[serde(flatten)]
    pub gate: MapGateSummary,
    pub confirmed: bool,
    /// Distance to the nearest true gate, metres.
    pub error_m: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct MapReport {
    pub frames: usize,
    pub detections: usize,
    pub observations_used: usize,
    pub gates: Vec<MapGateReport>,
    /// Over the confirmed gates, as `gatelight run` reports it.
    pub map_error_m: Option<(f64, f64)>,
    /// Of the true gates the flight had in view (its labels), those with a confirmed map
    /// gate within 1 m.
    pub true_gates_found: usize,
    pub true_gates: usize,
}

pub fn run(args: &MapArgs) -> anyhow::Result<ExitCode> {
    let report = replay(args)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{} frames, {} detections, {} observations used",
        report.frames, report.detections, report.observations_used
    );
    println!(
        "{:>4} {:>8} {:>8} {:>7} {:>7} {:>6} {:>9} {:>8}",
        "gate", "x m", "y m", "z m", "yaw", "obs", "confirmed", "error m"
    );
    for g in &report.gates {
        println!(
            "{:>4} {:>8.2} {:>8.2} {:>7.2} {:>7.2} {:>6} {:>9} {:>8}",
            g.gate.id,
            g.gate.x,
            g.gate.y,
            g.gate.z,
            g.gate.yaw,
            g.gate.observations,
            if g.confirmed { "yes" } else { "no" },
            g.error_m.map(|e| format!("{e:.2}")).unwrap_or_default()
        );
    }
    match report.map_error_m {
        Some((mean, max)) => println!(
            "map against the truth: mean {mean:.2} m, max {max:.2} m; {} of {} gates in view found (within 1 m)",
            report.true_gates_found, report.true_gates
        ),
        None => println!("map against the truth: no confirmed gate"),
    }
    Ok(ExitCode::SUCCESS)
}

pub fn replay(args: &MapArgs) -> anyhow::Result<MapReport> {
    let map_config = args.map.config()?;
    let rates = NoiseRates {
        centre_px: args.noise_centre_px,
        distance_m: args.noise_distance_m,
        false_per_frame: args.false_per_frame,
    };
    let mut noise = DetectionNoise::new(rates, args.noise_seed)?;
    let rec = &args.recording;
    let seq = Sequence::open(rec).with_context(|| format!("opening {}", rec.display()))?;
    let poses = seq
        .poses
        .as_ref()
        .with_context(|| format!("{}: no drone poses (poses.csv)", rec.display()))?;
    anyhow::ensure!(
        seq.gates.is_static(),
        "{}: the gates move; the map is of static gates",
        rec.display()
    );
    anyhow::ensure!(
        args.detector == DetectorKind::Net || seq.labels.is_some(),
        "{}: the oracle detector needs the recording's labels (labels.jsonl; gatelight label)",
        rec.display()
    );
    let truth: Vec<Vector3<f64>> = seq.gates.at(0).iter().map(|g| g.position).collect();
    // The gates the flight ever had in view (in its labels).
    let seen: std::collections::BTreeSet<u32> = seq
        .labels
        .iter()
        .flat_map(|l| l.values().flatten().map(|g| g.id))
        .collect();
    let truth_seen: Vec<Vector3<f64>> = seq
        .gates
        .at(0)
        .iter()
        .filter(|g| seen.contains(&g.id))
        .map(|g| g.position)
        .collect();
    let config = PencilNetConfig::default();
    let bytes = match &args.weights {
        Some(w) => std::fs::read(w).with_context(|| format!("reading {}", w.display()))?,
        None => super::run::SHIPPED_WEIGHTS.to_vec(),
    };
    let mut net = Detector::load(&bytes, &config, &candle_core::Device::Cpu)
        .context("loading the weights")?;
    let (dataset, split) = open_split(rec, &[], 0, SplitFractions::default())
        .with_context(|| format!("opening {}", rec.display()))?;
    let mut refs = SplitPart::All.refs(&split);
    refs.sort_by_key(|r| (r.sequence, r.frame));
    let mut skipped = Vec::new();
    let set = SampleSet::load(&dataset, &refs, config.grid, &mut skipped);
    for s in &skipped {
        tracing::warn!("skipped: {s}");
    }
    let spec = config.grid;
    let camera = seq
        .meta
        .camera
        .scaled(spec.width as u32, spec.height as u32);
    let mut map = GateMap::new(map_config);
    let mut image = vec![0f32; spec.width * spec.height];
    let mut out = vec![0f32; spec.len()];
    let mut cells = Vec::new();
    let mut obs: Vec<Observation> = Vec::new();
    let (mut detections, mut used) = (0, 0);
    for (i, pencil) in set.pencil.iter().enumerate() {
        let frame = set.ids[i].1;
        let Some(pose) = poses.get(frame) else {
            tracing::warn!("{}: no drone pose for frame {frame}", rec.display());
            continue;
        };
        match args.detector {
            DetectorKind::Net => {
                for (d, s) in image.iter_mut().zip(pencil) {
                    *d = *s as f32 / 255.0;
                }
                net.forward(&image, &mut out)?;
                spec.decode_into(&out, args.threshold, &mut cells)?;
            }
            DetectorKind::Oracle => seq.label_detections(frame, &spec, MAX_DETECTIONS, &mut cells),
        }
        noise.apply(&mut cells, &spec);
        detections += cells.len();
        obs.clear();
        obs.extend(
            cells
                .iter()
                .filter_map(|c| back_project(c, &camera, &seq.extrinsics, &pose.pose)),
        );
        used += map.update(&obs);
    }
    let nearest = |p: &Vector3<f64>| truth.iter().map(|t| (p - t).norm()).min_by(f64::total_cmp);
    let gates = map
        .gates()
        .iter()
        .map(|g| MapGateReport {
            gate: MapGateSummary {
                id: g.id,
                x: g.position.x,
                y: g.position.y,
                z: g.position.z,
                yaw: g.yaw,
                observations: g.observations,
            },
            confirmed: map.is_confirmed(g),
            error_m: nearest(&g.position),
        })
        .collect();
    let confirmed: Vec<Vector3<f64>> = map.confirmed().map(|g| g.position).collect();
    let true_gates_found = truth_seen
        .iter()
        .filter(|t| confirmed.iter().any(|c| (*c - **t).norm() <= 1.0))
        .count();
    Ok(MapReport {
        frames: set.len(),
        detections,
        observations_used: used,
        gates,
        map_error_m: map_error(&confirmed, &truth),
        true_gates_found,
        true_gates: truth_seen.len(),
    })
}

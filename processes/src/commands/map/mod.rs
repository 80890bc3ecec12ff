//! `gatelight map`: the stack's perception chain on one recording without its processes
//! (pencil, PencilNet, back-projection, the gate map), frame by frame in recorded order,
//! and the map against the recording's gates. Deterministic, so the mapper's settings can
//! be compared run against run; `gatelight run` gives the same map up to the frames its
//! latest-wins streams drop.

use gatelight_network::spec::normalise_input;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use gatelight_dataset::collection::SplitFractions;
use gatelight_dataset::sequence::Sequence;
use gatelight_ipc::messages::MAX_DETECTIONS;
use gatelight_learning::data::{SampleSet, SplitPart, open_split};
use gatelight_network::detector::Detector;
use gatelight_network::spec::PencilNetConfig;
use gatelight_vision::detection_noise::{DetectionNoise, NoiseRates};
use gatelight_vision::gate_fit::{FitConfig, FrameObserver};
use gatelight_vision::labels::GatePose;
use gatelight_vision::map::{GateMap, Observation, map_error};
use nalgebra::Vector3;
use serde::Serialize;

use crate::common::map_options::MapOptions;
use crate::supervisor::MapGateSummary;

mod plot;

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
    /// Take PencilNet's outputs from a stack run's infer trace (`gatelight stage infer
    /// --trace`, a scenario run's trace.csv) instead of running the network: the frames
    /// the stack inferred, with the model each one had, so that a run with an online
    /// learner maps again exactly, frame for frame (frames not in the trace are skipped,
    /// as the stack dropped them).
    #[arg(long, conflicts_with_all = ["weights", "detector"])]
    pub detections_trace: Option<PathBuf>,
    /// Detector errors laid over the detections (most useful with `--detector oracle`):
    /// the centre off by this standard deviation, model-input pixels ...
    #[arg(long, default_value_t = 0.0)]
    pub noise_centre_px: f64,
    /// ... the distance off by this standard deviation, metres ...
    #[arg(long, default_value_t = 0.0)]
    pub noise_distance_m: f64,
    /// ... each detection missed (dropped) with this probability ...
    #[arg(long, default_value_t = 0.0)]
    pub miss_rate: f64,
    /// ... and this many false detections a frame on average, anywhere in the image.
    #[arg(long, default_value_t = 0.0)]
    pub false_per_frame: f64,
    /// Seed of the detector errors.
    #[arg(long, default_value_t = 0)]
    pub noise_seed: u64,
    /// Refine each detection's distance, centre and yaw by fitting the gate's known
    /// outline to the pencil image, as the pose stage does (docs/MAP.md, "The gate's size
    /// as a range cue") [default: true with the network, false with the oracle, whose
    /// detections are exact].
    #[arg(long, action = clap::ArgAction::Set)]
    pub range_fit: Option<bool>,
    /// The range fit moves a detection only where the fitted outline's edge contrast
    /// reaches this ...
    #[arg(long, default_value_t = FitConfig::default().min_score)]
    pub fit_min_score: f64,
    /// ... and beats the network's own outline by this.
    #[arg(long, default_value_t = FitConfig::default().min_gain)]
    pub fit_min_gain: f64,
    /// Write every observation the map was given, with its error against the nearest
    /// true gate along and across its ray, as CSV.
    #[arg(long)]
    pub observations: Option<PathBuf>,
    /// Write each gate's estimate after every frame (position, standard deviations,
    /// error against the nearest true gate) as CSV.
    #[arg(long)]
    pub history: Option<PathBuf>,
    /// Draw each confirmed gate's error and uncertainty over time (PNG).
    #[arg(long)]
    pub plot: Option<PathBuf>,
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
    /// Views the gate's estimate rests on (docs/MAP.md) ...
    pub views: usize,
    /// ... of them with fitted distances (counted with `--bias-from-fits`).
    pub fitted_views: usize,
    /// The network's distance to the gate less the true one, as its fitted views measure
    /// it, metres (0 without them).
    pub range_bias_m: f64,
    /// The network's offset across the rays to the gate, along each ray's horizontal and
    /// vertical (downward) axis, as its fitted views measure it, metres (0 without them).
    pub lateral_bias_m: [f64; 2],
    /// Distance to the nearest true gate, metres.
    pub error_m: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct MapReport {
    /// Frames mapped (with `--detections-trace`, those the trace holds).
    pub frames: usize,
    pub detections: usize,
    /// Detections the range fit moved (`--range-fit`).
    pub refined: usize,
    pub observations_used: usize,
    pub gates: Vec<MapGateReport>,
    /// Over the confirmed gates, as `gatelight run` reports it.
    pub map_error_m: Option<(f64, f64)>,
    /// Of the true gates the flight had in view (its labels), those with a confirmed map
    /// gate within 1 m.
    pub true_gates_found: usize,
    pub true_gates: usize,
    /// Each true gate the flight had in view: when it first was (labelled within the
    /// map's range window), and when a confirmed map gate first stood within 1 m of it.
    pub true_gate_times: Vec<TrueGateTimes>,
}

#[derive(Debug, Serialize)]
pub struct TrueGateTimes {
    pub id: u32,
    pub in_view_s: Option<f64>,
    pub confirmed_s: Option<f64>,
}

/// One observation against the truth (`--observations`).
#[derive(Debug, Serialize)]
pub struct ObservationRow {
    pub frame: usize,
    pub confidence: f32,
    pub range_m: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub camera_x: f64,
    pub camera_y: f64,
    pub camera_z: f64,
    /// The nearest true gate, its true range from the camera and the observation's error
    /// along the ray (positive: beyond the gate) and across it.
    pub gate: u32,
    pub true_range_m: f64,
    pub error_along_m: f64,
    pub error_across_m: f64,
    /// Whether the range fit moved the detection (`--range-fit`).
    pub refined: bool,
}

/// One gate after one frame (`--history`).
#[derive(Debug, Clone, Serialize)]
pub struct HistoryRow {
    pub frame: usize,
    pub time_s: f64,
    pub id: u32,
    pub confirmed: bool,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub sigma_x_m: f64,
    pub sigma_y_m: f64,
    pub sigma_z_m: f64,
    /// Square root of the covariance's largest eigenvalue: the gate's worst direction.
    pub sigma_max_m: f64,
    pub error_m: Option<f64>,
}

fn write_csv<T: Serialize>(path: &std::path::Path, rows: &[T]) -> anyhow::Result<()> {
    let mut w =
        csv::Writer::from_path(path).with_context(|| format!("writing {}", path.display()))?;
    for r in rows {
        w.serialize(r)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    w.flush()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

pub fn run(args: &MapArgs) -> anyhow::Result<ExitCode> {
    // The folders of the outputs first, so that a replay of minutes is not lost to one.
    for path in [&args.observations, &args.history, &args.plot]
        .into_iter()
        .flatten()
    {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("creating {} for {}", dir.display(), path.display()))?;
        }
    }
    let (report, observations, history) = replay_traced(args)?;
    if let Some(p) = &args.observations {
        write_csv(p, &observations)?;
    }
    if let Some(p) = &args.history {
        write_csv(p, &history)?;
    }
    if let Some(p) = &args.plot {
        plot::write(&history, &args.recording.display().to_string(), p)?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{} frames, {} detections, {} observations used",
        report.frames, report.detections, report.observations_used
    );
    println!(
        "{:>4} {:>8} {:>8} {:>7} {:>7} {:>6} {:>7} {:>6} {:>9} {:>8}",
        "gate", "x m", "y m", "z m", "yaw", "obs", "views", "sd m", "confirmed", "error m"
    );
    for g in &report.gates {
        let sd = g.gate.sigma_m.iter().fold(0f64, |a, b| a.max(*b));
        println!(
            "{:>4} {:>8.2} {:>8.2} {:>7.2} {:>7.2} {:>6} {:>7} {:>6.2} {:>9} {:>8}",
            g.gate.id,
            g.gate.x,
            g.gate.y,
            g.gate.z,
            g.gate.yaw,
            g.gate.observations,
            g.views,
            sd,
            if g.confirmed { "yes" } else { "no" },
            g.error_m.map(|e| format!("{e:.2}")).unwrap_or_default()
        );
    }
    let in_window = report
        .true_gate_times
        .iter()
        .filter(|t| t.in_view_s.is_some())
        .count();
    match report.map_error_m {
        Some((mean, max)) => println!(
            "map against the truth: mean {mean:.2} m, max {max:.2} m; {} of the {} gates in view found (within 1 m), {in_window} of them ever within the range window",
            report.true_gates_found, report.true_gates
        ),
        None => println!("map against the truth: no confirmed gate"),
    }
    for t in &report.true_gate_times {
        let at = |v: Option<f64>| v.map_or("never".to_string(), |s| format!("at {s:.1} s"));
        println!(
            "true gate {}: within the range window {}, mapped {}",
            t.id,
            at(t.in_view_s),
            at(t.confirmed_s)
        );
    }
    Ok(ExitCode::SUCCESS)
}

pub fn replay(args: &MapArgs) -> anyhow::Result<MapReport> {
    replay_traced(args).map(|(r, _, _)| r)
}

/// Where each frame's detections come from.
enum Outputs {
    Net(Box<Detector>),
    /// The raw output grid per frame, from a stack run's infer trace.
    Traced(std::collections::HashMap<usize, Vec<f32>>),
    Oracle,
}

/// Each frame's output grid in a trace; where a restarted infer traced a frame again, its
/// last line.
fn traced_outputs(
    path: &std::path::Path,
    grid_len: usize,
) -> anyhow::Result<std::collections::HashMap<usize, Vec<f32>>> {
    let rows = crate::common::trace::read_trace(path)?;
    anyhow::ensure!(!rows.is_empty(), "{}: no traced frame", path.display());
    if let Some(r) = rows.iter().find(|r| r.output.len() != grid_len) {
        anyhow::bail!(
            "{}, frame {}: {} outputs, PencilNet's grid has {grid_len}",
            path.display(),
            r.frame,
            r.output.len()
        );
    }
    Ok(rows
        .into_iter()
        .map(|r| (r.frame as usize, r.output))
        .collect())
}

/// The map's report, every observation against the truth, and each gate's history.
pub fn replay_traced(
    args: &MapArgs,
) -> anyhow::Result<(MapReport, Vec<ObservationRow>, Vec<HistoryRow>)> {
    let map_config = args.map.config()?;
    let rates = NoiseRates {
        centre_px: args.noise_centre_px,
        distance_m: args.noise_distance_m,
        miss_rate: args.miss_rate,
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
    let truth_seen: Vec<&GatePose> = seq
        .gates
        .at(0)
        .iter()
        .filter(|g| seen.contains(&g.id))
        .collect();
    let config = PencilNetConfig::default();
    let mut source = match &args.detections_trace {
        Some(path) => Outputs::Traced(traced_outputs(path, config.grid.len())?),
        None if args.detector == DetectorKind::Oracle => Outputs::Oracle,
        None => {
            let bytes = match &args.weights {
                Some(w) => std::fs::read(w).with_context(|| format!("reading {}", w.display()))?,
                None => crate::common::render_cache::SHIPPED_WEIGHTS.to_vec(),
            };
            let net = Detector::load(&bytes, &config, &candle_core::Device::Cpu)
                .context("loading the weights")?;
            Outputs::Net(Box::new(net))
        }
    };
    let (dataset, split) = open_split(rec, &[], 0, SplitFractions::default())
        .with_context(|| format!("opening {}", rec.display()))?;
    let mut refs = SplitPart::All.refs(&split);
    refs.sort_by_key(|r| (r.sequence, r.frame));
    let mut skipped = Vec::new();
    let set = SampleSet::load(&dataset, &refs, config.grid, &mut skipped);
    for s in &skipped {
        tracing::warn!("skipped: {s}");
    }
    if let Outputs::Traced(traced) = &source {
        let frames: std::collections::HashSet<usize> = set.ids.iter().map(|i| i.1).collect();
        if let Some(f) = traced.keys().filter(|f| !frames.contains(f)).min() {
            anyhow::bail!(
                "{}: frame {f} is not a frame of {}: a trace of another recording?",
                args.detections_trace.as_deref().unwrap_or(rec).display(),
                rec.display()
            );
        }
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
    let (mut frames, mut detections, mut used, mut refined) = (0, 0, 0, 0);
    let range_fit = args.range_fit.unwrap_or(!matches!(source, Outputs::Oracle));
    anyhow::ensure!(
        args.fit_min_score.is_finite() && args.fit_min_gain.is_finite(),
        "--fit-min-score and --fit-min-gain must be finite"
    );
    let fit_config = FitConfig {
        shape: seq
            .meta
            .gate
            .shape()
            .with_context(|| format!("{}: [gate]", rec.display()))?,
        min_score: args.fit_min_score,
        min_gain: args.fit_min_gain,
        ..FitConfig::default()
    };
    let mut observer = FrameObserver::new(camera, seq.extrinsics, range_fit.then_some(fit_config));
    let nearest_gate = |p: &Vector3<f64>| {
        seq.gates
            .at(0)
            .iter()
            .map(|g| (g.id, g.position, (p - g.position).norm()))
            .min_by(|a, b| a.2.total_cmp(&b.2))
    };
    let nearest = |p: &Vector3<f64>| nearest_gate(p).map(|(_, _, d)| d);
    let (mut observation_rows, mut history) = (Vec::new(), Vec::new());
    let frame_rate = seq.meta.frame_rate_hz.max(f64::MIN_POSITIVE);
    let mut times: Vec<TrueGateTimes> = truth_seen
        .iter()
        .map(|g| TrueGateTimes {
            id: g.id,
            in_view_s: None,
            confirmed_s: None,
        })
        .collect();
    let window = map_config.min_range_m..=map_config.max_range_m;
    for (i, pencil) in set.pencil.iter().enumerate() {
        let frame = set.ids[i].1;
        let Some(pose) = poses.get(frame) else {
            tracing::warn!("{}: no drone pose for frame {frame}", rec.display());
            continue;
        };
        match &mut source {
            Outputs::Net(net) => {
                normalise_input(pencil, &mut image);
                net.forward(&image, &mut out)?;
                spec.decode_into(&out, args.threshold, &mut cells)?;
            }
            Outputs::Traced(traced) => {
                let Some(out) = traced.get(&frame) else {
                    continue;
                };
                spec.decode_into(out, args.threshold, &mut cells)?;
            }
            Outputs::Oracle => seq.label_detections(frame, &spec, MAX_DETECTIONS, &mut cells),
        }
        noise.apply(&mut cells, &spec);
        frames += 1;
        detections += cells.len();
        let camera_at = observer.observe(&cells, Some(pencil.as_slice()), &pose.pose, &mut obs);
        refined += obs.iter().filter(|o| o.fitted).count();
        used += map.update(Some(&camera_at), &obs);
        let t = frame as f64 / frame_rate;
        let labels = seq.frame_labels(frame).unwrap_or(&[]);
        let confirmed: Vec<Vector3<f64>> = map.confirmed().map(|g| g.position).collect();
        for (tt, g) in times.iter_mut().zip(&truth_seen) {
            if tt.in_view_s.is_none()
                && labels
                    .iter()
                    .any(|l| l.id == g.id && window.contains(&l.distance))
            {
                tt.in_view_s = Some(t);
            }
            if tt.confirmed_s.is_none() && confirmed.iter().any(|c| (c - g.position).norm() <= 1.0)
            {
                tt.confirmed_s = Some(t);
            }
        }
        if args.observations.is_some() {
            for o in &obs {
                let refined = o.fitted;
                let Some((gate, t, _)) = nearest_gate(&o.position) else {
                    continue;
                };
                let ray = (o.position - o.camera).normalize();
                let e = o.position - t;
                let along = ray.dot(&e);
                observation_rows.push(ObservationRow {
                    frame,
                    confidence: o.confidence,
                    range_m: o.range,
                    x: o.position.x,
                    y: o.position.y,
                    z: o.position.z,
                    camera_x: o.camera.x,
                    camera_y: o.camera.y,
                    camera_z: o.camera.z,
                    gate,
                    true_range_m: (t - o.camera).norm(),
                    error_along_m: along,
                    error_across_m: (e - ray * along).norm(),
                    refined,
                });
            }
        }
        if args.history.is_some() || args.plot.is_some() {
            for g in map.gates() {
                let c = &g.covariance;
                let largest = c.symmetric_eigenvalues().max().max(0.0);
                history.push(HistoryRow {
                    frame,
                    time_s: frame as f64 / frame_rate,
                    id: g.id,
                    confirmed: g.is_confirmed(),
                    x: g.position.x,
                    y: g.position.y,
                    z: g.position.z,
                    sigma_x_m: c[(0, 0)].max(0.0).sqrt(),
                    sigma_y_m: c[(1, 1)].max(0.0).sqrt(),
                    sigma_z_m: c[(2, 2)].max(0.0).sqrt(),
                    sigma_max_m: largest.sqrt(),
                    error_m: nearest(&g.position),
                });
            }
        }
    }
    let gates = map
        .gates()
        .iter()
        .map(|g| MapGateReport {
            gate: MapGateSummary::new(
                g.id,
                g.position.into(),
                g.yaw,
                g.variances(),
                g.observations,
            ),
            confirmed: map.is_confirmed(g),
            views: g.views.len(),
            fitted_views: g.views.iter().filter(|v| v.fitted).count(),
            range_bias_m: g.range_bias,
            lateral_bias_m: g.lateral_bias,
            error_m: nearest(&g.position),
        })
        .collect();
    let confirmed: Vec<Vector3<f64>> = map.confirmed().map(|g| g.position).collect();
    let true_gates_found = truth_seen
        .iter()
        .filter(|t| confirmed.iter().any(|c| (c - t.position).norm() <= 1.0))
        .count();
    let report = MapReport {
        frames,
        detections,
        refined,
        observations_used: used,
        gates,
        map_error_m: map_error(&confirmed, &truth),
        true_gates_found,
        true_gates: truth_seen.len(),
        true_gate_times: times,
    };
    Ok((report, observation_rows, history))
}

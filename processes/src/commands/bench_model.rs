//! `gatelight bench model`: PencilNet inference, training step and DER++ step, against
//! Keras/TensorFlow-CPU and ONNX Runtime on the same architecture and weights, in the
//! same run. Each measurement runs in its own process, so that the thread count is set
//! before any pool starts and the peak memory is that of the measured work alone.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use candle_core::{Device, Tensor};
use clap::Args;
use gatelight_learning::train::{
    CandleStepper, Group, Objective, Stepper, TrainConfig, TrainedModel, stepper,
};
use gatelight_network::inference::InferenceNet;
use gatelight_network::spec::PencilNetConfig;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use serde_json::{Value, json};

use crate::peers;

const PEER_SCRIPT: &str = include_str!("../../../tools/peers/bench_model.py");
/// Packages of the model peers.
pub const MODEL_PEER_PACKAGES: &[&str] = &[
    "tensorflow-cpu",
    "onnx",
    "onnxruntime",
    "safetensors",
    "numpy",
];

#[derive(Debug, Args)]
pub struct ModelBenchArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Weights to run (default: a seeded initialisation; the speed does not depend on it).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Timed inference calls per case.
    #[arg(long, default_value_t = 300)]
    pub infer_iterations: usize,
    /// Timed training steps per case.
    #[arg(long, default_value_t = 20)]
    pub train_iterations: usize,
    /// Skip the peers.
    #[arg(long)]
    pub no_peer: bool,
}

/// One measurement in a child process (used by `gatelight bench model`).
#[derive(Debug, Args)]
pub struct ModelPartArgs {
    /// infer, train, derpp, train-derpp (the two alternating) or train-candle
    #[arg(long)]
    pub part: String,
    /// Weights (default: the seeded initialisation that `bench model` uses).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// The input image as .npy ([1, 120, 160] f32).
    #[arg(long)]
    pub input: PathBuf,
    #[arg(long)]
    pub iterations: usize,
}

fn percentiles(mut t: Vec<f64>) -> (f64, f64) {
    t.sort_by(f64::total_cmp);
    let p = |q: f64| t[((t.len() - 1) as f64 * q).round() as usize];
    (p(0.5), p(0.99))
}

fn time_ms(
    warmup: usize,
    iterations: usize,
    mut f: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<(f64, f64)> {
    for _ in 0..warmup {
        f()?;
    }
    let mut t = Vec::with_capacity(iterations);
    for _ in 0..iterations {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    Ok(percentiles(t))
}

/// Peak resident memory of this process (VmHWM), MB.
fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| {
                l.split_whitespace()
                    .nth(1)
                    .and_then(|v| v.parse::<f64>().ok())
            })
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Writes a little-endian f32 array as .npy (version 1.0). By hand: the format is a
/// ten-byte preamble and a Python-dict header, less than a crate's worth.
fn write_npy(path: &Path, shape: &[usize], data: &[f32]) -> std::io::Result<()> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let mut header = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({},), }}",
        dims.join(", ")
    );
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for v in data {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, bytes)
}

fn read_npy_f32(path: &Path) -> anyhow::Result<Vec<f32>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    anyhow::ensure!(
        bytes.starts_with(b"\x93NUMPY") && bytes.len() > 10,
        "{}: not .npy",
        path.display()
    );
    let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    Ok(bytes[10 + hlen..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

/// A training batch of 32 with one gate per image, as the peers use: images
/// `[32, 120, 160]` and grids `[32, 3, 4, 5]`, flat.
fn train_batch(seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let x: Vec<f32> = (0..32 * 120 * 160).map(|_| rng.random::<f32>()).collect();
    let mut y = vec![0f32; 32 * 60];
    for b in 0..32 {
        let cell = b * 60 + (4 + 2) * 5;
        y[cell..cell + 5].copy_from_slice(&[1.0, 0.4, 0.6, 4.0, 0.1]);
    }
    (x, y)
}

/// The timed steps' data: a batch with its labels, two replay batches and the stored
/// outputs the logit replay matches (any fixed values do for timing).
struct Batches {
    x: Vec<f32>,
    y: Vec<f32>,
    bx1: Vec<f32>,
    bx2: Vec<f32>,
    by2: Vec<f32>,
    stored: Vec<f32>,
}

impl Batches {
    fn new() -> Self {
        let (x, y) = train_batch(1);
        let (bx1, _) = train_batch(2);
        let (bx2, by2) = train_batch(3);
        let stored = (0..y.len()).map(|i| (i % 7) as f32 * 0.1).collect();
        Self {
            x,
            y,
            bx1,
            bx2,
            by2,
            stored,
        }
    }

    fn plain(&self) -> Vec<Group<'_>> {
        vec![Group {
            images: &self.x,
            objectives: vec![Objective::Gate {
                target: &self.y,
                indicator: None,
                weight: 1.0,
            }],
        }]
    }

    /// DER++: logit replay (alpha 0.1) and label replay (beta 0.5) on two buffer
    /// batches: three forward passes, one backward.
    fn derpp(&self) -> Vec<Group<'_>> {
        let mut groups = self.plain();
        groups.push(Group {
            images: &self.bx1,
            objectives: vec![Objective::Outputs {
                target: &self.stored,
                weight: 0.1,
            }],
        });
        groups.push(Group {
            images: &self.bx2,
            objectives: vec![Objective::Gate {
                target: &self.by2,
                indicator: None,
                weight: 0.5,
            }],
        });
        groups
    }
}

/// `gatelight bench model-part`: runs one measurement and prints JSON.
pub fn run_part(args: &ModelPartArgs) -> anyhow::Result<ExitCode> {
    let device = Device::Cpu;
    let config = PencilNetConfig::default();
    let model = match &args.weights {
        Some(w) => {
            let bytes = std::fs::read(w).with_context(|| format!("reading {}", w.display()))?;
            TrainedModel::from_safetensors(&bytes, config, &device)?
        }
        None => TrainedModel::new(config, 0, &device)?,
    };
    let x1 = read_npy_f32(&args.input)?;
    let mut out = json!({ "threads": candle_core::utils::get_num_threads() });
    match args.part.as_str() {
        "infer" => {
            let mut fast = InferenceNet::from_tensors(&model.snapshot()?, &config)?;
            // As ONNX Runtime's intra-op threads: the pool's (RAYON_NUM_THREADS per case).
            fast.set_threads(rayon::current_num_threads());
            out["infer_threads"] = json!(fast.threads());
            let mut y = vec![0f32; config.grid.len()];
            fast.forward(&x1, &mut y)?;
            let (p50, p99) = time_ms(50, args.iterations, || Ok(fast.forward(&x1, &mut y)?))?;
            out["output"] = json!(y);
            out["p50_ms"] = json!(p50);
            out["p99_ms"] = json!(p99);
            // candle's own ops, the fallback path, for reference.
            let x = Tensor::from_vec(x1.clone(), (1, 1, 120, 160), &device)?;
            let (c50, _) = time_ms(5, (args.iterations / 5).max(5), || {
                model
                    .net
                    .forward_t(&x, false)?
                    .flatten_all()?
                    .to_vec1::<f32>()?;
                Ok(())
            })?;
            out["candle_p50_ms"] = json!(c50);
        }
        "train" | "derpp" | "train-candle" => {
            let batches = Batches::new();
            let train_config = TrainConfig::default();
            let mut stepper: Box<dyn Stepper> = if args.part == "train-candle" {
                Box::new(CandleStepper::new(&model, &train_config)?)
            } else {
                stepper(&model, &train_config)?
            };
            let groups = if args.part == "derpp" {
                batches.derpp()
            } else {
                batches.plain()
            };
            let (p50, p99) = time_ms(1, args.iterations, || {
                stepper.step(&groups, 1e-3)?;
                Ok(())
            })?;
            out["p50_ms"] = json!(p50);
            out["p99_ms"] = json!(p99);
        }
        "train-derpp" => {
            // The plain and the DER++ step alternating, each on its own copy of the
            // weights: both see the same load on a shared machine, so their ratio is
            // not the machine's drift between two runs.
            let batches = Batches::new();
            let train_config = TrainConfig::default();
            let mut plain = stepper(&model, &train_config)?;
            let mut derpp = stepper(&model, &train_config)?;
            let (plain_groups, derpp_groups) = (batches.plain(), batches.derpp());
            plain.step(&plain_groups, 1e-3)?;
            derpp.step(&derpp_groups, 1e-3)?;
            let (mut tp, mut td) = (Vec::new(), Vec::new());
            for _ in 0..args.iterations {
                let s = Instant::now();
                plain.step(&plain_groups, 1e-3)?;
                tp.push(s.elapsed().as_secs_f64() * 1e3);
                let s = Instant::now();
                derpp.step(&derpp_groups, 1e-3)?;
                td.push(s.elapsed().as_secs_f64() * 1e3);
            }
            let ((p50, p99), (d50, d99)) = (percentiles(tp), percentiles(td));
            out["p50_ms"] = json!(p50);
            out["p99_ms"] = json!(p99);
            out["derpp_p50_ms"] = json!(d50);
            out["derpp_p99_ms"] = json!(d99);
        }
        other => anyhow::bail!(
            "--part `{other}`: expected infer, train, derpp, train-derpp or train-candle"
        ),
    }
    out["peak_rss_mb"] = json!(peak_rss_mb());
    println!("{out}");
    Ok(ExitCode::SUCCESS)
}

fn ours(
    part: &str,
    threads: usize,
    weights: &Path,
    input: &Path,
    iterations: usize,
) -> anyhow::Result<Value> {
    let o = crate::supervisor::exec::current_exe_command()
        .context("finding the gatelight binary")?
        .args([
            "bench",
            "model-part",
            "--part",
            part,
            "--iterations",
            &iterations.to_string(),
        ])
        .arg("--weights")
        .arg(weights)
        .arg("--input")
        .arg(input)
        .env("RAYON_NUM_THREADS", threads.to_string())
        .output()
        .context("running a measurement")?;
    anyhow::ensure!(
        o.status.success(),
        "measuring {part}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    Ok(serde_json::from_slice(&o.stdout)?)
}

fn peer(
    python: &Path,
    engine: &str,
    threads: usize,
    weights: &Path,
    input: &Path,
    iterations: usize,
) -> Result<Value, String> {
    let argv = [
        engine.to_string(),
        weights.display().to_string(),
        input.display().to_string(),
        threads.to_string(),
        iterations.to_string(),
    ];
    let text =
        peers::run_script(&python.to_path_buf(), PEER_SCRIPT, &argv).map_err(|e| e.to_string())?;
    let last = text.lines().last().unwrap_or("");
    serde_json::from_str(last).map_err(|e| format!("{engine}: {e}"))
}

fn max_diff(a: &Value, b: &Value) -> Option<f64> {
    let (a, b) = (a.as_array()?, b.as_array()?);
    Some(
        a.iter()
            .zip(b)
            .map(|(x, y)| (x.as_f64().unwrap_or(0.0) - y.as_f64().unwrap_or(0.0)).abs())
            .fold(0.0, f64::max),
    )
}

#[derive(Debug, Serialize)]
struct Row {
    metric: &'static str,
    gatelight: f64,
    keras: Option<f64>,
    onnxruntime: Option<f64>,
    /// Peer divided by ours: above 1 means gatelight is faster (or leaner).
    vs_keras: Option<f64>,
    vs_onnxruntime: Option<f64>,
}

pub fn run(args: &ModelBenchArgs) -> anyhow::Result<ExitCode> {
    let tmp = tempfile::tempdir().context("creating a temporary folder")?;
    let config = PencilNetConfig::default();
    let weights = match &args.weights {
        Some(w) => w.clone(),
        None => {
            let path = tmp.path().join("pencilnet.safetensors");
            let model = TrainedModel::new(config, 0, &Device::Cpu)?;
            std::fs::write(&path, model.to_safetensors()?)?;
            path
        }
    };
    let input = tmp.path().join("input.npy");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(42);
    let x1: Vec<f32> = (0..120 * 160).map(|_| rng.random::<f32>()).collect();
    write_npy(&input, &[1, 120, 160], &x1)?;

    let (ni, nt) = (args.infer_iterations.max(1), args.train_iterations.max(1));
    let infer2 = ours("infer", 2, &weights, &input, ni)?;
    let infer1 = ours("infer", 1, &weights, &input, ni)?;
    let train = ours("train", 2, &weights, &input, nt)?;
    // The DER++ step against the plain step alternating in one process (their ratio is
    // the target); the lone plain step above is the one compared with Keras.
    let paired = ours("train-derpp", 2, &weights, &input, nt)?;
    // candle's autograd, the fallback (CUDA) path, for reference: a few steps suffice.
    let train_candle = ours("train-candle", 2, &weights, &input, 3)?;

    let mut peer_error = None;
    let mut k = [Value::Null, Value::Null, Value::Null];
    let mut o = [Value::Null, Value::Null];
    if args.no_peer {
        peer_error = Some("skipped (--no-peer)".to_string());
    } else {
        match peers::python_with(
            MODEL_PEER_PACKAGES,
            &["tensorflow", "onnx", "onnxruntime", "safetensors"],
        ) {
            Err(e) => peer_error = Some(format!("the peers could not be set up: {e}")),
            Ok(py) => {
                let mut get = |engine: &str, threads: usize, n: usize| {
                    peer(&py, engine, threads, &weights, &input, n).unwrap_or_else(|e| {
                        peer_error = Some(e);
                        Value::Null
                    })
                };
                k = [
                    get("keras-infer", 2, ni),
                    get("keras-infer", 1, ni),
                    get("keras-train", 2, nt * 2),
                ];
                o = [get("onnx-infer", 2, ni), get("onnx-infer", 1, ni)];
            }
        }
    }
    let f = |v: &Value, key: &str| v[key].as_f64();
    let row = |metric, ours: f64, keras: Option<f64>, ort: Option<f64>| Row {
        metric,
        gatelight: ours,
        keras,
        onnxruntime: ort,
        vs_keras: keras.map(|p| p / ours),
        vs_onnxruntime: ort.map(|p| p / ours),
    };
    let g = |v: &Value, key: &str| f(v, key).unwrap_or(f64::NAN);
    let rows = vec![
        row(
            "infer_b1_p50_ms",
            g(&infer2, "p50_ms"),
            f(&k[0], "p50_ms"),
            f(&o[0], "p50_ms"),
        ),
        row(
            "infer_b1_p99_ms",
            g(&infer2, "p99_ms"),
            f(&k[0], "p99_ms"),
            f(&o[0], "p99_ms"),
        ),
        row(
            "infer_b1_t1_p50_ms",
            g(&infer1, "p50_ms"),
            f(&k[1], "p50_ms"),
            f(&o[1], "p50_ms"),
        ),
        row(
            "train_b32_p50_ms",
            g(&train, "p50_ms"),
            f(&k[2], "p50_ms"),
            None,
        ),
        row("derpp_b32_p50_ms", g(&paired, "derpp_p50_ms"), None, None),
        row(
            "train_b32_candle_p50_ms",
            g(&train_candle, "p50_ms"),
            f(&k[2], "p50_ms"),
            None,
        ),
        row(
            "infer_b1_candle_p50_ms",
            g(&infer2, "candle_p50_ms"),
            f(&k[0], "p50_ms"),
            f(&o[0], "p50_ms"),
        ),
        row(
            "train_peak_rss_mb",
            g(&train, "peak_rss_mb"),
            f(&k[2], "peak_rss_mb"),
            None,
        ),
    ];
    let equivalence = json!({
        "max_abs_diff_vs_keras": max_diff(&infer2["output"], &k[0]["output"]),
        "max_abs_diff_vs_onnxruntime": max_diff(&infer2["output"], &o[0]["output"]),
    });
    let versions = json!({ "tensorflow": k[0]["version"], "onnxruntime": o[0]["version"] });
    // Figures move with the host: the same machine has been an AVX2 and an AVX-512 one.
    let host = json!({
        "cpu": cpu_model(),
        "kernels": gatelight_network::kernel_vectors(),
    });
    if args.json {
        let mut out = serde_json::Map::new();
        for r in &rows {
            out.insert(r.metric.into(), json!(r.gatelight));
        }
        out.insert("peers".into(), json!(rows));
        out.insert(
            "derpp_over_train".into(),
            json!(g(&paired, "derpp_p50_ms") / g(&paired, "p50_ms")),
        );
        out.insert(
            "train_b32_paired_p50_ms".into(),
            json!(g(&paired, "p50_ms")),
        );
        out.insert("equivalence".into(), equivalence);
        out.insert("versions".into(), versions);
        out.insert("host".into(), host);
        out.insert("peer_error".into(), json!(peer_error));
        println!("{}", serde_json::to_string_pretty(&Value::Object(out))?);
    } else {
        let show = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.2}"));
        let ratio = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.2}x"));
        println!(
            "{:<20} {:>11} {:>11} {:>9} {:>11} {:>9}",
            "metric", "gatelight", "Keras/TF", "TF/ours", "ONNX RT", "ORT/ours"
        );
        for r in &rows {
            println!(
                "{:<20} {:>11.2} {:>11} {:>9} {:>11} {:>9}",
                r.metric,
                r.gatelight,
                show(r.keras),
                ratio(r.vs_keras),
                show(r.onnxruntime),
                ratio(r.vs_onnxruntime)
            );
        }
        println!(
            "DER++ step / plain step, alternating: {:.2} ({:.2} / {:.2} ms); outputs vs Keras max |diff| {}, vs ONNX Runtime {}",
            g(&paired, "derpp_p50_ms") / g(&paired, "p50_ms"),
            g(&paired, "derpp_p50_ms"),
            g(&paired, "p50_ms"),
            equivalence["max_abs_diff_vs_keras"],
            equivalence["max_abs_diff_vs_onnxruntime"]
        );
        println!(
            "threads: 2 unless t1; TensorFlow {}, ONNX Runtime {}; ratios above 1 mean gatelight is faster",
            versions["tensorflow"], versions["onnxruntime"]
        );
        println!(
            "host: {}, inference kernels: {}",
            host["cpu"].as_str().unwrap_or("unknown"),
            host["kernels"].as_str().unwrap_or("unknown")
        );
        if let Some(e) = &peer_error {
            println!("peers: {e}");
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// The CPU's model name as `/proc/cpuinfo` gives it (x86-64), or `unknown`.
fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| {
            info.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, name)| name.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".to_string())
}

//! `gatelight eval`: the paper's metrics of a weights file on recorded sequences.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use gatelight_dataset::collection::SplitFractions;
use gatelight_learning::data::{SampleSet, SplitPart, open_split};
use gatelight_learning::metrics::{MetricsBuilder, Report};
use gatelight_learning::train::TrainedModel;
use gatelight_network::spec::PencilNetConfig;

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// A dataset folder (sequences) or one recorded sequence.
    #[arg(long)]
    pub data: PathBuf,
    /// Weights (safetensors) from `gatelight train`.
    #[arg(long)]
    pub weights: PathBuf,
    /// Light levels to evaluate (default: all).
    #[arg(long, value_delimiter = ',')]
    pub levels: Vec<f64>,
    /// Which samples: test, val, train or all.
    #[arg(long, default_value = "test")]
    pub split: SplitPart,
    /// The split's seed (as given to `gatelight train`).
    #[arg(long, default_value_t = 0)]
    pub split_seed: u64,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Write one line per image: sequence, frame, light, raw output grid and label grid.
    #[arg(long)]
    pub predictions_out: Option<PathBuf>,
}

pub fn level_key(level: f64) -> String {
    format!("{level}")
}

pub fn run(args: &EvalArgs) -> anyhow::Result<ExitCode> {
    let config = PencilNetConfig::default();
    let bytes = std::fs::read(&args.weights)
        .with_context(|| format!("reading {}", args.weights.display()))?;
    let device = candle_core::Device::Cpu;
    let model = TrainedModel::from_safetensors(&bytes, config, &device)
        .with_context(|| format!("loading weights {}", args.weights.display()))?;
    let (dataset, split) = open_split(
        &args.data,
        &args.levels,
        args.split_seed,
        SplitFractions::default(),
    )
    .with_context(|| format!("opening {}", args.data.display()))?;
    let mut skipped = Vec::new();
    let set = SampleSet::load(
        &dataset,
        &args.split.refs(&split),
        config.grid,
        &mut skipped,
    );
    for s in &skipped {
        tracing::warn!("skipped: {s}");
    }
    anyhow::ensure!(
        !set.is_empty(),
        "{}: no samples in the {:?} split",
        args.data.display(),
        args.split
    );
    let preds = model.predict(&set, 64)?;
    let g = config.grid;
    let mut overall = MetricsBuilder::new(g);
    let mut per_level: BTreeMap<String, (f64, MetricsBuilder)> = BTreeMap::new();
    let mut lines = Vec::new();
    for (i, out) in preds.chunks_exact(g.len()).enumerate() {
        overall.add(out, &set.grids[i]);
        per_level
            .entry(level_key(set.light[i]))
            .or_insert_with(|| (set.light[i], MetricsBuilder::new(g)))
            .1
            .add(out, &set.grids[i]);
        if args.predictions_out.is_some() {
            lines.push(serde_json::json!({
                "sequence": set.ids[i].0,
                "frame": set.ids[i].1,
                "light_percent": set.light[i],
                "output": out,
                "label": set.grids[i],
            }));
        }
    }
    if let Some(path) = &args.predictions_out {
        let mut f = std::io::BufWriter::new(
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
        );
        for l in &lines {
            serde_json::to_writer(&mut f, l)?;
            f.write_all(b"\n")?;
        }
        f.flush()?;
    }
    let report = Report {
        overall: overall.finish(),
        params: config.parameter_count(),
        per_level: per_level
            .iter()
            .map(|(k, (_, b))| (k.clone(), b.finish()))
            .collect(),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{:<8} {:>7} {:>6} {:>9} {:>8} {:>12} {:>7} {:>10} {:>10} {:>10} {:>12}",
            "light",
            "samples",
            "gates",
            "E_c px",
            "E_d m",
            "E_theta rad",
            "AP",
            "AP_centre",
            "E_c cells",
            "E_d cells",
            "E_theta cells"
        );
        let mut rows: Vec<(String, &gatelight_learning::metrics::Metrics)> = report
            .per_level
            .iter()
            .map(|(k, m)| (format!("{k}%"), m))
            .collect();
        rows.sort_by(|a, b| {
            let num = |s: &str| s.trim_end_matches('%').parse::<f64>().unwrap_or(0.0);
            num(&b.0).total_cmp(&num(&a.0))
        });
        rows.push(("all".into(), &report.overall));
        for (name, m) in rows {
            println!(
                "{:<8} {:>7} {:>6} {:>9.2} {:>8.3} {:>12.3} {:>7.3} {:>10.3} {:>10.4} {:>10.4} {:>12.4}",
                name,
                m.samples,
                m.gates,
                m.e_c_px,
                m.e_d_m,
                m.e_theta_rad,
                m.ap,
                m.ap_centre,
                m.e_c_cells,
                m.e_d_cells,
                m.e_theta_cells
            );
        }
        println!(
            "{} split (seed {}), {} skipped; {} parameters",
            format!("{:?}", args.split).to_lowercase(),
            args.split_seed,
            skipped.len(),
            report.params
        );
    }
    Ok(ExitCode::SUCCESS)
}

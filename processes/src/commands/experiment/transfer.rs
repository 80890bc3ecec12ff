//! `gatelight experiment transfer`: how far apart the light levels are. One detector is
//! trained per level on that level alone and judged on every level's test set; the
//! matrix of AP and E_d goes to `transfer.json`, `transfer.md` and `plots/transfer.png`
//! in the study folder. Each (level, seed) row is a file under `transfer/`, so a killed
//! run resumes. By default the data is the profile's rendered with the same flights at
//! every level, so that the test sets differ in their light only (the study's data,
//! where each level flies its own layouts, also differs in what is seen:
//! `--independent-flights` judges on it, into `transfer-independent*`).

use std::path::Path;
use std::process::ExitCode;

use anyhow::{Context, anyhow};
use candle_core::Device;
use clap::Args;
use gatelight_dataset::synth::PAPER_LEVELS;
use gatelight_dataset::synth::SynthConfig;
use gatelight_learning::protocol::{load_paired_tasks, transfer_row};
use gatelight_learning::study::{
    MeanStd, TransferFile, TransferKey, TransferMatrix, is_finished, render_once,
};
use plotters::prelude::*;

use super::{Bar, Common, Study};
use crate::common::plots;
use crate::progress;

#[derive(Debug, Args)]
pub struct TransferArgs {
    #[command(flatten)]
    pub common: Common,
    /// The light levels: one detector is trained on each alone and judged on all.
    #[arg(long, value_delimiter = ',', default_values_t = PAPER_LEVELS)]
    pub levels: Vec<f64>,
    /// Seeds 0..N per level.
    #[arg(long, default_value_t = 1)]
    pub seeds: usize,
    /// Judge on the study's own data, where each level flies its own layouts. By default
    /// the transfer renders the profile's data with the same flights at every level
    /// (`transfer-data/` in the study folder), so that only the light differs between
    /// the test sets.
    #[arg(long)]
    pub independent_flights: bool,
}

pub fn run(args: &TransferArgs) -> anyhow::Result<ExitCode> {
    anyhow::ensure!(!args.levels.is_empty(), "--levels: at least one level");
    anyhow::ensure!(args.seeds > 0, "--seeds: at least one seed");
    let rows_dir = if args.independent_flights {
        "transfer-independent"
    } else {
        "transfer"
    };
    let study = if args.independent_flights || args.common.data.is_some() {
        Study::prepare(&args.common)?
    } else {
        let data = args.common.out.join("transfer-data");
        let study = Study::prepare(&Common {
            data: Some(data.clone()),
            ..args.common.clone()
        })?;
        let config = SynthConfig {
            same_flights: true,
            ..study.profile.synth_config()
        };
        let bar = progress::bar(config.samples as u64, "rendering");
        render_once(&config, &data, &|| bar.inc(1))?;
        bar.finish_and_clear();
        study
    };
    let keys: Vec<TransferKey> = args
        .levels
        .iter()
        .flat_map(|&level| (0..args.seeds as u64).map(move |seed| TransferKey { level, seed }))
        .collect();
    let todo: Vec<&TransferKey> = keys
        .iter()
        .filter(|k| !is_finished(&k.path(&study.dir, rows_dir), TransferFile::read))
        .collect();
    tracing::info!(
        "{} detectors, {} finished, {} to train ({})",
        keys.len(),
        keys.len() - todo.len(),
        todo.len(),
        study.dir.display()
    );
    let tasks = if args.independent_flights {
        study.load(&args.levels)?
    } else {
        let p = &study.profile;
        let (tasks, skipped) = load_paired_tasks(
            &study.data,
            &args.levels,
            p.split_seed,
            p.split,
            &p.model_config(),
        )
        .map_err(|e| anyhow!("{e} (or judge on other flights with --independent-flights)"))?;
        for issue in &skipped {
            tracing::warn!("skipped: {issue}");
        }
        if let Some(t) = tasks
            .iter()
            .find(|t| t.train.is_empty() || t.test.is_empty())
        {
            anyhow::bail!("light level {} % has an empty train or test split", t.level);
        }
        tasks
    };
    if !todo.is_empty() {
        let train = &study.profile.train;
        let per_row = |level: f64| -> u64 {
            tasks.iter().find(|t| t.level == level).map_or(0, |t| {
                (t.train.len().div_ceil(train.batch_size) * train.max_epochs) as u64
            })
        };
        let bar = progress::bar(todo.iter().map(|k| per_row(k.level)).sum(), "transfer");
        for key in &todo {
            bar.set_message(format!("{} % seed {}", key.level, key.seed));
            let end = bar.position() + per_row(key.level);
            let task = tasks
                .iter()
                .find(|t| t.level == key.level)
                .with_context(|| format!("no task for light level {} %", key.level))?;
            let mut progress = Bar {
                bar: bar.clone(),
                passes: 1,
                max_epochs: train.max_epochs,
                task_end: end,
                per_task: Vec::new(),
            };
            let row = transfer_row(
                task,
                &tasks,
                train,
                study.profile.model_config(),
                key.seed,
                &Device::Cpu,
                &mut progress,
            )
            .with_context(|| format!("training on {} % (seed {})", key.level, key.seed))?;
            let file = TransferFile {
                tool: format!("gatelight {}", env!("CARGO_PKG_VERSION")),
                profile: study.profile.name.clone(),
                row,
            };
            file.write(&key.path(&study.dir, rows_dir))?;
            bar.set_position(end);
        }
        bar.finish_and_clear();
    }
    let rows = keys
        .iter()
        .map(|k| TransferFile::read(&k.path(&study.dir, rows_dir)).map(|f| f.row))
        .collect::<Result<Vec<_>, _>>()?;
    let matrix = TransferMatrix::of(&study.profile.name, &args.levels, &rows)
        .map_err(|e| anyhow!("{}: {e}", study.dir.display()))?;
    let name = rows_dir;
    let flights = match &args.common.data {
        Some(d) => format!("the data in {}", d.display()),
        None if args.independent_flights => "each level's own flights".into(),
        None => "the same flights at every level".into(),
    };
    write_report(&study.dir, name, &flights, &matrix)?;
    print!("{}", table(&matrix));
    println!("report: {}", study.dir.join(format!("{name}.md")).display());
    Ok(ExitCode::SUCCESS)
}

fn cell(m: &MeanStd, digits: usize, seeds: usize) -> String {
    if seeds > 1 {
        format!("{:.*} ± {:.*}", digits, m.mean, digits, m.std)
    } else {
        format!("{:.*}", digits, m.mean)
    }
}

/// The two matrices as Markdown tables, and the retention the issue's target reads.
fn table(m: &TransferMatrix) -> String {
    let mut out = String::new();
    let header: String = m.levels.iter().map(|l| format!(" {l} % |")).collect();
    let rule: String = m.levels.iter().map(|_| "---|").collect();
    for (name, values, digits) in [("AP", &m.ap, 3), ("E_d (m)", &m.e_d_m, 2)] {
        out.push_str(&format!(
            "\n{name}, trained on (rows) / judged on (columns):\n\n"
        ));
        out.push_str(&format!("| trained on |{header}\n|---|{rule}\n"));
        for (l, row) in m.levels.iter().zip(values) {
            let cells: String = row
                .iter()
                .map(|c| format!(" {} |", cell(c, digits, m.seeds.len())))
                .collect();
            out.push_str(&format!("| {l} % |{cells}\n"));
        }
    }
    if let Some(first) = m.levels.first() {
        out.push_str(&format!(
            "\nShare of its own AP that the detector trained on {first} % keeps:"
        ));
        for to in &m.levels[1..] {
            if let Some(r) = m.retention(*first, *to) {
                out.push_str(&format!(" {to} %: {r:.2};"));
            }
        }
        out.push('\n');
    }
    out
}

/// `NAME.json`, `NAME.md` and `plots/NAME.png` in the study folder.
fn write_report(dir: &Path, name: &str, flights: &str, m: &TransferMatrix) -> anyhow::Result<()> {
    let json = dir.join(format!("{name}.json"));
    gatelight_dataset::sequence::write_atomic(&json, serde_json::to_string_pretty(m)?.as_bytes())
        .with_context(|| format!("writing {}", json.display()))?;
    let md = dir.join(format!("{name}.md"));
    let text = format!(
        "# Transfer between light levels (profile {}, seeds {:?}, {flights})\n\nOne detector trained per level on that level alone, judged on every level's test set.\n{}\n![](plots/{name}.png)\n",
        m.profile,
        m.seeds,
        table(m)
    );
    gatelight_dataset::sequence::write_atomic(&md, text.as_bytes())
        .with_context(|| format!("writing {}", md.display()))?;
    heatmaps(&dir.join("plots").join(format!("{name}.png")), m)
}

/// Maps a matrix's values onto [0, 1], its lowest to its highest, for the shading.
fn min_max(values: &[Vec<MeanStd>]) -> impl Fn(f64) -> f64 {
    let v = values.iter().flatten().map(|c| c.mean);
    let lo = v.clone().fold(f64::INFINITY, f64::min);
    let hi = v.fold(f64::NEG_INFINITY, f64::max);
    move |x| if hi > lo { (x - lo) / (hi - lo) } else { 0.5 }
}

/// AP and E_d as two heatmaps side by side, each cell with its value, shaded from the
/// matrix's lowest value (light) to its highest (dark).
fn heatmaps(path: &Path, m: &TransferMatrix) -> anyhow::Result<()> {
    plots::write_png(path, (2 * plots::WIDTH, plots::HEIGHT), |root| {
        let panels = root.split_evenly((1, 2));
        let draw = |area: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
                    title: &str,
                    values: &[Vec<MeanStd>],
                    scale: &dyn Fn(f64) -> f64,
                    digits: usize|
         -> anyhow::Result<()> {
            let n = m.levels.len();
            let mut chart = ChartBuilder::on(area)
                .caption(title, ("sans-serif", 20))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(60)
                .build_cartesian_2d(0f64..n as f64, 0f64..n as f64)
                .map_err(|e| anyhow!("{e}"))?;
            let label = |v: &f64| {
                let i = v.floor() as usize;
                if (v - v.floor() - 0.5).abs() < 1e-6 && i < n {
                    format!("{} %", m.levels[i])
                } else {
                    String::new()
                }
            };
            chart
                .configure_mesh()
                .disable_mesh()
                .x_labels(2 * n + 1)
                .y_labels(2 * n + 1)
                .x_label_formatter(&label)
                .y_label_formatter(&|v: &f64| label(&(n as f64 - v)))
                .x_desc("judged on")
                .y_desc("trained on")
                .label_style(("sans-serif", 14))
                .draw()
                .map_err(|e| anyhow!("{e}"))?;
            for (i, row) in values.iter().enumerate() {
                for (j, c) in row.iter().enumerate() {
                    let t = scale(c.mean).clamp(0.0, 1.0);
                    let shade = |lo: u8, hi: u8| (lo as f64 + t * (hi as f64 - lo as f64)) as u8;
                    let fill = RGBColor(shade(247, 8), shade(251, 48), shade(255, 107));
                    let (x, y) = (j as f64, (n - 1 - i) as f64);
                    chart
                        .draw_series(std::iter::once(Rectangle::new(
                            [(x, y), (x + 1.0, y + 1.0)],
                            fill.filled(),
                        )))
                        .map_err(|e| anyhow!("{e}"))?;
                    let text = if t > 0.55 { WHITE } else { BLACK };
                    chart
                        .draw_series(std::iter::once(Text::new(
                            format!("{:.*}", digits, c.mean),
                            (x + 0.32, y + 0.58),
                            ("sans-serif", 18).into_font().color(&text),
                        )))
                        .map_err(|e| anyhow!("{e}"))?;
                }
            }
            Ok(())
        };
        draw(
            &panels[0],
            "AP (higher is better)",
            &m.ap,
            &min_max(&m.ap),
            3,
        )?;
        draw(
            &panels[1],
            "E_d, m (lower is better)",
            &m.e_d_m,
            &min_max(&m.e_d_m),
            2,
        )?;
        Ok(())
    })
}

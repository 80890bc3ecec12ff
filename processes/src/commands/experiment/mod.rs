//! `gatelight experiment`: the paper's continual-learning study from the command line.
//!
//! A study folder holds `profile.toml` (the profile it was started with), `data/` (the
//! rendered synthetic dataset, unless `--data` names one), `runs/` (one JSON file per
//! finished (order, method, seed) run, written atomically), `partial/` (an unfinished
//! run's checkpoint after each of its tasks), and, from `report`, `results.json`,
//! `report.md` and `plots/`. A re-run skips the finished runs and goes on with an
//! unfinished one from its checkpoint, so a killed study resumes where it stopped.

mod report;
mod transfer;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, bail};
use candle_core::Device;
use clap::{Args, Subcommand};
use gatelight_learning::methods::MethodKind;
use gatelight_learning::protocol::{SequenceProgress, Task, load_tasks, run_sequence};
use gatelight_learning::study::{
    Order, Profile, RunFile, RunKey, StudyFolder, load_profile, render_once,
};
use gatelight_learning::train::{EpochReport, Progress};

use crate::progress;

#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct ExperimentArgs {
    #[command(subcommand)]
    pub command: Option<ExperimentCommand>,
    #[command(flatten)]
    pub study: StudyArgs,
}

#[derive(Debug, Subcommand)]
pub enum ExperimentCommand {
    /// One (order, method, seed) run, e.g. as one task of a cluster job array.
    Run(RunOneArgs),
    /// Write the study folder's profile and render its data, for runs started in
    /// parallel afterwards.
    Prepare(PrepareArgs),
    /// Tables and plots of a study folder: results.json, report.md, plots/.
    Report(ReportArgs),
    /// How far apart the light levels are: one detector trained per level alone, each
    /// judged on every level (the transfer matrix of AP and E_d, with a heatmap).
    Transfer(transfer::TransferArgs),
}

#[derive(Debug, Args, Clone)]
pub struct Common {
    /// `ci` (seconds), `lite` (about an hour on 2 cores), `paper` (the paper's
    /// protocol), or a profile TOML file (see config/experiment/).
    #[arg(long, default_value = "lite")]
    pub profile: String,
    /// The study folder.
    #[arg(long)]
    pub out: PathBuf,
    /// A dataset folder to use instead of rendering the profile's (one sequence per
    /// light level, as `gatelight synth` writes).
    #[arg(long)]
    pub data: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct StudyArgs {
    /// `ci` (seconds), `lite` (about an hour on 2 cores), `paper` (the paper's
    /// protocol), or a profile TOML file (see config/experiment/).
    #[arg(long, default_value = "lite")]
    pub profile: String,
    /// The study folder (required without a subcommand).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// A dataset folder to use instead of rendering the profile's.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Orders of the tasks: b2d (100, 50, 40, 20, 10 %), d2b (the reverse), or levels
    /// joined by dashes (e.g. 100-20-10).
    #[arg(long, value_delimiter = ',', default_value = "b2d,d2b")]
    pub orders: Vec<String>,
    /// Methods: offline, naive, predkd, featkd, er, der, derpp.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "offline,naive,predkd,featkd,er,der,derpp"
    )]
    pub methods: Vec<String>,
    /// Seeds 0..N [default: the profile's].
    #[arg(long)]
    pub seeds: Option<usize>,
}

#[derive(Debug, Args)]
pub struct RunOneArgs {
    #[command(flatten)]
    pub common: Common,
    #[arg(long)]
    pub order: String,
    #[arg(long)]
    pub method: String,
    #[arg(long)]
    pub seed: u64,
    /// Run again from its first task, even when the run's file or its checkpoint exists.
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Args)]
pub struct PrepareArgs {
    #[command(flatten)]
    pub common: Common,
}

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// The study folder.
    pub dir: PathBuf,
}

pub fn run(args: &ExperimentArgs) -> anyhow::Result<ExitCode> {
    match &args.command {
        Some(ExperimentCommand::Run(a)) => run_one(a),
        Some(ExperimentCommand::Prepare(a)) => {
            let study = Study::prepare(&a.common)?;
            println!(
                "study {} ready: profile {}, data {}",
                study.dir.display(),
                study.profile.name,
                study.data.display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Some(ExperimentCommand::Report(a)) => {
            report::write(&a.dir)?;
            println!("wrote {}", a.dir.join("report.md").display());
            Ok(ExitCode::SUCCESS)
        }
        Some(ExperimentCommand::Transfer(a)) => transfer::run(a),
        None => run_study(&args.study),
    }
}

fn run_study(args: &StudyArgs) -> anyhow::Result<ExitCode> {
    let common = Common {
        profile: args.profile.clone(),
        out: args
            .out
            .clone()
            .context("`--out DIR` is required (the study folder)")?,
        data: args.data.clone(),
    };
    let orders = parse_orders(&args.orders)?;
    let methods = parse_methods(&args.methods)?;
    let study = Study::prepare(&common)?;
    let seeds = args.seeds.unwrap_or(study.profile.seeds) as u64;
    let mut keys = Vec::new();
    let mut seen = BTreeSet::new();
    for order in &orders {
        for &method in &methods {
            for seed in 0..seeds {
                let key = RunKey {
                    order: order.clone(),
                    method,
                    seed,
                };
                // Offline's file is shared by the orders with the same levels.
                if seen.insert(key.path(&study.dir)) {
                    keys.push(key);
                }
            }
        }
    }
    let todo: Vec<&RunKey> = keys.iter().filter(|k| !study.finished(k)).collect();
    // A run stopped between its run file and removing its checkpoint.
    for key in keys.iter().filter(|k| !todo.contains(k)) {
        remove_checkpoint(&key.checkpoint_path(&study.dir));
    }
    let part_way = todo
        .iter()
        .filter(|k| k.checkpoint_path(&study.dir).exists())
        .count();
    tracing::info!(
        "{} runs, {} finished, {} to go, {part_way} of them part-way (profile {}, {})",
        keys.len(),
        keys.len() - todo.len(),
        todo.len(),
        study.profile.name,
        study.dir.display()
    );
    if !todo.is_empty() {
        let levels = union_levels(&orders);
        let tasks = study.load(&levels)?;
        let units: Vec<u64> = todo.iter().map(|k| study.units(k, &tasks)).collect();
        let bar = progress::bar(units.iter().sum(), "study");
        let started = Instant::now();
        for (key, units) in todo.iter().zip(units) {
            bar.set_message(format!("{} {} s{}", key.order.name, key.method, key.seed));
            let end = bar.position() + units;
            study.run(key, &tasks, &bar)?;
            bar.set_position(end);
        }
        bar.finish_and_clear();
        tracing::info!(
            "{} runs in {:.1} min",
            todo.len(),
            started.elapsed().as_secs_f64() / 60.0
        );
    }
    let results = report::write(&study.dir)?;
    report::print_summary(&results);
    println!("report: {}", study.dir.join("report.md").display());
    Ok(ExitCode::SUCCESS)
}

fn run_one(args: &RunOneArgs) -> anyhow::Result<ExitCode> {
    let order: Order = args.order.parse()?;
    let method: MethodKind = args.method.parse().map_err(anyhow::Error::msg)?;
    let study = Study::prepare(&args.common)?;
    let key = RunKey {
        order: order.clone(),
        method,
        seed: args.seed,
    };
    if study.finished(&key) && !args.force {
        println!(
            "{} is finished; --force runs it again",
            key.path(&study.dir).display()
        );
        return Ok(ExitCode::SUCCESS);
    }
    if args.force {
        remove_checkpoint(&key.checkpoint_path(&study.dir));
    }
    let tasks = study.load(&order.levels())?;
    let bar = progress::bar(study.units(&key, &tasks), "run");
    study.run(&key, &tasks, &bar)?;
    bar.finish_and_clear();
    println!("wrote {}", key.path(&study.dir).display());
    Ok(ExitCode::SUCCESS)
}

fn parse_orders(names: &[String]) -> anyhow::Result<Vec<Order>> {
    let mut orders: Vec<Order> = Vec::new();
    for n in names {
        let o: Order = n.parse()?;
        if orders.iter().any(|x| x.name == o.name) {
            bail!("order `{n}` is given twice");
        }
        orders.push(o);
    }
    if orders.is_empty() {
        bail!("no order given");
    }
    Ok(orders)
}

fn parse_methods(names: &[String]) -> anyhow::Result<Vec<MethodKind>> {
    let mut methods = Vec::new();
    for n in names {
        let m: MethodKind = n.parse().map_err(anyhow::Error::msg)?;
        if !methods.contains(&m) {
            methods.push(m);
        }
    }
    if methods.is_empty() {
        bail!("no method given");
    }
    Ok(methods)
}

fn union_levels(orders: &[Order]) -> Vec<f64> {
    let mut levels: Vec<f64> = Vec::new();
    for o in orders {
        for l in o.levels() {
            if !levels.contains(&l) {
                levels.push(l);
            }
        }
    }
    levels
}

/// An opened study folder and the data its runs learn from.
pub struct Study {
    pub dir: PathBuf,
    pub profile: Profile,
    pub data: PathBuf,
    folder: StudyFolder,
}

impl Study {
    /// Opens or starts the study folder: its profile must be the one it was started
    /// with, and its data is rendered once (or taken from `--data`).
    pub fn prepare(common: &Common) -> anyhow::Result<Self> {
        let profile = load_profile(&common.profile)?;
        let folder = StudyFolder::open(&common.out, profile, &common.profile)?;
        let data = match &common.data {
            Some(d) => d.clone(),
            None => {
                let d = folder.dir.join("data");
                let config = folder.profile.synth_config();
                let bar = progress::bar(config.samples as u64, "rendering");
                render_once(&config, &d, &|| bar.inc(1))?;
                bar.finish_and_clear();
                d
            }
        };
        Ok(Self {
            dir: folder.dir.clone(),
            profile: folder.profile.clone(),
            data,
            folder,
        })
    }

    fn finished(&self, key: &RunKey) -> bool {
        self.folder.finished(key)
    }

    fn load(&self, levels: &[f64]) -> anyhow::Result<Vec<Task>> {
        let p = &self.profile;
        let (tasks, skipped) =
            load_tasks(&self.data, levels, p.split_seed, p.split, &p.model_config())
                .with_context(|| format!("loading the tasks from {}", self.data.display()))?;
        for issue in &skipped {
            tracing::warn!("skipped: {issue}");
        }
        if let Some(t) = tasks
            .iter()
            .find(|t| t.train.is_empty() || t.val.is_empty() || t.test.is_empty())
        {
            bail!(
                "light level {} % in {} has an empty train, validation or test split ({} / {} / {} samples)",
                t.level,
                self.data.display(),
                t.train.len(),
                t.val.len(),
                t.test.len()
            );
        }
        Ok(tasks)
    }

    /// A run's share of the progress bar: its batches at most, times the forward
    /// passes per step.
    fn units(&self, key: &RunKey, tasks: &[Task]) -> u64 {
        let b = self.profile.train.batch_size;
        let batches: usize = key
            .order
            .levels()
            .iter()
            .filter_map(|l| tasks.iter().find(|t| t.level == *l))
            .map(|t| t.train.len().div_ceil(b))
            .sum();
        let passes = passes(key.method);
        (batches * self.profile.train.max_epochs * passes) as u64
    }

    fn run(&self, key: &RunKey, all: &[Task], bar: &indicatif::ProgressBar) -> anyhow::Result<()> {
        let tasks: Vec<Task> = key
            .order
            .levels()
            .iter()
            .map(|l| {
                all.iter()
                    .find(|t| t.level == *l)
                    .cloned()
                    .with_context(|| format!("no task for light level {l} %"))
            })
            .collect::<anyhow::Result<_>>()?;
        let checkpoint = key.checkpoint_path(&self.dir);
        if let Some(dir) = checkpoint.parent() {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let passes = passes(key.method);
        let mut progress = Bar {
            bar: bar.clone(),
            passes,
            max_epochs: self.profile.train.max_epochs,
            task_end: bar.position(),
            per_task: Vec::new(),
        };
        let b = self.profile.train.batch_size;
        progress.per_task = if key.method == MethodKind::Offline {
            vec![tasks.iter().map(|t| t.train.len().div_ceil(b)).sum()]
        } else {
            tasks.iter().map(|t| t.train.len().div_ceil(b)).collect()
        };
        let result = run_sequence(
            &tasks,
            key.method,
            &self.profile.methods,
            &self.profile.train,
            self.profile.model_config(),
            key.seed,
            &Device::Cpu,
            Some(&checkpoint),
            &mut progress,
        )
        .with_context(|| format!("run {} {} seed {}", key.order.name, key.method, key.seed))?;
        let path = key.path(&self.dir);
        let file = RunFile {
            tool: format!("gatelight {}", env!("CARGO_PKG_VERSION")),
            profile: self.profile.name.clone(),
            order: if key.method == MethodKind::Offline {
                key.order.joint_name()
            } else {
                key.order.name.clone()
            },
            result,
        };
        file.write(&path)?;
        remove_checkpoint(&checkpoint);
        let f = &file.result.final_metrics;
        bar.suspend(|| {
            tracing::info!(
                "{:<4} {:<8} seed {}: AP {:.3}  E_c {:.1} px  E_d {:.2} m  E_theta {:.3} rad  ({:.0} s)",
                key.order.name,
                key.method.label(),
                key.seed,
                f.ap,
                f.e_c_px,
                f.e_d_m,
                f.e_theta_rad,
                file.result.seconds
            )
        });
        Ok(())
    }
}

/// Removes a run's checkpoint once its run file is there (a failure only costs disk).
fn remove_checkpoint(path: &Path) {
    match std::fs::remove_file(path) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => tracing::warn!("{}: {e}; it can be removed", path.display()),
    }
}

/// Forward passes per step: the share of a method's step in the progress bar.
fn passes(method: MethodKind) -> usize {
    match method {
        MethodKind::Er | MethodKind::Der => 2,
        MethodKind::DerPp => 3,
        _ => 1,
    }
}

/// Moves the study's bar with the batches of a run.
struct Bar {
    bar: indicatif::ProgressBar,
    passes: usize,
    max_epochs: usize,
    /// Where the current task's share of the bar ends.
    task_end: u64,
    per_task: Vec<usize>,
}

impl SequenceProgress for Bar {
    fn resumed(&mut self, tasks_done: usize) {
        let done: usize = self.per_task.iter().take(tasks_done).sum();
        self.bar.inc((done * self.max_epochs * self.passes) as u64);
        self.task_end = self.bar.position();
    }

    fn task(&mut self, index: usize, _tasks: usize, _level: f64) {
        // A task that stopped early gives up the rest of its share.
        if index > 0 {
            self.bar.set_position(self.task_end);
        }
        let batches = self.per_task.get(index).copied().unwrap_or(0);
        self.task_end = self.bar.position() + (batches * self.max_epochs * self.passes) as u64;
    }

    fn training(&mut self) -> &mut dyn Progress {
        self
    }
}

impl Progress for Bar {
    fn batch(&mut self, _epoch: usize, _batch: usize, _batches: usize, _loss: f64) {
        self.bar.inc(self.passes as u64);
    }

    fn epoch(&mut self, report: &EpochReport) {
        tracing::debug!(
            "epoch {} train {:.4} val {:.4} AP {:.3}",
            report.epoch + 1,
            report.train_loss,
            report.val_loss,
            report.val_ap
        );
    }
}

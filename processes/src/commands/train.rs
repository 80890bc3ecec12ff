//! `gatelight train`: offline training of PencilNet on recorded sequences.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use gatelight_dataset::collection::SplitFractions;
use gatelight_learning::data::{SampleSet, bytes_hash, content_hash, open_split};
use gatelight_learning::optim::Schedule;
use gatelight_learning::train::{
    EpochReport, Plain, Progress, Selection, TrainConfig, TrainedModel, train,
};
use gatelight_network::spec::PencilNetConfig;
use serde::Serialize;

use crate::progress;

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// A dataset folder (sequences) or one recorded sequence.
    #[arg(long)]
    pub data: PathBuf,
    /// Light levels to train on (default: every level in the data).
    #[arg(long, value_delimiter = ',')]
    pub levels: Vec<f64>,
    /// Where the weights go (safetensors); the provenance goes beside, as .json.
    #[arg(long)]
    pub out: PathBuf,
    /// Training configuration (TOML: max_epochs, patience, batch_size, schedule, l2,
    /// loss, adam, seed); see config/train/. Flags below override its keys.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Maximum epochs [default: 100].
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Early-stopping patience, epochs [default: 5].
    #[arg(long)]
    pub patience: Option<usize>,
    /// [default: 32]
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// What early stopping keeps: `loss` (the lowest validation loss; the paper) or `ap`
    /// (the highest validation AP). The config key is `select`.
    #[arg(long)]
    pub select: Option<String>,
    /// Mirror training samples left-right at random (labels mirrored too; not in the
    /// paper). The config key is `hflip`.
    #[arg(long)]
    pub hflip: bool,
    /// Validate and keep an exponential moving average of the weights with this decay
    /// per step (e.g. 0.998; not in the paper). The config key is `ema_decay`.
    #[arg(long)]
    pub ema_decay: Option<f64>,
    /// Named learning-rate schedule: `authors` (1e-3, 1e-4 from epoch 5, 1e-5 from 8; the
    /// default) or `paper` (0.1, x0.1 after epochs 5 and 10).
    #[arg(long)]
    pub schedule: Option<String>,
    /// Seeds the initial weights and the shuffling [default: 0].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Seeds the train/validation/test split (use the same for `gatelight eval`).
    #[arg(long, default_value_t = 0)]
    pub split_seed: u64,
    /// Batch-norm momentum in Keras's convention (the authors': 0.997; small datasets
    /// settle faster with e.g. 0.9).
    #[arg(long, default_value_t = 0.997)]
    pub bn_momentum: f64,
    /// Use at most this many training samples (after the split; 0 = all).
    #[arg(long, default_value_t = 0)]
    pub max_samples: usize,
}

#[derive(Serialize)]
struct Provenance<'a> {
    weights: String,
    /// Of the weights file this record describes: a record whose weights were replaced
    /// later (or a kill between the two writes) is told by it.
    weights_sha256: String,
    tool: String,
    data: String,
    data_hash: String,
    levels: Vec<f64>,
    split_seed: u64,
    bn_momentum_keras: f64,
    train_samples: usize,
    validation_samples: usize,
    skipped_samples: usize,
    config: &'a TrainConfig,
    epochs_run: usize,
    best_epoch: usize,
    stopped_early: bool,
    final_validation: serde_json::Value,
    epochs: &'a [EpochReport],
}

struct Bar {
    bar: indicatif::ProgressBar,
    last: Option<EpochReport>,
}

impl Progress for Bar {
    fn batch(&mut self, epoch: usize, batch: usize, batches: usize, loss: f64) {
        if batch == 0 {
            self.bar.set_length(batches as u64);
            self.bar.set_position(0);
        }
        self.bar.inc(1);
        let last = self
            .last
            .as_ref()
            .map(|r| {
                format!(
                    " | last epoch: train {:.4} val {:.4}",
                    r.train_loss, r.val_loss
                )
            })
            .unwrap_or_default();
        self.bar
            .set_message(format!("epoch {} loss {loss:.4}{last}", epoch + 1));
    }

    fn epoch(&mut self, r: &EpochReport) {
        tracing::info!(
            "epoch {:>3}  lr {:.0e}  train {:.5}  val {:.5}  val AP {:.3}{}",
            r.epoch + 1,
            r.lr,
            r.train_loss,
            r.val_loss,
            r.val_ap,
            if r.best { "  (best)" } else { "" }
        );
        self.last = Some(r.clone());
    }
}

pub fn provenance_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

/// The configuration file (or the defaults) with the flags applied over it.
pub fn train_config(args: &TrainArgs) -> anyhow::Result<TrainConfig> {
    let mut config = match &args.config {
        Some(path) => gatelight_learning::config::read_train_config(path)?,
        None => TrainConfig::default(),
    };
    if let Some(name) = &args.schedule {
        config.schedule = Schedule::named(name)
            .with_context(|| format!("--schedule `{name}`: expected `authors` or `paper`"))?;
    }
    if let Some(v) = args.epochs {
        config.max_epochs = v;
    }
    if args.hflip {
        config.hflip = true;
    }
    if args.ema_decay.is_some() {
        config.ema_decay = args.ema_decay;
    }
    if let Some(v) = &args.select {
        config.select = match v.as_str() {
            "loss" => Selection::Loss,
            "ap" => Selection::Ap,
            other => anyhow::bail!("--select `{other}`: expected loss or ap"),
        };
    }
    if let Some(v) = args.patience {
        config.patience = v;
    }
    if let Some(v) = args.batch_size {
        config.batch_size = v;
    }
    if let Some(v) = args.seed {
        config.seed = v;
    }
    anyhow::ensure!(
        config.batch_size > 0 && config.max_epochs > 0,
        "batch size and epochs must be positive"
    );
    anyhow::ensure!(
        !config.schedule.steps.is_empty()
            && config
                .schedule
                .steps
                .iter()
                .all(|(_, lr)| *lr > 0.0 && lr.is_finite()),
        "the schedule needs at least one step and positive learning rates"
    );
    // Whether from the file or the flag: wrong before any data is read.
    if let Some(d) = config.ema_decay {
        anyhow::ensure!(
            (0.0..1.0).contains(&d),
            "ema_decay (--ema-decay or the config's key) is {d}: expected 0 <= d < 1"
        );
    }
    Ok(config)
}

pub fn run(args: &TrainArgs) -> anyhow::Result<ExitCode> {
    let config = train_config(args)?;
    anyhow::ensure!(
        (0.0..1.0).contains(&args.bn_momentum),
        "--bn-momentum must be in [0, 1), e.g. 0.997"
    );
    let net_config = PencilNetConfig {
        bn_momentum: 1.0 - args.bn_momentum,
        ..PencilNetConfig::default()
    };
    let (dataset, split) = open_split(
        &args.data,
        &args.levels,
        args.split_seed,
        SplitFractions::default(),
    )
    .with_context(|| format!("opening {}", args.data.display()))?;
    for issue in dataset.issues() {
        tracing::warn!("{issue}");
    }
    let mut skipped = Vec::new();
    let mut train_refs = split.train.clone();
    if args.max_samples > 0 {
        train_refs.truncate(args.max_samples);
    }
    let bar = indicatif::ProgressBar::new_spinner();
    bar.set_message(format!(
        "loading {} samples",
        train_refs.len() + split.validation.len()
    ));
    bar.enable_steady_tick(std::time::Duration::from_millis(200));
    let train_set = SampleSet::load(&dataset, &train_refs, net_config.grid, &mut skipped);
    let val_set = SampleSet::load(&dataset, &split.validation, net_config.grid, &mut skipped);
    bar.finish_and_clear();
    for s in &skipped {
        tracing::warn!("skipped: {s}");
    }
    anyhow::ensure!(
        !train_set.is_empty(),
        "{}: no training samples",
        args.data.display()
    );
    println!(
        "training on {} samples, validating on {} ({} skipped), levels {:?}",
        train_set.len(),
        val_set.len(),
        skipped.len(),
        dataset.light_levels()
    );
    let device = candle_core::Device::Cpu;
    let model = TrainedModel::new(net_config, config.seed, &device)?;
    let mut bar = Bar {
        bar: progress::bar(0, "training"),
        last: None,
    };
    bar.bar.set_style(
        indicatif::ProgressStyle::with_template("[{elapsed_precise}] {bar:30} {pos}/{len} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let report = train(&model, &train_set, &val_set, &config, &mut Plain, &mut bar)?;
    bar.bar.finish_and_clear();
    let (val_loss, val_metrics) = model.evaluate(&val_set, &config.loss, 64)?;

    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let bytes = model.to_safetensors()?;
    let mut final_validation = serde_json::to_value(val_metrics)?;
    final_validation["loss"] = serde_json::json!(val_loss);
    let provenance = Provenance {
        weights: args.out.display().to_string(),
        weights_sha256: bytes_hash(&bytes),
        tool: format!("gatelight train {}", env!("CARGO_PKG_VERSION")),
        data: args.data.display().to_string(),
        data_hash: content_hash(&dataset).context("hashing the data")?,
        levels: dataset.light_levels(),
        split_seed: args.split_seed,
        bn_momentum_keras: args.bn_momentum,
        train_samples: train_set.len(),
        validation_samples: val_set.len(),
        skipped_samples: skipped.len(),
        config: &config,
        epochs_run: report.epochs_run,
        best_epoch: report.best_epoch + 1,
        stopped_early: report.stopped_early,
        final_validation,
        epochs: &report.epochs,
    };
    let prov_path = provenance_path(&args.out);
    gatelight_dataset::sequence::write_atomic(
        &prov_path,
        serde_json::to_string_pretty(&provenance)?.as_bytes(),
    )
    .with_context(|| format!("writing {}", prov_path.display()))?;
    // The weights after their record: weights on disk always have a record, and a kill
    // between the two leaves the old weights with a record that names other bytes.
    gatelight_dataset::sequence::write_atomic(&args.out, &bytes)
        .with_context(|| format!("writing {}", args.out.display()))?;

    println!(
        "{:>6} {:>8} {:>12} {:>12} {:>8}",
        "epoch", "lr", "train loss", "val loss", "val AP"
    );
    for e in &report.epochs {
        println!(
            "{:>6} {:>8.0e} {:>12.5} {:>12.5} {:>8.3}{}",
            e.epoch + 1,
            e.lr,
            e.train_loss,
            e.val_loss,
            e.val_ap,
            if e.epoch == report.best_epoch {
                "  <- kept"
            } else {
                ""
            }
        );
    }
    println!(
        "validation: loss {val_loss:.5}  E_c {:.2} px  E_d {:.3} m  E_theta {:.3} rad  AP {:.3}  AP_centre {:.3}",
        val_metrics.e_c_px,
        val_metrics.e_d_m,
        val_metrics.e_theta_rad,
        val_metrics.ap,
        val_metrics.ap_centre
    );
    println!(
        "weights: {}  provenance: {}",
        args.out.display(),
        prov_path.display()
    );
    Ok(ExitCode::SUCCESS)
}

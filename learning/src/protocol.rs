//! The study's protocol (docs/STUDY.md, "Protocol and figures"): tasks are light levels, learnt one after another
//! (or jointly, for Offline), each with its own train / validation / test split; after
//! every task the model is judged on every task's test set.

use crate::error::Result;
use std::path::Path;
use std::time::Instant;

use candle_core::Device;
use gatelight_dataset::collection::SplitFractions;
use gatelight_dataset::sequence::Issue;
use gatelight_network::spec::PencilNetConfig;
use serde::{Deserialize, Serialize};

use crate::data::{SampleSet, SplitPart, open_split};
use crate::methods::{MethodKind, MethodParams, build};
use crate::metrics::{Metrics, MetricsBuilder};
use crate::train::{Progress, TrainConfig, TrainedModel, train};

/// One light level's samples.
#[derive(Debug, Clone)]
pub struct Task {
    pub level: f64,
    pub train: SampleSet,
    pub val: SampleSet,
    pub test: SampleSet,
}

/// Loads one task per level of `levels` from a dataset folder, each level split on its
/// own by `split_seed`; bad frames are skipped and returned.
pub fn load_tasks(
    root: &Path,
    levels: &[f64],
    split_seed: u64,
    fractions: SplitFractions,
    model: &PencilNetConfig,
) -> std::result::Result<(Vec<Task>, Vec<Issue>), gatelight_dataset::collection::DatasetError> {
    let mut skipped = Vec::new();
    let mut tasks = Vec::new();
    for &level in levels {
        let (ds, split) = open_split(root, &[level], split_seed, fractions)?;
        let load = |part: SplitPart, skipped: &mut Vec<Issue>| {
            SampleSet::load(&ds, &part.refs(&split), model.grid, skipped)
        };
        tasks.push(Task {
            level,
            train: load(SplitPart::Train, &mut skipped),
            val: load(SplitPart::Validation, &mut skipped),
            test: load(SplitPart::Test, &mut skipped),
        });
    }
    Ok((tasks, skipped))
}

/// What training on one task did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskRecord {
    /// `None` for Offline's joint task.
    pub level: Option<f64>,
    pub train_samples: usize,
    pub epochs_run: usize,
    pub best_epoch: usize,
    pub best_val_loss: f64,
    pub seconds: f64,
}

/// One method's run over a sequence of tasks with one seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SequenceResult {
    pub method: MethodKind,
    pub seed: u64,
    /// The tasks' levels in learning order (Offline: the order given, learnt jointly).
    pub levels: Vec<f64>,
    /// `matrix[i][j]`: metrics on task `j`'s test set after learning task `i` (every
    /// task's, so entries above the diagonal are the tasks not learnt yet). Offline has
    /// one row.
    pub matrix: Vec<Vec<Metrics>>,
    /// On the union of every task's test set, after the last task.
    #[serde(rename = "final")]
    pub final_metrics: Metrics,
    pub tasks: Vec<TaskRecord>,
    pub seconds: f64,
}

/// The training configuration of task `task` of a run seeded by `seed`: each task
/// shuffles with its own stream.
fn task_config(train: &TrainConfig, seed: u64, task: usize) -> TrainConfig {
    TrainConfig {
        seed: seed.wrapping_mul(1_000_003).wrapping_add(task as u64),
        ..train.clone()
    }
}

/// Runs `method` over `tasks` in order (a fresh optimiser, the schedule and early
/// stopping on the task's validation split per task), seeded by `seed` (initial weights,
/// shuffling, the memory's draws).
#[allow(clippy::too_many_arguments)]
pub fn run_sequence(
    tasks: &[Task],
    method: MethodKind,
    params: &MethodParams,
    train_config: &TrainConfig,
    model_config: PencilNetConfig,
    seed: u64,
    device: &Device,
    progress: &mut dyn SequenceProgress,
) -> Result<SequenceResult> {
    let started = Instant::now();
    let model = TrainedModel::new(model_config, seed, device)?;
    let mut hooks = build(method, params, train_config.batch_size, seed);
    let mut matrix = Vec::new();
    let mut records = Vec::new();
    let joint;
    let steps: Vec<&Task> = if method == MethodKind::Offline {
        joint = join(tasks);
        vec![&joint]
    } else {
        tasks.iter().collect()
    };
    let mut last_predictions = Vec::new();
    for (i, task) in steps.iter().enumerate() {
        progress.task(i, steps.len(), task.level);
        let t0 = Instant::now();
        hooks.start_task(i, &model)?;
        let report = train(
            &model,
            &task.train,
            &task.val,
            &task_config(train_config, seed, i),
            hooks.as_mut(),
            progress.training(),
        )?;
        records.push(TaskRecord {
            level: (!task.level.is_nan()).then_some(task.level),
            train_samples: task.train.len(),
            epochs_run: report.epochs_run,
            best_epoch: report.best_epoch,
            best_val_loss: report.best_val_loss,
            seconds: t0.elapsed().as_secs_f64(),
        });
        last_predictions.clear();
        let mut row = Vec::with_capacity(tasks.len());
        for t in tasks {
            let preds = model.predict(&t.test, 64)?;
            row.push(metrics_of(&model_config, &preds, &t.test));
            last_predictions.push(preds);
        }
        matrix.push(row);
    }
    let mut union = MetricsBuilder::new(model_config.grid);
    for (t, preds) in tasks.iter().zip(&last_predictions) {
        for (out, label) in preds
            .chunks_exact(model_config.grid.len())
            .zip(&t.test.grids)
        {
            union.add(out, label);
        }
    }
    Ok(SequenceResult {
        method,
        seed,
        levels: tasks.iter().map(|t| t.level).collect(),
        matrix,
        final_metrics: union.finish(),
        tasks: records,
        seconds: started.elapsed().as_secs_f64(),
    })
}

fn metrics_of(config: &PencilNetConfig, preds: &[f32], set: &SampleSet) -> Metrics {
    let mut b = MetricsBuilder::new(config.grid);
    for (out, label) in preds.chunks_exact(config.grid.len()).zip(&set.grids) {
        b.add(out, label);
    }
    b.finish()
}

/// Every task's samples in one task (Offline's joint training); its level is NaN.
fn join(tasks: &[Task]) -> Task {
    let mut joint = Task {
        level: f64::NAN,
        train: SampleSet::default(),
        val: SampleSet::default(),
        test: SampleSet::default(),
    };
    for t in tasks {
        joint.train.append(&t.train);
        joint.val.append(&t.val);
        joint.test.append(&t.test);
    }
    joint
}

/// Progress of a sequence: a task starts, then its training reports.
pub trait SequenceProgress {
    fn task(&mut self, _index: usize, _tasks: usize, _level: f64) {}
    fn training(&mut self) -> &mut dyn Progress;
}

impl SequenceProgress for crate::train::Silent {
    fn training(&mut self) -> &mut dyn Progress {
        self
    }
}

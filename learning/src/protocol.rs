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

use crate::checkpoint::{self, CheckpointMeta};
use crate::data::{SampleSet, SplitPart, open_split};
use crate::methods::{MethodKind, MethodParams, build};
use crate::metrics::{Metrics, MetricsBuilder};
use crate::optim::OptimiserState;
use crate::train::{Method, Progress, TrainConfig, TrainedModel, train};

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
        tasks.push(Task::load(&ds, &split, level, model, &mut skipped));
    }
    Ok((tasks, skipped))
}

/// Like [`load_tasks`], but every level split by the same frame indices: the first
/// level's split, applied to each. With the same flights at every level (`synth
/// --same-flights`), each level's test set is then the same poses under other light, and
/// no level's training set holds another's test poses. Levels flown otherwise (other
/// poses or frame counts) are refused.
pub fn load_paired_tasks(
    root: &Path,
    levels: &[f64],
    split_seed: u64,
    fractions: SplitFractions,
    model: &PencilNetConfig,
) -> std::result::Result<(Vec<Task>, Vec<Issue>), String> {
    let first = *levels.first().ok_or("no level given")?;
    let (ds, split) =
        open_split(root, &[first], split_seed, fractions).map_err(|e| e.to_string())?;
    let [seq] = ds.sequences.as_slice() else {
        return Err(format!(
            "{}: paired levels need one sequence per level, {first} % has {}",
            root.display(),
            ds.sequences.len()
        ));
    };
    let frames = seq.frame_count;
    let poses = seq.poses.clone();
    let mut skipped = Vec::new();
    let mut tasks = Vec::new();
    for &level in levels {
        let (ds, _) =
            open_split(root, &[level], split_seed, fractions).map_err(|e| e.to_string())?;
        match ds.sequences.as_slice() {
            [s] if s.frame_count == frames && s.poses == poses => {}
            other => {
                return Err(format!(
                    "{}: {level} % is not the same flights as {first} % ({} sequences, {} frames against {frames}, or other poses): render with --same-flights",
                    root.display(),
                    other.len(),
                    other.first().map_or(0, |s| s.frame_count)
                ));
            }
        }
        tasks.push(Task::load(&ds, &split, level, model, &mut skipped));
    }
    Ok((tasks, skipped))
}

impl Task {
    /// Level `level`'s samples of `dataset` as `split` divides them.
    fn load(
        dataset: &gatelight_dataset::collection::Dataset,
        split: &gatelight_dataset::collection::Split,
        level: f64,
        model: &PencilNetConfig,
        skipped: &mut Vec<Issue>,
    ) -> Self {
        let load = |part: SplitPart, skipped: &mut Vec<Issue>| {
            SampleSet::load(dataset, &part.refs(split), model.grid, skipped)
        };
        Self {
            level,
            train: load(SplitPart::Train, skipped),
            val: load(SplitPart::Validation, skipped),
            test: load(SplitPart::Test, skipped),
        }
    }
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

/// A run's figures after its first tasks, kept in its checkpoint with the weights and
/// the memory, so that a stopped run goes on from the next task and ends with the
/// result it would have had straight through.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SequenceState {
    pub method: MethodKind,
    pub seed: u64,
    /// Every task's level, in learning order (what the run is over).
    pub levels: Vec<f64>,
    /// The matrix's rows of the tasks learnt so far.
    pub matrix: Vec<Vec<Metrics>>,
    pub tasks: Vec<TaskRecord>,
    /// Seconds spent so far, over every sitting.
    pub seconds: f64,
}

/// The key of a run's replay memory in its checkpoint.
const REPLAY: &str = "replay";

/// Writes the run's state after its finished tasks to `path` (whole, then renamed).
fn save_state(
    path: &Path,
    model: &TrainedModel,
    method: &dyn Method,
    state: SequenceState,
) -> Result<()> {
    let meta = CheckpointMeta {
        format: checkpoint::FORMAT.into(),
        method: state.method.key().into(),
        step: state.tasks.len() as u64,
        weights_version: 0,
        generation: 0,
        frames: 0,
        published_loss: None,
        memories: Default::default(),
        sequence: Some(state),
    };
    let memories: Vec<(&str, &crate::methods::MemoryBuffer)> =
        method.memory().map(|m| (REPLAY, m)).into_iter().collect();
    // Each task starts with a fresh optimiser: no moments to keep.
    let optimiser = OptimiserState::default();
    checkpoint::save(path, &meta, &model.snapshot()?, &optimiser, &memories)?;
    Ok(())
}

/// The state in `path` put back into `model` and `method`, if it is a checkpoint of
/// this very run; otherwise says why not (the run then starts from its first task).
fn resume_state(
    path: &Path,
    model: &TrainedModel,
    method: &mut dyn Method,
    expected: (MethodKind, u64, &[f64]),
) -> std::result::Result<SequenceState, String> {
    let mut ck = checkpoint::load(path).map_err(|e| e.to_string())?;
    let state = ck
        .meta
        .sequence
        .take()
        .ok_or("it is a learner's checkpoint, not a study run's")?;
    let (kind, seed, levels) = expected;
    if (state.method, state.seed, state.levels.as_slice()) != (kind, seed, levels) {
        return Err(format!(
            "it holds {} seed {} over levels {:?}, not {kind} seed {seed} over {levels:?}",
            state.method, state.seed, state.levels
        ));
    }
    if state.matrix.len() != state.tasks.len() {
        return Err("its matrix and its tasks differ in length".into());
    }
    match (method.memory_mut(), ck.memories.remove(REPLAY)) {
        (Some(memory), Some(stored)) => *memory = stored,
        (None, None) => {}
        _ => return Err("its replay memory does not match the method's".into()),
    }
    model.restore(&ck.weights).map_err(|e| e.to_string())?;
    Ok(state)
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
/// shuffling, the memory's draws). With `checkpoint`, the run's state is written there
/// after each task, and a run that finds its own state there goes on from the task
/// after it, to the same result as straight through.
#[allow(clippy::too_many_arguments)]
pub fn run_sequence(
    tasks: &[Task],
    method: MethodKind,
    params: &MethodParams,
    train_config: &TrainConfig,
    model_config: PencilNetConfig,
    seed: u64,
    device: &Device,
    checkpoint: Option<&Path>,
    progress: &mut dyn SequenceProgress,
) -> Result<SequenceResult> {
    let started = Instant::now();
    let fresh = || -> Result<_> {
        let model = TrainedModel::new(model_config, seed, device)?;
        Ok((model, build(method, params, train_config.batch_size, seed)))
    };
    let (mut model, mut hooks) = fresh()?;
    let levels: Vec<f64> = tasks.iter().map(|t| t.level).collect();
    let mut matrix = Vec::new();
    let mut records = Vec::new();
    let mut seconds_before = 0.0;
    if let Some(path) = checkpoint.filter(|p| p.exists()) {
        match resume_state(path, &model, hooks.as_mut(), (method, seed, &levels)) {
            Ok(state) => {
                tracing::info!(
                    "{}: going on after {} of its tasks",
                    path.display(),
                    state.tasks.len()
                );
                matrix = state.matrix;
                records = state.tasks;
                seconds_before = state.seconds;
                progress.resumed(records.len());
            }
            Err(why) => {
                tracing::warn!(
                    "{}: {why}; the run starts from its first task",
                    path.display()
                );
                // The model or the memory may hold part of what was read.
                (model, hooks) = fresh()?;
            }
        }
    }
    let joint;
    let steps: Vec<&Task> = if method == MethodKind::Offline {
        joint = join(tasks);
        vec![&joint]
    } else {
        tasks.iter().collect()
    };
    let mut last_predictions = Vec::new();
    for (i, task) in steps.iter().enumerate().skip(records.len()) {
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
        if let Some(path) = checkpoint {
            let state = SequenceState {
                method,
                seed,
                levels: levels.clone(),
                matrix: matrix.clone(),
                tasks: records.clone(),
                seconds: seconds_before + started.elapsed().as_secs_f64(),
            };
            save_state(path, &model, hooks.as_ref(), state)?;
        }
    }
    // Resumed after its last task: the final figures from the weights it ended with.
    if last_predictions.is_empty() {
        for t in tasks {
            last_predictions.push(model.predict(&t.test, 64)?);
        }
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
        levels,
        matrix,
        final_metrics: union.finish(),
        tasks: records,
        seconds: seconds_before + started.elapsed().as_secs_f64(),
    })
}

/// One row of the transfer matrix: a detector trained on one level alone, judged on
/// every level's test set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransferRow {
    pub train_level: f64,
    pub seed: u64,
    pub record: TaskRecord,
    /// The levels judged, and the metrics on each one's test set.
    pub levels: Vec<f64>,
    pub metrics: Vec<Metrics>,
}

/// Trains a fresh model on `train_task` alone (plain training, as Naive's first task)
/// and judges it on each of `tasks`' test sets, seeded by `seed`.
pub fn transfer_row(
    train_task: &Task,
    tasks: &[Task],
    train_config: &TrainConfig,
    model_config: PencilNetConfig,
    seed: u64,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<TransferRow> {
    let t0 = Instant::now();
    let model = TrainedModel::new(model_config, seed, device)?;
    let mut hooks = build(
        MethodKind::Naive,
        &MethodParams::default(),
        train_config.batch_size,
        seed,
    );
    hooks.start_task(0, &model)?;
    let report = train(
        &model,
        &train_task.train,
        &train_task.val,
        &task_config(train_config, seed, 0),
        hooks.as_mut(),
        progress,
    )?;
    let record = TaskRecord {
        level: Some(train_task.level),
        train_samples: train_task.train.len(),
        epochs_run: report.epochs_run,
        best_epoch: report.best_epoch,
        best_val_loss: report.best_val_loss,
        seconds: t0.elapsed().as_secs_f64(),
    };
    let mut metrics = Vec::with_capacity(tasks.len());
    for t in tasks {
        let preds = model.predict(&t.test, 64)?;
        metrics.push(metrics_of(&model_config, &preds, &t.test));
    }
    Ok(TransferRow {
        train_level: train_task.level,
        seed,
        record,
        levels: tasks.iter().map(|t| t.level).collect(),
        metrics,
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
    /// The run goes on from a checkpoint after its first `_tasks_done` tasks.
    fn resumed(&mut self, _tasks_done: usize) {}
    fn task(&mut self, _index: usize, _tasks: usize, _level: f64) {}
    fn training(&mut self) -> &mut dyn Progress;
}

impl SequenceProgress for crate::train::Silent {
    fn training(&mut self) -> &mut dyn Progress {
        self
    }
}

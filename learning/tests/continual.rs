//! The continual-learning methods and their protocol on real (rendered) samples: replay
//! and distillation terms, steps equal to Naive's where they must be, the teacher's
//! independence, feature gradients against candle's autograd, early stopping.

mod common;

use candle_core::{Device, Tensor};
use common::tiny_set;
use gatelight_learning::data::SampleSet;
use gatelight_learning::methods::{Der, Er, FeatKd, MemoryBuffer, MethodKind, MethodParams};
use gatelight_learning::methods::{PredKd, Teacher};
use gatelight_learning::protocol::{SequenceProgress, SequenceResult, Task, run_sequence};
use gatelight_learning::train::Progress;
use gatelight_learning::train::{
    Batch, Joined, Method, Objective, Plain, Silent, TrainConfig, TrainedModel, step_groups, train,
};
use gatelight_network::spec::{FILTERS, PencilNetConfig};
use gatelight_network::training::TrainingNet;

fn config() -> PencilNetConfig {
    PencilNetConfig {
        bn_momentum: 0.1,
        ..PencilNetConfig::default()
    }
}

fn batch_of<'a>(x: &'a [f32], y: &'a [f32], idx: &'a [usize]) -> Batch<'a> {
    Batch {
        images: x,
        grids: y,
        indices: idx,
    }
}

/// A memory of `n` samples whose images are filled with their index, so a draw can be
/// read back.
fn numbered_memory(n: usize, capacity: usize) -> MemoryBuffer {
    let g = config().grid;
    let px = g.width * g.height;
    let mut m = MemoryBuffer::new(capacity, 5);
    let x: Vec<f32> = (0..n).flat_map(|i| vec![i as f32; px]).collect();
    let y = vec![0f32; n * g.len()];
    let idx: Vec<usize> = (0..n).collect();
    m.offer_batch(&batch_of(&x, &y, &idx), &y);
    m
}

fn ids(images: &[f32]) -> Vec<usize> {
    let g = config().grid;
    images
        .chunks_exact(g.width * g.height)
        .map(|c| c[0] as usize)
        .collect()
}

#[test]
fn derpp_draws_twice_independently() {
    let mut der = Der::new(numbered_memory(16, 16), 4, 0.1, Some(0.5));
    let g = config().grid;
    let (x, y) = (vec![0f32; g.width * g.height], vec![0f32; g.len()]);
    let (mut differ, mut overlap) = (false, false);
    for _ in 0..50 {
        let terms = der.terms(&batch_of(&x, &y, &[0])).unwrap();
        assert_eq!(terms.replays.len(), 2);
        let (a, b) = (&terms.replays[0], &terms.replays[1]);
        assert!(
            matches!(a.objective, Objective::Outputs { weight, .. } if (weight - 0.1).abs() < 1e-12)
        );
        assert!(
            matches!(b.objective, Objective::Gate { indicator: None, weight, .. } if (weight - 0.5).abs() < 1e-12)
        );
        assert!(
            !a.joined && !b.joined,
            "DER++'s replays get their own passes"
        );
        let (mut ia, mut ib) = (ids(&a.images), ids(&b.images));
        ia.sort();
        ib.sort();
        for d in [&ia, &ib] {
            let mut u = d.clone();
            u.dedup();
            assert_eq!(u.len(), 4, "duplicates inside one draw: {d:?}");
        }
        differ |= ia != ib;
        overlap |= ia.iter().any(|i| ib.contains(i));
    }
    assert!(differ, "the two draws were always the same");
    assert!(
        overlap,
        "the two draws never shared a sample: not independent"
    );
}

#[test]
fn der_replays_the_stored_outputs_and_the_memory_stores_what_the_step_saw() {
    let g = config().grid;
    let px = g.width * g.height;
    let mut der = Der::new(MemoryBuffer::new(8, 1), 8, 0.3, None);
    let x: Vec<f32> = (0..3).flat_map(|i| vec![i as f32 / 4.0; px]).collect();
    let y: Vec<f32> = (0..3 * g.len()).map(|i| (i % 7) as f32).collect();
    let out: Vec<f32> = (0..3 * g.len()).map(|i| i as f32 * 0.01).collect();
    assert!(
        der.terms(&batch_of(&x, &y, &[0, 1, 2]))
            .unwrap()
            .replays
            .is_empty()
    );
    der.after_step(&batch_of(&x, &y, &[0, 1, 2]), &out).unwrap();
    let items = der.memory().unwrap().reservoir().items().to_vec();
    assert_eq!(items.len(), 3);
    for (i, m) in items.iter().enumerate() {
        assert_eq!(m.image, x[i * px..(i + 1) * px]);
        assert_eq!(m.labels, y[i * g.len()..(i + 1) * g.len()]);
        assert_eq!(m.outputs, out[i * g.len()..(i + 1) * g.len()]);
    }
    let terms = der.terms(&batch_of(&x, &y, &[0])).unwrap();
    assert_eq!(terms.replays.len(), 1, "DER has no label replay");
    let r = &terms.replays[0];
    let Objective::Outputs { target: z, .. } = &r.objective else {
        panic!("DER replays outputs");
    };
    // Clamped to the three stored samples, each with its own stored outputs.
    assert_eq!(r.images.len(), 3 * px);
    for k in 0..3 {
        let img = &r.images[k * px..(k + 1) * px];
        let slot = items.iter().position(|m| m.image == img).unwrap();
        assert_eq!(z[k * g.len()..(k + 1) * g.len()], items[slot].outputs);
    }
}

#[test]
fn er_concatenates_the_replay_with_the_current_batch() {
    let g = config().grid;
    let px = g.width * g.height;
    let mut er = Er::new(numbered_memory(6, 6), 4);
    let x = vec![0.5f32; 2 * px];
    let y = vec![1f32; 2 * g.len()];
    let terms = er.terms(&batch_of(&x, &y, &[0, 1])).unwrap();
    let mut joined = Joined::default();
    let groups = step_groups(&x, &y, &terms, &mut joined).unwrap();
    assert_eq!(groups.len(), 1, "ER runs one forward pass");
    assert_eq!(groups[0].images.len(), 6 * px);
    assert_eq!(&groups[0].images[..2 * px], &x[..]);
    assert_eq!(groups[0].objectives.len(), 1, "one mean loss");
    match &groups[0].objectives[0] {
        Objective::Gate { target, weight, .. } => {
            assert_eq!(target.len(), 6 * g.len());
            assert_eq!(&target[..2 * g.len()], &y[..]);
            assert_eq!(*weight, 1.0);
        }
        _ => panic!("ER's loss is the gate loss"),
    }
}

/// Trainable parameters of a model (everything but the running statistics).
fn trainable(model: &TrainedModel) -> Vec<(String, Vec<f32>)> {
    model
        .snapshot()
        .unwrap()
        .into_iter()
        .filter(|(n, _)| !n.contains("running_"))
        .map(|(n, t)| (n, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect()
}

/// With alpha = beta = 0 the replayed samples add exactly nothing to the gradients, so
/// the trainable parameters follow Naive's bit for bit. (The running statistics do
/// differ: the replayed batches pass through batch norm in train mode, as in the DER
/// authors' code.) One thread, so the sums run in the same order.
#[test]
fn der_and_derpp_with_zero_weights_take_naives_steps() {
    let (set, _dir) = tiny_set(24, 21);
    let cfg = TrainConfig {
        max_epochs: 2,
        patience: 5,
        batch_size: 8,
        seed: 3,
        ..TrainConfig::default()
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    pool.install(|| {
        let run = |method: &mut dyn Method| {
            let model = TrainedModel::new(config(), 2, &Device::Cpu).unwrap();
            train(
                &model,
                &set,
                &SampleSet::default(),
                &cfg,
                method,
                &mut Silent,
            )
            .unwrap();
            trainable(&model)
        };
        let naive = run(&mut Plain);
        let der = run(&mut Der::new(MemoryBuffer::new(16, 1), 8, 0.0, None));
        let derpp = run(&mut Der::new(MemoryBuffer::new(16, 1), 8, 0.0, Some(0.0)));
        assert!(naive == der, "DER with alpha = 0 left Naive's path");
        assert!(
            naive == derpp,
            "DER++ with alpha = beta = 0 left Naive's path"
        );
        // And the replay does change the step once it weighs something.
        let weighted = run(&mut Der::new(MemoryBuffer::new(16, 1), 8, 0.3, Some(0.5)));
        assert!(naive != weighted, "a weighted replay changed nothing");
    });
}

#[test]
fn a_student_step_leaves_the_teachers_outputs_bit_identical() {
    let (set, _dir) = tiny_set(16, 22);
    let model = TrainedModel::new(config(), 7, &Device::Cpu).unwrap();
    let mut teacher = Teacher::snapshot(&model).unwrap();
    let idx: Vec<usize> = (0..4).collect();
    let (x, _) = set.batch_values(&idx);
    let (before, feats_before) = teacher.run(&x, &[0, 5]).unwrap();
    let student_before = model.predict(&set, 8).unwrap();
    let cfg = TrainConfig {
        max_epochs: 1,
        batch_size: 8,
        ..TrainConfig::default()
    };
    train(
        &model,
        &set,
        &SampleSet::default(),
        &cfg,
        &mut Plain,
        &mut Silent,
    )
    .unwrap();
    let (after, feats_after) = teacher.run(&x, &[0, 5]).unwrap();
    assert!(
        before == after,
        "the teacher's outputs moved with the student"
    );
    assert!(feats_before == feats_after, "the teacher's features moved");
    assert!(
        student_before != model.predict(&set, 8).unwrap(),
        "the student did not move, so the test shows nothing"
    );
    // The teacher is the model as it was: its outputs are the model's eval outputs then.
    let g = config().grid;
    for (a, b) in before.iter().zip(&student_before[..4 * g.len()]) {
        assert!((a - b).abs() <= 1e-6 * b.abs().max(1.0), "{a} vs {b}");
    }
}

#[test]
fn predkd_trains_towards_the_teacher_with_its_clamped_confidences() {
    let (set, _dir) = tiny_set(8, 23);
    let model = TrainedModel::new(config(), 8, &Device::Cpu).unwrap();
    let idx: Vec<usize> = (0..4).collect();
    let (x, y) = set.batch_values(&idx);
    let mut kd = PredKd::new(0.7);
    kd.start_task(0, &model).unwrap();
    let t0 = kd.terms(&batch_of(&x, &y, &idx)).unwrap();
    assert!(t0.current.is_empty(), "no teacher on the first task");
    kd.start_task(1, &model).unwrap();
    let terms = kd.terms(&batch_of(&x, &y, &idx)).unwrap();
    let (want, _) = Teacher::snapshot(&model).unwrap().run(&x, &[]).unwrap();
    let [
        Objective::Gate {
            target,
            indicator: Some(ind),
            weight,
        },
    ] = terms.current.as_slice()
    else {
        panic!("PredKD adds one gate-loss term with an indicator");
    };
    assert_eq!(*weight, 0.7);
    assert_eq!(target, &want);
    assert_eq!(ind.len(), want.len() / 5);
    assert!(
        want.chunks_exact(5).any(|c| c[0] < 0.0),
        "no negative confidence to clamp"
    );
    for (i, c) in ind.iter().zip(want.chunks_exact(5)) {
        assert_eq!(*i, c[0].max(0.0));
    }
}

#[test]
fn featkd_distils_every_block_by_default() {
    let (set, _dir) = tiny_set(8, 24);
    let model = TrainedModel::new(config(), 9, &Device::Cpu).unwrap();
    let idx: Vec<usize> = (0..3).collect();
    let (x, y) = set.batch_values(&idx);
    let p = MethodParams::default();
    let mut kd = FeatKd::new(p.featkd_lambda, p.featkd_blocks.clone());
    kd.start_task(1, &model).unwrap();
    let terms = kd.terms(&batch_of(&x, &y, &idx)).unwrap();
    assert_eq!(terms.current.len(), FILTERS.len());
    let g = config().grid;
    let (mut h, mut w) = (g.height, g.width);
    for (b, t) in terms.current.iter().enumerate() {
        if b < 5 {
            h /= 2;
            w /= 2;
        }
        let Objective::Features { block, target, .. } = t else {
            panic!("FeatKD's terms are on features");
        };
        assert_eq!(*block, b);
        assert_eq!(target.len(), 3 * FILTERS[b] * h * w, "block {b}");
    }
}

/// The gradient a feature term injects, through the hand-written backward pass, against
/// candle's autograd on the same weights and loss. Random images: pencil images have
/// flat regions whose pool windows tie, and candle's pool backward feeds every tied
/// pixel where ours (TensorFlow's) feeds the first. Compared as a whole (relative norm
/// of the difference).
#[test]
fn feature_gradients_match_candle_autograd() {
    use rand::{Rng, SeedableRng};
    let dev = Device::Cpu;
    let model = TrainedModel::new(config(), 10, &dev).unwrap();
    let g = config().grid;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(25);
    let x: Vec<f32> = (0..3 * g.width * g.height).map(|_| rng.random()).collect();
    let weight = 0.8f64;
    for block in [0usize, 2, 5] {
        let mut net = TrainingNet::from_tensors(&model.snapshot().unwrap(), &config()).unwrap();
        net.forward_train(&[&x]).unwrap();
        let feats = net.features(block).to_vec();
        let target: Vec<f32> = feats
            .iter()
            .enumerate()
            .map(|(i, v)| v * 0.5 + (i % 3) as f32 * 0.01)
            .collect();
        let n = feats.len() as f32;
        let d: Vec<f32> = feats
            .iter()
            .zip(&target)
            .map(|(s, t)| weight as f32 * 2.0 * (s - t) / n)
            .collect();
        let zeros = vec![0f32; net.outputs().len()];
        let mut inject: Vec<Option<&[f32]>> = vec![None; block + 1];
        inject[block] = Some(&d);
        net.backward_with_features(&zeros, &inject, false).unwrap();

        let xt = Tensor::from_slice(&x, (3, 1, g.height, g.width), &dev).unwrap();
        let f = model.net.forward_features(&xt, true, true).unwrap();
        let tt = Tensor::from_slice(&target, f.blocks[block].shape(), &dev).unwrap();
        let loss = ((&f.blocks[block] - tt)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap()
            * weight)
            .unwrap();
        let grads = loss.backward().unwrap();
        let (mut diff, mut norm) = (0f64, 0f64);
        let data = model.varmap.data().lock().unwrap();
        for s in net.slots() {
            if s.name.contains("running_") || s.name.contains("conv.bias") {
                continue;
            }
            let var = &data[&s.name];
            let want: Vec<f32> = match grads.get(var.as_tensor()) {
                Some(t) => t.flatten_all().unwrap().to_vec1().unwrap(),
                None => vec![0.0; s.range.len()],
            };
            for (a, b) in net.grads()[s.range.clone()].iter().zip(&want) {
                diff += ((a - b) as f64).powi(2);
                norm += (*b as f64).powi(2);
            }
        }
        assert!(norm > 0.0, "block {block}: no gradient reached the weights");
        let rel = (diff / norm).sqrt();
        assert!(
            rel < 1e-3,
            "block {block}: relative gradient difference {rel}"
        );
    }
}

#[test]
fn early_stopping_restores_the_best_weights_and_the_schedule_gives_its_rates() {
    use gatelight_learning::optim::Schedule;
    let (set, _d1) = tiny_set(24, 26);
    let (val, _d2) = tiny_set(12, 27);
    let model = TrainedModel::new(config(), 11, &Device::Cpu).unwrap();
    let schedule: Schedule =
        toml::from_str("steps = [[0, 0.003], [2, 0.0005], [4, 0.0001]]").unwrap();
    let cfg = TrainConfig {
        max_epochs: 6,
        patience: 2,
        batch_size: 8,
        seed: 4,
        schedule: schedule.clone(),
        ..TrainConfig::default()
    };
    let report = train(&model, &set, &val, &cfg, &mut Plain, &mut Silent).unwrap();
    for e in &report.epochs {
        let want = [0.003, 0.003, 0.0005, 0.0005, 0.0001, 0.0001][e.epoch];
        assert_eq!(e.lr, want, "epoch {}", e.epoch);
    }
    let best = report
        .epochs
        .iter()
        .min_by(|a, b| {
            a.val_loss
                .total_cmp(&b.val_loss)
                .then(a.epoch.cmp(&b.epoch))
        })
        .unwrap();
    assert_eq!(report.best_epoch, best.epoch);
    let (loss, _) = model.evaluate(&val, &cfg.loss, 64).unwrap();
    assert!(
        (loss - best.val_loss).abs() <= 1e-9 * best.val_loss.abs().max(1.0),
        "restored weights give validation loss {loss}, the best epoch had {}",
        best.val_loss
    );
    if report.stopped_early {
        assert_eq!(report.epochs_run, best.epoch + 1 + cfg.patience);
    }
}

fn tasks() -> (Vec<Task>, Vec<tempfile::TempDir>) {
    let mut dirs = Vec::new();
    let mut tasks = Vec::new();
    for (i, level) in [100.0, 20.0, 10.0].into_iter().enumerate() {
        let (all, d) = tiny_set(10, 30 + i as u64);
        dirs.push(d);
        let pick = |r: std::ops::Range<usize>| {
            let mut s = SampleSet::default();
            for i in r {
                s.pencil.push(all.pencil[i].clone());
                s.grids.push(all.grids[i].clone());
                s.light.push(level);
                s.ids.push(all.ids[i].clone());
            }
            s
        };
        tasks.push(Task {
            level,
            train: pick(0..6),
            val: pick(6..8),
            test: pick(8..10),
        });
    }
    (tasks, dirs)
}

/// The tiny sequences' training (batch 4, `max_epochs` a task) and a memory of 4.
fn sequence_settings(max_epochs: usize) -> (TrainConfig, MethodParams) {
    let cfg = TrainConfig {
        max_epochs,
        patience: 1,
        batch_size: 4,
        ..TrainConfig::default()
    };
    let params = MethodParams {
        buffer: 4,
        ..MethodParams::default()
    };
    (cfg, params)
}

#[test]
fn a_sequence_keeps_the_full_matrix_and_offline_one_row() {
    let (tasks, _dirs) = tasks();
    let (cfg, params) = sequence_settings(1);
    let run = |m| {
        run_sequence(
            &tasks,
            m,
            &params,
            &cfg,
            config(),
            1,
            &Device::Cpu,
            None,
            &mut Silent,
        )
        .unwrap()
    };
    let derpp = run(MethodKind::DerPp);
    assert_eq!(derpp.levels, vec![100.0, 20.0, 10.0]);
    assert_eq!(derpp.matrix.len(), 3);
    assert!(derpp.matrix.iter().all(|r| r.len() == 3));
    assert!(
        derpp
            .matrix
            .iter()
            .all(|r| r.iter().all(|m| m.samples == 2))
    );
    assert_eq!(derpp.final_metrics.samples, 6);
    assert_eq!(derpp.tasks.len(), 3);
    assert_eq!(
        derpp,
        timed_as(run(MethodKind::DerPp), &derpp),
        "the same seed gave another result"
    );
    let offline = run(MethodKind::Offline);
    assert_eq!(offline.matrix.len(), 1);
    assert_eq!(offline.matrix[0].len(), 3);
    assert_eq!(offline.tasks.len(), 1);
    assert_eq!(offline.tasks[0].train_samples, 18);
    assert_eq!(offline.tasks[0].level, None);
}

/// Keeps a copy of the run's checkpoint as each task starts (the state after the task
/// before it).
struct KeepCheckpoints<'a> {
    checkpoint: &'a std::path::Path,
    kept: Vec<Vec<u8>>,
    resumed_after: Option<usize>,
    tasks_started: Vec<usize>,
    silent: Silent,
}

impl<'a> KeepCheckpoints<'a> {
    fn new(checkpoint: &'a std::path::Path) -> Self {
        Self {
            checkpoint,
            kept: Vec::new(),
            resumed_after: None,
            tasks_started: Vec::new(),
            silent: Silent,
        }
    }
}

impl SequenceProgress for KeepCheckpoints<'_> {
    fn resumed(&mut self, tasks_done: usize) {
        self.resumed_after = Some(tasks_done);
    }

    fn task(&mut self, index: usize, _tasks: usize, _level: f64) {
        self.tasks_started.push(index);
        if index > 0 {
            self.kept.push(std::fs::read(self.checkpoint).unwrap());
        }
    }

    fn training(&mut self) -> &mut dyn Progress {
        &mut self.silent
    }
}

/// The result with its times, which differ between runs, set to those of `like`.
fn timed_as(mut r: SequenceResult, like: &SequenceResult) -> SequenceResult {
    r.seconds = like.seconds;
    for (a, b) in r.tasks.iter_mut().zip(&like.tasks) {
        a.seconds = b.seconds;
    }
    r
}

#[test]
fn a_run_stopped_after_a_task_goes_on_to_the_result_of_one_straight_through() {
    let (tasks, _dirs) = tasks();
    let (cfg, params) = sequence_settings(2);
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = dir.path().join("run.safetensors");
    let run = |m, progress: &mut dyn SequenceProgress| {
        run_sequence(
            &tasks,
            m,
            &params,
            &cfg,
            config(),
            3,
            &Device::Cpu,
            Some(&checkpoint),
            progress,
        )
        .unwrap()
    };
    // DER++ keeps a memory, FeatKD a teacher taken from the weights at each task's start.
    for method in [MethodKind::DerPp, MethodKind::FeatKd] {
        let _ = std::fs::remove_file(&checkpoint);
        let mut straight = KeepCheckpoints::new(&checkpoint);
        let whole = run(method, &mut straight);
        assert_eq!(straight.tasks_started, vec![0, 1, 2]);
        assert_eq!(straight.resumed_after, None);
        let after_last = std::fs::read(&checkpoint).unwrap();
        for (done, state) in straight.kept.iter().chain([&after_last]).enumerate() {
            let done = done + 1;
            std::fs::write(&checkpoint, state).unwrap();
            let mut resumed = KeepCheckpoints::new(&checkpoint);
            let again = run(method, &mut resumed);
            assert_eq!(resumed.resumed_after, Some(done), "{method}");
            assert_eq!(
                resumed.tasks_started,
                (done..3).collect::<Vec<_>>(),
                "{method}: only the tasks after the checkpoint's are learnt"
            );
            assert_eq!(
                timed_as(again, &whole),
                whole,
                "{method} resumed after {done} tasks"
            );
        }
    }
    // Another run's state is not taken: DER++'s checkpoint given to a Naive run.
    let _ = std::fs::remove_file(&checkpoint);
    let naive_straight = run(MethodKind::Naive, &mut Silent);
    std::fs::remove_file(&checkpoint).unwrap();
    run(MethodKind::DerPp, &mut Silent);
    let mut naive = KeepCheckpoints::new(&checkpoint);
    let from_other = run(MethodKind::Naive, &mut naive);
    assert_eq!(naive.resumed_after, None);
    assert_eq!(naive.tasks_started, vec![0, 1, 2]);
    assert_eq!(timed_as(from_other, &naive_straight), naive_straight);
    // Nor a damaged file.
    std::fs::write(&checkpoint, b"half a checkpoint").unwrap();
    let from_damaged = run(MethodKind::Naive, &mut Silent);
    assert_eq!(timed_as(from_damaged, &naive_straight), naive_straight);
}

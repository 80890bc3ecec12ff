//! The whole model's gradients against finite differences, a short training that learns,
//! and bit-identical weights for the same seed.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use gatelight_learning::data::SampleSet;
use gatelight_learning::loss::{LossWeights, gate_loss};
use gatelight_learning::train::{Plain, Silent, TrainConfig, TrainedModel, train};
use gatelight_network::reference::ReferenceNet;
use gatelight_network::spec::PencilNetConfig;
use rand::{Rng, SeedableRng};

mod common;
use common::tiny_set;

#[test]
fn model_gradients_match_finite_differences() {
    let dev = Device::Cpu;
    let config = PencilNetConfig::default();
    let vm32 = config.init_varmap(11, &dev).unwrap();
    // The same weights in f64, where central differences are precise.
    let vm = VarMap::new();
    {
        let src = vm32.data().lock().unwrap();
        let mut dst = vm.data().lock().unwrap();
        for (name, var) in src.iter() {
            let mut t = var.as_tensor().to_dtype(DType::F64).unwrap();
            if name.ends_with("conv.bias") || name.ends_with("bn.bias") || name == "dense.bias" {
                // Non-zero biases so that their gradients are exercised too.
                t = (t + 0.05).unwrap();
            }
            dst.insert(name.clone(), Var::from_tensor(&t).unwrap());
        }
    }
    let net = ReferenceNet::new(VarBuilder::from_varmap(&vm, DType::F64, &dev), config).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let x: Vec<f64> = (0..2 * 120 * 160).map(|_| rng.random::<f64>()).collect();
    let x = Tensor::from_vec(x, (2, 1, 120, 160), &dev).unwrap();
    let mut y = vec![0f64; 2 * 60];
    y[0..5].copy_from_slice(&[1.0, 0.3, 0.6, 4.0, 0.2]);
    y[60 + 35..60 + 40].copy_from_slice(&[1.0, 0.8, 0.1, 2.5, -0.4]);
    let y = Tensor::from_vec(y, (2, 3, 4, 5), &dev).unwrap();
    let w = LossWeights::default();
    let loss_of = || gate_loss(&net.forward_t(&x, true).unwrap(), &y, &w).unwrap();
    let grads = loss_of().backward().unwrap();
    let probes: [(&str, usize); 10] = [
        ("block1.conv.weight", 13),
        ("block1.conv.weight", 400),
        ("block2.conv.weight", 1234),
        ("block3.conv.bias", 5),
        ("block3.bn.weight", 4),
        ("block4.bn.weight", 2),
        ("block5.bn.bias", 9),
        ("block6.conv.weight", 777),
        ("dense.weight", 4321),
        ("dense.bias", 7),
    ];
    let data = vm.data().lock().unwrap();
    for (name, i) in probes {
        let var = data.get(name).unwrap();
        // A conv bias in front of batch norm is added detached in train mode (its gradient
        // is zero there): no gradient at all is the same as zero.
        let g = grads.get(var.as_tensor()).map_or(0.0, |g| {
            g.flatten_all().unwrap().to_vec1::<f64>().unwrap()[i]
        });
        let orig = var
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let shape = var.as_tensor().shape().clone();
        let at = |delta: f64| {
            let mut v = orig.clone();
            v[i] += delta;
            var.set(&Tensor::from_vec(v, shape.clone(), &dev).unwrap())
                .unwrap();
            let l = loss_of().to_scalar::<f64>().unwrap();
            var.set(&Tensor::from_vec(orig.clone(), shape.clone(), &dev).unwrap())
                .unwrap();
            l
        };
        let h = 1e-5;
        let fd = (at(h) - at(-h)) / (2.0 * h);
        if name.ends_with("conv.bias") {
            // Batch norm removes the mean in train mode: a conv bias in front of it has no
            // gradient at all (docs/MODEL.md, "Network").
            assert!(
                g.abs() < 1e-10 && fd.abs() < 1e-7,
                "{name}[{i}]: {g:e} / {fd:e}, expected 0"
            );
            continue;
        }
        let rel = (fd - g).abs() / fd.abs().max(g.abs()).max(1e-6);
        assert!(
            rel < 1e-4,
            "{name}[{i}]: autograd {g:e} vs finite difference {fd:e} (rel {rel:e})"
        );
    }
}

#[test]
fn short_training_learns_more_than_the_mean() {
    let (set, _dir) = tiny_set(48, 3);
    let dev = Device::Cpu;
    let config = PencilNetConfig {
        bn_momentum: 0.1,
        ..PencilNetConfig::default()
    };
    let model = TrainedModel::new(config, 1, &dev).unwrap();
    let w = LossWeights::default();
    let (before, _) = model.evaluate(&set, &w, 64).unwrap();
    let cfg = TrainConfig {
        max_epochs: 8,
        patience: 8,
        batch_size: 16,
        seed: 1,
        ..TrainConfig::default()
    };
    let report = train(
        &model,
        &set,
        &SampleSet::default(),
        &cfg,
        &mut Plain,
        &mut Silent,
    )
    .unwrap();
    assert_eq!(report.epochs_run, 8);
    let (after, _) = model.evaluate(&set, &w, 64).unwrap();
    // The baseline that knows only the data: the mean label grid for every image.
    let n = set.len();
    let mut mean = vec![0f32; 60];
    for g in &set.grids {
        for (m, v) in mean.iter_mut().zip(g) {
            *m += v / n as f32;
        }
    }
    let mean_pred = Tensor::from_vec(mean.repeat(n), (n, 3, 4, 5), &dev).unwrap();
    let labels: Vec<f32> = set.grids.iter().flatten().copied().collect();
    let labels = Tensor::from_vec(labels, (n, 3, 4, 5), &dev).unwrap();
    let mean_loss = gate_loss(&mean_pred, &labels, &w)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64;
    assert!(after < before / 2.0, "loss {before} -> {after}");
    assert!(
        after < mean_loss,
        "trained {after} vs predicting the mean {mean_loss}"
    );
}

#[test]
fn same_seed_gives_bit_identical_weights() {
    let (set, _dir) = tiny_set(20, 4);
    let dev = Device::Cpu;
    let cfg = TrainConfig {
        max_epochs: 2,
        batch_size: 8,
        seed: 9,
        ..TrainConfig::default()
    };
    let run = |seed: u64| {
        let model = TrainedModel::new(PencilNetConfig::default(), seed, &dev).unwrap();
        train(
            &model,
            &set,
            &SampleSet::default(),
            &TrainConfig {
                seed,
                ..cfg.clone()
            },
            &mut Plain,
            &mut Silent,
        )
        .unwrap();
        model.to_safetensors().unwrap()
    };
    let a = run(9);
    assert_eq!(
        a,
        run(9),
        "same seed, same data: the weights must be bit-identical"
    );
    assert_ne!(a, run(10));
}

#[test]
fn a_weight_average_with_decay_zero_is_the_last_step_and_otherwise_is_not() {
    let (set, _dir) = tiny_set(20, 4);
    let dev = Device::Cpu;
    let run = |ema_decay: Option<f64>| {
        let model = TrainedModel::new(PencilNetConfig::default(), 3, &dev).unwrap();
        let report = train(
            &model,
            &set,
            &set,
            &TrainConfig {
                max_epochs: 2,
                patience: 2,
                batch_size: 8,
                seed: 3,
                ema_decay,
                ..TrainConfig::default()
            },
            &mut Plain,
            &mut Silent,
        )
        .unwrap();
        (model.to_safetensors().unwrap(), report.epochs[0].val_loss)
    };
    let (plain, plain_loss) = run(None);
    let (zero, zero_loss) = run(Some(0.0));
    assert_eq!(
        plain, zero,
        "decay 0 must keep exactly the last step's weights"
    );
    assert_eq!(plain_loss, zero_loss);
    let (averaged, averaged_loss) = run(Some(0.9));
    assert_ne!(plain, averaged);
    assert_ne!(
        plain_loss, averaged_loss,
        "validation must see the averaged weights"
    );
}

#[test]
fn weights_load_back_with_identical_outputs() {
    let (set, _dir) = tiny_set(4, 6);
    let dev = Device::Cpu;
    let model = TrainedModel::new(PencilNetConfig::default(), 2, &dev).unwrap();
    let bytes = model.to_safetensors().unwrap();
    let back = TrainedModel::from_safetensors(&bytes, PencilNetConfig::default(), &dev).unwrap();
    assert_eq!(
        model.predict(&set, 4).unwrap(),
        back.predict(&set, 4).unwrap()
    );
    let mut broken = bytes.clone();
    broken.truncate(bytes.len() / 2);
    assert!(TrainedModel::from_safetensors(&broken, PencilNetConfig::default(), &dev).is_err());
}

/// A group of images with their label grids under the gate loss.
fn labelled<'a>(
    images: &'a [f32],
    target: &'a [f32],
    weight: f64,
) -> gatelight_learning::train::Group<'a> {
    gatelight_learning::train::Group {
        images,
        objectives: vec![gatelight_learning::train::Objective::Gate {
            target,
            indicator: None,
            weight,
        }],
    }
}

#[test]
fn cpu_and_candle_steppers_agree() {
    use gatelight_learning::train::{CandleStepper, CpuStepper, Group, Objective, Stepper};
    let (set, _dir) = tiny_set(24, 9);
    let dev = Device::Cpu;
    let config = PencilNetConfig::default();
    let cfg = TrainConfig::default();
    let idx: Vec<usize> = (0..8).collect();
    let (x, y) = set.batch_values(&idx);
    let (bx, by) = set.batch_values(&(8..16).collect::<Vec<_>>());
    let stored: Vec<f32> = (0..by.len()).map(|i| (i % 5) as f32 * 0.2).collect();
    let groups = [
        labelled(&x, &y, 1.0),
        Group {
            images: &bx,
            objectives: vec![
                Objective::Outputs {
                    target: &stored,
                    weight: 0.1,
                },
                Objective::Gate {
                    target: &by,
                    indicator: None,
                    weight: 0.5,
                },
            ],
        },
    ];
    let a = TrainedModel::new(config, 4, &dev).unwrap();
    let b = TrainedModel::new(config, 4, &dev).unwrap();
    let mut cpu = CpuStepper::new(&a, &cfg).unwrap();
    let mut candle = CandleStepper::new(&b, &cfg).unwrap();
    let (l1, l2) = (
        cpu.step(&groups, 1e-3).unwrap(),
        candle.step(&groups, 1e-3).unwrap(),
    );
    assert!((l1 - l2).abs() <= 1e-4 * l2.abs(), "loss {l1} vs {l2}");
    for (p, q) in cpu.outputs().iter().zip(candle.outputs()) {
        assert!(
            (p - q).abs() <= 1e-4 * q.abs().max(1.0),
            "output {p} vs {q}"
        );
    }
}

/// DER++'s step (the batch, a replay matched to stored outputs, a replay with labels) with
/// its first two groups side by side on two copies of the network is the step of one
/// group after the other: the same outputs and loss, the same gradients to rounding, the
/// same running statistics, two steps running.
#[test]
fn groups_side_by_side_step_as_one_after_the_other() {
    use gatelight_learning::train::{CpuStepper, Group, Objective, Stepper};
    let (set, _dir) = tiny_set(30, 5);
    let (x, y) = set.batch_values(&(0..10).collect::<Vec<_>>());
    let (bx, _) = set.batch_values(&(10..17).collect::<Vec<_>>());
    let (cx, cy) = set.batch_values(&(17..30).collect::<Vec<_>>());
    let cells = y.len() / 10;
    let stored: Vec<f32> = (0..7 * cells)
        .map(|i| ((i * 7) % 11) as f32 * 0.1 - 0.3)
        .collect();
    let groups = [
        labelled(&x, &y, 1.0),
        Group {
            images: &bx,
            objectives: vec![Objective::Outputs {
                target: &stored,
                weight: 0.3,
            }],
        },
        labelled(&cx, &cy, 0.5),
    ];
    let config = PencilNetConfig {
        bn_momentum: 0.1,
        ..PencilNetConfig::default()
    };
    let cfg = TrainConfig {
        l2: 1e-4,
        ..TrainConfig::default()
    };
    // Two threads whatever the machine: the side-by-side path needs them.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    pool.install(|| {
        let model = TrainedModel::new(config, 3, &Device::Cpu).unwrap();
        let mut side = CpuStepper::new(&model, &cfg).unwrap();
        let mut serial = CpuStepper::new(&model, &cfg).unwrap();
        serial.set_parallel_groups(false);
        for step in 0..2 {
            // From the same state, outputs and running statistics are bit-identical and
            // the gradients differ by the order of their sums.
            let (a, b) = (
                side.step(&groups, 1e-3).unwrap(),
                serial.step(&groups, 1e-3).unwrap(),
            );
            assert!(
                (a - b).abs() <= 1e-7 * b.abs(),
                "step {step}: loss {a} vs {b}"
            );
            assert_eq!(side.outputs(), serial.outputs(), "step {step}: outputs");
            let scale = serial.gradients().iter().fold(0f32, |m, g| m.max(g.abs()));
            assert!(scale > 0.0);
            for (i, (p, q)) in side.gradients().iter().zip(serial.gradients()).enumerate() {
                assert!(
                    (p - q).abs() <= 1e-4 * q.abs().max(1e-3 * scale),
                    "step {step}: gradient {i}: {p} vs {q}"
                );
            }
            let (s1, s2) = (side.snapshot().unwrap(), serial.snapshot().unwrap());
            for ((name, t1), (_, t2)) in
                s1.iter().zip(&s2).filter(|(n, _)| n.0.contains("running_"))
            {
                let (v1, v2) = (
                    t1.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                    t2.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                );
                assert_eq!(v1, v2, "step {step}: {name}");
            }
            // The next step from one state again: the copy beside must take the new one.
            serial.restore(&s1).unwrap();
            serial
                .restore_optimiser(&side.optimiser_state().unwrap())
                .unwrap();
        }
    });
}

#[test]
fn mirroring_twice_is_the_identity_and_mirrors_the_labels() {
    use gatelight_learning::train::mirror_sample;
    let spec = PencilNetConfig::default().grid;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let image: Vec<f32> = (0..spec.width * spec.height)
        .map(|_| rng.random())
        .collect();
    let mut grid = vec![0f32; spec.len()];
    // A gate in row 1, column 0, near the left edge of its cell.
    grid[(4) * 5..(4) * 5 + 5].copy_from_slice(&[1.0, 0.25, 0.5, 3.0, 0.4]);
    let (mut im, mut g) = (image.clone(), grid.clone());
    mirror_sample(&mut im, &mut g, &spec);
    assert_eq!(im[0], image[spec.width - 1]);
    // Now in row 1, column 3, near the right edge, facing the other way.
    assert_eq!(&g[7 * 5..7 * 5 + 5], &[1.0, 0.75, 0.5, 3.0, -0.4]);
    assert!(g[4 * 5..4 * 5 + 5].iter().all(|v| *v == 0.0));
    mirror_sample(&mut im, &mut g, &spec);
    assert_eq!(im, image);
    assert_eq!(g, grid);
}

#[test]
fn selection_by_ap_keeps_the_epoch_with_the_best_validation_ap() {
    use gatelight_learning::train::Selection;
    let (set, _d1) = tiny_set(48, 3);
    let (val, _d2) = tiny_set(24, 4);
    let dev = Device::Cpu;
    let config = PencilNetConfig {
        bn_momentum: 0.1,
        ..PencilNetConfig::default()
    };
    let model = TrainedModel::new(config, 1, &dev).unwrap();
    let cfg = TrainConfig {
        max_epochs: 5,
        patience: 5,
        batch_size: 16,
        seed: 1,
        select: Selection::Ap,
        ..TrainConfig::default()
    };
    let report = train(&model, &set, &val, &cfg, &mut Plain, &mut Silent).unwrap();
    let best = report
        .epochs
        .iter()
        .max_by(|a, b| a.val_ap.total_cmp(&b.val_ap).then(b.epoch.cmp(&a.epoch)))
        .unwrap();
    assert_eq!(report.best_epoch, best.epoch, "{:?}", report.epochs);
    let (_, m) = model.evaluate(&val, &cfg.loss, 64).unwrap();
    assert!(
        (m.ap - best.val_ap).abs() < 1e-12,
        "restored weights give AP {}",
        m.ap
    );
    let parsed: TrainConfig = toml::from_str("select = \"ap\"\nmax_epochs = 1\npatience = 1\nbatch_size = 8\nl2 = 0.0\nseed = 0\n[schedule]\nsteps = [[0, 0.001]]\n[loss]\nxy = 5.0\nobj = 5.0\nnoobj = 0.5\ndistance = 5.0\norientation = 5.0\n[adam]\nbeta1 = 0.9\nbeta2 = 0.999\neps = 1e-7\n").unwrap();
    assert_eq!(parsed.select, Selection::Ap);
}

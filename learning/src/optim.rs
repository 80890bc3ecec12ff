//! Adam as Keras runs it, and the learning-rate step schedule.
//!
//! Our own Adam rather than candle's AdamW: its moments are private (no checkpoint can
//! hold them) and its defaults (weight decay 0.01, eps 1e-8) are not Keras's (no decay,
//! eps 1e-7).

use crate::error::Result;
use candle_core::{Tensor, Var, backprop::GradStore};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-7,
        }
    }
}

/// What a checkpoint holds of an Adam: the step count and both moments, flat (the
/// variables' order for [`Adam`], the parameters' for [`FlatAdam`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct OptimiserState {
    pub step: u64,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("optimiser state of {got} values, this optimiser has {want}")]
pub struct StateMismatch {
    pub got: usize,
    pub want: usize,
}

pub struct Adam {
    config: AdamConfig,
    vars: Vec<(Var, Tensor, Tensor)>,
    step: u64,
    lr: f64,
}

impl Adam {
    pub fn new(vars: Vec<Var>, config: AdamConfig, lr: f64) -> Result<Self> {
        let vars = vars
            .into_iter()
            .map(|v| {
                let z = v.as_tensor().zeros_like()?;
                Ok((v, z.clone(), z))
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            config,
            vars,
            step: 0,
            lr,
        })
    }

    pub fn set_learning_rate(&mut self, lr: f64) {
        self.lr = lr;
    }

    pub fn learning_rate(&self) -> f64 {
        self.lr
    }

    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// First and second moments of every variable, in the order given to `new` (what a
    /// checkpoint must hold besides the weights and the step count).
    pub fn moments(&self) -> impl Iterator<Item = (&Tensor, &Tensor)> {
        self.vars.iter().map(|(_, m, v)| (m, v))
    }

    pub fn state(&self) -> Result<OptimiserState> {
        let (mut m, mut v) = (Vec::new(), Vec::new());
        for (_, mt, vt) in &self.vars {
            m.extend(mt.flatten_all()?.to_vec1::<f32>()?);
            v.extend(vt.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(OptimiserState {
            step: self.step,
            m,
            v,
        })
    }

    pub fn restore(&mut self, state: &OptimiserState) -> Result<()> {
        let want: usize = self.vars.iter().map(|(x, _, _)| x.elem_count()).sum();
        if state.m.len() != want || state.v.len() != want {
            return Err(StateMismatch {
                got: state.m.len(),
                want,
            }
            .into());
        }
        let mut at = 0;
        for (var, m, v) in &mut self.vars {
            let (n, shape, dev) = (var.elem_count(), var.shape().clone(), var.device().clone());
            *m = Tensor::from_slice(&state.m[at..at + n], shape.clone(), &dev)?;
            *v = Tensor::from_slice(&state.v[at..at + n], shape, &dev)?;
            at += n;
        }
        self.step = state.step;
        Ok(())
    }

    /// One update from the gradients of `loss`.
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.apply(&grads)
    }

    pub fn apply(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let AdamConfig { beta1, beta2, eps } = self.config;
        let t = self.step as i32;
        let lr_t = self.lr * (1.0 - beta2.powi(t)).sqrt() / (1.0 - beta1.powi(t));
        for (var, m, v) in &mut self.vars {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            // Detached: a moment that kept its op history would chain every step's
            // graph to the next and hold all of them in memory.
            *m = ((m.clone() * beta1)? + (g * (1.0 - beta1))?)?.detach();
            *v = ((v.clone() * beta2)? + (g.sqr()? * (1.0 - beta2))?)?.detach();
            let update = (m.clone() / (v.sqrt()? + eps)?)?;
            var.set(&(var.as_tensor() - (update * lr_t)?)?)?;
        }
        Ok(())
    }
}

/// [`Adam`] on flat `f32` buffers, for the CPU training path: the same update, moments
/// kept as plain vectors (what a checkpoint holds).
pub struct FlatAdam {
    config: AdamConfig,
    m: Vec<f32>,
    v: Vec<f32>,
    step: u64,
}

impl FlatAdam {
    pub fn new(len: usize, config: AdamConfig) -> Self {
        Self {
            config,
            m: vec![0.0; len],
            v: vec![0.0; len],
            step: 0,
        }
    }

    pub fn step_count(&self) -> u64 {
        self.step
    }

    pub fn state(&self) -> OptimiserState {
        OptimiserState {
            step: self.step,
            m: self.m.clone(),
            v: self.v.clone(),
        }
    }

    pub fn restore(&mut self, state: &OptimiserState) -> std::result::Result<(), StateMismatch> {
        if state.m.len() != self.m.len() || state.v.len() != self.v.len() {
            return Err(StateMismatch {
                got: state.m.len(),
                want: self.m.len(),
            });
        }
        self.m.copy_from_slice(&state.m);
        self.v.copy_from_slice(&state.v);
        self.step = state.step;
        Ok(())
    }

    /// One update of the parameters in `ranges` from `grads`, at learning rate `lr`.
    pub fn apply(
        &mut self,
        params: &mut [f32],
        grads: &[f32],
        ranges: &[std::ops::Range<usize>],
        lr: f64,
    ) {
        self.step += 1;
        let AdamConfig { beta1, beta2, eps } = self.config;
        let t = self.step as i32;
        let lr_t = (lr * (1.0 - beta2.powi(t)).sqrt() / (1.0 - beta1.powi(t))) as f32;
        let (b1, b2, eps) = (beta1 as f32, beta2 as f32, eps as f32);
        for r in ranges {
            for i in r.clone() {
                let g = grads[i];
                let m = b1 * self.m[i] + (1.0 - b1) * g;
                let v = b2 * self.v[i] + (1.0 - b2) * g * g;
                self.m[i] = m;
                self.v[i] = v;
                params[i] -= lr_t * m / (v.sqrt() + eps);
            }
        }
    }
}

/// Learning rate by epoch: `(from_epoch, lr)` steps, 0-based epochs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Schedule {
    pub steps: Vec<(usize, f64)>,
}

impl Schedule {
    /// The authors' PencilNet code: 1e-3, 1e-4 from epoch 5, 1e-5 from epoch 8.
    pub fn authors() -> Self {
        Self {
            steps: vec![(0, 1e-3), (5, 1e-4), (8, 1e-5)],
        }
    }

    /// The CL paper's text: 0.1, x0.1 after epochs 5 and 10.
    pub fn paper() -> Self {
        Self {
            steps: vec![(0, 0.1), (5, 0.01), (10, 0.001)],
        }
    }

    pub fn named(name: &str) -> Option<Self> {
        match name {
            "authors" => Some(Self::authors()),
            "paper" => Some(Self::paper()),
            _ => None,
        }
    }

    pub fn lr_at(&self, epoch: usize) -> f64 {
        self.steps
            .iter()
            .rfind(|(e, _)| *e <= epoch)
            .or(self.steps.first())
            .map_or(1e-3, |(_, lr)| *lr)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn schedules_step() {
        let s = Schedule::authors();
        assert_eq!(
            [
                s.lr_at(0),
                s.lr_at(4),
                s.lr_at(5),
                s.lr_at(7),
                s.lr_at(8),
                s.lr_at(99)
            ],
            [1e-3, 1e-3, 1e-4, 1e-4, 1e-5, 1e-5]
        );
        let p = Schedule::paper();
        assert_eq!([p.lr_at(0), p.lr_at(5), p.lr_at(10)], [0.1, 0.01, 0.001]);
    }

    #[test]
    fn first_adam_step_moves_by_the_learning_rate() {
        // With bias correction the first step is lr * g / (|g| + eps_hat) = lr * sign(g).
        let v = Var::from_tensor(&Tensor::new(&[1.0f32, -2.0], &Device::Cpu).unwrap()).unwrap();
        let mut adam = Adam::new(vec![v.clone()], AdamConfig::default(), 0.1).unwrap();
        let loss = v.as_tensor().sqr().unwrap().sum_all().unwrap();
        adam.backward_step(&loss).unwrap();
        let got = v.as_tensor().to_vec1::<f32>().unwrap();
        assert!(
            (got[0] - 0.9).abs() < 1e-5 && (got[1] + 1.9).abs() < 1e-5,
            "{got:?}"
        );
    }

    #[test]
    fn moments_hold_no_graph() {
        // A moment that tracked its ops would keep every step's graph alive (the
        // training run that ran out of 24 GB).
        let v = Var::from_tensor(&Tensor::new(&[1.0f32, 2.0], &Device::Cpu).unwrap()).unwrap();
        let mut adam = Adam::new(vec![v.clone()], AdamConfig::default(), 0.01).unwrap();
        for _ in 0..3 {
            let loss = (v.as_tensor() * 3.0)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap();
            adam.backward_step(&loss).unwrap();
        }
        assert_eq!(adam.step_count(), 3);
        for (m, s) in adam.moments() {
            assert!(!m.track_op() && !s.track_op());
        }
    }

    #[test]
    fn flat_adam_equals_adam() {
        let init = [1.0f32, -2.0, 0.5];
        let v = Var::from_tensor(&Tensor::new(&init, &Device::Cpu).unwrap()).unwrap();
        let mut adam = Adam::new(vec![v.clone()], AdamConfig::default(), 0.01).unwrap();
        let mut flat = FlatAdam::new(3, AdamConfig::default());
        let mut p = init.to_vec();
        for _ in 0..5 {
            // loss = sum(x^3): gradient 3 x^2.
            let cube = (v.as_tensor().sqr().unwrap() * v.as_tensor()).unwrap();
            let loss = cube.sum_all().unwrap();
            adam.backward_step(&loss).unwrap();
            let g: Vec<f32> = p.iter().map(|x| 3.0 * x * x).collect();
            let all = [std::ops::Range { start: 0, end: 3 }];
            flat.apply(&mut p, &g, &all, 0.01);
        }
        let want = v.as_tensor().to_vec1::<f32>().unwrap();
        for (a, b) in p.iter().zip(&want) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        assert_eq!(flat.step_count(), 5);
    }

    #[test]
    fn adam_minimises_a_quadratic() {
        let v = Var::from_tensor(&Tensor::new(&[3.0f32], &Device::Cpu).unwrap()).unwrap();
        let mut adam = Adam::new(vec![v.clone()], AdamConfig::default(), 0.05).unwrap();
        for _ in 0..400 {
            let loss = ((v.as_tensor() - 1.0).unwrap().sqr().unwrap().sum_all()).unwrap();
            adam.backward_step(&loss).unwrap();
        }
        let x = v.as_tensor().to_vec1::<f32>().unwrap()[0];
        assert!((x - 1.0).abs() < 1e-2, "{x}");
    }
}

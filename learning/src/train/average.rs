//! An exponential moving average of the weights (`ema_decay`).

use crate::error::Result;
use candle_core::{Device, Tensor};

/// An exponential moving average of every tensor of the model: `a = d a + (1 - d) w`.
pub(super) struct WeightAverage {
    decay: f32,
    tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
    device: Device,
}

impl WeightAverage {
    pub(super) fn new(decay: f64, start: &[(String, Tensor)]) -> Result<Self> {
        if !(0.0..1.0).contains(&decay) {
            crate::error::bail!("ema_decay {decay} is not within [0, 1)");
        }
        let tensors = start
            .iter()
            .map(|(n, t)| Ok((n.clone(), t.dims().to_vec(), t.flatten_all()?.to_vec1()?)))
            .collect::<Result<_>>()?;
        Ok(Self {
            decay: decay as f32,
            tensors,
            device: start
                .first()
                .map_or(Device::Cpu, |(_, t)| t.device().clone()),
        })
    }

    pub(super) fn update(&mut self, now: &[(String, Tensor)]) -> Result<()> {
        let d = self.decay;
        for ((name, _, a), (n, t)) in self.tensors.iter_mut().zip(now) {
            if name != n {
                crate::error::bail!("weights changed order: {name} against {n}");
            }
            for (a, w) in a.iter_mut().zip(t.flatten_all()?.to_vec1::<f32>()?) {
                *a = d * *a + (1.0 - d) * w;
            }
        }
        Ok(())
    }

    pub(super) fn snapshot(&self) -> Result<Vec<(String, Tensor)>> {
        self.tensors
            .iter()
            .map(|(n, dims, v)| {
                Ok((
                    n.clone(),
                    Tensor::from_slice(v, dims.as_slice(), &self.device)?,
                ))
            })
            .collect()
    }
}

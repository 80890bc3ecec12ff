//! The model under training: its variables on a candle device, snapshots, prediction
//! and evaluation.

use crate::error::Result;
use gatelight_network::spec::normalise_input;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use gatelight_network::inference::InferenceNet;
use gatelight_network::reference::ReferenceNet;
use gatelight_network::spec::PencilNetConfig;
use gatelight_network::weights::{named_tensors, to_safetensors};

use crate::data::SampleSet;
use crate::loss::{LossWeights, gate_loss};
use crate::metrics::{Metrics, MetricsBuilder};

use super::stepper::{is_regularised, is_trainable};

/// The model with its variables.
pub struct TrainedModel {
    pub varmap: VarMap,
    pub net: ReferenceNet,
    pub config: PencilNetConfig,
    pub device: Device,
}

impl TrainedModel {
    pub fn new(config: PencilNetConfig, seed: u64, device: &Device) -> Result<Self> {
        let varmap = config.init_varmap(seed, device)?;
        Self::from_varmap(varmap, config, device)
    }

    fn from_varmap(varmap: VarMap, config: PencilNetConfig, device: &Device) -> Result<Self> {
        let net = ReferenceNet::new(VarBuilder::from_varmap(&varmap, DType::F32, device), config)?;
        Ok(Self {
            varmap,
            net,
            config,
            device: device.clone(),
        })
    }

    /// From safetensors bytes, as trainable variables.
    pub fn from_safetensors(
        bytes: &[u8],
        config: PencilNetConfig,
        device: &Device,
    ) -> Result<Self> {
        let loaded = candle_core::safetensors::load_buffer(bytes, device)?;
        let varmap = VarMap::new();
        {
            let mut data = varmap
                .data()
                .lock()
                .map_err(|_| crate::error::Error::Invalid("varmap lock poisoned".into()))?;
            for (name, shape) in config.tensor_shapes() {
                let t = loaded.get(&name).ok_or_else(|| {
                    crate::error::Error::Invalid(format!("weights lack tensor `{name}`"))
                })?;
                if t.dims() != shape.as_slice() {
                    crate::error::bail!(
                        "tensor `{name}` has shape {:?}, expected {shape:?}",
                        t.dims()
                    );
                }
                data.insert(name, Var::from_tensor(&t.to_dtype(DType::F32)?)?);
            }
        }
        Self::from_varmap(varmap, config, device)
    }

    fn var(&self, name: &str) -> Result<Var> {
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| crate::error::Error::Invalid("varmap lock poisoned".into()))?;
        data.get(name)
            .cloned()
            .ok_or_else(|| crate::error::Error::Invalid(format!("no variable {name}")))
    }

    /// Trainable variables (everything but the batch-norm running statistics).
    pub fn trainable(&self) -> Result<Vec<Var>> {
        self.vars_where(is_trainable)
    }

    /// Conv and dense kernels and biases, the ones the L2 penalty covers.
    pub fn regularised(&self) -> Result<Vec<Var>> {
        self.vars_where(is_regularised)
    }

    fn vars_where(&self, keep: fn(&str) -> bool) -> Result<Vec<Var>> {
        self.config
            .tensor_shapes()
            .iter()
            .filter(|(n, _)| keep(n))
            .map(|(n, _)| self.var(n))
            .collect()
    }

    /// An owned copy of every tensor (it does not follow later updates).
    pub fn snapshot(&self) -> Result<Vec<(String, Tensor)>> {
        Ok(named_tensors(&self.varmap, &self.config)?)
    }

    pub fn restore(&self, snapshot: &[(String, Tensor)]) -> Result<()> {
        for (name, t) in snapshot {
            self.var(name)?.set(t)?;
        }
        Ok(())
    }

    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        Ok(to_safetensors(&self.snapshot()?)?)
    }

    /// Eval-mode outputs for every sample, in order: the folded fast path on the CPU,
    /// candle's ops elsewhere.
    pub fn predict(&self, set: &SampleSet, batch_size: usize) -> Result<Vec<f32>> {
        let g = self.config.grid;
        let mut out = Vec::with_capacity(set.len() * g.len());
        if self.device.is_cpu() {
            let mut fast = InferenceNet::from_tensors(&self.snapshot()?, &self.config)?;
            let mut x = vec![0f32; g.width * g.height];
            let mut y = vec![0f32; g.len()];
            for p in &set.pencil {
                normalise_input(p, &mut x);
                fast.forward(&x, &mut y)?;
                out.extend_from_slice(&y);
            }
            return Ok(out);
        }
        let idx: Vec<usize> = (0..set.len()).collect();
        for chunk in idx.chunks(batch_size.max(1)) {
            let (x, _) = set.batch(chunk, &g, &self.device)?;
            out.extend(
                self.net
                    .forward_t(&x, false)?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
            );
        }
        Ok(out)
    }

    /// Mean gate loss (eval mode) and metrics on a set.
    pub fn evaluate(
        &self,
        set: &SampleSet,
        loss: &LossWeights,
        batch_size: usize,
    ) -> Result<(f64, Metrics)> {
        let g = self.config.grid;
        let preds = self.predict(set, batch_size)?;
        let n = set.len();
        let mut builder = MetricsBuilder::new(g);
        for (i, out) in preds.chunks_exact(g.len()).enumerate() {
            builder.add(out, &set.grids[i]);
        }
        let l = if n == 0 {
            0.0
        } else {
            let p = Tensor::from_vec(preds, (n, g.rows, g.cols, 5), &self.device)?;
            let labels: Vec<f32> = set.grids.iter().flatten().copied().collect();
            let t = Tensor::from_vec(labels, (n, g.rows, g.cols, 5), &self.device)?;
            gate_loss(&p, &t, loss)?.to_scalar::<f32>()? as f64
        };
        Ok((l, builder.finish()))
    }
}

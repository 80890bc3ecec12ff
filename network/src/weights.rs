//! Weights files: the tensors a PencilNet needs, their checks, safetensors bytes, and
//! the seeded initialisation.
//!
//! Tensor names are stable (docs/MODEL.md): `block{1..6}.conv.{weight,bias}`,
//! `block{1..6}.bn.{weight,bias,running_mean,running_var}`, `dense.{weight,bias}`.
//! Layouts are candle's: conv weights OIHW, dense weight [out, in].

use std::collections::HashMap;

use candle_core::{Device, Result, Tensor, Var};
use candle_nn::VarMap;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use thiserror::Error;

use crate::spec::PencilNetConfig;

impl PencilNetConfig {
    /// A VarMap with every tensor initialised from `seed` (he-normal kernels as the
    /// authors' Keras model, zero biases, identity batch norm). candle's own
    /// initialisers draw from an unseedable RNG, hence this.
    pub fn init_varmap(&self, seed: u64, device: &Device) -> Result<VarMap> {
        let varmap = VarMap::new();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        {
            let mut data = varmap
                .data()
                .lock()
                .map_err(|_| candle_core::Error::Msg("varmap lock poisoned".into()))?;
            for (name, shape) in self.tensor_shapes() {
                let n: usize = shape.iter().product();
                let values: Vec<f32> = if name.ends_with("weight") && shape.len() > 1 {
                    let fan_in: usize = shape[1..].iter().product();
                    he_normal(&mut rng, n, fan_in)
                } else if name.ends_with("bn.weight") || name.ends_with("running_var") {
                    vec![1.0; n]
                } else {
                    vec![0.0; n]
                };
                let t = Tensor::from_vec(values, shape.as_slice(), device)?;
                data.insert(name, Var::from_tensor(&t)?);
            }
        }
        Ok(varmap)
    }
}

/// Keras's `he_normal`: a normal truncated at two standard deviations, scaled so that
/// the truncated spread is `sqrt(2 / fan_in)`.
fn he_normal(rng: &mut ChaCha8Rng, n: usize, fan_in: usize) -> Vec<f32> {
    let std = (2.0 / fan_in as f64).sqrt() / 0.879_625_661_034_239_8;
    let normal =
        Normal::new(0.0, std).unwrap_or_else(|_| Normal::new(0.0, 1.0).expect("unit normal"));
    (0..n)
        .map(|_| {
            loop {
                let v: f64 = normal.sample(rng);
                if v.abs() <= 2.0 * std {
                    break v as f32;
                }
            }
        })
        .collect()
}
#[derive(Debug, Error)]
pub enum WeightsError {
    #[error("weights lack tensor `{0}`")]
    Missing(String),
    #[error("tensor `{name}` has {got} values, expected {expected}")]
    Size {
        name: String,
        got: usize,
        expected: usize,
    },
    #[error("tensor `{name}` holds a non-finite value")]
    NotFinite { name: String },
    #[error("tensor `{name}` has shape {got:?}, expected {expected:?}")]
    Shape {
        name: String,
        got: Vec<usize>,
        expected: Vec<usize>,
    },
    #[error("reading tensor `{name}`: {message}")]
    Read { name: String, message: String },
    #[error("input holds {got} values, expected {expected}")]
    Input { got: usize, expected: usize },
}

/// The values of tensor `name` as f32, checked for presence, size and finite values.
/// Checks that every tensor the model needs is there with its exact shape (a file of
/// another model can hold the same number of values in another arrangement).
pub fn check_shapes(
    tensors: &[(String, Tensor)],
    config: &PencilNetConfig,
) -> std::result::Result<(), WeightsError> {
    for (name, expected) in config.tensor_shapes() {
        let t = tensors
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, t)| t)
            .ok_or_else(|| WeightsError::Missing(name.clone()))?;
        if t.dims() != expected.as_slice() {
            return Err(WeightsError::Shape {
                name,
                got: t.dims().to_vec(),
                expected,
            });
        }
    }
    Ok(())
}

pub fn read_tensor(
    tensors: &[(String, Tensor)],
    name: &str,
    expected: usize,
) -> std::result::Result<Vec<f32>, WeightsError> {
    let t = tensors
        .iter()
        .find(|(n, _)| n == name)
        .map(|(_, t)| t)
        .ok_or_else(|| WeightsError::Missing(name.into()))?;
    let v = t
        .flatten_all()
        .and_then(|t| t.to_dtype(candle_core::DType::F32))
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(|e| WeightsError::Read {
            name: name.into(),
            message: e.to_string(),
        })?;
    if v.len() != expected {
        return Err(WeightsError::Size {
            name: name.into(),
            got: v.len(),
            expected,
        });
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err(WeightsError::NotFinite { name: name.into() });
    }
    Ok(v)
}

/// Names and tensors of a VarMap in the stable order of [`PencilNetConfig::tensor_shapes`].
pub fn named_tensors(varmap: &VarMap, config: &PencilNetConfig) -> Result<Vec<(String, Tensor)>> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("varmap lock poisoned".into()))?;
    config
        .tensor_shapes()
        .into_iter()
        .map(|(name, _)| {
            let t = data
                .get(&name)
                .ok_or_else(|| candle_core::Error::Msg(format!("missing tensor {name}")))?;
            Ok((name, t.as_tensor().copy()?))
        })
        .collect()
}

/// Serialises named tensors to safetensors bytes.
pub fn to_safetensors(tensors: &[(String, Tensor)]) -> Result<Vec<u8>> {
    let metadata = HashMap::from([("format".to_string(), "gatelight-pencilnet/1".to_string())]);
    safetensors::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), Some(metadata))
        .map_err(|e| candle_core::Error::Msg(format!("serialising weights: {e}")))
}

#[cfg(test)]
/// A model with non-trivial biases and batch-norm parameters, as after training.
pub(crate) fn trained_like(config: &PencilNetConfig, seed: u64) -> VarMap {
    use rand::Rng;
    let dev = Device::Cpu;
    let vm = config.init_varmap(seed, &dev).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed + 100);
    {
        let mut data = vm.data().lock().unwrap();
        // In the stable tensor order: a HashMap's own order changes run to run.
        for (name, _) in config.tensor_shapes() {
            let var = data.get_mut(&name).unwrap();
            if name.contains(".bn.") || name.ends_with("bias") {
                let n = var.as_tensor().elem_count();
                let v: Vec<f32> = (0..n)
                    .map(|_| {
                        let r: f32 = rng.random();
                        if name.ends_with("running_var") {
                            0.5 + r
                        } else if name.ends_with("bn.weight") {
                            // Negative scales too: the pool must not assume a
                            // monotone increasing batch norm.
                            if r < 0.2 { -0.5 - r } else { 0.5 + r }
                        } else if name.ends_with("bn.bias") {
                            // Mostly active units: an all-zero patch would make equal
                            // values in the next pool, where candle's max backward
                            // feeds every tied pixel and ours (as TensorFlow's) one.
                            r + 1.0
                        } else {
                            r - 0.5
                        }
                    })
                    .collect();
                *var = Var::from_tensor(&Tensor::from_vec(v, n, &dev).unwrap()).unwrap();
            }
        }
    }
    vm
}

//! PencilNet (REFERENCE §2) in candle: six `conv 3x3 -> batch norm -> ReLU` blocks with a
//! 2x2 max-pool after the first five, flatten in H, W, C order, dense 240 -> 60, reshape
//! to rows x cols x 5.
//!
//! Tensor names are stable (docs/MODEL.md): `block{1..6}.conv.{weight,bias}`,
//! `block{1..6}.bn.{weight,bias,running_mean,running_var}`, `dense.{weight,bias}`.
//! Layouts are candle's: conv weights OIHW, dense weight [out, in].

use std::collections::HashMap;

use candle_core::{DType, Device, Module, Result, Tensor, Var};
use candle_nn::{BatchNorm, BatchNormConfig, Linear, ModuleT, VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use thiserror::Error;

use crate::grid::{CHANNELS, GridSpec};

/// Filters per block, from the authors' network.
pub const FILTERS: [usize; 6] = [16, 32, 16, 16, 16, 16];
/// Input channels of the first convolution as stored (the Keras model takes three equal
/// channels; the forward pass sums the kernel over them and runs on one).
pub const STORED_INPUT_CHANNELS: usize = 3;
/// Keras's batch-norm momentum 0.997 is candle's 1 - 0.997.
pub const BN_MOMENTUM: f64 = 0.003;
pub const BN_EPS: f64 = 1e-5;

/// Shape of the network for a given grid (input size and output cells), and how its
/// batch norm tracks statistics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PencilNetConfig {
    pub grid: GridSpec,
    /// Weight of a new batch in the running statistics (candle's convention; Keras's
    /// momentum is 1 minus this). The authors' 0.997 needs thousands of steps to settle.
    pub bn_momentum: f64,
}

impl Default for PencilNetConfig {
    fn default() -> Self {
        Self {
            grid: GridSpec::default(),
            bn_momentum: BN_MOMENTUM,
        }
    }
}

impl PencilNetConfig {
    /// Spatial size after the five pools (floor at each).
    pub fn feature_size(&self) -> (usize, usize) {
        let (mut h, mut w) = (self.grid.height, self.grid.width);
        for _ in 0..5 {
            h /= 2;
            w /= 2;
        }
        (h, w)
    }

    pub fn flat_features(&self) -> usize {
        let (h, w) = self.feature_size();
        h * w * FILTERS[5]
    }

    /// Every tensor of the model: name and shape, in a stable order.
    pub fn tensor_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let mut out = Vec::new();
        let mut cin = STORED_INPUT_CHANNELS;
        for (i, &f) in FILTERS.iter().enumerate() {
            let b = format!("block{}", i + 1);
            out.push((format!("{b}.conv.weight"), vec![f, cin, 3, 3]));
            out.push((format!("{b}.conv.bias"), vec![f]));
            for p in ["weight", "bias", "running_mean", "running_var"] {
                out.push((format!("{b}.bn.{p}"), vec![f]));
            }
            cin = f;
        }
        out.push((
            "dense.weight".into(),
            vec![self.grid.len(), self.flat_features()],
        ));
        out.push(("dense.bias".into(), vec![self.grid.len()]));
        out
    }

    pub fn parameter_count(&self) -> usize {
        self.tensor_shapes()
            .iter()
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }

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

struct Block {
    weight: Tensor,
    bias: Tensor,
    bn: BatchNorm,
    pool: bool,
    /// The first block sums its 3-channel kernel to run on a 1-channel input.
    single_channel_input: bool,
}

impl Block {
    fn new(
        vb: VarBuilder,
        cin: usize,
        cout: usize,
        pool: bool,
        first: bool,
        momentum: f64,
    ) -> Result<Self> {
        let weight = vb.get((cout, cin, 3, 3), "conv.weight")?;
        let bias = vb.get(cout, "conv.bias")?;
        let bn = candle_nn::batch_norm(
            cout,
            BatchNormConfig {
                eps: BN_EPS,
                remove_mean: true,
                affine: true,
                momentum,
            },
            vb.pp("bn"),
        )?;
        Ok(Self {
            weight,
            bias,
            bn,
            pool,
            single_channel_input: first,
        })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = if self.single_channel_input {
            conv3x3_of_input(x, &self.weight.sum_keepdim(1)?)?
        } else {
            x.conv2d(&self.weight, 1, 1, 1, 1)?
        };
        // In train mode batch norm removes the per-channel mean, so the bias in front of it
        // has no gradient; adding it detached keeps the forward pass (and the running
        // statistics) exact and skips the slow (0, 2, 3) reduction of its backward.
        let bias = if train {
            self.bias.detach()
        } else {
            self.bias.clone()
        };
        let y = y.broadcast_add(&bias.reshape((1, (), 1, 1))?)?;
        let y = self.bn.forward_t(&y, train)?.relu()?;
        if self.pool { max_pool2x2(&y) } else { Ok(y) }
    }
}

/// The first layer's 3x3 'same' convolution of the one-channel input, as a matrix product
/// with the input's nine shifted copies. The result is the same as `conv2d`, but the
/// backward pass computes only the kernel's gradient: candle's conv2d backward always
/// computes the input's too (a direct-loop transposed convolution), which the input, a
/// constant, never needs.
fn conv3x3_of_input(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let (n, c, h, wd) = x.dims4()?;
    let cout = w.dim(0)?;
    let padded = x.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?;
    let mut taps = Vec::with_capacity(9 * c);
    for ky in 0..3 {
        for kx in 0..3 {
            taps.push(padded.narrow(2, ky, h)?.narrow(3, kx, wd)?);
        }
    }
    // [n, 9 c, h w] with row (ky * 3 + kx) * c + ci; the kernel [cout, c, 3, 3] reordered
    // to match.
    let cols = Tensor::cat(&taps, 1)?.reshape((n, 9 * c, h * wd))?;
    let k = w.permute((0, 2, 3, 1))?.reshape((cout, 9 * c))?;
    k.broadcast_matmul(&cols)?.reshape((n, cout, h, wd))
}

/// 2x2 max-pool, stride 2, flooring odd sizes, built from reshape and max so that its
/// gradient is right (candle's `max_pool2d` backward is not, REFERENCE §10).
pub fn max_pool2x2(x: &Tensor) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    let (ho, wo) = (h / 2, w / 2);
    let x = if h != 2 * ho || w != 2 * wo {
        x.narrow(2, 0, 2 * ho)?.narrow(3, 0, 2 * wo)?
    } else {
        x.clone()
    };
    x.reshape((n, c, ho, 2, wo, 2))?.max(5)?.max(3)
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

/// The detector.
pub struct PencilNet {
    blocks: Vec<Block>,
    dense: Linear,
    config: PencilNetConfig,
}

/// Outputs of every block, for feature distillation, and the grid.
pub struct Features {
    pub blocks: Vec<Tensor>,
    pub output: Tensor,
}

impl PencilNet {
    pub fn new(vb: VarBuilder, config: PencilNetConfig) -> Result<Self> {
        let mut blocks = Vec::with_capacity(FILTERS.len());
        let mut cin = STORED_INPUT_CHANNELS;
        for (i, &f) in FILTERS.iter().enumerate() {
            blocks.push(Block::new(
                vb.pp(format!("block{}", i + 1)),
                cin,
                f,
                i < 5,
                i == 0,
                config.bn_momentum,
            )?);
            cin = f;
        }
        let dense = candle_nn::linear(config.flat_features(), config.grid.len(), vb.pp("dense"))?;
        Ok(Self {
            blocks,
            dense,
            config,
        })
    }

    /// From safetensors bytes (the weights file, or a message of the weights service).
    pub fn from_safetensors(
        bytes: &[u8],
        config: PencilNetConfig,
        device: &Device,
    ) -> Result<Self> {
        let vb = VarBuilder::from_buffered_safetensors(bytes.to_vec(), DType::F32, device)?;
        Self::new(vb, config)
    }

    pub fn config(&self) -> &PencilNetConfig {
        &self.config
    }

    /// `x`: `[N, 1, H, W]` pencil images scaled to [0, 1]. Returns `[N, rows, cols, 5]`.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        Ok(self.forward_features(x, train, false)?.output)
    }

    /// The grid and, when `keep_blocks`, the output of every block.
    pub fn forward_features(&self, x: &Tensor, train: bool, keep_blocks: bool) -> Result<Features> {
        let mut kept = Vec::new();
        let mut y = x.clone();
        for b in &self.blocks {
            y = b.forward_t(&y, train)?;
            if keep_blocks {
                kept.push(y.clone());
            }
        }
        let n = y.dim(0)?;
        // Keras flattens H, W, C.
        let flat = y.permute((0, 2, 3, 1))?.reshape((n, ()))?;
        let out = self.dense.forward(&flat)?;
        let g = self.config.grid;
        Ok(Features {
            blocks: kept,
            output: out.reshape((n, g.rows, g.cols, CHANNELS))?,
        })
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn parameter_count_matches_the_authors_model() {
        let c = PencilNetConfig::default();
        assert_eq!(c.parameter_count(), 31_580);
        let running: usize = c
            .tensor_shapes()
            .iter()
            .filter(|(n, _)| n.contains("running"))
            .map(|(_, s)| s[0])
            .sum();
        assert_eq!(running, 224);
        assert_eq!(c.feature_size(), (3, 5));
        assert_eq!(c.flat_features(), 240);
    }

    #[test]
    fn forward_shape_and_seeded_init() {
        let dev = Device::Cpu;
        let c = PencilNetConfig::default();
        let vm = c.init_varmap(3, &dev).unwrap();
        let max_diff = |a: &[(String, Tensor)], b: &[(String, Tensor)], name: &str| {
            let (_, ta) = a.iter().find(|(n, _)| n == name).unwrap();
            let (_, tb) = b.iter().find(|(n, _)| n == name).unwrap();
            max_abs_diff(ta, tb)
        };
        let init = named_tensors(&vm, &c).unwrap();
        let again = named_tensors(&c.init_varmap(3, &dev).unwrap(), &c).unwrap();
        for (name, _) in &init {
            assert_eq!(
                max_diff(&init, &again, name),
                0.0,
                "{name} differs for the same seed"
            );
        }
        let net = PencilNet::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), c).unwrap();
        let x = Tensor::rand(0f32, 1f32, (2, 1, 120, 160), &dev).unwrap();
        let y = net.forward_t(&x, false).unwrap();
        assert_eq!(y.dims(), &[2, 3, 4, 5]);
        let after_eval = named_tensors(&vm, &c).unwrap();
        assert_eq!(
            max_diff(&init, &after_eval, "block1.bn.running_mean"),
            0.0,
            "eval mode keeps the statistics"
        );
        let f = net.forward_features(&x, true, true).unwrap();
        let after_train = named_tensors(&vm, &c).unwrap();
        assert!(
            max_diff(&init, &after_train, "block1.bn.running_mean") > 0.0,
            "train mode updates them"
        );
        let shapes: Vec<Vec<usize>> = f.blocks.iter().map(|t| t.dims().to_vec()).collect();
        assert_eq!(
            shapes,
            vec![
                vec![2, 16, 60, 80],
                vec![2, 32, 30, 40],
                vec![2, 16, 15, 20],
                vec![2, 16, 7, 10],
                vec![2, 16, 3, 5],
                vec![2, 16, 3, 5]
            ]
        );
    }

    #[test]
    fn pool_floors_odd_sizes_like_keras() {
        let dev = Device::Cpu;
        let x = Tensor::arange(0f32, 15.0, &dev)
            .unwrap()
            .reshape((1, 1, 3, 5))
            .unwrap();
        let y = max_pool2x2(&x).unwrap();
        assert_eq!(y.dims(), &[1, 1, 1, 2]);
        assert_eq!(
            y.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            vec![6.0, 8.0]
        );
    }

    #[test]
    fn pool_gradient_goes_to_the_maximum_only() {
        let dev = Device::Cpu;
        let v = Var::from_tensor(
            &Tensor::arange(0f32, 16.0, &dev)
                .unwrap()
                .reshape((1, 1, 4, 4))
                .unwrap(),
        )
        .unwrap();
        let y = max_pool2x2(v.as_tensor()).unwrap().sum_all().unwrap();
        let g = y.backward().unwrap();
        let gx = g
            .get(v.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let mut expect = vec![0.0; 16];
        for i in [5, 7, 13, 15] {
            expect[i] = 1.0;
        }
        assert_eq!(gx, expect);
    }

    #[test]
    fn safetensors_round_trip_keeps_outputs() {
        let dev = Device::Cpu;
        let c = PencilNetConfig::default();
        let vm = c.init_varmap(5, &dev).unwrap();
        let net = PencilNet::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), c).unwrap();
        let bytes = to_safetensors(&named_tensors(&vm, &c).unwrap()).unwrap();
        let back = PencilNet::from_safetensors(&bytes, c, &dev).unwrap();
        let x = Tensor::rand(0f32, 1f32, (1, 1, 120, 160), &dev).unwrap();
        let a = net.forward_t(&x, false).unwrap();
        let b = back.forward_t(&x, false).unwrap();
        let d = max_abs_diff(&a, &b);
        assert_eq!(d, 0.0);
    }
}

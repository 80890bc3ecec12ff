//! PencilNet in candle: the reference form that the inference fast path and the CPU
//! trainer are tested against, and the one that trains and infers on a GPU.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{BatchNorm, BatchNormConfig, Linear, ModuleT, VarBuilder};

use crate::spec::{BLOCKS, BN_EPS, BlockSpec, PencilNetConfig};
use gatelight_vision::grid::CHANNELS;

struct Block {
    weight: Tensor,
    bias: Tensor,
    bn: BatchNorm,
    pool: bool,
    /// The first block sums its 3-channel kernel to run on a 1-channel input.
    single_channel_input: bool,
}

impl Block {
    fn new(vb: VarBuilder, spec: &BlockSpec, momentum: f64) -> Result<Self> {
        let (cin, cout) = (spec.stored_input_channels, spec.filters);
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
            pool: spec.pool,
            single_channel_input: spec.single_channel_input,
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
/// gradient is right (candle's `max_pool2d` backward is not: docs/MODEL.md, "Network").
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
/// The detector.
pub struct ReferenceNet {
    blocks: Vec<Block>,
    dense: Linear,
    config: PencilNetConfig,
}

/// Outputs of every block, for feature distillation, and the grid.
pub struct Features {
    pub blocks: Vec<Tensor>,
    pub output: Tensor,
}

impl ReferenceNet {
    pub fn new(vb: VarBuilder, config: PencilNetConfig) -> Result<Self> {
        let blocks = BLOCKS
            .iter()
            .map(|spec| Block::new(vb.pp(spec.name), spec, config.bn_momentum))
            .collect::<Result<Vec<_>>>()?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::{named_tensors, to_safetensors};
    use candle_core::Var;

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
        let net = ReferenceNet::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), c).unwrap();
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
        let net = ReferenceNet::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), c).unwrap();
        let bytes = to_safetensors(&named_tensors(&vm, &c).unwrap()).unwrap();
        let back = ReferenceNet::from_safetensors(&bytes, c, &dev).unwrap();
        let x = Tensor::rand(0f32, 1f32, (1, 1, 120, 160), &dev).unwrap();
        let a = net.forward_t(&x, false).unwrap();
        let b = back.forward_t(&x, false).unwrap();
        let d = max_abs_diff(&a, &b);
        assert_eq!(d, 0.0);
    }
}

//! The inference fast path on the CPU: PencilNet with batch norm folded into the
//! convolutions, each convolution a register-blocked direct convolution on a
//! channels-last layout with bias, ReLU and pool fused ([`crate::direct`]), every buffer
//! allocated once. The same function as [`crate::reference::PencilNet`] in eval mode
//! (tested to 1e-4); candle's ops stay the fallback and the training path.

use candle_core::Tensor;

use crate::direct::{Shape, channels_last_weights, conv3x3_relu_pool_rows, padded_len};
use crate::spec::{BLOCKS, BN_EPS, PencilNetConfig};
use crate::weights::{WeightsError, check_shapes, read_tensor};
use crate::winograd;
use gatelight_vision::grid::GridSpec;

/// Which kernel computes a layer.
#[derive(Clone, Copy)]
enum Convolution {
    Direct(Shape),
    Winograd(winograd::Shape),
}

struct Layer {
    conv: Convolution,
    cin: usize,
    cout: usize,
    /// Folded kernel: `[3, 3, cin, cout]` (channels last) for the direct convolution,
    /// `[16, cin, cout]` transformed for Winograd's.
    kernel: Vec<f32>,
    bias: Vec<f32>,
    pool: bool,
    /// Input size.
    h: usize,
    w: usize,
}

impl Layer {
    fn output_size(&self) -> (usize, usize) {
        if self.pool {
            (self.h / 2, self.w / 2)
        } else {
            (self.h, self.w)
        }
    }

    /// The direct convolution's multiply-adds.
    fn macs(&self) -> usize {
        self.h * self.w * 9 * self.cin * self.cout
    }

    /// Output rows `rows` from `input` into `out` (see [`conv3x3_relu_pool_rows`]).
    fn rows(
        &self,
        input: &[f32],
        rows: std::ops::Range<usize>,
        scratch: &mut [f32],
        out: &mut [f32],
    ) {
        match self.conv {
            Convolution::Winograd(shape) => winograd::conv3x3_relu_pool_rows(
                shape,
                input,
                self.h,
                self.w,
                &self.kernel,
                &self.bias,
                rows,
                out,
            ),
            Convolution::Direct(shape) => conv3x3_relu_pool_rows(
                shape,
                input,
                self.h,
                self.w,
                &self.kernel,
                &self.bias,
                self.pool,
                rows,
                scratch,
                out,
            ),
        }
    }
}

pub struct InferenceNet {
    layers: Vec<Layer>,
    dense_w: Vec<f32>,
    dense_b: Vec<f32>,
    grid: GridSpec,
    /// Padded channels-last activations: the image, then each layer's output. Each has
    /// its own buffer, so that its zero border is written once.
    acts: Vec<Vec<f32>>,
    /// Two conv rows per thread of a forward pass; the output rows of a layer are shared
    /// out among the threads.
    scratch: Vec<Vec<f32>>,
    /// A block's output as `[C, H, W]` for [`Self::forward_features`] (grown on first
    /// use: plain inference never needs it).
    features: Vec<f32>,
}

/// More threads than the first layer has rows of work for would leave some idle.
const MAX_THREADS: usize = 16;

/// Multiply-adds below which a layer runs on the calling thread alone: waking another
/// costs more than it saves (the fourth layer on: 0.7 M and less).
const PARALLEL_MACS: usize = 2_000_000;

impl InferenceNet {
    /// From named tensors as [`crate::weights::named_tensors`] gives them (or the
    /// tensors of a weights file); checks names, sizes and finite values.
    pub fn from_tensors(
        tensors: &[(String, Tensor)],
        config: &PencilNetConfig,
    ) -> Result<Self, WeightsError> {
        check_shapes(tensors, config)?;
        let get = |name: &str, expected: usize| read_tensor(tensors, name, expected);
        let g = config.grid;
        let (mut h, mut w) = (g.height, g.width);
        let mut layers = Vec::new();
        let mut acts = vec![vec![0f32; padded_len(h, w, 1)]];
        let mut scratch_len = 0;
        for block in &BLOCKS {
            let b = block.name;
            let (stored_cin, cout) = (block.stored_input_channels, block.filters);
            let w_stored = get(&format!("{b}.conv.weight"), cout * stored_cin * 9)?;
            let cb = get(&format!("{b}.conv.bias"), cout)?;
            let gamma = get(&format!("{b}.bn.weight"), cout)?;
            let beta = get(&format!("{b}.bn.bias"), cout)?;
            let mean = get(&format!("{b}.bn.running_mean"), cout)?;
            let var = get(&format!("{b}.bn.running_var"), cout)?;
            // A single-channel block's equal input channels become one: sum the kernel.
            let single = block.single_channel_input;
            let cin = if single { 1 } else { stored_cin };
            let mut weight = vec![0f32; cout * cin * 9];
            let mut bias = vec![0f32; cout];
            for o in 0..cout {
                let scale = gamma[o] / (var[o] + BN_EPS as f32).sqrt();
                for c in 0..stored_cin {
                    for k in 0..9 {
                        let dst = o * cin * 9 + (if single { 0 } else { c }) * 9 + k;
                        weight[dst] += w_stored[(o * stored_cin + c) * 9 + k] * scale;
                    }
                }
                bias[o] = (cb[o] - mean[o]) * scale + beta[o];
            }
            let shape = Shape::of(cin, cout).ok_or_else(|| WeightsError::Read {
                name: format!("{b}.conv.weight"),
                message: format!("no inference kernel for {cin} to {cout} channels"),
            })?;
            let (conv, kernel) = match winograd::Shape::of(shape, block.pool) {
                Some(fast) => (
                    Convolution::Winograd(fast),
                    winograd::transformed_weights(&weight, cin, cout),
                ),
                None => (
                    Convolution::Direct(shape),
                    channels_last_weights(&weight, cin, cout),
                ),
            };
            let layer = Layer {
                conv,
                cin,
                cout,
                kernel,
                bias,
                pool: block.pool,
                h,
                w,
            };
            scratch_len = scratch_len.max(2 * w * cout);
            (h, w) = layer.output_size();
            acts.push(vec![0f32; padded_len(h, w, cout)]);
            layers.push(layer);
        }
        let flat = config.flat_features();
        let dense_w = get("dense.weight", g.len() * flat)?;
        let dense_b = get("dense.bias", g.len())?;
        Ok(Self {
            layers,
            dense_w,
            dense_b,
            grid: g,
            acts,
            scratch: vec![vec![0f32; scratch_len]],
            features: Vec::new(),
        })
    }

    /// How many threads a forward pass uses (of the current rayon pool; 1 by default,
    /// the caller's own). The result is the same, bit for bit, for any number.
    pub fn set_threads(&mut self, threads: usize) {
        let n = threads.clamp(1, MAX_THREADS);
        let len = self.scratch[0].len();
        self.scratch.resize_with(n, || vec![0f32; len]);
    }

    pub fn threads(&self) -> usize {
        self.scratch.len()
    }

    /// From safetensors bytes.
    pub fn from_safetensors(bytes: &[u8], config: &PencilNetConfig) -> Result<Self, WeightsError> {
        let map = candle_core::safetensors::load_buffer(bytes, &candle_core::Device::Cpu).map_err(
            |e| WeightsError::Read {
                name: "(file)".into(),
                message: e.to_string(),
            },
        )?;
        let tensors: Vec<(String, Tensor)> = map.into_iter().collect();
        Self::from_tensors(&tensors, config)
    }

    pub fn grid(&self) -> &GridSpec {
        &self.grid
    }

    /// One image (`height * width` values in [0, 1]) to the output grid
    /// (`rows * cols * 5`).
    pub fn forward(&mut self, image: &[f32], out: &mut [f32]) -> Result<(), WeightsError> {
        self.forward_features(image, out, &[], &mut |_, _| {})
    }

    /// [`Self::forward`] that hands the output of each block of `blocks` (`[C, H, W]`,
    /// after its pool) to `block` with the block's index, for feature distillation.
    pub fn forward_features(
        &mut self,
        image: &[f32],
        out: &mut [f32],
        blocks: &[usize],
        block: &mut dyn FnMut(usize, &[f32]),
    ) -> Result<(), WeightsError> {
        let (h, w) = (self.grid.height, self.grid.width);
        if image.len() != h * w {
            return Err(WeightsError::Input {
                got: image.len(),
                expected: h * w,
            });
        }
        if out.len() != self.grid.len() {
            return Err(WeightsError::Input {
                got: out.len(),
                expected: self.grid.len(),
            });
        }
        let input = &mut self.acts[0];
        for (dst, src) in input
            .chunks_exact_mut(w + 2)
            .skip(1)
            .zip(image.chunks_exact(w))
        {
            dst[1..=w].copy_from_slice(src);
        }
        for (index, layer) in self.layers.iter().enumerate() {
            let (src, dst) = self.acts.split_at_mut(index + 1);
            let (input, output) = (&src[index][..], &mut dst[0][..]);
            let (ho, wo) = layer.output_size();
            let row = (wo + 2) * layer.cout;
            let interior = &mut output[row..(ho + 1) * row];
            let lanes = if layer.macs() < PARALLEL_MACS {
                1
            } else {
                self.scratch.len().min(ho.max(1))
            };
            let per = ho.div_ceil(lanes).max(1);
            let work = interior.chunks_mut(per * row).enumerate();
            let run = |scratch: &mut Vec<f32>, (i, out): (usize, &mut [f32])| {
                let first = i * per;
                layer.rows(input, first..first + out.len() / row, scratch, out);
            };
            in_lanes(&mut self.scratch[..lanes], work, run);
            if blocks.contains(&index) {
                let c = layer.cout;
                let plane = ho * wo;
                if self.features.len() < c * plane {
                    self.features.resize(c * plane, 0.0);
                }
                for y in 0..ho {
                    for x in 0..wo {
                        let px = &output[((y + 1) * (wo + 2) + x + 1) * c..][..c];
                        for (ch, v) in px.iter().enumerate() {
                            self.features[ch * plane + y * wo + x] = *v;
                        }
                    }
                }
                block(index, &self.features[..c * plane]);
            }
        }
        // Dense over the H, W, C flattening: the channels-last interior, row by row.
        let last = &self.layers[self.layers.len() - 1];
        let (h, w) = last.output_size();
        let c = last.cout;
        let act = &self.acts[self.acts.len() - 1];
        let row = (w + 2) * c;
        for (o, (weights, b)) in self
            .dense_w
            .chunks_exact(c * h * w)
            .zip(&self.dense_b)
            .enumerate()
        {
            let mut acc = *b;
            for (y, weights) in weights.chunks_exact(w * c).enumerate() {
                let values = &act[(y + 1) * row + c..(y + 1) * row + (w + 1) * c];
                for (a, v) in weights.iter().zip(values) {
                    acc += a * v;
                }
            }
            out[o] = acc;
        }
        Ok(())
    }
}

/// Runs `f` on each piece of `work` with scratch of its own: the first on the calling
/// thread (no wake-up for it), the others on the rayon pool.
fn in_lanes<W: Send>(
    scratch: &mut [Vec<f32>],
    work: impl Iterator<Item = W>,
    f: impl Fn(&mut Vec<f32>, W) + Sync,
) {
    let mut pieces = scratch.iter_mut().zip(work).peekable();
    let Some((first, first_work)) = pieces.next() else {
        return;
    };
    if pieces.peek().is_none() {
        return f(first, first_work);
    }
    let f = &f;
    rayon::in_place_scope(|s| {
        for (lane, w) in pieces {
            s.spawn(move |_| f(lane, w));
        }
        f(first, first_work);
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::ReferenceNet;
    use crate::weights::named_tensors;
    use candle_core::{DType, Device};
    use candle_nn::VarBuilder;
    use rand::{Rng, SeedableRng};

    fn trained_like(seed: u64) -> (candle_nn::VarMap, PencilNetConfig) {
        let c = PencilNetConfig::default();
        (crate::weights::trained_like(&c, seed), c)
    }

    #[test]
    fn folded_equals_the_candle_model_in_eval_mode() {
        let dev = Device::Cpu;
        for seed in [1, 2] {
            let (vm, c) = trained_like(seed);
            let net = ReferenceNet::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), c).unwrap();
            let mut fast =
                InferenceNet::from_tensors(&named_tensors(&vm, &c).unwrap(), &c).unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            for _ in 0..3 {
                let x: Vec<f32> = (0..120 * 160).map(|_| rng.random::<f32>()).collect();
                let reference = net
                    .forward_t(
                        &Tensor::from_vec(x.clone(), (1, 1, 120, 160), &dev).unwrap(),
                        false,
                    )
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                let mut out = vec![0f32; 60];
                fast.forward(&x, &mut out).unwrap();
                for (a, b) in out.iter().zip(&reference) {
                    assert!((a - b).abs() <= 1e-4 * b.abs().max(1.0), "{a} vs {b}");
                }
            }
        }
    }

    /// Channels split over threads: the same outputs and block features, bit for bit, as
    /// one thread, for even and uneven splits.
    #[test]
    fn any_number_of_threads_gives_the_same_outputs() {
        let (vm, c) = trained_like(4);
        let tensors = named_tensors(&vm, &c).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let x: Vec<f32> = (0..120 * 160).map(|_| rng.random::<f32>()).collect();
        let run = |threads: usize| {
            let mut net = InferenceNet::from_tensors(&tensors, &c).unwrap();
            net.set_threads(threads);
            let mut features = Vec::new();
            let mut out = vec![0f32; 60];
            // Twice: the second pass starts from the first's buffers.
            for _ in 0..2 {
                features.clear();
                net.forward_features(&x, &mut out, &[0, 1, 2, 3, 4, 5], &mut |_, f| {
                    features.push(f.to_vec())
                })
                .unwrap();
            }
            (net.threads(), out, features)
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let (_, one, one_features) = run(1);
        assert_eq!(one_features.len(), 6);
        for threads in [2, 3, 5] {
            let (used, out, features) = pool.install(|| run(threads));
            assert_eq!(used, threads);
            assert_eq!(out, one, "{threads} threads");
            assert_eq!(features, one_features, "{threads} threads");
        }
        assert_eq!(run(100).0, MAX_THREADS);
    }

    #[test]
    fn bad_weights_are_rejected_with_the_tensor_name() {
        let (vm, c) = trained_like(3);
        let good = named_tensors(&vm, &c).unwrap();
        let mut t = good.clone();
        let i = t
            .iter()
            .position(|(n, _)| n == "block3.bn.running_var")
            .unwrap();
        t[i].1 = Tensor::from_vec(vec![f32::NAN; 16], 16, &Device::Cpu).unwrap();
        let err = InferenceNet::from_tensors(&t, &c)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("block3.bn.running_var"), "{err}");
        let mut t = good;
        t.retain(|(n, _)| n != "dense.bias");
        let err = InferenceNet::from_tensors(&t, &c)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("dense.bias"), "{err}");
    }
}

//! The inference fast path on the CPU: PencilNet with batch norm folded into the
//! convolutions, each convolution an im2col and one GEMM, bias, ReLU and pool fused in one
//! pass, every buffer allocated once. The same function as [`crate::reference::PencilNet`]
//! in eval mode (tested to 1e-4); candle's ops stay the fallback and the training path.

use candle_core::Tensor;

use crate::kernels::{
    Mat, band_rows, conv3x3_relu_pool, gemm_to_rows, im2col3x3_rows, max2, pad_plane,
};
use crate::spec::{BLOCKS, BN_EPS, PencilNetConfig};
use crate::weights::{WeightsError, check_shapes, read_tensor};
use gatelight_vision::grid::GridSpec;

struct Layer {
    cin: usize,
    cout: usize,
    /// Folded kernel `[cout, cin * 9]`, row-major.
    weight: Vec<f32>,
    bias: Vec<f32>,
    pool: bool,
}

pub struct InferenceNet {
    layers: Vec<Layer>,
    dense_w: Vec<f32>,
    dense_b: Vec<f32>,
    grid: GridSpec,
    /// One per thread of a forward pass: the first layer's output channels and the
    /// other layers' bands of rows are shared out among them.
    lanes: Vec<Lane>,
    /// A layer reads one and writes the other: with the work split over threads, one
    /// thread's output must not overwrite input that another still reads.
    act: [Vec<f32>; 2],
    pad: Vec<f32>,
    sizes: LaneSizes,
}

/// The scratch of one thread of a forward pass.
struct Lane {
    /// A band's im2col matrix.
    cols: Vec<f32>,
    /// A band's convolution, `[cout, rows * w]`.
    conv: Vec<f32>,
    /// The first layer's two convolved rows.
    rows: Vec<f32>,
    /// A layer's output as the other lanes write it (not the first lane's, which writes
    /// the layer's output itself): this lane's bands are copied out of it.
    out: Vec<f32>,
}

#[derive(Clone, Copy)]
struct LaneSizes {
    cols: usize,
    conv: usize,
    rows: usize,
    out: usize,
}

/// More threads than the narrowest layer has output channels would leave some idle.
const MAX_THREADS: usize = 16;

impl InferenceNet {
    /// From named tensors as [`crate::weights::named_tensors`] gives them (or the
    /// tensors of a weights file); checks names, sizes and finite values.
    pub fn from_tensors(
        tensors: &[(String, Tensor)],
        config: &PencilNetConfig,
    ) -> Result<Self, WeightsError> {
        check_shapes(tensors, config)?;
        let get = |name: &str, expected: usize| read_tensor(tensors, name, expected);
        let mut layers = Vec::new();
        for block in &BLOCKS {
            let b = block.name;
            let (stored_cin, cout) = (block.stored_input_channels, block.filters);
            let w = get(&format!("{b}.conv.weight"), cout * stored_cin * 9)?;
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
                        weight[dst] += w[(o * stored_cin + c) * 9 + k] * scale;
                    }
                }
                bias[o] = (cb[o] - mean[o]) * scale + beta[o];
            }
            layers.push(Layer {
                cin,
                cout,
                weight,
                bias,
                pool: block.pool,
            });
        }
        let g = config.grid;
        let flat = config.flat_features();
        let dense_w = get("dense.weight", g.len() * flat)?;
        let dense_b = get("dense.bias", g.len())?;
        // Buffer sizes: the largest band's im2col matrix and convolution, the largest
        // layer output, of any layer after the first.
        let (mut h, mut w, mut act) = (g.height, g.width, g.height * g.width);
        let mut sizes = LaneSizes {
            cols: 0,
            conv: 0,
            rows: 2 * g.width,
            out: 0,
        };
        for l in &layers {
            let (ho, wo) = if l.pool { (h / 2, w / 2) } else { (h, w) };
            act = act.max(l.cout * ho * wo);
            if !l.direct() {
                let n = band_rows(w).min(h) * w;
                sizes.cols = sizes.cols.max(l.cin * 9 * n);
                sizes.conv = sizes.conv.max(l.cout * n);
                sizes.out = sizes.out.max(l.cout * ho * wo);
            }
            (h, w) = (ho, wo);
        }
        Ok(Self {
            layers,
            dense_w,
            dense_b,
            grid: g,
            lanes: vec![Lane::new(sizes, false)],
            act: [vec![0.0; act], vec![0.0; act]],
            pad: vec![0.0; (g.height + 2) * (g.width + 2)],
            sizes,
        })
    }

    /// How many threads a forward pass uses (of the current rayon pool; 1 by default,
    /// the caller's own). The result is the same, bit for bit, for any number.
    pub fn set_threads(&mut self, threads: usize) {
        let n = threads.clamp(1, MAX_THREADS);
        let sizes = self.sizes;
        self.lanes.truncate(n);
        while self.lanes.len() < n {
            self.lanes.push(Lane::new(sizes, true));
        }
    }

    pub fn threads(&self) -> usize {
        self.lanes.len()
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
        self.forward_features(image, out, &mut |_, _| {})
    }

    /// [`Self::forward`] that hands every block's output (`[C, H, W]`, after its pool) to
    /// `block` with the block's index, for feature distillation.
    pub fn forward_features(
        &mut self,
        image: &[f32],
        out: &mut [f32],
        block: &mut dyn FnMut(usize, &[f32]),
    ) -> Result<(), WeightsError> {
        let (mut h, mut w) = (self.grid.height, self.grid.width);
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
        for (index, layer) in self.layers.iter().enumerate() {
            let (ho, wo) = if layer.pool { (h / 2, w / 2) } else { (h, w) };
            let [src, dst] = &mut self.act;
            if layer.direct() {
                pad_plane(image, h, w, &mut self.pad);
                let pad = &self.pad;
                let per = layer.cout.div_ceil(self.lanes.len());
                let planes = dst[..layer.cout * ho * wo].chunks_mut(per * ho * wo);
                let work = planes.enumerate().map(|(i, out)| (i * per, out));
                in_lanes(&mut self.lanes, work, |lane, (c0, out)| {
                    for (o, plane) in (c0..).zip(out.chunks_exact_mut(ho * wo)) {
                        conv3x3_relu_pool(
                            pad,
                            h,
                            w,
                            &layer.weight[o * 9..(o + 1) * 9],
                            layer.bias[o],
                            &mut lane.rows,
                            plane,
                        );
                    }
                });
            } else {
                let (k, band) = (layer.cin * 9, band_rows(w));
                let src = &src[..layer.cin * h * w];
                let out_len = layer.cout * ho * wo;
                let bands = h.div_ceil(band);
                let used = self.lanes.len().min(bands);
                let band_rows_of = |j: usize| j * band..((j + 1) * band).min(h);
                let dst = &mut dst[..out_len];
                let work =
                    std::iter::once((0, Some(&mut *dst))).chain((1..used).map(|i| (i, None)));
                in_lanes(&mut self.lanes, work, |lane, (i, target)| {
                    let Lane {
                        cols, conv, out, ..
                    } = lane;
                    let target = match target {
                        Some(dst) => dst,
                        None => &mut out[..out_len],
                    };
                    for j in (i..bands).step_by(used) {
                        let rows = band_rows_of(j);
                        let n = rows.len() * w;
                        im2col3x3_rows(src, layer.cin, h, w, rows.clone(), &mut cols[..k * n]);
                        gemm_to_rows(
                            layer.cout,
                            n,
                            k,
                            &mut conv[..layer.cout * n],
                            n,
                            Mat::rows(&layer.weight, k),
                            Mat::rows(&cols[..k * n], n),
                            false,
                        );
                        bias_relu_pool_band(&conv[..layer.cout * n], layer, rows, h, w, target);
                    }
                });
                // The other lanes' bands, out of their buffers.
                for (i, lane) in self.lanes.iter().enumerate().take(used).skip(1) {
                    for j in (i..bands).step_by(used) {
                        let out_rows = output_rows(band_rows_of(j), h, layer.pool);
                        let plane = ho * wo;
                        for c in 0..layer.cout {
                            let span =
                                c * plane + out_rows.start * wo..c * plane + out_rows.end * wo;
                            dst[span.clone()].copy_from_slice(&lane.out[span]);
                        }
                    }
                }
            }
            // The output is the next layer's input.
            self.act.swap(0, 1);
            h = ho;
            w = wo;
            block(index, &self.act[0][..layer.cout * h * w]);
        }
        let act = &self.act[0];
        // Dense over the H, W, C flattening.
        let c = BLOCKS[BLOCKS.len() - 1].filters;
        for (o, (row, b)) in self
            .dense_w
            .chunks_exact(c * h * w)
            .zip(&self.dense_b)
            .enumerate()
        {
            let mut acc = *b;
            for y in 0..h {
                for x in 0..w {
                    let base = (y * w + x) * c;
                    for ch in 0..c {
                        acc += row[base + ch] * act[ch * h * w + y * w + x];
                    }
                }
            }
            out[o] = acc;
        }
        Ok(())
    }
}

impl Layer {
    /// The first layer (one input channel, then a pool): a direct convolution from the
    /// image, its full-size output never stored.
    fn direct(&self) -> bool {
        self.cin == 1 && self.pool
    }
}

impl Lane {
    fn new(sizes: LaneSizes, writes_aside: bool) -> Self {
        Self {
            cols: vec![0.0; sizes.cols],
            conv: vec![0.0; sizes.conv],
            rows: vec![0.0; sizes.rows],
            out: vec![0.0; if writes_aside { sizes.out } else { 0 }],
        }
    }
}

/// Runs `f` on each piece of `work` with a lane of its own: the first on the calling
/// thread (no wake-up for it), the others on the rayon pool.
fn in_lanes<W: Send>(
    lanes: &mut [Lane],
    work: impl Iterator<Item = W>,
    f: impl Fn(&mut Lane, W) + Sync,
) {
    let mut pieces = lanes.iter_mut().zip(work).peekable();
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

/// The output rows that the input rows `rows` (starting at an even row) make.
fn output_rows(rows: std::ops::Range<usize>, h: usize, pool: bool) -> std::ops::Range<usize> {
    if pool {
        rows.start / 2..(rows.end / 2).min(h / 2)
    } else {
        rows
    }
}

/// `out = pool(relu(conv + bias))` per channel for the band of input rows `rows`, whose
/// convolution is `conv` (`[cout, rows.len() * w]`), into the layer's output `out`
/// (`[cout, ho, wo]`); pool is 2x2, stride 2, flooring.
fn bias_relu_pool_band(
    conv: &[f32],
    layer: &Layer,
    rows: std::ops::Range<usize>,
    h: usize,
    w: usize,
    out: &mut [f32],
) {
    let n = rows.len() * w;
    let out_rows = output_rows(rows.clone(), h, layer.pool);
    if !layer.pool {
        let hw = h * w;
        for (c, b) in layer.bias.iter().enumerate() {
            let dst = &mut out[c * hw + rows.start * w..c * hw + rows.end * w];
            for (o, v) in dst.iter_mut().zip(&conv[c * n..(c + 1) * n]) {
                *o = max2(v + b, 0.0);
            }
        }
        return;
    }
    let (ho, wo) = (h / 2, w / 2);
    for (c, b) in layer.bias.iter().enumerate() {
        let band = &conv[c * n..(c + 1) * n];
        let plane = &mut out[c * ho * wo..(c + 1) * ho * wo];
        for y in out_rows.clone() {
            let r = 2 * y - rows.start;
            let r0 = &band[r * w..r * w + 2 * wo];
            let r1 = &band[(r + 1) * w..(r + 1) * w + 2 * wo];
            for (x, o) in plane[y * wo..(y + 1) * wo].iter_mut().enumerate() {
                let m = max2(
                    max2(r0[2 * x], r0[2 * x + 1]),
                    max2(r1[2 * x], r1[2 * x + 1]),
                );
                // max then ReLU equals ReLU then max (both monotone); the bias is shared.
                *o = max2(m + b, 0.0);
            }
        }
    }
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
                net.forward_features(&x, &mut out, &mut |_, f| features.push(f.to_vec()))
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

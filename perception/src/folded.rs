//! The inference fast path on the CPU: PencilNet with batch norm folded into the
//! convolutions, each convolution an im2col and one GEMM, bias, ReLU and pool fused in one
//! pass, every buffer allocated once. The same function as [`crate::pencilnet::PencilNet`]
//! in eval mode (tested to 1e-4); candle's ops stay the fallback and the training path.

use candle_core::Tensor;

use crate::grid::GridSpec;
use crate::kernels::{
    Mat, band_rows, conv3x3_relu_pool, gemm_to_rows, im2col3x3_rows, max2, pad_plane,
};
use crate::pencilnet::{BN_EPS, FILTERS, PencilNetConfig, WeightsError, check_shapes, read_tensor};

struct Layer {
    cin: usize,
    cout: usize,
    /// Folded kernel `[cout, cin * 9]`, row-major.
    weight: Vec<f32>,
    bias: Vec<f32>,
    pool: bool,
}

pub struct FoldedPencilNet {
    layers: Vec<Layer>,
    dense_w: Vec<f32>,
    dense_b: Vec<f32>,
    grid: GridSpec,
    cols: Vec<f32>,
    conv_out: Vec<f32>,
    act: Vec<f32>,
    pad: Vec<f32>,
    rows: Vec<f32>,
}

impl FoldedPencilNet {
    /// From named tensors as [`crate::pencilnet::named_tensors`] gives them (or the
    /// tensors of a weights file); checks names, sizes and finite values.
    pub fn from_tensors(
        tensors: &[(String, Tensor)],
        config: &PencilNetConfig,
    ) -> Result<Self, WeightsError> {
        check_shapes(tensors, config)?;
        let get = |name: &str, expected: usize| read_tensor(tensors, name, expected);
        let mut layers = Vec::new();
        let mut stored_cin = crate::pencilnet::STORED_INPUT_CHANNELS;
        for (i, &cout) in FILTERS.iter().enumerate() {
            let b = format!("block{}", i + 1);
            let w = get(&format!("{b}.conv.weight"), cout * stored_cin * 9)?;
            let cb = get(&format!("{b}.conv.bias"), cout)?;
            let gamma = get(&format!("{b}.bn.weight"), cout)?;
            let beta = get(&format!("{b}.bn.bias"), cout)?;
            let mean = get(&format!("{b}.bn.running_mean"), cout)?;
            let var = get(&format!("{b}.bn.running_var"), cout)?;
            // The first layer's three equal input channels become one: sum the kernel.
            let cin = if i == 0 { 1 } else { stored_cin };
            let mut weight = vec![0f32; cout * cin * 9];
            let mut bias = vec![0f32; cout];
            for o in 0..cout {
                let scale = gamma[o] / (var[o] + BN_EPS as f32).sqrt();
                for c in 0..stored_cin {
                    for k in 0..9 {
                        let dst = o * cin * 9 + (if i == 0 { 0 } else { c }) * 9 + k;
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
                pool: i < 5,
            });
            stored_cin = cout;
        }
        let g = config.grid;
        let flat = config.flat_features();
        let dense_w = get("dense.weight", g.len() * flat)?;
        let dense_b = get("dense.bias", g.len())?;
        // Buffer sizes: the largest im2col matrix and convolution output of any layer.
        let (mut h, mut w, mut cols, mut conv) = (g.height, g.width, 0, g.height * g.width);
        for l in &layers {
            cols = cols.max(l.cin * 9 * h * w);
            conv = conv.max(l.cout * h * w);
            if l.pool {
                h /= 2;
                w /= 2;
            }
        }
        Ok(Self {
            layers,
            dense_w,
            dense_b,
            grid: g,
            cols: vec![0.0; cols],
            conv_out: vec![0.0; conv],
            act: vec![0.0; conv],
            pad: vec![0.0; (g.height + 2) * (g.width + 2)],
            rows: vec![0.0; 2 * g.width],
        })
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
        self.act[..h * w].copy_from_slice(image);
        for (index, layer) in self.layers.iter().enumerate() {
            let hw = h * w;
            if layer.cin == 1 && layer.pool {
                pad_plane(image, h, w, &mut self.pad);
                let (ho, wo) = (h / 2, w / 2);
                for (o, b) in layer.bias.iter().enumerate() {
                    conv3x3_relu_pool(
                        &self.pad,
                        h,
                        w,
                        &layer.weight[o * 9..(o + 1) * 9],
                        *b,
                        &mut self.rows,
                        &mut self.act[o * ho * wo..(o + 1) * ho * wo],
                    );
                }
                h = ho;
                w = wo;
                block(index, &self.act[..layer.cout * h * w]);
                continue;
            }
            let k = layer.cin * 9;
            let band = band_rows(w);
            for y0 in (0..h).step_by(band) {
                let rows = y0..(y0 + band).min(h);
                let n = rows.len() * w;
                im2col3x3_rows(
                    &self.act[..layer.cin * hw],
                    layer.cin,
                    h,
                    w,
                    rows,
                    &mut self.cols[..k * n],
                );
                gemm_to_rows(
                    layer.cout,
                    n,
                    k,
                    &mut self.conv_out[y0 * w..layer.cout * hw],
                    hw,
                    Mat::rows(&layer.weight, k),
                    Mat::rows(&self.cols[..k * n], n),
                    false,
                );
            }
            let dst = &mut self.conv_out[..layer.cout * hw];
            let (ho, wo) = if layer.pool { (h / 2, w / 2) } else { (h, w) };
            bias_relu_pool(
                dst,
                &layer.bias,
                h,
                w,
                layer.pool,
                &mut self.act[..layer.cout * ho * wo],
            );
            h = ho;
            w = wo;
            block(index, &self.act[..layer.cout * h * w]);
        }
        // Dense over the H, W, C flattening.
        let c = FILTERS[5];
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
                        acc += row[base + ch] * self.act[ch * h * w + y * w + x];
                    }
                }
            }
            out[o] = acc;
        }
        Ok(())
    }
}

/// `out = pool(relu(conv + bias))` per channel; pool is 2x2, stride 2, flooring.
fn bias_relu_pool(conv: &[f32], bias: &[f32], h: usize, w: usize, pool: bool, out: &mut [f32]) {
    let hw = h * w;
    if !pool {
        for (c, b) in bias.iter().enumerate() {
            for (o, v) in out[c * hw..(c + 1) * hw]
                .iter_mut()
                .zip(&conv[c * hw..(c + 1) * hw])
            {
                *o = max2(v + b, 0.0);
            }
        }
        return;
    }
    let (ho, wo) = (h / 2, w / 2);
    for (c, b) in bias.iter().enumerate() {
        let plane = &conv[c * hw..(c + 1) * hw];
        let dst = &mut out[c * ho * wo..(c + 1) * ho * wo];
        for y in 0..ho {
            let r0 = &plane[2 * y * w..2 * y * w + 2 * wo];
            let r1 = &plane[(2 * y + 1) * w..(2 * y + 1) * w + 2 * wo];
            for (x, o) in dst[y * wo..(y + 1) * wo].iter_mut().enumerate() {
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
    use crate::pencilnet::{PencilNet, named_tensors};
    use candle_core::{DType, Device};
    use candle_nn::VarBuilder;
    use rand::{Rng, SeedableRng};

    fn trained_like(seed: u64) -> (candle_nn::VarMap, PencilNetConfig) {
        let c = PencilNetConfig::default();
        (crate::pencilnet::trained_like(&c, seed), c)
    }

    #[test]
    fn folded_equals_the_candle_model_in_eval_mode() {
        let dev = Device::Cpu;
        for seed in [1, 2] {
            let (vm, c) = trained_like(seed);
            let net = PencilNet::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), c).unwrap();
            let mut fast =
                FoldedPencilNet::from_tensors(&named_tensors(&vm, &c).unwrap(), &c).unwrap();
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
        let err = FoldedPencilNet::from_tensors(&t, &c)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("block3.bn.running_var"), "{err}");
        let mut t = good;
        t.retain(|(n, _)| n != "dense.bias");
        let err = FoldedPencilNet::from_tensors(&t, &c)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("dense.bias"), "{err}");
    }
}

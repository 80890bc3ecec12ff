//! PencilNet's training pass on the CPU: the train-mode forward pass (batch statistics)
//! and its backward pass written out by hand, every convolution an im2col and one GEMM,
//! the batch split over the threads of the current rayon pool, every buffer reused from
//! step to step. The same function and gradients as [`crate::reference::PencilNet`] in
//! train mode with candle's autograd (tested to 1e-4), several times faster: candle's
//! elementwise ops and reductions are single-threaded and allocate per op, and its conv
//! backward computes an input gradient the first layer never needs (docs/MODEL.md, "Network").
//!
//! A batch may hold several groups with their own batch-norm statistics, as separate
//! forward passes would; and a backward pass may add its gradients to the last one's, so
//! that groups can also go one pass each (the trainer's way: DER++'s three batches then
//! keep the buffers, and the cache, of one).

use gatelight_vision::simd_kernel;
use std::ops::Range;

use candle_core::{Device, Tensor};
use rayon::prelude::*;
use thiserror::Error;

use crate::kernels::{
    Mat, affine_relu, affine_relu_pool, band_rows, centred_affine, col2im3x3_rows_add,
    conv3x3_plane, gemm, gemm_to_rows, im2col3x3_rows, pad_plane, sum_and_squares,
};
use crate::spec::{BLOCKS, BN_EPS, PencilNetConfig, STORED_INPUT_CHANNELS};
use crate::weights::{WeightsError, check_shapes, read_tensor};

#[derive(Debug, Error)]
pub enum PassError {
    #[error("group {group} holds {got} values, not a whole number of {h}x{w} images")]
    Input {
        group: usize,
        got: usize,
        h: usize,
        w: usize,
    },
    #[error("groups of {sizes:?} values: a batch needs at least one group and no empty one")]
    Groups { sizes: Vec<usize> },
    #[error("output gradient holds {got} values, expected {expected}")]
    OutputGradient { got: usize, expected: usize },
    #[error("backward pass without a forward pass")]
    NoForward,
    #[error("the gradient of block {block}'s features has {got} values, the block {expected}")]
    FeatureGradient {
        block: usize,
        got: usize,
        expected: usize,
    },
}

/// Where a named tensor lives in the flat parameter vector.
#[derive(Debug, Clone)]
pub struct Slot {
    pub name: String,
    pub shape: Vec<usize>,
    pub range: Range<usize>,
}

struct Block {
    /// Input channels as computed (the first layer's three equal channels run as one).
    cin: usize,
    cout: usize,
    /// Input (and convolution output) size.
    h: usize,
    w: usize,
    pool: bool,
    weight: Range<usize>,
    gamma: Range<usize>,
    beta: Range<usize>,
    bias: Range<usize>,
    running_mean: Range<usize>,
    running_var: Range<usize>,
}

impl Block {
    fn out_size(&self) -> (usize, usize) {
        if self.pool {
            (self.h / 2, self.w / 2)
        } else {
            (self.h, self.w)
        }
    }
    fn k(&self) -> usize {
        self.cin * 9
    }
}

/// Per-thread scratch: an im2col matrix, a convolution-output gradient, a column
/// gradient and a kernel-gradient accumulator, sized for the largest layer.
#[derive(Default)]
struct Worker {
    cols: Vec<f32>,
    dz: Vec<f32>,
    dcols: Vec<f32>,
    dw: Vec<f32>,
    /// The input image with a zero border, for the direct first layer.
    pad: Vec<f32>,
}

/// Batch-norm terms of one group and channel.
#[derive(Clone, Copy, Default)]
struct Norm {
    mean: f32,
    inv_std: f32,
}

/// Batch statistics of one group and channel as the running ones take them: the mean
/// with the conv bias, the unbiased variance.
#[derive(Clone, Copy, Default)]
struct BatchStat {
    mean: f64,
    var: f64,
}

/// Backward coefficients of one group and channel: `dz = k * dy + c + s * (z - mean)`
/// (centred before scaling: `a * z + b` loses digits when the mean dwarfs the spread).
#[derive(Clone, Copy, Default)]
struct Coef {
    k: f32,
    c: f32,
    s: f32,
    mean: f32,
}

pub struct TrainingNet {
    config: PencilNetConfig,
    slots: Vec<Slot>,
    params: Vec<f32>,
    grads: Vec<f32>,
    blocks: Vec<Block>,
    dense_w: Range<usize>,
    dense_b: Range<usize>,
    /// Samples of each batch-norm group, and the group of each sample.
    groups: Vec<Range<usize>>,
    group_of: Vec<usize>,
    batch: usize,
    /// `acts[0]` the input, `acts[l + 1]` the output of block `l` (after its pool).
    acts: Vec<Vec<f32>>,
    /// Convolution outputs without the bias (batch norm removes it in train mode).
    zs: Vec<Vec<f32>>,
    /// Which of the four pixels won each pool window.
    argmax: Vec<Vec<u8>>,
    /// The first block's conv output at each pool winner (its full output is not kept).
    winner_z: Vec<f32>,
    /// Gradients of `acts`.
    dacts: Vec<Vec<f32>>,
    norms: Vec<Vec<Norm>>,
    /// Per block, the batch statistics the last forward pass folded into the running
    /// ones (empty with frozen norms).
    batch_stats: Vec<Vec<BatchStat>>,
    partial: Vec<f64>,
    coefs: Vec<Coef>,
    out: Vec<f32>,
    first_kernel: Vec<f32>,
    workers: Vec<Worker>,
    forward_done: bool,
    frozen_norms: bool,
}

impl TrainingNet {
    /// From named tensors (those of [`crate::weights::named_tensors`] or a weights
    /// file); checks names, sizes and finite values.
    pub fn from_tensors(
        tensors: &[(String, Tensor)],
        config: &PencilNetConfig,
    ) -> Result<Self, WeightsError> {
        check_shapes(tensors, config)?;
        let mut slots = Vec::new();
        let mut params = Vec::new();
        for (name, shape) in config.tensor_shapes() {
            let n: usize = shape.iter().product();
            let v = read_tensor(tensors, &name, n)?;
            let start = params.len();
            params.extend_from_slice(&v);
            slots.push(Slot {
                name,
                shape,
                range: start..start + n,
            });
        }
        let range = |name: &str| {
            slots
                .iter()
                .find(|s| s.name == name)
                .map(|s| s.range.clone())
                .ok_or_else(|| WeightsError::Missing(name.into()))
        };
        let (mut h, mut w) = (config.grid.height, config.grid.width);
        let mut blocks = Vec::new();
        for block in &BLOCKS {
            let (b, cout, pool) = (block.name, block.filters, block.pool);
            // A single-channel block runs its summed kernel on one channel.
            let cin = if block.single_channel_input {
                1
            } else {
                block.stored_input_channels
            };
            blocks.push(Block {
                cin,
                cout,
                h,
                w,
                pool,
                weight: range(&format!("{b}.conv.weight"))?,
                bias: range(&format!("{b}.conv.bias"))?,
                gamma: range(&format!("{b}.bn.weight"))?,
                beta: range(&format!("{b}.bn.bias"))?,
                running_mean: range(&format!("{b}.bn.running_mean"))?,
                running_var: range(&format!("{b}.bn.running_var"))?,
            });
            if pool {
                h /= 2;
                w /= 2;
            }
        }
        let threads = rayon::current_num_threads().max(1);
        let (mut cols, mut conv, mut dw) = (0, 0, 0);
        for b in &blocks {
            cols = cols.max(b.k() * b.h * b.w);
            conv = conv.max(b.cout * b.h * b.w);
            dw = dw.max(b.cout * b.k());
        }
        let workers = (0..threads)
            .map(|_| Worker {
                cols: vec![0.0; cols],
                dz: vec![0.0; conv],
                dcols: vec![0.0; cols],
                dw: vec![0.0; dw],
                pad: vec![0.0; (config.grid.height + 2) * (config.grid.width + 2)],
            })
            .collect();
        let grads = vec![0.0; params.len()];
        Ok(Self {
            config: *config,
            dense_w: range("dense.weight")?,
            dense_b: range("dense.bias")?,
            slots,
            params,
            grads,
            blocks,
            groups: Vec::new(),
            group_of: Vec::new(),
            batch: 0,
            acts: vec![Vec::new(); BLOCKS.len() + 1],
            zs: vec![Vec::new(); BLOCKS.len()],
            argmax: vec![Vec::new(); BLOCKS.len()],
            winner_z: Vec::new(),
            dacts: vec![Vec::new(); BLOCKS.len() + 1],
            norms: vec![Vec::new(); BLOCKS.len()],
            batch_stats: vec![Vec::new(); BLOCKS.len()],
            partial: Vec::new(),
            coefs: Vec::new(),
            out: Vec::new(),
            first_kernel: Vec::new(),
            workers,
            forward_done: false,
            frozen_norms: false,
        })
    }

    /// Every tensor's place in [`Self::params`], in the order of
    /// [`PencilNetConfig::tensor_shapes`].
    pub fn slots(&self) -> &[Slot] {
        &self.slots
    }

    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// Gradients of the last [`Self::backward`], laid out as the parameters (zero for
    /// the running statistics and for the conv biases, which batch norm cancels).
    pub fn grads(&self) -> &[f32] {
        &self.grads
    }

    /// Train-mode outputs of the last [`Self::forward_train`], `n * rows * cols * 5`.
    pub fn outputs(&self) -> &[f32] {
        &self.out
    }

    /// Samples in the last [`Self::forward_train`].
    pub fn batch_size(&self) -> usize {
        self.batch
    }

    /// Values per input image (`height * width`).
    pub fn pixels(&self) -> usize {
        self.config.grid.height * self.config.grid.width
    }

    /// Output values per image (`rows * cols * 5`).
    pub fn cells(&self) -> usize {
        self.config.grid.len()
    }

    /// Parameters and gradients at once, for an optimiser step (and the terms, such as
    /// an L2 penalty, that it adds to the gradients first).
    pub fn params_and_grads_mut(&mut self) -> (&mut [f32], &mut [f32]) {
        (&mut self.params, &mut self.grads)
    }

    /// Copies of every tensor, named, on the CPU.
    pub fn to_tensors(&self) -> candle_core::Result<Vec<(String, Tensor)>> {
        self.slots
            .iter()
            .map(|s| {
                Ok((
                    s.name.clone(),
                    Tensor::from_slice(
                        &self.params[s.range.clone()],
                        s.shape.as_slice(),
                        &Device::Cpu,
                    )?,
                ))
            })
            .collect()
    }

    /// Batch norm normalises with its running statistics and leaves them alone (as in
    /// inference), instead of using and folding in each group's batch statistics: for
    /// fine-tuning on small, correlated batches of a stream, whose statistics would
    /// drag the running ones away from what infer sees. The conv biases then get their
    /// gradient.
    pub fn set_frozen_norms(&mut self, frozen: bool) {
        self.frozen_norms = frozen;
    }

    /// Overwrites every parameter from named tensors (checked as in `from_tensors`).
    pub fn load_tensors(&mut self, tensors: &[(String, Tensor)]) -> Result<(), WeightsError> {
        check_shapes(tensors, &self.config)?;
        let mut values = Vec::with_capacity(self.slots.len());
        for s in &self.slots {
            values.push(read_tensor(tensors, &s.name, s.range.len())?);
        }
        for (s, v) in self.slots.iter().zip(values) {
            self.params[s.range.clone()].copy_from_slice(&v);
        }
        Ok(())
    }

    /// Train-mode forward pass of image groups (each `n * height * width` values in
    /// [0, 1]), every group with its own batch-norm statistics; updates the running
    /// statistics once per group (as one forward pass per group would) and returns the
    /// outputs of all groups in order, `n * rows * cols * 5`.
    pub fn forward_train(&mut self, groups: &[&[f32]]) -> Result<&[f32], PassError> {
        let (h, w) = (self.config.grid.height, self.config.grid.width);
        if groups.is_empty() || groups.iter().any(|g| g.is_empty()) {
            return Err(PassError::Groups {
                sizes: groups.iter().map(|g| g.len()).collect(),
            });
        }
        if let Some((group, g)) = groups
            .iter()
            .enumerate()
            .find(|(_, g)| g.len() % (h * w) != 0)
        {
            return Err(PassError::Input {
                group,
                got: g.len(),
                h,
                w,
            });
        }
        self.forward_done = false;
        self.batch = groups.iter().map(|g| g.len()).sum::<usize>() / (h * w);
        self.groups.clear();
        self.group_of.clear();
        let mut start = 0;
        for (g, images) in groups.iter().enumerate() {
            let size = images.len() / (h * w);
            self.groups.push(start..start + size);
            self.group_of.extend(std::iter::repeat_n(g, size));
            start += size;
        }
        self.size_buffers();
        let mut at = 0;
        for g in groups {
            self.acts[0][at..at + g.len()].copy_from_slice(g);
            at += g.len();
        }
        let b0 = &self.blocks[0];
        self.first_kernel.clear();
        self.first_kernel.resize(b0.cout * 9, 0.0);
        for o in 0..b0.cout {
            for c in 0..STORED_INPUT_CHANNELS {
                for k in 0..9 {
                    self.first_kernel[o * 9 + k] +=
                        self.params[b0.weight.start + (o * STORED_INPUT_CHANNELS + c) * 9 + k];
                }
            }
        }
        self.forward_first_block();
        for l in 1..self.blocks.len() {
            self.forward_block(l);
        }
        self.dense_forward();
        self.forward_done = true;
        Ok(&self.out)
    }

    /// Train-mode output of block `block` (after its pool) in the last
    /// [`Self::forward_train`], `n * C * H * W`; empty for a block that does not exist.
    pub fn features(&self, block: usize) -> &[f32] {
        self.acts.get(block + 1).map_or(&[], |a| a.as_slice())
    }

    /// Backward pass from the gradient of the loss with respect to the outputs of the
    /// last [`Self::forward_train`]; overwrites [`Self::grads`].
    pub fn backward(&mut self, d_out: &[f32]) -> Result<(), PassError> {
        self.backward_with_features(d_out, &[], false)
    }

    /// [`Self::backward`] with gradients of further loss terms on block outputs
    /// (`d_features[l]`, shaped as [`Self::features`]`(l)`; `None` or missing: no term);
    /// `accumulate` adds the gradients to [`Self::grads`] instead of overwriting them.
    pub fn backward_with_features(
        &mut self,
        d_out: &[f32],
        d_features: &[Option<&[f32]>],
        accumulate: bool,
    ) -> Result<(), PassError> {
        if let Some((block, d)) = d_features.iter().enumerate().find_map(|(l, d)| {
            d.filter(|d| d.len() != self.features(l).len())
                .map(|d| (l, d))
        }) {
            return Err(PassError::FeatureGradient {
                block,
                got: d.len(),
                expected: self.features(block).len(),
            });
        }
        if !self.forward_done {
            return Err(PassError::NoForward);
        }
        if d_out.len() != self.out.len() {
            return Err(PassError::OutputGradient {
                got: d_out.len(),
                expected: self.out.len(),
            });
        }
        if !accumulate {
            self.grads.fill(0.0);
        }
        self.dense_backward(d_out);
        for l in (0..self.blocks.len()).rev() {
            if let Some(Some(d)) = d_features.get(l) {
                for (a, g) in self.dacts[l + 1].iter_mut().zip(d.iter()) {
                    *a += g;
                }
            }
            self.backward_block(l);
        }
        Ok(())
    }

    fn size_buffers(&mut self) {
        let n = self.batch;
        self.acts[0].resize(n * self.config.grid.height * self.config.grid.width, 0.0);
        for (l, b) in self.blocks.iter().enumerate() {
            let (ho, wo) = b.out_size();
            if l == 0 {
                // The first block keeps its pool winners' conv outputs only.
                self.winner_z.resize(n * b.cout * ho * wo, 0.0);
            } else {
                self.zs[l].resize(n * b.cout * b.h * b.w, 0.0);
            }
            self.acts[l + 1].resize(n * b.cout * ho * wo, 0.0);
            self.dacts[l + 1].resize(n * b.cout * ho * wo, 0.0);
            self.argmax[l].resize(n * b.cout * ho * wo, 0);
            if l > 0 {
                self.dacts[l].resize(n * b.cin * b.h * b.w, 0.0);
            }
        }
        let cmax = BLOCKS.iter().map(|b| b.filters).max().unwrap_or(0);
        self.partial.resize(n * cmax * 2, 0.0);
        self.out.resize(n * self.config.grid.len(), 0.0);
    }

    /// Samples per thread.
    fn chunk(&self) -> usize {
        self.batch.div_ceil(self.workers.len())
    }

    /// The first block (one input channel after summing the kernel, then a pool) runs
    /// directly and is never stored at full size: its conv output (16 planes of 160x120
    /// per sample, 118 MB for a DER++ step) is recomputed where it is needed, which costs
    /// less than the memory traffic. `wk.dz` holds one plane of it at a time here.
    fn forward_first_block(&mut self) {
        let chunk = self.chunk();
        let b = &self.blocks[0];
        let (cout, h, w) = (b.cout, b.h, b.w);
        let hw = h * w;
        let (ho, wo) = b.out_size();
        let out_len = cout * ho * wo;
        let n = self.batch;
        let kernel = &self.first_kernel;
        // Out of `self` for the block, so that `update_norms` can borrow it.
        let mut acts = std::mem::take(&mut self.acts);
        let (lower, upper) = acts.split_at_mut(1);
        let x_all = &lower[0];
        let partial = &mut self.partial[..n * cout * 2];
        partial
            .par_chunks_mut(chunk * cout * 2)
            .zip(self.workers.par_iter_mut())
            .enumerate()
            .for_each(|(t, (part, wk))| {
                for (i, ps) in part.chunks_exact_mut(cout * 2).enumerate() {
                    let s = t * chunk + i;
                    pad_plane(&x_all[s * hw..(s + 1) * hw], h, w, &mut wk.pad);
                    for o in 0..cout {
                        let z = &mut wk.dz[..hw];
                        conv3x3_plane(&wk.pad, h, w, &kernel[o * 9..(o + 1) * 9], z);
                        let (s1, s2) = sum_and_squares(z);
                        ps[2 * o] = s1;
                        ps[2 * o + 1] = s2;
                    }
                }
            });
        self.update_norms(0);
        let b = &self.blocks[0];
        let gamma = &self.params[b.gamma.clone()];
        let beta = &self.params[b.beta.clone()];
        let norms = &self.norms[0];
        let group_of = &self.group_of;
        let kernel = &self.first_kernel;
        upper[0]
            .par_chunks_mut(chunk * out_len)
            .zip(self.argmax[0].par_chunks_mut(chunk * out_len))
            .zip(self.winner_z.par_chunks_mut(chunk * out_len))
            .zip(self.workers.par_iter_mut())
            .enumerate()
            .for_each(|(t, (((out, am), zw), wk))| {
                for i in 0..out.len() / out_len {
                    let s = t * chunk + i;
                    pad_plane(&x_all[s * hw..(s + 1) * hw], h, w, &mut wk.pad);
                    for c in 0..cout {
                        let z = &mut wk.dz[..hw];
                        conv3x3_plane(&wk.pad, h, w, &kernel[c * 9..(c + 1) * 9], z);
                        let nm = norms[group_of[s] * cout + c];
                        let a = gamma[c] * nm.inv_std;
                        let off = beta[c] - nm.mean * a;
                        let r = i * out_len + c * ho * wo..i * out_len + (c + 1) * ho * wo;
                        let (o, m) = (&mut out[r.clone()], &mut am[r.clone()]);
                        affine_relu_pool(z, w, ho, wo, a, off, o, m);
                        // The winners' conv outputs: all the backward pass needs of z
                        // for its batch-norm sums.
                        for (j, zv) in zw[r].iter_mut().enumerate() {
                            *zv = z[winner_pixel(j / wo, j % wo, m[j], w)];
                        }
                    }
                }
            });
        self.acts = acts;
    }

    /// Batch statistics of block `l` per group from the per-sample sums in `partial`,
    /// and the running statistics as candle keeps them (the mean includes the conv
    /// bias; the variance is unbiased).
    fn update_norms(&mut self, l: usize) {
        let b = &self.blocks[l];
        let (cout, hw) = (b.cout, b.h * b.w);
        let mut norms = std::mem::take(&mut self.norms[l]);
        norms.clear();
        let mut stats = std::mem::take(&mut self.batch_stats[l]);
        stats.clear();
        if self.frozen_norms {
            for _ in &self.groups {
                for c in 0..cout {
                    let bias = self.params[b.bias.start + c];
                    let rv = self.params[b.running_var.start + c] as f64;
                    norms.push(Norm {
                        // z has no bias; the running mean includes it.
                        mean: self.params[b.running_mean.start + c] - bias,
                        inv_std: (1.0 / (rv + BN_EPS).sqrt()) as f32,
                    });
                }
            }
            self.norms[l] = norms;
            self.batch_stats[l] = stats;
            return;
        }
        for g in &self.groups {
            let m = (g.len() * hw) as f64;
            for c in 0..cout {
                let (s1, s2) = group_sums(&self.partial, g.clone(), cout, c);
                let mean = s1 / m;
                let var = (s2 / m - mean * mean).max(0.0);
                norms.push(Norm {
                    mean: mean as f32,
                    inv_std: (1.0 / (var + BN_EPS).sqrt()) as f32,
                });
                let bias = self.params[b.bias.start + c] as f64;
                let unbiased = if m > 1.0 { var * m / (m - 1.0) } else { var };
                stats.push(BatchStat {
                    mean: mean + bias,
                    var: unbiased,
                });
            }
        }
        self.norms[l] = norms;
        self.fold_running(l, &stats);
        self.batch_stats[l] = stats;
    }

    /// Moves block `l`'s running statistics towards each group's batch statistics in
    /// turn (`stats`: per group, per channel).
    fn fold_running(&mut self, l: usize, stats: &[BatchStat]) {
        let b = &self.blocks[l];
        let momentum = self.config.bn_momentum;
        for group in stats.chunks(b.cout) {
            for (c, s) in group.iter().enumerate() {
                let rm = &mut self.params[b.running_mean.start + c];
                *rm = ((1.0 - momentum) * *rm as f64 + momentum * s.mean) as f32;
                let rv = &mut self.params[b.running_var.start + c];
                *rv = ((1.0 - momentum) * *rv as f64 + momentum * s.var) as f32;
            }
        }
    }

    /// Takes `other`'s parameters (running statistics included) and batch-norm mode, so
    /// that a pass on `other` is the pass this network would run.
    pub fn copy_state_from(&mut self, other: &TrainingNet) {
        self.params.copy_from_slice(&other.params);
        self.frozen_norms = other.frozen_norms;
    }

    /// Adds the last pass of `other`, a copy of this network run beside it (see
    /// [`Self::copy_state_from`]), as if it had run here next: its gradients to this
    /// one's, its batch statistics to the running statistics, in the order one pass
    /// after the other would have folded them.
    pub fn absorb_pass(&mut self, other: &TrainingNet) {
        for (g, o) in self.grads.iter_mut().zip(&other.grads) {
            *g += o;
        }
        // Empty with frozen norms.
        for l in 0..self.blocks.len() {
            if let Some(stats) = other.batch_stats.get(l) {
                self.fold_running(l, stats);
            }
        }
    }

    fn forward_block(&mut self, l: usize) {
        let chunk = self.chunk();
        let b = &self.blocks[l];
        let (cin, cout, h, w, k) = (b.cin, b.cout, b.h, b.w, b.k());
        let hw = h * w;
        let (ho, wo) = b.out_size();
        let weight = &self.params[b.weight.clone()];
        let mut acts = std::mem::take(&mut self.acts);
        let (lower, upper) = acts.split_at_mut(l + 1);
        let x_all = &lower[l];
        let n = self.batch;
        let partial = &mut self.partial[..n * cout * 2];
        // Convolution and per-sample channel sums.
        self.zs[l]
            .par_chunks_mut(chunk * cout * hw)
            .zip(partial.par_chunks_mut(chunk * cout * 2))
            .zip(self.workers.par_iter_mut())
            .enumerate()
            .for_each(|(t, ((z, part), wk))| {
                for (i, (zs, ps)) in z
                    .chunks_exact_mut(cout * hw)
                    .zip(part.chunks_exact_mut(cout * 2))
                    .enumerate()
                {
                    let s = t * chunk + i;
                    let x = &x_all[s * cin * hw..(s + 1) * cin * hw];
                    // In bands of rows whose im2col matrix stays in cache.
                    let band = band_rows(w);
                    for y0 in (0..h).step_by(band) {
                        let rows = y0..(y0 + band).min(h);
                        let n = rows.len() * w;
                        let cols = &mut wk.cols[..k * n];
                        im2col3x3_rows(x, cin, h, w, rows, cols);
                        gemm_to_rows(
                            cout,
                            n,
                            k,
                            &mut zs[y0 * w..],
                            hw,
                            Mat::rows(weight, k),
                            Mat::rows(cols, n),
                            false,
                        );
                    }
                    for c in 0..cout {
                        let (s1, s2) = sum_and_squares(&zs[c * hw..(c + 1) * hw]);
                        ps[2 * c] = s1;
                        ps[2 * c + 1] = s2;
                    }
                }
            });
        self.update_norms(l);
        // Normalise, ReLU, pool.
        let b = &self.blocks[l];
        let gamma = &self.params[b.gamma.clone()];
        let beta = &self.params[b.beta.clone()];
        let norms = &self.norms[l];
        let group_of = &self.group_of;
        let z_all = &self.zs[l];
        let pool = b.pool;
        let out_len = cout * ho * wo;
        upper[0]
            .par_chunks_mut(out_len)
            .zip(self.argmax[l].par_chunks_mut(out_len))
            .enumerate()
            .for_each(|(s, (out, am))| {
                let z = &z_all[s * cout * hw..(s + 1) * cout * hw];
                for c in 0..cout {
                    let nm = norms[group_of[s] * cout + c];
                    let a = gamma[c] * nm.inv_std;
                    let off = beta[c] - nm.mean * a;
                    let plane = &z[c * hw..(c + 1) * hw];
                    let o = &mut out[c * ho * wo..(c + 1) * ho * wo];
                    if pool {
                        let am = &mut am[c * ho * wo..(c + 1) * ho * wo];
                        affine_relu_pool(plane, w, ho, wo, a, off, o, am);
                    } else {
                        affine_relu(plane, a, off, o);
                    }
                }
            });
        self.acts = acts;
    }

    fn dense_forward(&mut self) {
        let last = &self.blocks[self.blocks.len() - 1];
        let (ho, wo) = last.out_size();
        let (c, p) = (last.cout, ho * wo);
        let feat = &self.acts[self.blocks.len()];
        let wd = &self.params[self.dense_w.clone()];
        let bd = &self.params[self.dense_b.clone()];
        let outs = bd.len();
        for s in 0..self.batch {
            let f = &feat[s * c * p..(s + 1) * c * p];
            for o in 0..outs {
                let row = &wd[o * c * p..(o + 1) * c * p];
                let mut acc = bd[o];
                // Keras flattens H, W, C.
                for q in 0..p {
                    for ch in 0..c {
                        acc += row[q * c + ch] * f[ch * p + q];
                    }
                }
                self.out[s * outs + o] = acc;
            }
        }
    }

    fn dense_backward(&mut self, d_out: &[f32]) {
        let nb = self.blocks.len();
        let last = &self.blocks[nb - 1];
        let (ho, wo) = last.out_size();
        let (c, p) = (last.cout, ho * wo);
        let feat = &self.acts[nb];
        let outs = self.dense_b.len();
        let wd = &self.params[self.dense_w.clone()];
        let (gw, gb) = {
            let (lo, hi) = self.grads.split_at_mut(self.dense_b.start);
            (&mut lo[self.dense_w.clone()], &mut hi[..outs])
        };
        let dfeat = &mut self.dacts[nb];
        dfeat.fill(0.0);
        for s in 0..self.batch {
            let f = &feat[s * c * p..(s + 1) * c * p];
            let df = &mut dfeat[s * c * p..(s + 1) * c * p];
            for o in 0..outs {
                let g = d_out[s * outs + o];
                if g == 0.0 {
                    continue;
                }
                gb[o] += g;
                let row = &wd[o * c * p..(o + 1) * c * p];
                let grow = &mut gw[o * c * p..(o + 1) * c * p];
                for q in 0..p {
                    for ch in 0..c {
                        grow[q * c + ch] += g * f[ch * p + q];
                        df[ch * p + q] += g * row[q * c + ch];
                    }
                }
            }
        }
    }

    fn backward_block(&mut self, l: usize) {
        // The first block is direct (see `forward_first_block`).
        let direct = l == 0;
        let winner_z = &self.winner_z;
        let chunk = self.chunk();
        let n = self.batch;
        let b = &self.blocks[l];
        let (cin, cout, h, w, k) = (b.cin, b.cout, b.h, b.w, b.k());
        let hw = h * w;
        let (ho, wo) = b.out_size();
        let out_len = cout * ho * wo;
        let pool = b.pool;
        let each_active = Plane { pool, w, ho, wo };
        let z_all = &self.zs[l];
        let out_all = &self.acts[l + 1];
        let am_all = &self.argmax[l];
        let (lower, upper) = self.dacts.split_at_mut(l + 1);
        let dout_all = &upper[0];
        let dx_all = &mut lower[l];
        let norms = &self.norms[l];
        let group_of = &self.group_of;
        // Per-sample sums of dy and dy * x_hat over the outputs that had a gradient.
        let partial = &mut self.partial[..n * cout * 2];
        partial
            .par_chunks_mut(cout * 2)
            .enumerate()
            .for_each(|(s, ps)| {
                for c in 0..cout {
                    let nm = norms[group_of[s] * cout + c];
                    let base = s * out_len + c * ho * wo;
                    let am = &am_all[base..base + ho * wo];
                    let (mut sdy, mut sdyx) = (0.0f64, 0.0f64);
                    let r = base..base + ho * wo;
                    if direct {
                        let zw = &winner_z[r.clone()];
                        for ((g, o), z) in dout_all[r.clone()].iter().zip(&out_all[r]).zip(zw) {
                            let g = if *o > 0.0 { *g } else { 0.0 };
                            let xh = (z - nm.mean) * nm.inv_std;
                            sdy += g as f64;
                            sdyx += (g * xh) as f64;
                        }
                    } else {
                        let zp = &z_all[(s * cout + c) * hw..(s * cout + c + 1) * hw];
                        each_active.each(&dout_all[r.clone()], &out_all[r], am, |i, g| {
                            let xh = (zp[i] - nm.mean) * nm.inv_std;
                            sdy += g as f64;
                            sdyx += (g * xh) as f64;
                        });
                    }
                    ps[2 * c] = sdy;
                    ps[2 * c + 1] = sdyx;
                }
            });
        let mut coefs = std::mem::take(&mut self.coefs);
        coefs.clear();
        for (gi, g) in self.groups.iter().enumerate() {
            let m = (g.len() * hw) as f64;
            for c in 0..cout {
                let (sdy, sdyx) = group_sums(&self.partial, g.clone(), cout, c);
                self.grads[b.gamma.start + c] += sdyx as f32;
                self.grads[b.beta.start + c] += sdy as f32;
                let nm = self.norms[l][gi * cout + c];
                let kk = self.params[b.gamma.start + c] as f64 * nm.inv_std as f64;
                if self.frozen_norms {
                    // An affine map: no batch statistics to differentiate.
                    self.grads[b.bias.start + c] += (kk * sdy) as f32;
                    coefs.push(Coef {
                        k: kk as f32,
                        c: 0.0,
                        s: 0.0,
                        mean: nm.mean,
                    });
                    continue;
                }
                let (mdy, mdyx) = (sdy / m, sdyx / m);
                let inv = nm.inv_std as f64;
                coefs.push(Coef {
                    k: kk as f32,
                    c: (-kk * mdy) as f32,
                    s: (-kk * inv * mdyx) as f32,
                    mean: nm.mean,
                });
            }
        }
        self.coefs = coefs;
        let coefs = &self.coefs;
        let weight: &[f32] = if l == 0 {
            &self.first_kernel
        } else {
            &self.params[b.weight.clone()]
        };
        let x_all = &self.acts[l];
        let dx_len = if l > 0 { cin * hw } else { 0 };
        let threads = n.div_ceil(chunk);
        let work = |t: usize, wk: &mut Worker, dx: &mut [f32]| {
            let samples = (t * chunk..((t + 1) * chunk).min(n)).enumerate();
            for (i, s) in samples {
                if direct {
                    // The first layer directly: its input needs no gradient, its conv
                    // output is recomputed, and the conv-output gradient lives one row at
                    // a time.
                    pad_plane(&x_all[s * hw..(s + 1) * hw], h, w, &mut wk.pad);
                    if i == 0 {
                        wk.dw[..cout * 9].fill(0.0);
                    }
                    for c in 0..cout {
                        let cf = coefs[group_of[s] * cout + c];
                        let base = s * out_len + c * ho * wo;
                        let r = base..base + ho * wo;
                        let z = &mut wk.cols[..hw];
                        conv3x3_plane(&wk.pad, h, w, &weight[c * 9..(c + 1) * 9], z);
                        first_layer_kernel_grad(
                            &wk.pad,
                            &wk.cols[..hw],
                            &dout_all[r.clone()],
                            &out_all[r.clone()],
                            &am_all[r],
                            (h, w),
                            [cf.k, cf.c, cf.s, cf.mean],
                            &mut wk.dz[..w],
                            &mut wk.dw[c * 9..(c + 1) * 9],
                        );
                    }
                    continue;
                }
                let dz = &mut wk.dz[..cout * hw];
                let zs = &z_all[s * cout * hw..(s + 1) * cout * hw];
                for c in 0..cout {
                    let cf = coefs[group_of[s] * cout + c];
                    let plane = &mut dz[c * hw..(c + 1) * hw];
                    let base = s * out_len + c * ho * wo;
                    let r = base..base + ho * wo;
                    let planes = (
                        &dout_all[r.clone()],
                        &out_all[r.clone()],
                        &am_all[r.clone()],
                    );
                    if pool {
                        pooled_dz_plane(
                            &zs[c * hw..(c + 1) * hw],
                            planes,
                            (h, w),
                            [cf.k, cf.c, cf.s, cf.mean],
                            plane,
                        );
                    } else {
                        centred_affine(&zs[c * hw..(c + 1) * hw], cf.c, cf.s, cf.mean, plane);
                        each_active.each(planes.0, planes.1, planes.2, |i, g| plane[i] += cf.k * g);
                    }
                }
                let x = &x_all[s * cin * hw..(s + 1) * cin * hw];
                let d = &mut dx[i * dx_len..(i + 1) * dx_len];
                d.fill(0.0);
                let band = band_rows(w);
                for y0 in (0..h).step_by(band) {
                    let rows = y0..(y0 + band).min(h);
                    let n = rows.len() * w;
                    let cols = &mut wk.cols[..k * n];
                    im2col3x3_rows(x, cin, h, w, rows.clone(), cols);
                    // This band's columns of the conv-output gradient.
                    let dz_band = Mat {
                        data: &dz[y0 * w..],
                        cs: 1,
                        rs: hw,
                    };
                    gemm(
                        cout,
                        k,
                        n,
                        &mut wk.dw[..cout * k],
                        dz_band,
                        Mat::transposed(cols, n),
                        i > 0 || y0 > 0,
                    );
                    if dx_len > 0 {
                        let dcols = &mut wk.dcols[..k * n];
                        gemm(
                            k,
                            n,
                            cout,
                            dcols,
                            Mat::transposed(weight, k),
                            dz_band,
                            false,
                        );
                        col2im3x3_rows_add(dcols, cin, h, w, rows, d);
                    }
                }
            }
        };
        if dx_len > 0 {
            dx_all
                .par_chunks_mut(chunk * dx_len)
                .zip(self.workers.par_iter_mut())
                .enumerate()
                .for_each(|(t, (dx, wk))| work(t, wk, dx));
        } else {
            self.workers[..threads]
                .par_iter_mut()
                .enumerate()
                .for_each(|(t, wk)| work(t, wk, &mut []));
        }
        let gw = &mut self.grads[b.weight.clone()];
        for wk in &self.workers[..threads] {
            let dw = &wk.dw[..cout * k];
            if l == 0 {
                // The summed kernel's gradient is that of each of the three channels.
                for o in 0..cout {
                    for c in 0..STORED_INPUT_CHANNELS {
                        for kk in 0..9 {
                            gw[(o * STORED_INPUT_CHANNELS + c) * 9 + kk] += dw[o * 9 + kk];
                        }
                    }
                }
            } else {
                for (g, d) in gw.iter_mut().zip(dw) {
                    *g += d;
                }
            }
        }
    }
}

/// Row `y` of batch norm's input gradient for a pooled block, in one pass:
/// `c + s * (z - mean)` everywhere, plus `k * dy` at the pixel that won its pool window
/// where that unit was on (`coef = [k, c, s, mean]`). One pass on purpose: adding the
/// scattered terms after a vector store of the row stalls on store forwarding.
#[inline(always)]
fn pooled_dz_row(
    z: &[f32],
    y: usize,
    planes: (&[f32], &[f32], &[u8]),
    wo: usize,
    ho: usize,
    coef: [f32; 4],
    row: &mut [f32],
) {
    let [k, c, s, mean] = coef;
    let (dout, out, winner) = planes;
    let w = row.len();
    if y >= 2 * ho {
        for (r, v) in row.iter_mut().zip(z) {
            *r = c + s * (v - mean);
        }
        return;
    }
    let (py, half) = (y / 2, (y & 1) as u8);
    let r = py * wo..(py + 1) * wo;
    let (d, o, m) = (&dout[r.clone()], &out[r.clone()], &winner[r]);
    // Masks as arithmetic, so that the loop vectorises.
    for px in 0..wo {
        let a = m[px];
        let on = (o[px] > 0.0) as u32 as f32 * ((a >> 1) == half) as u32 as f32;
        let g = k * d[px] * on;
        let right = (a & 1) as f32;
        row[2 * px] = c + s * (z[2 * px] - mean) + g * (1.0 - right);
        row[2 * px + 1] = c + s * (z[2 * px + 1] - mean) + g * right;
    }
    for x in 2 * wo..w {
        row[x] = c + s * (z[x] - mean);
    }
}

simd_kernel! {
    /// A pooled block's whole conv-output gradient plane, by [`pooled_dz_row`].
    fn pooled_dz_plane(
        z: &[f32],
        planes: (&[f32], &[f32], &[u8]),
        size: (usize, usize),
        coef: [f32; 4],
        dz: &mut [f32],
    ) {
        let (h, w) = size;
        for y in 0..h {
            pooled_dz_row(
                &z[y * w..(y + 1) * w],
                y,
                planes,
                w / 2,
                h / 2,
                coef,
                &mut dz[y * w..(y + 1) * w],
            );
        }
    }
}

simd_kernel! {
    /// Adds to `dw` (a 3x3 kernel) the gradient of one first-layer channel of one
    /// sample, building the conv-output gradient `k * dy + c + s * (z - mean)` a row
    /// at a time in `row` (`coef = [k, c, s, mean]`).
    fn first_layer_kernel_grad(
        pad: &[f32],
        z: &[f32],
        dout: &[f32],
        out: &[f32],
        winner: &[u8],
        size: (usize, usize),
        coef: [f32; 4],
        row: &mut [f32],
        dw: &mut [f32],
    ) {
        let (h, w) = size;
        let (ho, wo, pw) = (h / 2, w / 2, w + 2);
        // Per tap, sixteen lanes: f32 products of one row folded into f64 once per row
        // (precise, and no horizontal sums in the loop).
        let mut acc = [[0f64; 16]; 9];
        let full = w / 16 * 16;
        for y in 0..h {
            let row = &mut row[..w];
            pooled_dz_row(
                &z[y * w..(y + 1) * w],
                y,
                (dout, out, winner),
                wo,
                ho,
                coef,
                row,
            );
            for ky in 0..3 {
                let src = &pad[(y + ky) * pw..(y + ky + 1) * pw];
                for kx in 0..3 {
                    let src = &src[kx..kx + w];
                    let mut lanes = [0f32; 16];
                    for (a, b) in row[..full].chunks_exact(16).zip(src[..full].chunks_exact(16)) {
                        for j in 0..16 {
                            lanes[j] += a[j] * b[j];
                        }
                    }
                    for (x, l) in row[full..].iter().zip(&src[full..]).zip(lanes.iter_mut()) {
                        *l += x.0 * x.1;
                    }
                    for (t, l) in acc[ky * 3 + kx].iter_mut().zip(lanes) {
                        *t += l as f64;
                    }
                }
            }
        }
        let acc = acc.map(|lanes| lanes.iter().sum::<f64>());
        for (d, a) in dw.iter_mut().zip(acc) {
            *d += a as f32;
        }
    }
}

/// Channel `c`'s two per-sample partial sums (`partial`: per sample, per channel, two
/// values) added over the samples of one group.
fn group_sums(partial: &[f64], group: Range<usize>, cout: usize, c: usize) -> (f64, f64) {
    group.fold((0.0, 0.0), |(a, b), s| {
        let i = (s * cout + c) * 2;
        (a + partial[i], b + partial[i + 1])
    })
}

/// The conv-output pixel (row-major, width `w`) that won pool window (`y`, `x`):
/// `winner` is its place in the window, row-major 0..4.
#[inline(always)]
fn winner_pixel(y: usize, x: usize, winner: u8, w: usize) -> usize {
    let a = winner as usize;
    (2 * y + (a >> 1)) * w + 2 * x + (a & 1)
}

/// A block's output plane and where each output came from in the conv output.
#[derive(Clone, Copy)]
struct Plane {
    pool: bool,
    w: usize,
    ho: usize,
    wo: usize,
}

impl Plane {
    /// Calls `f(i, g)` for every output of a channel plane, `g` its gradient where it
    /// passed its ReLU and 0 elsewhere, `i` the conv-output pixel it came from.
    /// Branch-free: half the units are off, at random.
    #[inline(always)]
    fn each(&self, dout: &[f32], out: &[f32], winner: &[u8], mut f: impl FnMut(usize, f32)) {
        let Plane { pool, w, ho, wo } = *self;
        for y in 0..ho {
            let r = y * wo..(y + 1) * wo;
            let (d, o, m) = (&dout[r.clone()], &out[r.clone()], &winner[r]);
            for x in 0..wo {
                let g = if o[x] > 0.0 { d[x] } else { 0.0 };
                let i = if pool {
                    winner_pixel(y, x, m[x], w)
                } else {
                    y * wo + x
                };
                f(i, g);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::ReferenceNet;
    use crate::weights::{named_tensors, trained_like};
    use candle_core::{DType, Var};
    use candle_nn::{VarBuilder, VarMap};
    use gatelight_vision::grid::GridSpec;
    use rand::{Rng, SeedableRng};

    /// The smallest gap between the winner and the runner-up of any pool window that
    /// passed a gradient (winner above zero) in the last forward pass.
    fn min_pool_margin(net: &TrainingNet) -> f32 {
        let mut margin = f32::INFINITY;
        for (l, b) in net.blocks.iter().enumerate().filter(|(_, b)| b.pool) {
            let (hw, (ho, wo)) = (b.h * b.w, b.out_size());
            for s in 0..net.batch {
                for c in 0..b.cout {
                    let nm = net.norms[l][net.group_of[s] * b.cout + c];
                    let a = net.params[b.gamma.start + c] * nm.inv_std;
                    let off = net.params[b.beta.start + c] - nm.mean * a;
                    let mut recomputed = vec![0f32; hw];
                    let z = if net.zs[l].is_empty() {
                        // The direct first layer keeps no conv output: recompute it.
                        let mut pad = vec![0f32; (b.h + 2) * (b.w + 2)];
                        pad_plane(&net.acts[0][s * hw..(s + 1) * hw], b.h, b.w, &mut pad);
                        let k = &net.first_kernel[c * 9..(c + 1) * 9];
                        conv3x3_plane(&pad, b.h, b.w, k, &mut recomputed);
                        &recomputed[..]
                    } else {
                        &net.zs[l][(s * b.cout + c) * hw..(s * b.cout + c + 1) * hw]
                    };
                    for y in 0..ho {
                        for x in 0..wo {
                            let mut v =
                                [0, 1, b.w, b.w + 1].map(|d| a * z[2 * y * b.w + 2 * x + d] + off);
                            v.sort_by(|p, q| q.total_cmp(p));
                            if v[0] > 0.0 {
                                margin = margin.min(v[0] - v[1]);
                            }
                        }
                    }
                }
            }
        }
        margin
    }

    fn to_f32(t: &Tensor) -> Vec<f32> {
        t.flatten_all()
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    }

    fn close(name: &str, got: &[f32], want: &[f32]) {
        assert_eq!(got.len(), want.len(), "{name}");
        let scale = want.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-2);
        for (i, (a, b)) in got.iter().zip(want).enumerate() {
            assert!(
                (a - b).abs() <= 1e-4 * scale,
                "{name}[{i}]: {a} vs {b} (scale {scale})"
            );
        }
    }

    /// Runs both implementations on the same weights and batch, with the loss
    /// `sum(out * r)` so that the output gradient is `r`, and compares outputs, every
    /// gradient and the updated running statistics.
    fn compare(config: PencilNetConfig, groups: &[usize], seed: u64) -> bool {
        compare_in(config, groups, seed, false, false)
    }

    /// [`compare`], with batch norm in train mode or frozen (candle's eval mode), the
    /// groups in one pass or (`apart`) one pass each, the later ones adding their
    /// gradients to the first's.
    fn compare_in(
        config: PencilNetConfig,
        groups: &[usize],
        seed: u64,
        frozen: bool,
        apart: bool,
    ) -> bool {
        let dev = Device::Cpu;
        let vm = trained_like(&config, seed);
        let tensors = named_tensors(&vm, &config).unwrap();
        let mut fast = TrainingNet::from_tensors(&tensors, &config).unwrap();
        fast.set_frozen_norms(frozen);
        // The reference runs in f64, so that the comparison measures our error alone.
        let vm64 = VarMap::new();
        {
            let mut d64 = vm64.data().lock().unwrap();
            for (name, t) in &tensors {
                d64.insert(
                    name.clone(),
                    Var::from_tensor(&t.to_dtype(DType::F64).unwrap()).unwrap(),
                );
            }
        }
        let vm = vm64;
        let net =
            ReferenceNet::new(VarBuilder::from_varmap(&vm, DType::F64, &dev), config).unwrap();
        let (h, w) = (config.grid.height, config.grid.width);
        let n: usize = groups.iter().sum();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let x: Vec<f32> = (0..n * h * w).map(|_| rng.random::<f32>()).collect();
        let r: Vec<f32> = (0..n * config.grid.len())
            .map(|_| rng.random::<f32>() - 0.5)
            .collect();

        let mut outs = Vec::new();
        let mut loss = Tensor::zeros((), DType::F64, &dev).unwrap();
        let mut start = 0;
        for &g in groups {
            let xt = Tensor::from_slice(&x[start * h * w..(start + g) * h * w], (g, 1, h, w), &dev)
                .unwrap()
                .to_dtype(DType::F64)
                .unwrap();
            let out = net.forward_t(&xt, !frozen).unwrap().flatten_all().unwrap();
            let rt = Tensor::from_slice(
                &r[start * config.grid.len()..(start + g) * config.grid.len()],
                g * config.grid.len(),
                &dev,
            )
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap();
            loss = (loss + (&out * rt).unwrap().sum_all().unwrap()).unwrap();
            outs.extend(out.to_dtype(DType::F32).unwrap().to_vec1::<f32>().unwrap());
            start += g;
        }
        let grads = loss.backward().unwrap();
        let mut parts = Vec::new();
        let mut at = 0;
        for &g in groups {
            parts.push(&x[at * h * w..(at + g) * h * w]);
            at += g;
        }
        // A pool window whose two best values lie closer than f32 can resolve may pick
        // another winner than the f64 reference: the gradient jumps there (checked by
        // finite differences), so data with such a window proves nothing either way.
        if apart {
            let mut got = Vec::new();
            let mut at = 0;
            for (i, part) in parts.iter().enumerate() {
                got.extend_from_slice(fast.forward_train(&[part]).unwrap());
                if min_pool_margin(&fast) < 3e-6 {
                    return false;
                }
                let cells = fast.outputs().len();
                fast.backward_with_features(&r[at..at + cells], &[], i > 0)
                    .unwrap();
                at += cells;
            }
            close("output", &got, &outs);
        } else {
            let got = fast.forward_train(&parts).unwrap().to_vec();
            if min_pool_margin(&fast) < 3e-6 {
                return false;
            }
            close("output", &got, &outs);
            fast.backward(&r).unwrap();
        }
        let data = vm.data().lock().unwrap();
        for slot in fast.slots().to_vec() {
            let var = data.get(&slot.name).unwrap();
            let mine = &fast.grads()[slot.range.clone()];
            if slot.name.contains("running_") {
                let after = to_f32(var.as_tensor());
                close(&slot.name, &fast.params()[slot.range.clone()], &after);
                continue;
            }
            let want = match grads.get(var.as_tensor()) {
                Some(g) => to_f32(g),
                // The detached conv bias: no gradient in train mode.
                None if !frozen => vec![0.0; slot.range.len()],
                None => panic!("no reference gradient of {}", slot.name),
            };
            close(&format!("d {}", slot.name), mine, &want);
        }
        true
    }

    /// [`compare`] on the first of a few seeds whose data has no near tie.
    fn compare_on_some_seed(config: PencilNetConfig, groups: &[usize], seed: u64) {
        let checked = (0..8).any(|i| compare(config, groups, seed + 1000 * i));
        assert!(checked, "every seed gave a near tie in a pool");
    }

    /// 94x70 pools to 47x35, 23x17, 11x8, 5x4, 2x2: odd sizes in both directions.
    fn odd() -> PencilNetConfig {
        PencilNetConfig {
            grid: GridSpec {
                rows: 2,
                cols: 2,
                width: 94,
                height: 70,
            },
            ..PencilNetConfig::default()
        }
    }

    #[test]
    fn equals_candle_autograd_at_batch_3() {
        compare_on_some_seed(PencilNetConfig::default(), &[3], 11);
    }

    #[test]
    fn with_frozen_norms_equals_candle_autograd_in_eval_mode() {
        let checked = (0..8).any(|i| {
            compare_in(
                PencilNetConfig::default(),
                &[3, 2],
                91 + 1000 * i,
                true,
                false,
            )
        });
        assert!(checked, "every seed gave a near tie in a pool");
        let checked = (0..8).any(|i| compare_in(odd(), &[1], 92 + 1000 * i, true, false));
        assert!(checked, "every seed gave a near tie in a pool");
    }

    #[test]
    fn equals_candle_autograd_at_batch_1() {
        compare_on_some_seed(PencilNetConfig::default(), &[1], 2);
    }

    #[test]
    fn groups_equal_separate_forward_passes() {
        compare_on_some_seed(odd(), &[1, 2, 1], 3);
        compare_on_some_seed(PencilNetConfig::default(), &[1, 2], 12);
    }

    #[test]
    fn groups_one_pass_each_add_up_to_the_gradients_of_one_pass() {
        for (config, groups, seed) in [
            (odd(), &[2, 1, 3][..], 13),
            (PencilNetConfig::default(), &[2, 2][..], 14),
        ] {
            let checked = (0..8).any(|i| compare_in(config, groups, seed + 1000 * i, false, true));
            assert!(checked, "every seed gave a near tie in a pool");
        }
        let checked = (0..8).any(|i| {
            compare_in(
                PencilNetConfig::default(),
                &[3, 2],
                91 + 1000 * i,
                true,
                true,
            )
        });
        assert!(checked, "every seed gave a near tie in a pool");
    }

    #[test]
    fn equals_candle_autograd_at_odd_sizes() {
        compare_on_some_seed(odd(), &[5], 4);
        compare_on_some_seed(odd(), &[2, 3], 5);
    }

    #[test]
    fn the_same_batch_gives_the_same_gradients_on_any_thread_count() {
        let config = PencilNetConfig::default();
        let tensors = named_tensors(&trained_like(&config, 6), &config).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
        let x: Vec<f32> = (0..3 * 120 * 160).map(|_| rng.random::<f32>()).collect();
        let r: Vec<f32> = (0..3 * 60).map(|_| rng.random::<f32>() - 0.5).collect();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut fast = TrainingNet::from_tensors(&tensors, &config).unwrap();
                fast.forward_train(&[&x]).unwrap();
                fast.backward(&r).unwrap();
                fast.grads().to_vec()
            })
        };
        let (one, three) = (run(1), run(2));
        close("grads, 1 vs 3 threads", &three, &one);
    }

    #[test]
    fn bad_calls_are_refused() {
        let config = PencilNetConfig::default();
        let tensors = named_tensors(&trained_like(&config, 7), &config).unwrap();
        let mut fast = TrainingNet::from_tensors(&tensors, &config).unwrap();
        assert!(matches!(
            fast.backward(&[0.0; 60]),
            Err(PassError::NoForward)
        ));
        let x = vec![0.5f32; 2 * 120 * 160];
        assert!(matches!(
            fast.forward_train(&[&x, &x[..100]]),
            Err(PassError::Input { group: 1, .. })
        ));
        assert!(matches!(
            fast.forward_train(&[&x, &[]]),
            Err(PassError::Groups { .. })
        ));
        assert!(matches!(
            fast.forward_train(&[]),
            Err(PassError::Groups { .. })
        ));
        fast.forward_train(&[&x]).unwrap();
        assert!(matches!(
            fast.backward(&[0.0; 60]),
            Err(PassError::OutputGradient { .. })
        ));
    }
}

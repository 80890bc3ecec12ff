//! The direct 3x3 convolution of the inference fast path, on a channels-last layout.
//!
//! Activations are `[h + 2, w + 2, c]`: each pixel's channels side by side, with a zero
//! border one pixel wide (the 'same' padding), so that the kernel has no edge cases. The
//! kernel keeps a few output pixels' worth of every output channel in registers and, for
//! each of the nine taps and each input channel, broadcasts one input value and adds it
//! times a vector of the output channels' weights (the register-blocked direct
//! convolution of ONNX Runtime's MLAS on its channel-blocked layout, here with all the
//! output channels in one block). Nothing is written out but the finished pixels: no
//! im2col matrix, and bias, ReLU and the 2x2 pool are applied to two rows at a time.
//! Input and output channel counts are constants, so the compiler unrolls and vectorises
//! the loops for each layer's shape; there is no intrinsic and no `unsafe` in the loops.
//! The vectors are [`crate::vectors`]': 8 output channels a vector with AVX2 (16
//! registers) and NEON, 16 with AVX-512 (32 registers, so more pixels a block); each
//! output channel is summed in the same order at any width, so they agree bit for bit.
//!
//! Written here because no maintained crate offers a small-channel direct convolution
//! for f32 on the CPU (candle and the `gemm` crate go through im2col and a GEMM).

use crate::kernels::max2;
#[cfg(target_arch = "x86_64")]
use crate::vectors::Kernels;
#[cfg(not(target_arch = "aarch64"))]
use crate::vectors::Separate;
use crate::vectors::{Arrays, Fused, Vectors};

/// The shapes the network has, as the kernels are compiled for them: input channels,
/// output channels (a multiple of 16, the widest vector).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    C1To16,
    C16To32,
    C32To16,
    C16To16,
}

impl Shape {
    pub fn of(cin: usize, cout: usize) -> Option<Self> {
        match (cin, cout) {
            (1, 16) => Some(Self::C1To16),
            (16, 32) => Some(Self::C16To32),
            (32, 16) => Some(Self::C32To16),
            (16, 16) => Some(Self::C16To16),
            _ => None,
        }
    }
}

/// Folded `[cout, cin, 3, 3]` weights (row-major, as the layers keep them) reordered to
/// the kernel's `[3, 3, cin, cout]`.
pub fn channels_last_weights(weight: &[f32], cin: usize, cout: usize) -> Vec<f32> {
    let mut out = vec![0f32; weight.len()];
    for o in 0..cout {
        for c in 0..cin {
            for k in 0..9 {
                out[(k * cin + c) * cout + o] = weight[(o * cin + c) * 9 + k];
            }
        }
    }
    out
}

/// The length of a padded channels-last `[h + 2, w + 2, c]` buffer.
pub fn padded_len(h: usize, w: usize, c: usize) -> usize {
    (h + 2) * (w + 2) * c
}

/// One layer's work: input `[h + 2, w + 2, cin]`, output rows `rows` (after the pool, if
/// any) written into `out`, the rows `rows` of the padded output `[ho + 2, wo + 2, cout]`
/// (`out` starts at the first interior row of `rows.start`, its border columns left as
/// they are). `scratch` holds two conv rows (`2 * w * cout`).
#[allow(clippy::too_many_arguments)]
pub fn conv3x3_relu_pool_rows(
    shape: Shape,
    input: &[f32],
    h: usize,
    w: usize,
    weights: &[f32],
    bias: &[f32],
    pool: bool,
    rows: std::ops::Range<usize>,
    scratch: &mut [f32],
    out: &mut [f32],
) {
    debug_assert!(rows.end <= if pool { h / 2 } else { h });
    let layer = Layer {
        input,
        w,
        weights,
        bias,
        pool,
    };
    // Vectors and pixels a register block holds: with 8 lanes, then with 16.
    match shape {
        Shape::C1To16 => dispatch::<1, 2, 4, 1, 8>(&layer, rows, scratch, out),
        Shape::C16To32 => dispatch::<16, 4, 2, 2, 6>(&layer, rows, scratch, out),
        Shape::C32To16 => dispatch::<32, 2, 4, 1, 8>(&layer, rows, scratch, out),
        Shape::C16To16 => dispatch::<16, 2, 4, 1, 8>(&layer, rows, scratch, out),
    }
}

struct Layer<'a> {
    input: &'a [f32],
    w: usize,
    weights: &'a [f32],
    bias: &'a [f32],
    pool: bool,
}

fn dispatch<
    const CIN: usize,
    const NB: usize,
    const P: usize,
    const WIDE_NB: usize,
    const WIDE_P: usize,
>(
    layer: &Layer<'_>,
    rows: std::ops::Range<usize>,
    scratch: &mut [f32],
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx512bw,avx512cd,avx512dq,avx512vl,avx2,fma")]
        fn widest<const CIN: usize, const NB: usize, const P: usize>(
            simd: pulp::x86::V4,
            layer: &Layer<'_>,
            rows: std::ops::Range<usize>,
            scratch: &mut [f32],
            out: &mut [f32],
        ) {
            layer_rows::<_, CIN, NB, P>(simd, layer, rows, scratch, out)
        }
        #[target_feature(enable = "avx2,fma")]
        fn wide<const CIN: usize, const NB: usize, const P: usize>(
            layer: &Layer<'_>,
            rows: std::ops::Range<usize>,
            scratch: &mut [f32],
            out: &mut [f32],
        ) {
            layer_rows::<_, CIN, NB, P>(Arrays::<Fused>::new(), layer, rows, scratch, out)
        }
        match Kernels::get() {
            // SAFETY: `simd` proves the CPU has every feature `widest` is compiled for.
            Kernels::Avx512(simd) => unsafe {
                widest::<CIN, WIDE_NB, WIDE_P>(simd, layer, rows, scratch, out)
            },
            // SAFETY: `Avx2` is chosen only where the CPU has AVX2 and FMA.
            Kernels::Avx2 => unsafe { wide::<CIN, NB, P>(layer, rows, scratch, out) },
            Kernels::Scalar => {
                layer_rows::<_, CIN, NB, P>(Arrays::<Separate>::new(), layer, rows, scratch, out)
            }
        }
    }
    #[cfg(target_arch = "aarch64")]
    layer_rows::<_, CIN, NB, P>(Arrays::<Fused>::new(), layer, rows, scratch, out);
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    layer_rows::<_, CIN, NB, P>(Arrays::<Separate>::new(), layer, rows, scratch, out);
}

#[inline(always)]
fn layer_rows<S: Vectors, const CIN: usize, const NB: usize, const P: usize>(
    simd: S,
    layer: &Layer<'_>,
    rows: std::ops::Range<usize>,
    scratch: &mut [f32],
    out: &mut [f32],
) {
    let cout = NB * S::N;
    let w = layer.w;
    let (wo, factor) = if layer.pool { (w / 2, 2) } else { (w, 1) };
    let out_row = (wo + 2) * cout;
    let (r0, r1) = scratch[..2 * w * cout].split_at_mut(w * cout);
    for (i, y) in rows.enumerate() {
        let dst = &mut out[i * out_row + cout..i * out_row + (wo + 1) * cout];
        conv_row::<S, CIN, NB, P>(simd, layer, factor * y, r0);
        if layer.pool {
            conv_row::<S, CIN, NB, P>(simd, layer, 2 * y + 1, r1);
            let pairs = r0.chunks_exact(2 * cout).zip(r1.chunks_exact(2 * cout));
            for (o, (a, b)) in dst.chunks_exact_mut(cout).zip(pairs) {
                let (a0, a1) = a.split_at(cout);
                let (b0, b1) = b.split_at(cout);
                let ins = a0.iter().zip(a1).zip(b0.iter().zip(b1));
                for ((o, ((a0, a1), (b0, b1))), bias) in o.iter_mut().zip(ins).zip(layer.bias) {
                    let m = max2(max2(*a0, *a1), max2(*b0, *b1));
                    // max then ReLU equals ReLU then max (both monotone); the bias is shared.
                    *o = max2(m + bias, 0.0);
                }
            }
        } else {
            for (o, v) in dst.chunks_exact_mut(cout).zip(r0.chunks_exact(cout)) {
                for ((o, v), b) in o.iter_mut().zip(v).zip(layer.bias) {
                    *o = max2(v + b, 0.0);
                }
            }
        }
    }
}

/// Conv row `y` (no bias) into `row` (`[w, cout]`): `P` pixels at a time, one at a time
/// for the rest.
#[inline(always)]
fn conv_row<S: Vectors, const CIN: usize, const NB: usize, const P: usize>(
    simd: S,
    layer: &Layer<'_>,
    y: usize,
    row: &mut [f32],
) {
    let w = layer.w;
    let full = w / P * P;
    for x0 in (0..full).step_by(P) {
        pixels::<S, CIN, NB, P>(simd, layer, y, x0, row);
    }
    for x0 in full..w {
        pixels::<S, CIN, NB, 1>(simd, layer, y, x0, row);
    }
}

/// `P` output pixels of row `y` from `x0`, every output channel, summed in registers.
#[inline(always)]
fn pixels<S: Vectors, const CIN: usize, const NB: usize, const P: usize>(
    simd: S,
    layer: &Layer<'_>,
    y: usize,
    x0: usize,
    row: &mut [f32],
) {
    let cout = NB * S::N;
    let stride = (layer.w + 2) * CIN;
    let mut acc = [[simd.zero(); NB]; P];
    for ky in 0..3 {
        // The input pixels x0 .. x0 + P + 2 of padded row y + ky.
        let start = (y + ky) * stride + x0 * CIN;
        let src = &layer.input[start..start + (P + 2) * CIN];
        for kx in 0..3 {
            let tap = (ky * 3 + kx) * CIN * cout;
            let taps = &layer.weights[tap..tap + CIN * cout];
            for ci in 0..CIN {
                let wv: &[f32] = &taps[ci * cout..(ci + 1) * cout];
                let wv: [S::V; NB] = std::array::from_fn(|nb| simd.load(&wv[nb * S::N..]));
                for (p, acc) in acc.iter_mut().enumerate() {
                    let a = src[(p + kx) * CIN + ci];
                    for (acc, wv) in acc.iter_mut().zip(wv) {
                        *acc = simd.mul_add(*acc, a, wv);
                    }
                }
            }
        }
    }
    for (p, acc) in acc.iter().enumerate() {
        let dst = &mut row[(x0 + p) * cout..(x0 + p + 1) * cout];
        for (nb, v) in acc.iter().enumerate() {
            simd.store(*v, &mut dst[nb * S::N..]);
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A padded channels-last input with random values in [-0.5, 1.5) inside its border.
    pub(crate) fn random_padded_input(
        rng: &mut impl Rng,
        h: usize,
        w: usize,
        cin: usize,
    ) -> Vec<f32> {
        let mut input = vec![0f32; padded_len(h, w, cin)];
        for y in 1..=h {
            for x in 1..=w {
                for c in 0..cin {
                    input[(y * (w + 2) + x) * cin + c] = rng.random::<f32>() * 2.0 - 0.5;
                }
            }
        }
        input
    }

    /// `got` and `want` hold the same bits, and more than a quarter of the `interior`
    /// outputs passed the ReLU (not a comparison of zeros).
    pub(crate) fn assert_same_bits(got: &[f32], want: &[f32], interior: usize, what: &str) {
        let differ = got
            .iter()
            .zip(want)
            .filter(|(g, w)| g.to_bits() != w.to_bits())
            .count();
        assert_eq!(differ, 0, "{what}: {differ} of {} values differ", got.len());
        assert!(want.iter().filter(|v| **v > 0.0).count() > interior / 4);
    }

    /// The convolution by its definition, `[cin, h, w]` in, `[cout, ho, wo]` out.
    fn by_definition(
        x: &[f32],
        cin: usize,
        h: usize,
        w: usize,
        weight: &[f32],
        bias: &[f32],
        pool: bool,
    ) -> Vec<f32> {
        let cout = bias.len();
        let at = |c: usize, y: isize, xx: isize| {
            if y < 0 || xx < 0 || y >= h as isize || xx >= w as isize {
                0.0
            } else {
                x[c * h * w + y as usize * w + xx as usize] as f64
            }
        };
        let conv = |o: usize, y: usize, xx: usize| {
            let mut s = bias[o] as f64;
            for c in 0..cin {
                for ky in 0..3 {
                    for kx in 0..3 {
                        s += weight[(o * cin + c) * 9 + ky * 3 + kx] as f64
                            * at(
                                c,
                                y as isize + ky as isize - 1,
                                xx as isize + kx as isize - 1,
                            );
                    }
                }
            }
            s.max(0.0)
        };
        let (ho, wo) = if pool { (h / 2, w / 2) } else { (h, w) };
        let mut out = vec![0f32; cout * ho * wo];
        for o in 0..cout {
            for y in 0..ho {
                for xx in 0..wo {
                    out[(o * ho + y) * wo + xx] = if pool {
                        conv(o, 2 * y, 2 * xx)
                            .max(conv(o, 2 * y, 2 * xx + 1))
                            .max(conv(o, 2 * y + 1, 2 * xx))
                            .max(conv(o, 2 * y + 1, 2 * xx + 1))
                    } else {
                        conv(o, y, xx)
                    } as f32;
                }
            }
        }
        out
    }

    #[test]
    fn every_shape_equals_the_definition_in_any_split_of_rows() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // Odd sizes leave a remainder of pixels and a floored pool row.
        for (cin, cout, h, w, pool) in [
            (1, 16, 12, 18, true),
            (16, 32, 9, 11, true),
            (32, 16, 7, 10, true),
            (16, 16, 5, 7, true),
            (16, 16, 3, 5, false),
        ] {
            let shape = Shape::of(cin, cout).unwrap();
            let x: Vec<f32> = (0..cin * h * w).map(|_| rng.random::<f32>()).collect();
            let weight: Vec<f32> = (0..cout * cin * 9)
                .map(|_| rng.random::<f32>() - 0.5)
                .collect();
            let bias: Vec<f32> = (0..cout).map(|_| rng.random::<f32>() - 0.5).collect();
            let mut input = vec![0f32; padded_len(h, w, cin)];
            for c in 0..cin {
                for y in 0..h {
                    for xx in 0..w {
                        input[((y + 1) * (w + 2) + xx + 1) * cin + c] = x[(c * h + y) * w + xx];
                    }
                }
            }
            let kernel = channels_last_weights(&weight, cin, cout);
            let (ho, wo) = if pool { (h / 2, w / 2) } else { (h, w) };
            let expected = by_definition(&x, cin, h, w, &weight, &bias, pool);
            let row = (wo + 2) * cout;
            for split in [1, 2, ho] {
                let mut out = vec![f32::NAN; padded_len(ho, wo, cout)];
                let mut scratch = vec![0f32; 2 * w * cout];
                let mut y = 0;
                while y < ho {
                    let end = (y + split).min(ho);
                    conv3x3_relu_pool_rows(
                        shape,
                        &input,
                        h,
                        w,
                        &kernel,
                        &bias,
                        pool,
                        y..end,
                        &mut scratch,
                        &mut out[(y + 1) * row..(end + 1) * row],
                    );
                    y = end;
                }
                for o in 0..cout {
                    for yy in 0..ho {
                        for xx in 0..wo {
                            let got = out[((yy + 1) * (wo + 2) + xx + 1) * cout + o];
                            let want = expected[(o * ho + yy) * wo + xx];
                            assert!(
                                (got - want).abs() <= 1e-4 * want.abs().max(1.0),
                                "{cin}->{cout} {h}x{w} split {split}: channel {o} ({yy}, {xx}): {got} vs {want}"
                            );
                        }
                    }
                }
                // The border columns are the caller's: left untouched.
                assert!(out[row..row + cout].iter().all(|v| v.is_nan()));
            }
        }
    }

    /// The kernel this CPU runs (16 lanes with AVX-512) against 8-lane arrays with fused
    /// multiply-adds: the same sums in the same order, so the same bits.
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    #[test]
    fn the_dispatched_kernel_equals_the_8_lane_one_bit_for_bit() {
        #[cfg(target_arch = "x86_64")]
        if !std::arch::is_x86_feature_detected!("fma") {
            return;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for (cin, cout, h, w, pool) in [
            (1, 16, 12, 38, true),
            (16, 32, 9, 21, true),
            (32, 16, 7, 19, true),
            (16, 16, 6, 17, true),
            (16, 16, 3, 13, false),
        ] {
            let shape = Shape::of(cin, cout).unwrap();
            let input = random_padded_input(&mut rng, h, w, cin);
            let weights: Vec<f32> = (0..9 * cin * cout)
                .map(|_| rng.random::<f32>() - 0.5)
                .collect();
            let bias: Vec<f32> = (0..cout).map(|_| rng.random::<f32>() - 0.5).collect();
            let ho = if pool { h / 2 } else { h };
            let wo = if pool { w / 2 } else { w };
            let row = (wo + 2) * cout;
            let mut scratch = vec![0f32; 2 * w * cout];
            let mut got = vec![0f32; padded_len(ho, wo, cout)];
            conv3x3_relu_pool_rows(
                shape,
                &input,
                h,
                w,
                &weights,
                &bias,
                pool,
                0..ho,
                &mut scratch,
                &mut got[row..(ho + 1) * row],
            );
            let layer = Layer {
                input: &input,
                w,
                weights: &weights,
                bias: &bias,
                pool,
            };
            let mut want = vec![0f32; padded_len(ho, wo, cout)];
            let out = &mut want[row..(ho + 1) * row];
            let plain = Arrays::<Fused>::new();
            match shape {
                Shape::C1To16 => layer_rows::<_, 1, 2, 4>(plain, &layer, 0..ho, &mut scratch, out),
                Shape::C16To32 => {
                    layer_rows::<_, 16, 4, 2>(plain, &layer, 0..ho, &mut scratch, out)
                }
                Shape::C32To16 => {
                    layer_rows::<_, 32, 2, 4>(plain, &layer, 0..ho, &mut scratch, out)
                }
                Shape::C16To16 => {
                    layer_rows::<_, 16, 2, 4>(plain, &layer, 0..ho, &mut scratch, out)
                }
            }
            assert_same_bits(
                &got,
                &want,
                ho * wo * cout,
                &format!("{cin}->{cout} {h}x{w}"),
            );
        }
    }

    #[test]
    fn shapes_outside_the_network_have_no_kernel() {
        assert_eq!(Shape::of(3, 16), None);
        assert_eq!(Shape::of(16, 12), None);
    }
}

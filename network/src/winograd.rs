//! Winograd's F(2x2, 3x3) convolution with the 2x2 pool fused, on the channels-last
//! layout of [`crate::direct`].
//!
//! A 3x3 'same' convolution's 2x2 block of outputs is `Y = Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A`
//! for the 4x4 block of input `d` around it (Lavin and Gray, "Fast Algorithms for
//! Convolutional Neural Networks", CVPR 2016): 16 multiplications per input and output
//! channel instead of 36. The pool after the convolution takes exactly such a block, so
//! each block becomes one pooled pixel without its four outputs ever being stored. The
//! kernel transform `G g Gᵀ` is made once, when the weights are loaded; the sum over
//! input channels runs like the direct kernel's (a few pooled pixels' output channels in
//! registers, one input value broadcast at a time), with the 16 positions of a block in
//! place of the nine taps.
//!
//! Written here for the reason [`crate::direct`] is: no maintained crate has it for
//! small-channel f32 convolutions.

use crate::direct;
#[cfg(target_arch = "x86_64")]
use crate::vectors::Kernels;
#[cfg(not(target_arch = "aarch64"))]
use crate::vectors::Separate;
use crate::vectors::{Arrays, Fused, Vectors};

/// Positions in a transformed 4x4 block.
const POSITIONS: usize = 16;

/// Folded `[cout, cin, 3, 3]` weights as the kernel reads them: `G g Gᵀ` for each input
/// and output channel, `[16, cin, cout]`.
pub fn transformed_weights(weight: &[f32], cin: usize, cout: usize) -> Vec<f32> {
    const G: [[f64; 3]; 4] = [
        [1.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.5, -0.5, 0.5],
        [0.0, 0.0, 1.0],
    ];
    let mut out = vec![0f32; POSITIONS * cin * cout];
    for o in 0..cout {
        for c in 0..cin {
            let g = &weight[(o * cin + c) * 9..(o * cin + c + 1) * 9];
            for i in 0..4 {
                for j in 0..4 {
                    let mut u = 0f64;
                    for a in 0..3 {
                        for b in 0..3 {
                            u += G[i][a] * g[a * 3 + b] as f64 * G[j][b];
                        }
                    }
                    out[((i * 4 + j) * cin + c) * cout + o] = u as f32;
                }
            }
        }
    }
    out
}

/// The layers computed here: the shapes with enough channels for the transforms to pay.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    C16To32,
    C32To16,
}

impl Shape {
    /// The Winograd form of a layer of `shape`, if it has one and a pool follows it.
    pub fn of(shape: direct::Shape, pool: bool) -> Option<Self> {
        match (shape, pool) {
            (direct::Shape::C16To32, true) => Some(Self::C16To32),
            (direct::Shape::C32To16, true) => Some(Self::C32To16),
            _ => None,
        }
    }
}

/// Pooled output rows `rows` of a `conv 3x3 -> bias -> ReLU -> 2x2 pool` layer, as
/// [`crate::direct::conv3x3_relu_pool_rows`] writes them; `weights` from
/// [`transformed_weights`].
#[allow(clippy::too_many_arguments)]
pub fn conv3x3_relu_pool_rows(
    shape: Shape,
    input: &[f32],
    h: usize,
    w: usize,
    weights: &[f32],
    bias: &[f32],
    rows: std::ops::Range<usize>,
    out: &mut [f32],
) {
    let layer = Layer {
        input,
        w,
        weights,
        bias,
    };
    debug_assert!(rows.end <= h / 2);
    // Vectors and pooled pixels a register block holds: with 8 lanes, then with 16.
    match shape {
        Shape::C16To32 => dispatch::<16, 4, 2, 2, 8>(&layer, rows, out),
        Shape::C32To16 => dispatch::<32, 2, 4, 1, 8>(&layer, rows, out),
    }
}

struct Layer<'a> {
    input: &'a [f32],
    w: usize,
    weights: &'a [f32],
    bias: &'a [f32],
}

fn dispatch<
    const CIN: usize,
    const NB: usize,
    const T: usize,
    const WIDE_NB: usize,
    const WIDE_T: usize,
>(
    layer: &Layer<'_>,
    rows: std::ops::Range<usize>,
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx512bw,avx512cd,avx512dq,avx512vl,avx2,fma")]
        fn widest<const CIN: usize, const NB: usize, const T: usize>(
            simd: pulp::x86::V4,
            layer: &Layer<'_>,
            rows: std::ops::Range<usize>,
            out: &mut [f32],
        ) {
            layer_rows::<_, CIN, NB, T>(simd, layer, rows, out)
        }
        #[target_feature(enable = "avx2,fma")]
        fn wide<const CIN: usize, const NB: usize, const T: usize>(
            layer: &Layer<'_>,
            rows: std::ops::Range<usize>,
            out: &mut [f32],
        ) {
            layer_rows::<_, CIN, NB, T>(Arrays::<Fused>::new(), layer, rows, out)
        }
        match Kernels::get() {
            // SAFETY: `simd` proves the CPU has every feature `widest` is compiled for.
            Kernels::Avx512(simd) => unsafe {
                widest::<CIN, WIDE_NB, WIDE_T>(simd, layer, rows, out)
            },
            // SAFETY: `Avx2` is chosen only where the CPU has AVX2 and FMA.
            Kernels::Avx2 => unsafe { wide::<CIN, NB, T>(layer, rows, out) },
            Kernels::Scalar => {
                layer_rows::<_, CIN, NB, T>(Arrays::<Separate>::new(), layer, rows, out)
            }
        }
    }
    #[cfg(target_arch = "aarch64")]
    layer_rows::<_, CIN, NB, T>(Arrays::<Fused>::new(), layer, rows, out);
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    layer_rows::<_, CIN, NB, T>(Arrays::<Separate>::new(), layer, rows, out);
}

#[inline(always)]
fn layer_rows<S: Vectors, const CIN: usize, const NB: usize, const T: usize>(
    simd: S,
    layer: &Layer<'_>,
    rows: std::ops::Range<usize>,
    out: &mut [f32],
) {
    let cout = NB * S::N;
    let wo = layer.w / 2;
    let out_row = (wo + 2) * cout;
    for (i, y) in rows.enumerate() {
        let dst = &mut out[i * out_row + cout..i * out_row + (wo + 1) * cout];
        let full = wo / T * T;
        for x0 in (0..full).step_by(T) {
            blocks::<S, CIN, NB, T>(simd, layer, y, x0, dst);
        }
        for x0 in full..wo {
            blocks::<S, CIN, NB, 1>(simd, layer, y, x0, dst);
        }
    }
}

/// `T` pooled pixels of pooled row `y` from `x0`: their input blocks transformed, the
/// products summed over input channels in registers, transformed back, pooled.
#[inline(always)]
fn blocks<S: Vectors, const CIN: usize, const NB: usize, const T: usize>(
    simd: S,
    layer: &Layer<'_>,
    y: usize,
    x0: usize,
    dst: &mut [f32],
) {
    let cout = NB * S::N;
    let stride = (layer.w + 2) * CIN;
    let mut v = [[[0f32; CIN]; POSITIONS]; T];
    for (t, v) in v.iter_mut().enumerate() {
        // Padded rows 2y .. 2y + 4 and columns 2x .. 2x + 4 of the pooled pixel x.
        let start = 2 * y * stride + 2 * (x0 + t) * CIN;
        let row = |r: usize| &layer.input[start + r * stride..start + r * stride + 4 * CIN];
        input_transform::<CIN>([row(0), row(1), row(2), row(3)], v);
    }
    let mut m = [[[simd.zero(); NB]; POSITIONS]; T];
    for xi in 0..POSITIONS {
        let u = &layer.weights[xi * CIN * cout..(xi + 1) * CIN * cout];
        let mut acc = [[simd.zero(); NB]; T];
        for ci in 0..CIN {
            let uv = &u[ci * cout..(ci + 1) * cout];
            let uv: [S::V; NB] = std::array::from_fn(|nb| simd.load(&uv[nb * S::N..]));
            for (acc, v) in acc.iter_mut().zip(&v) {
                let a = v[xi][ci];
                for (acc, uv) in acc.iter_mut().zip(uv) {
                    *acc = simd.mul_add(*acc, a, uv);
                }
            }
        }
        for (m, acc) in m.iter_mut().zip(&acc) {
            m[xi] = *acc;
        }
    }
    let zero = simd.zero();
    for (t, m) in m.iter().enumerate() {
        let px = &mut dst[(x0 + t) * cout..(x0 + t + 1) * cout];
        for nb in 0..NB {
            let at = |i: usize, j: usize| m[i * 4 + j][nb];
            let (add, sub) = (|a, b| simd.add(a, b), |a, b| simd.sub(a, b));
            // Aᵀ M A, rows then columns.
            let s0 = |j: usize| add(add(at(0, j), at(1, j)), at(2, j));
            let s1 = |j: usize| sub(sub(at(1, j), at(2, j)), at(3, j));
            let (a0, a1, a2, a3) = (s0(0), s0(1), s0(2), s0(3));
            let (b0, b1, b2, b3) = (s1(0), s1(1), s1(2), s1(3));
            let y00 = add(add(a0, a1), a2);
            let y01 = sub(sub(a1, a2), a3);
            let y10 = add(add(b0, b1), b2);
            let y11 = sub(sub(b1, b2), b3);
            let p = simd.max(simd.max(y00, y01), simd.max(y10, y11));
            // max then ReLU equals ReLU then max (both monotone); the bias is shared.
            let bias = simd.load(&layer.bias[nb * S::N..]);
            simd.store(simd.max(add(p, bias), zero), &mut px[nb * S::N..]);
        }
    }
}

/// `Bᵀ d B` of one 4x4 block, every channel at once: `rows` are the block's four input
/// rows (four pixels of `CIN` channels each).
#[inline(always)]
fn input_transform<const CIN: usize>(rows: [&[f32]; 4], v: &mut [[f32; CIN]; POSITIONS]) {
    for ci in 0..CIN {
        let d = |r: usize, c: usize| rows[r][c * CIN + ci];
        // Bᵀ d, one column of the block at a time: `t[c][r]`.
        let t: [[f32; 4]; 4] = std::array::from_fn(|c| {
            [
                d(0, c) - d(2, c),
                d(1, c) + d(2, c),
                d(2, c) - d(1, c),
                d(1, c) - d(3, c),
            ]
        });
        // (Bᵀ d) B.
        for r in 0..4 {
            v[r * 4][ci] = t[0][r] - t[2][r];
            v[r * 4 + 1][ci] = t[1][r] + t[2][r];
            v[r * 4 + 2][ci] = t[2][r] - t[1][r];
            v[r * 4 + 3][ci] = t[1][r] - t[3][r];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::direct::tests::{assert_same_bits, random_padded_input};
    use crate::direct::{channels_last_weights, padded_len};
    use rand::{Rng, SeedableRng};

    /// The kernel this CPU runs (16 lanes with AVX-512) against 8-lane arrays with fused
    /// multiply-adds: the same sums in the same order, so the same bits.
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    #[test]
    fn the_dispatched_kernel_equals_the_8_lane_one_bit_for_bit() {
        #[cfg(target_arch = "x86_64")]
        if !std::arch::is_x86_feature_detected!("fma") {
            return;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        for (shape, cin, cout, h, w) in [
            (Shape::C16To32, 16, 32, 9, 37),
            (Shape::C32To16, 32, 16, 8, 27),
        ] {
            let input = random_padded_input(&mut rng, h, w, cin);
            let weight: Vec<f32> = (0..cout * cin * 9)
                .map(|_| rng.random::<f32>() - 0.5)
                .collect();
            let weights = transformed_weights(&weight, cin, cout);
            let bias: Vec<f32> = (0..cout).map(|_| rng.random::<f32>() - 0.5).collect();
            let (ho, wo) = (h / 2, w / 2);
            let row = (wo + 2) * cout;
            let mut got = vec![0f32; padded_len(ho, wo, cout)];
            conv3x3_relu_pool_rows(
                shape,
                &input,
                h,
                w,
                &weights,
                &bias,
                0..ho,
                &mut got[row..(ho + 1) * row],
            );
            let layer = Layer {
                input: &input,
                w,
                weights: &weights,
                bias: &bias,
            };
            let mut want = vec![0f32; padded_len(ho, wo, cout)];
            let out = &mut want[row..(ho + 1) * row];
            let plain = Arrays::<Fused>::new();
            match shape {
                Shape::C16To32 => layer_rows::<_, 16, 4, 2>(plain, &layer, 0..ho, out),
                Shape::C32To16 => layer_rows::<_, 32, 2, 4>(plain, &layer, 0..ho, out),
            }
            assert_same_bits(
                &got,
                &want,
                ho * wo * cout,
                &format!("{cin}->{cout} {h}x{w}"),
            );
        }
    }

    /// The Winograd kernel against the direct one, on odd sizes (a floored pool row and
    /// column, a remainder of blocks) and split into pieces of rows.
    #[test]
    fn winograd_equals_the_direct_convolution() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for (cin, cout, h, w) in [(16, 32, 9, 11), (32, 16, 7, 10), (16, 32, 6, 8)] {
            let direct_shape = direct::Shape::of(cin, cout).unwrap();
            let shape = Shape::of(direct_shape, true).unwrap();
            assert_eq!(Shape::of(direct_shape, false), None);
            let input = random_padded_input(&mut rng, h, w, cin);
            let weight: Vec<f32> = (0..cout * cin * 9)
                .map(|_| rng.random::<f32>() - 0.5)
                .collect();
            let bias: Vec<f32> = (0..cout).map(|_| rng.random::<f32>() - 0.5).collect();
            let (ho, wo) = (h / 2, w / 2);
            let row = (wo + 2) * cout;
            let mut expected = vec![0f32; padded_len(ho, wo, cout)];
            let mut scratch = vec![0f32; 2 * w * cout];
            direct::conv3x3_relu_pool_rows(
                direct_shape,
                &input,
                h,
                w,
                &channels_last_weights(&weight, cin, cout),
                &bias,
                true,
                0..ho,
                &mut scratch,
                &mut expected[row..(ho + 1) * row],
            );
            let u = transformed_weights(&weight, cin, cout);
            for split in [1, ho] {
                let mut got = vec![0f32; padded_len(ho, wo, cout)];
                let mut y = 0;
                while y < ho {
                    let end = (y + split).min(ho);
                    conv3x3_relu_pool_rows(
                        shape,
                        &input,
                        h,
                        w,
                        &u,
                        &bias,
                        y..end,
                        &mut got[(y + 1) * row..(end + 1) * row],
                    );
                    y = end;
                }
                let mut positive = 0;
                for (g, e) in got.iter().zip(&expected) {
                    assert!(
                        (g - e).abs() <= 1e-4 * e.abs().max(1.0),
                        "{cin}->{cout} {h}x{w}: {g} vs {e}"
                    );
                    positive += usize::from(*e > 0.0);
                }
                // Not a comparison of zeros: most outputs pass the ReLU.
                assert!(positive > got.len() / 4, "{positive} of {}", got.len());
            }
        }
    }
}

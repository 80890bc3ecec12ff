//! The CPU trainer's building blocks: im2col and its transpose for a 3x3 'same'
//! convolution in bands of rows, the GEMM calls on the calling thread, the direct
//! one-channel 3x3 convolution of the first layer, and the vectorised batch-norm, ReLU
//! and pool loops (the inference path has its own convolutions: [`crate::direct`],
//! [`crate::winograd`]).

use gatelight_vision::simd_kernel;

/// A GEMM operand: a slice and its column and row strides (`cs`, `rs`, in elements).
#[derive(Clone, Copy)]
pub struct Mat<'a> {
    pub data: &'a [f32],
    pub cs: usize,
    pub rs: usize,
}

impl<'a> Mat<'a> {
    pub fn rows(data: &'a [f32], row_len: usize) -> Self {
        Self {
            data,
            cs: 1,
            rs: row_len,
        }
    }
    /// The transpose of a row-major matrix whose rows have `row_len` values.
    pub fn transposed(data: &'a [f32], row_len: usize) -> Self {
        Self {
            data,
            cs: row_len,
            rs: 1,
        }
    }
    fn covers(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// `dst[m x n] (+)= lhs[m x k] * rhs[k x n]`, `dst` row-major, on the calling thread;
/// `accumulate` adds to `dst`.
///
/// Single-threaded on purpose: the callers split the batch over threads themselves, and
/// onboard, inference has one core and the learner the other. On this 2-core machine
/// gemm's own threading ran slower (1.5 ms against 1.05 ms for the inference pass) for
/// these short, wide matrices.
pub fn gemm(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    lhs: Mat<'_>,
    rhs: Mat<'_>,
    accumulate: bool,
) {
    gemm_to_rows(m, n, k, dst, n, lhs, rhs, accumulate);
}

/// [`gemm`] into a row-major `dst` whose rows are `dst_rs` apart (a band of columns of
/// a wider matrix).
#[allow(clippy::too_many_arguments)]
pub fn gemm_to_rows(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    lhs: Mat<'_>,
    rhs: Mat<'_>,
    accumulate: bool,
) {
    assert!(
        dst_rs >= n
            && (m == 0 || n == 0 || (m - 1) * dst_rs + n <= dst.len())
            && lhs.covers(m, k)
            && rhs.covers(k, n)
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                dst[r * dst_rs..r * dst_rs + n].fill(0.0);
            }
        }
        return;
    }
    // SAFETY: the assert checks that every element the strides reach lies inside its
    // slice, and `dst` is borrowed mutably, so nothing else aliases it.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Output rows per band of a banded convolution: about 640 columns, so that a band's
/// im2col matrix (up to 288 rows here) stays in a 2 MB L2 cache; even, so that pool
/// windows do not straddle bands.
pub fn band_rows(w: usize) -> usize {
    ((640 / w.max(1)).max(2) + 1) & !1
}

/// im2col for a 3x3 'same' convolution (zero padding) of `[cin, h, w]`, for the output
/// rows `rows` only: `[cin * 9, rows.len() * w]`, row `c * 9 + ky * 3 + kx` as an OIHW
/// kernel flattens; in bands, so that a convolution's matrix stays in cache.
pub fn im2col3x3_rows(
    src: &[f32],
    cin: usize,
    h: usize,
    w: usize,
    rows: std::ops::Range<usize>,
    cols: &mut [f32],
) {
    let hw = h * w;
    let n = rows.len() * w;
    for c in 0..cin {
        let plane = &src[c * hw..(c + 1) * hw];
        for ky in 0..3 {
            for kx in 0..3 {
                let r = c * 9 + ky * 3 + kx;
                let row = &mut cols[r * n..(r + 1) * n];
                for (i, y) in rows.clone().enumerate() {
                    let dst = &mut row[i * w..(i + 1) * w];
                    let sy = y as isize + ky as isize - 1;
                    if sy < 0 || sy >= h as isize {
                        dst.fill(0.0);
                        continue;
                    }
                    let s = &plane[sy as usize * w..(sy as usize + 1) * w];
                    match kx {
                        0 => {
                            dst[0] = 0.0;
                            dst[1..].copy_from_slice(&s[..w - 1]);
                        }
                        1 => dst.copy_from_slice(s),
                        _ => {
                            dst[..w - 1].copy_from_slice(&s[1..]);
                            dst[w - 1] = 0.0;
                        }
                    }
                }
            }
        }
    }
}

/// The transpose of [`im2col3x3_rows`], added into `dst` (a band's columns reach the
/// rows next to it, so the caller zeroes `dst` once and adds every band).
pub fn col2im3x3_rows_add(
    cols: &[f32],
    cin: usize,
    h: usize,
    w: usize,
    rows: std::ops::Range<usize>,
    dst: &mut [f32],
) {
    let hw = h * w;
    let n = rows.len() * w;
    for c in 0..cin {
        let plane = &mut dst[c * hw..(c + 1) * hw];
        for ky in 0..3 {
            for kx in 0..3 {
                let r = c * 9 + ky * 3 + kx;
                let row = &cols[r * n..(r + 1) * n];
                for (i, y) in rows.clone().enumerate() {
                    let sy = y as isize + ky as isize - 1;
                    if sy < 0 || sy >= h as isize {
                        continue;
                    }
                    let src = &row[i * w..(i + 1) * w];
                    let d = &mut plane[sy as usize * w..(sy as usize + 1) * w];
                    let (d, s) = match kx {
                        0 => (&mut d[..w - 1], &src[1..]),
                        1 => (&mut d[..], src),
                        _ => (&mut d[1..], &src[..w - 1]),
                    };
                    for (a, b) in d.iter_mut().zip(s) {
                        *a += b;
                    }
                }
            }
        }
    }
}

simd_kernel! {
    /// Sum and sum of squares, in sixteen f32 lanes folded into f64.
    pub fn sum_and_squares(v: &[f32]) -> (f64, f64) {
        let mut s1 = [0f32; 16];
        let mut s2 = [0f32; 16];
        let chunks = v.chunks_exact(16);
        let rest = chunks.remainder();
        for c in chunks {
            for j in 0..16 {
                s1[j] += c[j];
                s2[j] += c[j] * c[j];
            }
        }
        let mut a: f64 = s1.iter().map(|&x| x as f64).sum();
        let mut b: f64 = s2.iter().map(|&x| x as f64).sum();
        for &x in rest {
            a += x as f64;
            b += (x * x) as f64;
        }
        (a, b)
    }
}

simd_kernel! {
    /// One channel: `out = relu(a * z + off)`.
    pub fn affine_relu(z: &[f32], a: f32, off: f32, out: &mut [f32]) {
        for (d, v) in out.iter_mut().zip(z) {
            *d = max2(a * v + off, 0.0);
        }
    }
}

simd_kernel! {
    /// One channel plane of width `w`: `out = pool(relu(a * z + off))`, 2x2 windows,
    /// stride 2, flooring; `winner` gets which pixel of each window won (row-major
    /// 0..4, the first on ties, as TensorFlow's max-pool gradient picks).
    pub fn affine_relu_pool(
        z: &[f32],
        w: usize,
        ho: usize,
        wo: usize,
        a: f32,
        off: f32,
        out: &mut [f32],
        winner: &mut [u8],
    ) {
        for y in 0..ho {
            let r0 = &z[2 * y * w..2 * y * w + 2 * wo];
            let r1 = &z[(2 * y + 1) * w..(2 * y + 1) * w + 2 * wo];
            let o = &mut out[y * wo..(y + 1) * wo];
            let m = &mut winner[y * wo..(y + 1) * wo];
            for (x, (o, m)) in o.iter_mut().zip(m.iter_mut()).enumerate() {
                let v0 = a * r0[2 * x] + off;
                let v1 = a * r0[2 * x + 1] + off;
                let v2 = a * r1[2 * x] + off;
                let v3 = a * r1[2 * x + 1] + off;
                // Branch-free, so that it vectorises.
                let (top, top_i) = if v1 > v0 { (v1, 1u8) } else { (v0, 0u8) };
                let (bottom, bottom_i) = if v3 > v2 { (v3, 3u8) } else { (v2, 2u8) };
                let (best, best_i) = if bottom > top {
                    (bottom, bottom_i)
                } else {
                    (top, top_i)
                };
                *o = max2(best, 0.0);
                *m = best_i;
            }
        }
    }
}

simd_kernel! {
    /// `out = c + s * (z - mean)`: the dense part of batch norm's input gradient.
    pub fn centred_affine(z: &[f32], c: f32, s: f32, mean: f32, out: &mut [f32]) {
        for (d, v) in out.iter_mut().zip(z) {
            *d = c + s * (v - mean);
        }
    }
}

/// `[h, w]` into `[h + 2, w + 2]` with a zero border (the 'same' padding of a 3x3
/// convolution, so that the direct kernels below need no edge cases).
pub fn pad_plane(src: &[f32], h: usize, w: usize, dst: &mut [f32]) {
    let pw = w + 2;
    dst[..pw].fill(0.0);
    dst[(h + 1) * pw..(h + 2) * pw].fill(0.0);
    for y in 0..h {
        let row = &mut dst[(y + 1) * pw..(y + 2) * pw];
        row[0] = 0.0;
        row[1..=w].copy_from_slice(&src[y * w..(y + 1) * w]);
        row[w + 1] = 0.0;
    }
}

/// One output row `y` of a 3x3 convolution of a padded single-channel plane (row
/// length `w + 2`), kernel `k` (row-major 3x3): the first layer, computed directly,
/// since an im2col matrix of nine rows costs more to write than the products.
#[inline(always)]
pub fn conv3x3_row(pad: &[f32], w: usize, y: usize, k: &[f32], row: &mut [f32]) {
    let pw = w + 2;
    let src: [&[f32]; 3] = [
        &pad[y * pw..(y + 1) * pw],
        &pad[(y + 1) * pw..(y + 2) * pw],
        &pad[(y + 2) * pw..(y + 3) * pw],
    ];
    // Sixteen outputs at a time, the nine taps summed in registers.
    let full = w / 16 * 16;
    for x0 in (0..full).step_by(16) {
        let mut acc = [0f32; 16];
        for (ky, s) in src.iter().enumerate() {
            for kx in 0..3 {
                let wk = k[ky * 3 + kx];
                let v = &s[x0 + kx..x0 + kx + 16];
                for j in 0..16 {
                    acc[j] += wk * v[j];
                }
            }
        }
        row[x0..x0 + 16].copy_from_slice(&acc);
    }
    for x in full..w {
        let mut acc = 0.0;
        for (ky, s) in src.iter().enumerate() {
            for kx in 0..3 {
                acc += k[ky * 3 + kx] * s[x + kx];
            }
        }
        row[x] = acc;
    }
}

simd_kernel! {
    /// A whole single-channel plane through [`conv3x3_row`].
    pub fn conv3x3_plane(pad: &[f32], h: usize, w: usize, k: &[f32], out: &mut [f32]) {
        for y in 0..h {
            conv3x3_row(pad, w, y, k, &mut out[y * w..(y + 1) * w]);
        }
    }
}

/// `max` as compare-and-select: `f32::max`'s NaN rule stops the vectoriser, and no
/// NaN reaches these kernels (weights are checked finite).
#[inline(always)]
pub fn max2(a: f32, b: f32) -> f32 {
    if a > b { a } else { b }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The whole plane at once: the reference the bands are checked against.
    fn im2col3x3(src: &[f32], cin: usize, h: usize, w: usize, cols: &mut [f32]) {
        im2col3x3_rows(src, cin, h, w, 0..h, cols);
    }

    /// The transpose of [`im2col3x3`]: `dst[cin, h, w] = sum` of every column entry that
    /// was copied from that pixel (the input gradient of the convolution).
    fn col2im3x3(cols: &[f32], cin: usize, h: usize, w: usize, dst: &mut [f32]) {
        dst[..cin * h * w].fill(0.0);
        col2im3x3_rows_add(cols, cin, h, w, 0..h, dst);
    }

    #[test]
    fn col2im_is_the_transpose_of_im2col() {
        // <im2col(x), c> == <x, col2im(c)> for random x and c, odd sizes included.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for (cin, h, w) in [(1, 5, 7), (3, 4, 4), (2, 1, 3), (2, 3, 1)] {
            let x: Vec<f32> = (0..cin * h * w)
                .map(|_| rng.random::<f32>() - 0.5)
                .collect();
            let c: Vec<f32> = (0..cin * 9 * h * w)
                .map(|_| rng.random::<f32>() - 0.5)
                .collect();
            let mut cols = vec![0f32; c.len()];
            im2col3x3(&x, cin, h, w, &mut cols);
            let mut back = vec![1f32; x.len()];
            col2im3x3(&c, cin, h, w, &mut back);
            let lhs: f64 = cols.iter().zip(&c).map(|(a, b)| (a * b) as f64).sum();
            let rhs: f64 = x.iter().zip(&back).map(|(a, b)| (a * b) as f64).sum();
            assert!((lhs - rhs).abs() < 1e-4, "{cin}x{h}x{w}: {lhs} vs {rhs}");
        }
    }

    #[test]
    fn direct_one_channel_convolution_equals_im2col_and_gemm() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        for (h, w) in [(6, 9), (7, 5), (120, 160)] {
            let x: Vec<f32> = (0..h * w).map(|_| rng.random::<f32>()).collect();
            let k: Vec<f32> = (0..9).map(|_| rng.random::<f32>() - 0.5).collect();
            let mut cols = vec![0f32; 9 * h * w];
            im2col3x3(&x, 1, h, w, &mut cols);
            let mut want = vec![0f32; h * w];
            gemm(
                1,
                h * w,
                9,
                &mut want,
                Mat::rows(&k, 9),
                Mat::rows(&cols, h * w),
                false,
            );
            let mut pad = vec![1f32; (h + 2) * (w + 2)];
            pad_plane(&x, h, w, &mut pad);
            let mut got = vec![0f32; h * w];
            conv3x3_plane(&pad, h, w, &k, &mut got);
            for (a, b) in got.iter().zip(&want) {
                assert!((a - b).abs() < 1e-5, "{h}x{w}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn bands_equal_the_whole() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let (cin, h, w) = (2, 7, 5);
        let x: Vec<f32> = (0..cin * h * w).map(|_| rng.random::<f32>()).collect();
        let c: Vec<f32> = (0..cin * 9 * h * w).map(|_| rng.random::<f32>()).collect();
        let mut whole = vec![0f32; c.len()];
        im2col3x3(&x, cin, h, w, &mut whole);
        let mut back = vec![0f32; x.len()];
        col2im3x3(&c, cin, h, w, &mut back);
        let mut banded = vec![0f32; x.len()];
        for rows in [0..2, 2..5, 5..7] {
            let n = rows.len() * w;
            let mut band = vec![0f32; cin * 9 * n];
            im2col3x3_rows(&x, cin, h, w, rows.clone(), &mut band);
            let mut cb = vec![0f32; cin * 9 * n];
            for r in 0..cin * 9 {
                assert_eq!(
                    &band[r * n..(r + 1) * n],
                    &whole[r * h * w + rows.start * w..r * h * w + rows.end * w]
                );
                cb[r * n..(r + 1) * n]
                    .copy_from_slice(&c[r * h * w + rows.start * w..r * h * w + rows.end * w]);
            }
            col2im3x3_rows_add(&cb, cin, h, w, rows, &mut banded);
        }
        for (a, b) in banded.iter().zip(&back) {
            assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn gemm_with_transposed_operands() {
        let a = [1f32, 2., 3., 4., 5., 6.]; // 2x3
        let b = [1f32, 0., 2., 1., 0., 3.]; // 3x2
        let mut d = [0f32; 4];
        gemm(2, 2, 3, &mut d, Mat::rows(&a, 3), Mat::rows(&b, 2), false);
        assert_eq!(d, [5., 11., 14., 23.]);
        // a^T (3x2) * a (2x3) read through strides, then accumulated once more.
        let mut e = [0f32; 9];
        gemm(
            3,
            3,
            2,
            &mut e,
            Mat::transposed(&a, 3),
            Mat::rows(&a, 3),
            false,
        );
        gemm(
            3,
            3,
            2,
            &mut e,
            Mat::transposed(&a, 3),
            Mat::rows(&a, 3),
            true,
        );
        assert_eq!(e, [34., 44., 54., 44., 58., 72., 54., 72., 90.]);
    }
}

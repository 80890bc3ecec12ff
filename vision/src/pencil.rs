//! The pencil filter of PencilNet (docs/MODEL.md, "Pencil filter") and the bilinear resize in front of it.
//!
//! `P = floor(255 * G / D)`, with `G` the BT.601 integer gray image and `D` its grey-scale
//! dilation over the 5x5 elliptical element. Everything works on caller-owned buffers: the
//! hot path of the onboard stage allocates nothing.

use thiserror::Error;

/// Layout of the pixels of an 8-bit input frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PixelFormat {
    Rgb8,
    Bgr8,
    Mono8,
}

impl PixelFormat {
    pub const fn channels(self) -> usize {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3,
            PixelFormat::Mono8 => 1,
        }
    }
}

/// A borrowed, tightly packed 8-bit frame.
#[derive(Debug, Clone, Copy)]
pub struct FrameView<'a> {
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
    pub format: PixelFormat,
}

impl<'a> FrameView<'a> {
    /// Checks that `data` holds exactly `width * height` pixels of `format`.
    pub fn new(
        data: &'a [u8],
        width: usize,
        height: usize,
        format: PixelFormat,
    ) -> Result<Self, PencilError> {
        if width == 0 || height == 0 {
            return Err(PencilError::EmptyFrame { width, height });
        }
        let expected = width * height * format.channels();
        if data.len() != expected {
            return Err(PencilError::BufferSize {
                what: "input frame",
                expected,
                got: data.len(),
            });
        }
        Ok(Self {
            data,
            width,
            height,
            format,
        })
    }
}

#[derive(Debug, Error, PartialEq, Eq)]
pub enum PencilError {
    #[error("{what} buffer holds {got} bytes, expected {expected}")]
    BufferSize {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("frame of {width}x{height} pixels has no pixels")]
    EmptyFrame { width: usize, height: usize },
}

/// ITU-R BT.601 luma with OpenCV's integer rounding.
#[inline(always)]
pub fn gray_of(r: u8, g: u8, b: u8) -> u8 {
    ((r as u32 * 4899 + g as u32 * 9617 + b as u32 * 1868 + 8192) >> 14) as u8
}

/// Writes the gray image of `src` (same size) into `gray`.
pub fn to_gray(src: &FrameView<'_>, gray: &mut [u8]) -> Result<(), PencilError> {
    check_len("gray output", src.width * src.height, gray.len())?;
    match src.format {
        PixelFormat::Mono8 => gray.copy_from_slice(src.data),
        PixelFormat::Rgb8 => colour_to_gray(src.data, gray, false),
        PixelFormat::Bgr8 => colour_to_gray(src.data, gray, true),
    }
    Ok(())
}

simd_kernel! {
fn colour_to_gray(data: &[u8], gray: &mut [u8], bgr: bool) {
    for (out, px) in gray.iter_mut().zip(data.chunks_exact(3)) {
        *out = if bgr {
            gray_of(px[2], px[1], px[0])
        } else {
            gray_of(px[0], px[1], px[2])
        };
    }
}
}

const RESIZE_BITS: u32 = 11;
const RESIZE_ONE: i32 = 1 << RESIZE_BITS;

/// Source index and fixed-point weight of the left/top tap for each output coordinate,
/// with half-pixel centres and edge clamping as OpenCV's `INTER_LINEAR`.
fn linear_taps(src: usize, dst: usize, out: &mut [(u32, i32)]) {
    let scale = src as f64 / dst as f64;
    for (d, tap) in out.iter_mut().enumerate().take(dst) {
        let f = (d as f64 + 0.5) * scale - 0.5;
        let mut i = f.floor() as i64;
        let mut frac = f - i as f64;
        if i < 0 {
            i = 0;
            frac = 0.0;
        }
        if i as usize >= src - 1 {
            i = src as i64 - 1;
            frac = 0.0;
        }
        let w_next = (frac * RESIZE_ONE as f64).round() as i32;
        *tap = (i as u32, RESIZE_ONE - w_next);
    }
}

/// Bilinear resize of any supported frame straight to a gray image of `dst_w x dst_h`.
///
/// Each output pixel interpolates R, G and B (rounded to 8 bits, as a colour resize does)
/// and converts the result to gray, so the output equals "resize the colour frame, then
/// convert" without the intermediate colour image.
pub struct GrayResizer {
    dst_w: usize,
    dst_h: usize,
    /// The source size and channel count the taps were made for.
    prepared: (usize, usize, usize),
    x_taps: Vec<ColumnTap>,
    y_taps: Vec<(u32, i32)>,
    /// Every column's sample lies halfway between two adjacent pixels.
    halfway: bool,
}

/// One output column's two source pixels, as byte offsets in a row (so that no
/// division by the channel count is left in the loop), and the first one's weight.
#[derive(Debug, Clone, Copy, Default)]
struct ColumnTap {
    x0: u32,
    x1: u32,
    w0: i32,
}

impl GrayResizer {
    pub fn new(dst_w: usize, dst_h: usize) -> Self {
        Self {
            dst_w,
            dst_h,
            prepared: (0, 0, 0),
            x_taps: vec![ColumnTap::default(); dst_w],
            y_taps: vec![(0, 0); dst_h],
            halfway: false,
        }
    }

    fn prepare(&mut self, src_w: usize, src_h: usize, ch: usize) {
        if (src_w, src_h, ch) == self.prepared {
            return;
        }
        let mut x = vec![(0, 0); self.dst_w];
        linear_taps(src_w, self.dst_w, &mut x);
        let last_x = src_w - 1;
        for (tap, &(x0, w0)) in self.x_taps.iter_mut().zip(&x) {
            let x0 = x0 as usize;
            *tap = ColumnTap {
                x0: (x0 * ch) as u32,
                x1: ((x0 + 1).min(last_x) * ch) as u32,
                w0,
            };
        }
        linear_taps(src_h, self.dst_h, &mut self.y_taps);
        self.halfway = self
            .x_taps
            .iter()
            .all(|t| t.w0 == RESIZE_ONE / 2 && t.x1 == t.x0 + ch as u32);
        self.prepared = (src_w, src_h, ch);
    }

    /// Resizes `src` into `gray` (`dst_w * dst_h` bytes). Allocates only when the source
    /// size changes.
    pub fn resize(&mut self, src: &FrameView<'_>, gray: &mut [u8]) -> Result<(), PencilError> {
        check_len("gray output", self.dst_w * self.dst_h, gray.len())?;
        if (src.width, src.height) == (self.dst_w, self.dst_h) {
            return to_gray(src, gray);
        }
        self.prepare(src.width, src.height, src.format.channels());
        match src.format {
            PixelFormat::Mono8 => self.resize_as::<1, false>(src, gray),
            PixelFormat::Rgb8 => self.resize_as::<3, false>(src, gray),
            PixelFormat::Bgr8 => self.resize_as::<3, true>(src, gray),
        }
        Ok(())
    }

    /// [`Self::resize`] for `CH` channels (blue first where `BGR`): the channel count a
    /// constant, so that the loops over it unroll.
    fn resize_as<const CH: usize, const BGR: bool>(&self, src: &FrameView<'_>, gray: &mut [u8]) {
        let stride = src.width * CH;
        let Self {
            x_taps,
            y_taps,
            dst_w,
            halfway,
            ..
        } = self;
        let last_y = src.height - 1;
        let round = 1i32 << (2 * RESIZE_BITS - 1);
        let pixel = |c: &[u8]| pixel_gray::<CH, BGR>(c);
        for (row_out, &(y0, wy0)) in gray.chunks_exact_mut(*dst_w).zip(y_taps.iter()) {
            let y0 = y0 as usize;
            let y1 = (y0 + 1).min(last_y);
            let r0 = &src.data[y0 * stride..(y0 + 1) * stride];
            let r1 = &src.data[y1 * stride..(y1 + 1) * stride];
            // Integer scale factors land on pixel centres: zero-weight taps are skipped so
            // that the second row is never read (half the memory traffic of a full frame).
            if wy0 == RESIZE_ONE {
                for (out, tap) in row_out.iter_mut().zip(x_taps.iter()) {
                    let (x0, x1) = (tap.x0 as usize, tap.x1 as usize);
                    *out = if tap.w0 == RESIZE_ONE {
                        pixel(&r0[x0..x0 + CH])
                    } else {
                        let p0 = &r0[x0..x0 + CH];
                        let p1 = &r0[x1..x1 + CH];
                        let mut c = [0u8; CH];
                        for ((c, a), b) in c.iter_mut().zip(p0).zip(p1) {
                            let top = *a as i32 * tap.w0 + *b as i32 * (RESIZE_ONE - tap.w0);
                            *c = ((top * RESIZE_ONE + round) >> (2 * RESIZE_BITS)) as u8;
                        }
                        pixel(&c)
                    };
                }
                continue;
            }
            // Even scale factors: every sample falls halfway between four pixels, and the
            // interpolation is their mean, `(a + b + c + d + 2) >> 2` (the sums below with
            // both weights one half, exactly).
            if wy0 == RESIZE_ONE / 2 && *halfway {
                for (out, tap) in row_out.iter_mut().zip(x_taps.iter()) {
                    let x0 = tap.x0 as usize;
                    let (a, b) = (&r0[x0..x0 + 2 * CH], &r1[x0..x0 + 2 * CH]);
                    let mut c = [0u8; CH];
                    for (k, c) in c.iter_mut().enumerate() {
                        let sum = a[k] as u32 + a[k + CH] as u32 + b[k] as u32 + b[k + CH] as u32;
                        *c = ((sum + 2) >> 2) as u8;
                    }
                    *out = pixel(&c);
                }
                continue;
            }
            // Two rows: only the pixels the samples need, so that a large factor reads
            // little of each row.
            let wy1 = RESIZE_ONE - wy0;
            for (out, tap) in row_out.iter_mut().zip(x_taps.iter()) {
                let (x0, x1) = (tap.x0 as usize, tap.x1 as usize);
                let (wx0, wx1) = (tap.w0, RESIZE_ONE - tap.w0);
                let (a0, a1) = (&r0[x0..x0 + CH], &r0[x1..x1 + CH]);
                let (b0, b1) = (&r1[x0..x0 + CH], &r1[x1..x1 + CH]);
                let mut c = [0u8; CH];
                for (k, c) in c.iter_mut().enumerate() {
                    let top = a0[k] as i32 * wx0 + a1[k] as i32 * wx1;
                    let bottom = b0[k] as i32 * wx0 + b1[k] as i32 * wx1;
                    *c = ((top * wy0 + bottom * wy1 + round) >> (2 * RESIZE_BITS)) as u8;
                }
                *out = pixel(&c);
            }
        }
    }
}

#[inline(always)]
fn pixel_gray<const CH: usize, const BGR: bool>(c: &[u8]) -> u8 {
    match (CH, BGR) {
        (1, _) => c[0],
        (_, false) => gray_of(c[0], c[1], c[2]),
        (_, true) => gray_of(c[2], c[1], c[0]),
    }
}

/// The pencil filter on a gray image, with its scratch buffers.
pub struct PencilFilter {
    width: usize,
    height: usize,
    row_max: Vec<u8>,
    dilated_row: Vec<u8>,
}

impl PencilFilter {
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            row_max: vec![0; width * height],
            dilated_row: vec![0; width],
        }
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// Filters `gray` into `out`, both `width * height` bytes.
    pub fn apply(&mut self, gray: &[u8], out: &mut [u8]) -> Result<(), PencilError> {
        let (w, h) = (self.width, self.height);
        check_len("gray input", w * h, gray.len())?;
        check_len("pencil output", w * h, out.len())?;
        dilate_divide(w, h, gray, &mut self.row_max, &mut self.dilated_row, out);
        Ok(())
    }
}

simd_kernel! {
/// D = dilation of `gray`, then `out = floor(255 * gray / D)`.
fn dilate_divide(w: usize, h: usize, gray: &[u8], row_max: &mut [u8], dilated_row: &mut [u8], out: &mut [u8]) {
        // The ellipse is the 3x5 rectangle (rows -1..=1) united with the 5-tall centre
        // column, so D = max(vertical-3 of horizontal-5, vertical-5). Clamping an index to
        // the border keeps it inside the window, which equals ignoring outside taps.
        for (src, dst) in gray.chunks_exact(w).zip(row_max.chunks_exact_mut(w)) {
            horizontal_max5(src, dst);
        }
        let rows = |y: isize| y.clamp(0, h as isize - 1) as usize * w;
        for y in 0..h as isize {
            let (m0, m1, m2) = (rows(y - 1), rows(y), rows(y + 1));
            let (c0, c4) = (rows(y - 2), rows(y + 2));
            let hm = &*row_max;
            let dil = &mut *dilated_row;
            // The 3x5 rectangle already holds rows y-1..=y+1 of the centre column.
            let rows5 = hm[m0..m0 + w]
                .iter()
                .zip(&hm[m1..m1 + w])
                .zip(&hm[m2..m2 + w])
                .zip(&gray[c0..c0 + w])
                .zip(&gray[c4..c4 + w]);
            for (d, ((((&a, &b), &c), &u), &l)) in dil.iter_mut().zip(rows5) {
                *d = a.max(b).max(c).max(u).max(l);
            }
            let out_row = &mut out[m1..m1 + w];
            for ((o, &g), &d) in out_row.iter_mut().zip(&gray[m1..m1 + w]).zip(dil.iter()) {
                *o = pencil_ratio(g, d);
            }
        }
}
}

/// `floor(255 * g / d)`, and 0 when `d == 0`.
///
/// Done in f32 so that it vectorises: the quotient is exact when it is an integer, and
/// otherwise lies at least 1/255 from one, far more than f32's rounding. `d == 0` implies
/// `g == 0`, so dividing by `max(d, 1)` gives 0 there. Adding 2^23 to the floored value
/// puts the integer in the low mantissa bits, which avoids the saturating float-to-int
/// conversion that keeps LLVM from vectorising the loop.
#[inline(always)]
fn pencil_ratio(g: u8, d: u8) -> u8 {
    let q = (g as f32 * 255.0 / d.max(1) as f32).floor();
    (q + 8_388_608.0).to_bits() as u8
}

#[inline(always)]
fn horizontal_max5(src: &[u8], dst: &mut [u8]) {
    let w = src.len();
    let at = |x: isize| src[x.clamp(0, w as isize - 1) as usize];
    if w < 5 {
        for (x, d) in dst.iter_mut().enumerate() {
            let x = x as isize;
            *d = (x - 2..=x + 2).map(at).max().unwrap_or(0);
        }
        return;
    }
    let n = w - 4;
    let taps = src[..n]
        .iter()
        .zip(&src[1..n + 1])
        .zip(&src[2..n + 2])
        .zip(&src[3..n + 3])
        .zip(&src[4..n + 4]);
    for (d, ((((&a, &b), &c), &e), &f)) in dst[2..w - 2].iter_mut().zip(taps) {
        *d = a.max(b).max(c).max(e).max(f);
    }
    for x in [0, 1, w - 2, w - 1] {
        let xi = x as isize;
        dst[x] = (xi - 2..=xi + 2).map(at).max().unwrap_or(0);
    }
}

/// Resize to the model input, then filter (the order flown onboard, docs/MODEL.md).
pub struct PencilPipeline {
    resizer: GrayResizer,
    filter: PencilFilter,
    gray: Vec<u8>,
}

impl PencilPipeline {
    /// A pipeline producing `width x height` pencil images (the model input: 160x120).
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            resizer: GrayResizer::new(width, height),
            filter: PencilFilter::new(width, height),
            gray: vec![0; width * height],
        }
    }

    pub fn output_len(&self) -> usize {
        self.gray.len()
    }

    /// The gray image of the last processed frame, after the resize.
    pub fn gray(&self) -> &[u8] {
        &self.gray
    }

    pub fn process(&mut self, src: &FrameView<'_>, out: &mut [u8]) -> Result<(), PencilError> {
        self.resizer.resize(src, &mut self.gray)?;
        self.filter.apply(&self.gray, out)
    }
}

/// Pencil-filters a frame at its own size (allocating; for tools, not the hot path).
pub fn pencil_filter_frame(src: &FrameView<'_>) -> Result<Vec<u8>, PencilError> {
    let mut gray = vec![0; src.width * src.height];
    to_gray(src, &mut gray)?;
    let mut out = vec![0; gray.len()];
    PencilFilter::new(src.width, src.height).apply(&gray, &mut out)?;
    Ok(out)
}

fn check_len(what: &'static str, expected: usize, got: usize) -> Result<(), PencilError> {
    if expected == got {
        Ok(())
    } else {
        Err(PencilError::BufferSize {
            what,
            expected,
            got,
        })
    }
}

/// The filter's golden vector, produced by the authors' function (docs/MODEL.md).
pub mod golden {
    /// Input gray image, 8 wide x 6 high.
    pub const GRAY: [u8; 48] = [
        0, 0, 0, 191, 144, 185, 120, 83, //
        0, 0, 0, 153, 100, 78, 141, 180, //
        0, 0, 0, 168, 111, 171, 189, 67, //
        165, 90, 174, 27, 191, 170, 153, 119, //
        240, 188, 152, 195, 68, 135, 140, 195, //
        97, 126, 58, 150, 125, 88, 87, 139,
    ];
    /// The authors' pencil filter of [`GRAY`].
    pub const PENCIL: [u8; 48] = [
        0, 0, 0, 255, 192, 246, 161, 114, //
        0, 0, 0, 204, 133, 104, 190, 242, //
        0, 0, 0, 219, 148, 228, 252, 87, //
        175, 95, 184, 35, 249, 222, 200, 155, //
        255, 199, 161, 255, 88, 176, 183, 255, //
        103, 133, 61, 196, 163, 115, 113, 181,
    ];
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    use super::golden::{GRAY as GOLDEN_G, PENCIL as GOLDEN_P};

    const ELLIPSE: [[u8; 5]; 5] = [
        [0, 0, 1, 0, 0],
        [1, 1, 1, 1, 1],
        [1, 1, 1, 1, 1],
        [1, 1, 1, 1, 1],
        [0, 0, 1, 0, 0],
    ];

    /// The definition, tap by tap, to check the separable version against.
    fn naive_pencil(g: &[u8], w: usize, h: usize) -> Vec<u8> {
        let mut out = vec![0; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut d = 0u8;
                for (dy, row) in ELLIPSE.iter().enumerate() {
                    for (dx, &on) in row.iter().enumerate() {
                        let (yy, xx) = (y as isize + dy as isize - 2, x as isize + dx as isize - 2);
                        if on == 1 && yy >= 0 && xx >= 0 && (yy as usize) < h && (xx as usize) < w {
                            d = d.max(g[yy as usize * w + xx as usize]);
                        }
                    }
                }
                let gv = g[y * w + x] as u32;
                out[y * w + x] = if d == 0 {
                    0
                } else {
                    (255 * gv / d as u32) as u8
                };
            }
        }
        out
    }

    fn filter(g: &[u8], w: usize, h: usize) -> Vec<u8> {
        let mut out = vec![0; w * h];
        PencilFilter::new(w, h).apply(g, &mut out).unwrap();
        out
    }

    #[test]
    fn golden_vector() {
        assert_eq!(filter(&GOLDEN_G, 8, 6), GOLDEN_P);
        assert_eq!(naive_pencil(&GOLDEN_G, 8, 6), GOLDEN_P);
    }

    #[test]
    fn bt601_matches_opencv_fixed_point() {
        assert_eq!(gray_of(255, 255, 255), 255);
        assert_eq!(gray_of(0, 0, 0), 0);
        // 0.299 * 255 = 76.245 -> 76; 0.587 * 255 = 149.685 -> 150; 0.114 * 255 -> 29
        assert_eq!(gray_of(255, 0, 0), 76);
        assert_eq!(gray_of(0, 255, 0), 150);
        assert_eq!(gray_of(0, 0, 255), 29);
    }

    #[test]
    fn wrong_buffer_sizes_are_errors() {
        let mut f = PencilFilter::new(8, 6);
        let mut out = vec![0; 47];
        assert!(matches!(
            f.apply(&GOLDEN_G, &mut out),
            Err(PencilError::BufferSize { got: 47, .. })
        ));
        assert!(FrameView::new(&[0; 10], 2, 2, PixelFormat::Rgb8).is_err());
        assert!(FrameView::new(&[], 0, 2, PixelFormat::Mono8).is_err());
    }

    #[test]
    fn resize_to_same_size_is_plain_gray() {
        let rgb: Vec<u8> = (0..8 * 6 * 3).map(|i| (i * 37 % 256) as u8).collect();
        let frame = FrameView::new(&rgb, 8, 6, PixelFormat::Rgb8).unwrap();
        let mut a = vec![0; 48];
        let mut b = vec![0; 48];
        GrayResizer::new(8, 6).resize(&frame, &mut a).unwrap();
        to_gray(&frame, &mut b).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn integer_factor_downscale_samples_centres() {
        // With an odd integer factor the half-pixel centres land exactly on source pixels.
        let (w, h) = (27, 9);
        let mono: Vec<u8> = (0..w * h).map(|i| (i * 13 % 251) as u8).collect();
        let frame = FrameView::new(&mono, w, h, PixelFormat::Mono8).unwrap();
        let mut out = vec![0; 3];
        GrayResizer::new(3, 1).resize(&frame, &mut out).unwrap();
        let expect: Vec<u8> = (0..3).map(|x| mono[4 * w + 9 * x + 4]).collect();
        assert_eq!(out, expect);
    }

    #[test]
    fn bilinear_halfway_averages() {
        let mono = [0u8, 100, 200, 250];
        let frame = FrameView::new(&mono, 4, 1, PixelFormat::Mono8).unwrap();
        let mut out = [0u8; 2];
        GrayResizer::new(2, 1).resize(&frame, &mut out).unwrap();
        assert_eq!(out, [50, 225]);
    }

    /// The bilinear resize by its definition: OpenCV's `INTER_LINEAR` taps, each channel
    /// blended across then down in 11-bit fixed point, then the gray level.
    fn resize_by_definition(src: &FrameView<'_>, dst_w: usize, dst_h: usize) -> Vec<u8> {
        let (mut xt, mut yt) = (vec![(0, 0); dst_w], vec![(0, 0); dst_h]);
        linear_taps(src.width, dst_w, &mut xt);
        linear_taps(src.height, dst_h, &mut yt);
        let ch = src.format.channels();
        let at = |x: usize, y: usize, k: usize| src.data[(y * src.width + x) * ch + k] as i32;
        let mut out = Vec::new();
        for &(y0, wy0) in &yt {
            let (y0, y1) = (y0 as usize, (y0 as usize + 1).min(src.height - 1));
            for &(x0, wx0) in &xt {
                let (x0, x1) = (x0 as usize, (x0 as usize + 1).min(src.width - 1));
                let mut c = [0u8; 3];
                for (k, c) in c.iter_mut().enumerate().take(ch) {
                    let top = at(x0, y0, k) * wx0 + at(x1, y0, k) * (RESIZE_ONE - wx0);
                    let bottom = at(x0, y1, k) * wx0 + at(x1, y1, k) * (RESIZE_ONE - wx0);
                    let sum =
                        top * wy0 + bottom * (RESIZE_ONE - wy0) + (1 << (2 * RESIZE_BITS - 1));
                    *c = (sum >> (2 * RESIZE_BITS)) as u8;
                }
                out.push(match src.format {
                    PixelFormat::Mono8 => c[0],
                    PixelFormat::Rgb8 => gray_of(c[0], c[1], c[2]),
                    PixelFormat::Bgr8 => gray_of(c[2], c[1], c[0]),
                });
            }
        }
        out
    }

    proptest! {
        /// Every path of the resize (one row, the halfway mean of even factors, two rows
        /// blended) is the definition, bit for bit, at any size and factor.
        #[test]
        fn resize_equals_its_definition(
            dst_w in 1usize..12,
            dst_h in 1usize..10,
            fx in 1usize..6,
            fy in 1usize..6,
            extra_w in 0usize..3,
            extra_h in 0usize..3,
            format in 0usize..3,
            seed in any::<u64>(),
        ) {
            let (w, h) = (dst_w * fx + extra_w, dst_h * fy + extra_h);
            let format = [PixelFormat::Mono8, PixelFormat::Rgb8, PixelFormat::Bgr8][format];
            let data: Vec<u8> = (0..w * h * format.channels())
                .map(|i| ((i as u64 ^ seed).wrapping_mul(0x9E3779B97F4A7C15) >> 56) as u8)
                .collect();
            let frame = FrameView::new(&data, w, h, format).unwrap();
            let mut got = vec![0u8; dst_w * dst_h];
            let mut resizer = GrayResizer::new(dst_w, dst_h);
            resizer.resize(&frame, &mut got).unwrap();
            let want = if (w, h) == (dst_w, dst_h) {
                let mut g = vec![0u8; w * h];
                to_gray(&frame, &mut g).unwrap();
                g
            } else {
                resize_by_definition(&frame, dst_w, dst_h)
            };
            prop_assert_eq!(&got, &want);
            // Again with the taps already made: the same.
            resizer.resize(&frame, &mut got).unwrap();
            prop_assert_eq!(got, want);
        }

        #[test]
        fn separable_equals_definition(w in 1usize..24, h in 1usize..24, seed in any::<u64>()) {
            let g: Vec<u8> = (0..w * h)
                .map(|i| ((i as u64).wrapping_mul(6364136223846793005).wrapping_add(seed) >> 33) as u8)
                .collect();
            prop_assert_eq!(filter(&g, w, h), naive_pencil(&g, w, h));
        }

        #[test]
        fn local_maxima_are_255_and_dark_is_0(w in 1usize..20, h in 1usize..20, seed in any::<u64>()) {
            let g: Vec<u8> = (0..w * h)
                .map(|i| {
                    let v = ((i as u64 ^ seed).wrapping_mul(0x9E3779B97F4A7C15) >> 56) as u8;
                    if v < 40 { 0 } else { v }
                })
                .collect();
            let p = filter(&g, w, h);
            for y in 0..h {
                for x in 0..w {
                    let mut d = 0;
                    for (dy, row) in ELLIPSE.iter().enumerate() {
                        for (dx, &on) in row.iter().enumerate() {
                            let (yy, xx) = (y as isize + dy as isize - 2, x as isize + dx as isize - 2);
                            if on == 1 && yy >= 0 && xx >= 0 && (yy as usize) < h && (xx as usize) < w {
                                d = d.max(g[yy as usize * w + xx as usize]);
                            }
                        }
                    }
                    let i = y * w + x;
                    if d == 0 {
                        prop_assert_eq!(p[i], 0);
                    } else if g[i] == d {
                        prop_assert_eq!(p[i], 255);
                    }
                }
            }
        }

        #[test]
        fn gray_input_equals_equal_channel_rgb(w in 1usize..20, h in 1usize..20, seed in any::<u64>()) {
            let g: Vec<u8> = (0..w * h)
                .map(|i| ((i as u64 + seed).wrapping_mul(2862933555777941757) >> 40) as u8)
                .collect();
            let rgb: Vec<u8> = g.iter().flat_map(|&v| [v, v, v]).collect();
            let from_rgb = pencil_filter_frame(&FrameView::new(&rgb, w, h, PixelFormat::Rgb8).unwrap()).unwrap();
            let from_bgr = pencil_filter_frame(&FrameView::new(&rgb, w, h, PixelFormat::Bgr8).unwrap()).unwrap();
            let from_mono = pencil_filter_frame(&FrameView::new(&g, w, h, PixelFormat::Mono8).unwrap()).unwrap();
            prop_assert_eq!(&from_rgb, &from_mono);
            prop_assert_eq!(&from_bgr, &from_mono);
        }
    }

    #[test]
    fn ratio_is_exact_exhaustively() {
        for d in 0..=255u8 {
            for g in 0..=d {
                let expect = if d == 0 {
                    0
                } else {
                    (255 * g as u32 / d as u32) as u8
                };
                assert_eq!(pencil_ratio(g, d), expect, "g={g} d={d}");
            }
        }
    }
}

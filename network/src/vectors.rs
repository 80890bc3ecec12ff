//! Vectors of output channels, as the direct and Winograd kernels sum them.
//!
//! A kernel keeps a few pixels' worth of every output channel in registers, `N`
//! channels a vector. [`Arrays`] are plain arrays that the compiler vectorises: 8 lanes,
//! AVX2's width and two NEON registers. With AVX-512 the compiler vectorises the same
//! loops badly (it gathers across input channels instead of summing along the output
//! channels), so [`pulp::x86::V4`], pulp's proof that the CPU has AVX-512, does it with
//! 16 lanes explicitly. Each lane is one output channel, summed in the same order by
//! every implementation, so they agree bit for bit.

use std::marker::PhantomData;

use crate::kernels::max2;

/// How a multiply-add is done: fused where the CPU has it (x86-64 with FMA, aarch64),
/// otherwise a multiply and an add (a software `fma` would be many times slower).
pub(crate) trait MulAdd {
    fn mul_add(a: f32, b: f32, acc: f32) -> f32;
}

pub(crate) struct Fused;
impl MulAdd for Fused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, acc: f32) -> f32 {
        a.mul_add(b, acc)
    }
}

#[cfg_attr(target_arch = "aarch64", allow(dead_code))]
pub(crate) struct Separate;
impl MulAdd for Separate {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, acc: f32) -> f32 {
        acc + a * b
    }
}

/// Vectors of `N` lanes and the operations the kernels do on them. Slices given to
/// `load` and `store` hold at least `N` values; the first `N` are used.
pub(crate) trait Vectors: Copy {
    type V: Copy;
    const N: usize;
    fn zero(self) -> Self::V;
    fn load(self, from: &[f32]) -> Self::V;
    fn store(self, v: Self::V, to: &mut [f32]);
    /// `acc + a * w`, lane by lane.
    fn mul_add(self, acc: Self::V, a: f32, w: Self::V) -> Self::V;
    fn add(self, a: Self::V, b: Self::V) -> Self::V;
    fn sub(self, a: Self::V, b: Self::V) -> Self::V;
    /// `a` where `a > b`, else `b` ([`max2`]), lane by lane.
    fn max(self, a: Self::V, b: Self::V) -> Self::V;
}

/// Number of lanes of [`Arrays`].
pub(crate) const LANES: usize = 8;

/// 8-lane arrays, multiply-adds by `M`.
pub(crate) struct Arrays<M>(PhantomData<M>);

impl<M> Arrays<M> {
    pub(crate) fn new() -> Self {
        Self(PhantomData)
    }
}

impl<M> Clone for Arrays<M> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<M> Copy for Arrays<M> {}

impl<M: MulAdd> Vectors for Arrays<M> {
    type V = [f32; LANES];
    const N: usize = LANES;
    #[inline(always)]
    fn zero(self) -> Self::V {
        [0.0; LANES]
    }
    #[inline(always)]
    fn load(self, from: &[f32]) -> Self::V {
        std::array::from_fn(|l| from[l])
    }
    #[inline(always)]
    fn store(self, v: Self::V, to: &mut [f32]) {
        to[..LANES].copy_from_slice(&v);
    }
    #[inline(always)]
    fn mul_add(self, acc: Self::V, a: f32, w: Self::V) -> Self::V {
        std::array::from_fn(|l| M::mul_add(a, w[l], acc[l]))
    }
    #[inline(always)]
    fn add(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|l| a[l] + b[l])
    }
    #[inline(always)]
    fn sub(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|l| a[l] - b[l])
    }
    #[inline(always)]
    fn max(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|l| max2(a[l], b[l]))
    }
}

#[cfg(target_arch = "x86_64")]
impl Vectors for pulp::x86::V4 {
    type V = pulp::f32x16;
    const N: usize = 16;
    #[inline(always)]
    fn zero(self) -> Self::V {
        self.splat_f32x16(0.0)
    }
    #[inline(always)]
    fn load(self, from: &[f32]) -> Self::V {
        let lanes: [f32; 16] = std::array::from_fn(|l| from[l]);
        pulp::bytemuck::cast(lanes)
    }
    #[inline(always)]
    fn store(self, v: Self::V, to: &mut [f32]) {
        to[..16].copy_from_slice(&pulp::bytemuck::cast::<_, [f32; 16]>(v));
    }
    #[inline(always)]
    fn mul_add(self, acc: Self::V, a: f32, w: Self::V) -> Self::V {
        self.mul_add_f32x16(self.splat_f32x16(a), w, acc)
    }
    #[inline(always)]
    fn add(self, a: Self::V, b: Self::V) -> Self::V {
        self.add_f32x16(a, b)
    }
    #[inline(always)]
    fn sub(self, a: Self::V, b: Self::V) -> Self::V {
        self.sub_f32x16(a, b)
    }
    #[inline(always)]
    fn max(self, a: Self::V, b: Self::V) -> Self::V {
        // `maxps` returns its second operand unless the first is greater: `max2`.
        self.max_f32x16(a, b)
    }
}

/// The kernels this CPU runs, chosen once per process.
#[derive(Clone, Copy)]
pub(crate) enum Kernels {
    /// 16 lanes; `GATELIGHT_NO_AVX512` set keeps the 8-lane kernels on such a CPU (to
    /// measure or check them).
    #[cfg(target_arch = "x86_64")]
    Avx512(pulp::x86::V4),
    /// 8 lanes with FMA.
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "aarch64")]
    Neon,
    /// 8 lanes, a multiply then an add.
    #[cfg(not(target_arch = "aarch64"))]
    Scalar,
}

impl Kernels {
    pub(crate) fn get() -> Self {
        static CHOSEN: std::sync::OnceLock<Kernels> = std::sync::OnceLock::new();
        *CHOSEN.get_or_init(Self::detect)
    }

    fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::env::var_os("GATELIGHT_NO_AVX512").is_none()
                && let Some(simd) = pulp::x86::V4::try_new()
            {
                return Self::Avx512(simd);
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Self::Avx2;
            }
            Self::Scalar
        }
        #[cfg(target_arch = "aarch64")]
        {
            Self::Neon
        }
        #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
        {
            Self::Scalar
        }
    }

    fn name(self) -> &'static str {
        match self {
            #[cfg(target_arch = "x86_64")]
            Self::Avx512(_) => "avx512",
            #[cfg(target_arch = "x86_64")]
            Self::Avx2 => "avx2",
            #[cfg(target_arch = "aarch64")]
            Self::Neon => "neon",
            #[cfg(not(target_arch = "aarch64"))]
            Self::Scalar => "scalar",
        }
    }
}

/// Which vectors the direct and Winograd kernels run on this CPU: `avx512` (16 lanes),
/// `avx2` (8 lanes with FMA), `neon` (8 lanes) or `scalar` (8 lanes, multiply then add).
pub fn kernel_vectors() -> &'static str {
    Kernels::get().name()
}

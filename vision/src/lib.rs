//! gatelight-vision: from a camera frame to gates in the world, without machine learning.
//!
//! - [`pencil`]: the PencilNet pencil filter and the bilinear resize in front of it;
//! - [`camera`]: the Kannala–Brandt fisheye model, calibration files, extrinsics;
//! - [`labels`]: poses, gate poses and the labels a frame should carry;
//! - [`grid`]: the network's 3x4x5 output grid: encoding labels into it, decoding it into
//!   detections;
//! - [`map`]: back-projection of detections with the drone's pose, and the gate map;
//! - [`gate_fit`]: the gate's known outline fitted to the pencil image, a second range cue;
//! - [`detection_noise`]: seeded detection errors, to measure how the map degrades.
//!
//! The network itself (its definition, fast path, trainer and kernels) is
//! `gatelight-network`; nothing in this crate knows about processes or transport.

/// Defines a kernel that runs compiled for the widest vector unit this CPU has.
///
/// The kernels are plain loops that LLVM vectorises; compiling them once more under
/// `target_feature` lets the same source use AVX2 or AVX-512 where the CPU has them,
/// while the binary still runs on any x86-64 (and on aarch64, where NEON is the baseline).
/// No well-kept crate does just this without pulling in a proc-macro stack. Exported for
/// the network's kernels (`gatelight-network`), which use the same dispatch.
#[macro_export]
macro_rules! simd_kernel {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        // Kernels take flat buffers and sizes, by nature many.
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn kernel($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                fn wide($($arg: $ty),*) $(-> $ret)? { kernel($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                fn medium($($arg: $ty),*) $(-> $ret)? { kernel($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512bw") {
                    // SAFETY: the CPU has every feature `wide` is compiled for.
                    return unsafe { wide($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU has every feature `medium` is compiled for.
                    return unsafe { medium($($arg),*) };
                }
            }
            kernel($($arg),*)
        }
    };
}

pub mod camera;
pub mod detection_noise;
pub mod gate_fit;
pub mod grid;
pub mod labels;
pub mod map;
pub mod pencil;

//! A guard against a slowdown that faer's products leave behind on x86-64.
//!
//! faer's matrix products run AVX-512 (or AVX2) kernels and return with the upper halves of the
//! vector registers still in use. Code compiled for the baseline x86-64 target uses the older
//! SSE encoding, and every switch between the two encodings in that state costs tens of cycles:
//! measured on a Sapphire Rapids core, a log-softmax over a `(256, 4)` batch took 190 µs right
//! after the gate's forward pass instead of 7 µs, because every `exp` call switches twice.
//! `vzeroupper` ends that state.

/// Marks the upper halves of the vector registers as unused (`vzeroupper`) on x86-64 CPUs with
/// AVX; does nothing elsewhere. Call it after faer products and before scalar loops.
#[inline]
pub(crate) fn end_wide_vector_state() {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: `vzeroupper` exists on every CPU with AVX, checked just above. It zeroes
            // bits 128 and up of the vector registers; `clobber_abi("C")` tells the compiler
            // that every caller-saved register (all vector registers included) is clobbered, so
            // no live value is kept in one across this statement. It touches no memory.
            unsafe {
                std::arch::asm!(
                    "vzeroupper",
                    clobber_abi("C"),
                    options(nomem, nostack, preserves_flags)
                )
            };
        }
    }
}

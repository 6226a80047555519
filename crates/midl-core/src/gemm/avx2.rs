//! The AVX2 kernel: tiles of 16 rows (two ymm registers of 8 floats) by up to 6 columns, and
//! the register transposes that pack operands whose steps are contiguous.
//!
//! Six columns fill 12 of the 16 ymm registers with accumulators and leave two for the `lhs`
//! column and one for the broadcast, as BLIS's Haswell kernel does (its `6 × 16` tile, seen
//! from the other side: there the vectors run along the rows of the result).

use super::{pack_a, pick_width, run_with, Arch, Problem, Tile, View};

/// AVX2 with FMA.
pub(super) struct Avx2;

/// Vector registers per column of a tile.
const R: usize = 2;
/// Rows of a tile.
const MR: usize = 8 * R;
/// Columns of a tile as a rule.
const NR: usize = 6;

impl Arch for Avx2 {
    const MR: usize = MR;
    /// The packed `MC × KC` block of `lhs` (256 KiB) lives in a 512 KiB L2 with room for the
    /// `rhs` panels streaming through.
    const MC: usize = 256;
    /// The packed `KC × NC` block of `rhs` (2 MiB) lives in the shared L3.
    const NC: usize = 2048;
    const TRANSPOSE: usize = 8;

    /// 6 columns as a rule; where 6 would leave more than 4% of the columns as padding, the
    /// width of 6, 5 and 4 that pads least; a result narrower than 4 gets its own width.
    fn tile_width(n: usize) -> usize {
        pick_width(n, NR, &[6, 5, 4])
    }

    unsafe fn run_tiles(p: &Problem, threads: usize) {
        // SAFETY (each arm): passed on from the caller.
        unsafe {
            match Self::tile_width(p.n) {
                6 => run_with::<Self, 6>(p, threads),
                5 => run_with::<Self, 5>(p, threads),
                4 => run_with::<Self, 4>(p, threads),
                3 => run_with::<Self, 3>(p, threads),
                2 => run_with::<Self, 2>(p, threads),
                w => {
                    debug_assert_eq!(w, 1);
                    run_with::<Self, 1>(p, threads)
                }
            }
        }
    }

    unsafe fn pack_a(a: View, i0: usize, mc: usize, p0: usize, kc: usize, dst: *mut f32) {
        // SAFETY: passed on from the caller.
        unsafe { pack_a::<Self, MR>(a, i0, mc, p0, kc, dst) }
    }

    unsafe fn transpose_steps(
        from: *const f32,
        ls: isize,
        live: usize,
        width: usize,
        kc: usize,
        out: *mut f32,
        stride: usize,
    ) {
        // SAFETY: passed on from the caller, who checked AVX2 and FMA.
        unsafe { transpose_steps_avx2(from, ls, live, width, kc, out, stride) }
    }

    unsafe fn kernel<const N: usize>(kc: usize, a: *const f32, b: *const f32, tile: &Tile) {
        // SAFETY: passed on from the caller, who checked AVX2 and FMA.
        unsafe { kernel_avx2::<N>(kc, a, b, tile) }
    }
}

/// A mask of the first `n ≤ 8` lanes, for `maskload` and `maskstore`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn first_lanes(n: usize) -> core::arch::x86_64::__m256i {
    use core::arch::x86_64::*;
    _mm256_cmpgt_epi32(
        _mm256_set1_epi32(n as i32),
        _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
    )
}

/// [`Arch::transpose_steps`] in blocks of 8 steps: up to 8 lane vectors (masked loads, which
/// never touch the masked-out elements) transposed in registers, 24 shuffles per 64 elements.
///
/// # Safety
///
/// As for [`Arch::transpose_steps`] with `width ≤ 8`; the CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn transpose_steps_avx2(
    from: *const f32,
    ls: isize,
    live: usize,
    width: usize,
    kc: usize,
    out: *mut f32,
    stride: usize,
) {
    use core::arch::x86_64::*;
    let store = first_lanes(width);
    for p0 in (0..kc).step_by(8) {
        let steps = (kc - p0).min(8);
        let mask = first_lanes(steps);
        let mut r = [_mm256_setzero_ps(); 8];
        for (l, r) in r.iter_mut().enumerate().take(live) {
            // SAFETY: the masked-in elements are steps `p0..p0 + steps` of lane `l < live`.
            *r = unsafe { _mm256_maskload_ps(from.offset(l as isize * ls).add(p0), mask) };
        }
        let r = transpose8(r);
        for (p, r) in r.iter().enumerate().take(steps) {
            // SAFETY: step `p0 + p < kc` of `out`, its `width` first lanes.
            unsafe { _mm256_maskstore_ps(out.add((p0 + p) * stride), store, *r) };
        }
    }
}

/// The transpose of an 8 × 8 block held as 8 rows: row `j` of the result is column `j`.
///
/// Pairs of rows interleaved by element, then by pairs of elements (4 × 4 blocks transposed
/// within each 128-bit half), then the halves swapped into place.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn transpose8(r: [core::arch::x86_64::__m256; 8]) -> [core::arch::x86_64::__m256; 8] {
    use core::arch::x86_64::*;
    let mut t = [_mm256_setzero_ps(); 8];
    for i in 0..4 {
        t[2 * i] = _mm256_unpacklo_ps(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm256_unpackhi_ps(r[2 * i], r[2 * i + 1]);
    }
    // s[4g + c], half h: column 4h + c, rows 4g..4g + 4.
    let mut s = [_mm256_setzero_ps(); 8];
    for g in 0..2 {
        let (a, b, c, d) = (t[4 * g], t[4 * g + 1], t[4 * g + 2], t[4 * g + 3]);
        s[4 * g] = _mm256_shuffle_ps::<0x44>(a, c);
        s[4 * g + 1] = _mm256_shuffle_ps::<0xEE>(a, c);
        s[4 * g + 2] = _mm256_shuffle_ps::<0x44>(b, d);
        s[4 * g + 3] = _mm256_shuffle_ps::<0xEE>(b, d);
    }
    let mut out = [_mm256_setzero_ps(); 8];
    for c in 0..4 {
        out[c] = _mm256_permute2f128_ps::<0x20>(s[c], s[4 + c]);
        out[4 + c] = _mm256_permute2f128_ps::<0x31>(s[c], s[4 + c]);
    }
    out
}

/// [`Arch::kernel`] in `R·N` ymm accumulators (`R` registers of 8 floats per column): per
/// step, `R` loads of the `lhs` panel and `N ≤ 6` broadcasts of the `rhs` panel feed `R·N`
/// FMAs.
///
/// # Safety
///
/// As for [`Arch::kernel`]; the CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn kernel_avx2<const N: usize>(kc: usize, a: *const f32, b: *const f32, tile: &Tile) {
    use core::arch::x86_64::*;
    const { assert!(N <= NR) };
    // Start loading the result's tile now, so that it is in L1 when the sums are stored.
    for j in 0..tile.nr {
        for i in [0, tile.mr - 1] {
            let c = tile
                .c
                .wrapping_offset(i as isize * tile.rs + j as isize * tile.cs);
            _mm_prefetch::<_MM_HINT_T0>(c as *const i8);
        }
    }
    let mut acc = [[_mm256_setzero_ps(); R]; N];
    for p in 0..kc {
        // SAFETY: step `p < kc` of each panel is in bounds.
        unsafe {
            let ap = a.add(p * MR);
            let av: [__m256; R] = core::array::from_fn(|r| _mm256_loadu_ps(ap.add(8 * r)));
            let bp = b.add(p * N);
            for (j, acc) in acc.iter_mut().enumerate() {
                let bj = _mm256_broadcast_ss(&*bp.add(j));
                for (acc, &av) in acc.iter_mut().zip(&av) {
                    *acc = _mm256_fmadd_ps(av, bj, *acc);
                }
            }
        }
    }
    let alpha = _mm256_set1_ps(tile.alpha);
    if tile.rs == 1 {
        // Each column contiguous: whole registers where the tile has all its rows, masked
        // loads and stores (which touch only the rows of the tile) where it has fewer.
        let masks: [_; R] = core::array::from_fn(|r| {
            let rows = tile.mr.saturating_sub(8 * r).min(8);
            (rows, first_lanes(rows))
        });
        for (j, acc) in acc.iter().enumerate().take(tile.nr) {
            let col = tile.c.wrapping_offset(j as isize * tile.cs);
            for (r, (&acc, &(rows, mask))) in acc.iter().zip(&masks).enumerate() {
                let at = col.wrapping_add(8 * r);
                // SAFETY: the rows written (and read) are rows of the tile, valid floats.
                unsafe {
                    if rows == 8 {
                        let out = if tile.accumulate {
                            _mm256_fmadd_ps(acc, alpha, _mm256_loadu_ps(at))
                        } else {
                            _mm256_mul_ps(acc, alpha)
                        };
                        _mm256_storeu_ps(at, out);
                    } else if rows > 0 {
                        let out = if tile.accumulate {
                            _mm256_fmadd_ps(acc, alpha, _mm256_maskload_ps(at, mask))
                        } else {
                            _mm256_mul_ps(acc, alpha)
                        };
                        _mm256_maskstore_ps(at, mask, out);
                    }
                }
            }
        }
        return;
    }
    // A strided result (or one stored row by row, from a transposed problem): through a
    // buffer, element by element, with the same arithmetic as above (one rounding of `acc·α`,
    // then one of the fused add).
    let mut buf = [[0.0f32; MR]; NR];
    for (col, acc) in buf.iter_mut().zip(&acc) {
        for (r, &acc) in acc.iter().enumerate() {
            // SAFETY: `col` has room for `R` registers.
            unsafe { _mm256_storeu_ps(col.as_mut_ptr().add(8 * r), acc) };
        }
    }
    for (j, col) in buf.iter().enumerate().take(tile.nr) {
        for (i, &v) in col.iter().enumerate().take(tile.mr) {
            // SAFETY: `(i, j)` is within the tile's valid `mr × nr` elements.
            unsafe {
                let c = tile.c.offset(i as isize * tile.rs + j as isize * tile.cs);
                *c = if tile.accumulate {
                    v.mul_add(tile.alpha, *c)
                } else {
                    v * tile.alpha
                };
            }
        }
    }
}

/// Never called: AVX2 exists on x86-64 only.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn transpose_steps_avx2(
    _: *const f32,
    _: isize,
    _: usize,
    _: usize,
    _: usize,
    _: *mut f32,
    _: usize,
) {
    unreachable!("AVX2 exists on x86-64 only")
}

/// Never called: AVX2 exists on x86-64 only.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn kernel_avx2<const N: usize>(_: usize, _: *const f32, _: *const f32, _: &Tile) {
    unreachable!("AVX2 exists on x86-64 only")
}

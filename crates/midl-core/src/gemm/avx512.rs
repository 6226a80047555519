//! The AVX-512 kernel: tiles of 32 rows (two zmm registers of 16 floats) by 8 to 14 columns
//! (12 as a rule, [`Avx512::tile_width`]), and the register transposes that pack operands whose
//! steps are contiguous.

use super::{pack_a, pick_width, run_with, Arch, Problem, Tile, View};

/// AVX-512F (with the AVX2 and FMA every such CPU has).
pub(super) struct Avx512;

/// Rows of a tile: two zmm registers of 16 floats.
const MR: usize = 32;
/// Columns of a tile as a rule: `2·NR = 24` accumulators, plus two registers for the `lhs`
/// column and one broadcast, out of the 32 zmm registers.
const NR: usize = 12;
/// The widest tile: 28 accumulators.
const NR_MAX: usize = 14;

impl Arch for Avx512 {
    const MR: usize = MR;
    /// The packed `MC × KC` block of `lhs` (640 KiB) lives in the 2 MiB L2; 640 keeps a
    /// planning batch of 537 rows in one block.
    const MC: usize = 640;
    /// The packed `KC × NC` block of `rhs` (2 MiB) lives in L2 and the shared L3.
    const NC: usize = 2048;
    const TRANSPOSE: usize = 16;

    /// 12 columns as a rule; where 12 would leave more than 4% of the columns as padding, the
    /// width of 14, 12, 10 and 8 that pads least; a result narrower than 8 gets its own width.
    fn tile_width(n: usize) -> usize {
        pick_width(n, NR, &[14, 12, 10, 8])
    }

    unsafe fn run_tiles(p: &Problem, threads: usize) {
        // SAFETY (each arm): passed on from the caller.
        unsafe {
            match Self::tile_width(p.n) {
                14 => run_with::<Self, 14>(p, threads),
                12 => run_with::<Self, 12>(p, threads),
                10 => run_with::<Self, 10>(p, threads),
                8 => run_with::<Self, 8>(p, threads),
                7 => run_with::<Self, 7>(p, threads),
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
        // SAFETY: passed on from the caller, who checked AVX-512F.
        unsafe { transpose_steps_avx512(from, ls, live, width, kc, out, stride) }
    }

    unsafe fn kernel<const N: usize>(kc: usize, a: *const f32, b: *const f32, tile: &Tile) {
        // SAFETY: passed on from the caller, who checked AVX-512F.
        unsafe { kernel_avx512::<N>(kc, a, b, tile) }
    }
}

/// For `p < kc` and `l < width ≤ 16`: `out[p·stride + l] = from[l·ls + p]` for the `live`
/// first lanes, zero for the others.
///
/// Each block of 16 steps is read as up to 16 lane vectors (masked loads, which never touch
/// the masked-out elements) and transposed in registers, 64 shuffles per 256 elements: about
/// four times the rate of one gather per step.
///
/// # Safety
///
/// Every `from[l·ls + p]` with `l < live`, `p < kc` is valid, `out[p·stride + l]` writable for
/// `l < width`; the CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transpose_steps_avx512(
    from: *const f32,
    ls: isize,
    live: usize,
    width: usize,
    kc: usize,
    out: *mut f32,
    stride: usize,
) {
    use core::arch::x86_64::*;
    let lanes = |n: usize| ((1u32 << n) - 1) as __mmask16;
    let store = lanes(width);
    for p0 in (0..kc).step_by(16) {
        let steps = (kc - p0).min(16);
        let mask = lanes(steps);
        let mut r = [_mm512_setzero_ps(); 16];
        for (l, r) in r.iter_mut().enumerate().take(live) {
            // SAFETY: the masked-in elements are steps `p0..p0 + steps` of lane `l < live`.
            *r = unsafe { _mm512_maskz_loadu_ps(mask, from.offset(l as isize * ls).add(p0)) };
        }
        let r = transpose16(r);
        for (p, r) in r.iter().enumerate().take(steps) {
            // SAFETY: step `p0 + p < kc` of `out`, its `width` first lanes.
            unsafe { _mm512_mask_storeu_ps(out.add((p0 + p) * stride), store, *r) };
        }
    }
}

/// The transpose of a 16 × 16 block held as 16 rows: row `j` of the result is column `j`.
///
/// Four rounds of 16 shuffles: pairs of rows interleaved by element, then by pairs of
/// elements, which leaves 4 × 4 blocks transposed within each 128-bit quarter; then two rounds
/// of quarter shuffles put the quarters in place.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn transpose16(r: [core::arch::x86_64::__m512; 16]) -> [core::arch::x86_64::__m512; 16] {
    use core::arch::x86_64::*;
    let mut t = [_mm512_setzero_ps(); 16];
    for i in 0..8 {
        t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
    }
    // u[4g + c], quarter q: column 4q + c, rows 4g..4g + 4.
    let mut u = [_mm512_setzero_ps(); 16];
    let (pd, ps) = (_mm512_castps_pd, _mm512_castpd_ps);
    for g in 0..4 {
        let (a, b, c, d) = (t[4 * g], t[4 * g + 1], t[4 * g + 2], t[4 * g + 3]);
        u[4 * g] = ps(_mm512_unpacklo_pd(pd(a), pd(c)));
        u[4 * g + 1] = ps(_mm512_unpackhi_pd(pd(a), pd(c)));
        u[4 * g + 2] = ps(_mm512_unpacklo_pd(pd(b), pd(d)));
        u[4 * g + 3] = ps(_mm512_unpackhi_pd(pd(b), pd(d)));
    }
    let mut out = [_mm512_setzero_ps(); 16];
    for c in 0..4 {
        // Quarters 0 and 2 (v), 1 and 3 (w) of the row groups 0–1 and 2–3.
        let v = _mm512_shuffle_f32x4::<0x88>(u[c], u[4 + c]);
        let w = _mm512_shuffle_f32x4::<0xDD>(u[c], u[4 + c]);
        let v2 = _mm512_shuffle_f32x4::<0x88>(u[8 + c], u[12 + c]);
        let w2 = _mm512_shuffle_f32x4::<0xDD>(u[8 + c], u[12 + c]);
        out[c] = _mm512_shuffle_f32x4::<0x88>(v, v2);
        out[8 + c] = _mm512_shuffle_f32x4::<0xDD>(v, v2);
        out[4 + c] = _mm512_shuffle_f32x4::<0x88>(w, w2);
        out[12 + c] = _mm512_shuffle_f32x4::<0xDD>(w, w2);
    }
    out
}

/// Never called: AVX-512 exists on x86-64 only.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn transpose_steps_avx512(
    _: *const f32,
    _: isize,
    _: usize,
    _: usize,
    _: usize,
    _: *mut f32,
    _: usize,
) {
    unreachable!("AVX-512 exists on x86-64 only")
}

/// [`Arch::kernel`] in `2·N` zmm accumulators (two of 16 floats per column): per step, two
/// loads of the `lhs` panel and `N ≤ 14` broadcasts of the `rhs` panel feed `2·N` FMAs.
///
/// # Safety
///
/// As for [`Arch::kernel`]; the CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn kernel_avx512<const N: usize>(kc: usize, a: *const f32, b: *const f32, tile: &Tile) {
    use core::arch::x86_64::*;
    const { assert!(N <= NR_MAX) };
    // Start loading the result's tile now, so that it is in L1 when the sums are stored.
    for j in 0..tile.nr {
        for i in [0, tile.mr - 1] {
            let c = tile
                .c
                .wrapping_offset(i as isize * tile.rs + j as isize * tile.cs);
            _mm_prefetch::<_MM_HINT_T0>(c as *const i8);
        }
    }
    let mut acc = [[_mm512_setzero_ps(); 2]; N];
    for p in 0..kc {
        // SAFETY: step `p < kc` of each panel is in bounds.
        unsafe {
            let ap = a.add(p * MR);
            let a0 = _mm512_loadu_ps(ap);
            let a1 = _mm512_loadu_ps(ap.add(16));
            let bp = b.add(p * N);
            for (j, acc) in acc.iter_mut().enumerate() {
                let bj = _mm512_set1_ps(*bp.add(j));
                acc[0] = _mm512_fmadd_ps(a0, bj, acc[0]);
                acc[1] = _mm512_fmadd_ps(a1, bj, acc[1]);
            }
        }
    }
    let alpha = _mm512_set1_ps(tile.alpha);
    if tile.rs == 1 && tile.mr == MR {
        for (j, acc) in acc.iter().enumerate().take(tile.nr) {
            // SAFETY: column `j` of the tile is `MR` contiguous valid floats.
            unsafe {
                let col = tile.c.offset(j as isize * tile.cs);
                let (lo, hi) = if tile.accumulate {
                    (
                        _mm512_fmadd_ps(acc[0], alpha, _mm512_loadu_ps(col)),
                        _mm512_fmadd_ps(acc[1], alpha, _mm512_loadu_ps(col.add(16))),
                    )
                } else {
                    (_mm512_mul_ps(acc[0], alpha), _mm512_mul_ps(acc[1], alpha))
                };
                _mm512_storeu_ps(col, lo);
                _mm512_storeu_ps(col.add(16), hi);
            }
        }
        return;
    }
    if tile.rs == 1 {
        // Fewer rows than a tile, each column contiguous: masked loads and stores, which touch
        // only the rows of the tile.
        let mask = |n: usize| ((1u32 << n.min(16)) - 1) as __mmask16;
        let masks = [mask(tile.mr), mask(tile.mr.saturating_sub(16))];
        for (j, acc) in acc.iter().enumerate().take(tile.nr) {
            let col = tile.c.wrapping_offset(j as isize * tile.cs);
            for (h, (&acc, &m)) in acc.iter().zip(&masks).enumerate() {
                if m == 0 {
                    continue;
                }
                let at = col.wrapping_add(16 * h);
                // SAFETY: the masked-in rows are rows of the tile, valid floats.
                unsafe {
                    let out = if tile.accumulate {
                        _mm512_fmadd_ps(acc, alpha, _mm512_maskz_loadu_ps(m, at))
                    } else {
                        _mm512_mul_ps(acc, alpha)
                    };
                    _mm512_mask_storeu_ps(at, m, out);
                }
            }
        }
        return;
    }
    // A partial tile or a strided result: through a buffer, element by element, with the same
    // arithmetic as above (one rounding of `acc·α`, then one of the fused add).
    let mut buf = [0.0f32; MR * NR_MAX];
    for (j, acc) in acc.iter().enumerate() {
        // SAFETY: `buf` has room for column `j`.
        unsafe {
            _mm512_storeu_ps(buf.as_mut_ptr().add(j * MR), acc[0]);
            _mm512_storeu_ps(buf.as_mut_ptr().add(j * MR + 16), acc[1]);
        }
    }
    if tile.cs == 1 {
        // Rows contiguous (a transposed problem): gather each row of the tile from `buf`.
        let idx = _mm512_mullo_epi32(
            _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
            _mm512_set1_epi32(MR as i32),
        );
        let mask = ((1u32 << tile.nr) - 1) as __mmask16;
        for i in 0..tile.mr {
            // SAFETY: the gather reads `buf[j·MR + i]` for `j < nr ≤ 14`; the row's `nr`
            // elements are valid.
            unsafe {
                let v = _mm512_mask_i32gather_ps::<4>(
                    _mm512_setzero_ps(),
                    mask,
                    idx,
                    buf.as_ptr().add(i),
                );
                let row = tile.c.offset(i as isize * tile.rs);
                let out = if tile.accumulate {
                    _mm512_fmadd_ps(v, alpha, _mm512_maskz_loadu_ps(mask, row))
                } else {
                    _mm512_mul_ps(v, alpha)
                };
                _mm512_mask_storeu_ps(row, mask, out);
            }
        }
        return;
    }
    for j in 0..tile.nr {
        for i in 0..tile.mr {
            let v = buf[j * MR + i];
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

/// Never called: AVX-512 exists on x86-64 only.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn kernel_avx512<const N: usize>(_: usize, _: *const f32, _: *const f32, _: &Tile) {
    unreachable!("the AVX-512 kernel exists on x86-64 only")
}

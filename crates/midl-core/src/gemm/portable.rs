//! The portable kernel: the loop nest of the vector kernels in plain Rust, each element's sum
//! a chain of `f32::mul_add` in the same order, so that it gives their bits on any CPU. Tiles
//! of 16 rows by up to 6 columns, which a compiler can keep in vector registers where the
//! target has fused multiply-adds (aarch64, or x86-64 built with FMA); elsewhere each
//! `mul_add` is a call to the C library's `fmaf`, exact but slow.

use super::{pack_a, pick_width, run_with, Arch, Problem, Tile, View};

/// Any CPU.
pub(super) struct Portable;

/// Rows of a tile.
const MR: usize = 16;
/// Columns of a tile as a rule.
const NR: usize = 6;

impl Arch for Portable {
    const MR: usize = MR;
    const MC: usize = 256;
    const NC: usize = 2048;
    const TRANSPOSE: usize = 8;

    /// As the AVX2 kernel's: 6 columns as a rule, else the width of 6, 5 and 4 that pads
    /// least; a result narrower than 4 gets its own width.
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
        // Lane by lane: each lane's steps are read in order, once.
        for l in 0..width {
            for p in 0..kc {
                // SAFETY: `(l, p)` is valid for `l < live`; `out[p·stride + l]` for `l < width`.
                unsafe {
                    *out.add(p * stride + l) = if l < live {
                        *from.offset(l as isize * ls).add(p)
                    } else {
                        0.0
                    };
                }
            }
        }
    }

    unsafe fn kernel<const N: usize>(kc: usize, a: *const f32, b: *const f32, tile: &Tile) {
        let mut acc = [[0.0f32; MR]; N];
        for p in 0..kc {
            // SAFETY: step `p < kc` of each panel is in bounds.
            let (ap, bp) = unsafe {
                (
                    &*(a.add(p * MR) as *const [f32; MR]),
                    &*(b.add(p * N) as *const [f32; N]),
                )
            };
            for (acc, &bj) in acc.iter_mut().zip(bp) {
                for (acc, &ai) in acc.iter_mut().zip(ap) {
                    *acc = ai.mul_add(bj, *acc);
                }
            }
        }
        for (j, col) in acc.iter().enumerate().take(tile.nr) {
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
}

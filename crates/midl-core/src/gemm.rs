//! Matrix products: `dst = α·lhs·rhs` or `dst += α·lhs·rhs`, faer's [`matmul`] with an
//! AVX-512 `f32` kernel of midl's own behind it.
//!
//! [`matmul`] takes faer's arguments and means what faer's does, for any strides (transposed
//! and reversed views included). In `f32`, on a CPU with AVX-512F, for products big enough to
//! pay off ([`uses_own_kernel`]), it runs the kernel below; otherwise (`f64`, no AVX-512, small
//! products, and on one thread products of column-major matrices, where faer is as fast) it
//! calls faer unchanged.
//!
//! # The kernel
//!
//! The design is BLIS's (Van Zee and van de Geijn, "BLIS: A Framework for Rapidly
//! Instantiating BLAS Functionality", ACM TOMS 41(3), 2015; the loop nest of their Fig. 2 and
//! the blocking analysis of Low et al., "Analytical Modeling Is Enough for High-Performance
//! BLIS", ACM TOMS 43(2), 2016):
//!
//! - the product is cut into `NC` columns of the result, `KC` steps of the inner dimension and
//!   `MC` rows, all three in blocks of nearly equal size; each `KC × NC` block of `rhs` is
//!   copied ("packed") into panels of `NR` columns ([`NR`] = 12 as a rule, see
//!   [`tile_width`]) stored row by row, each `MC × KC` block of `lhs` into panels of [`MR`]
//!   rows stored column by column, zero-padded to whole panels;
//! - a microkernel multiplies one `MR × KC` panel by one `KC × NR` panel in `2·NR` zmm
//!   accumulators (two registers of 16 floats per column): per step of `k`, two loads of the
//!   `lhs` panel and `NR` broadcasts of the `rhs` panel feed `2·NR` FMAs;
//! - `KC` is chosen so that one `rhs` panel (`KC·NR` floats) stays in L1 while the `lhs`
//!   panels stream from L2, where the packed `MC × KC` block lives;
//! - a result stored row by row is computed as `dstᵀ = rhsᵀ·lhsᵀ`, and so is a column-major
//!   one whose tiles would pad much less that way (50 rows).
//!
//! # Threads and reproducibility
//!
//! On an [`Exec`] of `n` threads, the calling thread and `n − 1` persistent worker threads of
//! this module (started on first use; between products they spin for 50 µs, then sleep on a
//! condition variable) run the loop nest together: for each block, the threads pack the
//! panels into the calling thread's buffers, and after a barrier compute the block's tiles
//! (whole panels of the result's columns, or of its rows when it has few columns), so that each
//! operand is packed once, as on one thread. Each thread starts on its own share of the panels
//! and then takes what the others have not begun, so a thread slowed down by another process
//! on its core delays the barrier by one panel, not by half the work. When the pool is busy (a
//! product inside a parallel element-wise pass), the parts run one after another instead,
//! each packing its own operands. The packing buffers are thread-local and grow to the
//! largest product seen, so a call allocates nothing after the first of its size.
//!
//! The products [`matmul`] hands to faer run on these threads too, never on faer's own
//! (rayon's) pool: with more than one thread, `dst` is cut into column (or row) ranges, each
//! computed by faer on one thread. Two pools on the same cores would each spin while the
//! other computes.
//!
//! [`matmul`] picks its route (faer or this kernel) from the shapes and layouts alone; with
//! one thread both are deterministic: the same inputs give the same bits on every call. On this kernel, every element of the result is summed in the same order whatever the
//! thread count and the layouts (the `k` loop runs upwards in `KC` blocks that depend on `k`
//! alone, one FMA chain per block, each block added to the result in turn): the same bits
//! with any number of threads and any strides. The results differ from faer's only by
//! rounding.
//!
//! # Toolchain
//!
//! The AVX-512 intrinsics of `core::arch` are stable since Rust 1.89, the workspace's
//! `rust-version`.

use core::any::TypeId;
use std::cell::{Cell, RefCell};
use std::sync::atomic::{AtomicU32, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, TryLockError};
use std::time::{Duration, Instant};

use faer::{Accum, MatMut, MatRef, Par};

use crate::{Exec, Float};

/// Rows of a microkernel tile: two zmm registers of 16 floats.
pub const MR: usize = 32;
/// Columns of a microkernel tile, as a rule: `2·NR = 24` accumulators, plus two registers for
/// the `lhs` column and one broadcast, out of the 32 zmm registers. Where 12 columns would
/// leave more than 4% of the result's columns as padding, the tile is 14, 10 or 8 columns wide
/// instead, whichever pads least ([`tile_width`]): `n = 50` takes 10, `n = 56` takes 14.
pub const NR: usize = 12;
/// The widest tile: 28 accumulators.
const NR_MAX: usize = 14;
/// Inner-dimension block: one `rhs` panel (`KC·NR` floats, 12 KiB) stays in the 48 KiB L1
/// next to the streamed `lhs` panels (`KC·MR` floats, 32 KiB each).
const KC: usize = 256;
/// Row block: the packed `MC × KC` block of `lhs` (640 KiB) lives in the 2 MiB L2; 640 keeps
/// a planning batch of 537 rows in one block.
const MC: usize = 640;
/// Column block: the packed `KC × NC` block of `rhs` (2 MiB) lives in L2 and the shared L3.
const NC: usize = 2048;

/// Fewest multiply-adds (`m·k·n`) for which the own kernel is used: below it faer's small
/// kernels, which skip packing, are as fast or faster.
const MIN_WORK: usize = 64 * 64 * 64;
/// Fewest multiply-adds per thread before a product is split over threads: waking a worker
/// costs some microseconds.
const MIN_WORK_PER_THREAD: usize = 1 << 22;

/// `dst = α·lhs·rhs` with [`Accum::Replace`], `dst += α·lhs·rhs` with [`Accum::Add`], as faer's
/// `faer::linalg::matmul::matmul`: `lhs (m, k)`, `rhs (k, n)`, `dst (m, n)`, any strides.
///
/// Uses the AVX-512 kernel of this module where [`uses_own_kernel`] says so, faer otherwise;
/// faer also on one thread where all three matrices are column-major (unit row stride), the
/// layout where faer's kernel is as fast there.
/// With `Accum::Replace`, `dst` is only written (NaN there does not leak into the result).
///
/// # Panics
///
/// If the shapes do not match.
#[track_caller]
pub fn matmul<T: Float>(
    dst: MatMut<'_, T>,
    accum: Accum,
    lhs: MatRef<'_, T>,
    rhs: MatRef<'_, T>,
    alpha: T,
    exec: Exec,
) {
    let (m, k, n) = (lhs.nrows(), lhs.ncols(), rhs.ncols());
    assert!(
        rhs.nrows() == k && dst.nrows() == m && dst.ncols() == n,
        "matmul: shapes do not match (dst {}x{}, lhs {m}x{k}, rhs {}x{n})",
        dst.nrows(),
        dst.ncols(),
        rhs.nrows()
    );
    let threads = exec.threads();
    // On one thread, with every operand column-major, faer's kernel is as fast or faster
    // (measured side by side: equal at 512 × 1024 × 1024, up to 1.5× faster at
    // 128 × 1024 × 1024, where packing the right operand weighs most). On more threads this
    // kernel is faster, as its threads share the packed blocks where faer's parts each pack
    // their own (two threads, the whole change against faer's split in alternating rounds:
    // 0.77× and 0.96× the time at 512 × 1024 × 1024 in two measurements of 6 and 8 rounds).
    let faer_is_as_fast =
        threads == 1 && lhs.row_stride() == 1 && rhs.row_stride() == 1 && dst.row_stride() == 1;
    if faer_is_as_fast || !uses_own_kernel::<T>(m, k, n) {
        faer_on_own_threads(dst, accum, lhs, rhs, alpha, threads);
        return;
    }
    let view = |x: MatRef<'_, T>| View {
        ptr: x.as_ptr() as *const f32,
        rs: x.row_stride(),
        cs: x.col_stride(),
    };
    let out = ViewMut {
        ptr: dst.as_ptr_mut() as *mut f32,
        rs: dst.row_stride(),
        cs: dst.col_stride(),
    };
    let problem = Problem {
        m,
        n,
        k,
        a: view(lhs),
        b: view(rhs),
        c: out,
        alpha: alpha.to_f64() as f32,
        accumulate: matches!(accum, Accum::Add),
    };
    // The microkernel writes whole columns of a tile fastest: give it a column-major result,
    // computing `dstᵀ = rhsᵀ·lhsᵀ` when `dst` is stored row by row. A column-major result is
    // transposed too where that pads the tiles much less (`m = 50` rows pad to 64, `n = 50`
    // columns fit five tiles of 10); its tiles are then stored row by row.
    let row_major = problem.c.rs != 1 && problem.c.cs == 1;
    let pads_less = problem.c.rs == 1
        && padded_area(problem.n, problem.m) * 10 < padded_area(problem.m, problem.n) * 9;
    let problem = if row_major || pads_less {
        problem.transposed()
    } else {
        problem
    };
    // SAFETY: `T` is `f32` (checked by `uses_own_kernel`), so the views' pointers and strides
    // describe valid `f32` matrices of the shapes in `problem`, borrowed (and `dst` borrowed
    // mutably) for this call; the CPU has AVX-512F, also checked there.
    unsafe { run(&problem, threads) };
}

/// faer's product on one thread, or, for a product big enough to split, on the threads of this
/// module: `dst`'s columns (or rows, when it has fewer columns than rows) cut into `threads`
/// ranges, each computed by faer on one thread.
///
/// faer's own parallelism runs on rayon's pool; next to this module's workers that would be
/// two pools spinning for the same cores, each slowing the other's products (measured: faer's
/// threads busy-waiting while this module's computed, with two threads on two cores). Each
/// element is computed by one faer call on one thread, so a given thread count gives the same
/// bits on every call.
fn faer_on_own_threads<T: Float>(
    dst: MatMut<'_, T>,
    accum: Accum,
    lhs: MatRef<'_, T>,
    rhs: MatRef<'_, T>,
    alpha: T,
    threads: usize,
) {
    let (m, k, n) = (lhs.nrows(), lhs.ncols(), rhs.ncols());
    let by_cols = n >= m;
    let len = if by_cols { n } else { m };
    let threads = threads
        .min(len / 8)
        .min((m * k * n / MIN_WORK_PER_THREAD).max(1))
        .max(1);
    if threads == 1 {
        faer::linalg::matmul::matmul(dst, accum, lhs, rhs, alpha, Par::Seq);
        return;
    }
    /// The three matrices as raw parts, so that the threads can cut them.
    struct Parts<T> {
        dst: (*mut T, isize, isize),
        lhs: (*const T, isize, isize),
        rhs: (*const T, isize, isize),
    }
    // SAFETY: shared only by the threads of one `parallel` call below, which write disjoint
    // ranges of `dst` and read `lhs` and `rhs`; `parallel` returns when all are done, while
    // the borrows this function holds are still alive.
    unsafe impl<T> Sync for Parts<T> {}
    let parts = Parts {
        dst: (dst.as_ptr_mut(), dst.row_stride(), dst.col_stride()),
        lhs: (lhs.as_ptr(), lhs.row_stride(), lhs.col_stride()),
        rhs: (rhs.as_ptr(), rhs.row_stride(), rhs.col_stride()),
    };
    let part = |t: usize| {
        let (lo, hi) = (len * t / threads, len * (t + 1) / threads);
        let p = &parts;
        let (d, l, r) = (p.dst, p.lhs, p.rhs);
        // SAFETY: rows (or columns) `lo..hi` of `dst` and the operands' matching parts lie
        // within the matrices borrowed by this call; no two threads get the same range.
        unsafe {
            let (d, l, r) = if by_cols {
                (
                    MatMut::from_raw_parts_mut(
                        d.0.wrapping_offset(lo as isize * d.2),
                        m,
                        hi - lo,
                        d.1,
                        d.2,
                    ),
                    MatRef::from_raw_parts(l.0, m, k, l.1, l.2),
                    MatRef::from_raw_parts(
                        r.0.wrapping_offset(lo as isize * r.2),
                        k,
                        hi - lo,
                        r.1,
                        r.2,
                    ),
                )
            } else {
                (
                    MatMut::from_raw_parts_mut(
                        d.0.wrapping_offset(lo as isize * d.1),
                        hi - lo,
                        n,
                        d.1,
                        d.2,
                    ),
                    MatRef::from_raw_parts(
                        l.0.wrapping_offset(lo as isize * l.1),
                        hi - lo,
                        k,
                        l.1,
                        l.2,
                    ),
                    MatRef::from_raw_parts(r.0, k, n, r.1, r.2),
                )
            };
            faer::linalg::matmul::matmul(d, accum, l, r, alpha, Par::Seq);
        }
    };
    parallel(threads, &part);
}

/// The number of result elements the tiles of an `m × n` result cover, padding included.
fn padded_area(m: usize, n: usize) -> usize {
    let w = tile_width(n);
    m.div_ceil(MR) * MR * n.div_ceil(w) * w
}

/// Whether [`matmul`] runs its own kernel for a `(m, k) · (k, n)` product of `T`: `T` is
/// `f32`, the CPU has AVX-512F and the product has at least `64³` multiply-adds, with no
/// dimension below 8 (there faer's small-matrix kernels win).
pub fn uses_own_kernel<T: 'static>(m: usize, k: usize, n: usize) -> bool {
    TypeId::of::<T>() == TypeId::of::<f32>()
        && m >= 8
        && n >= 8
        && k >= 8
        && m.saturating_mul(k).saturating_mul(n) >= MIN_WORK
        && has_avx512()
}

/// Whether the CPU has AVX-512F (detected once by the standard library, then cached).
fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

// -------------------------------------------------------------------- problem description

/// A read-only `f32` matrix: element `(i, j)` at `ptr + i·rs + j·cs`.
#[derive(Clone, Copy, Debug)]
struct View {
    ptr: *const f32,
    rs: isize,
    cs: isize,
}

/// A writable `f32` matrix, as [`View`].
#[derive(Clone, Copy, Debug)]
struct ViewMut {
    ptr: *mut f32,
    rs: isize,
    cs: isize,
}

/// `c (+)= α·a·b` with `a (m, k)`, `b (k, n)`, `c (m, n)`.
#[derive(Clone, Copy, Debug)]
struct Problem {
    m: usize,
    n: usize,
    k: usize,
    a: View,
    b: View,
    c: ViewMut,
    alpha: f32,
    /// `c += ..` rather than `c = ..`.
    accumulate: bool,
}

// SAFETY: a `Problem` is only shared between the threads of one `run`, which write disjoint
// ranges of `c` and only read `a` and `b`; `run` returns after every thread is done.
unsafe impl Send for Problem {}
// SAFETY: as above.
unsafe impl Sync for Problem {}

impl Problem {
    /// The same product as `cᵀ = bᵀ·aᵀ`.
    fn transposed(self) -> Self {
        let t = |v: View| View {
            ptr: v.ptr,
            rs: v.cs,
            cs: v.rs,
        };
        Problem {
            m: self.n,
            n: self.m,
            k: self.k,
            a: t(self.b),
            b: t(self.a),
            c: ViewMut {
                ptr: self.c.ptr,
                rs: self.c.cs,
                cs: self.c.rs,
            },
            ..self
        }
    }

    /// The sub-product of rows `i0..i0 + m` and columns `j0..j0 + n` of `c`.
    fn block(&self, i0: usize, m: usize, j0: usize, n: usize) -> Self {
        let (i0, j0) = (i0 as isize, j0 as isize);
        Problem {
            m,
            n,
            // `wrapping_offset`: the pointers are only dereferenced within the matrices.
            a: View {
                ptr: self.a.ptr.wrapping_offset(i0 * self.a.rs),
                ..self.a
            },
            b: View {
                ptr: self.b.ptr.wrapping_offset(j0 * self.b.cs),
                ..self.b
            },
            c: ViewMut {
                ptr: self.c.ptr.wrapping_offset(i0 * self.c.rs + j0 * self.c.cs),
                ..self.c
            },
            ..*self
        }
    }
}

// -------------------------------------------------------------------- threads

/// Splits `p` over `threads` threads (fewer when the product is small) and computes it.
///
/// # Safety
///
/// `p` describes valid matrices (with `c` writable and not overlapping `a` or `b`) and the CPU
/// has AVX-512F.
unsafe fn run(p: &Problem, threads: usize) {
    // SAFETY (all four): passed on from the caller.
    match tile_width(p.n) {
        14 => unsafe { run_with::<14>(p, threads) },
        10 => unsafe { run_with::<10>(p, threads) },
        8 => unsafe { run_with::<8>(p, threads) },
        _ => unsafe { run_with::<NR>(p, threads) },
    }
}

/// The tile width for a result of `n` columns: [`NR`], unless its last panel would leave more
/// than 4% of the columns as padding; then the width of 14, 10 and 8 that pads least (the
/// wider one on a tie).
pub fn tile_width(n: usize) -> usize {
    let padded = |w: usize| n.div_ceil(w) * w;
    if (padded(NR) - n) * 25 <= n {
        return NR;
    }
    [14, NR, 10, 8]
        .into_iter()
        .min_by_key(|&w| padded(w))
        .expect("four widths")
}

/// [`run`] with tiles of `N` columns.
///
/// # Safety
///
/// As for [`run`].
unsafe fn run_with<const N: usize>(p: &Problem, threads: usize) {
    let work = p.m * p.n * p.k;
    let by_cols = p.n >= p.m;
    let (len, unit) = if by_cols { (p.n, N) } else { (p.m, MR) };
    let units = len.div_ceil(unit);
    let threads = threads
        .min(units)
        .min((work / MIN_WORK_PER_THREAD).max(1))
        .max(1);
    if threads == 1 {
        // SAFETY: passed on from the caller.
        unsafe { sequential::<N>(p) };
        return;
    }
    // SAFETY: passed on from the caller.
    if unsafe { together::<N>(p, threads, by_cols) } {
        return;
    }
    // The pool is busy (a product inside a parallel pass) or short of workers, or there are
    // more threads than `Shares` hands work to (`MAX_SHARES`): the threads
    // that run may run one after another, so each part packs its own operands. Thread `t`
    // takes units `units·t/threads .. units·(t+1)/threads`.
    let part = |t: usize| {
        let lo = (units * t / threads * unit).min(len);
        let hi = (units * (t + 1) / threads * unit).min(len);
        let sub = if by_cols {
            p.block(0, p.m, lo, hi - lo)
        } else {
            p.block(lo, hi - lo, 0, p.n)
        };
        if hi > lo {
            // SAFETY: `sub` is a block of `p`, so valid as `p` is; the blocks of different `t`
            // write disjoint parts of `c`.
            unsafe { sequential::<N>(&sub) };
        }
    };
    parallel(threads, &part);
}

/// The BLIS loop nest on `threads` threads that run at the same time and share the packed
/// blocks: for each block, the threads pack the `rhs` and `lhs` panels into the calling
/// thread's buffers, all meet at a barrier, then compute the block's tiles (panels of columns
/// when `by_cols`, of rows otherwise) and all meet again before the next block is packed over
/// this one. Each operand is packed once in all, where [`run_with`]'s fallback packs the shared
/// operand once per thread.
///
/// Between two barriers the work is handed out by [`Phase::items`]: each thread starts on its
/// own share (so that, by columns, a thread computes the `rhs` panels it packed itself) and
/// then takes what is left of the others', so a thread that runs slower (its core shared
/// with another process) holds the others up by one item at most, not by half its share.
///
/// Returns `false`, having done nothing, when the pool cannot run `threads` tasks at once or
/// `threads` is above [`MAX_SHARES`].
/// Every tile is computed by the same kernel calls, in the same order of `k` blocks, as
/// [`sequential`] computes it, whichever thread computes it: the same bits.
///
/// # Safety
///
/// As for [`run`].
unsafe fn together<const N: usize>(p: &Problem, threads: usize, by_cols: bool) -> bool {
    if threads > MAX_SHARES {
        return false;
    }
    let (kc_step, mc_step, nc_step) = steps::<N>(p);
    // `rhs` panels are packed in groups that cover whole cache lines (`4·12` columns are
    // three lines of a row-major `rhs`), so that no line is read by two threads.
    let b_group = 16 / gcd(N, 16);
    BUFFERS.with(|bufs| {
        let (pa, pb) = bufs.borrow_mut().blocks::<N>(kc_step, mc_step, nc_step);
        let shared = Shared {
            pa,
            pb,
            phase: Phase::new(threads),
        };
        let part = |t: usize| {
            // Whole values, not fields: a closure that captured the raw pointers alone would
            // not be `Sync`.
            let (pa, pb, phase) = shared.parts();
            let p: Problem = *p;
            for jc in (0..p.n).step_by(nc_step) {
                let nc = nc_step.min(p.n - jc);
                let nc_panels = nc.div_ceil(N);
                for pc in (0..p.k).step_by(kc_step) {
                    let kc = kc_step.min(p.k - pc);
                    if jc > 0 || pc > 0 {
                        // Everyone is done with the blocks about to be overwritten.
                        phase.end();
                    }
                    let accumulate = p.accumulate || pc > 0;
                    for ic in (0..p.m).step_by(mc_step) {
                        let mc = mc_step.min(p.m - ic);
                        let mc_panels = mc.div_ceil(MR);
                        if ic > 0 {
                            phase.end();
                        } else {
                            // The `rhs` block, once for all row blocks.
                            phase.items(t, Phase::PACK_B, nc_panels.div_ceil(b_group), |g| {
                                let first = g * b_group * N;
                                let cols = (b_group * N).min(nc - first);
                                // SAFETY: columns `first..first + cols` of the block lie
                                // within `b`, and their packed form within `pb`'s
                                // `nc_panels·N·kc` floats; this group is handed to this
                                // thread alone.
                                unsafe {
                                    pack_b::<N>(p.b, pc, kc, jc + first, cols, pb.add(first * kc))
                                };
                            });
                        }
                        phase.items(t, Phase::PACK_A, mc_panels, |r| {
                            let rows = MR.min(mc - r * MR);
                            // SAFETY: as for `pack_b`, with `a` and `pa`.
                            unsafe { pack_a(p.a, ic + r * MR, rows, pc, kc, pa.add(r * MR * kc)) };
                        });
                        // Both blocks are whole.
                        phase.end();
                        let block = Block {
                            pa,
                            pb,
                            kc,
                            accumulate,
                            rows: (ic, mc),
                            cols: (jc, nc),
                        };
                        if by_cols {
                            phase.items(t, Phase::TILES, nc_panels, |j| {
                                // SAFETY: both blocks are packed; each column panel is handed
                                // to one thread.
                                unsafe { tiles::<N>(&p, &block, (0, mc_panels), (j, j + 1)) };
                            });
                        } else {
                            // Rows in pairs of panels: the `rhs` panel stays in L1 over both.
                            phase.items(t, Phase::TILES, mc_panels.div_ceil(2), |r| {
                                let rows = (2 * r, (2 * r + 2).min(mc_panels));
                                // SAFETY: as above, with row panels.
                                unsafe { tiles::<N>(&p, &block, rows, (0, nc_panels)) };
                            });
                        }
                    }
                }
            }
        };
        parallel_together(threads, &part)
    })
}

/// The greatest common divisor.
const fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

/// The packed blocks one [`together`] call shares between its threads, and their phases.
struct Shared {
    pa: *mut f32,
    pb: *mut f32,
    phase: Phase,
}

impl Shared {
    fn parts(&self) -> (*mut f32, *mut f32, &Phase) {
        (self.pa, self.pb, &self.phase)
    }
}

// SAFETY: the threads of one `together` call write disjoint panels of `pa` and `pb` between
// two barrier waits and only read them between the next two; the buffers outlive the call.
unsafe impl Sync for Shared {}

/// A counter on a cache line of its own.
#[repr(align(64))]
struct Counter(AtomicUsize);

/// Most threads [`Shares`] hands out items to.
pub(crate) const MAX_SHARES: usize = 16;

/// Hands out the items `0..count` of one piece of work to up to [`MAX_SHARES`] threads that
/// take them at the same time or one after another: thread `t` takes the items of its own
/// share (`count·t/threads .. count·(t + 1)/threads`) in order, then what is left of the next
/// threads' shares. Without interference each thread does its own share, as a static split
/// would; a thread that runs slower (its core shared with another process) or starts late
/// leaves the rest of its share to the others.
pub(crate) struct Shares {
    threads: usize,
    /// `taken[v]`: how many items of thread `v`'s share have been handed out.
    taken: [Counter; MAX_SHARES],
}

impl Shares {
    /// Shares for `threads` threads.
    ///
    /// # Panics
    ///
    /// If `threads` is 0 or above [`MAX_SHARES`].
    pub(crate) fn new(threads: usize) -> Self {
        assert!(
            (1..=MAX_SHARES).contains(&threads),
            "Shares: {threads} threads (1 to {MAX_SHARES})"
        );
        Shares {
            threads,
            taken: std::array::from_fn(|_| Counter(AtomicUsize::new(0))),
        }
    }

    /// Calls `f(i)` for the items `i` of `0..count` thread `t` takes: over the calls of all
    /// threads (each `t` once, with the same `count`) every item is handed out exactly once.
    pub(crate) fn items(&self, t: usize, count: usize, mut f: impl FnMut(usize)) {
        let n = self.threads;
        for v in (t..n).chain(0..t) {
            let (lo, hi) = (count * v / n, count * (v + 1) / n);
            let taken = &self.taken[v].0;
            // Relaxed: the counter only hands out indices; the data each item writes is
            // published by whatever joins the threads (a barrier, the end of `parallel`).
            while taken.load(Ordering::Relaxed) < hi - lo {
                let i = lo + taken.fetch_add(1, Ordering::Relaxed);
                if i >= hi {
                    break;
                }
                f(i);
            }
        }
    }

    /// Makes every item available again, for the same threads; only while no thread is in
    /// [`items`](Self::items).
    fn restart(&self) {
        for c in &self.taken[..self.threads] {
            c.0.store(0, Ordering::Relaxed);
        }
    }
}

/// The steps of one [`together`] call between its barriers ("phases"), and the [`Shares`]
/// that hand out each phase's work items, one per list of items.
struct Phase {
    barrier: SpinBarrier,
    lists: [Shares; 3],
}

impl Phase {
    /// The list of the packing of `rhs` panels.
    const PACK_B: usize = 0;
    /// The list of the packing of `lhs` panels.
    const PACK_A: usize = 1;
    /// The list of the tiles.
    const TILES: usize = 2;

    fn new(threads: usize) -> Self {
        Phase {
            barrier: SpinBarrier::new(threads),
            lists: std::array::from_fn(|_| Shares::new(threads)),
        }
    }

    /// Ends the phase: waits until every thread has called `end`, and makes every list's
    /// items available again for the next phase.
    fn end(&self) {
        self.barrier
            .wait(|| self.lists.iter().for_each(Shares::restart));
    }

    /// [`Shares::items`] of `list`, which each thread may take from once per phase.
    fn items(&self, t: usize, list: usize, count: usize, f: impl FnMut(usize)) {
        self.lists[list].items(t, count, f);
    }
}

/// A barrier for threads that run at the same time: each waits, spinning for [`SPIN`], then
/// asleep on a condition variable, until all have arrived.
///
/// Sleeping, not yielding, matters on a shared machine: when another process has taken a
/// core from one of the threads, the threads that wait leave their cores idle, and the
/// kernel moves the preempted thread to one of them instead of letting it wait for the other
/// process's time slice to end.
struct SpinBarrier {
    threads: usize,
    arrived: AtomicUsize,
    /// Bumped by the last thread to arrive, which releases the others.
    generation: AtomicUsize,
    /// Threads asleep on `cv` (or about to be).
    sleepers: AtomicUsize,
    lock: Mutex<()>,
    cv: Condvar,
}

impl SpinBarrier {
    fn new(threads: usize) -> Self {
        SpinBarrier {
            threads,
            arrived: AtomicUsize::new(0),
            generation: AtomicUsize::new(0),
            sleepers: AtomicUsize::new(0),
            lock: Mutex::new(()),
            cv: Condvar::new(),
        }
    }

    /// Waits until all threads have arrived; the last to arrive runs `last` before it
    /// releases the others (while no thread runs anything else).
    fn wait(&self, last: impl FnOnce()) {
        let generation = self.generation.load(Ordering::Acquire);
        if self.arrived.fetch_add(1, Ordering::AcqRel) + 1 == self.threads {
            last();
            // Reset before release: a released thread may arrive at the next wait at once.
            self.arrived.store(0, Ordering::Relaxed);
            // SeqCst here and on `sleepers` below: either this thread sees a sleeper, or the
            // sleeper sees the new generation before it sleeps.
            self.generation.fetch_add(1, Ordering::SeqCst);
            if self.sleepers.load(Ordering::SeqCst) > 0 {
                // Taking the lock waits for a sleeper that has checked the generation but not
                // yet started waiting.
                drop(self.lock.lock().unwrap_or_else(|e| e.into_inner()));
                self.cv.notify_all();
            }
            return;
        }
        let start = Instant::now();
        let mut spins = 0u32;
        while self.generation.load(Ordering::Acquire) == generation {
            spins = spins.wrapping_add(1);
            // The clock is read every 64 spins (some nanoseconds each).
            if spins.is_multiple_of(64) && start.elapsed() >= SPIN {
                self.sleep(generation);
                return;
            }
            core::hint::spin_loop();
        }
    }

    /// Sleeps until the generation has moved on from `generation`.
    fn sleep(&self, generation: usize) {
        let mut guard = self.lock.lock().unwrap_or_else(|e| e.into_inner());
        self.sleepers.fetch_add(1, Ordering::SeqCst);
        while self.generation.load(Ordering::SeqCst) == generation {
            guard = self.cv.wait(guard).unwrap_or_else(|e| e.into_inner());
        }
        self.sleepers.fetch_sub(1, Ordering::SeqCst);
    }
}

/// A job for a worker: `f(index)`, with `f`'s lifetime erased.
#[derive(Clone, Copy)]
struct Task {
    f: *const (dyn Fn(usize) + Sync),
    index: usize,
}

// SAFETY: `f` is `Sync`, and `parallel` keeps it alive until every worker is done with it.
unsafe impl Send for Task {}

/// What a worker's slot holds.
#[derive(Clone, Copy)]
enum Slot {
    /// Nothing to do.
    Idle,
    /// A task posted and not yet finished.
    Run(Task),
    /// The last task finished (`true` if it panicked).
    Done(bool),
}

/// A worker's mailbox: the slot and the condition variable both sides wait on.
struct Mailbox {
    slot: Mutex<Slot>,
    cv: Condvar,
    /// Bumped after each change of `slot`, so that the other side can spin on it for a
    /// little while before sleeping on `cv` (a wake-up through the condition variable takes
    /// tens of microseconds, the length of a small product).
    changes: AtomicU32,
}

/// How long a thread spins waiting for its partner before it sleeps.
const SPIN: Duration = Duration::from_micros(50);

impl Mailbox {
    /// Sets the slot and wakes the other side; returns the change count this change set.
    fn post(&self, value: Slot) -> u32 {
        let mut slot = self.slot.lock().unwrap_or_else(|e| e.into_inner());
        *slot = value;
        let seen = self.changes.fetch_add(1, Ordering::Release).wrapping_add(1);
        drop(slot);
        self.cv.notify_all();
        seen
    }

    /// Waits until `take` accepts the slot's value (spinning for [`SPIN`] after a change seen
    /// at `seen`, then sleeping), and returns what it returned.
    fn wait_for<R>(&self, seen: u32, mut take: impl FnMut(&mut Slot) -> Option<R>) -> R {
        let start = Instant::now();
        while self.changes.load(Ordering::Acquire) == seen && start.elapsed() < SPIN {
            core::hint::spin_loop();
        }
        let mut slot = self.slot.lock().unwrap_or_else(|e| e.into_inner());
        loop {
            if let Some(r) = take(&mut slot) {
                return r;
            }
            slot = self.cv.wait(slot).unwrap_or_else(|e| e.into_inner());
        }
    }
}

/// The persistent workers; locked by the one `parallel` call that uses them.
struct Pool {
    workers: Vec<Arc<Mailbox>>,
}

static POOL: Mutex<Pool> = Mutex::new(Pool {
    workers: Vec::new(),
});

fn worker_loop(mb: &Mailbox) {
    loop {
        let seen = mb.changes.load(Ordering::Acquire);
        let task = mb.wait_for(seen, |slot| match *slot {
            Slot::Run(t) => Some(t),
            _ => None,
        });
        let panicked = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            // SAFETY: `parallel` keeps `f` alive until this task reports `Done`.
            unsafe { (*task.f)(task.index) }
        }))
        .is_err();
        mb.post(Slot::Done(panicked));
    }
}

/// Runs `f(0)`, …, `f(threads − 1)`, `f(0)` on the calling thread and the others on the pool's
/// workers, and returns when all are done. If another call holds the pool, runs them all here.
pub(crate) fn parallel(threads: usize, f: &(dyn Fn(usize) + Sync)) {
    on_pool(threads, f, false);
}

/// Runs `f(0)`, …, `f(threads − 1)` as [`parallel`] does, but only if all of them can run at
/// the same time (the pool is free and has `threads − 1` workers); returns whether they ran.
/// For tasks that wait for each other.
fn parallel_together(threads: usize, f: &(dyn Fn(usize) + Sync)) -> bool {
    on_pool(threads, f, true)
}

/// [`parallel`] (`together` false) and [`parallel_together`].
fn on_pool(threads: usize, f: &(dyn Fn(usize) + Sync), together: bool) -> bool {
    let mut pool = match POOL.try_lock() {
        Ok(p) => p,
        Err(TryLockError::Poisoned(p)) => p.into_inner(),
        Err(TryLockError::WouldBlock) if together => return false,
        Err(TryLockError::WouldBlock) => {
            (0..threads).for_each(f);
            return true;
        }
    };
    while pool.workers.len() < threads - 1 {
        let mb = Arc::new(Mailbox {
            slot: Mutex::new(Slot::Idle),
            cv: Condvar::new(),
            changes: AtomicU32::new(0),
        });
        let theirs = Arc::clone(&mb);
        let spawned = std::thread::Builder::new()
            .name(format!("midl-gemm-{}", pool.workers.len() + 1))
            .spawn(move || worker_loop(&theirs));
        if spawned.is_err() {
            break;
        }
        pool.workers.push(mb);
    }
    let helpers = pool.workers.len().min(threads - 1);
    if together && helpers < threads - 1 {
        return false;
    }
    // SAFETY: the lifetime is erased only for the workers' copies; `Wait` below (also when
    // `f(0)` panics) blocks until every worker has reported `Done`, before `f` goes away.
    let f_static: *const (dyn Fn(usize) + Sync + 'static) = unsafe {
        core::mem::transmute::<*const (dyn Fn(usize) + Sync + '_), *const (dyn Fn(usize) + Sync)>(
            f as *const _,
        )
    };
    let mut posted = [u32::MAX; 8];
    for (i, mb) in pool.workers[..helpers].iter().enumerate() {
        let seen = mb.post(Slot::Run(Task {
            f: f_static,
            index: i + 1,
        }));
        if let Some(p) = posted.get_mut(i) {
            *p = seen;
        }
    }

    /// Waits on drop (also while `f(0)` unwinds) until every posted task is done, and records
    /// whether one panicked.
    struct Wait<'a> {
        workers: &'a [Arc<Mailbox>],
        /// Each worker's change count after its task was posted (the first eight; the others
        /// are not spun on).
        posted: [u32; 8],
        panicked: &'a Cell<bool>,
    }
    impl Drop for Wait<'_> {
        fn drop(&mut self) {
            for (i, mb) in self.workers.iter().enumerate() {
                let seen = self.posted.get(i).copied().unwrap_or(u32::MAX);
                let p = mb.wait_for(seen, |slot| match *slot {
                    Slot::Done(p) => {
                        *slot = Slot::Idle;
                        Some(p)
                    }
                    _ => None,
                });
                self.panicked.set(self.panicked.get() | p);
            }
        }
    }
    let panicked = Cell::new(false);
    {
        let _wait = Wait {
            workers: &pool.workers[..helpers],
            posted,
            panicked: &panicked,
        };
        f(0);
        // Parts the pool has no worker for (a thread could not be started) run here.
        (helpers + 1..threads).for_each(f);
    }
    assert!(!panicked.get(), "matmul: a worker thread panicked");
    true
}

// -------------------------------------------------------------------- packing buffers

/// A thread's packing buffers: `Vec`s that grow to the largest product seen.
#[derive(Default)]
struct Buffers {
    a: Vec<f32>,
    b: Vec<f32>,
}

thread_local! {
    static BUFFERS: RefCell<Buffers> = RefCell::new(Buffers::default());
}

impl Buffers {
    /// Room for a packed `lhs` block of `mc × kc` and a packed `rhs` block of `kc × nc`, in
    /// whole panels (tiles of `N` columns), each aligned to 64 bytes.
    fn blocks<const N: usize>(&mut self, kc: usize, mc: usize, nc: usize) -> (*mut f32, *mut f32) {
        (
            aligned(&mut self.a, mc.div_ceil(MR) * MR * kc),
            aligned(&mut self.b, nc.div_ceil(N) * N * kc),
        )
    }
}

/// A pointer into `v` aligned to 64 bytes with room for `len` floats (grows `v` if needed).
fn aligned(v: &mut Vec<f32>, len: usize) -> *mut f32 {
    let need = len + 16;
    if v.len() < need {
        v.resize(need, 0.0);
    }
    let p = v.as_mut_ptr();
    let off = p.align_offset(64).min(15);
    p.wrapping_add(off)
}

// -------------------------------------------------------------------- the loop nest

/// The BLIS loop nest on one thread.
///
/// # Safety
///
/// As for [`run`].
unsafe fn sequential<const N: usize>(p: &Problem) {
    let (kc_step, mc_step, nc_step) = steps::<N>(p);
    BUFFERS.with(|bufs| {
        let (pa, pb) = bufs.borrow_mut().blocks::<N>(kc_step, mc_step, nc_step);
        for jc in (0..p.n).step_by(nc_step) {
            let nc = nc_step.min(p.n - jc);
            for pc in (0..p.k).step_by(kc_step) {
                let kc = kc_step.min(p.k - pc);
                // SAFETY: the block lies within `b`, and `pb` has room for
                // `nc.div_ceil(N)·N·kc` floats.
                unsafe { pack_b::<N>(p.b, pc, kc, jc, nc, pb) };
                let accumulate = p.accumulate || pc > 0;
                for ic in (0..p.m).step_by(mc_step) {
                    let mc = mc_step.min(p.m - ic);
                    // SAFETY: as for `pack_b`, with `pa`.
                    unsafe { pack_a(p.a, ic, mc, pc, kc, pa) };
                    let block = Block {
                        pa,
                        pb,
                        kc,
                        accumulate,
                        rows: (ic, mc),
                        cols: (jc, nc),
                    };
                    // SAFETY: both blocks are packed; passed on from the caller.
                    unsafe { tiles::<N>(p, &block, (0, mc.div_ceil(MR)), (0, nc.div_ceil(N))) };
                }
            }
        }
    });
}

/// The block sizes `(kc, mc, nc)` of a product with tiles of `N` columns: blocks of equal
/// size (whole panels), so that no block is a short remainder (`1056` steps are five blocks
/// of 212, not four of 256 and one of 32). The `k` blocking depends on `k` alone, so every
/// element is summed in the same order whatever `m` and `n` are.
fn steps<const N: usize>(p: &Problem) -> (usize, usize, usize) {
    (
        balanced(p.k, KC, 1),
        balanced(p.m, MC, MR),
        balanced(p.n, NC, N),
    )
}

/// One packed `lhs` block and one packed `rhs` block, and where they sit in the product.
struct Block {
    pa: *mut f32,
    pb: *mut f32,
    /// Steps of `k` in both blocks.
    kc: usize,
    /// Add to `c` rather than write it (a later `k` block, or `Accum::Add`).
    accumulate: bool,
    /// The first row of `c` and the number of rows.
    rows: (usize, usize),
    /// The first column of `c` and the number of columns.
    cols: (usize, usize),
}

/// The tiles of `block` in row panels `rows.0..rows.1` and column panels `cols.0..cols.1`,
/// column panel by column panel.
///
/// # Safety
///
/// As for [`run`], with `block` packed from `p` (whole panels of `block.kc` steps).
unsafe fn tiles<const N: usize>(
    p: &Problem,
    block: &Block,
    rows: (usize, usize),
    cols: (usize, usize),
) {
    let (kc, (ic, mc), (jc, nc)) = (block.kc, block.rows, block.cols);
    for jr in (cols.0 * N..(cols.1 * N).min(nc)).step_by(N) {
        let nr = N.min(nc - jr);
        let bp = block.pb.wrapping_add(jr * kc);
        for ir in (rows.0 * MR..(rows.1 * MR).min(mc)).step_by(MR) {
            let mr = MR.min(mc - ir);
            let ap = block.pa.wrapping_add(ir * kc);
            let (i, j) = ((ic + ir) as isize, (jc + jr) as isize);
            let tile = Tile {
                c: p.c.ptr.wrapping_offset(i * p.c.rs + j * p.c.cs),
                rs: p.c.rs,
                cs: p.c.cs,
                mr,
                nr,
                alpha: p.alpha,
                accumulate: block.accumulate,
            };
            // SAFETY: `ap` and `bp` hold whole packed panels of `kc` steps, and the tile's
            // `mr × nr` elements lie within `c`; the caller checked AVX-512F.
            unsafe { kernel::<N>(kc, ap, bp, &tile) };
        }
    }
}

/// The step that cuts `len` into `len.div_ceil(max)` blocks of nearly equal size, each a
/// multiple of `unit` (but the last).
fn balanced(len: usize, max: usize, unit: usize) -> usize {
    let blocks = len.div_ceil(max).max(1);
    len.div_ceil(blocks).div_ceil(unit) * unit
}

/// Packs `a[i0..i0 + mc, p0..p0 + kc]` into panels of `MR` rows: panel `r`, step `p`, row `i`
/// at `dst[r·MR·kc + p·MR + i]`, rows past `mc` zero.
///
/// # Safety
///
/// The block lies within `a`; `dst` has room for `mc.div_ceil(MR)·MR·kc` floats.
unsafe fn pack_a(a: View, i0: usize, mc: usize, p0: usize, kc: usize, dst: *mut f32) {
    let src = a
        .ptr
        .wrapping_offset(i0 as isize * a.rs + p0 as isize * a.cs);
    // SAFETY: passed on from the caller, with lanes = rows and steps = columns.
    unsafe { pack::<MR>(src, a.rs, a.cs, mc, kc, dst) }
}

/// Packs `b[p0..p0 + kc, j0..j0 + nc]` into panels of `N` columns: panel `s`, step `p`,
/// column `j` at `dst[s·N·kc + p·N + j]`, columns past `nc` zero.
///
/// # Safety
///
/// The block lies within `b`; `dst` has room for `nc.div_ceil(N)·N·kc` floats.
unsafe fn pack_b<const N: usize>(
    b: View,
    p0: usize,
    kc: usize,
    j0: usize,
    nc: usize,
    dst: *mut f32,
) {
    let src = b
        .ptr
        .wrapping_offset(p0 as isize * b.rs + j0 as isize * b.cs);
    // SAFETY: passed on from the caller, with lanes = columns and steps = rows.
    unsafe { pack::<N>(src, b.cs, b.rs, nc, kc, dst) }
}

/// Packs `lanes` lanes of `kc` steps, element `(l, p)` at `src + l·ls + p·ss`, into panels of
/// `W` lanes: panel `s`, step `p`, lane `l` at `dst[s·W·kc + p·W + l]`, lanes past `lanes`
/// zero.
///
/// The loops follow the layout, so that each cache line read is used whole while it is in L1:
/// with contiguous lanes, eight steps at a time across all panels (a panel's `W` lanes are a
/// part of a line, the next panel reads the rest); with contiguous steps, blocks of sixteen
/// steps (one line) of sixteen lanes, transposed in registers ([`transpose_steps`]).
///
/// # Safety
///
/// Every `(l, p)` with `l < lanes`, `p < kc` is a valid element; `dst` has room for
/// `lanes.div_ceil(W)·W·kc` floats.
unsafe fn pack<const W: usize>(
    src: *const f32,
    ls: isize,
    ss: isize,
    lanes: usize,
    kc: usize,
    dst: *mut f32,
) {
    let panels = lanes.div_ceil(W);
    // SAFETY: every read is of a valid `(l, p)`, every write within `dst`'s panels.
    unsafe {
        if ls == 1 {
            for pb in (0..kc).step_by(8) {
                let pe = (pb + 8).min(kc);
                for s in 0..panels {
                    let n = W.min(lanes - s * W);
                    let panel = dst.add(s * W * kc);
                    for p in pb..pe {
                        let from = src.offset(p as isize * ss + (s * W) as isize);
                        let to = panel.add(p * W);
                        if n == W {
                            // A constant length: the copy compiles to vector moves.
                            core::ptr::copy_nonoverlapping(from, to, W);
                        } else {
                            core::ptr::copy_nonoverlapping(from, to, n);
                            core::ptr::write_bytes(to.add(n), 0, W - n);
                        }
                    }
                }
            }
        } else if ss == 1 {
            // Steps contiguous: blocks of 16 lanes × 16 steps transposed in registers.
            for s in 0..panels {
                let n = W.min(lanes - s * W);
                let panel = dst.add(s * W * kc);
                for v in 0..W.div_ceil(16) {
                    let first = s * W + v * 16;
                    let width = (W - v * 16).min(16);
                    let live = n.saturating_sub(v * 16).min(width);
                    let from = src.offset(first as isize * ls);
                    transpose_steps(from, ls, live, width, kc, panel.add(v * 16), W);
                }
            }
        } else {
            for s in 0..panels {
                let n = W.min(lanes - s * W);
                let panel = dst.add(s * W * kc);
                for p in 0..kc {
                    for l in 0..W {
                        *panel.add(p * W + l) = if l < n {
                            *src.offset((s * W + l) as isize * ls + p as isize * ss)
                        } else {
                            0.0
                        };
                    }
                }
            }
        }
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
unsafe fn transpose_steps(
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

/// Never called: [`uses_own_kernel`] is false off x86-64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn transpose_steps(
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

// -------------------------------------------------------------------- the microkernel

/// Where a microkernel's `MR × N` result goes: the top-left `mr × nr` part of it is added
/// (times `alpha`) to, or written over, the elements at `c + i·rs + j·cs`.
#[derive(Debug)]
struct Tile {
    c: *mut f32,
    rs: isize,
    cs: isize,
    mr: usize,
    nr: usize,
    alpha: f32,
    accumulate: bool,
}

/// One tile: `Σ_p a[p, ..] ⊗ b[p, ..]` over `kc` steps of a packed `lhs` panel (`MR` floats a
/// step) and a packed `rhs` panel (`N ≤ 14` floats a step), stored through `tile`.
///
/// # Safety
///
/// `a` holds `kc·MR` floats and `b` `kc·N`; the `mr × nr` elements of `tile` are valid for
/// reads and writes; the CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn kernel<const N: usize>(kc: usize, a: *const f32, b: *const f32, tile: &Tile) {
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
    if tile.rs == 1 && tile.mr == MR && tile.nr == N {
        for (j, acc) in acc.iter().enumerate() {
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

/// Never called: [`uses_own_kernel`] is false off x86-64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn kernel<const N: usize>(_: usize, _: *const f32, _: *const f32, _: &Tile) {
    unreachable!("the AVX-512 kernel exists on x86-64 only")
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    /// Parts run one after another (the pool busy): the first takes every item, in order.
    #[test]
    fn shares_taken_one_after_another_go_to_the_first_in_order() {
        let shares = Shares::new(3);
        let mut taken = Vec::new();
        for t in 0..3 {
            shares.items(t, 10, |i| taken.push((t, i)));
        }
        assert_eq!(taken, (0..10).map(|i| (0, i)).collect::<Vec<_>>());
    }

    /// Two threads take the items of two phases, one of them starting late in each: every
    /// item is handed out once per phase, and the thread on time takes the late one's share.
    /// The late thread sleeps 200 ms, far longer than a time slice, so that the thread on time
    /// takes its items first even on a loaded machine.
    #[test]
    fn phase_items_go_once_each_and_to_the_thread_that_is_free() {
        let phase = Phase::new(2);
        let taken = Mutex::new(Vec::new());
        let count = 100;
        std::thread::scope(|s| {
            for t in 0..2 {
                let (phase, taken) = (&phase, &taken);
                s.spawn(move || {
                    for round in 0..2 {
                        if round == t {
                            std::thread::sleep(Duration::from_millis(200));
                        }
                        phase.items(t, Phase::TILES, count, |i| {
                            taken.lock().unwrap().push((round, t, i));
                        });
                        phase.end();
                    }
                });
            }
        });
        let taken = taken.into_inner().unwrap();
        for round in 0..2 {
            let mut items: Vec<usize> =
                taken.iter().filter(|x| x.0 == round).map(|x| x.2).collect();
            items.sort_unstable();
            assert_eq!(items, (0..count).collect::<Vec<_>>(), "round {round}");
            let on_time = 1 - round;
            let by_on_time = taken
                .iter()
                .filter(|x| x.0 == round && x.1 == on_time)
                .count();
            assert!(
                by_on_time > count / 2,
                "round {round}: the thread on time took {by_on_time} of {count}"
            );
        }
    }
}

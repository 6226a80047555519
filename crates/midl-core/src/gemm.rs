//! Matrix products: `dst = α·lhs·rhs` or `dst += α·lhs·rhs`, with faer's arguments and
//! midl's own `f32` kernels behind them.
//!
//! [`matmul`] takes faer's arguments and means what faer's does, for any strides (transposed
//! and reversed views included). Every `f32` product runs midl's own loop nest with the
//! microkernel of the [`Isa`] its [`Exec`] names: AVX-512, AVX2 with FMA, or plain Rust (one
//! file each beside this one). `f64` products (the gradient checks) go to faer.
//!
//! # The same bits on every CPU
//!
//! Each element of an `f32` result is computed in one order, the same for every instruction
//! set, thread count, layout and shape of the other dimensions:
//!
//! - the `k` steps are cut into blocks of [`k_step`]`(k)` steps (at most 256, all of nearly
//!   equal size; a function of `k` alone);
//! - within a block, one chain of fused multiply-adds runs upwards from zero:
//!   `s ← fma(a[i, p], b[p, j], s)`;
//! - the first block is written `c ← s·α` (or added, `c ← fma(s, α, c)`, with
//!   [`Accum::Add`]), every later block added, `c ← fma(s, α, c)`.
//!
//! A vector kernel holds one such chain per lane, so its width changes which elements it
//! computes together, never how each is summed: the AVX-512 kernel (16 lanes), the AVX2
//! kernel (8 lanes) and the portable one (`f32::mul_add`, one element at a time) give the
//! same bits, on one thread or many. (The portable kernel calls the C library's `fmaf`
//! where the target has no FMA instruction: exact, but slow.)
//!
//! # The loop nest
//!
//! The design is BLIS's (Van Zee and van de Geijn, "BLIS: A Framework for Rapidly
//! Instantiating BLAS Functionality", ACM TOMS 41(3), 2015; the loop nest of their Fig. 2 and
//! the blocking analysis of Low et al., "Analytical Modeling Is Enough for High-Performance
//! BLIS", ACM TOMS 43(2), 2016):
//!
//! - the product is cut into `NC` columns of the result, `KC` steps of the inner dimension and
//!   `MC` rows, all three in blocks of nearly equal size; each `KC × NC` block of `rhs` is
//!   copied ("packed") into panels of `N` columns ([`tile_width`]) stored row by row, each
//!   `MC × KC` block of `lhs` into panels of `MR` rows stored column by column, zero-padded
//!   to whole panels;
//! - a microkernel multiplies one `MR × KC` panel by one `KC × N` panel in registers: per step
//!   of `k`, `MR / lanes` loads of the `lhs` panel and `N` broadcasts of the `rhs` panel feed
//!   `N · MR / lanes` FMAs (AVX-512: `MR = 32`, `N = 12` as a rule, 24 of the 32 zmm
//!   registers; AVX2: `MR = 16`, `N = 6`, 12 of the 16 ymm registers);
//! - `KC` is chosen so that one `rhs` panel (`KC·N` floats) stays in L1 while the `lhs`
//!   panels stream from L2, where the packed `MC × KC` block lives;
//! - a result stored row by row is computed as `dstᵀ = rhsᵀ·lhsᵀ`, and so is a column-major
//!   one whose tiles would pad much less that way (50 rows); `fma(a, b, s)` is symmetric in
//!   `a` and `b`, so the bits stay the same.
//!
//! # Threads
//!
//! On an [`Exec`] of `n` threads, the calling thread and `n − 1` persistent worker threads of
//! this module (started on first use; between products they spin for 50 µs, then sleep on a
//! condition variable) run the loop nest together: for each block, the threads pack the
//! panels into the calling thread's buffers, and after a barrier compute the block's tiles
//! (whole panels of the result's columns, or of its rows when it has few columns), so that each
//! operand is packed once, as on one thread. Each thread starts on its own share of the panels
//! and then takes what the others have not begun, so a thread slowed down by another process
//! on its core delays the barrier by one panel, not by half the work. When the pool is busy (a
//! product inside a parallel element-wise pass, or a second run in the same process), the
//! parts run one after another instead, each packing its own operands. The packing buffers are
//! thread-local and grow to the largest product seen, so a call allocates nothing after the
//! first of its size.
//!
//! The `f64` products [`matmul`] hands to faer run on these threads too, never on faer's own
//! (rayon's) pool: with more than one thread, `dst` is cut into column (or row) ranges, each
//! computed by faer on one thread. Two pools on the same cores would each spin while the
//! other computes. A given thread count gives the same bits on every call there.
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

use crate::{Exec, Float, Isa};

mod avx2;
mod avx512;
mod portable;

/// The widest `k` block: one `rhs` panel (`KC·N` floats, 12 KiB for AVX-512's 12 columns,
/// 6 KiB for AVX2's 6) stays in L1 next to the streamed `lhs` panels. The same for every
/// instruction set, since the blocking decides the order of the additions ([`k_step`]).
const KC: usize = 256;

/// Fewest multiply-adds per thread before a product is split over threads: waking a worker
/// costs some microseconds.
const MIN_WORK_PER_THREAD: usize = 1 << 22;

/// The length of the blocks an `f32` product cuts its `k` steps into: `k` in
/// `⌈k / 256⌉` blocks of nearly equal size (`1056` steps are five blocks of 212, not four of
/// 256 and one of 32), each summed by one chain of FMAs (see the [module docs](self)). A
/// function of `k` alone, so every element of every product with that `k` is summed in the
/// same order.
pub fn k_step(k: usize) -> usize {
    balanced(k, KC, 1)
}

/// `dst = α·lhs·rhs` with [`Accum::Replace`], `dst += α·lhs·rhs` with [`Accum::Add`], as faer's
/// `faer::linalg::matmul::matmul`: `lhs (m, k)`, `rhs (k, n)`, `dst (m, n)`, any strides.
///
/// `f32` runs midl's kernel for `exec`'s instruction set, on its threads, with the same bits
/// whatever they are ([module docs](self)); `f64` runs faer's kernel, cut over the threads.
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
    if !uses_own_kernel::<T>() {
        faer_on_own_threads(dst, accum, lhs, rhs, alpha, threads);
        return;
    }
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        // An empty sum: `dst = α·0`, or `dst` unchanged.
        if matches!(accum, Accum::Replace) {
            let mut dst = dst;
            dst.fill(T::ZERO);
        }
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
    // SAFETY: `T` is `f32` (checked by `uses_own_kernel`), so the views' pointers and strides
    // describe valid `f32` matrices of the shapes in `problem`, borrowed (and `dst` borrowed
    // mutably) for this call, none of them empty; `exec.isa()` is one this CPU runs (an `Exec`
    // holds no other).
    unsafe {
        match exec.isa() {
            Isa::Avx512 => run::<avx512::Avx512>(problem, threads),
            Isa::Avx2 => run::<avx2::Avx2>(problem, threads),
            Isa::Portable => run::<portable::Portable>(problem, threads),
        }
    }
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

/// Whether [`matmul`] runs midl's own kernels for `T`: always for `f32`, never for `f64` (faer
/// computes those).
pub fn uses_own_kernel<T: 'static>() -> bool {
    TypeId::of::<T>() == TypeId::of::<f32>()
}

/// The tile width [`matmul`] uses for a result of `n` columns (after any transposition) on
/// `isa`: AVX-512 takes 12 as a rule, and where 12 would leave more than 4% of the columns as
/// padding the width of 14, 12, 10 and 8 that pads least (`n = 50` takes 10, `n = 56` 14);
/// AVX2 and the portable kernel take 6, else the one of 6, 5 and 4 that pads least. A result
/// narrower than every width gets a tile of its own width.
pub fn tile_width(isa: Isa, n: usize) -> usize {
    match isa {
        Isa::Avx512 => avx512::Avx512::tile_width(n),
        Isa::Avx2 => avx2::Avx2::tile_width(n),
        Isa::Portable => portable::Portable::tile_width(n),
    }
}

/// `preferred` unless its last panel would leave more than 4% of the `n` columns as padding;
/// then the one of `widths` (widest first) that pads least, the wider on a tie; `n` itself when
/// it is narrower than every width.
fn pick_width(n: usize, preferred: usize, widths: &[usize]) -> usize {
    let narrowest = widths.iter().copied().min().expect("some widths");
    if n < narrowest {
        return n.max(1);
    }
    let padded = |w: usize| n.div_ceil(w) * w;
    if (padded(preferred) - n) * 25 <= n {
        return preferred;
    }
    widths
        .iter()
        .copied()
        .min_by_key(|&w| padded(w))
        .expect("some widths")
}

/// One instruction set's kernels and block sizes, as the loop nest uses them.
///
/// The unsafe methods require that the CPU runs the instruction set, besides what each says.
trait Arch {
    /// Rows of a tile: a whole number of vector registers.
    const MR: usize;
    /// Row block: the packed `MC × KC` block of `lhs` lives in L2.
    const MC: usize;
    /// Column block: the packed `KC × NC` block of `rhs` lives in L2 and the shared L3.
    const NC: usize;
    /// Lanes [`transpose_steps`](Arch::transpose_steps) handles at a time (at most 16).
    const TRANSPOSE: usize;

    /// The tile width for a result of `n` columns.
    fn tile_width(n: usize) -> usize;

    /// [`run_with`] at `p`'s tile width ([`tile_width`](Arch::tile_width) of `p.n`).
    ///
    /// # Safety
    ///
    /// As for [`run`].
    unsafe fn run_tiles(p: &Problem, threads: usize);

    /// Packs `a[i0..i0 + mc, p0..p0 + kc]` into panels of `MR` rows ([`pack_a`]).
    ///
    /// # Safety
    ///
    /// As for [`pack_a`].
    unsafe fn pack_a(a: View, i0: usize, mc: usize, p0: usize, kc: usize, dst: *mut f32);

    /// For `p < kc` and `l < width ≤ TRANSPOSE`: `out[p·stride + l] = from[l·ls + p]` for the
    /// `live` first lanes, zero for the others (a block of a panel whose steps are contiguous
    /// in the source).
    ///
    /// # Safety
    ///
    /// Every `from[l·ls + p]` with `l < live`, `p < kc` is valid, `out[p·stride + l]` writable
    /// for `l < width`.
    unsafe fn transpose_steps(
        from: *const f32,
        ls: isize,
        live: usize,
        width: usize,
        kc: usize,
        out: *mut f32,
        stride: usize,
    );

    /// One tile: `Σ_p a[p, ..] ⊗ b[p, ..]` over `kc` steps of a packed `lhs` panel (`MR`
    /// floats a step) and a packed `rhs` panel (`N` floats a step), stored through `tile` as
    /// the [module docs](self) say (`tile.alpha`, `tile.accumulate`).
    ///
    /// # Safety
    ///
    /// `a` holds `kc·MR` floats and `b` `kc·N`; the `mr × nr` elements of `tile` are valid for
    /// reads and writes.
    unsafe fn kernel<const N: usize>(kc: usize, a: *const f32, b: *const f32, tile: &Tile);
}

/// The number of result elements the tiles of an `m × n` result cover on `A`, padding
/// included.
fn padded_area<A: Arch>(m: usize, n: usize) -> usize {
    let w = A::tile_width(n);
    m.div_ceil(A::MR) * A::MR * n.div_ceil(w) * w
}

/// Computes `p` with `A`'s kernels on up to `threads` threads.
///
/// The microkernel writes whole columns of a tile fastest: it gets a column-major result,
/// computing `cᵀ = bᵀ·aᵀ` when `c` is stored row by row. A column-major result is transposed
/// too where that pads the tiles much less (`m = 50` rows pad to 64 on AVX-512, `n = 50`
/// columns fit five tiles of 10); its tiles are then stored row by row.
///
/// # Safety
///
/// `p` describes valid, non-empty matrices (with `c` writable and not overlapping `a` or `b`)
/// and the CPU runs `A`.
unsafe fn run<A: Arch>(p: Problem, threads: usize) {
    let row_major = p.c.rs != 1 && p.c.cs == 1;
    let pads_less = p.c.rs == 1 && padded_area::<A>(p.n, p.m) * 10 < padded_area::<A>(p.m, p.n) * 9;
    let p = if row_major || pads_less {
        p.transposed()
    } else {
        p
    };
    // SAFETY: passed on from the caller.
    unsafe { A::run_tiles(&p, threads) }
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

/// Splits `p` over `threads` threads (fewer when the product is small) and computes it with
/// tiles of `N` columns.
///
/// # Safety
///
/// As for [`run`].
unsafe fn run_with<A: Arch, const N: usize>(p: &Problem, threads: usize) {
    let work = p.m * p.n * p.k;
    let by_cols = p.n >= p.m;
    let (len, unit) = if by_cols { (p.n, N) } else { (p.m, A::MR) };
    let units = len.div_ceil(unit);
    let threads = threads
        .min(units)
        .min((work / MIN_WORK_PER_THREAD).max(1))
        .max(1);
    if threads == 1 {
        // SAFETY: passed on from the caller.
        unsafe { sequential::<A, N>(p) };
        return;
    }
    // SAFETY: passed on from the caller.
    if unsafe { together::<A, N>(p, threads, by_cols) } {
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
            unsafe { sequential::<A, N>(&sub) };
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
unsafe fn together<A: Arch, const N: usize>(p: &Problem, threads: usize, by_cols: bool) -> bool {
    if threads > MAX_SHARES {
        return false;
    }
    let (kc_step, mc_step, nc_step) = steps::<A, N>(p);
    // `rhs` panels are packed in groups that cover whole cache lines (`4·12` columns are
    // three lines of a row-major `rhs`), so that no line is read by two threads.
    let b_group = 16 / gcd(N, 16);
    BUFFERS.with(|bufs| {
        let (pa, pb) = bufs
            .borrow_mut()
            .blocks::<N>(A::MR, kc_step, mc_step, nc_step);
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
                        let mc_panels = mc.div_ceil(A::MR);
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
                                    pack_b::<A, N>(
                                        p.b,
                                        pc,
                                        kc,
                                        jc + first,
                                        cols,
                                        pb.add(first * kc),
                                    )
                                };
                            });
                        }
                        phase.items(t, Phase::PACK_A, mc_panels, |r| {
                            let mr = A::MR;
                            let rows = mr.min(mc - r * mr);
                            // SAFETY: as for `pack_b`, with `a` and `pa`.
                            unsafe {
                                A::pack_a(p.a, ic + r * mr, rows, pc, kc, pa.add(r * mr * kc))
                            };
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
                                unsafe { tiles::<A, N>(&p, &block, (0, mc_panels), (j, j + 1)) };
                            });
                        } else {
                            // Rows in pairs of panels: the `rhs` panel stays in L1 over both.
                            phase.items(t, Phase::TILES, mc_panels.div_ceil(2), |r| {
                                let rows = (2 * r, (2 * r + 2).min(mc_panels));
                                // SAFETY: as above, with row panels.
                                unsafe { tiles::<A, N>(&p, &block, rows, (0, nc_panels)) };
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
    /// whole panels (tiles of `mr` rows and `N` columns), each aligned to 64 bytes.
    fn blocks<const N: usize>(
        &mut self,
        mr: usize,
        kc: usize,
        mc: usize,
        nc: usize,
    ) -> (*mut f32, *mut f32) {
        (
            aligned(&mut self.a, mc.div_ceil(mr) * mr * kc),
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
unsafe fn sequential<A: Arch, const N: usize>(p: &Problem) {
    let (kc_step, mc_step, nc_step) = steps::<A, N>(p);
    BUFFERS.with(|bufs| {
        let (pa, pb) = bufs
            .borrow_mut()
            .blocks::<N>(A::MR, kc_step, mc_step, nc_step);
        for jc in (0..p.n).step_by(nc_step) {
            let nc = nc_step.min(p.n - jc);
            for pc in (0..p.k).step_by(kc_step) {
                let kc = kc_step.min(p.k - pc);
                // SAFETY: the block lies within `b`, and `pb` has room for
                // `nc.div_ceil(N)·N·kc` floats.
                unsafe { pack_b::<A, N>(p.b, pc, kc, jc, nc, pb) };
                let accumulate = p.accumulate || pc > 0;
                for ic in (0..p.m).step_by(mc_step) {
                    let mc = mc_step.min(p.m - ic);
                    // SAFETY: as for `pack_b`, with `pa`.
                    unsafe { A::pack_a(p.a, ic, mc, pc, kc, pa) };
                    let block = Block {
                        pa,
                        pb,
                        kc,
                        accumulate,
                        rows: (ic, mc),
                        cols: (jc, nc),
                    };
                    // SAFETY: both blocks are packed; passed on from the caller.
                    let panels = (mc.div_ceil(A::MR), nc.div_ceil(N));
                    unsafe { tiles::<A, N>(p, &block, (0, panels.0), (0, panels.1)) };
                }
            }
        }
    });
}

/// The block sizes `(kc, mc, nc)` of a product on `A` with tiles of `N` columns: blocks of
/// equal size (whole panels), so that no block is a short remainder. The `k` blocking is
/// [`k_step`], the same on every instruction set: it decides the order of the additions.
fn steps<A: Arch, const N: usize>(p: &Problem) -> (usize, usize, usize) {
    (
        k_step(p.k),
        balanced(p.m, A::MC, A::MR),
        balanced(p.n, A::NC, N),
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
unsafe fn tiles<A: Arch, const N: usize>(
    p: &Problem,
    block: &Block,
    rows: (usize, usize),
    cols: (usize, usize),
) {
    let (kc, (ic, mc), (jc, nc)) = (block.kc, block.rows, block.cols);
    for jr in (cols.0 * N..(cols.1 * N).min(nc)).step_by(N) {
        let nr = N.min(nc - jr);
        let bp = block.pb.wrapping_add(jr * kc);
        for ir in (rows.0 * A::MR..(rows.1 * A::MR).min(mc)).step_by(A::MR) {
            let mr = A::MR.min(mc - ir);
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
            // `mr × nr` elements lie within `c`; the CPU runs `A` (the caller's promise).
            unsafe { A::kernel::<N>(kc, ap, bp, &tile) };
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
/// The block lies within `a`; `dst` has room for `mc.div_ceil(MR)·MR·kc` floats; the CPU runs
/// `A`.
unsafe fn pack_a<A: Arch, const MR: usize>(
    a: View,
    i0: usize,
    mc: usize,
    p0: usize,
    kc: usize,
    dst: *mut f32,
) {
    let src = a
        .ptr
        .wrapping_offset(i0 as isize * a.rs + p0 as isize * a.cs);
    // SAFETY: passed on from the caller, with lanes = rows and steps = columns.
    unsafe { pack::<A, MR>(src, a.rs, a.cs, mc, kc, dst) }
}

/// Packs `b[p0..p0 + kc, j0..j0 + nc]` into panels of `N` columns: panel `s`, step `p`,
/// column `j` at `dst[s·N·kc + p·N + j]`, columns past `nc` zero.
///
/// # Safety
///
/// The block lies within `b`; `dst` has room for `nc.div_ceil(N)·N·kc` floats; the CPU runs
/// `A`.
unsafe fn pack_b<A: Arch, const N: usize>(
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
    unsafe { pack::<A, N>(src, b.cs, b.rs, nc, kc, dst) }
}

/// Packs `lanes` lanes of `kc` steps, element `(l, p)` at `src + l·ls + p·ss`, into panels of
/// `W` lanes: panel `s`, step `p`, lane `l` at `dst[s·W·kc + p·W + l]`, lanes past `lanes`
/// zero.
///
/// The loops follow the layout, so that each cache line read is used whole while it is in L1:
/// with contiguous lanes, eight steps at a time across all panels (a panel's `W` lanes are a
/// part of a line, the next panel reads the rest); with contiguous steps, blocks of
/// [`Arch::TRANSPOSE`] lanes transposed in registers ([`Arch::transpose_steps`]).
///
/// # Safety
///
/// Every `(l, p)` with `l < lanes`, `p < kc` is a valid element; `dst` has room for
/// `lanes.div_ceil(W)·W·kc` floats; the CPU runs `A`.
unsafe fn pack<A: Arch, const W: usize>(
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
            // Steps contiguous: blocks of lanes transposed in registers.
            let t = A::TRANSPOSE;
            for s in 0..panels {
                let n = W.min(lanes - s * W);
                let panel = dst.add(s * W * kc);
                for v in 0..W.div_ceil(t) {
                    let first = s * W + v * t;
                    let width = (W - v * t).min(t);
                    let live = n.saturating_sub(v * t).min(width);
                    let from = src.offset(first as isize * ls);
                    A::transpose_steps(from, ls, live, width, kc, panel.add(v * t), W);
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

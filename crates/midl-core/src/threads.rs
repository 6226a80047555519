//! How many threads midl-core's products and element-wise passes may use. One by default, so
//! that runs are bit-for-bit reproducible; a run config may raise it (`threads = 2`), trading
//! determinism across thread counts for speed (element-wise passes give the same bits with any
//! count; products are reproducible for a given count).

use std::marker::PhantomData;
use std::num::NonZeroUsize;
use std::ops::Range;
use std::sync::atomic::{AtomicUsize, Ordering};

use faer::{Mat, Par};

use crate::gemm::{Shares, MAX_SHARES};

static THREADS: AtomicUsize = AtomicUsize::new(1);

/// Sets the number of threads products and element-wise passes use from now on (`0` is taken
/// as `1`).
pub fn set_threads(n: usize) {
    THREADS.store(n.max(1), Ordering::Relaxed);
}

/// The number of threads set by [`set_threads`] (1 unless changed).
pub fn threads() -> usize {
    THREADS.load(Ordering::Relaxed)
}

/// The faer parallelism that matches [`threads`].
pub fn par() -> Par {
    match threads() {
        1 => Par::Seq,
        n => Par::Rayon(NonZeroUsize::new(n).expect("n > 1")),
    }
}

/// Fewest elements an element-wise pass must touch before it is split over threads: below
/// it, handing work to a worker (some microseconds) costs more than it saves.
const PAR_MIN_ELEMENTS: usize = 1 << 16;

/// Pieces of an element-wise pass per thread: a thread slowed down by another process on its
/// core leaves the pieces of its share it has not begun to the others.
const PIECES_PER_THREAD: usize = 8;

/// Runs `f` on ranges of column indices that together cover `0..cols` once: one range on one
/// thread, or, with [`threads`] above one and at least [`PAR_MIN_ELEMENTS`] elements
/// (`rows · cols`), on midl-core's worker threads (the product kernel's pool, at most
/// [`MAX_SHARES`] of them): the columns are cut into [`PIECES_PER_THREAD`] ranges per thread,
/// each thread takes the ranges of its own contiguous share, then those of the others' it
/// finds not begun ([`Shares`]). Each column is processed by one thread exactly as one thread
/// would, so an element-wise op gives the same bits whatever the thread count.
pub(crate) fn for_col_ranges(cols: usize, rows: usize, f: &(dyn Fn(Range<usize>) + Sync)) {
    let n = threads()
        .min(MAX_SHARES)
        .min(cols)
        .min((rows.saturating_mul(cols) / PAR_MIN_ELEMENTS).max(1));
    if n <= 1 {
        f(0..cols);
        return;
    }
    let pieces = (n * PIECES_PER_THREAD).min(cols);
    let shares = Shares::new(n);
    crate::gemm::parallel(n, &|t| {
        shares.items(t, pieces, |i| f(cols * i / pieces..cols * (i + 1) / pieces));
    });
}

/// The columns of a matrix, writable from several threads at once, each column by one of
/// them ([`for_col_ranges`]).
pub(crate) struct ColsMut<'a, T> {
    ptr: *mut T,
    col_stride: usize,
    rows: usize,
    cols: usize,
    _borrow: PhantomData<&'a mut Mat<T>>,
}

// SAFETY: a `ColsMut` hands out columns only through the `unsafe` [`ColsMut::col`], whose
// caller guarantees that no two threads hold the same column; the matrix stays borrowed
// mutably for `'a`.
unsafe impl<T: Send> Sync for ColsMut<'_, T> {}

impl<'a, T> ColsMut<'a, T> {
    /// The columns of `m`.
    pub(crate) fn new(m: &'a mut Mat<T>) -> Self {
        Self {
            ptr: m.as_ptr_mut(),
            col_stride: m.col_stride().unsigned_abs(),
            rows: m.nrows(),
            cols: m.ncols(),
            _borrow: PhantomData,
        }
    }

    /// Column `j`, contiguous.
    ///
    /// # Safety
    ///
    /// No other reference to column `j` is alive while the returned one is.
    #[allow(clippy::mut_from_ref)] // handing out disjoint columns is the point
    pub(crate) unsafe fn col(&self, j: usize) -> &mut [T] {
        assert!(j < self.cols, "ColsMut: column {j} of {}", self.cols);
        // SAFETY: `Mat` stores each of its `cols` columns as `rows` contiguous elements
        // `col_stride` apart, alive and mutably borrowed for `'a`; exclusivity is the
        // caller's.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(j * self.col_stride), self.rows) }
    }
}

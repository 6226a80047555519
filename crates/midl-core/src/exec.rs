//! [`Exec`]: how midl-core runs a piece of work, handed down each call path as faer hands
//! down its `Par`: the objects that do the work (a [`Tape`](crate::Tape), an
//! [`MlpWorkspace`](crate::nn::MlpWorkspace), an [`Adam`](crate::optim::Adam)) each carry one,
//! and the products of [`gemm`](crate::gemm) take one as an argument. There is no process-wide
//! setting, so two runs in one process, each with its own objects, never change each other.
//!
//! One thread is the default. Element-wise passes give the same bits on any number of threads
//! (each column is computed by one thread exactly as one thread would), and so do the products
//! of midl's own kernel ([`gemm`](crate::gemm)); faer's products, cut into ranges of columns,
//! may round differently with another thread count.

use std::marker::PhantomData;
use std::num::NonZeroUsize;
use std::ops::Range;

use faer::{Mat, Par};

use crate::gemm::{Shares, MAX_SHARES};

/// How a piece of work runs: on how many threads. Small and `Copy`; pass it by value.
///
/// ```
/// use midl_core::{Exec, Tape};
/// let two = Exec::new(2);
/// let tape = Tape::<f32>::with_exec(two);
/// assert_eq!(tape.exec().threads(), 2);
/// assert_eq!(Exec::default(), Exec::new(1));
/// ```
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Exec {
    threads: NonZeroUsize,
}

impl Exec {
    /// On the calling thread alone (the default).
    pub const SEQ: Exec = Exec {
        threads: NonZeroUsize::MIN,
    };

    /// On `threads` threads: the calling one and `threads − 1` of midl-core's workers.
    ///
    /// # Panics
    ///
    /// If `threads` is 0 (a config validates its thread count before it gets here).
    #[track_caller]
    pub fn new(threads: usize) -> Exec {
        let threads = NonZeroUsize::new(threads).expect("Exec::new: threads must be at least 1");
        Exec { threads }
    }

    /// The number of threads.
    pub fn threads(self) -> usize {
        self.threads.get()
    }

    /// The same on `threads` threads (as [`Exec::new`]).
    #[track_caller]
    pub fn with_threads(self, threads: usize) -> Exec {
        Exec {
            threads: Exec::new(threads).threads,
        }
    }

    /// The matching faer parallelism, for the faer routines midl-core calls.
    pub fn faer_par(self) -> Par {
        match self.threads() {
            1 => Par::Seq,
            _ => Par::Rayon(self.threads),
        }
    }
}

impl Default for Exec {
    fn default() -> Self {
        Exec::SEQ
    }
}

/// Fewest elements an element-wise pass must touch before it is split over threads: below
/// it, handing work to a worker (some microseconds) costs more than it saves.
const PAR_MIN_ELEMENTS: usize = 1 << 16;

/// Pieces of an element-wise pass per thread: a thread slowed down by another process on its
/// core leaves the pieces of its share it has not begun to the others.
const PIECES_PER_THREAD: usize = 8;

/// Runs `f` on ranges of column indices that together cover `0..cols` once: one range on one
/// thread, or, with `exec`'s threads above one and at least [`PAR_MIN_ELEMENTS`] elements
/// (`rows · cols`), on midl-core's worker threads (the product kernel's pool, at most
/// [`MAX_SHARES`] of them): the columns are cut into [`PIECES_PER_THREAD`] ranges per thread,
/// each thread takes the ranges of its own contiguous share, then those of the others' it
/// finds not begun ([`Shares`]). Each column is processed by one thread exactly as one thread
/// would, so an element-wise op gives the same bits whatever the thread count.
pub(crate) fn for_col_ranges(
    exec: Exec,
    cols: usize,
    rows: usize,
    f: &(dyn Fn(Range<usize>) + Sync),
) {
    let n = exec
        .threads()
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

//! [`Exec`]: how midl-core runs a piece of work, handed down each call path as faer hands
//! down its `Par`: the objects that do the work (a [`Tape`](crate::Tape), an
//! [`MlpWorkspace`](crate::nn::MlpWorkspace), an [`Adam`](crate::optim::Adam)) each carry one,
//! and the products of [`gemm`](crate::gemm) take one as an argument. There is no process-wide
//! setting, so two runs in one process, each with its own objects, never change each other.
//!
//! One thread and the widest instruction set this CPU has ([`Isa`]) are the default. Neither
//! changes the bits: element-wise passes compute each column on one thread exactly as one
//! thread would, and the `f32` products ([`gemm`](crate::gemm)) sum each element in one order,
//! whatever the thread count and the vector width.

use std::marker::PhantomData;
use std::num::NonZeroUsize;
use std::ops::Range;

use faer::{Mat, Par};

use crate::gemm::{Shares, MAX_SHARES};
use crate::{Error, Result};

/// The instruction set of midl-core's kernels: the `f32` products ([`gemm`](crate::gemm)) and
/// the element-wise passes of a [`Tape`](crate::Tape) and an
/// [`MlpWorkspace`](crate::nn::MlpWorkspace). Every one gives the same bits (each sum runs in
/// one order whatever the vector width); they differ in speed only.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Isa {
    /// AVX-512F (x86-64), with the AVX2 and FMA such CPUs have: 16 floats per register.
    Avx512,
    /// AVX2 with FMA (x86-64): 8 floats per register.
    Avx2,
    /// Plain Rust, for any CPU (vectorised where the compiler can; fused multiply-adds through
    /// `f32::mul_add`, a call into the C library where the target lacks them).
    Portable,
}

impl Isa {
    /// Every instruction set, widest first.
    pub const ALL: [Isa; 3] = [Isa::Avx512, Isa::Avx2, Isa::Portable];

    /// The widest instruction set this CPU runs (detected once by the standard library, then
    /// cached): what an [`Exec`] uses unless told otherwise.
    pub fn widest() -> Isa {
        Isa::ALL
            .into_iter()
            .find(|isa| isa.is_available())
            .unwrap_or(Isa::Portable)
    }

    /// Whether this CPU runs the instruction set.
    pub fn is_available(self) -> bool {
        match self {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            Isa::Avx512 | Isa::Avx2 => false,
            Isa::Portable => true,
        }
    }

    /// The lower-case name: `avx512`, `avx2` or `portable`.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Portable => "portable",
        }
    }

    /// The instruction set of that [`name`](Self::name), if any.
    pub fn from_name(name: &str) -> Option<Isa> {
        Isa::ALL.into_iter().find(|isa| isa.name() == name)
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How a piece of work runs: on how many threads, and with which instruction set's kernels.
/// Small and `Copy`; pass it by value.
///
/// Neither changes the result: any thread count and any [`Isa`] give the same bits.
///
/// ```
/// use midl_core::{Exec, Isa, Tape};
/// let two = Exec::new(2);
/// let tape = Tape::<f32>::with_exec(two);
/// assert_eq!(tape.exec().threads(), 2);
/// assert_eq!(Exec::default(), Exec::new(1));
/// assert_eq!(Exec::SEQ.isa(), Isa::widest());
/// // Force the AVX2 kernels on a CPU that has AVX-512 too (an error where it lacks AVX2):
/// if let Ok(avx2) = Exec::SEQ.with_isa(Isa::Avx2) {
///     assert_eq!(avx2.isa(), Isa::Avx2);
/// }
/// ```
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Exec {
    threads: NonZeroUsize,
    /// `None`: [`Isa::widest`].
    isa: Option<Isa>,
}

impl Exec {
    /// On the calling thread alone, with the widest instruction set (the default).
    pub const SEQ: Exec = Exec {
        threads: NonZeroUsize::MIN,
        isa: None,
    };

    /// On `threads` threads (the calling one and `threads − 1` of midl-core's workers), with
    /// the widest instruction set.
    ///
    /// # Panics
    ///
    /// If `threads` is 0 (a config validates its thread count before it gets here).
    #[track_caller]
    pub fn new(threads: usize) -> Exec {
        let threads = NonZeroUsize::new(threads).expect("Exec::new: threads must be at least 1");
        Exec { threads, isa: None }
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
            ..self
        }
    }

    /// The instruction set the kernels use: the one set by [`with_isa`](Self::with_isa), else
    /// [`Isa::widest`].
    pub fn isa(self) -> Isa {
        self.isa.unwrap_or_else(Isa::widest)
    }

    /// The same with `isa`'s kernels (for instance the AVX2 ones on an AVX-512 CPU, to run
    /// what a CPU without AVX-512 runs).
    ///
    /// # Errors
    ///
    /// [`Error::InvalidInput`] if this CPU does not run `isa`.
    pub fn with_isa(self, isa: Isa) -> Result<Exec> {
        if !isa.is_available() {
            return Err(Error::InvalidInput {
                what: format!("this CPU cannot run midl's {isa} kernels"),
            });
        }
        Ok(Exec {
            isa: Some(isa),
            ..self
        })
    }

    /// The `Exec` that the environment asks for, for benchmarks and examples: `MIDL_THREADS`
    /// threads (1 when unset) and `MIDL_ISA`'s kernels (`avx512`, `avx2` or `portable`; the
    /// widest this CPU runs when unset).
    ///
    /// # Errors
    ///
    /// [`Error::InvalidInput`] naming the variable for a value that is no thread count, no
    /// instruction set, or one this CPU cannot run.
    pub fn from_env() -> Result<Exec> {
        let threads = match std::env::var("MIDL_THREADS") {
            Ok(text) => text
                .parse::<usize>()
                .ok()
                .filter(|&n| n > 0)
                .ok_or_else(|| Error::InvalidInput {
                    what: format!("MIDL_THREADS={text}: expected a thread count of at least 1"),
                })?,
            Err(_) => 1,
        };
        let exec = Exec::new(threads);
        match std::env::var("MIDL_ISA") {
            Ok(name) => {
                let isa = Isa::from_name(&name).ok_or_else(|| Error::InvalidInput {
                    what: format!("MIDL_ISA={name}: expected avx512, avx2 or portable"),
                })?;
                exec.with_isa(isa).map_err(|e| Error::InvalidInput {
                    what: format!("MIDL_ISA={name}: {e}"),
                })
            }
            Err(_) => Ok(exec),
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

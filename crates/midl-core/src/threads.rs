//! How many threads faer may use. One by default, so that runs are bit-for-bit reproducible; a
//! run config may raise it (`threads = 2`), trading determinism across thread counts for speed.

use std::num::NonZeroUsize;
use std::sync::atomic::{AtomicUsize, Ordering};

use faer::Par;

static THREADS: AtomicUsize = AtomicUsize::new(1);

/// Sets the number of threads faer's products use from now on (`0` is taken as `1`).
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

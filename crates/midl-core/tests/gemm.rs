//! `midl_core::gemm::matmul` against a naive `f64` product: random shapes (odd, tiny, and
//! across the kernel's block sizes), every layout of every operand (column-major, row-major,
//! both strides non-unit, rows reversed), `Accum::Add`, `alpha ≠ 1`, one and two threads; the
//! elements around each view stay untouched; results are bitwise reproducible. And to the
//! bit against the order of additions the module documents, on every instruction set this
//! CPU runs (AVX-512, AVX2, portable): each says so on stderr when one cannot run here.

use std::io::Write;

use faer::Accum;
use midl_core::gemm::{self, matmul};
use midl_core::{Exec, Isa, MatMut, MatRef};
use proptest::prelude::*;

/// How an operand is laid out in its buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Layout {
    /// Columns contiguous, with a gap of 3 between them.
    Col,
    /// Rows contiguous (a transposed view), with a gap of 2 between them.
    Row,
    /// Row stride 2, column stride `2·rows + 1`: neither is 1.
    Strided,
    /// Column-major with the rows reversed (row stride −1).
    Reversed,
}

const LAYOUTS: [Layout; 4] = [Layout::Col, Layout::Row, Layout::Strided, Layout::Reversed];

/// A `rows × cols` matrix inside a larger buffer whose other elements are a sentinel.
#[derive(Debug)]
struct Stored {
    buf: Vec<f32>,
    offset: usize,
    rows: usize,
    cols: usize,
    rs: isize,
    cs: isize,
}

/// What the buffer holds outside the matrix, checked afterwards.
const SENTINEL: f32 = 12345.0;

impl Stored {
    fn new(rows: usize, cols: usize, layout: Layout, values: &mut impl FnMut() -> f32) -> Self {
        let (rs, cs, offset, len) = match layout {
            Layout::Col => (1, rows as isize + 3, 0, (rows + 3) * cols.max(1)),
            Layout::Row => (cols as isize + 2, 1, 0, (cols + 2) * rows.max(1)),
            Layout::Strided => (
                2,
                2 * rows as isize + 1,
                0,
                (2 * rows + 1) * cols.max(1) + 1,
            ),
            Layout::Reversed => (-1, rows as isize, rows.saturating_sub(1), rows * cols + 1),
        };
        let mut s = Stored {
            buf: vec![SENTINEL; len + 4],
            offset,
            rows,
            cols,
            rs,
            cs,
        };
        for j in 0..cols {
            for i in 0..rows {
                let at = s.index(i, j);
                s.buf[at] = values();
            }
        }
        s
    }

    fn index(&self, i: usize, j: usize) -> usize {
        (self.offset as isize + i as isize * self.rs + j as isize * self.cs) as usize
    }

    fn get(&self, i: usize, j: usize) -> f32 {
        self.buf[self.index(i, j)]
    }

    fn view(&self) -> MatRef<'_, f32> {
        // SAFETY: every `(i, j)` of the view maps into `buf` (see `new`), which outlives it.
        unsafe {
            MatRef::from_raw_parts(
                self.buf.as_ptr().add(self.offset),
                self.rows,
                self.cols,
                self.rs,
                self.cs,
            )
        }
    }

    fn view_mut(&mut self) -> MatMut<'_, f32> {
        // SAFETY: as for `view`, and the elements of the view are distinct.
        unsafe {
            MatMut::from_raw_parts_mut(
                self.buf.as_mut_ptr().add(self.offset),
                self.rows,
                self.cols,
                self.rs,
                self.cs,
            )
        }
    }

    /// Whether every element outside the matrix still holds the sentinel.
    fn outside_untouched(&self) -> bool {
        let mut inside = vec![false; self.buf.len()];
        for j in 0..self.cols {
            for i in 0..self.rows {
                inside[self.index(i, j)] = true;
            }
        }
        self.buf
            .iter()
            .zip(&inside)
            .all(|(&v, &ins)| ins || v == SENTINEL)
    }
}

/// A small deterministic generator of values in `[-1, 1)`.
fn values(seed: u64) -> impl FnMut() -> f32 {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        ((s >> 40) as f32) / (1u64 << 23) as f32 - 1.0
    }
}

fn par(threads: usize) -> Exec {
    Exec::new(threads)
}

/// `threads` threads on `isa`'s kernels, or `None` (said on stderr, past the test harness's
/// capture, so that a passing run shows it too) where this CPU does not run `isa`.
fn on(isa: Isa, threads: usize) -> Option<Exec> {
    match Exec::new(threads).with_isa(isa) {
        Ok(exec) => Some(exec),
        Err(_) => {
            let _ = writeln!(
                std::io::stderr(),
                "gemm tests: this CPU has no {isa}: midl's {isa} kernel was NOT exercised"
            );
            None
        }
    }
}

/// One product checked against `f64`: the error of each element within `(k + 4)·ε` times the
/// sum of the magnitudes of its terms (the standard bound for a sum of `k` products, Higham,
/// "Accuracy and Stability of Numerical Algorithms", 2nd ed., §3.1, plus the scaling and the
/// final addition), and the buffer outside `dst` untouched.
#[allow(clippy::too_many_arguments)]
fn check(
    m: usize,
    k: usize,
    n: usize,
    layouts: [Layout; 3],
    accum: Accum,
    alpha: f32,
    threads: usize,
    seed: u64,
) -> Result<(), TestCaseError> {
    check_on(m, k, n, layouts, accum, alpha, par(threads), seed)
}

/// [`check`] on `exec`.
#[allow(clippy::too_many_arguments)]
fn check_on(
    m: usize,
    k: usize,
    n: usize,
    layouts: [Layout; 3],
    accum: Accum,
    alpha: f32,
    exec: Exec,
    seed: u64,
) -> Result<(), TestCaseError> {
    let threads = exec.threads();
    let mut v = values(seed);
    let a = Stored::new(m, k, layouts[0], &mut v);
    let b = Stored::new(k, n, layouts[1], &mut v);
    let mut c = Stored::new(m, n, layouts[2], &mut v);
    let before: Vec<f32> = (0..m * n).map(|x| c.get(x % m, x / m)).collect();
    matmul(c.view_mut(), accum, a.view(), b.view(), alpha, exec);
    let eps = f32::EPSILON as f64;
    let add = matches!(accum, Accum::Add);
    for j in 0..n {
        for i in 0..m {
            let (mut s, mut mag) = (0.0f64, 0.0f64);
            for p in 0..k {
                let t = a.get(i, p) as f64 * b.get(p, j) as f64;
                s += t;
                mag += t.abs();
            }
            let c0 = if add { before[j * m + i] as f64 } else { 0.0 };
            let want = c0 + alpha as f64 * s;
            let bound =
                (k as f64 + 4.0) * eps * (alpha.abs() as f64 * mag + c0.abs()) + f64::MIN_POSITIVE;
            let got = c.get(i, j) as f64;
            prop_assert!(
                (got - want).abs() <= bound,
                "{m}x{k}x{n} {layouts:?} {accum:?} alpha {alpha} threads {threads} {}: \
                 ({i}, {j}) = {got}, want {want} (bound {bound:e})",
                exec.isa()
            );
        }
    }
    prop_assert!(
        c.outside_untouched(),
        "{m}x{k}x{n} {layouts:?}: wrote outside dst"
    );
    Ok(())
}

fn layout() -> impl Strategy<Value = Layout> {
    prop::sample::select(LAYOUTS.to_vec())
}

fn accum() -> impl Strategy<Value = Accum> {
    prop_oneof![Just(Accum::Replace), Just(Accum::Add)]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 160, ..ProptestConfig::default() })]

    /// Small and odd shapes, with edges in every direction.
    #[test]
    fn matches_f64_on_random_shapes(
        m in 1usize..150,
        k in 1usize..300,
        n in 1usize..150,
        layouts in [layout(), layout(), layout()],
        accum in accum(),
        alpha in prop_oneof![Just(1.0f32), -2.0f32..2.0],
        threads in 1usize..=2,
        seed in any::<u64>(),
    ) {
        check(m, k, n, layouts, accum, alpha, threads, seed)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    /// Shapes of several tiles and `k` blocks.
    #[test]
    fn matches_f64_on_kernel_shapes(
        m in 40usize..200,
        k in 180usize..600,
        n in 40usize..200,
        layouts in [layout(), layout(), layout()],
        accum in accum(),
        alpha in -2.0f32..2.0,
        threads in 1usize..=2,
        seed in any::<u64>(),
    ) {
        prop_assert!(gemm::uses_own_kernel::<f32>());
        check(m, k, n, layouts, accum, alpha, threads, seed)?;
    }
}

#[test]
fn every_layout_combination_at_block_edges() {
    // Partial tiles on both sides (33 = MR + 1, 13 = NR + 1), more than one KC block (257).
    let mut case = 0;
    for la in LAYOUTS {
        for lb in LAYOUTS {
            for lc in LAYOUTS {
                for accum in [Accum::Replace, Accum::Add] {
                    case += 1;
                    let threads = 1 + case % 2;
                    check(65, 257, 61, [la, lb, lc], accum, 0.75, threads, case as u64)
                        .unwrap_or_else(|e| panic!("{e}"));
                }
            }
        }
    }
}

#[test]
fn large_shapes_cross_every_block() {
    // Beyond MC = 512 rows, KC = 256 steps and NC = 2048 columns, with partial tiles.
    let l = [Layout::Col, Layout::Col, Layout::Col];
    check(545, 70, 33, l, Accum::Add, 1.5, 2, 1).unwrap_or_else(|e| panic!("{e}"));
    check(40, 520, 45, l, Accum::Replace, 1.0, 1, 2).unwrap_or_else(|e| panic!("{e}"));
    check(9, 30, 2061, l, Accum::Replace, -1.0, 2, 3).unwrap_or_else(|e| panic!("{e}"));
    let t = [Layout::Row, Layout::Row, Layout::Row];
    check(37, 600, 530, t, Accum::Add, 0.5, 2, 4).unwrap_or_else(|e| panic!("{e}"));
}

#[test]
fn column_major_products_split_over_two_threads() {
    // With every matrix column-major: midl's kernel in `f32` (the same bits on one and two
    // threads), faer in `f64`, each part on this module's threads: split by columns (n ≥ m) or
    // by rows, big enough to be split (≥ 2²² multiply-adds).
    for (m, k, n) in [(300, 200, 100), (100, 300, 700)] {
        let a = faer::Mat::<f64>::from_fn(m, k, |i, j| ((i * 7 + j * 3) % 11) as f64 - 5.0);
        let b = faer::Mat::<f64>::from_fn(k, n, |i, j| ((i * 5 + j) % 13) as f64 / 3.0 - 2.0);
        let product = |threads| {
            let mut c = faer::Mat::<f64>::from_fn(m, n, |i, j| (i + j) as f64);
            matmul(
                c.as_mut(),
                Accum::Add,
                a.as_ref(),
                b.as_ref(),
                0.5,
                par(threads),
            );
            c
        };
        let (one, two) = (product(1), product(2));
        let worst = (0..n)
            .flat_map(|j| (0..m).map(move |i| (i, j)))
            .map(|(i, j)| (one[(i, j)] - two[(i, j)]).abs() / (1.0 + one[(i, j)].abs()))
            .fold(0.0, f64::max);
        assert!(
            worst < 1e-12,
            "f64 {m}x{k}x{n}: two threads differ by {worst}"
        );
    }
    let l = [Layout::Col; 3];
    for (m, k, n, accum) in [
        (64, 1024, 256, Accum::Replace),
        (300, 200, 100, Accum::Add),
        (129, 257, 131, Accum::Add),
    ] {
        check(m, k, n, l, accum, 0.75, 2, 5).unwrap_or_else(|e| panic!("{e}"));
        let want = bits(m, k, n, l, 1, 7);
        assert_eq!(bits(m, k, n, l, 2, 7), want, "{m}x{k}x{n}: two threads");
        assert_eq!(bits(m, k, n, l, 2, 7), want, "{m}x{k}x{n}: second call");
    }
}

#[test]
fn every_tile_width() {
    // AVX-512: 12 columns as a rule; 14, 10 or 8 where 12 would pad more than 4%; narrower
    // results their own width. AVX2 and portable: 6, else 5 or 4.
    let ns = [1024, 50, 56, 40, 60, 13, 5, 1];
    let widths = |isa| ns.map(|n| gemm::tile_width(isa, n));
    assert_eq!(widths(Isa::Avx512), [12, 10, 14, 10, 12, 14, 5, 1]);
    assert_eq!(widths(Isa::Avx2), [6, 5, 4, 5, 6, 5, 5, 1]);
    assert_eq!(widths(Isa::Portable), widths(Isa::Avx2));
    for isa in [Isa::Avx512, Isa::Avx2] {
        for (n, seed) in [
            (50, 1),
            (56, 2),
            (40, 3),
            (13, 4),
            (16, 5),
            (7, 6),
            (3, 7),
            (1, 8),
        ] {
            for layouts in [
                [Layout::Col; 3],
                [Layout::Row, Layout::Col, Layout::Strided],
            ] {
                for threads in [1, 2] {
                    let Some(exec) = on(isa, threads) else {
                        continue;
                    };
                    check_on(300, 260, n, layouts, Accum::Add, -0.5, exec, seed)
                        .unwrap_or_else(|e| panic!("{e}"));
                }
            }
        }
    }
}

#[test]
fn replace_ignores_what_dst_held() {
    // NaN in `dst` must not reach the result with `Accum::Replace`.
    let mut v = values(7);
    let a = Stored::new(64, 128, Layout::Col, &mut v);
    let b = Stored::new(128, 64, Layout::Col, &mut v);
    for threads in [1, 2] {
        let mut c = Stored::new(64, 64, Layout::Col, &mut || f32::NAN);
        matmul(
            c.view_mut(),
            Accum::Replace,
            a.view(),
            b.view(),
            1.0,
            par(threads),
        );
        assert!((0..64).all(|j| (0..64).all(|i| c.get(i, j).is_finite())));
    }
}

/// The bits of `dst` after one product.
fn bits(m: usize, k: usize, n: usize, layouts: [Layout; 3], threads: usize, seed: u64) -> Vec<u32> {
    let mut v = values(seed);
    let a = Stored::new(m, k, layouts[0], &mut v);
    let b = Stored::new(k, n, layouts[1], &mut v);
    let mut v = values(seed + 1);
    let mut c = Stored::new(m, n, layouts[2], &mut v);
    matmul(
        c.view_mut(),
        Accum::Add,
        a.view(),
        b.view(),
        0.5,
        par(threads),
    );
    (0..n)
        .flat_map(|j| (0..m).map(move |i| (i, j)))
        .map(|(i, j)| c.get(i, j).to_bits())
        .collect()
}

#[test]
fn bitwise_reproducible_across_calls_threads_and_layouts() {
    for (m, k, n) in [
        (100, 700, 90),
        (300, 64, 40),
        (64, 1024, 256),
        (200, 300, 50),
        (50, 400, 300),
    ] {
        let col = [Layout::Row, Layout::Col, Layout::Col];
        let want = bits(m, k, n, col, 1, 11);
        assert_eq!(bits(m, k, n, col, 1, 11), want, "{m}x{k}x{n}: second call");
        assert_eq!(bits(m, k, n, col, 2, 11), want, "{m}x{k}x{n}: two threads");
        let all_col = [Layout::Col; 3];
        assert_eq!(
            bits(m, k, n, all_col, 1, 11),
            want,
            "{m}x{k}x{n}: column-major"
        );
        let row = [Layout::Row, Layout::Strided, Layout::Row];
        assert_eq!(
            bits(m, k, n, row, 1, 11),
            want,
            "{m}x{k}x{n}: other layouts"
        );
        assert_eq!(
            bits(m, k, n, row, 2, 11),
            want,
            "{m}x{k}x{n}: other layouts, two threads"
        );
    }
}

#[test]
fn threads_that_share_packed_blocks_give_the_same_bits() {
    // Several blocks in every dimension (`m` over MC = 640 rows, `k` over KC = 256 steps, `n`
    // over NC = 2048 columns), partial tiles at every edge, and more threads than this
    // machine may have cores: the threads pack each block together and meet at barriers.
    for (m, k, n, layouts) in [
        (700, 600, 2100, [Layout::Row, Layout::Col, Layout::Col]),
        (1300, 300, 90, [Layout::Row, Layout::Strided, Layout::Row]),
        (70, 530, 1500, [Layout::Col, Layout::Row, Layout::Col]),
    ] {
        let want = bits(m, k, n, layouts, 1, 5);
        for threads in [2, 3] {
            assert_eq!(
                bits(m, k, n, layouts, threads, 5),
                want,
                "{m}x{k}x{n}: {threads} threads"
            );
        }
    }
}

#[test]
fn f64_goes_to_faer_unchanged() {
    assert!(!gemm::uses_own_kernel::<f64>());
    let a = faer::Mat::<f64>::from_fn(70, 90, |i, j| (i as f64 - j as f64) / 7.0);
    let b = faer::Mat::<f64>::from_fn(90, 80, |i, j| (i * j % 5) as f64 - 2.0);
    let mut got = faer::Mat::<f64>::zeros(70, 80);
    let mut want = faer::Mat::<f64>::zeros(70, 80);
    matmul(
        got.as_mut(),
        Accum::Replace,
        a.as_ref(),
        b.as_ref(),
        1.5,
        Exec::SEQ,
    );
    faer::linalg::matmul::matmul(
        want.as_mut(),
        Accum::Replace,
        a.as_ref(),
        b.as_ref(),
        1.5,
        faer::Par::Seq,
    );
    assert_eq!(got, want);
}

#[test]
#[should_panic(expected = "matmul: shapes do not match")]
fn mismatched_shapes_panic() {
    let a = faer::Mat::<f32>::zeros(4, 5);
    let b = faer::Mat::<f32>::zeros(6, 3);
    let mut c = faer::Mat::<f32>::zeros(4, 3);
    matmul(
        c.as_mut(),
        Accum::Replace,
        a.as_ref(),
        b.as_ref(),
        1.0,
        Exec::SEQ,
    );
}

/// `c (+)= α·a·b` in the order the module documents: `k` in blocks of `gemm::k_step(k)`, each
/// summed by one chain of `f32::mul_add` from zero, the first block written `s·α` (with
/// `Accum::Replace`) and every other added as `fma(s, α, c)`.
fn in_documented_order(
    a: &Stored,
    b: &Stored,
    c: &[f32],
    (m, k, n): (usize, usize, usize),
    accum: Accum,
    alpha: f32,
) -> Vec<u32> {
    let step = gemm::k_step(k);
    let mut out = Vec::with_capacity(m * n);
    for j in 0..n {
        for i in 0..m {
            let mut v = c[j * m + i];
            for (block, p0) in (0..k).step_by(step).enumerate() {
                let mut s = 0.0f32;
                for p in p0..(p0 + step).min(k) {
                    s = a.get(i, p).mul_add(b.get(p, j), s);
                }
                v = if block == 0 && matches!(accum, Accum::Replace) {
                    s * alpha
                } else {
                    s.mul_add(alpha, v)
                };
            }
            out.push(v.to_bits());
        }
    }
    out
}

/// One product on every instruction set this CPU runs, on `threads` threads, each to the bit
/// the documented order.
#[allow(clippy::too_many_arguments)]
fn check_order(
    m: usize,
    k: usize,
    n: usize,
    layouts: [Layout; 3],
    accum: Accum,
    alpha: f32,
    threads: usize,
    seed: u64,
) -> Result<(), TestCaseError> {
    let mut v = values(seed);
    let a = Stored::new(m, k, layouts[0], &mut v);
    let b = Stored::new(k, n, layouts[1], &mut v);
    let c0 = Stored::new(m, n, layouts[2], &mut v);
    let before: Vec<f32> = (0..m * n).map(|x| c0.get(x % m, x / m)).collect();
    let want = in_documented_order(&a, &b, &before, (m, k, n), accum, alpha);
    for isa in Isa::ALL {
        let Some(exec) = on(isa, threads) else {
            continue;
        };
        let mut c = Stored::new(m, n, layouts[2], &mut values(seed + 1));
        for j in 0..n {
            for i in 0..m {
                let at = c.index(i, j);
                c.buf[at] = before[j * m + i];
            }
        }
        matmul(c.view_mut(), accum, a.view(), b.view(), alpha, exec);
        let got: Vec<u32> = (0..n)
            .flat_map(|j| (0..m).map(move |i| (i, j)))
            .map(|(i, j)| c.get(i, j).to_bits())
            .collect();
        let differ = got.iter().zip(&want).filter(|(g, w)| g != w).count();
        prop_assert!(
            differ == 0,
            "{isa}, {threads} threads, {m}x{k}x{n} {layouts:?} {accum:?} alpha {alpha}: \
             {differ} of {} elements differ from the documented order",
            m * n
        );
        prop_assert!(c.outside_untouched(), "{isa}: wrote outside dst");
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// Every instruction set gives the bits of the documented order: small and odd shapes,
    /// several `k` blocks (`k` up to 600), every layout, one and two threads.
    #[test]
    fn every_instruction_set_gives_the_documented_bits(
        m in 1usize..90,
        k in 1usize..600,
        n in 1usize..90,
        layouts in [layout(), layout(), layout()],
        accum in accum(),
        alpha in prop_oneof![Just(1.0f32), -2.0f32..2.0],
        threads in 1usize..=2,
        seed in any::<u64>(),
    ) {
        check_order(m, k, n, layouts, accum, alpha, threads, seed)?;
    }
}

#[test]
fn every_instruction_set_gives_the_documented_bits_at_training_shapes() {
    // A dynamics MLP's products at a batch of 64 (forward, input and weight gradients), a
    // product over several row and column blocks, and one with `k` in five blocks of 212.
    let (c, r) = (Layout::Col, Layout::Row);
    for (m, k, n, layouts) in [
        (64, 56, 1024, [c, r, c]),
        (64, 1024, 1024, [c, r, c]),
        (64, 1024, 56, [c, c, c]),
        (1024, 64, 1024, [r, c, c]),
        (700, 300, 2100, [r, c, c]),
        (33, 1056, 70, [c, r, r]),
    ] {
        for threads in [1, 2] {
            check_order(m, k, n, layouts, Accum::Add, 0.5, threads, 9)
                .unwrap_or_else(|e| panic!("{e}"));
        }
    }
}

#[test]
fn an_exec_refuses_an_instruction_set_the_cpu_lacks() {
    for isa in Isa::ALL {
        assert_eq!(Exec::SEQ.with_isa(isa).is_ok(), isa.is_available(), "{isa}");
    }
    assert!(Isa::Portable.is_available());
    assert_eq!(Exec::SEQ.isa(), Isa::widest());
    assert!(Isa::widest().is_available());
}

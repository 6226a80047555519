//! Element-wise kernels over contiguous slices: the forward map of each unary op and the
//! product of its derivative with an incoming gradient.
//!
//! The tape calls these on one matrix column at a time (faer stores columns contiguously), so
//! each kernel sees plain slices of equal length.
//!
//! # Speed and the same bits everywhere
//!
//! Every loop here is compiled three times, for AVX-512, for AVX2 with FMA and for the
//! baseline target, and run for the [`Isa`] of the caller's [`Exec`](crate::Exec) (the public
//! functions here: the widest the CPU has). The loops are written so that the compiler
//! vectorises them: no branches in the bodies (selects instead), no calls into libm where an
//! approximation of midl's own exists. The compiler never reorders floating-point arithmetic,
//! so a vector loop computes each element exactly as the scalar loop would, whatever its
//! width; the one instruction-set difference left, whether `a·b + c` is fused, is settled by
//! always fusing (`f32::mul_add`, a call into the C library on a baseline x86-64 build, where
//! it is slow but exact). So every instruction set gives the same bits. The ops without an
//! approximation here (`Log`, `Powf`, `Softplus`, `Mish`, and every op in `f64`) call the C
//! library's functions, which give the same bits wherever the same C library runs.
//!
//! In `f32`, the exponential-based ops (`Exp`, `Elu`, `Tanh`, `Sigmoid`) use polynomial
//! approximations written here instead of the standard library's scalar functions, as PyTorch
//! does. Their accuracy, checked against `f64` in the tests below, is within 2 ulp for `exp`,
//! `expm1` and ELU, and within 3 ulp for `tanh` and the sigmoid, over the range where the
//! result is a normal number (over every 37th `f32`, the worst cases found were 1.2, 1.4, 2.4
//! and 2.8 ulp; glibc's scalar `expf` and `tanhf` reach 0.5 and 2.2). In `f64` every op uses
//! the standard library, so the gradient checks see exactly the functions they differentiate;
//! there the loops are only vectorised.

use core::any::TypeId;

use crate::{Float, Isa};

/// An element-wise function of one input, with its constant parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Unary<T> {
    /// `-x`.
    Neg,
    /// `c·x`.
    Scale(T),
    /// `x + c`.
    AddScalar(T),
    /// `e^x`.
    Exp,
    /// `ln x`.
    Log,
    /// `x²`.
    Square,
    /// `√x`.
    Sqrt,
    /// `|x|` (derivative 0 at 0).
    Abs,
    /// `x^p` for a constant `p`.
    Powf(T),
    /// `min(max(x, lo), hi)`; the gradient passes where `lo ≤ x ≤ hi`, as in PyTorch.
    Clamp(T, T),
    /// `max(x, 0)`.
    Relu,
    /// `x` for `x > 0`, else `α(e^x − 1)`.
    Elu(T),
    /// `tanh x`.
    Tanh,
    /// `1 / (1 + e^−x)`.
    Sigmoid,
    /// `ln(1 + e^x)`, computed as `max(x, 0) + ln(1 + e^−|x|)` so that it never overflows.
    Softplus,
    /// `x · tanh(softplus(x))` (Misra, 2019).
    Mish,
}

// -------------------------------------------------------------------- dispatch

/// A loop nest to run under [`dispatch`]. `run` must be `#[inline(always)]`, so that its body
/// is compiled inside each target-feature wrapper and vectorised for that instruction set.
pub(crate) trait Kernel {
    /// What the kernel returns.
    type Output;
    /// The kernel's body.
    fn run(self) -> Self::Output;
}

/// Runs `k` compiled for `isa` (AVX-512, AVX2 + FMA, or the baseline target).
///
/// `isa` must be one this CPU runs ([`Isa::is_available`]), as an [`Exec`](crate::Exec)'s is;
/// an instruction set it lacks runs the baseline version instead.
#[inline(always)]
pub(crate) fn dispatch<K: Kernel>(isa: Isa, k: K) -> K::Output {
    #[cfg(target_arch = "x86_64")]
    match isa {
        Isa::Avx512 if isa.is_available() => {
            // SAFETY: the CPU has every feature the wrapper is compiled with.
            return unsafe { run_avx512(k) };
        }
        Isa::Avx2 if isa.is_available() => {
            // SAFETY: as above.
            return unsafe { run_avx2(k) };
        }
        _ => {}
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = isa;
    k.run()
}

/// A kernel that is a closure: `vectorized(isa, #[inline(always)] || ..)`. The attribute
/// matters: without it the closure's body may stay a separate function, compiled for the
/// baseline.
pub(crate) struct Closure<F>(F);

impl<R, F: FnOnce() -> R> Kernel for Closure<F> {
    type Output = R;
    #[inline(always)]
    fn run(self) -> R {
        (self.0)()
    }
}

/// Runs `f` compiled for `isa`, as [`dispatch`]. Mark the closure `#[inline(always)]`.
#[inline(always)]
pub(crate) fn vectorized<R>(isa: Isa, f: impl FnOnce() -> R) -> R {
    dispatch(isa, Closure(f))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn run_avx512<K: Kernel>(k: K) -> K::Output {
    k.run()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn run_avx2<K: Kernel>(k: K) -> K::Output {
    k.run()
}

/// `a·b + c`, fused on every instruction set (the same bits on each).
#[inline(always)]
fn madd(a: f32, b: f32, c: f32) -> f32 {
    a.mul_add(b, c)
}

/// The slice as `f32` when `T` is `f32`.
#[inline(always)]
fn as_f32<T: Float>(x: &[T]) -> Option<&[f32]> {
    (TypeId::of::<T>() == TypeId::of::<f32>()).then(|| {
        // SAFETY: `T` is `f32`, so the cast changes nothing but the type's name.
        unsafe { &*(x as *const [T] as *const [f32]) }
    })
}

/// The slice as `f32` when `T` is `f32`, mutably.
#[inline(always)]
fn as_f32_mut<T: Float>(x: &mut [T]) -> Option<&mut [f32]> {
    (TypeId::of::<T>() == TypeId::of::<f32>()).then(|| {
        // SAFETY: `T` is `f32`, as above.
        unsafe { &mut *(x as *mut [T] as *mut [f32]) }
    })
}

// -------------------------------------------------------------------- f32 approximations

/// `log2 e`.
const LOG2E: f32 = core::f32::consts::LOG2_E;
/// `ln 2` rounded to 9 significant bits, so that `n · LN2_HI` is exact for the `n` that occur.
const LN2_HI: f32 = 355.0 / 512.0;
/// `ln 2 − LN2_HI`.
const LN2_LO: f32 = -2.121_944_4e-4;
/// `1.5 · 2²³`: adding it rounds a float of magnitude below `2²²` to an integer, and the
/// integer can be read from the low bits of the sum.
const ROUND: f32 = 12_582_912.0;

/// `1/k!` for `k = 0..=8`, the Taylor coefficients of `e^r`. On `|r| ≤ ln 2 / 2` the first
/// term left out (`r⁸/8!` for `exp`, `r⁹/9!` for `expm1`) is below 0.1 ulp.
const INV_FACT: [f32; 9] = [
    1.0,
    1.0,
    0.5,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5040.0,
    1.0 / 40320.0,
];

/// `x = n ln 2 + r` with `n` an integer and `|r| ≤ ln 2 / 2` (for `|x| < 2²¹`): returns
/// `(n as f32, n, r)`.
#[inline(always)]
fn reduce_ln2(x: f32) -> (f32, i32, f32) {
    let t = madd(x, LOG2E, ROUND);
    let n = t - ROUND;
    let ni = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let r = madd(n, -LN2_HI, x);
    let r = madd(n, -LN2_LO, r);
    (n, ni, r)
}

/// `2^n` for `−127 ≤ n ≤ 127` (`0` for `−127`).
#[inline(always)]
fn pow2i(n: i32) -> f32 {
    f32::from_bits((n.wrapping_add(127) << 23) as u32)
}

/// `e^x` in `f32`, within 2 ulp where the result is normal; `+∞` above 88.72, subnormal or
/// zero below −87.34, NaN for NaN.
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    // Comparisons rather than `max`/`min`, so that NaN passes through.
    let x = if x < -104.0 { -104.0 } else { x };
    let x = if x > 89.0 { 89.0 } else { x };
    let (_, n, r) = reduce_ln2(x);
    let c = &INV_FACT;
    let mut p = c[7];
    for &k in c[..7].iter().rev() {
        p = madd(p, r, k);
    }
    // n ∈ [−150, 129]: two factors keep each power of two a normal number, and the last
    // product rounds once, into the subnormals or to infinity where the result goes there.
    let n1 = n >> 1;
    p * pow2i(n1) * pow2i(n - n1)
}

/// `e^x − 1` in `f32`, within 2 ulp, for `x ≤ 88` (larger `x` is taken as 88); NaN for NaN.
#[inline(always)]
pub(crate) fn expm1_f32(x: f32) -> f32 {
    let x = if x < -88.0 { -88.0 } else { x };
    let x = if x > 88.0 { 88.0 } else { x };
    let (_, n, r) = reduce_ln2(x);
    // e^r − 1 = r + r²·(1/2 + r/6 + … + r⁶/8!).
    let c = &INV_FACT;
    let mut h = c[8];
    for &k in c[2..8].iter().rev() {
        h = madd(h, r, k);
    }
    let q = madd(r * r, h, r);
    // e^x − 1 = 2ⁿ(e^r − 1) + (2ⁿ − 1); exact for n = 0, where cancellation would hurt.
    let s = pow2i(n);
    madd(s, q, s - 1.0)
}

/// `tanh x` in `f32` as `t / (t + 2)` with `t = e^{2|x|} − 1`, within 3 ulp; odd, so `−0`
/// stays `−0`; NaN for NaN.
#[inline(always)]
pub(crate) fn tanh_f32(x: f32) -> f32 {
    let a = x.abs();
    // tanh rounds to 1 beyond 9.01.
    let a = if a > 10.0 { 10.0 } else { a };
    let t = expm1_f32(a + a);
    (t / (t + 2.0)).copysign(x)
}

/// `1 / (1 + e^−x)` in `f32`, within 3 ulp, without overflow for any `x`; NaN for NaN.
#[inline(always)]
pub(crate) fn sigmoid_f32(x: f32) -> f32 {
    let e = exp_f32(-x.abs());
    let d = 1.0 / (1.0 + e);
    if x >= 0.0 {
        d
    } else {
        e * d
    }
}

/// ELU in `f32`: `x` for `x > 0`, else `α·expm1(x)`.
#[inline(always)]
pub(crate) fn elu_f32(alpha: f32, x: f32) -> f32 {
    let e = alpha * expm1_f32(x);
    if x > 0.0 {
        x
    } else {
        e
    }
}

// -------------------------------------------------------------------- exact scalar forms

#[inline(always)]
fn sigmoid<T: Float>(x: T) -> T {
    // Both branches avoid e^x overflow: e^−|x| ≤ 1.
    let e = (-x.abs()).exp();
    if x >= T::ZERO {
        T::ONE / (T::ONE + e)
    } else {
        e / (T::ONE + e)
    }
}

#[inline(always)]
fn softplus<T: Float>(x: T) -> T {
    x.max(T::ZERO) + (-x.abs()).exp().ln_1p()
}

// -------------------------------------------------------------------- forward

/// The slices a forward map reads and writes: two slices, or one in place.
trait Map<T> {
    fn map(self, f: impl Fn(T) -> T);
}

struct Pair<'a, T> {
    x: &'a [T],
    y: &'a mut [T],
}

struct InPlace<'a, T> {
    y: &'a mut [T],
}

impl<T: Float> Map<T> for Pair<'_, T> {
    #[inline(always)]
    fn map(self, f: impl Fn(T) -> T) {
        self.y.iter_mut().zip(self.x).for_each(|(y, &x)| *y = f(x));
    }
}

impl<T: Float> Map<T> for InPlace<'_, T> {
    #[inline(always)]
    fn map(self, f: impl Fn(T) -> T) {
        self.y.iter_mut().for_each(|y| *y = f(*y));
    }
}

/// The `f32` version of an op's parameters (only called when `T` is `f32`, so exact).
fn op_f32<T: Float>(op: Unary<T>) -> Unary<f32> {
    let c = |v: T| v.to_f64() as f32;
    match op {
        Unary::Neg => Unary::Neg,
        Unary::Scale(v) => Unary::Scale(c(v)),
        Unary::AddScalar(v) => Unary::AddScalar(c(v)),
        Unary::Exp => Unary::Exp,
        Unary::Log => Unary::Log,
        Unary::Square => Unary::Square,
        Unary::Sqrt => Unary::Sqrt,
        Unary::Abs => Unary::Abs,
        Unary::Powf(v) => Unary::Powf(c(v)),
        Unary::Clamp(lo, hi) => Unary::Clamp(c(lo), c(hi)),
        Unary::Relu => Unary::Relu,
        Unary::Elu(v) => Unary::Elu(c(v)),
        Unary::Tanh => Unary::Tanh,
        Unary::Sigmoid => Unary::Sigmoid,
        Unary::Softplus => Unary::Softplus,
        Unary::Mish => Unary::Mish,
    }
}

/// Whether the op has an `f32` approximation of its own.
fn has_f32_form<T>(op: Unary<T>) -> bool {
    matches!(
        op,
        Unary::Exp | Unary::Elu(_) | Unary::Tanh | Unary::Sigmoid
    )
}

/// The forward map of `op` over `m`, with the standard library's functions.
#[inline(always)]
fn forward_exact<T: Float, M: Map<T>>(op: Unary<T>, m: M) {
    match op {
        Unary::Neg => m.map(|x| -x),
        Unary::Scale(c) => m.map(|x| c * x),
        Unary::AddScalar(c) => m.map(|x| x + c),
        Unary::Exp => m.map(|x| x.exp()),
        Unary::Log => m.map(|x| x.ln()),
        Unary::Square => m.map(|x| x * x),
        Unary::Sqrt => m.map(|x| x.sqrt()),
        Unary::Abs => m.map(|x| x.abs()),
        Unary::Powf(p) => m.map(|x| x.powf(p)),
        Unary::Clamp(lo, hi) => m.map(|x| x.max(lo).min(hi)),
        Unary::Relu => m.map(|x| x.max(T::ZERO)),
        Unary::Elu(a) => m.map(|x| if x > T::ZERO { x } else { a * x.exp_m1() }),
        Unary::Tanh => m.map(|x| x.tanh()),
        Unary::Sigmoid => m.map(sigmoid),
        Unary::Softplus => m.map(softplus),
        Unary::Mish => m.map(|x| x * softplus(x).tanh()),
    }
}

/// The `f32` approximations (only for ops where [`has_f32_form`] holds).
#[inline(always)]
fn forward_f32<M: Map<f32>>(op: Unary<f32>, m: M) {
    match op {
        Unary::Exp => m.map(exp_f32),
        Unary::Elu(a) => m.map(|x| elu_f32(a, x)),
        Unary::Tanh => m.map(tanh_f32),
        Unary::Sigmoid => m.map(sigmoid_f32),
        _ => unreachable!("no f32 form"),
    }
}

struct Forward<'a, T> {
    op: Unary<T>,
    x: Option<&'a [T]>,
    y: &'a mut [T],
}

impl<T: Float> Kernel for Forward<'_, T> {
    type Output = ();
    #[inline(always)]
    fn run(self) {
        let Forward { op, x, y } = self;
        if has_f32_form(op) {
            if let Some(y32) = as_f32_mut(&mut *y) {
                let op = op_f32(op);
                match x {
                    Some(x) => forward_f32(
                        op,
                        Pair {
                            x: as_f32(x).expect("same type as y"),
                            y: y32,
                        },
                    ),
                    None => forward_f32(op, InPlace { y: y32 }),
                }
                return;
            }
        }
        match x {
            Some(x) => forward_exact(op, Pair { x, y }),
            None => forward_exact(op, InPlace { y }),
        }
    }
}

/// `y = f(x)` element by element. `x` and `y` have the same length.
pub fn unary_forward<T: Float>(op: Unary<T>, x: &[T], y: &mut [T]) {
    unary_forward_on(Isa::widest(), op, x, y);
}

/// [`unary_forward`] compiled for `isa` (one this CPU runs).
pub(crate) fn unary_forward_on<T: Float>(isa: Isa, op: Unary<T>, x: &[T], y: &mut [T]) {
    assert_eq!(x.len(), y.len());
    dispatch(isa, Forward { op, x: Some(x), y });
}

/// `x = f(x)` element by element, in place (the same values as [`unary_forward`]).
pub fn unary_forward_inplace<T: Float>(op: Unary<T>, x: &mut [T]) {
    unary_forward_inplace_on(Isa::widest(), op, x);
}

/// [`unary_forward_inplace`] compiled for `isa` (one this CPU runs).
pub(crate) fn unary_forward_inplace_on<T: Float>(isa: Isa, op: Unary<T>, x: &mut [T]) {
    dispatch(isa, Forward { op, x: None, y: x });
}

// -------------------------------------------------------------------- backward

/// `dx (+)= d(x, y, g)` over four slices of one length: added when `accumulate`, else written.
#[inline(always)]
fn zip4<T: Float>(
    accumulate: bool,
    x: &[T],
    y: &[T],
    g: &[T],
    dx: &mut [T],
    d: impl Fn(T, T, T) -> T,
) {
    let n = dx.len();
    let (x, y, g) = (&x[..n], &y[..n], &g[..n]);
    if accumulate {
        for i in 0..n {
            dx[i] += d(x[i], y[i], g[i]);
        }
    } else {
        for i in 0..n {
            dx[i] = d(x[i], y[i], g[i]);
        }
    }
}

struct Backward<'a, T> {
    op: Unary<T>,
    x: &'a [T],
    y: &'a [T],
    g: &'a [T],
    dx: &'a mut [T],
    accumulate: bool,
}

impl<T: Float> Kernel for Backward<'_, T> {
    type Output = ();
    #[inline(always)]
    fn run(self) {
        let Backward {
            op,
            x,
            y,
            g,
            dx,
            accumulate: acc,
        } = self;
        let two = T::of(2.0);
        let half = T::of(0.5);
        let pick = |c: bool, v: T| if c { v } else { T::ZERO };
        match op {
            Unary::Neg => zip4(acc, x, y, g, dx, |_, _, g| -g),
            Unary::Scale(c) => zip4(acc, x, y, g, dx, |_, _, g| c * g),
            Unary::AddScalar(_) => zip4(acc, x, y, g, dx, |_, _, g| g),
            Unary::Exp => zip4(acc, x, y, g, dx, |_, y, g| g * y),
            Unary::Log => zip4(acc, x, y, g, dx, |x, _, g| g / x),
            Unary::Square => zip4(acc, x, y, g, dx, |x, _, g| g * two * x),
            Unary::Sqrt => zip4(acc, x, y, g, dx, |_, y, g| g * half / y),
            Unary::Abs => zip4(acc, x, y, g, dx, |x, _, g| {
                if x > T::ZERO {
                    g
                } else if x < T::ZERO {
                    -g
                } else {
                    T::ZERO
                }
            }),
            Unary::Powf(p) => zip4(acc, x, y, g, dx, |x, _, g| g * p * x.powf(p - T::ONE)),
            Unary::Clamp(lo, hi) => zip4(acc, x, y, g, dx, |x, _, g| pick(x >= lo && x <= hi, g)),
            Unary::Relu => zip4(acc, x, y, g, dx, |x, _, g| pick(x > T::ZERO, g)),
            Unary::Elu(a) => zip4(
                acc,
                x,
                y,
                g,
                dx,
                |x, y, g| if x > T::ZERO { g } else { g * (y + a) },
            ),
            Unary::Tanh => zip4(acc, x, y, g, dx, |_, y, g| g * (T::ONE - y * y)),
            Unary::Sigmoid => zip4(acc, x, y, g, dx, |_, y, g| g * y * (T::ONE - y)),
            Unary::Softplus => zip4(acc, x, y, g, dx, |x, _, g| g * sigmoid(x)),
            Unary::Mish => zip4(acc, x, y, g, dx, |x, _, g| {
                let t = softplus(x).tanh();
                g * (t + x * (T::ONE - t * t) * sigmoid(x))
            }),
        }
    }
}

/// `dx += g · f'(x)` element by element, where `y = f(x)` is the forward output (several
/// derivatives are cheaper from `y`). All four slices have the same length.
pub fn unary_backward<T: Float>(op: Unary<T>, x: &[T], y: &[T], g: &[T], dx: &mut [T]) {
    unary_backward_into(op, x, y, g, dx, true);
}

/// [`unary_backward_into`] compiled for `isa` (one this CPU runs).
pub(crate) fn unary_backward_into_on<T: Float>(
    isa: Isa,
    op: Unary<T>,
    x: &[T],
    y: &[T],
    g: &[T],
    dx: &mut [T],
    accumulate: bool,
) {
    let n = dx.len();
    assert!(x.len() == n && y.len() == n && g.len() == n);
    dispatch(
        isa,
        Backward {
            op,
            x,
            y,
            g,
            dx,
            accumulate,
        },
    );
}

/// Like [`unary_backward`], but overwrites `dx` with `g · f'(x)` unless `accumulate`.
pub fn unary_backward_into<T: Float>(
    op: Unary<T>,
    x: &[T],
    y: &[T],
    g: &[T],
    dx: &mut [T],
    accumulate: bool,
) {
    unary_backward_into_on(Isa::widest(), op, x, y, g, dx, accumulate);
}

// -------------------------------------------------------------------- slice helpers

/// Number of independent partial sums in [`sum`]: enough for the compiler to keep a vector
/// register (or two) of them, fixed so that results do not depend on the instruction set.
const LANES: usize = 16;

/// `Σ x`, summed in [`LANES`] interleaved partial sums (vectorisable; the order is fixed, so
/// the result is the same on every machine).
#[inline(always)]
pub(crate) fn sum<T: Float>(x: &[T]) -> T {
    let mut acc = [T::ZERO; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for k in 0..LANES {
            acc[k] += c[k];
        }
    }
    let mut s = T::ZERO;
    for (k, &r) in chunks.remainder().iter().enumerate() {
        acc[k] += r;
    }
    for a in acc {
        s += a;
    }
    s
}

// -------------------------------------------------------------------- tests

#[cfg(test)]
mod tests {
    use super::*;

    /// Distance from `y` to the exact `want` in units of the `f32` spacing at `want` (the
    /// spacing of the smallest normal below it).
    fn ulps(y: f32, want: f64) -> f64 {
        if y as f64 == want {
            return 0.0;
        }
        let w = (want as f32).abs().max(f32::MIN_POSITIVE);
        let ulp = (f32::from_bits(w.to_bits() + 1) - w) as f64;
        (y as f64 - want).abs() / ulp
    }

    /// `count + 1` evenly spaced points of `[lo, hi]`, plus small magnitudes of both signs.
    fn sweep(lo: f32, hi: f32, count: usize) -> Vec<f32> {
        let mut v: Vec<f32> = (0..=count)
            .map(|i| lo + (hi - lo) * i as f32 / count as f32)
            .collect();
        // Plus a logarithmic sweep of small magnitudes, where relative accuracy is hardest.
        for e in -40..=0 {
            for m in [1.0f32, 1.37, 2.9, 5.5, 7.3] {
                let x = m * 10f32.powi(e);
                if x >= lo && x <= hi {
                    v.push(x);
                }
                if -x >= lo && -x <= hi {
                    v.push(-x);
                }
            }
        }
        v
    }

    /// The worst ulp error of `f` over `xs` against `exact` (evaluated in `f64`), counting only
    /// results in the normal range.
    fn worst(xs: &[f32], f: impl Fn(f32) -> f32, exact: impl Fn(f64) -> f64) -> (f64, f32) {
        let mut w = (0.0, 0.0);
        for &x in xs {
            let want = exact(x as f64);
            if want.abs() < f32::MIN_POSITIVE as f64 && want != 0.0 {
                continue;
            }
            let e = ulps(f(x), want);
            if e > w.0 {
                w = (e, x);
            }
        }
        w
    }

    fn expm1_f64(x: f64) -> f64 {
        x.exp_m1()
    }

    #[test]
    fn f32_approximations_meet_their_ulp_bounds() {
        let xs = sweep(-87.0, 88.5, 400_000);
        let (e, at) = worst(&xs, exp_f32, f64::exp);
        assert!(e <= 2.0, "exp: {e} ulp at {at}");
        let xs = sweep(-88.0, 88.0, 400_000);
        let (e, at) = worst(&xs, expm1_f32, expm1_f64);
        assert!(e <= 2.0, "expm1: {e} ulp at {at}");
        let (e, at) = worst(
            &xs,
            |x| elu_f32(1.0, x),
            |x| if x > 0.0 { x } else { x.exp_m1() },
        );
        assert!(e <= 2.0, "elu: {e} ulp at {at}");
        let xs = sweep(-20.0, 20.0, 400_000);
        let (e, at) = worst(&xs, tanh_f32, f64::tanh);
        assert!(e <= 3.0, "tanh: {e} ulp at {at}");
        let xs = sweep(-100.0, 100.0, 400_000);
        let (e, at) = worst(&xs, sigmoid_f32, |x| 1.0 / (1.0 + (-x).exp()));
        assert!(e <= 3.0, "sigmoid: {e} ulp at {at}");
    }

    #[test]
    fn f32_approximations_handle_special_values() {
        assert!(exp_f32(f32::NAN).is_nan());
        assert_eq!(exp_f32(f32::INFINITY), f32::INFINITY);
        assert_eq!(exp_f32(89.0), f32::INFINITY);
        assert_eq!(exp_f32(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp_f32(-200.0), 0.0);
        assert_eq!(exp_f32(0.0), 1.0);
        // Subnormal results are close in absolute terms.
        assert!((exp_f32(-100.0) as f64 - (-100f64).exp()).abs() < 1e-44);
        assert!(expm1_f32(f32::NAN).is_nan());
        assert_eq!(expm1_f32(f32::NEG_INFINITY), -1.0);
        assert_eq!(expm1_f32(-30.0), -1.0);
        assert_eq!(expm1_f32(0.0), 0.0);
        assert_eq!(expm1_f32(1e-30), 1e-30);
        assert!(tanh_f32(f32::NAN).is_nan());
        assert_eq!(tanh_f32(f32::INFINITY), 1.0);
        assert_eq!(tanh_f32(f32::NEG_INFINITY), -1.0);
        assert_eq!(tanh_f32(-0.0).to_bits(), (-0.0f32).to_bits());
        assert_eq!(tanh_f32(1e-20), 1e-20);
        assert!(sigmoid_f32(f32::NAN).is_nan());
        assert_eq!(sigmoid_f32(f32::INFINITY), 1.0);
        assert_eq!(sigmoid_f32(f32::NEG_INFINITY), 0.0);
        assert_eq!(sigmoid_f32(0.0), 0.5);
        assert!(elu_f32(1.0, f32::NAN).is_nan());
        assert_eq!(elu_f32(1.0, f32::INFINITY), f32::INFINITY);
        assert_eq!(elu_f32(0.5, f32::NEG_INFINITY), -0.5);
        assert_eq!(elu_f32(1.0, 3.5), 3.5);
    }

    #[test]
    fn dispatched_f32_kernels_match_the_approximations() {
        // Whatever instruction set `dispatch` picks here, it computes the same function.
        let x: Vec<f32> = (0..1000).map(|i| (i as f32 - 500.0) * 0.037).collect();
        for op in [Unary::Exp, Unary::Elu(1.0), Unary::Tanh, Unary::Sigmoid] {
            let mut y = vec![0.0; x.len()];
            unary_forward(op, &x, &mut y);
            let mut z = x.clone();
            unary_forward_inplace(op, &mut z);
            assert_eq!(y, z, "{op:?}: in place differs");
            for (&x, &y) in x.iter().zip(&y) {
                let want = match op {
                    Unary::Exp => (x as f64).exp(),
                    Unary::Elu(_) => {
                        if x > 0.0 {
                            x as f64
                        } else {
                            (x as f64).exp_m1()
                        }
                    }
                    Unary::Tanh => (x as f64).tanh(),
                    _ => 1.0 / (1.0 + (-x as f64).exp()),
                };
                assert!(ulps(y, want) <= 3.0, "{op:?}({x}) = {y}, want {want}");
            }
        }
    }

    /// Every op of [`Unary`] with its `f32` and `f64` parameters.
    fn every_op<T: Float>() -> Vec<Unary<T>> {
        let c = T::of;
        vec![
            Unary::Neg,
            Unary::Scale(c(-1.7)),
            Unary::AddScalar(c(0.3)),
            Unary::Exp,
            Unary::Log,
            Unary::Square,
            Unary::Sqrt,
            Unary::Abs,
            Unary::Powf(c(1.3)),
            Unary::Clamp(c(-0.5), c(2.0)),
            Unary::Relu,
            Unary::Elu(c(0.7)),
            Unary::Tanh,
            Unary::Sigmoid,
            Unary::Softplus,
            Unary::Mish,
        ]
    }

    /// The bits of every op's forward map and of its backward pass (written and added), on
    /// `isa`, over inputs of both signs and a range of magnitudes (`Log`, `Sqrt` and `Powf` on
    /// their absolute values).
    fn op_bits<T: Float>(isa: Isa) -> Vec<u64> {
        let n = 1037;
        let x: Vec<T> = (0..n)
            .map(|i| T::of(((i as f64 * 0.61).sin() * 12.0) * (1.0 + (i % 7) as f64)))
            .collect();
        let g: Vec<T> = (0..n).map(|i| T::of((i as f64 * 0.37).cos())).collect();
        let mut bits = Vec::new();
        for op in every_op::<T>() {
            let x: Vec<T> = match op {
                Unary::Log | Unary::Sqrt | Unary::Powf(_) => x.iter().map(|v| v.abs()).collect(),
                _ => x.clone(),
            };
            let mut y = vec![T::ZERO; n];
            unary_forward_on(isa, op, &x, &mut y);
            let mut z = x.clone();
            unary_forward_inplace_on(isa, op, &mut z);
            let mut dx = g.clone();
            unary_backward_into_on(isa, op, &x, &y, &g, &mut dx, true);
            let mut dw = vec![T::ZERO; n];
            unary_backward_into_on(isa, op, &x, &y, &g, &mut dw, false);
            for v in [y, z, dx, dw] {
                bits.extend(v.iter().map(|v| v.to_f64().to_bits()));
            }
        }
        bits
    }

    #[test]
    fn every_instruction_set_gives_the_same_bits() {
        let want = (op_bits::<f32>(Isa::Portable), op_bits::<f64>(Isa::Portable));
        for isa in [Isa::Avx512, Isa::Avx2] {
            if !isa.is_available() {
                // Past the test harness's capture, so that a passing run shows it too.
                let _ = std::io::Write::write_fmt(
                    &mut std::io::stderr(),
                    format_args!(
                        "kernels tests: this CPU has no {isa}: its element-wise kernels were NOT \
                         exercised\n"
                    ),
                );
                continue;
            }
            assert!(
                op_bits::<f32>(isa) == want.0,
                "{isa}: f32 differs from portable"
            );
            assert!(
                op_bits::<f64>(isa) == want.1,
                "{isa}: f64 differs from portable"
            );
        }
    }

    #[test]
    fn f64_kernels_are_the_standard_functions() {
        let x: Vec<f64> = (0..300).map(|i| (i as f64 - 150.0) * 0.071).collect();
        let mut y = vec![0.0; x.len()];
        unary_forward(Unary::Elu(0.7), &x, &mut y);
        for (&x, &y) in x.iter().zip(&y) {
            assert_eq!(y, if x > 0.0 { x } else { 0.7 * x.exp_m1() });
        }
        unary_forward(Unary::Tanh, &x, &mut y);
        for (&x, &y) in x.iter().zip(&y) {
            assert_eq!(y, x.tanh());
        }
    }

    #[test]
    fn backward_writes_or_adds() {
        let x = [-1.0f64, 0.5, 2.0];
        let mut y = [0.0; 3];
        unary_forward(Unary::Square, &x, &mut y);
        let g = [1.0, 2.0, 3.0];
        let mut dx = [10.0; 3];
        unary_backward(Unary::Square, &x, &y, &g, &mut dx);
        assert_eq!(dx, [8.0, 12.0, 22.0]);
        unary_backward_into(Unary::Square, &x, &y, &g, &mut dx, false);
        assert_eq!(dx, [-2.0, 2.0, 12.0]);
    }

    #[test]
    fn lane_sums_match_sequential_sums_of_integers() {
        for n in [0, 1, 15, 16, 17, 100, 513] {
            let x: Vec<f64> = (0..n).map(|i| (i % 7) as f64 - 3.0).collect();
            assert_eq!(sum(&x), x.iter().sum::<f64>());
        }
    }
}

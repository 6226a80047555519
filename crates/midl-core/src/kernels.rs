//! Element-wise kernels over contiguous slices: the forward map of each unary op and the
//! product of its derivative with an incoming gradient.
//!
//! The tape calls these on one matrix column at a time (faer stores columns contiguously), so
//! each kernel sees plain slices of equal length and the compiler can vectorise the loops.

use crate::Float;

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

/// `y = f(x)` element by element. `x` and `y` have the same length.
pub fn unary_forward<T: Float>(op: Unary<T>, x: &[T], y: &mut [T]) {
    assert_eq!(x.len(), y.len());
    let it = x.iter().zip(y.iter_mut());
    match op {
        Unary::Neg => it.for_each(|(x, y)| *y = -*x),
        Unary::Scale(c) => it.for_each(|(x, y)| *y = c * *x),
        Unary::AddScalar(c) => it.for_each(|(x, y)| *y = *x + c),
        Unary::Exp => it.for_each(|(x, y)| *y = x.exp()),
        Unary::Log => it.for_each(|(x, y)| *y = x.ln()),
        Unary::Square => it.for_each(|(x, y)| *y = *x * *x),
        Unary::Sqrt => it.for_each(|(x, y)| *y = x.sqrt()),
        Unary::Abs => it.for_each(|(x, y)| *y = x.abs()),
        Unary::Powf(p) => it.for_each(|(x, y)| *y = x.powf(p)),
        Unary::Clamp(lo, hi) => it.for_each(|(x, y)| *y = x.max(lo).min(hi)),
        Unary::Relu => it.for_each(|(x, y)| *y = x.max(T::ZERO)),
        Unary::Elu(a) => {
            it.for_each(|(x, y)| *y = if *x > T::ZERO { *x } else { a * x.exp_m1() })
        }
        Unary::Tanh => it.for_each(|(x, y)| *y = x.tanh()),
        Unary::Sigmoid => it.for_each(|(x, y)| *y = sigmoid(*x)),
        Unary::Softplus => it.for_each(|(x, y)| *y = softplus(*x)),
        Unary::Mish => it.for_each(|(x, y)| *y = *x * softplus(*x).tanh()),
    }
}

/// `dx += g · f'(x)` element by element, where `y = f(x)` is the forward output (several
/// derivatives are cheaper from `y`). All four slices have the same length.
pub fn unary_backward<T: Float>(op: Unary<T>, x: &[T], y: &[T], g: &[T], dx: &mut [T]) {
    let n = dx.len();
    assert!(x.len() == n && y.len() == n && g.len() == n);
    let two = T::of(2.0);
    let half = T::of(0.5);
    for i in 0..n {
        let (x, y, g) = (x[i], y[i], g[i]);
        let d = match op {
            Unary::Neg => -g,
            Unary::Scale(c) => c * g,
            Unary::AddScalar(_) => g,
            Unary::Exp => g * y,
            Unary::Log => g / x,
            Unary::Square => g * two * x,
            Unary::Sqrt => g * half / y,
            Unary::Abs => {
                if x > T::ZERO {
                    g
                } else if x < T::ZERO {
                    -g
                } else {
                    T::ZERO
                }
            }
            Unary::Powf(p) => g * p * x.powf(p - T::ONE),
            Unary::Clamp(lo, hi) => {
                if x >= lo && x <= hi {
                    g
                } else {
                    T::ZERO
                }
            }
            Unary::Relu => {
                if x > T::ZERO {
                    g
                } else {
                    T::ZERO
                }
            }
            Unary::Elu(a) => {
                if x > T::ZERO {
                    g
                } else {
                    g * (y + a)
                }
            }
            Unary::Tanh => g * (T::ONE - y * y),
            Unary::Sigmoid => g * y * (T::ONE - y),
            Unary::Softplus => g * sigmoid(x),
            Unary::Mish => {
                let t = softplus(x).tanh();
                g * (t + x * (T::ONE - t * t) * sigmoid(x))
            }
        };
        dx[i] += d;
    }
}

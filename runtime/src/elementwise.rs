//! Elementwise kernels: broadcasting binary ops, unary ops, comparisons, `Where`, `Not`, `i64`
//! arithmetic and casts.
//!
//! Broadcasting kernels take the output `shape` (row-major, rank ≤ [`crate::MAX_RANK`]) and, per
//! input, one element stride per axis of `shape` (0 where that input broadcasts along the axis).
//! The output is contiguous with exactly `shape`'s element count. Before walking, unit axes are
//! dropped and axes that are contiguous for every operand are merged, so contiguous operands,
//! scalars and row broadcasts run as long plain loops; everything else walks an odometer of fixed
//! `[usize; 8]` counters.
//!
//! Size contract of every broadcasting kernel: `strides.len() == shape.len()` for each input,
//! each input holds every element its strides reach, `out.len()` equals the product of `shape`.

use crate::strided::{self, Lane, ustride};

/// Binary arithmetic ops (ONNX `Add`, `Sub`, `Mul`, `Div`, `Pow`, `Max`, `Min`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BinOp {
    /// `a + b`.
    Add,
    /// `a - b`.
    Sub,
    /// `a * b`.
    Mul,
    /// `a / b` (IEEE for floats; see [`BinOp::apply_i64`] for integers).
    Div,
    /// `a` to the power `b` (`libm::powf` for floats).
    Pow,
    /// Larger of the two; NaN if either is NaN (as ONNX `Max`).
    Max,
    /// Smaller of the two; NaN if either is NaN (as ONNX `Min`).
    Min,
}

impl BinOp {
    /// The op on two `f32` values.
    #[inline]
    pub fn apply(self, a: f32, b: f32) -> f32 {
        match self {
            BinOp::Add => a + b,
            BinOp::Sub => a - b,
            BinOp::Mul => a * b,
            BinOp::Div => a / b,
            BinOp::Pow => libm::powf(a, b),
            BinOp::Max => max_nan(a, b),
            BinOp::Min => min_nan(a, b),
        }
    }

    /// The op on two `i64` values: wrapping `Add`/`Sub`/`Mul`; `Div` truncates toward zero, with
    /// `x / 0 = 0` and `i64::MIN / -1 = i64::MIN`; `Pow` by repeated squaring with wrapping
    /// multiplication, where a negative exponent gives the truncated real result (`1` for base 1,
    /// `±1` for base −1, `0` otherwise, including base 0); `Max`/`Min`.
    #[inline]
    pub fn apply_i64(self, a: i64, b: i64) -> i64 {
        match self {
            BinOp::Add => a.wrapping_add(b),
            BinOp::Sub => a.wrapping_sub(b),
            BinOp::Mul => a.wrapping_mul(b),
            BinOp::Div => {
                if b == 0 {
                    0
                } else {
                    a.wrapping_div(b)
                }
            }
            BinOp::Pow => pow_i64(a, b),
            BinOp::Max => a.max(b),
            BinOp::Min => a.min(b),
        }
    }
}

#[inline]
fn max_nan(a: f32, b: f32) -> f32 {
    if a.is_nan() || b.is_nan() {
        f32::NAN
    } else {
        a.max(b)
    }
}

#[inline]
fn min_nan(a: f32, b: f32) -> f32 {
    if a.is_nan() || b.is_nan() {
        f32::NAN
    } else {
        a.min(b)
    }
}

fn pow_i64(base: i64, exp: i64) -> i64 {
    if exp < 0 {
        return match base {
            1 => 1,
            -1 if exp % 2 == 0 => 1,
            -1 => -1,
            _ => 0,
        };
    }
    let mut result: i64 = 1;
    let mut b = base;
    let mut e = exp;
    while e > 0 {
        if e & 1 == 1 {
            result = result.wrapping_mul(b);
        }
        b = b.wrapping_mul(b);
        e >>= 1;
    }
    result
}

/// Whether a strided operand of `shape` stays inside `len` elements (its largest offset fits).
fn fits(len: usize, shape: &[usize], strides: &[usize]) -> bool {
    if shape.contains(&0) {
        return true;
    }
    let last = shape.iter().zip(strides).fold(0usize, |acc, (&e, &s)| {
        acc.saturating_add((e - 1).saturating_mul(s))
    });
    last < len
}

/// Whether a broadcasting call keeps its contract for one input.
fn input_ok(len: usize, strides: &[usize], shape: &[usize]) -> bool {
    strides.len() == shape.len() && fits(len, shape, strides)
}

fn shape_ok(out_len: usize, shape: &[usize]) -> bool {
    shape.len() <= strided::MAX_RANK && out_len == strided::numel(shape)
}

/// `out = f(a, b)` over a broadcast walk (the shared body of the binary kernels).
fn zip2<A: Copy, B: Copy, O>(
    a: &[A],
    a_strides: &[usize],
    b: &[B],
    b_strides: &[usize],
    out: &mut [O],
    shape: &[usize],
    f: impl Fn(A, B) -> O,
) {
    let Some(r) = strided::rows(shape, [0, 0], |op, axis| {
        ustride(if op == 0 { a_strides } else { b_strides }, axis)
    }) else {
        return;
    };
    if r.len == 0 {
        return;
    }
    let [step_a, step_b] = r.step;
    for (orow, [oa, ob]) in out.chunks_exact_mut(r.len).zip(r.outer) {
        let (Some(la), Some(lb)) = (
            Lane::new(a, oa, step_a, r.len),
            Lane::new(b, ob, step_b, r.len),
        ) else {
            return;
        };
        match (la, lb) {
            (Lane::Slice(x), Lane::Slice(y)) => {
                for ((o, &x), &y) in orow.iter_mut().zip(x).zip(y) {
                    *o = f(x, y);
                }
            }
            (Lane::Slice(x), Lane::Splat(y)) => {
                for (o, &x) in orow.iter_mut().zip(x) {
                    *o = f(x, y);
                }
            }
            (Lane::Splat(x), Lane::Slice(y)) => {
                for (o, &y) in orow.iter_mut().zip(y) {
                    *o = f(x, y);
                }
            }
            _ => {
                for (j, o) in orow.iter_mut().enumerate() {
                    let (Some(x), Some(y)) = (la.get(j), lb.get(j)) else {
                        return;
                    };
                    *o = f(x, y);
                }
            }
        }
    }
}

/// `acc = f(acc, other)` where `acc` is contiguous and `other` broadcast.
fn zip_inplace<T: Copy, B: Copy>(
    acc: &mut [T],
    other: &[B],
    other_strides: &[usize],
    shape: &[usize],
    f: impl Fn(T, B) -> T,
) {
    let Some(r) = strided::rows(shape, [0], |_, axis| ustride(other_strides, axis)) else {
        return;
    };
    if r.len == 0 {
        return;
    }
    for (row, [off]) in acc.chunks_exact_mut(r.len).zip(r.outer) {
        let Some(lane) = Lane::new(other, off, r.step[0], r.len) else {
            return;
        };
        match lane {
            Lane::Slice(y) => {
                for (a, &y) in row.iter_mut().zip(y) {
                    *a = f(*a, y);
                }
            }
            Lane::Splat(y) => {
                for a in row.iter_mut() {
                    *a = f(*a, y);
                }
            }
            Lane::Strided(..) => {
                for (j, a) in row.iter_mut().enumerate() {
                    let Some(y) = lane.get(j) else {
                        return;
                    };
                    *a = f(*a, y);
                }
            }
        }
    }
}

/// Expands `$body` once per op with `$f` bound to that op's function, so each op gets its own
/// monomorphised (vectorisable) loop instead of a call through a pointer per element.
macro_rules! per_binop {
    ($op:expr, |$f:ident| $body:expr) => {
        match $op {
            BinOp::Add => {
                let $f = |x: f32, y: f32| x + y;
                $body
            }
            BinOp::Sub => {
                let $f = |x: f32, y: f32| x - y;
                $body
            }
            BinOp::Mul => {
                let $f = |x: f32, y: f32| x * y;
                $body
            }
            BinOp::Div => {
                let $f = |x: f32, y: f32| x / y;
                $body
            }
            BinOp::Pow => {
                let $f = libm::powf;
                $body
            }
            BinOp::Max => {
                let $f = max_nan;
                $body
            }
            BinOp::Min => {
                let $f = min_nan;
                $body
            }
        }
    };
}

/// Broadcasting binary op: `out[i] = op(a[i·a_strides], b[i·b_strides])` for every index `i` of
/// `shape` (see the module docs for the stride convention and size contract).
pub fn binary(
    op: BinOp,
    a: &[f32],
    a_strides: &[usize],
    b: &[f32],
    b_strides: &[usize],
    out: &mut [f32],
    shape: &[usize],
) {
    contract!(
        shape_ok(out.len(), shape)
            && input_ok(a.len(), a_strides, shape)
            && input_ok(b.len(), b_strides, shape)
    );
    per_binop!(op, |f| zip2(a, a_strides, b, b_strides, out, shape, f));
}

/// In-place broadcasting binary op: `acc = op(acc, other)` when `acc_is_lhs`, else
/// `acc = op(other, acc)`. `acc` is contiguous with `shape`; `other` is read through
/// `other_strides` (same contract as [`binary`]).
pub fn binary_inplace(
    op: BinOp,
    acc: &mut [f32],
    other: &[f32],
    other_strides: &[usize],
    shape: &[usize],
    acc_is_lhs: bool,
) {
    contract!(shape_ok(acc.len(), shape) && input_ok(other.len(), other_strides, shape));
    if acc_is_lhs {
        per_binop!(op, |f| zip_inplace(acc, other, other_strides, shape, f));
    } else {
        per_binop!(op, |f| zip_inplace(
            acc,
            other,
            other_strides,
            shape,
            |a, o| f(o, a)
        ));
    }
}

/// Broadcasting `i64` binary op with the integer semantics of [`BinOp::apply_i64`] (wrapping,
/// `x / 0 = 0`); same strides and contract as [`binary`].
pub fn binary_i64(
    op: BinOp,
    a: &[i64],
    a_strides: &[usize],
    b: &[i64],
    b_strides: &[usize],
    out: &mut [i64],
    shape: &[usize],
) {
    contract!(
        shape_ok(out.len(), shape)
            && input_ok(a.len(), a_strides, shape)
            && input_ok(b.len(), b_strides, shape)
    );
    zip2(a, a_strides, b, b_strides, out, shape, |x, y| {
        op.apply_i64(x, y)
    });
}

/// Unary ops (ONNX names).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum UnOp {
    /// `-x`.
    Neg,
    /// [`crate::math::sqrtf`] (correctly rounded; NaN for negative x).
    Sqrt,
    /// `libm::expf` (computed by the bit-identical, vectorisable [`crate::math::expf`]).
    Exp,
    /// [`crate::math::erf`] (branch-free, vectorises; abs error ≤ 5e-7 vs `libm::erff`).
    Erf,
    /// [`crate::math::tanh`] (branch-free, vectorises; abs error ≤ 2e-7 vs `libm::tanhf`).
    Tanh,
    /// `1 / (1 + exp(-x))` ([`crate::math::sigmoid`]; abs error ≤ 1.2e-7, exactly 0 and 1 at
    /// the far ends, never NaN for a non-NaN x).
    Sigmoid,
    /// `max(x, 0)`; NaN stays NaN and −0 stays −0 (as onnxruntime).
    Relu,
    /// `libm::sinf`.
    Sin,
    /// `libm::cosf`.
    Cos,
    /// Exact GELU: `0.5·x·(1 + erf(x/√2))` (with [`crate::math::erf`]).
    Gelu,
    /// Tanh-approximated GELU: `0.5·x·(1 + tanh(√(2/π)·(x + 0.044715·x³)))`.
    GeluTanh,
    /// `|x|`.
    Abs,
    /// `1 / x`.
    Reciprocal,
}

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    crate::math::sigmoid(x)
}

#[inline(always)]
fn gelu(x: f32) -> f32 {
    crate::math::gelu(x)
}

#[inline(always)]
fn gelu_tanh(x: f32) -> f32 {
    const SQRT_2_OVER_PI: f32 = 0.797_884_6;
    0.5 * x * (1.0 + crate::math::tanh(SQRT_2_OVER_PI * (x + 0.044_715 * x * x * x)))
}

#[inline]
fn relu(x: f32) -> f32 {
    if x < 0.0 { 0.0 } else { x }
}

/// Expands `$body` once per op with `$f` bound to that op's function (see `per_binop`).
macro_rules! per_unop {
    ($op:expr, |$f:ident| $body:expr) => {
        match $op {
            UnOp::Neg => {
                let $f = |x: f32| -x;
                $body
            }
            UnOp::Sqrt => {
                let $f = crate::math::sqrtf;
                $body
            }
            UnOp::Exp => {
                let $f = crate::math::expf;
                $body
            }
            UnOp::Erf => {
                let $f = crate::math::erf;
                $body
            }
            UnOp::Tanh => {
                let $f = crate::math::tanh;
                $body
            }
            UnOp::Sigmoid => {
                let $f = sigmoid;
                $body
            }
            UnOp::Relu => {
                let $f = relu;
                $body
            }
            UnOp::Sin => {
                let $f = libm::sinf;
                $body
            }
            UnOp::Cos => {
                let $f = libm::cosf;
                $body
            }
            UnOp::Gelu => {
                let $f = gelu;
                $body
            }
            UnOp::GeluTanh => {
                let $f = gelu_tanh;
                $body
            }
            UnOp::Abs => {
                let $f = libm::fabsf;
                $body
            }
            UnOp::Reciprocal => {
                let $f = |x: f32| 1.0 / x;
                $body
            }
        }
    };
}

impl UnOp {
    /// The op on one value.
    #[inline]
    pub fn apply(self, x: f32) -> f32 {
        per_unop!(self, |f| f(x))
    }
}

/// `out[i] = op(x[i])`. Contract: `out.len() == x.len()` (otherwise the shorter length is used).
pub fn unary(op: UnOp, x: &[f32], out: &mut [f32]) {
    contract!(out.len() == x.len());
    per_unop!(op, |f| {
        for (o, &v) in out.iter_mut().zip(x) {
            *o = f(v);
        }
    });
}

/// `x[i] = op(x[i])`.
pub fn unary_inplace(op: UnOp, x: &mut [f32]) {
    if op == UnOp::Gelu {
        // In vector registers where the build has them, the same bits as `gelu`.
        crate::math::gelu_inplace(x);
        return;
    }
    per_unop!(op, |f| {
        for v in x.iter_mut() {
            *v = f(*v);
        }
    });
}

/// Comparison ops (ONNX `Equal`, `Less`, `Greater`, `LessOrEqual`, `GreaterOrEqual`). Any
/// comparison with NaN is false (IEEE).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CmpOp {
    /// `a == b`.
    Equal,
    /// `a < b`.
    Less,
    /// `a > b`.
    Greater,
    /// `a <= b`.
    LessOrEqual,
    /// `a >= b`.
    GreaterOrEqual,
}

impl CmpOp {
    /// The comparison on two values.
    #[inline]
    pub fn apply<T: PartialOrd>(self, a: T, b: T) -> bool {
        match self {
            CmpOp::Equal => a == b,
            CmpOp::Less => a < b,
            CmpOp::Greater => a > b,
            CmpOp::LessOrEqual => a <= b,
            CmpOp::GreaterOrEqual => a >= b,
        }
    }
}

/// Broadcasting comparison: `out[i] = op(a[i·a_strides], b[i·b_strides])`; same strides and
/// contract as [`binary`].
pub fn compare<T: Copy + PartialOrd>(
    op: CmpOp,
    a: &[T],
    a_strides: &[usize],
    b: &[T],
    b_strides: &[usize],
    out: &mut [bool],
    shape: &[usize],
) {
    contract!(
        shape_ok(out.len(), shape)
            && input_ok(a.len(), a_strides, shape)
            && input_ok(b.len(), b_strides, shape)
    );
    match op {
        CmpOp::Equal => zip2(a, a_strides, b, b_strides, out, shape, |x, y| x == y),
        CmpOp::Less => zip2(a, a_strides, b, b_strides, out, shape, |x, y| x < y),
        CmpOp::Greater => zip2(a, a_strides, b, b_strides, out, shape, |x, y| x > y),
        CmpOp::LessOrEqual => zip2(a, a_strides, b, b_strides, out, shape, |x, y| x <= y),
        CmpOp::GreaterOrEqual => zip2(a, a_strides, b, b_strides, out, shape, |x, y| x >= y),
    }
}

/// ONNX `Where`: `out[i] = if cond[i] { x[i] } else { y[i] }`, each operand read through its own
/// strides (0 = broadcast); same contract as [`binary`] for all three inputs.
#[allow(clippy::too_many_arguments)]
pub fn select<T: Copy>(
    cond: &[bool],
    c_strides: &[usize],
    x: &[T],
    x_strides: &[usize],
    y: &[T],
    y_strides: &[usize],
    out: &mut [T],
    shape: &[usize],
) {
    contract!(
        shape_ok(out.len(), shape)
            && input_ok(cond.len(), c_strides, shape)
            && input_ok(x.len(), x_strides, shape)
            && input_ok(y.len(), y_strides, shape)
    );
    let strides = [c_strides, x_strides, y_strides];
    let Some(r) = strided::rows(shape, [0, 0, 0], |op, axis| {
        strides.get(op).map_or(0, |s| ustride(s, axis))
    }) else {
        return;
    };
    if r.len == 0 {
        return;
    }
    let [sc, sx, sy] = r.step;
    for (orow, [oc, ox, oy]) in out.chunks_exact_mut(r.len).zip(r.outer) {
        let (Some(lc), Some(lx), Some(ly)) = (
            Lane::new(cond, oc, sc, r.len),
            Lane::new(x, ox, sx, r.len),
            Lane::new(y, oy, sy, r.len),
        ) else {
            return;
        };
        if let (Lane::Slice(c), Lane::Slice(xs), Lane::Slice(ys)) = (lc, lx, ly) {
            for (((o, &c), &xv), &yv) in orow.iter_mut().zip(c).zip(xs).zip(ys) {
                *o = if c { xv } else { yv };
            }
            continue;
        }
        for (j, o) in orow.iter_mut().enumerate() {
            let (Some(c), Some(xv), Some(yv)) = (lc.get(j), lx.get(j), ly.get(j)) else {
                return;
            };
            *o = if c { xv } else { yv };
        }
    }
}

/// ONNX `Not`: `out[i] = !x[i]`. Contract: `out.len() == x.len()`.
pub fn not(x: &[bool], out: &mut [bool]) {
    contract!(out.len() == x.len());
    for (o, &v) in out.iter_mut().zip(x) {
        *o = !v;
    }
}

/// Conversion with ONNX `Cast` semantics, implemented for every pair among `f32`, `f64`, `i32`,
/// `i64`, `u8`, `i8` and `bool`:
///
/// - float → integer truncates toward zero and saturates at the target's range; NaN → 0;
/// - integer → narrower integer keeps the low bits (two's-complement wrap, as C casts);
/// - integer or f64 → float rounds to nearest (overflowing f64 → ±inf);
/// - anything → `bool` is `x != 0` (so NaN → `true`); `bool` → number is 0 or 1.
///
/// (onnxruntime leaves float → integer overflow and NaN to the C++ cast, i.e. platform-defined;
/// saturation makes ours the same on every target.)
pub trait CastFrom<S> {
    /// `value` converted to `Self`.
    fn cast_from(value: S) -> Self;
}

macro_rules! cast_numeric {
    ($($dst:ty),*) => {
        $( cast_numeric!(@to $dst; f32, f64, i32, i64, u8, i8); )*
    };
    (@to $dst:ty; $($src:ty),*) => {
        $(
            impl CastFrom<$src> for $dst {
                #[inline]
                #[allow(clippy::unnecessary_cast, clippy::cast_lossless)]
                fn cast_from(value: $src) -> $dst {
                    value as $dst
                }
            }
        )*
    };
}

cast_numeric!(f32, f64, i32, i64, u8, i8);

macro_rules! cast_bool {
    ($($t:ty: $zero:expr),*) => {
        $(
            impl CastFrom<bool> for $t {
                #[inline]
                fn cast_from(value: bool) -> $t {
                    if value { 1 as $t } else { $zero }
                }
            }
            impl CastFrom<$t> for bool {
                #[inline]
                fn cast_from(value: $t) -> bool {
                    value != $zero
                }
            }
        )*
    };
}

cast_bool!(f32: 0.0, f64: 0.0, i32: 0, i64: 0, u8: 0, i8: 0);

impl CastFrom<bool> for bool {
    #[inline]
    fn cast_from(value: bool) -> bool {
        value
    }
}

/// ONNX `Cast`: `out[i] = D::cast_from(x[i])`. Contract: `out.len() == x.len()`.
pub fn cast<S: Copy, D: CastFrom<S>>(x: &[S], out: &mut [D]) {
    contract!(out.len() == x.len());
    for (o, &v) in out.iter_mut().zip(x) {
        *o = D::cast_from(v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{Rng, assert_close, dot_idx, indices, ok, strides_of, violates};
    use std::vec;
    use std::vec::Vec;

    /// A random broadcast case: output shape, and for each operand its own shape (1 where it
    /// broadcasts) with the resulting strides.
    /// An operand's own shape and its strides into the output shape.
    type Operand = (Vec<usize>, Vec<usize>);

    fn bcast_case(rng: &mut Rng, rank: usize) -> (Vec<usize>, [Operand; 3]) {
        let shape: Vec<usize> = (0..rank).map(|_| 1 + rng.below(4) as usize).collect();
        let operand = |rng: &mut Rng| {
            let own: Vec<usize> = shape
                .iter()
                .map(|&e| if rng.below(3) == 0 { 1 } else { e })
                .collect();
            let s = strides_of(&own);
            let strides = own
                .iter()
                .zip(&s)
                .map(|(&e, &s)| if e == 1 { 0 } else { s })
                .collect();
            (own, strides)
        };
        let ops = [operand(rng), operand(rng), operand(rng)];
        (shape, ops)
    }

    fn naive2<A: Copy, B: Copy, O>(
        a: &[A],
        sa: &[usize],
        b: &[B],
        sb: &[usize],
        shape: &[usize],
        f: impl Fn(A, B) -> O,
    ) -> Vec<O> {
        indices(shape)
            .iter()
            .map(|i| f(a[dot_idx(i, sa)], b[dot_idx(i, sb)]))
            .collect()
    }

    const BINOPS: [BinOp; 7] = [
        BinOp::Add,
        BinOp::Sub,
        BinOp::Mul,
        BinOp::Div,
        BinOp::Pow,
        BinOp::Max,
        BinOp::Min,
    ];

    #[test]
    fn binop_values() {
        assert_eq!(BinOp::Add.apply(1.5, 2.0), 3.5);
        assert_eq!(BinOp::Sub.apply(1.5, 2.0), -0.5);
        assert_eq!(BinOp::Mul.apply(1.5, 2.0), 3.0);
        assert_eq!(BinOp::Div.apply(1.0, 4.0), 0.25);
        assert_eq!(BinOp::Pow.apply(2.0, 10.0), 1024.0);
        assert_eq!(BinOp::Pow.apply(4.0, 0.5), 2.0);
        assert_eq!(BinOp::Max.apply(1.0, 2.0), 2.0);
        assert_eq!(BinOp::Min.apply(1.0, 2.0), 1.0);
        for op in [BinOp::Max, BinOp::Min] {
            assert!(op.apply(f32::NAN, 1.0).is_nan());
            assert!(op.apply(1.0, f32::NAN).is_nan());
        }
        assert_eq!(BinOp::Div.apply(1.0, 0.0), f32::INFINITY);
    }

    #[test]
    fn binary_matches_naive_broadcasting() {
        let mut rng = Rng::new(1);
        for case in 0..300 {
            let rank = case % 6;
            let (shape, [(sha, sa), (shb, sb), _]) = bcast_case(&mut rng, rank);
            let a: Vec<f32> = rng
                .vec(sha.iter().product())
                .iter()
                .map(|v| v + 2.0)
                .collect();
            let b = rng.vec(shb.iter().product());
            for op in BINOPS {
                let want = naive2(&a, &sa, &b, &sb, &shape, |x, y| op.apply(x, y));
                let mut out = vec![0.0; want.len()];
                ok(|| binary(op, &a, &sa, &b, &sb, &mut out, &shape));
                assert_eq!(out, want, "{op:?} {shape:?} {sa:?} {sb:?}");
            }
        }
    }

    #[test]
    fn binary_scalar_row_and_column_broadcast() {
        let a: Vec<f32> = (0..6).map(|v| v as f32).collect();
        let mut out = [0.0; 6];
        // Scalar.
        binary(BinOp::Add, &a, &[3, 1], &[10.0], &[0, 0], &mut out, &[2, 3]);
        assert_eq!(out, [10.0, 11.0, 12.0, 13.0, 14.0, 15.0]);
        // Row broadcast (bias over rows).
        binary(
            BinOp::Mul,
            &a,
            &[3, 1],
            &[1.0, 2.0, 3.0],
            &[0, 1],
            &mut out,
            &[2, 3],
        );
        assert_eq!(out, [0.0, 2.0, 6.0, 3.0, 8.0, 15.0]);
        // Column broadcast, scalar on the left.
        binary(
            BinOp::Sub,
            &[1.0, 2.0],
            &[1, 0],
            &a,
            &[3, 1],
            &mut out,
            &[2, 3],
        );
        assert_eq!(out, [1.0, 0.0, -1.0, -1.0, -2.0, -3.0]);
        // Transposed read (non-unit inner stride).
        binary(BinOp::Add, &a, &[1, 2], &[0.0], &[0, 0], &mut out, &[2, 3]);
        assert_eq!(out, [0.0, 2.0, 4.0, 1.0, 3.0, 5.0]);
        // Rank 0.
        let mut o = [0.0];
        binary(BinOp::Pow, &[3.0], &[], &[2.0], &[], &mut o, &[]);
        assert_eq!(o, [9.0]);
    }

    #[test]
    fn binary_inplace_both_sides() {
        let mut rng = Rng::new(2);
        for case in 0..200 {
            let (shape, [(shb, sb), ..]) = bcast_case(&mut rng, case % 5);
            let n: usize = shape.iter().product();
            let acc0: Vec<f32> = rng.vec(n).iter().map(|v| v + 2.0).collect();
            let other = rng.vec(shb.iter().product());
            let cs = strides_of(&shape);
            for op in BINOPS {
                for lhs in [true, false] {
                    let want = naive2(&acc0, &cs, &other, &sb, &shape, |x, y| {
                        if lhs { op.apply(x, y) } else { op.apply(y, x) }
                    });
                    let mut acc = acc0.clone();
                    ok(|| binary_inplace(op, &mut acc, &other, &sb, &shape, lhs));
                    assert_close(&acc, &want, 0.0);
                }
            }
        }
    }

    #[test]
    fn i64_semantics() {
        use BinOp::*;
        assert_eq!(Add.apply_i64(i64::MAX, 1), i64::MIN);
        assert_eq!(Sub.apply_i64(i64::MIN, 1), i64::MAX);
        assert_eq!(Mul.apply_i64(i64::MAX, 2), -2);
        assert_eq!(Div.apply_i64(7, 2), 3);
        assert_eq!(Div.apply_i64(-7, 2), -3);
        assert_eq!(Div.apply_i64(5, 0), 0);
        assert_eq!(Div.apply_i64(i64::MIN, -1), i64::MIN);
        assert_eq!(Pow.apply_i64(3, 4), 81);
        assert_eq!(Pow.apply_i64(-2, 3), -8);
        assert_eq!(Pow.apply_i64(0, 0), 1);
        assert_eq!(Pow.apply_i64(2, 64), 0);
        assert_eq!(Pow.apply_i64(3, 99), 3i64.wrapping_pow(99));
        assert_eq!(Pow.apply_i64(3, i64::MAX) & 1, 1); // wraps, and terminates at once
        assert_eq!(Pow.apply_i64(2, -1), 0);
        assert_eq!(Pow.apply_i64(1, -3), 1);
        assert_eq!(Pow.apply_i64(-1, -3), -1);
        assert_eq!(Pow.apply_i64(-1, -2), 1);
        assert_eq!(Pow.apply_i64(0, -1), 0);
        assert_eq!(Max.apply_i64(-1, 3), 3);
        assert_eq!(Min.apply_i64(-1, 3), -1);

        let mut out = [0i64; 6];
        ok(|| {
            binary_i64(
                Div,
                &[6, 7, 8, 9, 10, 11],
                &[3, 1],
                &[2, 0],
                &[1, 0],
                &mut out,
                &[2, 3],
            )
        });
        assert_eq!(out, [3, 3, 4, 0, 0, 0]);
    }

    #[test]
    fn unary_values() {
        let close = |got: f32, want: f32| assert!((got - want).abs() <= 1e-6, "{got} vs {want}");
        close(UnOp::Neg.apply(2.0), -2.0);
        close(UnOp::Sqrt.apply(2.0), core::f32::consts::SQRT_2);
        close(UnOp::Exp.apply(1.0), core::f32::consts::E);
        close(UnOp::Erf.apply(0.5), 0.520_499_9);
        close(UnOp::Tanh.apply(0.5), 0.462_117_16);
        close(UnOp::Sigmoid.apply(0.0), 0.5);
        close(UnOp::Sigmoid.apply(2.0), 0.880_797_1);
        close(UnOp::Sigmoid.apply(-2.0), 0.119_202_92);
        assert_eq!(UnOp::Sigmoid.apply(200.0), 1.0);
        assert_eq!(UnOp::Sigmoid.apply(-200.0), 0.0);
        assert_eq!(UnOp::Sigmoid.apply(f32::INFINITY), 1.0);
        assert_eq!(UnOp::Sigmoid.apply(f32::NEG_INFINITY), 0.0);
        assert!((UnOp::Sigmoid.apply(-80.0) / libm::expf(-80.0) - 1.0).abs() < 1e-6);
        close(UnOp::Relu.apply(-1.0), 0.0);
        close(UnOp::Relu.apply(1.5), 1.5);
        assert!(UnOp::Relu.apply(f32::NAN).is_nan());
        close(UnOp::Sin.apply(1.0), 0.841_470_96);
        close(UnOp::Cos.apply(1.0), 0.540_302_3);
        close(UnOp::Gelu.apply(1.0), 0.841_344_8);
        close(UnOp::Gelu.apply(-1.0), -0.158_655_26);
        close(UnOp::GeluTanh.apply(1.0), 0.841_192);
        close(UnOp::GeluTanh.apply(-0.5), -0.154_286);
        close(UnOp::Abs.apply(-3.0), 3.0);
        close(UnOp::Reciprocal.apply(4.0), 0.25);
        assert!(UnOp::Sqrt.apply(-1.0).is_nan());
    }

    #[test]
    fn unary_slices_match_apply() {
        let ops = [
            UnOp::Neg,
            UnOp::Sqrt,
            UnOp::Exp,
            UnOp::Erf,
            UnOp::Tanh,
            UnOp::Sigmoid,
            UnOp::Relu,
            UnOp::Sin,
            UnOp::Cos,
            UnOp::Gelu,
            UnOp::GeluTanh,
            UnOp::Abs,
            UnOp::Reciprocal,
        ];
        let x: Vec<f32> = Rng::new(3).vec(50).iter().map(|v| v * 6.0).collect();
        for op in ops {
            let want: Vec<f32> = x.iter().map(|&v| op.apply(v)).collect();
            let mut out = vec![0.0; x.len()];
            ok(|| unary(op, &x, &mut out));
            assert_close(&out, &want, 0.0);
            let mut y = x.clone();
            unary_inplace(op, &mut y);
            assert_close(&y, &want, 0.0);
        }
    }

    #[test]
    fn compare_and_select_broadcast() {
        let mut rng = Rng::new(4);
        let ops = [
            CmpOp::Equal,
            CmpOp::Less,
            CmpOp::Greater,
            CmpOp::LessOrEqual,
            CmpOp::GreaterOrEqual,
        ];
        for case in 0..200 {
            let (shape, [(sha, sa), (shb, sb), (shc, sc)]) = bcast_case(&mut rng, case % 6);
            let a: Vec<i64> = (0..sha.iter().product())
                .map(|_| rng.below(3) as i64)
                .collect();
            let b: Vec<i64> = (0..shb.iter().product())
                .map(|_| rng.below(3) as i64)
                .collect();
            for op in ops {
                let want = naive2(&a, &sa, &b, &sb, &shape, |x, y| op.apply(x, y));
                let mut out = vec![false; want.len()];
                ok(|| compare(op, &a, &sa, &b, &sb, &mut out, &shape));
                assert_eq!(out, want);
            }
            let c: Vec<bool> = (0..shc.iter().product())
                .map(|_| rng.below(2) == 0)
                .collect();
            let want: Vec<i64> = indices(&shape)
                .iter()
                .map(|i| {
                    if c[dot_idx(i, &sc)] {
                        a[dot_idx(i, &sa)]
                    } else {
                        b[dot_idx(i, &sb)]
                    }
                })
                .collect();
            let mut out = vec![0; want.len()];
            ok(|| select(&c, &sc, &a, &sa, &b, &sb, &mut out, &shape));
            assert_eq!(out, want, "{shape:?} {sc:?} {sa:?} {sb:?}");
        }
        let mut out = [true; 2];
        compare(
            CmpOp::Equal,
            &[f32::NAN, 1.0],
            &[1],
            &[f32::NAN],
            &[0],
            &mut out,
            &[2],
        );
        assert_eq!(out, [false, false]);
        let mut n = [false; 3];
        ok(|| not(&[true, false, true], &mut n));
        assert_eq!(n, [false, true, false]);
    }

    #[test]
    fn casts() {
        let x = [f32::NAN, 1e20, -1e20, -2.7, 2.7, 300.0, -0.0];
        let mut i32s = [0i32; 7];
        cast(&x, &mut i32s);
        assert_eq!(i32s, [0, i32::MAX, i32::MIN, -2, 2, 300, 0]);
        let mut u8s = [0u8; 7];
        cast(&x, &mut u8s);
        assert_eq!(u8s, [0, 255, 0, 0, 2, 255, 0]);
        let mut i8s = [0i8; 7];
        cast(&x, &mut i8s);
        assert_eq!(i8s, [0, 127, -128, -2, 2, 127, 0]);
        let mut bs = [false; 7];
        cast(&x, &mut bs);
        assert_eq!(bs, [true, true, true, true, true, true, false]);
        let mut f = [0.0f32; 2];
        cast(&[true, false], &mut f);
        assert_eq!(f, [1.0, 0.0]);
        let mut w = [0i32; 3];
        cast(&[(1i64 << 40) + 5, -1, 1 << 31], &mut w);
        assert_eq!(w, [5, -1, i32::MIN]);
        let mut u = [0u8; 2];
        cast(&[-1i8, 5], &mut u);
        assert_eq!(u, [255, 5]);
        let mut d = [0.0f32; 2];
        cast(&[1e300f64, 0.1], &mut d);
        assert_eq!(d, [f32::INFINITY, 0.1]);
        let mut ib = [0i64; 2];
        cast(&[true, false], &mut ib);
        assert_eq!(ib, [1, 0]);
        let mut bb = [false; 2];
        cast(&[3u8, 0], &mut bb);
        assert_eq!(bb, [true, false]);
        cast(&[true, false], &mut bb);
        assert_eq!(bb, [true, false]);
        // Every pair exists.
        fn all<S: Copy + Default>()
        where
            f32: CastFrom<S>,
            f64: CastFrom<S>,
            i32: CastFrom<S>,
            i64: CastFrom<S>,
            u8: CastFrom<S>,
            i8: CastFrom<S>,
            bool: CastFrom<S>,
        {
            let s = [S::default()];
            cast::<S, f32>(&s, &mut [0.0]);
            cast::<S, f64>(&s, &mut [0.0]);
            cast::<S, i32>(&s, &mut [0]);
            cast::<S, i64>(&s, &mut [0]);
            cast::<S, u8>(&s, &mut [0]);
            cast::<S, i8>(&s, &mut [0]);
            cast::<S, bool>(&s, &mut [true]);
        }
        all::<f32>();
        all::<f64>();
        all::<i32>();
        all::<i64>();
        all::<u8>();
        all::<i8>();
        all::<bool>();
    }

    #[test]
    fn short_slices_do_not_panic() {
        let shape = [3, 4];
        let s = [4, 1];
        let a = [1.0f32; 12];
        let short = [1.0f32; 5];
        let mut out = [0.0f32; 12];
        let mut out_short = [0.0f32; 7];
        for op in BINOPS {
            violates(|| binary(op, &short, &s, &a, &s, &mut out, &shape));
            violates(|| binary(op, &a, &s, &short, &s, &mut out, &shape));
            violates(|| binary(op, &a, &s, &a, &s, &mut out_short, &shape));
            violates(|| binary(op, &a, &s[..1], &a, &s, &mut out, &shape));
            violates(|| binary(op, &a, &[usize::MAX, 1], &a, &s, &mut out, &shape));
            violates(|| binary(op, &a, &[0; 9], &a, &[0; 9], &mut out, &[1; 9]));
            violates(|| binary(op, &a, &s, &a, &s, &mut out, &[usize::MAX, usize::MAX]));
            violates(|| binary(op, &[], &s, &a, &s, &mut out, &shape));
            violates(|| binary_inplace(op, &mut out, &short, &s, &shape, true));
            violates(|| binary_inplace(op, &mut out_short, &a, &s, &shape, false));
        }
        violates(|| binary_i64(BinOp::Add, &[1; 3], &s, &[1; 12], &s, &mut [0; 12], &shape));
        violates(|| compare(CmpOp::Less, &short, &s, &a, &s, &mut [false; 12], &shape));
        violates(|| compare(CmpOp::Less, &a, &s, &a, &s, &mut [false; 2], &shape));
        violates(|| select(&[true; 2], &s, &a, &s, &a, &s, &mut out, &shape));
        violates(|| select(&[true; 12], &s, &a, &[9, 9], &a, &s, &mut out, &shape));
        violates(|| unary(UnOp::Exp, &short, &mut out));
        violates(|| not(&[true; 2], &mut [false; 3]));
        violates(|| cast(&[1.0f32; 2], &mut [0i64; 3]));
    }
}

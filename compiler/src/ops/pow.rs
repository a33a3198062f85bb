//! `Pow`: `X ^ Y` elementwise with numpy broadcasting. The exponent may have another type than
//! the base; the output has the base's type.
//!
//! f32 ^ f32 is computed in f32; any other mix with a float is computed in f64 (as C++'s
//! `std::pow` promotes it) and converted to the base's type (integers truncate toward zero,
//! saturating). Integer ^ integer is exact with wrapping; a negative exponent gives
//! `trunc(1 / x^n)` (0 for `|x| > 1`, and 0 for `x = 0`, like integer division by zero).

use super::common::{NUMERIC, Num, check_dtype, fact, numel_u64, tensor};
use super::where_op::{broadcast_checked, broadcast_indices};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{DType, Elem, Tensor, TensorType};
use crate::for_each_num;

const BASE_TYPES: &[DType] = &[DType::F32, DType::F64, DType::I32, DType::I64];

#[derive(Clone, Debug, PartialEq)]
pub struct Pow;

impl ParseOp for Pow {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Pow)
    }
}

/// `x^n` for integers, wrapping on overflow.
fn int_pow<T: Num>(x: T, n: i64) -> T {
    if n < 0 {
        return if x == T::one() {
            T::one()
        } else if x == T::one().neg() {
            if n % 2 == 0 { T::one() } else { x }
        } else {
            T::zero()
        };
    }
    let (mut base, mut e, mut acc) = (x, n as u64, T::one());
    while e > 0 {
        if e & 1 == 1 {
            acc = acc.mul(base);
        }
        base = base.mul(base);
        e >>= 1;
    }
    acc
}

/// The exponent's elements as i64 (integer exponents) or f64 (float exponents).
enum Exps {
    Int(Vec<i64>),
    Float(Vec<f64>),
}

fn exponents(y: &Tensor) -> OpResult<Exps> {
    Ok(if y.dtype().is_float() {
        Exps::Float(y.to_f64_vec())
    } else {
        for_each_num!(y.dtype(), "Y", E => Exps::Int(y.view::<E>()?.iter().map(|v| v.to_i64()).collect()))
    })
}

/// Maps `f(x, y)` over the broadcast operands.
fn map<X: Copy, Y: Copy, O>(
    xv: &[X],
    yv: &[Y],
    ix: &[usize],
    iy: &[usize],
    f: impl Fn(X, Y) -> O,
) -> OpResult<Vec<O>> {
    ix.iter()
        .zip(iy)
        .map(|(&i, &j)| match (xv.get(i), yv.get(j)) {
            (Some(&a), Some(&b)) => Ok(f(a, b)),
            _ => Err(OpError::new("tensor data does not match its shape")),
        })
        .collect()
}

fn pow_typed<T: Num>(xv: &[T], y: &Exps, ix: &[usize], iy: &[usize]) -> OpResult<Vec<T>> {
    match y {
        Exps::Float(yv) => map(xv, yv, ix, iy, |a, b| T::from_f64(a.to_f64().powf(b))),
        Exps::Int(yv) if T::DTYPE.is_float() => map(xv, yv, ix, iy, |a, b| {
            T::from_f64(a.to_f64().powf(b as f64))
        }),
        Exps::Int(yv) => map(xv, yv, ix, iy, int_pow),
    }
}

impl Operator for Pow {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "X")?;
        let y = fact(inputs, 1, "Y")?;
        check_dtype(x.ty.dtype, BASE_TYPES, "X")?;
        check_dtype(y.ty.dtype, NUMERIC, "Y")?;
        let shape = broadcast_checked(&[&x.ty.shape, &y.ty.shape])?;
        Ok(vec![TensorType::new(x.ty.dtype, shape)?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "X")?;
        let y = tensor(inputs, 1, "Y")?;
        check_dtype(x.dtype(), BASE_TYPES, "X")?;
        let (shape, idx) = broadcast_indices(&[x.shape(), y.shape()])?;
        let (ix, iy) = (&idx[0], &idx[1]);
        let out = match (x.dtype(), y.dtype()) {
            (DType::F32, DType::F32) => Tensor::from_vec(
                shape,
                map(x.view::<f32>()?, y.view::<f32>()?, ix, iy, f32::powf)?,
            )?,
            (DType::F32, _) => {
                Tensor::from_vec(shape, pow_typed(x.view::<f32>()?, &exponents(y)?, ix, iy)?)?
            }
            (DType::F64, _) => {
                Tensor::from_vec(shape, pow_typed(x.view::<f64>()?, &exponents(y)?, ix, iy)?)?
            }
            (DType::I32, _) => {
                Tensor::from_vec(shape, pow_typed(x.view::<i32>()?, &exponents(y)?, ix, iy)?)?
            }
            (DType::I64, _) => {
                Tensor::from_vec(shape, pow_typed(x.view::<i64>()?, &exponents(y)?, ix, iy)?)?
            }
            (other, _) => op_bail!("input 'X' has type {other}; supported: f32, f64, i32, i64"),
        };
        Ok(vec![out])
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, numel_u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(x: Tensor, y: Tensor) -> OpResult<Tensor> {
        Ok(Pow
            .eval(&[Some(&x), Some(&y)], &EvalCtx::default())?
            .remove(0))
    }

    #[test]
    fn mixed_types() {
        let x = Tensor::from_vec(vec![4], vec![2i32, -1, 3, 2]).unwrap();
        let y = Tensor::from_vec(vec![4], vec![10i64, -3, 0, -1]).unwrap();
        assert_eq!(
            run(x.clone(), y).unwrap().view::<i32>().unwrap(),
            &[1024, -1, 1, 0]
        );
        let y = Tensor::from_vec(vec![4], vec![0.5f32, 2.0, 2.0, -1.0]).unwrap();
        assert_eq!(run(x, y).unwrap().view::<i32>().unwrap(), &[1, 1, 9, 0]);
        let x = Tensor::from_vec(vec![2], vec![2.0f32, 4.0]).unwrap();
        let y = Tensor::scalar(3u8);
        assert_eq!(run(x, y).unwrap().view::<f32>().unwrap(), &[8.0, 64.0]);
        // Wrapping, no overflow panic.
        let x = Tensor::scalar(3i64);
        let y = Tensor::scalar(200i64);
        assert!(run(x, y).is_ok());
    }

    #[test]
    fn rejects_unsupported_base() {
        let x = TensorType::new(DType::U8, vec![2]).unwrap();
        let y = TensorType::new(DType::F32, vec![2]).unwrap();
        let err = Pow
            .infer(&[
                Some(Fact {
                    ty: &x,
                    value: None,
                }),
                Some(Fact {
                    ty: &y,
                    value: None,
                }),
            ])
            .unwrap_err();
        assert_eq!(
            err.0,
            "input 'X' has type u8; supported: f32, f64, i32, i64"
        );
        let b = TensorType::new(DType::Bool, vec![2]).unwrap();
        let err = Pow
            .infer(&[
                Some(Fact {
                    ty: &y,
                    value: None,
                }),
                Some(Fact {
                    ty: &b,
                    value: None,
                }),
            ])
            .unwrap_err();
        assert!(err.0.starts_with("input 'Y' has type bool"), "{err}");
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, elementwise_rule, lower_binary};
    use crate::ir::{DType};
    use crate::ops::{OpError, OpResult};
    impl Lower for super::Pow {
        fn rule(&self, n: &NodeView) -> Rule {
            elementwise_rule(n)
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            if cx.view.in_ty(0)?.dtype != DType::F32 || cx.view.in_ty(1)?.dtype != DType::F32 {
                return Err(OpError::new("only f32 base and exponent are lowered"));
            }
            lower_binary(cx, quote!(Pow))
        }
    }
}

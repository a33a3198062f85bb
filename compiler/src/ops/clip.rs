//! `Clip`: limits the input to `[min, max]`. Before opset 11 the bounds are float attributes;
//! from opset 11 on they are optional one-element inputs of the input's type. A missing bound is
//! the type's lowest / highest finite value (`numeric_limits::lowest()` / `max()`; before
//! opset 11, -/+ `f32::MAX`). When `min > max` every element becomes `max`; NaN elements stay
//! NaN.

use super::common::{NUMERIC, check_dtype, fact, numel_u64, opt_fact, opt_tensor, tensor};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_num;
use crate::ir::{Elem, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Clip {
    /// Opset < 11: the `min` / `max` attributes (defaults: -/+ `f32::MAX`, as the spec says).
    pub attr_bounds: Option<(f32, f32)>,
}

impl ParseOp for Clip {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        if ctx.opset < 11 {
            if ctx.n_inputs > 1 {
                op_bail!(
                    "min and max are attributes before opset 11, but the node has {} inputs",
                    ctx.n_inputs
                );
            }
            Ok(Clip {
                attr_bounds: Some((
                    ctx.attrs.float_or("min", f32::MIN)?,
                    ctx.attrs.float_or("max", f32::MAX)?,
                )),
            })
        } else {
            if ctx.n_inputs > 3 {
                op_bail!(
                    "Clip takes at most 3 inputs (input, min, max), the node has {}",
                    ctx.n_inputs
                );
            }
            Ok(Clip { attr_bounds: None })
        }
    }
}

/// The lowest and highest finite values of a type.
trait Limits: Elem {
    fn lowest() -> Self;
    fn highest() -> Self;
}

macro_rules! limits {
    ($($t:ty),*) => {
        $(impl Limits for $t {
            fn lowest() -> Self {
                <$t>::MIN
            }
            fn highest() -> Self {
                <$t>::MAX
            }
        })*
    };
}

limits!(f32, f64, i8, u8, i32, i64);

fn clip<T: PartialOrd>(x: T, lo: T, hi: T) -> T {
    let v = if x < lo { lo } else { x };
    if v > hi { hi } else { v }
}

/// A bound input's single element.
fn bound<T: Elem>(t: Option<&Tensor>, what: &str) -> OpResult<Option<T>> {
    let Some(t) = t else { return Ok(None) };
    let v = t
        .view::<T>()
        .map_err(|e| OpError::new(format!("input '{what}': {e}")))?;
    match v {
        [x] => Ok(Some(*x)),
        _ => op_bail!(
            "input '{what}' must have exactly one element, it has shape {}",
            crate::ir::ShapeDisplay(t.shape())
        ),
    }
}

impl Operator for Clip {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "input")?;
        check_dtype(x.ty.dtype, NUMERIC, "input")?;
        if self.attr_bounds.is_some() {
            check_dtype(x.ty.dtype, super::common::FLOATS, "input")?;
        }
        for (i, what) in [(1, "min"), (2, "max")] {
            if let Some(b) = opt_fact(inputs, i) {
                if b.ty.dtype != x.ty.dtype {
                    op_bail!("input '{what}' has type {}, the input has {}", b.ty, x.ty);
                }
                if b.ty.numel() != 1 {
                    op_bail!(
                        "input '{what}' must have exactly one element, it has type {}",
                        b.ty
                    );
                }
            }
        }
        Ok(vec![x.ty.clone()])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "input")?;
        for_each_num!(x.dtype(), "input", T => {
            let (lo, hi): (Option<T>, Option<T>) = match self.attr_bounds {
                Some((lo, hi)) => {
                    if !x.dtype().is_float() {
                        op_bail!("input has type {}; before opset 11 Clip takes f32 or f64", x.dtype());
                    }
                    (Some(T::from_f64(lo as f64)), Some(T::from_f64(hi as f64)))
                }
                None => (bound::<T>(opt_tensor(inputs, 1), "min")?, bound::<T>(opt_tensor(inputs, 2), "max")?),
            };
            let lo = lo.unwrap_or_else(T::lowest);
            let hi = hi.unwrap_or_else(T::highest);
            let v: Vec<T> = x.view::<T>()?.iter().map(|&v| clip(v, lo, hi)).collect();
            Ok(vec![Tensor::from_vec(x.shape().to_vec(), v)?])
        })
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, numel_u64)
    }
}

/// No kernel yet: code generation reports this op with a clear error (the BLInD graphs have none
/// after folding).
impl crate::codegen::Lower for Clip {}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::{Attr, Attrs};
    use std::collections::BTreeMap;

    fn parse(opset: i64, attrs: &[(&str, f32)], n_inputs: usize) -> (OpResult<Clip>, Vec<String>) {
        let map = attrs
            .iter()
            .map(|(k, v)| (k.to_string(), Attr::Float(*v)))
            .collect::<BTreeMap<_, _>>();
        let attrs = Attrs::new(map);
        let r = Clip::parse(&ParseCtx {
            attrs: &attrs,
            opset,
            n_inputs,
            n_outputs: 1,
        });
        (r, attrs.unread())
    }

    #[test]
    fn attributes_before_opset_11() {
        let (r, unread) = parse(10, &[("min", -1.0)], 1);
        let c = r.unwrap();
        assert!(unread.is_empty());
        let x = Tensor::from_vec(vec![3], vec![-5.0f32, 0.5, f32::INFINITY]).unwrap();
        let out = c.eval(&[Some(&x)], &EvalCtx::default()).unwrap();
        assert_eq!(out[0].view::<f32>().unwrap(), &[-1.0, 0.5, f32::MAX]);
        // From opset 11 the attributes are not read, so the importer rejects them.
        let (_, unread) = parse(11, &[("min", -1.0)], 1);
        assert_eq!(unread, vec!["min".to_string()]);
        assert!(parse(10, &[], 3).0.is_err());
    }

    #[test]
    fn bound_inputs() {
        let c = parse(13, &[], 3).0.unwrap();
        let x = Tensor::from_vec(vec![4], vec![-5i8, 0, 7, 100]).unwrap();
        let hi = Tensor::from_vec(vec![1], vec![7i8]).unwrap();
        let out = c
            .eval(&[Some(&x), None, Some(&hi)], &EvalCtx::default())
            .unwrap();
        assert_eq!(out[0].view::<i8>().unwrap(), &[-5, 0, 7, 7]);
        let bad = Tensor::from_vec(vec![2], vec![1i8, 2]).unwrap();
        let err = c
            .eval(&[Some(&x), Some(&bad)], &EvalCtx::default())
            .unwrap_err();
        assert_eq!(
            err.0,
            "input 'min' must have exactly one element, it has shape [2]"
        );
        let f = Tensor::scalar(1.0f32);
        let err = c.infer(&[
            Some(Fact {
                ty: &x.ty(),
                value: None,
            }),
            Some(Fact {
                ty: &f.ty(),
                value: None,
            }),
        ]);
        assert_eq!(
            err.unwrap_err().0,
            "input 'min' has type f32[], the input has i8[4]"
        );
    }
}

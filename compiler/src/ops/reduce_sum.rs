//! `ReduceSum`: sums over `axes` (attribute before opset 13, optional constant input from 13;
//! none or empty = all axes, or nothing at all with `noop_with_empty_axes`). `keepdims` keeps
//! the reduced axes as size 1. Holds the reduction helper that `ReduceMean` shares.

use super::common::{NUMERIC, Num, check_dtype, fact, opt_fact, opt_tensor, tensor};
use super::index::{for_each_index, norm_axes};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_num;
use crate::ir::{Tensor, TensorType, strides};

/// Attributes of the sum-like reductions (`ReduceSum`, `ReduceMean`).
#[derive(Clone, Debug, PartialEq)]
pub struct Reduce {
    /// The `axes` attribute, in the opsets where `axes` is one; `None` there means all axes.
    pub axes_attr: Option<Vec<i64>>,
    /// Whether `axes` is input 1 (the newer opsets).
    pub axes_input: bool,
    pub keepdims: bool,
    pub noop_with_empty_axes: bool,
}

impl Reduce {
    /// Parses the attributes; `axes` became an input at opset `input_since`.
    pub(crate) fn parse(ctx: &ParseCtx, input_since: i64) -> OpResult<Reduce> {
        let axes_input = ctx.opset >= input_since;
        let (axes_attr, noop_with_empty_axes) = if axes_input {
            (None, ctx.attrs.int_or("noop_with_empty_axes", 0)? != 0)
        } else {
            (ctx.attrs.ints("axes")?, false)
        };
        Ok(Reduce {
            axes_attr,
            axes_input,
            keepdims: ctx.attrs.int_or("keepdims", 1)? != 0,
            noop_with_empty_axes,
        })
    }

    /// Which axes of `shape` are reduced (`None`: the op is the identity), and the output shape.
    /// `axes` is the value of the `axes` input when there is one.
    pub(crate) fn plan(
        &self,
        shape: &[usize],
        axes: Option<&[i64]>,
    ) -> OpResult<(Option<Vec<bool>>, Vec<usize>)> {
        let axes = if self.axes_input {
            axes
        } else {
            self.axes_attr.as_deref()
        };
        let rank = shape.len();
        let mask = match axes {
            Some(a) if !a.is_empty() => {
                let mut m = vec![false; rank];
                for n in norm_axes(a, rank, "'axes'")? {
                    m[n] = true;
                }
                m
            }
            _ if self.noop_with_empty_axes => return Ok((None, shape.to_vec())),
            _ => vec![true; rank],
        };
        let out = shape
            .iter()
            .zip(&mask)
            .filter_map(|(&d, &r)| match (r, self.keepdims) {
                (false, _) => Some(d),
                (true, true) => Some(1),
                (true, false) => None,
            })
            .collect();
        Ok((Some(mask), out))
    }

    /// The `axes` input's value for inference: a constant, or known to be empty from its type.
    fn axes_fact(&self, inputs: &[Option<Fact>]) -> OpResult<Option<Vec<i64>>> {
        if !self.axes_input {
            return Ok(None);
        }
        match opt_fact(inputs, 1) {
            None => Ok(None),
            Some(f) if f.value.is_none() && f.ty.numel() == 0 => Ok(Some(Vec::new())),
            Some(f) => Ok(Some(super::common::const_ints(f, "axes")?)),
        }
    }

    /// Output type of a sum-like reduction.
    pub(crate) fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "data")?;
        check_dtype(x.ty.dtype, NUMERIC, "data")?;
        let axes = self.axes_fact(inputs)?;
        let (_, shape) = self.plan(&x.ty.shape, axes.as_deref())?;
        Ok(vec![TensorType::new(x.ty.dtype, shape)?])
    }

    /// Sums (or means, with `mean`) over the planned axes.
    pub(crate) fn eval(
        &self,
        inputs: &[Option<&Tensor>],
        ctx: &EvalCtx,
        mean: bool,
    ) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "data")?;
        let axes = match opt_tensor(inputs, 1) {
            Some(t) if self.axes_input => Some(
                t.to_i64_vec()
                    .map_err(|e| OpError::new(format!("input 'axes': {e}")))?,
            ),
            _ => None,
        };
        let (mask, shape) = self.plan(x.shape(), axes.as_deref())?;
        let Some(mask) = mask else {
            return Ok(vec![x.clone()]);
        };
        for_each_num!(x.dtype(), "data", T => Ok(vec![reduce_sum::<T>(x, &mask, shape, ctx, mean)?]))
    }
}

/// Sums `x` over the axes where `mask` is set into a tensor of `out_shape` (whose element count
/// must be that of the kept axes); with `mean`, divides by the number of summed elements.
/// Floats accumulate in f64 when `ctx.accumulate_f64`; integers wrap.
pub(crate) fn reduce_sum<T: Num>(
    x: &Tensor,
    mask: &[bool],
    out_shape: Vec<usize>,
    ctx: &EvalCtx,
    mean: bool,
) -> OpResult<Tensor> {
    let src = x.view::<T>()?;
    let shape = x.shape();
    if mask.len() != shape.len() {
        return Err(OpError::new(
            "internal: reduction mask does not match the rank",
        ));
    }
    // Row-major strides of the kept axes (0 on reduced ones) give each element's output slot.
    let kept: Vec<usize> = shape
        .iter()
        .zip(mask)
        .map(|(&d, &r)| if r { 1 } else { d })
        .collect();
    let kept_strides = strides(&kept);
    let out_strides: Vec<usize> = kept_strides
        .iter()
        .zip(mask)
        .map(|(&s, &r)| if r { 0 } else { s })
        .collect();
    let n_out = crate::ir::numel(&kept)?;
    if crate::ir::numel(&out_shape)? != n_out {
        return Err(OpError::new("internal: reduction output shape mismatch"));
    }
    let count: usize = shape
        .iter()
        .zip(mask)
        .filter(|(_, r)| **r)
        .map(|(&d, _)| d)
        .product();
    let wide = ctx.accumulate_f64 && T::DTYPE.is_float();
    let mut acc = vec![T::zero(); n_out];
    let mut acc64 = vec![0.0f64; if wide { n_out } else { 0 }];
    let mut flat = 0usize;
    let mut err = None;
    for_each_index(shape, |idx| {
        let o: usize = idx.iter().zip(&out_strides).map(|(&i, &s)| i * s).sum();
        match (src.get(flat), acc.get_mut(o)) {
            (Some(&v), Some(a)) => {
                if wide {
                    acc64[o] += v.to_f64();
                } else {
                    *a = a.add(v);
                }
            }
            _ => {
                err = Some(OpError::new(
                    "input 'data' is smaller than its shape claims",
                ))
            }
        }
        flat += 1;
    });
    if let Some(e) = err {
        return Err(e);
    }
    let out: Vec<T> = if wide {
        acc64
            .iter()
            .map(|&s| T::from_f64(if mean { s / count as f64 } else { s }))
            .collect()
    } else if !mean {
        acc
    } else if T::DTYPE.is_float() {
        acc.iter()
            .map(|&s| T::from_f64(s.to_f64() / count as f64))
            .collect()
    } else {
        // Integer mean: truncating division of the (wrapped) sum; an empty set gives 0.
        acc.iter()
            .map(|&s| T::from_i64(s.to_i64().checked_div(count as i64).unwrap_or(0)))
            .collect()
    };
    Ok(Tensor::from_vec(out_shape, out)?)
}

#[derive(Clone, Debug, PartialEq)]
pub struct ReduceSum(pub Reduce);

impl ParseOp for ReduceSum {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        Ok(ReduceSum(Reduce::parse(ctx, 13)?))
    }
}

impl Operator for ReduceSum {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        self.0.infer(inputs)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        self.0.eval(inputs, ctx, false)
    }

    fn flops(&self, inputs: &[Option<&TensorType>], _outputs: &[TensorType]) -> u64 {
        inputs
            .first()
            .copied()
            .flatten()
            .map_or(0, super::common::numel_u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::{Attr, Attrs};

    fn parse(opset: i64, attrs: Vec<(&str, Attr)>) -> ReduceSum {
        let attrs = Attrs::new(attrs.into_iter().map(|(k, v)| (k.to_string(), v)).collect());
        let ctx = ParseCtx {
            attrs: &attrs,
            opset,
            n_inputs: 2,
            n_outputs: 1,
        };
        ReduceSum::parse(&ctx).unwrap()
    }

    #[test]
    fn axes_by_opset_keepdims_and_noop() {
        let x = Tensor::from_vec(vec![2, 3], vec![1i64, 2, 3, 4, 5, 6]).unwrap();
        let ax = Tensor::from_vec(vec![1], vec![-1i64]).unwrap();
        let none = Tensor::from_vec(vec![0], Vec::<i64>::new()).unwrap();
        let ctx = EvalCtx::default();

        let old = parse(
            11,
            vec![("axes", Attr::Ints(vec![0])), ("keepdims", Attr::Int(0))],
        );
        let out = old.eval(&[Some(&x)], &ctx).unwrap().remove(0);
        assert_eq!(
            (out.shape(), out.view::<i64>().unwrap()),
            (&[3][..], &[5, 7, 9][..])
        );

        let new = parse(13, vec![]);
        let out = new.eval(&[Some(&x), Some(&ax)], &ctx).unwrap().remove(0);
        assert_eq!(
            (out.shape(), out.view::<i64>().unwrap()),
            (&[2, 1][..], &[6, 15][..])
        );
        let out = new.eval(&[Some(&x), Some(&none)], &ctx).unwrap().remove(0);
        assert_eq!(
            (out.shape(), out.view::<i64>().unwrap()),
            (&[1, 1][..], &[21][..])
        );

        let noop = parse(13, vec![("noop_with_empty_axes", Attr::Int(1))]);
        let out = noop.eval(&[Some(&x), Some(&none)], &ctx).unwrap().remove(0);
        assert_eq!(out, x);
        // An empty axes input is known from its type alone.
        let xt = x.ty();
        let nt = none.ty();
        let f = |t| Some(Fact { ty: t, value: None });
        assert_eq!(
            noop.0.infer(&[f(&xt), f(&nt)]).unwrap()[0].shape,
            vec![2, 3]
        );
        let err = new.0.infer(&[f(&xt), f(&ax.ty())]).unwrap_err();
        assert!(err.0.contains("'axes' must be a constant"), "{err}");

        let dup = Tensor::from_vec(vec![2], vec![1i64, -1]).unwrap();
        let err = new.eval(&[Some(&x), Some(&dup)], &ctx).unwrap_err();
        assert!(err.0.contains("more than once"), "{err}");
    }

    #[test]
    fn f32_sums_accumulate_in_f64_on_request() {
        let mut v = vec![1.0e8f32];
        v.extend(std::iter::repeat_n(1.0f32, 1000));
        let x = Tensor::from_vec(vec![v.len()], v).unwrap();
        let op = parse(13, vec![("keepdims", Attr::Int(0))]);
        let narrow = op.eval(&[Some(&x)], &EvalCtx::default()).unwrap();
        let wide = op
            .eval(
                &[Some(&x)],
                &EvalCtx {
                    accumulate_f64: true,
                },
            )
            .unwrap();
        assert_eq!(narrow[0].view::<f32>().unwrap(), &[1.0e8]);
        assert_eq!(wide[0].view::<f32>().unwrap(), &[1.0e8 + 1000.0]);
    }
}

/// Lowering of the sum-like reductions: the reduced axes must be adjacent, so that the input is
/// an `[outer, reduced, inner]` view.
pub(crate) mod lower {
    use proc_macro2::{Ident, TokenStream};
    use quote::quote;

    use crate::codegen::lower::{Lower, LowerCx, lit};
    use crate::ir::DType;
    use crate::ops::{OpError, OpResult};

    pub(crate) fn lower_reduce(
        r: &super::Reduce,
        cx: &mut LowerCx,
        kernel: Ident,
    ) -> OpResult<TokenStream> {
        let x = cx.view.in_ty(0)?.clone();
        if x.dtype != DType::F32 {
            return Err(OpError::new("only f32 inputs are lowered"));
        }
        let axes = match cx.view.const_input(1) {
            Some(t) => Some(t.to_i64_vec()?),
            None if cx.view.has_input(1) && cx.view.in_ty(1)?.numel() == 0 => Some(Vec::new()),
            None if cx.view.has_input(1) => return Err(OpError::new("'axes' must be a constant")),
            None => None,
        };
        let (mask, _) = r.plan(&x.shape, axes.as_deref())?;
        let xi = cx.input(0)?;
        let o = cx.output(0)?;
        let Some(mask) = mask else {
            return Ok(quote!(rt::index::copy(#xi, #o)));
        };
        let first = mask.iter().position(|&m| m).unwrap_or(0);
        let last = mask.iter().rposition(|&m| m).unwrap_or(0);
        if mask[first..=last].iter().any(|&m| !m) {
            return Err(OpError::new("reducing non-adjacent axes is not lowered"));
        }
        let outer: usize = x.shape[..first].iter().product();
        let red: usize = x.shape[first..=last].iter().product();
        let inner: usize = x.shape[last + 1..].iter().product();
        let (outer, red, inner) = (lit(outer), lit(red), lit(inner));
        Ok(quote!(rt::reduce::#kernel(#xi, #o, #outer, #red, #inner)))
    }

    impl Lower for super::ReduceSum {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            lower_reduce(&self.0, cx, crate::codegen::lower::ident("reduce_sum"))
        }
    }
}

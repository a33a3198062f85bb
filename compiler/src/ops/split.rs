//! `Split`: cuts a tensor into pieces along `axis`. The piece sizes come from the `split`
//! attribute (before opset 13) or the optional constant `split` input (from 13); without them
//! the axis is cut into equal parts, one per declared output, or, from opset 18, into
//! `num_outputs` parts of `ceil(dim / num_outputs)` with a smaller last part.

use super::common::{const_ints, fact, norm_axis, opt_fact, opt_tensor, tensor};
use super::index::around_axis;
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_dtype;
use crate::ir::{Elem, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Split {
    pub axis: i64,
    /// The `split` attribute (opset < 13).
    pub split: Option<Vec<i64>>,
    /// The `num_outputs` attribute (opset >= 18).
    pub num_outputs: Option<i64>,
    /// Outputs the node declares.
    pub n_outputs: usize,
}

impl ParseOp for Split {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        let axis = ctx.attrs.int_or("axis", 0)?;
        let split = if ctx.opset < 13 {
            ctx.attrs.ints("split")?
        } else {
            None
        };
        let num_outputs = if ctx.opset >= 18 {
            ctx.attrs.int("num_outputs")?
        } else {
            None
        };
        if let Some(n) = num_outputs {
            if n < 1 {
                return Err(OpError::new(format!(
                    "attribute 'num_outputs'={n} must be at least 1"
                )));
            }
            if n as usize != ctx.n_outputs {
                return Err(OpError::new(format!(
                    "attribute 'num_outputs'={n} but the node declares {} outputs",
                    ctx.n_outputs
                )));
            }
        }
        if ctx.n_outputs == 0 {
            return Err(OpError::new("the node declares no outputs"));
        }
        Ok(Split {
            axis,
            split,
            num_outputs,
            n_outputs: ctx.n_outputs,
        })
    }
}

impl Split {
    /// The normalised axis and the piece sizes along it. `split` is the `split` input's value.
    fn sizes(&self, shape: &[usize], split: Option<&[i64]>) -> OpResult<(usize, Vec<usize>)> {
        let axis = norm_axis(self.axis, shape.len())
            .map_err(|e| OpError::new(format!("attribute 'axis': {e}")))?;
        let dim = shape[axis];
        let given = match (&self.split, split) {
            (Some(a), _) => Some(("attribute 'split'", a.as_slice())),
            // An empty `split` input counts as absent (as in onnxruntime).
            (None, Some(s)) if !s.is_empty() => Some(("input 'split'", s)),
            (None, _) => None,
        };
        let n = self.n_outputs;
        if n == 0 {
            return Err(OpError::new("the node declares no outputs"));
        }
        let sizes = if let Some((what, s)) = given {
            if self.num_outputs.is_some() {
                return Err(OpError::new(format!(
                    "{what} and attribute 'num_outputs' cannot both be given"
                )));
            }
            if s.len() != n {
                return Err(OpError::new(format!(
                    "{what} has {} entries but the node declares {n} outputs",
                    s.len()
                )));
            }
            let mut total = 0usize;
            let mut out = Vec::with_capacity(n);
            for &v in s {
                let v = usize::try_from(v)
                    .map_err(|_| OpError::new(format!("{what}={s:?} has a negative entry")))?;
                total = total.saturating_add(v);
                out.push(v);
            }
            if total != dim {
                return Err(OpError::new(format!(
                    "{what}={s:?} sums to {total} but axis {axis} has size {dim}"
                )));
            }
            out
        } else if self.num_outputs.is_some() {
            // ceil(dim / n) per piece; the last one takes what is left.
            let chunk = dim.div_ceil(n);
            let before_last = chunk.saturating_mul(n - 1);
            if before_last > dim {
                return Err(OpError::new(format!(
                    "cannot split axis {axis} of size {dim} into {n} outputs of {chunk} \
                     (the last output would have a negative size)"
                )));
            }
            let mut out = vec![chunk; n - 1];
            out.push(dim - before_last);
            out
        } else {
            if !dim.is_multiple_of(n) {
                return Err(OpError::new(format!(
                    "axis {axis} of size {dim} cannot be split into {n} equal outputs; give \
                     'split'"
                )));
            }
            vec![dim / n; n]
        };
        Ok((axis, sizes))
    }
}

fn split<T: Elem>(x: &Tensor, axis: usize, sizes: &[usize]) -> OpResult<Vec<Tensor>> {
    let (outer, _, inner) = around_axis(x.shape(), axis)?;
    let src = x.view::<T>()?;
    let dim: usize = sizes.iter().sum();
    let mut out = Vec::with_capacity(sizes.len());
    let mut offset = 0;
    for &s in sizes {
        let mut v = Vec::with_capacity(outer * s * inner);
        for o in 0..outer {
            let start = (o * dim + offset) * inner;
            let chunk = src
                .get(start..start + s * inner)
                .ok_or_else(|| OpError::new("input is smaller than its shape claims"))?;
            v.extend_from_slice(chunk);
        }
        let mut shape = x.shape().to_vec();
        shape[axis] = s;
        out.push(Tensor::from_vec(shape, v)?);
        offset += s;
    }
    Ok(out)
}

impl Operator for Split {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "input")?;
        let given = match opt_fact(inputs, 1) {
            // Known to be empty from its type alone.
            Some(f) if f.value.is_none() && f.ty.numel() == 0 => None,
            Some(f) => Some(const_ints(f, "split")?),
            None => None,
        };
        let (axis, sizes) = self.sizes(&x.ty.shape, given.as_deref())?;
        sizes
            .iter()
            .map(|&s| {
                let mut shape = x.ty.shape.clone();
                shape[axis] = s;
                Ok(TensorType::new(x.ty.dtype, shape)?)
            })
            .collect()
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "input")?;
        let given = match opt_tensor(inputs, 1) {
            Some(t) => Some(
                t.to_i64_vec()
                    .map_err(|e| OpError::new(format!("input 'split': {e}")))?,
            ),
            None => None,
        };
        let (axis, sizes) = self.sizes(x.shape(), given.as_deref())?;
        for_each_dtype!(x.dtype(), T => split::<T>(x, axis, &sizes))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::Attr;
    use crate::ops::Attrs;
    use std::collections::BTreeMap;

    fn parse(opset: i64, n_outputs: usize, attrs: &[(&str, Attr)]) -> OpResult<Split> {
        let map: BTreeMap<String, Attr> = attrs
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect();
        let attrs = Attrs::new(map);
        Split::parse(&ParseCtx {
            attrs: &attrs,
            opset,
            n_outputs,
            n_inputs: 1,
        })
    }

    #[test]
    fn sizes_by_opset() {
        // Opset 11: the attribute.
        let s = parse(11, 2, &[("split", Attr::Ints(vec![1, 4]))]).unwrap();
        assert_eq!(s.sizes(&[5], None).unwrap(), (0, vec![1, 4]));
        // Opset 13: the attribute is not read (the importer then rejects it).
        let s = parse(13, 2, &[("split", Attr::Ints(vec![1, 4]))]).unwrap();
        assert_eq!(s.split, None);
        assert_eq!(s.sizes(&[6], Some(&[2, 4])).unwrap(), (0, vec![2, 4]));
        assert_eq!(s.sizes(&[6], None).unwrap(), (0, vec![3, 3]));
        assert!(s.sizes(&[5], None).unwrap_err().0.contains("equal"));
        // Opset 18: num_outputs with a smaller last chunk.
        let s = parse(18, 3, &[("num_outputs", Attr::Int(3))]).unwrap();
        assert_eq!(s.sizes(&[7], None).unwrap(), (0, vec![3, 3, 1]));
        assert_eq!(s.sizes(&[2], None).unwrap(), (0, vec![1, 1, 0]));
        assert!(s.sizes(&[1], None).is_err());
        assert!(parse(18, 2, &[("num_outputs", Attr::Int(3))]).is_err());
        let s = parse(18, 2, &[]).unwrap();
        let err = s.sizes(&[5], Some(&[2, 2])).unwrap_err();
        assert!(err.0.contains("sums to 4"), "{err}");
    }
}

/// Lowering: one strided copy per output.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;

    use crate::codegen::lower::{Lower, LowerCx, usizes};
    use crate::ops::OpResult;

    impl Lower for super::Split {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let x = cx.view.in_ty(0)?.clone();
            let split = cx.view.const_input(1).map(|t| t.to_i64_vec()).transpose()?;
            let (axis, sizes) = self.sizes(&x.shape, split.as_deref())?;
            let shape = usizes(&x.shape);
            let steps = {
                let ones = x.shape.iter().map(|_| quote!(1));
                quote!(&[#(#ones),*])
            };
            let xi = cx.input(0)?;
            let mut calls = Vec::new();
            let mut start = 0;
            for (j, &len) in sizes.iter().enumerate() {
                if cx.view.has_output(j) {
                    let mut starts = vec![0; x.rank()];
                    starts[axis] = start;
                    let mut out_shape = x.shape.clone();
                    out_shape[axis] = len;
                    let (st, os) = (usizes(&starts), usizes(&out_shape));
                    let o = cx.output(j)?;
                    calls.push(quote!(rt::index::slice(#xi, #shape, #st, #steps, #os, #o);));
                }
                start += len;
            }
            Ok(quote!({ #(#calls)* }))
        }
    }
}

//! `GRU`: gated recurrent unit over a sequence, as in the ONNX spec (gate order z, r, h):
//!
//! ```text
//! z = f(Xt·Wzᵀ + Ht-1·Rzᵀ + Wbz + Rbz)
//! r = f(Xt·Wrᵀ + Ht-1·Rrᵀ + Wbr + Rbr)
//! h = g(Xt·Whᵀ + (r ⊙ Ht-1)·Rhᵀ + Rbh + Wbh)        linear_before_reset = 0
//! h = g(Xt·Whᵀ + r ⊙ (Ht-1·Rhᵀ + Rbh) + Wbh)        linear_before_reset = 1
//! Ht = (1 - z) ⊙ h + z ⊙ Ht-1
//! ```
//!
//! Directions forward, reverse and bidirectional; `sequence_lens` (steps past a batch entry's
//! length give zeros in `Y`, and `Y_h` holds its last valid state; the reverse direction starts
//! at its last valid step); `clip` clamps the pre-activations; layouts 0 (`X: [seq, batch,
//! input]`) and 1 (`X: [batch, seq, input]`). Activations: Sigmoid, Tanh and Relu (the ones
//! without alpha/beta).

use super::common::{FLOATS, check_dtype, fact, opt_fact, opt_tensor, tensor};
use super::matmul::Float;
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{DType, ShapeDisplay, Tensor, TensorType, numel};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Direction {
    Forward,
    Reverse,
    Bidirectional,
}

impl Direction {
    fn count(self) -> usize {
        if self == Direction::Bidirectional {
            2
        } else {
            1
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    Sigmoid,
    Tanh,
    Relu,
}

impl Activation {
    fn parse(name: &str) -> OpResult<Activation> {
        match name {
            "Sigmoid" => Ok(Activation::Sigmoid),
            "Tanh" => Ok(Activation::Tanh),
            "Relu" => Ok(Activation::Relu),
            other => Err(OpError::new(format!(
                "activation '{other}' is not supported (supported: Sigmoid, Tanh, Relu)"
            ))),
        }
    }

    fn apply<T: Float>(self, x: T) -> T {
        match self {
            Activation::Sigmoid => T::ONE / (T::ONE + (-x).exp()),
            Activation::Tanh => x.tanh(),
            Activation::Relu => {
                if x > T::ZERO {
                    x
                } else {
                    T::ZERO
                }
            }
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct GRU {
    pub hidden_size: Option<usize>,
    pub direction: Direction,
    /// `(f, g)` per direction.
    pub activations: Vec<(Activation, Activation)>,
    pub clip: Option<f32>,
    pub linear_before_reset: bool,
    /// Layout 1: batch-major `X`, `initial_h`, `Y` and `Y_h`.
    pub batch_major: bool,
}

impl ParseOp for GRU {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        let a = ctx.attrs;
        let direction = match a.string_or("direction", "forward".to_string())?.as_str() {
            "forward" => Direction::Forward,
            "reverse" => Direction::Reverse,
            "bidirectional" => Direction::Bidirectional,
            other => {
                return Err(OpError::new(format!(
                    "attribute 'direction'='{other}' is not one of forward, reverse, bidirectional"
                )));
            }
        };
        let nd = direction.count();
        let activations = match a.strings("activations")? {
            None => vec![(Activation::Sigmoid, Activation::Tanh); nd],
            Some(list) => {
                if list.len() != 2 * nd {
                    return Err(OpError::new(format!(
                        "attribute 'activations' has {} entries; {} are needed for direction {:?}",
                        list.len(),
                        2 * nd,
                        direction
                    )));
                }
                let mut v = Vec::with_capacity(nd);
                for pair in list.chunks(2) {
                    v.push((Activation::parse(&pair[0])?, Activation::parse(&pair[1])?));
                }
                v
            }
        };
        for name in ["activation_alpha", "activation_beta"] {
            if a.floats(name)?.is_some_and(|v| !v.is_empty()) {
                return Err(OpError::new(format!(
                    "attribute '{name}' is not supported (no supported activation takes parameters)"
                )));
            }
        }
        let clip = a.float("clip")?;
        if let Some(c) = clip
            && (c.is_nan() || c <= 0.0)
        {
            return Err(OpError::new(format!(
                "attribute 'clip'={c} must be positive"
            )));
        }
        let hidden_size = match a.int("hidden_size")? {
            None => None,
            Some(h) if h > 0 => Some(h as usize),
            Some(h) => {
                return Err(OpError::new(format!(
                    "attribute 'hidden_size'={h} must be positive"
                )));
            }
        };
        let linear_before_reset = match a.int_or("linear_before_reset", 0)? {
            0 => false,
            1 => true,
            v => {
                return Err(OpError::new(format!(
                    "attribute 'linear_before_reset'={v} must be 0 or 1"
                )));
            }
        };
        let batch_major = if ctx.opset >= 14 {
            match a.int_or("layout", 0)? {
                0 => false,
                1 => true,
                v => {
                    return Err(OpError::new(format!(
                        "attribute 'layout'={v} must be 0 or 1"
                    )));
                }
            }
        } else {
            false
        };
        if ctx.opset < 3 {
            // GRU-1's `output_sequence` only says whether `Y` is wanted; the node's outputs say
            // that already.
            a.int("output_sequence")?;
        }
        Ok(GRU {
            hidden_size,
            direction,
            activations,
            clip,
            linear_before_reset,
            batch_major,
        })
    }
}

/// Sizes of one GRU evaluation.
#[derive(Clone, Copy, Debug)]
struct Dims {
    seq: usize,
    batch: usize,
    input: usize,
    hidden: usize,
    dirs: usize,
}

impl GRU {
    fn dims(
        &self,
        x: &[usize],
        w: &[usize],
        r: &[usize],
        b: Option<&[usize]>,
        lens: Option<&[usize]>,
        h0: Option<&[usize]>,
    ) -> OpResult<Dims> {
        let bad = |what: &str, s: &[usize], want: String| {
            OpError::new(format!(
                "input '{what}' has shape {}, expected {want}",
                ShapeDisplay(s)
            ))
        };
        let &[x0, x1, input] = x else {
            return Err(bad("X", x, "rank 3".into()));
        };
        let (seq, batch) = if self.batch_major { (x1, x0) } else { (x0, x1) };
        let dirs = self.direction.count();
        let &[rd, r3h, hidden] = r else {
            return Err(bad("R", r, "rank 3".into()));
        };
        if let Some(h) = self.hidden_size
            && h != hidden
        {
            return Err(OpError::new(format!(
                "attribute 'hidden_size'={h} but R has shape {}",
                ShapeDisplay(r)
            )));
        }
        let h3 = hidden
            .checked_mul(3)
            .ok_or_else(|| OpError::new("hidden size overflows"))?;
        if rd != dirs || r3h != h3 {
            return Err(bad("R", r, format!("[{dirs},{h3},{hidden}]")));
        }
        if w != [dirs, h3, input] {
            return Err(bad("W", w, format!("[{dirs},{h3},{input}]")));
        }
        if let Some(b) = b
            && b != [dirs, 2 * h3]
        {
            return Err(bad("B", b, format!("[{dirs},{}]", 2 * h3)));
        }
        if let Some(l) = lens
            && l != [batch]
        {
            return Err(bad("sequence_lens", l, format!("[{batch}]")));
        }
        let h0_shape = self.state_shape(dirs, batch, hidden);
        if let Some(h0) = h0
            && h0 != h0_shape.as_slice()
        {
            return Err(bad("initial_h", h0, ShapeDisplay(&h0_shape).to_string()));
        }
        Ok(Dims {
            seq,
            batch,
            input,
            hidden,
            dirs,
        })
    }

    fn state_shape(&self, dirs: usize, batch: usize, hidden: usize) -> Vec<usize> {
        if self.batch_major {
            vec![batch, dirs, hidden]
        } else {
            vec![dirs, batch, hidden]
        }
    }

    fn y_shape(&self, d: Dims) -> Vec<usize> {
        if self.batch_major {
            vec![d.batch, d.seq, d.dirs, d.hidden]
        } else {
            vec![d.seq, d.dirs, d.batch, d.hidden]
        }
    }

    /// Flat index of `(dir, batch, k)` in `initial_h` / `Y_h`.
    fn state_at(&self, d: Dims, dir: usize, b: usize, k: usize) -> usize {
        if self.batch_major {
            (b * d.dirs + dir) * d.hidden + k
        } else {
            (dir * d.batch + b) * d.hidden + k
        }
    }

    /// Flat index of `(t, dir, batch, k)` in `Y`.
    fn y_at(&self, d: Dims, t: usize, dir: usize, b: usize, k: usize) -> usize {
        if self.batch_major {
            ((b * d.seq + t) * d.dirs + dir) * d.hidden + k
        } else {
            ((t * d.dirs + dir) * d.batch + b) * d.hidden + k
        }
    }

    fn check_lens(lens: &[i64], seq: usize) -> OpResult<Vec<usize>> {
        lens.iter()
            .map(|&l| {
                if l < 0 || l as u64 > seq as u64 {
                    Err(OpError::new(format!(
                        "sequence_lens contains {l}, outside [0, {seq}]"
                    )))
                } else {
                    Ok(l as usize)
                }
            })
            .collect()
    }

    fn compute<T: Float>(&self, inputs: &[Option<&Tensor>], wide: bool) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "X")?;
        let w = tensor(inputs, 1, "W")?;
        let r = tensor(inputs, 2, "R")?;
        let b = opt_tensor(inputs, 3);
        let lens = opt_tensor(inputs, 4);
        let h0 = opt_tensor(inputs, 5);
        let d = self.dims(
            x.shape(),
            w.shape(),
            r.shape(),
            b.map(|t| t.shape()),
            lens.map(|t| t.shape()),
            h0.map(|t| t.shape()),
        )?;
        let (xv, wv, rv) = (x.view::<T>()?, w.view::<T>()?, r.view::<T>()?);
        let bv = b.map(|t| t.view::<T>()).transpose()?;
        let h0v = h0.map(|t| t.view::<T>()).transpose()?;
        let lens = match lens {
            Some(l) => Self::check_lens(&l.to_i64_vec()?, d.seq)?,
            None => vec![d.seq; d.batch],
        };
        let (hs, ins) = (d.hidden, d.input);
        let y_shape = self.y_shape(d);
        let h_shape = self.state_shape(d.dirs, d.batch, hs);
        let mut y = vec![T::ZERO; numel(&y_shape)?];
        let mut yh = vec![T::ZERO; numel(&h_shape)?];
        let clip = self
            .clip
            .map(|c| (T::from_f64(-c as f64), T::from_f64(c as f64)));
        let clamp = |v: T| match clip {
            Some((lo, hi)) => {
                if v < lo {
                    lo
                } else if v > hi {
                    hi
                } else {
                    v
                }
            }
            None => v,
        };
        let x_at = |t: usize, bi: usize, i: usize| {
            if self.batch_major {
                (bi * d.seq + t) * ins + i
            } else {
                (t * d.batch + bi) * ins + i
            }
        };
        for dir in 0..d.dirs {
            let reverse = self.direction == Direction::Reverse || dir == 1;
            let (f, g) = self.activations[dir];
            let wd = &wv[dir * 3 * hs * ins..(dir + 1) * 3 * hs * ins];
            let rd = &rv[dir * 3 * hs * hs..(dir + 1) * 3 * hs * hs];
            let bias = |j: usize| bv.map_or(T::ZERO, |bv| bv[dir * 6 * hs + j]);
            for (bi, &len) in lens.iter().enumerate() {
                let mut h: Vec<T> = (0..hs)
                    .map(|k| h0v.map_or(T::ZERO, |v| v[self.state_at(d, dir, bi, k)]))
                    .collect();
                let mut z = vec![T::ZERO; hs];
                let mut rg = vec![T::ZERO; hs];
                let mut rh = vec![T::ZERO; hs];
                for step in 0..len {
                    let t = if reverse { len - 1 - step } else { step };
                    // x·Wᵀ for gate `gate`, unit `k`.
                    let xw = |gate: usize, k: usize| {
                        let row = &wd[(gate * hs + k) * ins..(gate * hs + k + 1) * ins];
                        T::dot(ins, wide, |i| (xv[x_at(t, bi, i)], row[i]))
                    };
                    let r_row =
                        |gate: usize, k: usize| &rd[(gate * hs + k) * hs..(gate * hs + k + 1) * hs];
                    for k in 0..hs {
                        let hz = T::dot(hs, wide, |i| (h[i], r_row(0, k)[i]));
                        z[k] = f.apply(clamp(xw(0, k) + hz + (bias(k) + bias(3 * hs + k))));
                        let hr = T::dot(hs, wide, |i| (h[i], r_row(1, k)[i]));
                        rg[k] = f.apply(clamp(xw(1, k) + hr + (bias(hs + k) + bias(4 * hs + k))));
                    }
                    for k in 0..hs {
                        let (wbh, rbh) = (bias(2 * hs + k), bias(5 * hs + k));
                        let pre = if self.linear_before_reset {
                            let hr = T::dot(hs, wide, |i| (h[i], r_row(2, k)[i]));
                            xw(2, k) + rg[k] * (hr + rbh) + wbh
                        } else {
                            let hr = T::dot(hs, wide, |i| (rg[i] * h[i], r_row(2, k)[i]));
                            xw(2, k) + hr + wbh + rbh
                        };
                        rh[k] = g.apply(clamp(pre));
                    }
                    for k in 0..hs {
                        h[k] = (T::ONE - z[k]) * rh[k] + z[k] * h[k];
                        y[self.y_at(d, t, dir, bi, k)] = h[k];
                    }
                }
                for (k, &v) in h.iter().enumerate() {
                    yh[self.state_at(d, dir, bi, k)] = v;
                }
            }
        }
        Ok(vec![
            Tensor::from_vec(y_shape, y)?,
            Tensor::from_vec(h_shape, yh)?,
        ])
    }
}

impl Operator for GRU {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "X")?;
        check_dtype(x.ty.dtype, FLOATS, "X")?;
        let w = fact(inputs, 1, "W")?;
        let r = fact(inputs, 2, "R")?;
        let b = opt_fact(inputs, 3);
        let lens = opt_fact(inputs, 4);
        let h0 = opt_fact(inputs, 5);
        for (what, f) in [("W", Some(w)), ("R", Some(r)), ("B", b), ("initial_h", h0)] {
            if let Some(f) = f
                && f.ty.dtype != x.ty.dtype
            {
                return Err(OpError::new(format!(
                    "input '{what}' has type {}, X has {}",
                    f.ty.dtype, x.ty.dtype
                )));
            }
        }
        if let Some(l) = lens {
            check_dtype(l.ty.dtype, &[DType::I32, DType::I64], "sequence_lens")?;
        }
        let d = self.dims(
            &x.ty.shape,
            &w.ty.shape,
            &r.ty.shape,
            b.map(|f| f.ty.shape.as_slice()),
            lens.map(|f| f.ty.shape.as_slice()),
            h0.map(|f| f.ty.shape.as_slice()),
        )?;
        if let Some(v) = lens.and_then(|f| f.value) {
            Self::check_lens(&v.to_i64_vec()?, d.seq)?;
        }
        Ok(vec![
            TensorType::new(x.ty.dtype, self.y_shape(d))?,
            TensorType::new(x.ty.dtype, self.state_shape(d.dirs, d.batch, d.hidden))?,
        ])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "X")?;
        match x.dtype() {
            DType::F32 => self.compute::<f32>(inputs, ctx.accumulate_f64),
            DType::F64 => self.compute::<f64>(inputs, ctx.accumulate_f64),
            other => Err(OpError::new(format!(
                "input 'X' has type {other}; supported: f32, f64"
            ))),
        }
    }

    /// Per step, direction and batch entry: the three gates' products with `W` and `R`, plus
    /// about ten elementwise operations per hidden unit.
    fn flops(&self, inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        let (Some(x), Some(y_h)) = (inputs.first().copied().flatten(), outputs.get(1)) else {
            return 0;
        };
        let (Some(&input), Some(&hidden)) = (x.shape.get(2), y_h.shape.get(2)) else {
            return 0;
        };
        let steps = x.numel() as u64 / (input.max(1) as u64);
        let dirs = self.direction.count() as u64;
        let per = 6 * hidden as u64 * (input as u64 + hidden as u64) + 10 * hidden as u64;
        steps.saturating_mul(dirs).saturating_mul(per)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::{Attr, Attrs};

    fn parse(opset: i64, attrs: &[(&str, Attr)]) -> OpResult<GRU> {
        crate::ops::parse_test(opset, 3, 2, attrs)
    }

    #[test]
    fn parse_checks_attributes() {
        let s = |v: &[&str]| Attr::Strings(v.iter().map(|s| s.to_string()).collect());
        let e = parse(22, &[("activations", s(&["Sigmoid", "Elu"]))]).unwrap_err();
        assert!(e.0.contains("'Elu' is not supported"), "{e}");
        let e = parse(
            22,
            &[
                ("activations", s(&["Sigmoid", "Tanh"])),
                ("direction", Attr::String("bidirectional".into())),
            ],
        )
        .unwrap_err();
        assert!(e.0.contains("4 are needed"), "{e}");
        let e = parse(22, &[("layout", Attr::Int(2))]).unwrap_err();
        assert!(e.0.contains("'layout'=2"), "{e}");
        // Before opset 14 `layout` is not read, so the importer rejects it as unknown.
        let attrs = Attrs::new([("layout".to_string(), Attr::Int(1))].into_iter().collect());
        let ctx = ParseCtx {
            attrs: &attrs,
            opset: 7,
            n_inputs: 3,
            n_outputs: 2,
        };
        GRU::parse(&ctx).unwrap();
        assert_eq!(attrs.unread(), vec!["layout".to_string()]);
    }

    /// One step, hidden 1, input 1, with sequence_lens shorter than the sequence.
    #[test]
    fn sequence_lens_and_clip() {
        let op = parse(22, &[("clip", Attr::Float(0.5))]).unwrap();
        // X: [seq 2, batch 2, input 1]
        let x = Tensor::from_vec(vec![2, 2, 1], vec![10.0f32, 10.0, 10.0, 10.0]).unwrap();
        let w = Tensor::from_vec(vec![1, 3, 1], vec![0.0f32, 0.0, 1.0]).unwrap();
        let r = Tensor::from_vec(vec![1, 3, 1], vec![0.0f32, 0.0, 0.0]).unwrap();
        let lens = Tensor::from_vec(vec![2], vec![1i32, 2]).unwrap();
        let ins = [Some(&x), Some(&w), Some(&r), None, Some(&lens)];
        let out = op.eval(&ins, &EvalCtx::default()).unwrap();
        // z = sigmoid(0) = 0.5, h = tanh(clip(10)) = tanh(0.5).
        let h1 = 0.5 * 0.5f32.tanh();
        let h2 = 0.5 * 0.5f32.tanh() + 0.5 * h1;
        let y = out[0].view::<f32>().unwrap();
        assert_eq!(out[0].shape(), &[2, 1, 2, 1]);
        assert!((y[0] - h1).abs() < 1e-6 && (y[1] - h1).abs() < 1e-6);
        assert_eq!(y[2], 0.0);
        assert!((y[3] - h2).abs() < 1e-6);
        let yh = out[1].view::<f32>().unwrap();
        assert!((yh[0] - h1).abs() < 1e-6 && (yh[1] - h2).abs() < 1e-6);
        let bad = Tensor::from_vec(vec![2], vec![3i32, 2]).unwrap();
        let ins = [Some(&x), Some(&w), Some(&r), None, Some(&bad)];
        assert!(op.eval(&ins, &EvalCtx::default()).is_err());
    }
}

/// Lowering: one `rt::gru::gru_packed` call per direction (layout 0, default activations, no
/// `sequence_lens`); W, R and B are read from the weight blob per direction.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;

    use super::{Activation, Direction};
    use crate::codegen::lower::{Lower, LowerCx, NodeView, f32_lit, lit};
    use crate::ir::{DType, Tensor};
    use crate::ops::{OpError, OpResult};

    fn dims(n: &NodeView) -> OpResult<blind_runtime::gru::GruDims> {
        let x = n.in_ty(0)?;
        let r = n.in_ty(2)?;
        Ok(blind_runtime::gru::GruDims {
            seq: x.shape[0],
            batch: x.shape[1],
            input: x.shape[2],
            hidden: r.shape[2],
        })
    }

    /// Direction `d` of a `[dirs, ...]` constant.
    fn direction(t: &Tensor, d: usize) -> OpResult<Tensor> {
        let per = t.numel() / t.shape()[0].max(1);
        let v = t.view::<f32>()?;
        let part = v.get(d * per..(d + 1) * per).unwrap_or(&[]).to_vec();
        Ok(Tensor::from_vec(t.shape()[1..].to_vec(), part)?)
    }

    /// `W` of one direction, packed for `gru_packed` at compile time.
    fn packed_w(w: &Tensor, d: &blind_runtime::gru::GruDims) -> OpResult<Tensor> {
        let mut out = vec![0.0f32; blind_runtime::gru::gru_w_packed_len(d.input, d.hidden)];
        blind_runtime::gru::pack_gru_w(w.view::<f32>()?, d.input, d.hidden, &mut out);
        Ok(Tensor::from_vec(vec![out.len()], out)?)
    }

    /// `R` of one direction, packed for `gru_packed` at compile time.
    fn packed_r(r: &Tensor, d: &blind_runtime::gru::GruDims) -> OpResult<Tensor> {
        let mut out = vec![0.0f32; blind_runtime::gru::gru_r_packed_len(d.hidden)];
        blind_runtime::gru::pack_gru_r(r.view::<f32>()?, d.hidden, &mut out);
        Ok(Tensor::from_vec(vec![out.len()], out)?)
    }

    impl Lower for super::GRU {
        fn scratch(&self, n: &NodeView) -> Vec<(DType, usize)> {
            match dims(n) {
                Ok(d) => vec![(DType::F32, blind_runtime::gru::gru_scratch_len(&d))],
                Err(_) => Vec::new(),
            }
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            if self.batch_major {
                return Err(OpError::new("layout=1 is not lowered"));
            }
            if cx.view.has_input(4) {
                return Err(OpError::new("'sequence_lens' is not lowered"));
            }
            if self
                .activations
                .iter()
                .any(|a| *a != (Activation::Sigmoid, Activation::Tanh))
            {
                return Err(OpError::new("only the default activations are lowered"));
            }
            if cx.view.in_ty(0)?.dtype != DType::F32 {
                return Err(OpError::new("only f32 operands are lowered"));
            }
            let d = dims(&cx.view)?;
            let nd = if self.direction == Direction::Bidirectional { 2 } else { 1 };
            let bh = d.batch * d.hidden;
            let xi = cx.input(0)?;
            let s = cx.scratch(0)?;
            let consts: Vec<Option<Tensor>> =
                (1..=3).map(|i| cx.view.const_input(i).cloned()).collect();
            let mut calls = Vec::new();
            for dir in 0..nd {
                let w = consts[0]
                    .as_ref()
                    .ok_or_else(|| OpError::new("a run-time W is not lowered"))?;
                let r = consts[1]
                    .as_ref()
                    .ok_or_else(|| OpError::new("a run-time R is not lowered"))?;
                let wd = cx.weight(&packed_w(&direction(w, dir)?, &d)?);
                let rd = cx.weight(&packed_r(&direction(r, dir)?, &d)?);
                let bd = match (&consts[2], cx.view.has_input(3)) {
                    (Some(b), _) => {
                        let b = cx.weight(&direction(b, dir)?);
                        quote!(Some(#b))
                    }
                    (None, false) => quote!(None),
                    (None, true) => return Err(OpError::new("a run-time B is not lowered")),
                };
                let (off, total_y) = (lit(dir * bh), lit(d.seq * nd * bh - dir * bh));
                let (bhl, stride) = (lit(bh), lit(nd * bh));
                let h0d = if cx.view.has_input(5) {
                    let h = cx.input(5)?;
                    quote!(Some(rt::arena::view(#h, #off, #bhl)))
                } else {
                    quote!(None)
                };
                let yd = if cx.view.has_output(0) {
                    let o = cx.output(0)?;
                    quote!(Some(rt::arena::view_mut(#o, #off, #total_y)))
                } else {
                    quote!(None)
                };
                let yhd = if cx.view.has_output(1) {
                    let o = cx.output(1)?;
                    quote!(Some(rt::arena::view_mut(#o, #off, #bhl)))
                } else {
                    quote!(None)
                };
                let reverse = self.direction == Direction::Reverse || dir == 1;
                let lbr = self.linear_before_reset;
                let clip = match self.clip {
                    Some(c) => {
                        let c = f32_lit(c);
                        quote!(Some(#c))
                    }
                    None => quote!(None),
                };
                let (seq, batch, input, hidden) =
                    (lit(d.seq), lit(d.batch), lit(d.input), lit(d.hidden));
                calls.push(quote!(rt::gru::gru_packed(
                    #xi, #wd, #rd, #bd, #h0d, #yd, #stride, #yhd, #s,
                    rt::gru::GruDims { seq: #seq, batch: #batch, input: #input, hidden: #hidden },
                    #reverse, #lbr, #clip
                );));
            }
            Ok(quote!({ #(#calls)* }))
        }
    }
}

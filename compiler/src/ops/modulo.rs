//! `Mod`: elementwise remainder with numpy broadcasting.
//!
//! `fmod = 0` (default): `A - floor(A / B) * B`, the sign of the divisor (Python / `numpy.mod`),
//! for integers and, as opset 28 defines it, for floats too (earlier opsets required `fmod = 1`
//! for floats; the same definition is used there). `fmod = 1`: `A - trunc(A / B) * B`, the sign
//! of the dividend (C `fmod`). Integer remainder by zero gives 0 (as numpy); float remainder by
//! zero gives NaN.

use super::common::{NUMERIC, check_dtype, infer_binary, numel_u64, tensor};
use super::where_op::binary_checked;
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_num;
use crate::ir::{Elem, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Mod {
    /// `fmod = 1`: C-style remainder (sign of the dividend).
    pub fmod: bool,
}

impl ParseOp for Mod {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        if ctx.opset < 10 {
            op_bail!(
                "Mod does not exist before opset 10 (model has opset {})",
                ctx.opset
            );
        }
        let fmod = match ctx.attrs.int_or("fmod", 0)? {
            0 => false,
            1 => true,
            v => op_bail!("attribute 'fmod'={v} is not supported (must be 0 or 1)"),
        };
        Ok(Mod { fmod })
    }
}

/// The two remainders of one element type.
trait Rem: Elem {
    /// Sign of the divisor.
    fn floor_mod(self, o: Self) -> Self;
    /// Sign of the dividend.
    fn trunc_mod(self, o: Self) -> Self;
}

macro_rules! rem_float {
    ($t:ty) => {
        impl Rem for $t {
            fn floor_mod(self, o: Self) -> Self {
                let r = self % o;
                if r == 0.0 {
                    (0.0 as $t).copysign(o)
                } else if (r < 0.0) != (o < 0.0) {
                    r + o
                } else {
                    r
                }
            }
            fn trunc_mod(self, o: Self) -> Self {
                self % o
            }
        }
    };
}

macro_rules! rem_int {
    ($t:ty) => {
        impl Rem for $t {
            #[allow(unused_comparisons)]
            fn floor_mod(self, o: Self) -> Self {
                let r = self.trunc_mod(o);
                if r != 0 && ((r < 0) != (o < 0)) {
                    r.wrapping_add(o)
                } else {
                    r
                }
            }
            fn trunc_mod(self, o: Self) -> Self {
                if o == 0 { 0 } else { self.wrapping_rem(o) }
            }
        }
    };
}

rem_float!(f32);
rem_float!(f64);
rem_int!(i8);
rem_int!(u8);
rem_int!(i32);
rem_int!(i64);

impl Operator for Mod {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let out = infer_binary(inputs, None)?;
        check_dtype(out[0].dtype, NUMERIC, "A")?;
        Ok(out)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let a = tensor(inputs, 0, "A")?;
        let b = tensor(inputs, 1, "B")?;
        let fmod = self.fmod;
        for_each_num!(a.dtype(), "A", T => Ok(vec![binary_checked::<T, T>(a, b, |x, y| {
            if fmod { x.trunc_mod(y) } else { x.floor_mod(y) }
        })?]))
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, numel_u64)
    }
}

/// No kernel yet: code generation reports this op with a clear error (the BLInD graphs have none
/// after folding).
impl crate::codegen::Lower for Mod {}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::{Attr, Attrs};
    use std::collections::BTreeMap;

    fn parse(opset: i64, fmod: Option<i64>) -> OpResult<Mod> {
        let mut map = BTreeMap::new();
        if let Some(v) = fmod {
            map.insert("fmod".to_string(), Attr::Int(v));
        }
        let attrs = Attrs::new(map);
        Mod::parse(&ParseCtx {
            attrs: &attrs,
            opset,
            n_inputs: 2,
            n_outputs: 1,
        })
    }

    fn run(m: &Mod, a: Tensor, b: Tensor) -> Tensor {
        m.eval(&[Some(&a), Some(&b)], &EvalCtx::default())
            .unwrap()
            .remove(0)
    }

    #[test]
    fn parsing() {
        assert_eq!(parse(13, None).unwrap(), Mod { fmod: false });
        assert_eq!(parse(13, Some(1)).unwrap(), Mod { fmod: true });
        assert_eq!(
            parse(13, Some(2)).unwrap_err().0,
            "attribute 'fmod'=2 is not supported (must be 0 or 1)"
        );
        assert!(parse(9, None).is_err());
    }

    #[test]
    fn signs_and_zero_divisors() {
        let a = Tensor::from_vec(vec![5], vec![-4i8, 7, 5, -128, 3]).unwrap();
        let b = Tensor::from_vec(vec![5], vec![3i8, -3, 0, -1, 0]).unwrap();
        let floor = run(&Mod { fmod: false }, a.clone(), b.clone());
        assert_eq!(floor.view::<i8>().unwrap(), &[2, -2, 0, 0, 0]);
        let trunc = run(&Mod { fmod: true }, a, b);
        assert_eq!(trunc.view::<i8>().unwrap(), &[-1, 1, 0, 0, 0]);
        let a = Tensor::from_vec(vec![3], vec![-4.5f64, 1.0, 0.0]).unwrap();
        let b = Tensor::from_vec(vec![3], vec![2.0f64, 0.0, -2.0]).unwrap();
        let floor = run(&Mod { fmod: false }, a, b);
        let v = floor.view::<f64>().unwrap();
        assert_eq!(v[0], 1.5);
        assert!(v[1].is_nan());
        assert!(v[2] == 0.0 && v[2].is_sign_negative());
    }
}

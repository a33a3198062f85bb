//! The op registry. One file per op holds that op's whole story in the IR: its attributes
//! (parsed once into a typed struct), its shape rule and its reference evaluation.
//!
//! Adding an op: write `ops/<op>.rs` with a struct implementing [`ParseOp`] and [`Operator`],
//! then add one line to the `registry!` list below.

mod attrs;
pub mod common;
pub mod index;

pub use attrs::{Attr, Attrs};

use std::fmt;

use crate::ir::{Tensor, TensorType};

/// What an op reports when its attributes, inputs or shapes are wrong. The graph layer adds
/// the node name and op type.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OpError(pub String);

impl OpError {
    pub fn new(msg: impl Into<String>) -> OpError {
        OpError(msg.into())
    }
}

impl fmt::Display for OpError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl From<String> for OpError {
    fn from(s: String) -> OpError {
        OpError(s)
    }
}

pub type OpResult<T> = Result<T, OpError>;

/// Returns an [`OpError`] built with `format!`.
#[macro_export]
macro_rules! op_bail {
    ($($t:tt)*) => {
        return Err($crate::ops::OpError::new(format!($($t)*)))
    };
}

/// What an op's parser sees of its node.
pub struct ParseCtx<'a> {
    pub attrs: &'a Attrs,
    /// Opset version of the default domain.
    pub opset: i64,
    /// Number of input slots the node declares (omitted optional inputs count).
    pub n_inputs: usize,
    /// Number of output slots the node declares.
    pub n_outputs: usize,
}

/// What shape inference knows about one input: its type and, when constant, its value.
#[derive(Clone, Copy, Debug)]
pub struct Fact<'a> {
    pub ty: &'a TensorType,
    pub value: Option<&'a Tensor>,
}

/// Options of the reference evaluation.
#[derive(Clone, Copy, Debug, Default)]
pub struct EvalCtx {
    /// Accumulate sums (matmul, reductions, softmax, normalisation statistics) in f64.
    pub accumulate_f64: bool,
}

/// Parses `T` from attributes given as pairs, for the op files' unit tests.
#[cfg(test)]
pub(crate) fn parse_test<T: ParseOp>(
    opset: i64,
    n_inputs: usize,
    n_outputs: usize,
    attrs: &[(&str, Attr)],
) -> OpResult<T> {
    let map = attrs
        .iter()
        .map(|(k, v)| (k.to_string(), v.clone()))
        .collect();
    let attrs = Attrs::new(map);
    T::parse(&ParseCtx {
        attrs: &attrs,
        opset,
        n_inputs,
        n_outputs,
    })
}

/// Builds an op from its node's attributes.
pub trait ParseOp: Sized {
    fn parse(ctx: &ParseCtx) -> OpResult<Self>;
}

/// The facets every op has in the IR.
pub trait Operator {
    /// Static output types from input facts. `inputs[i]` is `None` for an omitted optional
    /// input. Returns one type per output the op can produce (at least as many as the node
    /// declares).
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>>;

    /// Reference evaluation.
    fn eval(&self, inputs: &[Option<&Tensor>], ctx: &EvalCtx) -> OpResult<Vec<Tensor>>;

    /// Outputs known at compile time. The default evaluates the op when every present input
    /// is constant; ops such as `Shape` know their value from types alone.
    fn fold(&self, inputs: &[Option<Fact>]) -> Option<OpResult<Vec<Tensor>>> {
        let values: Option<Vec<Option<&Tensor>>> = inputs
            .iter()
            .map(|f| match f {
                None => Some(None),
                Some(f) => f.value.map(Some),
            })
            .collect();
        values.map(|v| self.eval(&v, &EvalCtx::default()))
    }

    /// Floating-point operations of one evaluation (a multiply-add counts 2).
    fn flops(&self, _inputs: &[Option<&TensorType>], _outputs: &[TensorType]) -> u64 {
        0
    }
}

macro_rules! registry {
    (
        onnx: { $($variant:ident => $module:ident,)* }
        internal: { $($ivariant:ident => $imodule:ident,)* }
    ) => {
        $(pub mod $module;)*
        $(pub mod $imodule;)*

        /// Every op the IR knows, as a typed struct with its attributes: the ONNX ops the
        /// importer accepts, then the compiler's own fused ops (which only rewrites create).
        #[derive(Clone, Debug)]
        pub enum Op {
            $($variant($module::$variant),)*
            $($ivariant($imodule::$ivariant),)*
        }

        impl Op {
            /// The ONNX op type (or the fused op's name).
            pub fn op_type(&self) -> &'static str {
                match self {
                    $(Op::$variant(_) => stringify!($variant),)*
                    $(Op::$ivariant(_) => stringify!($ivariant),)*
                }
            }

            /// The op's facets.
            pub fn operator(&self) -> &dyn Operator {
                match self {
                    $(Op::$variant(o) => o,)*
                    $(Op::$ivariant(o) => o,)*
                }
            }

            /// The op's lowering to generated code.
            pub fn lowering(&self) -> &dyn crate::codegen::Lower {
                match self {
                    $(Op::$variant(o) => o,)*
                    $(Op::$ivariant(o) => o,)*
                }
            }

            /// Parses a node of the default ONNX domain; `None` when the op type is unknown.
            pub fn parse(op_type: &str, ctx: &ParseCtx) -> Option<OpResult<Op>> {
                match op_type {
                    $(stringify!($variant) => Some($module::$variant::parse(ctx).map(Op::$variant)),)*
                    _ => None,
                }
            }
        }

        /// The op types of the default ONNX domain the importer accepts, sorted.
        pub const SUPPORTED_OPS: &[&str] = &[$(stringify!($variant)),*];
    };
}

registry! {
    onnx: {
    Add => add,
    ArgMax => argmax,
    Attention => attention,
    Cast => cast,
    Clip => clip,
    Concat => concat,
    Constant => constant,
    ConstantOfShape => constant_of_shape,
    Cos => cos,
    CumSum => cumsum,
    DequantizeLinear => dequantize_linear,
    Div => div,
    DynamicQuantizeLinear => dynamic_quantize_linear,
    Equal => equal,
    Erf => erf,
    Exp => exp,
    Expand => expand,
    Gather => gather,
    Gelu => gelu,
    Gemm => gemm,
    GRU => gru,
    Identity => identity,
    LayerNormalization => layer_normalization,
    Less => less,
    MatMul => matmul,
    MatMulInteger => matmul_integer,
    Max => max,
    Min => min,
    Mod => modulo,
    Mul => mul,
    Neg => neg,
    Not => not,
    Pow => pow,
    QuantizeLinear => quantize_linear,
    Range => range,
    ReduceMean => reduce_mean,
    ReduceSum => reduce_sum,
    Relu => relu,
    Reshape => reshape,
    Shape => shape,
    Sigmoid => sigmoid,
    Sin => sin,
    Slice => slice,
    Softmax => softmax,
    Split => split,
    Sqrt => sqrt,
    Squeeze => squeeze,
    Sub => sub,
    Tanh => tanh,
    TopK => topk,
    Transpose => transpose,
    Unsqueeze => unsqueeze,
    Where => where_op,
    }
    internal: {
    ExpectedBin => expected_bin,
    GatherAdd => gather_add,
    GruGates => gru_gates,
    Linear => linear,
    QLinear => qlinear,
    }
}

impl Operator for Op {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        self.operator().infer(inputs)
    }
    fn eval(&self, inputs: &[Option<&Tensor>], ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        self.operator().eval(inputs, ctx)
    }
    fn fold(&self, inputs: &[Option<Fact>]) -> Option<OpResult<Vec<Tensor>>> {
        self.operator().fold(inputs)
    }
    fn flops(&self, inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        self.operator().flops(inputs, outputs)
    }
}

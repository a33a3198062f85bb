//! tract (sonos/tract, `tract-onnx`) as a second independent runtime beside onnxruntime: the
//! bench times it on the same ONNX files and inputs as ours, and `tests/tract.rs` first checks
//! that it reproduces onnxruntime's golden outputs, so the bench compares like with like.
//!
//! Shared by `tests/tract.rs` and `benches/models.rs` (`#[path]`), so both run tract the same
//! way: `onnx().model_for_path`, the ONNX file's own (static) input shapes, `into_optimized`,
//! `into_runnable`: tract's usual production path.

use std::path::Path;
use std::sync::Arc;

use blind_compiler::ir::{Data, Tensor};
use blind_compiler::testset::{self, TestSet};
use tract_onnx::prelude::{
    Datum, Framework, InferenceModelExt, IntoRunnable, IntoTValue, TValue, TVec, TypedRunnableModel,
};

/// A model loaded, optimised and planned by tract, with its graph input and output names.
pub struct Plan {
    pub plan: Arc<TypedRunnableModel>,
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
}

/// Loads `path` into tract's optimised runnable plan.
pub fn load(path: &Path) -> Result<Plan, String> {
    let err = |stage: &str, e: tract_onnx::prelude::TractError| {
        format!("tract, {}: {stage}: {e:?}", path.display())
    };
    let model = tract_onnx::onnx()
        .model_for_path(path)
        .map_err(|e| err("load", e))?;
    let names = |outlets: &[tract_onnx::prelude::OutletId]| -> Vec<String> {
        outlets
            .iter()
            .map(|o| model.node(o.node).name.clone())
            .collect()
    };
    let inputs = names(model.input_outlets().map_err(|e| err("inputs", e))?);
    let outputs = model
        .output_outlets()
        .map_err(|e| err("outputs", e))?
        .iter()
        .map(|o| {
            model.outlet_label(*o).map_or_else(
                || model.node(o.node).name.clone(),
                |label| label.to_string(),
            )
        })
        .collect();
    let plan = model
        .into_optimized()
        .map_err(|e| err("optimize", e))?
        .into_runnable()
        .map_err(|e| err("plan", e))?;
    Ok(Plan {
        plan,
        inputs,
        outputs,
    })
}

/// Our tensor as a tract value (same shape, same elements).
pub fn to_tract(t: &Tensor) -> Result<TValue, String> {
    fn arr<T: Datum + Copy>(shape: &[usize], v: &[T]) -> Result<TValue, String> {
        tract_onnx::prelude::Tensor::from_shape(shape, v)
            .map(IntoTValue::into_tvalue)
            .map_err(|e| e.to_string())
    }
    let s = t.shape();
    match t.data() {
        Data::F32(v) => arr(s, v),
        Data::F64(v) => arr(s, v),
        Data::I8(v) => arr(s, v),
        Data::U8(v) => arr(s, v),
        Data::I32(v) => arr(s, v),
        Data::I64(v) => arr(s, v),
        Data::Bool(v) => arr(s, v),
    }
}

/// The elements of a tract tensor of type `T`.
pub fn elements<T: Datum>(t: &tract_onnx::prelude::Tensor) -> Result<&[T], String> {
    t.try_as_plain_ram()
        .and_then(|v| v.as_slice::<T>())
        .map_err(|e| e.to_string())
}

/// A tract value as our tensor, for the element types our graphs produce.
pub fn from_tract(t: &tract_onnx::prelude::Tensor) -> Result<Tensor, String> {
    use tract_onnx::prelude::DatumType as D;
    let data = match t.datum_type() {
        D::F32 => Data::F32(elements(t)?.to_vec()),
        D::F64 => Data::F64(elements(t)?.to_vec()),
        D::I8 => Data::I8(elements(t)?.to_vec()),
        D::U8 => Data::U8(elements(t)?.to_vec()),
        D::I32 => Data::I32(elements(t)?.to_vec()),
        D::I64 => Data::I64(elements(t)?.to_vec()),
        D::Bool => Data::Bool(elements(t)?.to_vec()),
        other => return Err(format!("tract returned a {other:?} tensor")),
    };
    Tensor::new(t.shape().to_vec(), data)
}

impl Plan {
    /// The graph inputs of a test set as tract values, in the model's input order.
    pub fn inputs_of(&self, set: &TestSet) -> Result<TVec<TValue>, String> {
        testset::match_by_name_or_position("input", &self.inputs, &set.inputs, &set.dir)
            .map_err(|e| e.to_string())?
            .iter()
            .map(to_tract)
            .collect()
    }

    /// Position of the input called `name`.
    pub fn input(&self, name: &str) -> usize {
        self.inputs
            .iter()
            .position(|n| n == name)
            .unwrap_or_else(|| panic!("tract plan: no input '{name}' in {:?}", self.inputs))
    }

    /// One run on tract values.
    pub fn run(&self, inputs: TVec<TValue>) -> TVec<TValue> {
        self.plan
            .run(inputs)
            .unwrap_or_else(|e| panic!("tract run: {e:?}"))
    }

    /// One run on a test set's inputs, outputs as our tensors.
    pub fn run_set(&self, set: &TestSet) -> Result<Vec<Tensor>, String> {
        let out = self
            .plan
            .run(self.inputs_of(set)?)
            .map_err(|e| format!("tract run: {e:?}"))?;
        out.iter().map(|v| from_tract(v)).collect()
    }
}

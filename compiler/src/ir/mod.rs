//! The intermediate representation: typed tensors with static shapes, values, nodes with typed
//! ops. Every stage after the loader reads and writes only this.

mod graph;
mod tensor;

pub use graph::{Graph, Node, Value, ValueId};
pub use tensor::{
    DType, Data, Elem, MAX_ELEMENTS, ShapeDisplay, Tensor, TensorType, numel, onnx_type_name,
    strides,
};

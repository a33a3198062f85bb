//! The committed prost types must be what the vendored `onnx.proto` generates today.

#[path = "../examples/gen_onnx_proto.rs"]
mod gen_onnx_proto;

#[test]
fn committed_onnx_proto_types_are_fresh() {
    let fresh = gen_onnx_proto::generate().expect("generate prost types from proto/onnx.proto");
    let committed = std::fs::read_to_string(gen_onnx_proto::committed_path()).unwrap();
    assert!(
        fresh == committed,
        "compiler/src/onnx/onnx_proto.rs is stale: run scripts/regen-onnx-proto.sh"
    );
}

//! Bad input never panics: each class of broken model gets an error that names the file, the
//! node or tensor, and what is wrong. Every test shows the message it expects.

use std::path::PathBuf;

use blind_compiler::import::{self, ImportOptions};
use blind_compiler::ir::Graph;
use blind_compiler::onnx::proto::{
    self, AttributeProto, GraphProto, ModelProto, NodeProto, TensorProto,
    attribute_proto::AttributeType,
};
use blind_compiler::onnx::{self as onnx_mod, Source};
use blind_compiler::passes;
use prost::Message;

mod common;
use common::{f32_tensor, model_of, node, value_info};

/// `y = Relu(x + w)` with x: f32[2,3].
fn model(nodes: Vec<NodeProto>) -> ModelProto {
    model_of(
        8,
        17,
        GraphProto {
            name: Some("g".into()),
            node: nodes,
            initializer: vec![f32_tensor("w", &[3], &[1.0, 2.0, 3.0])],
            input: vec![value_info("x", 1, &[Some(2), Some(3)])],
            output: vec![value_info("y", 1, &[Some(2), Some(3)])],
            ..Default::default()
        },
    )
}

fn good_nodes() -> Vec<NodeProto> {
    vec![
        node("Add", "add", &["x", "w"], &["s"]),
        node("Relu", "relu", &["s"], &["y"]),
    ]
}

/// Imports and simplifies; returns the error message.
fn error_of(m: &ModelProto) -> String {
    error_with(m, &ImportOptions::default())
}

fn error_with(m: &ModelProto, opts: &ImportOptions) -> String {
    let r = import::import(m, &Source::bytes("m.onnx"), opts).and_then(|mut g: Graph| {
        passes::simplify(&mut g)?;
        Ok(g)
    });
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn the_good_model_imports() {
    let mut g = import::import(
        &model(good_nodes()),
        &Source::bytes("m.onnx"),
        &ImportOptions::default(),
    )
    .unwrap();
    passes::simplify(&mut g).unwrap();
    assert_eq!(g.nodes.len(), 2);
}

#[test]
fn truncated_file() {
    let bytes = model(good_nodes()).encode_to_vec();
    let e = onnx_mod::decode_model(&bytes[..bytes.len() / 2], "m.onnx").unwrap_err();
    assert!(
        e.to_string().starts_with("m.onnx: not a valid ONNX model:"),
        "{e}"
    );
}

#[test]
fn random_bytes_and_empty_files() {
    let e = onnx_mod::decode_model(b"\xff\xfe\x00garbage\x13\x37", "m.onnx").unwrap_err();
    assert!(
        e.to_string().starts_with("m.onnx: not a valid ONNX model:"),
        "{e}"
    );
    let e = onnx_mod::decode_model(b"", "m.onnx").unwrap_err();
    assert_eq!(
        e.to_string(),
        "m.onnx: not a valid ONNX model: the file is empty"
    );
}

#[test]
fn missing_file() {
    let e = import::load(
        &PathBuf::from("no/such/model.onnx"),
        &ImportOptions::default(),
    )
    .unwrap_err();
    assert!(
        e.to_string()
            .starts_with("no/such/model.onnx: cannot read:"),
        "{e}"
    );
}

#[test]
fn missing_node_input() {
    let mut nodes = good_nodes();
    nodes[1].input[0] = "nowhere".into();
    assert_eq!(
        error_of(&model(nodes)),
        "m.onnx: 1 node(s) cannot be imported:\n  - node 'relu' (Relu): input 'nowhere' is not produced by any node, graph input or initializer"
    );
}

#[test]
fn missing_graph_output() {
    let mut m = model(good_nodes());
    m.graph.as_mut().unwrap().output[0].name = Some("z".into());
    assert_eq!(
        error_of(&m),
        "m.onnx: graph output 'z' is not produced by any node, input or initializer"
    );
}

#[test]
fn cycles() {
    let nodes = vec![
        node("Add", "a", &["x", "q"], &["p"]),
        node("Relu", "b", &["p"], &["q"]),
        node("Relu", "c", &["q"], &["y"]),
    ];
    assert_eq!(
        error_of(&model(nodes)),
        "m.onnx: the graph has a cycle through 3 node(s), among them 'a', 'b', 'c'"
    );
}

#[test]
fn unsupported_and_custom_ops_are_listed_at_once() {
    let mut nodes = good_nodes();
    nodes.push(node("FancyConv", "conv1", &["x"], &["u1"]));
    let mut custom = node("Fused", "ms1", &["x"], &["u2"]);
    custom.domain = Some("com.microsoft".into());
    nodes.push(custom);
    nodes.push(node("If", "branch", &["x"], &["u3"]));
    assert_eq!(
        error_of(&model(nodes)),
        "m.onnx: 3 node(s) cannot be imported:\n  \
         - node 'conv1' (FancyConv): op 'FancyConv' is not supported\n  \
         - node 'ms1' (com.microsoft::Fused): op 'Fused' of domain 'com.microsoft' is not supported (only the default ONNX domain is)\n  \
         - node 'branch' (If): op 'If' is not supported"
    );
}

#[test]
fn unknown_opsets_and_ir_versions() {
    let mut m = model(good_nodes());
    m.opset_import[0].version = Some(99);
    assert_eq!(
        error_of(&m),
        "m.onnx: opset 99 of the default domain is not supported (supported: 7 to 28)"
    );
    let mut m = model(good_nodes());
    m.opset_import.clear();
    assert_eq!(
        error_of(&m),
        "m.onnx: the model imports no opset of the default ONNX domain"
    );
    let mut m = model(good_nodes());
    m.ir_version = Some(77);
    assert_eq!(
        error_of(&m),
        "m.onnx: IR version 77 is newer than the newest supported (14)"
    );
}

#[test]
fn attribute_type_errors_and_unknown_attributes() {
    let mut nodes = good_nodes();
    let mut shape = node("Shape", "shape", &["x"], &["sh"]);
    shape.attribute.push(AttributeProto {
        name: Some("start".into()),
        r#type: Some(AttributeType::Float as i32),
        f: Some(1.5),
        ..Default::default()
    });
    nodes.push(shape);
    let mut relu2 = node("Relu", "relu2", &["x"], &["r2"]);
    relu2.attribute.push(AttributeProto {
        name: Some("alpha".into()),
        r#type: Some(AttributeType::Float as i32),
        f: Some(0.1),
        ..Default::default()
    });
    nodes.push(relu2);
    assert_eq!(
        error_of(&model(nodes)),
        "m.onnx: 2 node(s) cannot be imported:\n  \
         - node 'shape' (Shape): attribute 'start' must be INT, found FLOAT\n  \
         - node 'relu2' (Relu): unsupported attribute(s): alpha"
    );
}

#[test]
fn raw_data_size_mismatch() {
    let mut m = model(good_nodes());
    m.graph.as_mut().unwrap().initializer[0].raw_data = Some(vec![0; 7]);
    assert_eq!(
        error_of(&m),
        "m.onnx: tensor 'w': raw_data has 7 bytes, the shape and type need 12"
    );
}

#[test]
fn negative_and_absurd_dims() {
    let mut m = model(good_nodes());
    m.graph.as_mut().unwrap().initializer[0].dims = vec![-3];
    assert_eq!(
        error_of(&m),
        "m.onnx: tensor 'w': dimension 0 is negative (-3)"
    );
    // A claim of 2^62 elements with 12 bytes of data: refused before any allocation.
    let mut m = model(good_nodes());
    m.graph.as_mut().unwrap().initializer[0].dims = vec![1 << 31, 1 << 31];
    assert_eq!(
        error_of(&m),
        "m.onnx: tensor 'w': shape [2147483648,2147483648] has more than 16777216 elements"
    );
    let mut m = model(good_nodes());
    m.graph.as_mut().unwrap().input[0] = value_info("x", 1, &[Some(2), Some(-3)]);
    assert_eq!(
        error_of(&m),
        "m.onnx: graph input 'x': dimension 1 is negative (-3)"
    );
    // Reshape to an absurd constant shape.
    let mut m = model(vec![node("Reshape", "reshape", &["x", "shape"], &["y"])]);
    let g = m.graph.as_mut().unwrap();
    g.initializer.push(TensorProto {
        name: Some("shape".into()),
        dims: vec![2],
        data_type: Some(7),
        int64_data: vec![1 << 40, 1 << 40],
        ..Default::default()
    });
    assert_eq!(
        error_of(&m),
        "m.onnx: node 'reshape' (Reshape): shape [1099511627776,1099511627776] has more than 16777216 elements"
    );
}

#[test]
fn dynamic_dims_must_be_pinned() {
    let mut m = model(good_nodes());
    m.graph.as_mut().unwrap().input[0] = value_info("x", 1, &[None, Some(3)]);
    assert_eq!(
        error_of(&m),
        "m.onnx: graph input 'x': dimension 0 ('batch') is dynamic; pin it with --input-shape x=?,3"
    );
    let opts = ImportOptions {
        input_shapes: vec![("x".into(), vec![2, 3])],
    };
    let mut g = import::import(&m, &Source::bytes("m.onnx"), &opts).unwrap();
    passes::simplify(&mut g).unwrap();
    let opts = ImportOptions {
        input_shapes: vec![("x".into(), vec![2, 4])],
    };
    assert_eq!(
        error_with(&m, &opts),
        "m.onnx: graph input 'x': --input-shape gives 4 for dimension 1 but the model fixes it to 3"
    );
    let opts = ImportOptions {
        input_shapes: vec![("speed".into(), vec![1, 12])],
    };
    assert_eq!(
        error_with(&m, &opts),
        "m.onnx: graph input 'x': dimension 0 ('batch') is dynamic; pin it with --input-shape x=?,3"
    );
}

#[test]
fn pinning_an_unknown_input() {
    let opts = ImportOptions {
        input_shapes: vec![("speed".into(), vec![1, 12])],
    };
    assert_eq!(
        error_with(&model(good_nodes()), &opts),
        "m.onnx: --input-shape names 'speed', which is not a graph input (inputs: x)"
    );
}

#[test]
fn duplicate_outputs() {
    let mut nodes = good_nodes();
    nodes.push(node("Relu", "relu_again", &["x"], &["s"]));
    assert_eq!(
        error_of(&model(nodes)),
        "m.onnx: tensor 's' is produced by node 'relu_again' and also by node 'add'"
    );
    let mut m = model(good_nodes());
    let out = m.graph.as_ref().unwrap().output[0].clone();
    m.graph.as_mut().unwrap().output.push(out);
    assert_eq!(error_of(&m), "m.onnx: graph output 'y' is listed twice");
}

#[test]
fn shape_errors_name_the_node() {
    let mut m = model(good_nodes());
    m.graph.as_mut().unwrap().initializer[0] = f32_tensor("w", &[4], &[1.0, 2.0, 3.0, 4.0]);
    assert_eq!(
        error_of(&m),
        "m.onnx: node 'add' (Add): shapes [2,3] and [4] cannot be broadcast together"
    );
}

#[test]
fn unsupported_dtypes_name_the_tensor() {
    let mut m = model(good_nodes());
    m.graph.as_mut().unwrap().initializer[0].data_type = Some(10);
    assert_eq!(
        error_of(&m),
        "m.onnx: tensor 'w': data type FLOAT16 (10) is not supported"
    );
}

/// External data is read only from inside the model's folder.
#[test]
fn external_data_stays_inside_the_model_folder() {
    let dir = std::env::temp_dir().join(format!("blind-ext-{}", std::process::id()));
    let sub = dir.join("model");
    std::fs::create_dir_all(&sub).unwrap();
    std::fs::write(dir.join("secret.bin"), [0u8; 12]).unwrap();
    std::fs::write(sub.join("w.bin"), 1.5f32.to_le_bytes().repeat(3)).unwrap();
    let with_location = |loc: &str| {
        let mut m = model(good_nodes());
        let w = &mut m.graph.as_mut().unwrap().initializer[0];
        w.raw_data = None;
        w.data_location = Some(proto::tensor_proto::DataLocation::External as i32);
        w.external_data = vec![proto::StringStringEntryProto {
            key: Some("location".into()),
            value: Some(loc.into()),
        }];
        std::fs::write(sub.join("m.onnx"), m.encode_to_vec()).unwrap();
        import::load(&sub.join("m.onnx"), &ImportOptions::default())
    };
    let g = with_location("w.bin").unwrap();
    let w = g.values.iter().find(|v| v.name == "w").unwrap();
    assert_eq!(w.konst.as_ref().unwrap().view::<f32>().unwrap(), &[1.5; 3]);
    let label = sub.join("m.onnx").display().to_string();
    let e = with_location("../secret.bin").unwrap_err().to_string();
    assert_eq!(
        e,
        format!(
            "{label}: tensor 'w': external data location '../secret.bin' leaves the model's folder; only files inside it are read"
        )
    );
    let abs = dir.join("secret.bin").display().to_string();
    let e = with_location(&abs).unwrap_err().to_string();
    assert_eq!(
        e,
        format!(
            "{label}: tensor 'w': external data location '{abs}' is absolute; only files inside the model's folder are read"
        )
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn out_of_range_constant_indices() {
    let mut m = model(vec![node("Gather", "lookup", &["w", "idx"], &["y"])]);
    let g = m.graph.as_mut().unwrap();
    g.input.clear();
    g.output[0] = value_info("y", 1, &[Some(1)]);
    g.input.push(value_info("x", 1, &[Some(2), Some(3)]));
    g.initializer.push(TensorProto {
        name: Some("idx".into()),
        dims: vec![1],
        data_type: Some(7),
        int64_data: vec![7],
        ..Default::default()
    });
    assert_eq!(
        error_of(&m),
        "m.onnx: node 'lookup' (Gather): index 7 is out of range for axis 0 of size 3 (valid: -3 to 2)"
    );
}

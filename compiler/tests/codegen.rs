//! Code generation: snapshots of the emitted code for small graphs (reviewed as diffs),
//! byte-identical output for identical input, and the memory plan's sharing.

use std::path::PathBuf;

use blind_compiler::codegen::{self, Generated, Options};
use blind_compiler::import::{self, ImportOptions};
use blind_compiler::ir::Graph;
use blind_compiler::onnx::Source;
use blind_compiler::onnx::proto::{
    AttributeProto, GraphProto, ModelProto, attribute_proto::AttributeType,
};
use blind_compiler::passes;

mod common;
use common::{f32_tensor, model_of, node, value_info};

/// x[2,3] → Relu → +w → Relu → +w → y: a chain whose intermediates can all share one buffer.
fn chain() -> Graph {
    let g = GraphProto {
        name: Some("chain".into()),
        node: vec![
            node("Relu", "relu_1", &["x"], &["a"]),
            node("Add", "add_1", &["a", "w"], &["b"]),
            node("Relu", "relu_2", &["b"], &["c"]),
            node("Add", "add_2", &["c", "w"], &["y"]),
        ],
        initializer: vec![f32_tensor("w", &[3], &[0.5, -1.0, 2.0])],
        input: vec![value_info("x", 1, &[Some(2), Some(3)])],
        output: vec![value_info("y", 1, &[Some(2), Some(3)])],
        ..Default::default()
    };
    imported(&model_of(8, 17, g), "chain.onnx")
}

/// `m` imported (as the file `name`) and simplified.
fn imported(m: &ModelProto, name: &str) -> Graph {
    let mut g = import::import(m, &Source::bytes(name), &ImportOptions::default()).unwrap();
    passes::simplify(&mut g).unwrap();
    g
}

fn node_test(name: &str) -> Graph {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/onnx-node")
        .join(name)
        .join("model.onnx");
    let mut g = import::load(&p, &ImportOptions::default()).unwrap();
    g.source = format!("{name}/model.onnx");
    passes::simplify(&mut g).unwrap();
    g
}

fn generate(g: &Graph, module: &str) -> Generated {
    codegen::generate(g, &Options::new(module)).unwrap_or_else(|e| panic!("{e}"))
}

/// One snapshot per graph: the whole generated module.
fn check(name: &str, g: &Graph) {
    let out = generate(g, name);
    insta::assert_snapshot!(name, out.source);
}

#[test]
fn snapshot_chain_in_place() {
    check("chain", &chain());
}

#[test]
fn snapshot_broadcast_add() {
    check("add_bcast", &node_test("test_add_bcast"));
}

#[test]
fn snapshot_gemm_with_bias() {
    check("gemm_bias", &node_test("test_gemm_default_matrix_bias"));
}

/// One opset-23 `Attention` of 3-D `[1, len, 64]` operands with 4 heads of 16 (the encoder's
/// self-attention when `len` = 37).
fn attention_3d(q_len: i64, kv_len: i64) -> Graph {
    let mut att = node("Attention", "attention", &["q", "k", "v"], &["y"]);
    for name in ["q_num_heads", "kv_num_heads"] {
        att.attribute.push(AttributeProto {
            name: Some(name.into()),
            r#type: Some(AttributeType::Int as i32),
            i: Some(4),
            ..Default::default()
        });
    }
    let g = GraphProto {
        name: Some("attention".into()),
        node: vec![att],
        input: vec![
            value_info("q", 1, &[Some(1), Some(q_len), Some(64)]),
            value_info("k", 1, &[Some(1), Some(kv_len), Some(64)]),
            value_info("v", 1, &[Some(1), Some(kv_len), Some(64)]),
        ],
        output: vec![value_info("y", 1, &[Some(1), Some(q_len), Some(64)])],
        ..Default::default()
    };
    imported(&model_of(10, 23, g), "attention.onnx")
}

/// The attention call gets the scratch its kernel wants for the call's real head widths: the
/// transposed keys of one head (16 · ⌈kv_len / 16⌉ · 16 floats) for short heads, the scores of
/// one head (q_len · kv_len) for long ones.
#[test]
fn attention_scratch_follows_the_head_widths() {
    for (q_len, kv_len, scratch) in [(37, 37, 16 * 3 * 16), (10, 10, 16 * 16), (3, 80, 3 * 80)] {
        let out = generate(&attention_3d(q_len, kv_len), "attention");
        // The output is the caller's: the arena holds the scratch alone (rounded to 64 bytes).
        let bytes = 4 * scratch;
        assert!(
            out.report.arena_bytes >= bytes && out.report.arena_bytes < bytes + 64,
            "{q_len}×{kv_len}: arena {} bytes, want {bytes} bytes of scratch",
            out.report.arena_bytes
        );
    }
}

#[test]
fn chain_plan_shares_one_buffer_in_place() {
    let out = generate(&chain(), "chain");
    let r = &out.report;
    // a, b, c are 6 floats each and die one after the other: one 64-byte region holds them.
    assert_eq!(r.arena_naive_bytes, 3 * 6 * 4);
    assert_eq!(r.arena_lower_bound_bytes, 6 * 4);
    assert_eq!(r.arena_bytes, 64);
    // The weight w is packed once although two nodes read it.
    assert_eq!(r.weight_payload_bytes, 12);
    assert_eq!(r.weight_bytes, 64);
}

#[test]
fn codegen_is_deterministic() {
    for g in [chain(), node_test("test_gemm_default_matrix_bias")] {
        let a = generate(&g, "m");
        let b = generate(&g, "m");
        assert_eq!(a.source, b.source);
        assert_eq!(a.weights, b.weights);
    }
}

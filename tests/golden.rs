//! The shipped models and the exporter fixtures against their onnxruntime golden outputs, through
//! import, the passes and the reference interpreter.

use std::path::{Path, PathBuf};

use blind_compiler::import::{self, ImportOptions};
use blind_compiler::interp::Interpreter;
use blind_compiler::ir::Graph;
use blind_compiler::passes;
use blind_compiler::testset::{self, Tolerance};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn simplified(rel: &str) -> Graph {
    let mut g = import::load(&root().join(rel), &ImportOptions::default())
        .unwrap_or_else(|e| panic!("{e}"));
    passes::simplify(&mut g).unwrap_or_else(|e| panic!("{e}"));
    g
}

/// Runs every golden set of `rel` and checks each output (atol 1e-5, rtol 1e-4, integers
/// exact), in f32 and in f64 accumulation.
fn check(rel: &str) {
    let g = simplified(rel);
    let sets = testset::default_dirs(&root().join(rel));
    assert!(sets.len() >= 3, "{rel}: expected at least 3 golden sets");
    for f64_acc in [false, true] {
        let interp = Interpreter::new(&g).unwrap().accumulate_f64(f64_acc);
        for dir in &sets {
            let set = testset::load(dir).unwrap();
            let got = interp
                .run(&testset::inputs_for(&g, &set).unwrap())
                .unwrap_or_else(|e| panic!("{e}"));
            let want = testset::outputs_for(&g, &set).unwrap();
            assert_eq!(got.len(), want.len());
            for (k, (w, a)) in want.iter().zip(&got).enumerate() {
                let c = testset::compare(w, a, Tolerance::default());
                assert!(
                    c.ok(),
                    "{rel} {} output {k} (f64 accumulation: {f64_acc}): {c:?}",
                    dir.display()
                );
            }
        }
    }
}

#[test]
fn encoder() {
    check("models/blind/encoder.onnx");
}

#[test]
fn ar_head() {
    check("models/blind/ar_head.onnx");
}

#[test]
fn flow_head() {
    check("models/blind/flow_head.onnx");
}

#[test]
fn legacy_opset17_fixtures() {
    for m in ["encoder", "ar_head", "flow_head", "ar_head_nngru"] {
        check(&format!("models/fixtures/legacy17/{m}.onnx"));
    }
}

#[test]
fn opset23_attention_fixtures() {
    for m in ["encoder", "flow_head"] {
        check(&format!("models/fixtures/dynamo23/{m}.onnx"));
    }
}

/// The legacy exporter's run-time shape arithmetic must disappear once shapes are static.
#[test]
fn legacy_shape_subgraphs_fold_away() {
    for m in ["encoder", "ar_head", "flow_head", "ar_head_nngru"] {
        let rel = format!("models/fixtures/legacy17/{m}.onnx");
        let raw = import::load(&root().join(&rel), &ImportOptions::default()).unwrap();
        let g = simplified(&rel);
        let left: Vec<_> = g
            .op_histogram()
            .into_iter()
            .filter(|(op, _)| {
                matches!(
                    *op,
                    "Shape" | "ConstantOfShape" | "Equal" | "Where" | "Constant" | "Cast" | "Mod"
                )
            })
            .collect();
        assert!(left.is_empty(), "{rel}: still has {left:?} after folding");
        let consts = raw
            .op_histogram()
            .iter()
            .find(|(op, _)| *op == "Constant")
            .map_or(0, |c| c.1);
        assert!(
            g.nodes.len() <= raw.nodes.len() - consts,
            "{rel}: {} nodes before, {} after",
            raw.nodes.len(),
            g.nodes.len()
        );
    }
}

/// The GRU-op fixture carries the same weights as the GRUCell export: same outputs exactly.
#[test]
fn nn_gru_fixture_decodes_like_the_gru_cell_export() {
    let a = simplified("models/blind/ar_head.onnx");
    let b = simplified("models/fixtures/legacy17/ar_head_nngru.onnx");
    assert!(b.nodes.iter().any(|n| n.op_type() == "GRU"));
    for dir in testset::default_dirs(Path::new(&root().join("models/blind/ar_head.onnx"))) {
        let set = testset::load(&dir).unwrap();
        let ins = testset::inputs_for(&a, &set).unwrap();
        let oa = Interpreter::new(&a).unwrap().run(&ins).unwrap();
        let ob = Interpreter::new(&b).unwrap().run(&ins).unwrap();
        // Integer decodes identical; probabilities within float noise.
        assert_eq!(oa[1], ob[1], "{}", dir.display());
        assert_eq!(oa[2], ob[2], "{}", dir.display());
        assert!(testset::compare(&oa[0], &ob[0], Tolerance::default()).ok());
    }
}

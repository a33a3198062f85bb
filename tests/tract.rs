//! tract, the second runtime of the bench report, against onnxruntime's golden outputs: the
//! bench's tract column is only a comparison if tract computes what the graphs define on the
//! bench's inputs (golden set 0) and on every other golden set.

// The bench uses the rest of the module (`Plan::run`, `Plan::input`).
#[allow(dead_code)]
#[path = "support/tract.rs"]
mod tract;

use std::path::PathBuf;

use blind_compiler::testset::{self, Tolerance};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Runs every golden set of `rel` through tract and checks each output with the golden rule
/// (atol 1e-5, rtol 1e-4, integers exact).
fn check(rel: &str) {
    let path = root().join(rel);
    let plan = tract::load(&path).unwrap_or_else(|e| panic!("{e}"));
    let sets = testset::default_dirs(&path);
    assert!(sets.len() >= 3, "{rel}: expected at least 3 golden sets");
    for dir in &sets {
        let set = testset::load(dir).unwrap();
        let got = plan.run_set(&set).unwrap_or_else(|e| panic!("{rel}: {e}"));
        let want =
            testset::match_by_name_or_position("output", &plan.outputs, &set.outputs, &set.dir)
                .unwrap();
        assert_eq!(got.len(), want.len(), "{rel}: output count");
        for (k, (w, a)) in want.iter().zip(&got).enumerate() {
            let c = testset::compare(w, a, Tolerance::default());
            assert!(
                c.ok(),
                "{rel} {} output {k} ({}): {c:?}",
                dir.display(),
                plan.outputs[k]
            );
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

//! ONNX backend node tests (`tests/onnx-node`, written by `models/python/write_node_tests.py`)
//! through import, the passes and the reference interpreter: once as given, and once with the
//! inputs turned into initializers (the "constant" variant), so that every op is also exercised
//! by constant folding.
//!
//! Cases we do not support are listed in the manifest `tests/onnx-node-manifest.txt`, one per
//! line as `case: reason` (both variants), `case@input: reason` (as given only) or
//! `case@constant: reason` (inputs as initializers only). The test fails on any failure that
//! is not listed, and on any listed case that passes (the manifest must stay true).
//! `BLIND_NODE_FILTER=substring` runs a subset while developing an op; `BLIND_NODE_REPORT=1`
//! prints every listed case's reason next to its actual error.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use blind_compiler::import::{self, ImportOptions};
use blind_compiler::interp::Interpreter;
use blind_compiler::ir::Tensor;
use blind_compiler::onnx;
use blind_compiler::passes;
use blind_compiler::testset::{self, Tolerance};

/// The node tests' own default tolerances.
const TOL: Tolerance = Tolerance {
    atol: 1e-7,
    rtol: 1e-3,
};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn manifest() -> BTreeMap<String, String> {
    let path = root().join("tests/onnx-node-manifest.txt");
    let text = std::fs::read_to_string(&path).expect("tests/onnx-node-manifest.txt");
    let mut out = BTreeMap::new();
    for l in text.lines().map(str::trim) {
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let (k, why) = l
            .split_once(':')
            .unwrap_or_else(|| panic!("{}: '{l}' is not 'case: reason'", path.display()));
        assert!(!why.trim().is_empty(), "manifest entry '{k}' has no reason");
        let prev = out.insert(k.trim().to_string(), why.trim().to_string());
        assert!(prev.is_none(), "manifest lists '{k}' twice");
    }
    out
}

/// Runs one case; `constant` turns the inputs into initializers first.
fn run_case(dir: &Path, constant: bool) -> Result<(), String> {
    let model_path = dir.join("model.onnx");
    let (model, source) = onnx::load_model(&model_path).map_err(|e| e.to_string())?;
    let sets = testset::default_dirs(&model_path);
    if sets.is_empty() {
        return Err("no test_data_set_N folder".into());
    }
    for set_dir in sets {
        let set = testset::load(&set_dir).map_err(|e| e.to_string())?;
        let mut m = model.clone();
        if constant {
            let gp = m.graph.as_mut().ok_or("no graph")?;
            let names: Vec<String> = gp
                .input
                .iter()
                .filter_map(|v| v.name.clone())
                .filter(|n| !gp.initializer.iter().any(|i| i.name.as_deref() == Some(n)))
                .collect();
            let values = testset::match_by_name_or_position("input", &names, &set.inputs, &set_dir)
                .map_err(|e| e.to_string())?;
            for (n, t) in names.iter().zip(&values) {
                gp.initializer.push(onnx::tensor_to_proto(n, t));
            }
            gp.input
                .retain(|v| !names.contains(v.name.as_ref().unwrap_or(&String::new())));
        }
        let mut g =
            import::import(&m, &source, &ImportOptions::default()).map_err(|e| e.to_string())?;
        passes::simplify(&mut g).map_err(|e| e.to_string())?;
        let inputs: Vec<Tensor> = if constant {
            Vec::new()
        } else {
            testset::inputs_for(&g, &set).map_err(|e| e.to_string())?
        };
        let got = Interpreter::new(&g)
            .and_then(|i| i.run(&inputs))
            .map_err(|e| e.to_string())?;
        let want = testset::outputs_for(&g, &set).map_err(|e| e.to_string())?;
        for (k, (w, a)) in want.iter().zip(&got).enumerate() {
            let c = testset::compare(w, a, TOL);
            if let Some(e) = c.type_error {
                return Err(format!("output {k}: {e}"));
            }
            if !c.ok() {
                return Err(format!(
                    "output {k}: {} of {} elements outside tolerance (max abs {:.3e}, max rel {:.3e})",
                    c.mismatches, c.numel, c.max_abs, c.max_rel
                ));
            }
        }
    }
    Ok(())
}

#[test]
fn onnx_node_tests() {
    let dir = root().join("tests/onnx-node");
    let filter = std::env::var("BLIND_NODE_FILTER").unwrap_or_default();
    // BLIND_NODE_REPORT=1 prints each listed case's reason next to its actual error.
    let report = std::env::var_os("BLIND_NODE_REPORT").is_some();
    let listed = manifest();
    let mut cases: Vec<PathBuf> = std::fs::read_dir(&dir)
        .expect("tests/onnx-node")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("model.onnx").exists())
        .collect();
    cases.sort();
    assert!(
        cases.len() > 500,
        "expected the node tests under {}",
        dir.display()
    );
    for k in listed.keys() {
        let case = k.split('@').next().unwrap_or(k);
        assert!(
            dir.join(case).is_dir(),
            "manifest lists '{k}', which is not a node test"
        );
    }
    let mut passed = 0;
    let mut skipped = 0;
    let mut failures = Vec::new();
    let mut stale = Vec::new();
    for case in &cases {
        let name = case.file_name().unwrap().to_string_lossy().into_owned();
        if !name.contains(&filter) {
            continue;
        }
        for constant in [false, true] {
            let key = format!("{name}@{}", if constant { "constant" } else { "input" });
            let reason = listed.get(&key).or_else(|| listed.get(&name));
            let result = std::panic::catch_unwind(|| run_case(case, constant))
                .unwrap_or_else(|_| Err("PANICKED".to_string()));
            match (result, reason) {
                (Ok(()), None) => passed += 1,
                (Ok(()), Some(_)) => stale.push(key),
                (Err(e), Some(why)) => {
                    skipped += 1;
                    if report {
                        println!("LISTED {key}: {why}\n    actual: {e}");
                    }
                }
                (Err(e), None) => failures.push(format!("{key}: {e}")),
            }
        }
    }
    println!(
        "onnx node tests: {passed} passed, {skipped} listed as unsupported, {} failed, {} listed but passing",
        failures.len(),
        stale.len()
    );
    for f in &failures {
        println!("FAIL {f}");
    }
    for s in &stale {
        println!("STALE {s} passes: remove it from tests/onnx-node-manifest.txt");
    }
    assert!(
        failures.is_empty() && stale.is_empty(),
        "{} unlisted failures, {} stale manifest entries (see above)",
        failures.len(),
        stale.len()
    );
}

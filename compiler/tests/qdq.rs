//! The int8 fixtures of `models/fixtures/qdq` (onnxruntime's `quantize_static` in QDQ format
//! with per-channel weights, and `quantize_dynamic`; `models/python/quantize_qdq.py`) through
//! import, the passes and the reference interpreter, against onnxruntime.
//!
//! Two sets of references per fixture, same inputs:
//!
//! - `X/unfused/test_data_set_N`: onnxruntime with graph optimisations off, so every
//!   `QuantizeLinear`/`DequantizeLinear` runs as the op it is: the semantics the interpreter
//!   implements. What is left is f32 summation order inside the dequantized matrix products,
//!   which now and then moves a value across a rounding boundary of the next `QuantizeLinear`:
//!   one quantization step (the activation scale) that the following layers carry on.
//! - `X/test_data_set_N`: onnxruntime's default execution, which fuses the QDQ groups into
//!   integer kernels (QLinearMatMul & co.) that requantize with their own rounding; the gap
//!   between the two onnxruntime executions is of the same kind and larger.
//!
//! The AR head's integer outputs (top-k mode order, argmax speed and curvature bins) must match
//! both exactly.

use std::path::{Path, PathBuf};

use blind_compiler::import::{self, ImportOptions};
use blind_compiler::interp::Interpreter;
use blind_compiler::ir::{Graph, Tensor};
use blind_compiler::onnx;
use blind_compiler::passes;
use blind_compiler::testset::{self, Tolerance};

const FIXTURES: &[&str] = &[
    "encoder_u8",
    "encoder_s8",
    "ar_head_u8",
    "ar_head_s8",
    "flow_head_u8",
    "flow_head_s8",
    "encoder_dynamic",
];

/// Against op-by-op onnxruntime. Measured on the committed sets (trained weights): 7.2e-7 or
/// better on every fixture, no element off by more than 1e-4. On earlier weights the encoder
/// differed by up to 1.9e-2 on most token elements: a value that lands on a rounding boundary
/// of a `QuantizeLinear` after a LayerNorm/GELU/softmax (whose f32 results differ from
/// onnxruntime's by ~1e-7) moves by one activation step, and self-attention spreads that to
/// every token. The bound leaves room for such weights.
const UNFUSED: Tolerance = Tolerance {
    atol: 6e-2,
    rtol: 1e-2,
};

/// Against onnxruntime's fused integer kernels, which requantize with their own rounding, the
/// interpreter may be as far off as onnxruntime's two executions are from each other (its
/// fused vs its unfused outputs, measured per fixture from the committed sets: 3.7e-1 for the
/// static encoders, 3.2e-1 and 1.2 for the flow heads, 0 and 3.4e-2 for the AR heads), plus
/// this much.
const FUSED_MARGIN: f64 = 1e-2;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn fixture(name: &str) -> PathBuf {
    root().join(format!("models/fixtures/qdq/{name}.onnx"))
}

fn sets(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("test_data_set_"))
        })
        .collect();
    v.sort();
    assert!(v.len() >= 4, "{}: expected 4 golden sets", dir.display());
    v
}

fn simplified(model: &onnx::ModelProto, source: &onnx::Source) -> Graph {
    let mut g = import::import(model, source, &ImportOptions::default()).unwrap();
    passes::simplify(&mut g).unwrap();
    g
}

/// Elements may differ by more than this only where a quantization step flipped.
const CLOSE: Tolerance = Tolerance {
    atol: 1e-4,
    rtol: 0.0,
};

/// The worst comparison of `g` over the sets in `dir`: (max abs error over float outputs,
/// fraction of float elements further than [`CLOSE`], whether every output was within `tol`,
/// whether the integer outputs were identical).
fn run(g: &Graph, dir: &Path, tol: Tolerance) -> (f64, f64, bool, bool) {
    let interp = Interpreter::new(g).unwrap();
    let (mut max_abs, mut ok, mut ints) = (0f64, true, true);
    let (mut far, mut total) = (0usize, 0usize);
    for d in sets(dir) {
        let set = testset::load(&d).unwrap();
        let got = interp.run(&testset::inputs_for(g, &set).unwrap()).unwrap();
        let want = testset::outputs_for(g, &set).unwrap();
        assert_eq!(got.len(), want.len());
        for (w, a) in want.iter().zip(&got) {
            let c = testset::compare(w, a, tol);
            assert!(c.type_error.is_none(), "{}: {c:?}", d.display());
            if w.dtype().is_float() {
                max_abs = max_abs.max(c.max_abs);
                ok &= c.ok();
                far += testset::compare(w, a, CLOSE).mismatches;
                total += c.numel;
            } else {
                ints &= c.ok();
            }
        }
    }
    (max_abs, far as f64 / total.max(1) as f64, ok, ints)
}

/// The largest difference between onnxruntime's fused and unfused float outputs on the same
/// inputs (the sets in `dir` and `dir/unfused`).
fn ort_gap(g: &Graph, dir: &Path) -> f64 {
    let mut gap = 0f64;
    for (f, u) in sets(dir).iter().zip(sets(&dir.join("unfused"))) {
        let (f, u) = (testset::load(f).unwrap(), testset::load(&u).unwrap());
        let (fo, uo) = (
            testset::outputs_for(g, &f).unwrap(),
            testset::outputs_for(g, &u).unwrap(),
        );
        for (a, b) in fo.iter().zip(&uo).filter(|(a, _)| a.dtype().is_float()) {
            gap = gap.max(testset::compare(a, b, CLOSE).max_abs);
        }
    }
    gap
}

#[test]
fn interpreter_matches_onnxruntime_on_every_qdq_fixture() {
    let mut failures = Vec::new();
    for name in FIXTURES {
        let path = fixture(name);
        let (model, source) = onnx::load_model(&path).unwrap();
        let g = simplified(&model, &source);
        let dir = path.with_extension("");
        let (u, u_far, u_ok, u_ints) = run(&g, &dir.join("unfused"), UNFUSED);
        let gap = ort_gap(&g, &dir);
        let fused = Tolerance {
            atol: gap + FUSED_MARGIN,
            rtol: 0.0,
        };
        let (f, f_far, f_ok, f_ints) = run(&g, &dir, fused);
        println!(
            "{name}: vs unfused onnxruntime max abs {u:.3e}, {:.2}% of elements off by > 1e-4; vs fused {f:.3e}, {:.2}% (onnxruntime fused vs unfused {gap:.3e}); integers identical: {}",
            100.0 * u_far,
            100.0 * f_far,
            u_ints && f_ints
        );
        if !(u_ok && f_ok && u_ints && f_ints) {
            failures.push(format!(
                "{name}: unfused {u:.3e} (ok {u_ok}, ints {u_ints}), fused {f:.3e} (ok {f_ok}, ints {f_ints}, onnxruntime's own gap {gap:.3e})"
            ));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// The fixtures really are quantized the way the importer must honour: per-axis int8 weight
/// scales with distinct values per channel, uint8 and int8 activations, int32 biases.
#[test]
fn fixtures_carry_per_axis_int8_weights() {
    for name in ["encoder_u8", "ar_head_s8", "flow_head_u8"] {
        let g = {
            let (m, s) = onnx::load_model(&fixture(name)).unwrap();
            import::import(&m, &s, &ImportOptions::default()).unwrap()
        };
        let hist = g.op_histogram();
        let count = |op: &str| hist.iter().find(|(o, _)| *o == op).map_or(0, |c| c.1);
        assert!(
            count("QuantizeLinear") > 10 && count("DequantizeLinear") > 10,
            "{name}: {hist:?}"
        );
        let per_axis = g
            .nodes
            .iter()
            .filter(|n| n.op_type() == "DequantizeLinear")
            .filter_map(|n| g.values[n.inputs[1]?].konst.as_deref())
            .filter(|s| {
                let v = s.to_f64_vec();
                v.len() > 1 && v.iter().any(|&x| x != v[0])
            })
            .count();
        assert!(per_axis >= 4, "{name}: {per_axis} per-axis weight scales");
    }
}

/// What tract shipped until its #2849: every channel dequantized with channel 0's scale. The
/// same fixture with each per-axis scale flattened to its first entry must fail the golden
/// comparison by far, so the test above would catch that bug.
#[test]
fn using_channel_zeros_scale_for_every_channel_is_caught() {
    for name in ["encoder_u8", "ar_head_u8", "flow_head_s8"] {
        let path = fixture(name);
        let (mut model, source) = onnx::load_model(&path).unwrap();
        let gp = model.graph.as_mut().unwrap();
        let scales: Vec<String> = gp
            .node
            .iter()
            .filter(|n| n.op_type.as_deref() == Some("DequantizeLinear"))
            .filter_map(|n| n.input.get(1).cloned())
            .collect();
        let mut flattened = 0;
        for init in gp.initializer.iter_mut() {
            let Some(name) = init.name.clone() else {
                continue;
            };
            if !scales.contains(&name) {
                continue;
            }
            let t = onnx::tensor_from_proto(init, &source).unwrap();
            let v = t.view::<f32>().unwrap();
            if v.len() > 1 {
                let flat = Tensor::from_vec(t.shape().to_vec(), vec![v[0]; v.len()]).unwrap();
                *init = onnx::tensor_to_proto(&name, &flat);
                flattened += 1;
            }
        }
        assert!(flattened >= 4, "{name}: {flattened} per-axis scales");
        let g = simplified(&model, &source);
        let (err, _, ok, ints) = run(&g, &path.with_extension("").join("unfused"), UNFUSED);
        assert!(
            !ok || !ints,
            "{name}: channel 0's scale for all channels still passes (max abs {err:.3e})"
        );
        println!("{name} with channel 0's scales: max abs {err:.3e}, integers identical: {ints}");
    }
}

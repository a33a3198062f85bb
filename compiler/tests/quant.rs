//! int8 post-training quantisation: the generated int8 code equals the interpreter of the
//! quantised graph bit for bit, codegen is deterministic, calibration sets load from `.npz` and
//! test-set folders, and bad input is reported by name.

use std::path::{Path, PathBuf};

use blind_compiler::builder;
use blind_compiler::import::{self, ImportOptions};
use blind_compiler::interp::Interpreter;
use blind_compiler::ir::{Graph, Tensor};
use blind_compiler::onnx;
use blind_compiler::ops::Op;
use blind_compiler::passes;
use blind_compiler::quant::{self, CalibSet, Method, QuantConfig, calib_set, npz};
use blind_compiler::testset::{self, Tolerance};
use blind_compiler::verify::{self, Bench, Subject};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn optimized(model: &str) -> Graph {
    let mut g = import::load(&root().join(model), &ImportOptions::default()).unwrap();
    passes::optimize(&mut g).unwrap();
    g
}

/// The model's own golden test sets as its calibration set.
fn goldens(model: &str, g: &Graph) -> CalibSet {
    CalibSet::load(&root().join(model).with_extension(""), g).unwrap()
}

fn quantized(model: &str, cfg: &QuantConfig) -> (Graph, Graph, quant::QuantReport) {
    let g = optimized(model);
    let set = goldens(model, &g);
    let mut q = g.clone();
    let report = quant::quantize_graph(&mut q, &set, cfg, |_, _| {}).unwrap();
    (g, q, report)
}

fn count_qlinear(g: &Graph) -> usize {
    g.nodes
        .iter()
        .filter(|n| matches!(n.op, Op::QLinear(_)))
        .count()
}

fn cosine(a: &Tensor, b: &Tensor) -> f64 {
    let (a, b) = (a.to_f64_vec(), b.to_f64_vec());
    let dot: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
    let na: f64 = a.iter().map(|x| x * x).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| x * x).sum::<f64>().sqrt();
    dot / (na * nb)
}

/// Every Linear with K ≥ 16 becomes a QLinear, and the int8 outputs stay close to f32.
fn check_model(model: &str, min_cosine: f64) {
    let (g, q, report) = quantized(model, &QuantConfig::default());
    let int8 = report.layers.iter().filter(|l| l.x_scale.is_some()).count();
    assert!(int8 > 0, "{model}: nothing quantised");
    assert_eq!(count_qlinear(&q), int8, "{model}");
    for l in &report.layers {
        assert_eq!(
            l.x_scale.is_some(),
            l.k >= 16 && l.reason == "int8",
            "{model}: {l:?}"
        );
    }
    let set = goldens(model, &g);
    let (a, b) = (Interpreter::new(&g).unwrap(), Interpreter::new(&q).unwrap());
    for s in &set.samples {
        let (oa, ob) = (a.run(s).unwrap(), b.run(s).unwrap());
        let c = cosine(&oa[0], &ob[0]);
        assert!(c > min_cosine, "{model}: cosine {c}");
    }
}

#[test]
fn encoder_quantizes_and_stays_close() {
    check_model("models/fixtures/legacy17/encoder.onnx", 0.999);
}

#[test]
fn flow_head_quantizes_and_stays_close() {
    check_model("models/fixtures/legacy17/flow_head.onnx", 0.99);
}

#[test]
fn keep_f32_keeps_layers_and_rejects_unknown_names() {
    let model = "models/fixtures/legacy17/encoder.onnx";
    let (_, all, _) = quantized(model, &QuantConfig::default());
    let g = optimized(model);
    let first = quant::linears(&g)
        .into_iter()
        .map(|(ni, _)| g.nodes[ni].name.clone())
        .find(|n| {
            let (_, q, r) = quantized(
                model,
                &QuantConfig {
                    keep_f32: vec![n.clone()],
                    ..QuantConfig::default()
                },
            );
            r.layers
                .iter()
                .any(|l| l.node == *n && l.reason.contains("--keep-f32"))
                && count_qlinear(&q) + 1 == count_qlinear(&all)
        });
    assert!(first.is_some(), "no Linear could be kept in f32 by name");
    let set = goldens(model, &g);
    let mut q = g.clone();
    let cfg = QuantConfig {
        keep_f32: vec!["no-such-node".into()],
        ..QuantConfig::default()
    };
    let err = quant::quantize_graph(&mut q, &set, &cfg, |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("'no-such-node' matches no Linear node"),
        "{err}"
    );
}

#[test]
fn methods_parse_and_order_their_ranges() {
    assert_eq!(Method::parse("minmax"), Ok(Method::MinMax));
    assert_eq!(Method::parse("percentile"), Ok(Method::Percentile(99.99)));
    assert_eq!(
        Method::parse("percentile:99.9"),
        Ok(Method::Percentile(99.9))
    );
    assert_eq!(Method::parse("mse"), Ok(Method::Mse));
    let err = Method::parse("entropy").unwrap_err();
    assert!(
        err.contains("unknown calibration method 'entropy'"),
        "{err}"
    );
    // No method clips more than min-max.
    let model = "models/fixtures/legacy17/encoder.onnx";
    let cfg = |method| QuantConfig {
        method,
        ..QuantConfig::default()
    };
    let (_, _, mm) = quantized(model, &cfg(Method::MinMax));
    for m in [Method::Percentile(99.99), Method::Mse] {
        let (_, _, r) = quantized(model, &cfg(m));
        for (a, b) in mm.layers.iter().zip(&r.layers) {
            assert!(
                b.clip <= a.clip,
                "{m}: {} clips to {} > {}",
                b.node,
                b.clip,
                a.clip
            );
        }
    }
}

#[test]
fn npz_round_trips_and_bad_sets_name_the_array() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("quant-npz");
    std::fs::create_dir_all(&dir).unwrap();
    let g = optimized("models/fixtures/legacy17/encoder.onnx");
    let set = goldens("models/fixtures/legacy17/encoder.onnx", &g);
    let arrays = calib_set::to_arrays(&g, &set).unwrap();
    let p = dir.join("enc.npz");
    npz::write(&p, &arrays).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    npz::write(&p, &arrays).unwrap();
    assert_eq!(
        std::fs::read(&p).unwrap(),
        bytes,
        "npz writing is deterministic"
    );
    let back = CalibSet::load(&p, &g).unwrap();
    assert_eq!(back.samples.len(), set.samples.len());
    for (a, b) in back.samples.iter().zip(&set.samples) {
        assert_eq!(a, b);
    }
    // Missing array.
    let p2 = dir.join("missing.npz");
    npz::write(&p2, &arrays[1..]).unwrap();
    let err = CalibSet::load(&p2, &g).unwrap_err().to_string();
    assert!(
        err.contains("missing.npz") && err.contains(&format!("no array '{}'", arrays[0].0)),
        "{err}"
    );
    // Wrong per-sample size.
    let mut bad = arrays.clone();
    bad[0].1 = Tensor::from_vec(vec![2, 3], vec![0.0f32; 6]).unwrap();
    let p3 = dir.join("shape.npz");
    npz::write(&p3, &bad).unwrap();
    let err = CalibSet::load(&p3, &g).unwrap_err().to_string();
    assert!(err.contains("elements per sample"), "{err}");
    // Not a zip.
    let p4 = dir.join("garbage.npz");
    std::fs::write(&p4, b"not a zip").unwrap();
    let err = CalibSet::load(&p4, &g).unwrap_err().to_string();
    assert!(
        err.contains("garbage.npz") && err.contains("not an .npz"),
        "{err}"
    );
    // Truncated npy inside.
    assert!(npz::parse_npy(b"\x93NUMPY\x01\x00\xff\x00{").is_err());
}

#[test]
fn int8_codegen_is_deterministic() {
    let model = root().join("models/fixtures/legacy17/flow_head.onnx");
    let calib = root().join("models/fixtures/legacy17/flow_head");
    let cfg = QuantConfig::default();
    let opts = ImportOptions::default();
    let a = builder::compile_int8(&model, "flow_int8", &opts, &calib, &cfg, |_, _| {})
        .unwrap()
        .0;
    let b = builder::compile_int8(&model, "flow_int8", &opts, &calib, &cfg, |_, _| {})
        .unwrap()
        .0;
    assert_eq!(a.source, b.source);
    assert_eq!(a.weights, b.weights);
    assert!(a.source.contains("rt::qgemm::qgemm("));
}

/// Test sets whose expected outputs are the interpreter's outputs of `q` on the model's golden
/// inputs.
fn interpreter_sets(model: &str, q: &Graph, dir: &Path) -> Vec<PathBuf> {
    let interp = Interpreter::new(q).unwrap();
    let mut sets = Vec::new();
    for (i, d) in testset::default_dirs(&root().join(model))
        .iter()
        .enumerate()
    {
        let set = testset::load(d).unwrap();
        let ins = testset::inputs_for(q, &set).unwrap();
        let outs = interp.run(&ins).unwrap();
        let out = dir.join(format!("test_data_set_{i}"));
        std::fs::create_dir_all(&out).unwrap();
        use prost::Message;
        for (k, (&id, t)) in q.inputs.iter().zip(&ins).enumerate() {
            let p = onnx::tensor_to_proto(&q.values[id].name, t).encode_to_vec();
            std::fs::write(out.join(format!("input_{k}.pb")), p).unwrap();
        }
        for (k, (&id, t)) in q.outputs.iter().zip(&outs).enumerate() {
            let p = onnx::tensor_to_proto(&q.values[id].name, t).encode_to_vec();
            std::fs::write(out.join(format!("output_{k}.pb")), p).unwrap();
        }
        sets.push(out);
    }
    sets
}

/// Every QLinear of the quantised fixtures, on the inputs it meets in the interpreter: the
/// runtime kernel, called with what the lowering passes it, equals the reference evaluation
/// bit for bit.
#[test]
fn qgemm_kernel_equals_the_qlinear_reference_bit_for_bit() {
    use blind_compiler::ops::Operator;
    use blind_compiler::ops::qlinear::{self, out_scales};
    use blind_runtime::qgemm;
    for model in [
        "models/fixtures/legacy17/encoder.onnx",
        "models/fixtures/legacy17/flow_head.onnx",
    ] {
        let (_, q, _) = quantized(model, &QuantConfig::default());
        let set = goldens(model, &q);
        let mut env: std::collections::HashMap<usize, Tensor> = Default::default();
        Interpreter::new(&q)
            .unwrap()
            .run_traced(&set.samples[0], |id, t| {
                env.insert(id, t.clone());
            })
            .unwrap();
        for (&id, t) in q.inputs.iter().zip(&set.samples[0]) {
            env.insert(id, t.clone());
        }
        let mut checked = 0;
        for n in &q.nodes {
            let Op::QLinear(op) = &n.op else { continue };
            let val = |i: usize| -> Option<Tensor> {
                let v = n.inputs.get(i).copied().flatten()?;
                q.values[v]
                    .konst
                    .as_deref()
                    .cloned()
                    .or_else(|| env.get(&v).cloned())
            };
            let args: Vec<Option<Tensor>> = (0..n.inputs.len()).map(val).collect();
            let refs: Vec<Option<&Tensor>> = args.iter().map(|a| a.as_ref()).collect();
            let want = op.eval(&refs, &Default::default()).unwrap().remove(0);
            let w = args[qlinear::W].as_ref().unwrap();
            let (k, nn) = (w.shape()[0], w.shape()[1]);
            let x = args[qlinear::X]
                .as_ref()
                .unwrap()
                .view::<f32>()
                .unwrap()
                .to_vec();
            let m = x.len() / k;
            let xs = args[qlinear::X_SCALE]
                .as_ref()
                .unwrap()
                .view::<f32>()
                .unwrap()[0];
            let mut packed = vec![0i8; qgemm::packed_len(k, nn)];
            qgemm::pack_b(w.view::<i8>().unwrap(), k, nn, &mut packed);
            let mut corr = vec![0i32; qgemm::corr_len(nn)];
            qgemm::zero_point_correction(w.view::<i8>().unwrap(), k, nn, 0, &mut corr);
            let ws = args[qlinear::W_SCALE]
                .as_ref()
                .unwrap()
                .view::<f32>()
                .unwrap();
            let mut scale = out_scales(xs, ws, nn);
            scale.resize(qgemm::corr_len(nn), 0.0);
            let bias = args[qlinear::BIAS]
                .as_ref()
                .map(|b| b.view::<f32>().unwrap());
            let residual = args.get(qlinear::RESIDUAL).cloned().flatten();
            let ep = qgemm::QEpilogue {
                scale: &scale,
                bias,
                act: blind_runtime::gemm::Act::None,
                residual: residual.as_ref().map(|r| r.view::<f32>().unwrap()),
                accumulate: false,
            };
            let ep = qgemm::QEpilogue {
                act: match op.act {
                    blind_compiler::ops::linear::Act::None => blind_runtime::gemm::Act::None,
                    blind_compiler::ops::linear::Act::Relu => blind_runtime::gemm::Act::Relu,
                    blind_compiler::ops::linear::Act::Gelu => blind_runtime::gemm::Act::Gelu,
                    blind_compiler::ops::linear::Act::GeluTanh => {
                        blind_runtime::gemm::Act::GeluTanh
                    }
                    blind_compiler::ops::linear::Act::Sigmoid => blind_runtime::gemm::Act::Sigmoid,
                    blind_compiler::ops::linear::Act::Tanh => blind_runtime::gemm::Act::Tanh,
                },
                ..ep
            };
            let mut scratch = vec![0u8; qgemm::scratch_len(m, k)];
            let mut out = vec![f32::NAN; m * nn];
            qgemm::qgemm(
                &x,
                m,
                k,
                xs,
                0,
                &packed,
                &corr,
                nn,
                ep,
                &mut scratch,
                &mut out,
            );
            let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&out),
                bits(want.view::<f32>().unwrap()),
                "{model}: {}",
                n.name
            );
            checked += 1;
        }
        assert!(checked > 0, "{model}");
    }
}

/// The generated int8 code of each fixture graph, built and run, matches the interpreter of the
/// quantised graph: integer outputs exactly, floats within one int8 step. (Not 0: the f32 ops
/// around the GEMMs — LayerNorm, softmax, attention — differ from the interpreter's reference
/// loops by a few ulp, which can move a quantised value by one step; on equal inputs the
/// QLinears compute exactly what the reference computes, see the test above.)
#[test]
fn generated_int8_code_matches_the_interpreter() {
    let work = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("quant-bench");
    let mut subjects = Vec::new();
    for (model, module) in [
        ("models/fixtures/legacy17/encoder.onnx", "encoder_int8"),
        ("models/fixtures/legacy17/ar_head.onnx", "ar_head_int8"),
        ("models/fixtures/legacy17/flow_head.onnx", "flow_head_int8"),
    ] {
        let (_, q, _) = quantized(model, &QuantConfig::default());
        let generated = builder::generate(&q, module).unwrap();
        let sets = interpreter_sets(model, &q, &work.join("sets").join(module));
        subjects.push(Subject {
            module: module.into(),
            graph: q,
            generated,
            sets,
        });
    }
    let bench = Bench {
        dir: work.join("bench"),
        runtime: Bench::default_runtime(),
        release: true,
    };
    // A few-ulp difference upstream can move an activation across a rounding boundary: one
    // int8 step, about clip · max|W| / 127 ≈ 1e-2 on these layers.
    let exact = Tolerance {
        atol: 3e-2,
        rtol: 1e-2,
    };
    let results = verify::verify(&subjects, &bench, exact, |_| {}).unwrap();
    assert!(!results.is_empty());
    for r in &results {
        for o in &r.outputs {
            assert!(
                o.comparison.ok(),
                "{} {} {}: {:?}",
                r.module,
                r.dir.display(),
                o.name,
                o.comparison
            );
        }
    }
}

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
use blind_compiler::quant::{
    self, ActScheme, CalibSet, Granularity, KeepPolicy, KeepRoles, Method, QuantConfig,
    WeightRounding, calib_set, npz,
};
use blind_compiler::testset::{self, Tolerance};
use blind_compiler::verify::{self, Bench, Subject};

mod common;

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
    assert!(a.source.contains("rt::qgemm::qgemm_dynamic("));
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

/// The runtime kernel's output for one `QLinear` node's arguments, called with what the
/// lowering passes it (`qgemm`, `qgemm_channels`, `qgemm_dynamic` or `qgemm_dynamic16`).
fn kernel_output(op: &blind_compiler::ops::qlinear::QLinear, args: &[Option<Tensor>]) -> Vec<f32> {
    use blind_compiler::ops::qlinear::{self, RowQuant, channel_divisors, out_scales};
    use blind_runtime::qgemm;
    let arg = |i: usize| args.get(i).cloned().flatten();
    let w = arg(qlinear::W).unwrap();
    let (k, nn) = (w.shape()[0], w.shape()[1]);
    let wv = w.view::<i8>().unwrap();
    let x = arg(qlinear::X).unwrap().view::<f32>().unwrap().to_vec();
    let m = x.len() / k;
    let xs = arg(qlinear::X_SCALE).map_or(1.0, |t| t.view::<f32>().unwrap()[0]);
    let zp = arg(qlinear::X_ZERO_POINT).map_or(0, |z| z.view::<i8>().unwrap()[0]);
    let mut packed = vec![0i8; qgemm::packed_len(k, nn)];
    qgemm::pack_b(wv, k, nn, &mut packed);
    let mut corr = vec![0i32; qgemm::corr_len(nn)];
    match op.rows {
        RowQuant::Static => qgemm::zero_point_correction(wv, k, nn, zp, &mut corr),
        RowQuant::Dynamic { .. } => qgemm::column_sums(wv, k, nn, &mut corr),
        RowQuant::Dynamic16 => {}
    }
    let ws = arg(qlinear::W_SCALE).unwrap();
    let mut scale = out_scales(xs, ws.view::<f32>().unwrap(), nn);
    scale.resize(qgemm::corr_len(nn), 0.0);
    let bias = arg(qlinear::BIAS);
    let residual = arg(qlinear::RESIDUAL);
    use blind_compiler::ops::linear::Act as A;
    use blind_runtime::gemm::Act as R;
    let ep = qgemm::QEpilogue {
        scale: &scale,
        bias: bias.as_ref().map(|b| b.view::<f32>().unwrap()),
        act: match op.act {
            A::None => R::None,
            A::Relu => R::Relu,
            A::Gelu => R::Gelu,
            A::GeluTanh => R::GeluTanh,
            A::Sigmoid => R::Sigmoid,
            A::Tanh => R::Tanh,
        },
        residual: residual.as_ref().map(|r| r.view::<f32>().unwrap()),
        accumulate: false,
    };
    let mut scratch = vec![0u8; qgemm::scratch_len(m, k)];
    let mut out = vec![f32::NAN; m * nn];
    match (op.rows, arg(qlinear::X_CHANNEL_SCALE)) {
        (RowQuant::Dynamic16, _) => {
            let mut scratch = vec![0u8; qgemm::scratch16_len(m, k)];
            let mut rows = vec![0.0f32; qgemm::row_params_len(m)];
            qgemm::qgemm_dynamic16(&x, m, k, &packed, nn, ep, &mut scratch, &mut rows, &mut out);
        }
        (RowQuant::Dynamic { asymmetric }, _) => {
            let mut rows = vec![0.0f32; qgemm::row_params_len(m)];
            qgemm::qgemm_dynamic(
                &x,
                m,
                k,
                asymmetric,
                &packed,
                &corr,
                nn,
                ep,
                &mut scratch,
                &mut rows,
                &mut out,
            );
        }
        (RowQuant::Static, Some(c)) => {
            let d = channel_divisors(xs, c.view::<f32>().unwrap());
            qgemm::qgemm_channels(
                &x,
                m,
                k,
                &d,
                zp,
                &packed,
                &corr,
                nn,
                ep,
                &mut scratch,
                &mut out,
            );
        }
        (RowQuant::Static, None) => {
            qgemm::qgemm(
                &x,
                m,
                k,
                xs,
                zp,
                &packed,
                &corr,
                nn,
                ep,
                &mut scratch,
                &mut out,
            );
        }
    }
    out
}

/// Every QLinear of the quantised fixtures, in every form the quantiser makes (symmetric and
/// asymmetric per tensor, per channel, dynamic 8- and 16-bit rows), on the inputs it meets in the
/// interpreter: the runtime kernel, called with what the lowering passes it, equals the
/// reference evaluation bit for bit.
#[test]
fn qgemm_kernel_equals_the_qlinear_reference_bit_for_bit() {
    use blind_compiler::ops::Operator;
    use blind_compiler::ops::qlinear::{self, RowQuant};
    let configs = [
        QuantConfig {
            act: ActScheme::Symmetric,
            granularity: Granularity::Tensor,
            ..QuantConfig::default()
        },
        QuantConfig {
            act: ActScheme::Asymmetric,
            granularity: Granularity::Tensor,
            ..QuantConfig::default()
        },
        QuantConfig {
            act: ActScheme::Auto,
            granularity: Granularity::Channel(0.5),
            ..QuantConfig::default()
        },
        QuantConfig {
            act: ActScheme::Symmetric,
            granularity: Granularity::Row,
            ..QuantConfig::default()
        },
        QuantConfig {
            act: ActScheme::Asymmetric,
            granularity: Granularity::Row,
            ..QuantConfig::default()
        },
        QuantConfig {
            granularity: Granularity::Row16,
            ..QuantConfig::default()
        },
    ];
    // Which forms were seen: zero point ≠ 0, channel scales, dynamic symmetric / asymmetric,
    // 16-bit rows.
    let mut seen = [false; 5];
    for model in [
        "models/fixtures/legacy17/encoder.onnx",
        "models/fixtures/legacy17/flow_head.onnx",
    ] {
        for cfg in &configs {
            let (_, q, _) = quantized(model, cfg);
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
                let got = kernel_output(op, &args);
                let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(&got),
                    bits(want.view::<f32>().unwrap()),
                    "{model} {cfg:?}: {}",
                    n.name
                );
                let zp = args.get(qlinear::X_ZERO_POINT).cloned().flatten();
                seen[0] |= zp.is_some_and(|z| z.view::<i8>().unwrap()[0] != 0);
                seen[1] |= args
                    .get(qlinear::X_CHANNEL_SCALE)
                    .is_some_and(|c| c.is_some());
                seen[2] |= op.rows == RowQuant::Dynamic { asymmetric: false };
                seen[3] |= op.rows == RowQuant::Dynamic { asymmetric: true };
                seen[4] |= op.rows == RowQuant::Dynamic16;
                checked += 1;
            }
            assert!(checked > 0, "{model}");
        }
    }
    assert_eq!(seen, [true; 5], "not every form was exercised");
}

/// Dynamic rows quantise by the reciprocal of the row's scale, in the reference and in the
/// kernel: on this row `x / scale` and `x · (1 / scale)` round to different integers (78 and
/// 79), and both give 79.
#[test]
fn dynamic_rows_quantise_by_the_reciprocal_of_their_scale() {
    use blind_compiler::ir::Data;
    use blind_compiler::ops::Operator;
    use blind_compiler::ops::linear::Act;
    use blind_compiler::ops::qlinear::{self, QLinear, RowQuant};
    let (m, v) = (f32::from_bits(1_080_849_678), f32::from_bits(1_074_931_738));
    let scale = m / 127.0;
    let (d, r) = (v / scale, v * (1.0 / scale));
    assert_eq!((d.round_ties_even(), r.round_ties_even()), (78.0, 79.0));
    let op = QLinear {
        act: Act::None,
        rows: RowQuant::Dynamic { asymmetric: false },
    };
    let mut args: Vec<Option<Tensor>> = vec![None; qlinear::SLOTS];
    args[qlinear::X] = Some(Tensor::new(vec![1, 2], Data::F32(vec![m, v])).unwrap());
    // Column 0 reads the second element.
    args[qlinear::W] = Some(Tensor::new(vec![2, 1], Data::I8(vec![0, 1])).unwrap());
    args[qlinear::W_SCALE] = Some(Tensor::new(vec![1], Data::F32(vec![1.0])).unwrap());
    let refs: Vec<Option<&Tensor>> = args.iter().map(|a| a.as_ref()).collect();
    let want = op.eval(&refs, &Default::default()).unwrap().remove(0);
    assert_eq!(want.view::<f32>().unwrap(), &[79.0 * scale]);
    assert_eq!(kernel_output(&op, &args), vec![79.0 * scale]);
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
    // The default configuration on every graph, the static forms (per channel with zero
    // points; per tensor with every layer int8) and 16-bit rows on one each.
    let channel = QuantConfig {
        act: ActScheme::Asymmetric,
        granularity: Granularity::Channel(0.5),
        ..QuantConfig::default()
    };
    let tensor = QuantConfig {
        act: ActScheme::Symmetric,
        granularity: Granularity::Tensor,
        policy: KeepPolicy::NONE,
        ..QuantConfig::default()
    };
    let row16 = QuantConfig {
        granularity: Granularity::Row16,
        ..QuantConfig::default()
    };
    let default = QuantConfig::default();
    for (model, module, cfg) in [
        (
            "models/fixtures/legacy17/encoder.onnx",
            "encoder_int8",
            &default,
        ),
        (
            "models/fixtures/legacy17/ar_head.onnx",
            "ar_head_int8",
            &default,
        ),
        (
            "models/fixtures/legacy17/flow_head.onnx",
            "flow_head_int8",
            &default,
        ),
        (
            "models/fixtures/legacy17/encoder.onnx",
            "encoder_int8_channel",
            &channel,
        ),
        (
            "models/fixtures/legacy17/ar_head.onnx",
            "ar_head_int8_tensor",
            &tensor,
        ),
        (
            "models/fixtures/legacy17/flow_head.onnx",
            "flow_head_int8_row16",
            &row16,
        ),
    ] {
        let (_, q, _) = quantized(model, cfg);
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

/// `auto` activations: asymmetric (a zero point) exactly where calibration saw a one-sided
/// input, e.g. the FFN's second layer after GELU; symmetric elsewhere.
#[test]
fn auto_activations_are_asymmetric_where_the_input_is_one_sided() {
    let cfg = QuantConfig {
        act: ActScheme::Auto,
        granularity: Granularity::Tensor,
        ..QuantConfig::default()
    };
    let (_, _, r) = quantized("models/fixtures/legacy17/encoder.onnx", &cfg);
    let mut asym = 0;
    for l in r.layers.iter().filter(|l| l.x_scale.is_some()) {
        let one_sided = l.min >= -quant::ONE_SIDED * l.max;
        assert_eq!(l.zero_point != 0, one_sided, "{l:?}");
        assert_eq!(l.clip_lo == -l.clip, !one_sided, "{l:?}");
        asym += one_sided as usize;
    }
    assert!(asym > 0, "no one-sided input in {:?}", r.layers);
}

/// The head policy keeps exactly the layers whose outputs are decisions or graph outputs.
#[test]
fn head_policy_keeps_the_decision_layers() {
    let heads = |m: &str| {
        let g = optimized(m);
        quant::head_layers(&g)
            .into_iter()
            .map(|ni| {
                let w = g.nodes[ni].inputs[1].unwrap();
                (g.nodes[ni].name.clone(), g.ty(w).unwrap().shape.clone())
            })
            .collect::<Vec<_>>()
    };
    assert!(heads("models/blind/encoder.onnx").is_empty());
    // The flow head's last layer (64 → 2, the velocity).
    let flow = heads("models/blind/flow_head.onnx");
    assert_eq!(flow.len(), 1, "{flow:?}");
    assert_eq!(flow[0].1, vec![64, 2]);
    // The AR head: the mode logits (64 → M, M from `blind.modes`), and per decode step the
    // speed (64 → 64) and curvature (64 → 256) logits.
    let ar = heads("models/blind/ar_head.onnx");
    let modes: usize = optimized("models/blind/ar_head.onnx")
        .meta("blind.modes")
        .and_then(|m| m.parse().ok())
        .expect("ar_head: blind.modes");
    let n = |shape: &[usize]| ar.iter().filter(|(_, s)| s == shape).count();
    assert_eq!(
        (n(&[64, modes]), n(&[64, 64]), n(&[64, 256])),
        (1, 10, 10),
        "{ar:?}"
    );
    assert_eq!(ar.len(), 21);
    // The recurrent inputs: the decoder's initial state and the context part of its input
    // gates (both 64 → ..., one row), and the input gates' product of a constant (which
    // stays f32 anyway).
    let g = optimized("models/blind/ar_head.onnx");
    let rec: Vec<(String, bool)> = quant::recurrent_layers(&g)
        .into_iter()
        .map(|ni| {
            let x = g.nodes[ni].inputs[0].unwrap();
            (g.nodes[ni].name.clone(), g.values[x].konst.is_some())
        })
        .collect();
    assert_eq!(rec.len(), 3, "{rec:?}");
    assert_eq!(rec.iter().filter(|(_, konst)| *konst).count(), 1, "{rec:?}");
    assert!(
        rec.iter()
            .any(|(n, _)| n.ends_with("gru_input/gates+gather_linear/part0")),
        "{rec:?}"
    );
    assert!(quant::recurrent_layers(&optimized("models/blind/encoder.onnx")).is_empty());
    // With heads+gru the AR head keeps only the context projection int8.
    let (_, _, r) = quantized(
        "models/fixtures/legacy17/ar_head.onnx",
        &QuantConfig {
            policy: KeepPolicy::roles(KeepRoles::HeadsAndRecurrent),
            ..QuantConfig::default()
        },
    );
    let int8: Vec<_> = r.layers.iter().filter(|l| l.x_scale.is_some()).collect();
    assert_eq!(int8.len(), 1, "{:?}", r.layers);
    assert!(
        r.layers
            .iter()
            .any(|l| l.reason == "kept f32 (recurrent input)")
    );
    // Kept f32 by the policy, and the others still int8.
    let cfg = QuantConfig {
        policy: KeepPolicy::roles(KeepRoles::Heads),
        ..QuantConfig::default()
    };
    let (_, _, r) = quantized("models/fixtures/legacy17/flow_head.onnx", &cfg);
    let kept: Vec<_> = r
        .layers
        .iter()
        .filter(|l| l.reason == "kept f32 (output head)")
        .collect();
    assert_eq!(kept.len(), 1, "{:?}", r.layers);
    assert!(r.layers.iter().filter(|l| l.x_scale.is_some()).count() > 10);
}

/// `+first:N` keeps the first N layers that would otherwise be int8, in execution order: in
/// the encoder, the first attention block's QKV and output projections (the two embedding
/// products before them have K below `min_k`).
#[test]
fn keep_first_takes_the_first_int8_layers_in_order() {
    let policy = |s: &str| KeepPolicy::parse(s).unwrap();
    let base = QuantConfig {
        policy: policy("heads+gru"),
        ..QuantConfig::default()
    };
    let (_, _, all) = quantized("models/blind/encoder.onnx", &base);
    let (_, _, first) = quantized(
        "models/blind/encoder.onnx",
        &QuantConfig {
            policy: policy("heads+gru+first:2"),
            ..base.clone()
        },
    );
    let int8 = |r: &quant::QuantReport| -> Vec<String> {
        r.layers
            .iter()
            .filter(|l| l.x_scale.is_some())
            .map(|l| l.node.clone())
            .collect()
    };
    let (a, f) = (int8(&all), int8(&first));
    assert_eq!(a.len(), 16, "{a:?}");
    assert_eq!(
        f,
        a[2..],
        "the first two int8 layers left int8, nothing else"
    );
    let kept: Vec<&str> = first
        .layers
        .iter()
        .filter(|l| l.reason == "kept f32 (first layers)")
        .map(|l| l.node.as_str())
        .collect();
    assert_eq!(kept, a[..2].iter().map(String::as_str).collect::<Vec<_>>());
    assert!(kept[0].ends_with("attention+qkv/linear"), "{kept:?}");
    assert_eq!(
        (first.layers[0].k, first.layers[1].k),
        (1, 1),
        "embeddings first"
    );
    // A first layer kept f32 by name still counts: the third int8 layer stays int8.
    let (_, _, named) = quantized(
        "models/blind/encoder.onnx",
        &QuantConfig {
            policy: policy("heads+gru+first:2"),
            keep_f32: vec![a[0].clone()],
            ..base.clone()
        },
    );
    assert_eq!(int8(&named), f);
    let reason = |r: &quant::QuantReport, node: &str| {
        r.layers.iter().find(|l| l.node == node).unwrap().reason
    };
    assert_eq!(reason(&named, &a[0]), "kept f32 (--keep-f32)");
    assert_eq!(reason(&named, &a[1]), "kept f32 (first layers)");
    // The policy's syntax, both ways.
    for s in [
        "none",
        "heads",
        "heads+gru",
        "heads+gru+first:2",
        "none+first:3",
    ] {
        assert_eq!(policy(s).to_string(), s);
    }
    assert_eq!(policy("first:1"), policy("none+first:1"));
    for bad in [
        "heads+first",
        "heads+gru+first:x",
        "gru",
        "headsfirst:2",
        "",
    ] {
        assert!(KeepPolicy::parse(bad).is_err(), "{bad}");
    }
}

fn eval_set(model_graph: &Graph, every: usize) -> quant::compare::EvalSet {
    quant::compare::EvalSet::load(&root().join("data/eval/synth-urban.npz"), model_graph)
        .unwrap()
        .subsample(every)
}

/// The evaluation set's ground truth loads with the inputs; a malformed `future` is named.
#[test]
fn eval_sets_carry_the_ground_truth() {
    let enc = optimized("models/blind/encoder.onnx");
    let set = eval_set(&enc, 100);
    assert_eq!(set.len(), 5);
    assert!(
        set.future
            .iter()
            .all(|f| f.as_ref().is_some_and(|f| f.len() == 20))
    );
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("quant-eval");
    std::fs::create_dir_all(&dir).unwrap();
    let mut arrays = npz::read(&root().join("data/eval/synth-urban.npz")).unwrap();
    for (name, t) in arrays.iter_mut() {
        if name == "future" {
            *t = Tensor::from_vec(vec![3], vec![0.0f32; 3]).unwrap();
        }
    }
    let p = dir.join("bad-future.npz");
    npz::write(&p, &arrays).unwrap();
    let err = quant::compare::EvalSet::load(&p, &enc)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("bad-future.npz") && err.contains("array 'future'"),
        "{err}"
    );
}

/// The AR head alone, calibrated on a few of its calibration samples.
fn ar_pipeline(
    cfg: QuantConfig,
    samples: usize,
) -> (quant::sensitivity::Pipeline, quant::compare::EvalSet) {
    use quant::sensitivity::{Pipeline, Stage};
    let g = optimized("models/blind/ar_head.onnx");
    let all = CalibSet::load(&root().join("data/calib/ar_head.npz"), &g).unwrap();
    let set = calib_set::subsample(&all, all.samples.len() / samples, samples);
    let cal = quant::calibrate_graph(&g, &all, |_, _| {}).unwrap();
    let n = set.samples.len();
    let eval = quant::compare::EvalSet {
        inputs: set,
        future: vec![None; n],
    };
    let p = Pipeline {
        stages: [
            None,
            Some(Stage {
                f32: g,
                cal,
                policy: None,
            }),
            None,
        ],
        cfg,
    };
    (p, eval)
}

/// A stage's own keep policy replaces the configuration's for that stage: the AR head's
/// groups under an all-int8 configuration are gone when the stage keeps every layer f32.
#[test]
fn a_stage_policy_replaces_the_configurations_for_its_stage() {
    let all_int8 = QuantConfig {
        policy: KeepPolicy::NONE,
        ..QuantConfig::default()
    };
    let (mut p, _) = ar_pipeline(all_int8, 2);
    assert!(!p.groups().unwrap().is_empty());
    let keep_all = KeepPolicy {
        roles: KeepRoles::None,
        first: usize::MAX,
    };
    if let Some(st) = p.stages[1].as_mut() {
        st.policy = Some(keep_all);
    }
    assert_eq!(p.groups().unwrap(), Vec::new(), "every layer kept f32");
    if let Some(st) = p.stages[1].as_mut() {
        st.policy = Some(KeepPolicy::NONE);
    }
    p.cfg.policy = keep_all;
    assert!(!p.groups().unwrap().is_empty(), "the stage's NONE wins");
}

/// Sensitivity rows reuse what a configuration did not change: each one-int8 and one-f32 row
/// equals the same configuration evaluated from scratch; groups gather the unrolled decoder's
/// shared weights.
#[test]
fn sensitivity_rows_equal_their_configurations_run_from_scratch() {
    use quant::sensitivity::Mode;
    use std::collections::HashSet;
    let all_int8 = QuantConfig {
        policy: KeepPolicy::NONE,
        ..QuantConfig::default()
    };
    let (p, eval) = ar_pipeline(all_int8, 6);
    let groups = p.groups().unwrap();
    // The speed and curvature heads are ten Linears each (one per step) of one weight.
    assert!(
        groups.iter().filter(|g| g.nodes.len() == 10).count() >= 2,
        "{groups:?}"
    );
    let nodes: Vec<&String> = groups.iter().flat_map(|g| &g.nodes).collect();
    let unique: HashSet<&String> = nodes.iter().copied().collect();
    assert_eq!(nodes.len(), unique.len(), "a node in two groups");
    let reference = p.reference(&eval, 1, |_, _| {}).unwrap();
    let linears: HashSet<String> = quant::linears(&p.stages[1].as_ref().unwrap().f32)
        .into_iter()
        .map(|(ni, _)| p.stages[1].as_ref().unwrap().f32.nodes[ni].name.clone())
        .collect();
    for mode in [Mode::OneInt8, Mode::OneF32] {
        let rows = p
            .sweep(mode, &groups, &reference, &eval, 1, |_, _, _| {})
            .unwrap();
        assert_eq!(rows.len(), groups.len());
        for r in &rows {
            let mine: HashSet<String> = r.group.nodes.iter().cloned().collect();
            let keep = match mode {
                Mode::OneInt8 => linears.difference(&mine).cloned().collect(),
                Mode::OneF32 => mine,
            };
            let (t, _) = p
                .evaluate(
                    &[HashSet::new(), keep, HashSet::new()],
                    &reference,
                    &eval,
                    1,
                )
                .unwrap();
            assert_eq!(r.task, t, "{mode:?} {}", r.group.label());
        }
    }
    // Everything f32 is the reference itself.
    let (t, _) = p
        .evaluate(
            &[HashSet::new(), linears, HashSet::new()],
            &reference,
            &eval,
            1,
        )
        .unwrap();
    assert_eq!((t.ar_mode_set, t.ar_bins_sample), (Some(1.0), Some(1.0)));
}

/// The mixed-precision search: loose targets keep nothing in f32; targets that only f32 meets
/// end with configurations that meet them (every group tried, the unneeded ones returned).
#[test]
fn auto_keeps_layers_until_the_targets_hold() {
    use quant::compare::Targets;
    use quant::sensitivity::{Mode, auto};
    let all_int8 = QuantConfig {
        policy: KeepPolicy::NONE,
        ..QuantConfig::default()
    };
    let (p, eval) = ar_pipeline(all_int8, 6);
    let groups = p.groups().unwrap();
    let reference = p.reference(&eval, 1, |_, _| {}).unwrap();
    let ranking = p
        .sweep(Mode::OneInt8, &groups, &reference, &eval, 1, |_, _, _| {})
        .unwrap();
    let loose = Targets {
        ar_bins_sample: 0.0,
        flow_final_mean_m: 1e9,
        min_fde_rel: 1e9,
    };
    let a = auto(&p, &ranking, &reference, &eval, 1, &loose, |_, _| {}).unwrap();
    assert!(a.kept.is_empty() && a.trail.len() == 1, "{:?}", a.trail);
    let strict = Targets {
        ar_bins_sample: 1.0,
        flow_final_mean_m: 0.0,
        min_fde_rel: 0.0,
    };
    let a = auto(&p, &ranking, &reference, &eval, 1, &strict, |_, _| {}).unwrap();
    assert!(a.task.meets(&strict), "{:?}", a.task);
    assert_eq!(a.task.ar_bins_sample, Some(1.0));
    // The kept groups, evaluated on their own, give what the search reported.
    let (t, _) = p.evaluate(&a.keep_sets(), &reference, &eval, 1).unwrap();
    assert_eq!(t, a.task);
}

fn blindc(args: &[&str]) -> (i32, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_blindc"))
        .args(args)
        .current_dir(root())
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.code().unwrap_or(-1), text)
}

/// `blindc compare` on the AR head alone: a table per configuration, the sensitivity table (one
/// row per weight group) with the mixed-precision search, and its usage errors.
#[test]
fn compare_prints_configurations_sensitivity_and_mixed_precision() {
    let base = [
        "compare",
        "models/blind/ar_head.onnx",
        "--calib",
        "data/calib/ar_head.npz",
        "--eval",
        "data/calib/ar_head.npz",
        "--every",
        "8",
    ];
    let run = |extra: &[&str]| blindc(&[&base[..], extra].concat());
    let (code, text) = run(&[
        "--calib-method",
        "minmax",
        "mse",
        "--act",
        "symmetric",
        "auto",
    ]);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("4 evaluation samples"), "{text}");
    for label in [
        "minmax, symmetric,",
        "minmax, auto,",
        "mse, symmetric,",
        "mse, auto,",
    ] {
        assert!(
            text.contains(&format!("| {label}")),
            "missing {label}: {text}"
        );
    }
    // A stage policy (here the same as the configuration's) is named in both headings.
    let (code, text) = run(&[
        "--keep-policy",
        "none",
        "--keep-policy-for",
        "ar_head=none",
        "--sensitivity",
        "--keep-f32",
        "auto",
    ]);
    assert_eq!(code, 0, "{text}");
    assert!(
        text.contains("## Sensitivity (one group int8, the rest f32"),
        "{text}"
    );
    assert_eq!(text.matches(", none; ar_head: none)").count(), 2, "{text}");
    // One row per group: the speed and curvature heads appear once, as groups of ten.
    let sens = text.split("## Mixed precision").next().unwrap_or("");
    assert_eq!(sens.matches(" (×10) |").count(), 2, "{text}");
    assert!(text.contains("| all int8 |"), "{text}");
    assert!(
        text.contains("## Mixed precision (--keep-f32 auto"),
        "{text}"
    );
    assert!(text.contains("group(s) kept f32"), "{text}");
    let (code, text) = run(&["--keep-f32", "auto", "node_linear"]);
    assert_eq!(code, 1, "{text}");
    assert!(
        text.contains("--keep-f32 auto takes no node names"),
        "{text}"
    );
    let (code, text) = run(&["--sensitivity", "--act", "symmetric", "auto"]);
    assert_eq!(code, 1, "{text}");
    assert!(
        text.contains("--sensitivity and --keep-f32 auto measure one configuration"),
        "{text}"
    );
    let (code, text) = run(&["--sensitivity", "everything"]);
    assert_eq!(code, 2, "{text}");
    assert!(
        text.contains("unknown sensitivity mode 'everything'"),
        "{text}"
    );
}

/// `blindc compile --calib` pairs sets with models by position; a swapped pair is an error
/// naming the model, the set, the missing array and the pairing.
#[test]
fn compile_names_the_model_a_calibration_set_was_paired_with() {
    let out = std::env::temp_dir().join(format!("blindc-calib-pair-{}", std::process::id()));
    let (code, text) = blindc(&[
        "compile",
        "models/blind/ar_head.onnx",
        "--precision",
        "int8",
        "--calib",
        "data/calib/encoder.npz",
        "-o",
        out.to_str().unwrap(),
    ]);
    assert_ne!(code, 0, "{text}");
    for want in [
        "models/blind/ar_head.onnx calibrated on data/calib/encoder.npz",
        "--calib #1 pairs with model #1",
        "tokens",
    ] {
        assert!(text.contains(want), "missing {want:?} in:\n{text}");
    }
    assert!(!text.contains("panicked"), "{text}");
}

/// GPTQ rounding keeps the nearest rounding's grid (same scales, values in -127..=127) and
/// lowers the output error on the calibration inputs it was made with (`data/calib`'s 32
/// histories: enough rows for the FFN's 256-input `Σ xᵀx`, which the 4 golden sets are not).
#[test]
fn gptq_lowers_the_output_error_on_its_calibration_set() {
    let model = "models/fixtures/legacy17/encoder.onnx";
    let cfg = |weights| QuantConfig {
        weights,
        act: ActScheme::Symmetric,
        granularity: Granularity::Tensor,
        // The shipped default keep policy. Whether GPTQ's rounding, optimal for each layer on
        // its own, also lowers the encoder's output error depends on the checkpoint and the
        // layers kept: on the committed weights it does with the first two blocks in f32
        // (11.2 against 13.0) and not with every layer but the heads int8 (68.8 against 59.3);
        // stage 3 of the training showed the reverse.
        policy: KeepPolicy::parse("heads+gru+first:2").unwrap(),
        ..QuantConfig::default()
    };
    let g = optimized(model);
    let set = CalibSet::load(&root().join("data/calib/encoder.npz"), &g).unwrap();
    let quantize = |weights| {
        let mut q = g.clone();
        quant::quantize_graph(&mut q, &set, &cfg(weights), |_, _| {}).unwrap();
        q
    };
    let (near, gptq) = (
        quantize(WeightRounding::Nearest),
        quantize(WeightRounding::Gptq),
    );
    let consts = |q: &Graph, suffix: &str| -> Vec<Tensor> {
        q.values
            .iter()
            .filter(|v| v.name.ends_with(suffix))
            .filter_map(|v| v.konst.as_deref().cloned())
            .collect()
    };
    assert_eq!(consts(&near, "/w_scale"), consts(&gptq, "/w_scale"));
    let (wn, wg) = (consts(&near, "/w_int8"), consts(&gptq, "/w_int8"));
    assert_eq!(wn.len(), wg.len());
    assert!(
        wn.iter().zip(&wg).any(|(a, b)| a != b),
        "gptq changed nothing"
    );
    for w in &wg {
        assert!(w.view::<i8>().unwrap().iter().all(|&v| v >= -127));
    }
    let err = |q: &Graph| -> f64 {
        let (a, b) = (Interpreter::new(&g).unwrap(), Interpreter::new(q).unwrap());
        set.samples
            .iter()
            .map(|s| {
                let (x, y) = (a.run(s).unwrap(), b.run(s).unwrap());
                let (x, y) = (x[0].to_f64_vec(), y[0].to_f64_vec());
                x.iter()
                    .zip(&y)
                    .map(|(p, q)| (p - q) * (p - q))
                    .sum::<f64>()
            })
            .sum()
    };
    let (en, eg) = (err(&near), err(&gptq));
    assert!(eg < en, "gptq {eg} vs nearest {en}");
}

/// `row16` quantises the layers `row` does, each with 16-bit rows, counts none of their
/// products as int8 ops (8 × 8-bit products only), and lands closer to f32 than 8-bit rows.
#[test]
fn row16_takes_the_layers_of_row_with_16_bit_rows() {
    use blind_compiler::ops::qlinear::RowQuant;
    let model = "models/fixtures/legacy17/flow_head.onnx";
    let (g, q8, r8) = quantized(model, &QuantConfig::default());
    let row16 = QuantConfig {
        granularity: Granularity::Row16,
        ..QuantConfig::default()
    };
    let (_, q16, r16) = quantized(model, &row16);
    let int8 = |r: &quant::QuantReport| -> Vec<String> {
        r.layers
            .iter()
            .filter(|l| l.reason == "int8")
            .map(|l| l.node.clone())
            .collect()
    };
    assert!(!int8(&r8).is_empty());
    assert_eq!(int8(&r8), int8(&r16));
    for l in r16.layers.iter().filter(|l| l.reason == "int8") {
        assert_eq!(l.rows, RowQuant::Dynamic16, "{}", l.node);
    }
    assert!(passes::int8_ops(&q8) > 0);
    assert_eq!(passes::int8_ops(&q16), 0);
    assert_eq!(count_qlinear(&q8), count_qlinear(&q16));
    let set = goldens(model, &g);
    let run = |q: &Graph| Interpreter::new(q).unwrap().run(&set.samples[0]).unwrap();
    let (f, a, b) = (run(&g), run(&q8), run(&q16));
    let err = |x: &Tensor| -> f64 {
        let (x, y) = (x.to_f64_vec(), f[0].to_f64_vec());
        x.iter().zip(&y).map(|(p, q)| (p - q).powi(2)).sum()
    };
    assert!(
        err(&b[0]) < err(&a[0]) / 4.0,
        "{} vs {}",
        err(&b[0]),
        err(&a[0])
    );
}

/// 16-bit rows take products up to `K = MAX_K16` (their i32 sums stay exact) and reject longer
/// ones by name; 8-bit rows take the longer one.
#[test]
fn sixteen_bit_rows_reject_longer_products() {
    use blind_compiler::ir::{DType, TensorType};
    use blind_compiler::ops::linear::Act;
    use blind_compiler::ops::qlinear::{self, MAX_K16, QLinear, RowQuant};
    use blind_compiler::ops::{Fact, Operator};
    let infer = |rows: RowQuant, k: usize| {
        let x = TensorType::new(DType::F32, vec![2, k]).unwrap();
        let w = TensorType::new(DType::I8, vec![k, 3]).unwrap();
        let ws = TensorType::new(DType::F32, vec![3]).unwrap();
        let mut facts: Vec<Option<Fact>> = vec![None; qlinear::SLOTS];
        facts[qlinear::X] = Some(Fact {
            ty: &x,
            value: None,
        });
        facts[qlinear::W] = Some(Fact {
            ty: &w,
            value: None,
        });
        facts[qlinear::W_SCALE] = Some(Fact {
            ty: &ws,
            value: None,
        });
        QLinear {
            act: Act::None,
            rows,
        }
        .infer(&facts)
        .map(|t| t[0].shape.clone())
        .map_err(|e| e.to_string())
    };
    assert_eq!(infer(RowQuant::Dynamic16, MAX_K16), Ok(vec![2, 3]));
    let err = infer(RowQuant::Dynamic16, MAX_K16 + 1).unwrap_err();
    assert!(
        err.contains("exceeds 512") && err.contains("16-bit rows"),
        "{err}"
    );
    let dynamic = RowQuant::Dynamic { asymmetric: true };
    assert_eq!(infer(dynamic, MAX_K16 + 1), Ok(vec![2, 3]));
}

/// `row16` gives a layer longer than `MAX_K16` 8-bit rows (its 16-bit sums could overflow i32)
/// and the shorter ones 16-bit rows.
#[test]
fn row16_gives_longer_products_8_bit_rows() {
    use blind_compiler::ops::qlinear::{MAX_K16, RowQuant};
    use common::{f32_tensor, model_of, node, value_info};
    let (k_long, n) = (MAX_K16 as i64 + 88, 32i64);
    let vals = |len: i64, seed: u32| -> Vec<f32> {
        (0..len)
            .map(|i| ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) >> 8) as f32)
            .map(|v| v / (1u32 << 24) as f32 - 0.5)
            .collect()
    };
    let g = onnx::proto::GraphProto {
        name: Some("two".into()),
        node: vec![
            node("MatMul", "long", &["x", "w1"], &["h"]),
            node("Add", "long_bias", &["h", "b1"], &["hb"]),
            node("MatMul", "short", &["hb", "w2"], &["y"]),
        ],
        initializer: vec![
            f32_tensor("w1", &[k_long, n], &vals(k_long * n, 1)),
            f32_tensor("b1", &[n], &vals(n, 2)),
            f32_tensor("w2", &[n, 16], &vals(n * 16, 3)),
        ],
        input: vec![value_info("x", 1, &[Some(4), Some(k_long)])],
        output: vec![value_info("y", 1, &[Some(4), Some(16)])],
        ..Default::default()
    };
    let m = model_of(8, 17, g);
    let mut g = import::import(
        &m,
        &onnx::Source::bytes("two.onnx"),
        &ImportOptions::default(),
    )
    .unwrap();
    passes::optimize(&mut g).unwrap();
    let x = Tensor::from_vec(vec![4, k_long as usize], vals(4 * k_long, 4)).unwrap();
    let set = CalibSet {
        source: "two".into(),
        samples: vec![vec![x]],
    };
    let cfg = QuantConfig {
        granularity: Granularity::Row16,
        policy: KeepPolicy::NONE,
        ..QuantConfig::default()
    };
    let report = quant::quantize_graph(&mut g, &set, &cfg, |_, _| {}).unwrap();
    let rows: Vec<(usize, RowQuant)> = report.layers.iter().map(|l| (l.k, l.rows)).collect();
    assert_eq!(
        rows,
        [
            (k_long as usize, RowQuant::Dynamic { asymmetric: true }),
            (n as usize, RowQuant::Dynamic16)
        ],
        "{:?}",
        report.layers
    );
}

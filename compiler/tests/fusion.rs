//! The fusion rewrites on the real models: each rewrite's site count on every shipped model and
//! fixture, and the reference interpreter on the unfused and fused graphs agreeing on seeded
//! random inputs in realistic ranges and on the golden test sets (floats within atol 1e-5 +
//! rtol 1e-4, integer outputs such as the ArgMax / TopK decodes exactly).

use std::path::PathBuf;

use blind_compiler::import;
use blind_compiler::interp::Interpreter;
use blind_compiler::ir::{DType, Graph, Tensor};
use blind_compiler::passes::{self, fuse};
use blind_compiler::testset::{self, Tolerance};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

const ENCODER: &str = "models/blind/encoder.onnx";
const AR_HEAD: &str = "models/blind/ar_head.onnx";
const FLOW_HEAD: &str = "models/blind/flow_head.onnx";
const L17_ENCODER: &str = "models/fixtures/legacy17/encoder.onnx";
const L17_AR_HEAD: &str = "models/fixtures/legacy17/ar_head.onnx";
const L17_FLOW_HEAD: &str = "models/fixtures/legacy17/flow_head.onnx";
const L17_NNGRU: &str = "models/fixtures/legacy17/ar_head_nngru.onnx";
const D23_ENCODER: &str = "models/fixtures/dynamo23/encoder.onnx";
const D23_FLOW_HEAD: &str = "models/fixtures/dynamo23/flow_head.onnx";

const MODELS: [&str; 9] = [
    ENCODER,
    AR_HEAD,
    FLOW_HEAD,
    L17_ENCODER,
    L17_AR_HEAD,
    L17_FLOW_HEAD,
    L17_NNGRU,
    D23_ENCODER,
    D23_FLOW_HEAD,
];

fn simplified(model: &str) -> Graph {
    let mut g = import::load(&root().join(model), &Default::default()).unwrap();
    passes::simplify(&mut g).unwrap();
    g
}

/// splitmix64, for seeded inputs without a dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f64 {
        let (u, v) = (self.unit().max(1e-300), self.unit());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

/// Random inputs in the ranges the models see: speed 0–35 m/s, curvature ±0.2 1/m, indicator
/// 0..2, vehicle type 0..3, tokens and flow states ~N(0,1), flow time in [0,1].
fn random_inputs(g: &Graph, seed: u64) -> Vec<Tensor> {
    let mut rng = Rng(seed);
    g.inputs
        .iter()
        .map(|&i| {
            let v = &g.values[i];
            let ty = v.ty.as_ref().unwrap();
            let n = ty.numel();
            let shape = ty.shape.clone();
            match (v.name.as_str(), ty.dtype) {
                ("indicator", DType::I64) => {
                    Tensor::from_vec(shape, (0..n).map(|_| (rng.next() % 3) as i64).collect())
                }
                ("vehicle_type", DType::I64) => {
                    Tensor::from_vec(shape, (0..n).map(|_| (rng.next() % 4) as i64).collect())
                }
                (name, DType::F32) => {
                    let f = |r: &mut Rng| -> f32 {
                        match name {
                            "speed" => (35.0 * r.unit()) as f32,
                            "curvature" => (0.4 * r.unit() - 0.2) as f32,
                            "t" => r.unit() as f32,
                            _ => r.normal() as f32,
                        }
                    };
                    Tensor::from_vec(shape, (0..n).map(|_| f(&mut rng)).collect())
                }
                (name, dtype) => panic!("no input generator for '{name}' ({dtype})"),
            }
            .unwrap()
        })
        .collect()
}

/// Runs both graphs on `inputs`; asserts every output agrees (atol 1e-5 + rtol 1e-4, integers
/// exactly) and returns the largest absolute float difference.
fn compare(a: &Graph, b: &Graph, inputs: &[Tensor], what: &str) -> f64 {
    let want = Interpreter::new(a).unwrap().run(inputs).unwrap();
    let got = Interpreter::new(b).unwrap().run(inputs).unwrap();
    assert_eq!(want.len(), got.len());
    let tol = Tolerance {
        atol: 1e-5,
        rtol: 1e-4,
    };
    let mut worst = 0.0f64;
    for (k, (w, g)) in want.iter().zip(&got).enumerate() {
        let c = testset::compare(w, g, tol);
        let name = &a.values[a.outputs[k]].name;
        assert!(
            c.ok(),
            "{what}: output '{name}': {} of {} outside (max abs {:e}, exact {})",
            c.mismatches,
            c.numel,
            c.max_abs,
            c.exact
        );
        if !c.exact {
            worst = worst.max(c.max_abs);
        }
    }
    worst
}

/// Runs the rewrite `rewrite` alone on `model`, asserts it rewrote `expected_sites` sites, and
/// compares the unfused and fused graphs on three seeded random inputs and on every golden
/// set. Returns the largest absolute float difference seen.
fn check(model: &str, rewrite: &str, expected_sites: usize) -> f64 {
    let base = simplified(model);
    let r = fuse::REWRITES
        .iter()
        .find(|r| r.name == rewrite)
        .unwrap_or_else(|| panic!("no rewrite '{rewrite}'"));
    let mut fused = base.clone();
    let sites = (r.run)(&mut fused).unwrap();
    assert_eq!(sites, expected_sites, "{model}: sites of '{rewrite}'");
    passes::simplify(&mut fused).unwrap();
    compare_all(model, &base, &fused, rewrite)
}

/// [`check`] for the rewrites that work on the fused graph: the rewrites before `rewrite` (in
/// [`fuse::REWRITES`] order) run first, and the comparison is between that graph and the same
/// graph with `rewrite` applied.
fn check_after_prefix(model: &str, rewrite: &str, expected_sites: usize) -> f64 {
    let mut base = simplified(model);
    let pos = fuse::REWRITES
        .iter()
        .position(|r| r.name == rewrite)
        .unwrap_or_else(|| panic!("no rewrite '{rewrite}'"));
    for r in &fuse::REWRITES[..pos] {
        (r.run)(&mut base).unwrap();
        passes::simplify(&mut base).unwrap();
    }
    let mut fused = base.clone();
    let sites = (fuse::REWRITES[pos].run)(&mut fused).unwrap();
    assert_eq!(sites, expected_sites, "{model}: sites of '{rewrite}'");
    passes::simplify(&mut fused).unwrap();
    compare_all(model, &base, &fused, rewrite)
}

fn compare_all(model: &str, base: &Graph, fused: &Graph, what: &str) -> f64 {
    let mut worst = 0.0f64;
    for seed in [1u64, 2, 3] {
        let inputs = random_inputs(base, seed);
        let w = compare(base, fused, &inputs, &format!("{model} {what} seed {seed}"));
        worst = worst.max(w);
    }
    let dirs = testset::default_dirs(&root().join(model));
    assert!(!dirs.is_empty(), "{model}: no golden sets");
    for dir in dirs {
        let set = testset::load(&dir).unwrap();
        let inputs = testset::inputs_for(base, &set).unwrap();
        let w = compare(base, fused, &inputs, &format!("{} {what}", dir.display()));
        worst = worst.max(w);
    }
    eprintln!("{model}: {what}: max abs difference {worst:.2e}");
    worst
}

/// Sites per model, in [`MODELS`] order.
fn check_all(rewrite: &str, sites: [usize; 9]) {
    for (model, n) in MODELS.iter().zip(sites) {
        check(model, rewrite, n);
    }
}

#[test]
fn layer_norm() {
    // Every exporter here writes LayerNormalization itself (opset >= 17): nothing to fuse;
    // the decomposition is covered by the synthetic tests in passes/fuse/layer_norm.rs.
    check_all("layer_norm", [0; 9]);
}

#[test]
fn gelu() {
    // The legacy exporter decomposes GELU (x · 0.5 · (1 + erf(x / √2))); dynamo writes Gelu.
    check_all("gelu", [0, 0, 0, 4, 1, 2, 1, 0, 0]);
}

#[test]
fn gru_cell() {
    // One GRUCell step per decoded step (10) in both exports of the AR head.
    check_all("gru_cell", [0, 10, 0, 0, 10, 0, 0, 0, 0]);
}

#[test]
fn broadcast() {
    // Flow heads: the 4 cross-attention K/V projections of the expanded tokens, and the 2
    // cross-attentions then read K/V of batch 1. In the opset-23 export the heads' 4-D
    // reshapes and transposes sit between the Expand and the Attention op, which then keeps
    // its broadcast K/V (the projections still run once).
    for (model, n) in MODELS.iter().zip([0, 0, 6, 0, 0, 6, 0, 0, 4]) {
        check_after_prefix(model, "broadcast", n);
    }
}

/// Asserts that `optimize` leaves less than `share` of `model`'s FLOPs after folding.
fn assert_flops_below(model: &str, share: f64) {
    let mut g = import::load(&root().join(model), &Default::default()).unwrap();
    passes::simplify(&mut g).unwrap();
    let before = passes::flops(&g);
    passes::optimize(&mut g).unwrap();
    let after = passes::flops(&g);
    assert!(
        (after as f64) < share * before as f64,
        "{model}: {before} → {after} FLOPs"
    );
}

#[test]
fn flow_step_flops_drop_by_a_quarter() {
    for model in [FLOW_HEAD, L17_FLOW_HEAD, D23_FLOW_HEAD] {
        assert_flops_below(model, 0.75);
    }
}

#[test]
fn gru_input() {
    // Every one-step GRU (the fused GRUCells and nn.GRU's steps) splits off its input product.
    for (model, n) in MODELS.iter().zip([0, 10, 0, 0, 10, 0, 10, 0, 0]) {
        check_after_prefix(model, "gru_input", n);
    }
}

#[test]
fn gather_linear() {
    // Per AR head: h0 (mode lookup + context), 10 GRU input products (speed, curvature and
    // mode lookups + context), 10 curvature heads (speed-bin lookup + h).
    for (model, n) in MODELS.iter().zip([0, 21, 0, 0, 21, 0, 21, 0, 0]) {
        check_after_prefix(model, "gather_linear", n);
    }
}

#[test]
fn cse() {
    // Per AR head: the later decode steps' copies of the mode-embedding lookup, of the context
    // projection and of their sum merge into the first step's (the first step's sum differs:
    // its speed and curvature lookups are constants there).
    for (model, n) in MODELS.iter().zip([0, 25, 0, 0, 25, 0, 25, 0, 0]) {
        check_after_prefix(model, "cse", n);
    }
}

#[test]
fn gather_add() {
    // Per AR head: the speed and the curvature lookup of the GRU input in each decode step
    // after the first (whose lookups are of the constant start bins, folded): 2 × 9. The sums
    // are the same additions: the outputs are bit-identical.
    for (model, n) in MODELS.iter().zip([0, 18, 0, 0, 18, 0, 18, 0, 0]) {
        assert_eq!(check_after_prefix(model, "gather_add", n), 0.0, "{model}");
    }
}

#[test]
fn expected_bin() {
    // Per AR head: the curvature decode of each of the ten steps (the bin nearest the
    // softmax-expected curvature, `blind.curvature_decode = expected`). The fused op's
    // reference is the seven ops it replaces: the decodes are identical.
    for (model, n) in MODELS.iter().zip([0, 10, 0, 0, 10, 0, 10, 0, 0]) {
        check_after_prefix(model, "expected_bin", n);
    }
}

#[test]
fn ar_head_flops_drop_by_two_thirds() {
    // The AR head's GRU input products and the speed conditioning of the curvature logits
    // become table lookups, and the decode-invariant parts are computed once.
    for model in [AR_HEAD, L17_AR_HEAD, L17_NNGRU] {
        assert_flops_below(model, 0.4);
    }
}

#[test]
fn attention() {
    // Four attention blocks per encoder and flow head; the opset-23 fixtures have Attention.
    check_all("attention", [4, 0, 4, 4, 0, 4, 0, 0, 0]);
}

#[test]
fn every_rewrite_together_keeps_the_outputs() {
    for model in MODELS {
        let base = simplified(model);
        let mut fused = import::load(&root().join(model), &Default::default()).unwrap();
        passes::optimize(&mut fused).unwrap();
        compare_all(model, &base, &fused, "optimize");
    }
}

#[test]
fn fused_ar_head_looks_like_the_nn_gru_export() {
    let optimized = |m: &str| {
        let mut g = import::load(&root().join(m), &Default::default()).unwrap();
        passes::optimize(&mut g).unwrap();
        g.op_histogram()
    };
    let want = optimized(L17_NNGRU);
    assert!(want.contains(&("GruGates", 10)), "{want:?}");
    assert_eq!(optimized(L17_AR_HEAD), want);
    assert_eq!(optimized(AR_HEAD), want);
}

#[test]
fn attention_absorbs_the_head_layouts() {
    for model in [FLOW_HEAD, L17_FLOW_HEAD] {
        let mut g = simplified(model);
        fuse::attention::run(&mut g).unwrap();
        passes::simplify(&mut g).unwrap();
        let h: Vec<_> = g.op_histogram();
        let n = |op: &str| h.iter().find(|(o, _)| *o == op).map_or(0, |(_, n)| *n);
        // Batch-first heads: every head split and merge was a pure layout change.
        assert_eq!(
            (n("Attention"), n("Transpose"), n("Softmax")),
            (4, 0, 0),
            "{model}: {h:?}"
        );
    }
    for model in [ENCODER, L17_ENCODER] {
        let before = simplified(model);
        let mut g = before.clone();
        fuse::attention::run(&mut g).unwrap();
        passes::simplify(&mut g).unwrap();
        let n = |g: &Graph, op: &str| g.nodes.iter().filter(|x| x.op_type() == op).count();
        // Sequence-first (nn.MultiheadAttention): the per-head transposes of q, k, v, the kᵀ
        // and the head merge go (5 per block);
        // the in-projection's 5-D transpose and the (L, B) swaps around the block stay.
        assert_eq!(n(&g, "Attention"), 4, "{model}");
        assert_eq!(n(&before, "Transpose") - n(&g, "Transpose"), 20, "{model}");
    }
}

#[test]
fn models_without_a_pattern_are_left_alone() {
    for model in [D23_ENCODER, D23_FLOW_HEAD] {
        let base = simplified(model);
        let mut g = base.clone();
        for r in fuse::REWRITES.iter().filter(|r| r.name != "linear") {
            assert_eq!((r.run)(&mut g).unwrap(), 0, "{model}: {}", r.name);
        }
        assert_eq!(g.nodes.len(), base.nodes.len());
    }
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

#[test]
fn inspect_shows_the_fused_graph_and_check_runs_it() {
    let (code, text) = blindc(&["inspect", AR_HEAD]);
    assert_eq!(code, 0, "{text}");
    for want in [
        "324 after folding, 138 after fusion",
        "FLOPs       20.35 M (after fusion 7.39 M)",
        "(after fusion ",
        "rewrites    layer_norm                  0 site(s)",
        "gru_cell                   10 site(s)",
        "op                   exported   folded    fused",
        "GruGates                    0        0       10",
        "Split                      20       20        0",
        "GatherAdd                   0        0       18",
        "ExpectedBin                 0        0       10",
        "Softmax                    11       11        1",
    ] {
        assert!(text.contains(want), "missing '{want}' in:\n{text}");
    }
    for model in [L17_ENCODER, AR_HEAD, FLOW_HEAD] {
        let (code, text) = blindc(&["check", model, "--fused"]);
        assert_eq!(code, 0, "{model}: {text}");
        assert!(text.contains("[fused]"), "{text}");
        assert!(text.contains("all 4 test set(s) match"), "{model}: {text}");
    }
}

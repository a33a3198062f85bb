//! Property test: mutated model bytes (bit flips, overwritten runs, truncation, spliced copies)
//! never make the loader, the importer, the passes, code generation or the interpreter panic.
//! Whatever imports is also generated and run once on zero inputs.

use std::path::PathBuf;

use blind_compiler::import::{self, ImportOptions};
use blind_compiler::interp::Interpreter;
use blind_compiler::ir::Tensor;
use blind_compiler::onnx::{self, Source};
use blind_compiler::{codegen, passes};
use proptest::prelude::*;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Small real models covering the op families.
const SEEDS: &[&str] = &[
    "tests/onnx-node/test_gemm_default_matrix_bias/model.onnx",
    "tests/onnx-node/test_gru_defaults/model.onnx",
    "tests/onnx-node/test_gather_0/model.onnx",
    "tests/onnx-node/test_slice/model.onnx",
    "tests/onnx-node/test_reshape_negative_dim/model.onnx",
    "tests/onnx-node/test_softmax_axis_0/model.onnx",
    "tests/onnx-node/test_layer_normalization_2d_axis0/model.onnx",
    "tests/onnx-node/test_concat_2d_axis_0/model.onnx",
    "tests/onnx-node/test_split_equal_parts_1d_opset18/model.onnx",
    "tests/onnx-node/test_attention_3d/model.onnx",
];

#[derive(Debug, Clone)]
enum Mutation {
    Flip { at: usize, bit: u8 },
    Overwrite { at: usize, bytes: Vec<u8> },
    Truncate { at: usize },
    Splice { from: usize, len: usize, to: usize },
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), 0u8..8).prop_map(|(at, bit)| Mutation::Flip { at, bit }),
        (any::<usize>(), proptest::collection::vec(any::<u8>(), 1..8))
            .prop_map(|(at, bytes)| Mutation::Overwrite { at, bytes }),
        any::<usize>().prop_map(|at| Mutation::Truncate { at }),
        (any::<usize>(), 1usize..64, any::<usize>()).prop_map(|(from, len, to)| Mutation::Splice {
            from,
            len,
            to
        }),
    ]
}

fn apply(bytes: &mut Vec<u8>, m: &Mutation) {
    let n = bytes.len().max(1);
    match m {
        Mutation::Flip { at, bit } => {
            let i = at % n;
            if let Some(b) = bytes.get_mut(i) {
                *b ^= 1 << bit;
            }
        }
        Mutation::Overwrite { at, bytes: new } => {
            let i = at % n;
            for (k, b) in new.iter().enumerate() {
                if let Some(x) = bytes.get_mut(i + k) {
                    *x = *b;
                }
            }
        }
        Mutation::Truncate { at } => bytes.truncate(at % n),
        Mutation::Splice { from, len, to } => {
            let f = from % n;
            let chunk: Vec<u8> = bytes.iter().skip(f).take(*len).copied().collect();
            let t = (to % n).min(bytes.len());
            bytes.splice(t..t, chunk);
        }
    }
}

/// How far a mutated model got.
#[derive(Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Reached {
    Decode,
    Import,
    Passes,
    Interpreter,
    Run,
}

/// Everything a user-facing command does with a model; errors are fine, panics are not.
fn exercise(bytes: &[u8]) -> Reached {
    let Ok(model) = onnx::decode_model(bytes, "mutated.onnx") else {
        return Reached::Decode;
    };
    let Ok(mut g) = import::import(
        &model,
        &Source::bytes("mutated.onnx"),
        &ImportOptions::default(),
    ) else {
        return Reached::Import;
    };
    if passes::optimize(&mut g).is_err() {
        return Reached::Passes;
    }
    // Code generation must not panic either (its errors are fine).
    let _ = codegen::generate(&g, &codegen::Options::new("m"));
    let Ok(interp) = Interpreter::new(&g) else {
        return Reached::Interpreter;
    };
    let inputs: Option<Vec<Tensor>> = g
        .inputs
        .iter()
        .map(|&i| {
            let ty = g.values[i].ty.as_ref()?;
            Tensor::zeros(ty.dtype, ty.shape.clone()).ok()
        })
        .collect();
    if let Some(inputs) = inputs {
        let _ = interp.run(&inputs);
    }
    Reached::Run
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn mutated_models_never_panic(
        seed in 0..SEEDS.len(),
        mutations in proptest::collection::vec(mutation(), 1..4),
    ) {
        let mut bytes = std::fs::read(root().join(SEEDS[seed])).unwrap();
        for m in &mutations {
            apply(&mut bytes, m);
        }
        exercise(&bytes);
    }
}

/// The mutations reach every stage (so the property above exercises more than the decoder).
#[test]
fn mutations_reach_every_stage() {
    let mut seen = std::collections::BTreeMap::new();
    let mut rng = 0x2545_F491_4F6C_DD1Du64;
    for k in 0..2000 {
        let mut bytes = std::fs::read(root().join(SEEDS[k % SEEDS.len()])).unwrap();
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        let m = Mutation::Flip {
            at: (rng >> 8) as usize,
            bit: (rng % 8) as u8,
        };
        apply(&mut bytes, &m);
        *seen.entry(exercise(&bytes)).or_insert(0) += 1;
    }
    for stage in [Reached::Decode, Reached::Import, Reached::Run] {
        assert!(seen.get(&stage).copied().unwrap_or(0) > 0, "{seen:?}");
    }
}

#[test]
fn seeds_are_valid_models() {
    for s in SEEDS {
        let bytes = std::fs::read(root().join(s)).unwrap();
        onnx::decode_model(&bytes, s).unwrap();
    }
}

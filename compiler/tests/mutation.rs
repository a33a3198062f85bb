//! Property test: mutated model bytes (bit flips, overwritten runs, truncation, spliced copies)
//! never make the loader, the importer, the passes or the interpreter panic. Whatever imports is
//! also run once on zero inputs.

use std::path::PathBuf;

use blind_compiler::import::{self, ImportOptions};
use blind_compiler::interp::Interpreter;
use blind_compiler::ir::Tensor;
use blind_compiler::onnx::{self, Source};
use blind_compiler::passes;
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

/// Everything a user-facing command does with a model; errors are fine, panics are not.
fn exercise(bytes: &[u8]) {
    let Ok(model) = onnx::decode_model(bytes, "mutated.onnx") else {
        return;
    };
    let Ok(mut g) = import::import(
        &model,
        &Source::bytes("mutated.onnx"),
        &ImportOptions::default(),
    ) else {
        return;
    };
    if passes::simplify(&mut g).is_err() {
        return;
    }
    let Ok(interp) = Interpreter::new(&g) else {
        return;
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

#[test]
fn seeds_are_valid_models() {
    for s in SEEDS {
        let bytes = std::fs::read(root().join(s)).unwrap();
        onnx::decode_model(&bytes, s).unwrap();
    }
}

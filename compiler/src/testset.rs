//! ONNX test sets (`test_data_set_N/input_K.pb`, `output_K.pb`) and the tolerance rule shared by
//! `blindc check` and `blindc verify`: floats pass when `|a-b| <= atol + rtol*|b|`, integers and
//! booleans must match exactly.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::ir::{DType, Graph, Tensor};
use crate::onnx;

/// The tensors of one test-set folder.
#[derive(Clone, Debug)]
pub struct TestSet {
    pub dir: PathBuf,
    pub inputs: Vec<(String, Tensor)>,
    pub outputs: Vec<(String, Tensor)>,
}

/// Reads `dir/input_K.pb` and `dir/output_K.pb` in order of K.
pub fn load(dir: &Path) -> Result<TestSet> {
    let entries = std::fs::read_dir(dir).map_err(|source| Error::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut inputs = Vec::new();
    let mut outputs = Vec::new();
    for e in entries {
        let e = e.map_err(|source| Error::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(stem) = name.strip_suffix(".pb") else {
            continue;
        };
        let (list, k) = if let Some(k) = stem.strip_prefix("input_") {
            (&mut inputs, k)
        } else if let Some(k) = stem.strip_prefix("output_") {
            (&mut outputs, k)
        } else {
            continue;
        };
        let Ok(k) = k.parse::<usize>() else {
            continue;
        };
        list.push((k, e.path()));
    }
    if inputs.is_empty() && outputs.is_empty() {
        return Err(Error::Model {
            model: dir.display().to_string(),
            msg: "no input_K.pb / output_K.pb files: not an ONNX test-set folder".into(),
        });
    }
    let read = |mut list: Vec<(usize, PathBuf)>| -> Result<Vec<(String, Tensor)>> {
        list.sort();
        for (i, (k, p)) in list.iter().enumerate() {
            if *k != i {
                return Err(Error::Model {
                    model: dir.display().to_string(),
                    msg: format!("{} is out of sequence (expected index {i})", p.display()),
                });
            }
        }
        list.into_iter()
            .map(|(_, p)| onnx::load_tensor_file(&p))
            .collect()
    };
    Ok(TestSet {
        dir: dir.to_path_buf(),
        inputs: read(inputs)?,
        outputs: read(outputs)?,
    })
}

/// The test-set folders of a model: `X.onnx` → `X/test_data_set_*`, or `dir/test_data_set_*`
/// for the ONNX node-test layout (`dir/model.onnx`). Sorted by name.
pub fn default_dirs(model: &Path) -> Vec<PathBuf> {
    let stem_dir = model.with_extension("");
    let parent = model.parent().map(Path::to_path_buf).unwrap_or_default();
    for base in [stem_dir, parent] {
        let Ok(rd) = std::fs::read_dir(&base) else {
            continue;
        };
        let mut v: Vec<PathBuf> = rd
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.is_dir()
                    && p.file_name()
                        .is_some_and(|n| n.to_string_lossy().starts_with("test_data_set_"))
            })
            .collect();
        if !v.is_empty() {
            v.sort();
            return v;
        }
    }
    Vec::new()
}

/// Orders `named` to match `wanted` names: by name when every name matches, else by position.
pub fn match_by_name_or_position(
    what: &str,
    wanted: &[String],
    named: &[(String, Tensor)],
    set: &Path,
) -> Result<Vec<Tensor>> {
    if named.len() != wanted.len() {
        return Err(Error::Model {
            model: set.display().to_string(),
            msg: format!(
                "the graph has {} {what}s, the test set {}",
                wanted.len(),
                named.len()
            ),
        });
    }
    let by_name: Option<Vec<Tensor>> = wanted
        .iter()
        .map(|w| named.iter().find(|(n, _)| n == w).map(|(_, t)| t.clone()))
        .collect();
    Ok(by_name.unwrap_or_else(|| named.iter().map(|(_, t)| t.clone()).collect()))
}

/// Graph inputs of `g` from a test set.
pub fn inputs_for(g: &Graph, set: &TestSet) -> Result<Vec<Tensor>> {
    let names: Vec<String> = g.inputs.iter().map(|&i| g.values[i].name.clone()).collect();
    match_by_name_or_position("input", &names, &set.inputs, &set.dir)
}

/// Expected graph outputs of `g` from a test set.
pub fn outputs_for(g: &Graph, set: &TestSet) -> Result<Vec<Tensor>> {
    let names: Vec<String> = g
        .outputs
        .iter()
        .map(|&i| g.values[i].name.clone())
        .collect();
    match_by_name_or_position("output", &names, &set.outputs, &set.dir)
}

/// Tolerances of the float comparison.
#[derive(Clone, Copy, Debug)]
pub struct Tolerance {
    pub atol: f64,
    pub rtol: f64,
}

impl Default for Tolerance {
    fn default() -> Self {
        Tolerance {
            atol: 1e-5,
            rtol: 1e-4,
        }
    }
}

/// How one output compares with its expected value.
#[derive(Clone, Debug)]
pub struct Comparison {
    pub max_abs: f64,
    pub max_rel: f64,
    /// Elements outside the tolerance (or unequal integers).
    pub mismatches: usize,
    pub numel: usize,
    /// Set when dtypes or shapes differ (then nothing else is compared).
    pub type_error: Option<String>,
    pub exact: bool,
}

impl Comparison {
    pub fn ok(&self) -> bool {
        self.type_error.is_none() && self.mismatches == 0
    }
}

/// Compares `actual` against `expected`.
pub fn compare(expected: &Tensor, actual: &Tensor, tol: Tolerance) -> Comparison {
    let exact = !expected.dtype().is_float();
    let mut c = Comparison {
        max_abs: 0.0,
        max_rel: 0.0,
        mismatches: 0,
        numel: expected.numel(),
        type_error: None,
        exact,
    };
    if expected.ty() != actual.ty() {
        c.type_error = Some(format!("expected {}, got {}", expected.ty(), actual.ty()));
        return c;
    }
    let e = expected.to_f64_vec();
    let a = actual.to_f64_vec();
    for (&b, &x) in e.iter().zip(&a) {
        let bad;
        if exact || expected.dtype() == DType::Bool {
            bad = b != x;
            let d = (b - x).abs();
            c.max_abs = c.max_abs.max(d);
        } else if b.is_nan() || x.is_nan() {
            bad = b.is_nan() != x.is_nan();
        } else if b.is_infinite() || x.is_infinite() {
            bad = b != x;
        } else {
            let d = (b - x).abs();
            c.max_abs = c.max_abs.max(d);
            if b != 0.0 {
                c.max_rel = c.max_rel.max(d / b.abs());
            }
            bad = d > tol.atol + tol.rtol * b.abs();
        }
        if bad {
            c.mismatches += 1;
        }
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn float_tolerance_rule() {
        let e = Tensor::from_vec(vec![3], vec![1.0f32, 100.0, 0.0]).unwrap();
        let a = Tensor::from_vec(vec![3], vec![1.000_005f32, 100.009, 0.000_009]).unwrap();
        assert!(compare(&e, &a, Tolerance::default()).ok());
        let a = Tensor::from_vec(vec![3], vec![1.0f32, 100.02, 0.0]).unwrap();
        let c = compare(&e, &a, Tolerance::default());
        assert_eq!(c.mismatches, 1);
        assert!(!c.ok());
    }

    #[test]
    fn integers_must_match_exactly() {
        let e = Tensor::from_vec(vec![2], vec![3i64, 4]).unwrap();
        let a = Tensor::from_vec(vec![2], vec![3i64, 5]).unwrap();
        assert_eq!(compare(&e, &a, Tolerance::default()).mismatches, 1);
        let a = Tensor::from_vec(vec![1, 2], vec![3i64, 4]).unwrap();
        let c = compare(&e, &a, Tolerance::default());
        assert_eq!(
            c.type_error.as_deref(),
            Some("expected i64[2], got i64[1,2]")
        );
    }
}

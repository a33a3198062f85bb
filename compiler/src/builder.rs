//! The `build.rs` API: compile ONNX graphs into Rust modules in `OUT_DIR`.
//!
//! ```no_run
//! // build.rs
//! fn main() -> Result<(), Box<dyn std::error::Error>> {
//!     blind_compiler::Build::new()
//!         .model("models/blind/encoder.onnx")
//!         .module("encoder")
//!         .out_dir_from_env()
//!         .run()?;
//!     Ok(())
//! }
//! // src/lib.rs:  pub mod encoder { include!(concat!(env!("OUT_DIR"), "/encoder.rs")); }
//! ```

use std::path::{Path, PathBuf};

use crate::codegen::{self, Generated, Options, Report};
use crate::error::{Error, Result};
use crate::import::{self, ImportOptions};
use crate::passes;
use crate::quant::{self, CalibSet, QuantConfig, QuantReport};

/// The arithmetic of a compiled model.
#[derive(Clone, Debug, Default, PartialEq)]
pub enum Precision {
    /// Everything in f32 (the default).
    #[default]
    F32,
    /// int8 post-training quantisation of every `Linear` (see [`crate::quant`]), calibrated on
    /// `calib`: an `.npz` with one array per graph input (leading axis = samples) or an ONNX
    /// test-set folder. [`Precision::int8`] takes the default configuration (the one
    /// `blindc compile --precision int8` uses).
    Int8 { calib: PathBuf, config: QuantConfig },
}

impl Precision {
    /// int8 with the default [`QuantConfig`], calibrated on `calib`.
    pub fn int8(calib: impl AsRef<Path>) -> Precision {
        Precision::Int8 {
            calib: calib.as_ref().to_path_buf(),
            config: QuantConfig::default(),
        }
    }
}

struct ModelSpec {
    path: PathBuf,
    module: Option<String>,
    input_shapes: Vec<(String, Vec<usize>)>,
    precision: Precision,
    keep_f32: Vec<String>,
}

/// A typed builder: add models, then [`run`](Build::run).
#[derive(Default)]
pub struct Build {
    models: Vec<ModelSpec>,
    out_dir: Option<PathBuf>,
    cargo: bool,
}

/// What [`Build::run`] wrote for one model.
#[derive(Clone, Debug)]
pub struct Built {
    pub module: String,
    pub source_path: PathBuf,
    pub weights_path: PathBuf,
    /// The other files the source includes (a flow head's `<module>_step.weights.bin` and
    /// `<module>_time.weights.bin`), in the order written.
    pub extra_paths: Vec<PathBuf>,
    pub report: Report,
}

impl Build {
    pub fn new() -> Build {
        Build::default()
    }

    /// Adds a model; its module is named after the file stem unless [`module`](Build::module)
    /// follows.
    pub fn model(mut self, path: impl AsRef<Path>) -> Build {
        self.models.push(ModelSpec {
            path: path.as_ref().to_path_buf(),
            module: None,
            input_shapes: Vec::new(),
            precision: Precision::F32,
            keep_f32: Vec::new(),
        });
        self
    }

    /// Sets the precision of the model added last.
    pub fn precision(mut self, p: Precision) -> Build {
        if let Some(m) = self.models.last_mut() {
            m.precision = p;
        }
        self
    }

    /// Keeps the `Linear` layers whose fused node name contains `node` in f32 (int8 models
    /// only; a name that matches no layer is an error).
    pub fn keep_f32(mut self, node: &str) -> Build {
        if let Some(m) = self.models.last_mut() {
            m.keep_f32.push(node.to_string());
        }
        self
    }

    /// Names the module of the model added last.
    pub fn module(mut self, name: &str) -> Build {
        if let Some(m) = self.models.last_mut() {
            m.module = Some(name.to_string());
        }
        self
    }

    /// Pins a dynamic input dimension of the model added last.
    pub fn input_shape(mut self, input: &str, dims: &[usize]) -> Build {
        if let Some(m) = self.models.last_mut() {
            m.input_shapes.push((input.to_string(), dims.to_vec()));
        }
        self
    }

    /// Writes into `dir`.
    pub fn out_dir(mut self, dir: impl AsRef<Path>) -> Build {
        self.out_dir = Some(dir.as_ref().to_path_buf());
        self
    }

    /// Writes into `$OUT_DIR` and prints `cargo:rerun-if-changed` for every model (for
    /// build scripts).
    pub fn out_dir_from_env(mut self) -> Build {
        self.out_dir = std::env::var_os("OUT_DIR").map(PathBuf::from);
        self.cargo = true;
        self
    }

    /// Compiles every model. Files are rewritten only when their contents change.
    pub fn run(self) -> Result<Vec<Built>> {
        let out = self.out_dir.ok_or_else(|| Error::Model {
            model: "blind_compiler::Build".into(),
            msg: "no output folder: call out_dir(..) or out_dir_from_env() (OUT_DIR is set only for build scripts)".into(),
        })?;
        let mut built = Vec::new();
        for m in &self.models {
            if self.cargo {
                println!("cargo:rerun-if-changed={}", m.path.display());
                if let Precision::Int8 { calib, .. } = &m.precision {
                    println!("cargo:rerun-if-changed={}", calib.display());
                }
            }
            let module = match &m.module {
                Some(n) => n.clone(),
                None => default_module_name(&m.path),
            };
            let opts = ImportOptions {
                input_shapes: m.input_shapes.clone(),
            };
            let generated = match &m.precision {
                Precision::F32 => compile(&m.path, &module, &opts)?,
                Precision::Int8 { calib, config } => {
                    let mut cfg = config.clone();
                    cfg.keep_f32.extend(m.keep_f32.iter().cloned());
                    compile_int8(&m.path, &module, &opts, calib, &cfg, |_, _| {})?.0
                }
            };
            built.push(write(&out, &module, &generated)?);
        }
        Ok(built)
    }
}

/// The module name for a model file: its stem as a snake-case identifier.
pub fn default_module_name(path: &Path) -> String {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "model".into());
    codegen::names::snake(&stem)
}

/// Imports, simplifies and generates one model.
pub fn compile(path: &Path, module: &str, opts: &ImportOptions) -> Result<Generated> {
    let mut g = import::load(path, opts)?;
    passes::optimize(&mut g)?;
    generate(&g, module)
}

/// Imports, optimises, calibrates on `calib` and quantises one model, and generates it.
/// `progress(done, total)` follows the calibration samples.
pub fn compile_int8(
    path: &Path,
    module: &str,
    opts: &ImportOptions,
    calib: &Path,
    cfg: &QuantConfig,
    progress: impl FnMut(usize, usize),
) -> Result<(Generated, QuantReport)> {
    let mut g = import::load(path, opts)?;
    passes::optimize(&mut g)?;
    let set = CalibSet::load(calib, &g)?;
    let report = quant::quantize_graph(&mut g, &set, cfg, progress)?;
    let generated = generate(&g, module)?;
    Ok((generated, report))
}

/// Generates an optimised (and possibly quantised) graph: flow heads get the sampler.
pub fn generate(g: &crate::ir::Graph, module: &str) -> Result<Generated> {
    match codegen::sampler::euler_grid(g)? {
        Some(grid) => codegen::sampler::generate(g, module, &grid),
        None => codegen::generate(g, &Options::new(module)),
    }
}

/// Writes `<module>.rs`, `<module>.weights.bin` and the module's further files into `dir`
/// (each only when it changes).
pub fn write(dir: &Path, module: &str, generated: &Generated) -> Result<Built> {
    std::fs::create_dir_all(dir).map_err(|source| Error::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let source_path = dir.join(format!("{module}.rs"));
    let weights_path = dir.join(Generated::weights_file(module));
    write_if_changed(&source_path, generated.source.as_bytes())?;
    write_if_changed(&weights_path, &generated.weights)?;
    let mut extra_paths = Vec::with_capacity(generated.extra_files.len());
    for (name, bytes) in &generated.extra_files {
        let path = dir.join(name);
        write_if_changed(&path, bytes)?;
        extra_paths.push(path);
    }
    Ok(Built {
        module: module.to_string(),
        source_path,
        weights_path,
        extra_paths,
        report: generated.report.clone(),
    })
}

fn write_if_changed(path: &Path, bytes: &[u8]) -> Result<()> {
    if std::fs::read(path).ok().as_deref() == Some(bytes) {
        return Ok(());
    }
    std::fs::write(path, bytes).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })
}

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

struct ModelSpec {
    path: PathBuf,
    module: Option<String>,
    input_shapes: Vec<(String, Vec<usize>)>,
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
        });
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
            }
            let module = match &m.module {
                Some(n) => n.clone(),
                None => default_module_name(&m.path),
            };
            let generated = compile(
                &m.path,
                &module,
                &ImportOptions {
                    input_shapes: m.input_shapes.clone(),
                },
            )?;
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
    match codegen::sampler::euler_steps(&g)? {
        Some(steps) => codegen::sampler::generate(&g, module, steps),
        None => codegen::generate(&g, &Options::new(module)),
    }
}

/// Writes `<module>.rs` and `<module>.weights.bin` into `dir` (only when they change).
pub fn write(dir: &Path, module: &str, generated: &Generated) -> Result<Built> {
    std::fs::create_dir_all(dir).map_err(|source| Error::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let source_path = dir.join(format!("{module}.rs"));
    let weights_path = dir.join(Generated::weights_file(module));
    write_if_changed(&source_path, generated.source.as_bytes())?;
    write_if_changed(&weights_path, &generated.weights)?;
    for (name, bytes) in &generated.extra_files {
        write_if_changed(&dir.join(name), bytes)?;
    }
    Ok(Built {
        module: module.to_string(),
        source_path,
        weights_path,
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

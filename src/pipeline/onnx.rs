//! The only module that imports `ort`: finds and loads the ONNX Runtime library once per process,
//! opens model files as sessions (one per compute thread) and runs them on `f32` tensors. Every
//! other module sees plain slices and shapes, so the pinned `ort` release candidate (its API moves
//! between candidates) is confined to this file.
//!
//! The runtime is the `libonnxruntime.so` of the PyPI `onnxruntime` wheel, unpacked by
//! `scripts/provision.sh` into `third_party/onnxruntime/` of the repository; `$DASHPOSE_ORT_LIB`
//! points elsewhere. Nothing is exported globally and nothing is linked at build time
//! (`load-dynamic`), so a missing or too old library is an [`OnnxError`] naming the file, not a
//! link failure or a panic.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::{Session, SessionInputValue};
use ort::value::TensorRef;

/// Environment variable that overrides the runtime library path.
pub const ORT_LIB_ENV: &str = "DASHPOSE_ORT_LIB";
/// Where `scripts/provision.sh` puts the runtime, relative to the repository root.
pub const ORT_LIB_RELATIVE: &str = "third_party/onnxruntime/libonnxruntime.so";
/// Intra-op threads per session: the two cores of the target machine (RUNTIME.md: one 2-thread
/// session beats two 1-thread sessions, and spinning threads collapse under load, so spinning is
/// off).
pub const INTRA_OP_THREADS: usize = 2;

/// Errors of loading the runtime, opening a model or running it; each names the file involved.
#[derive(Debug, Clone, thiserror::Error)]
pub enum OnnxError {
    #[error(
        "cannot load the ONNX Runtime library {path}: {reason} \
         (run scripts/provision.sh, or set {ORT_LIB_ENV} to a libonnxruntime.so of version 1.31 or later)"
    )]
    Runtime { path: PathBuf, reason: String },
    #[error("model file {path} does not exist")]
    ModelMissing { path: PathBuf },
    #[error("cannot open model {path} with ONNX Runtime: {reason}")]
    Session { path: PathBuf, reason: String },
    #[error("running model {path} failed: {reason}")]
    Run { path: PathBuf, reason: String },
    #[error("model {path} has no {what}")]
    Output { path: PathBuf, what: String },
}

/// Root of the repository (models and the provisioned runtime live under it).
pub fn repo_root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// `$env` when set and non-empty, else `relative` under the repository root: how every model
/// file and the runtime library are found.
pub fn model_path(env: &str, relative: &str) -> PathBuf {
    match std::env::var_os(env) {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => repo_root().join(relative),
    }
}

/// The runtime library this process uses: `$DASHPOSE_ORT_LIB`, else the provisioned copy.
pub fn runtime_library_path() -> PathBuf {
    model_path(ORT_LIB_ENV, ORT_LIB_RELATIVE)
}

/// Loads the library and builds the process-wide environment on first use; later calls return the
/// same environment (or the same error: a failed load is not retried within one process).
fn environment() -> Result<&'static Environment, OnnxError> {
    static ENV: OnceLock<Result<Environment, OnnxError>> = OnceLock::new();
    ENV.get_or_init(|| {
        let path = runtime_library_path();
        let runtime_error = |reason: String| OnnxError::Runtime {
            path: path.clone(),
            reason,
        };
        if !path.is_file() {
            return Err(runtime_error("no such file".into()));
        }
        ort::init_from(&path)
            .map_err(|e| runtime_error(e.to_string()))?
            .with_name("dashpose")
            .build()
            .map_err(|e| runtime_error(e.to_string()))
    })
    .as_ref()
    .map_err(Clone::clone)
}

/// Whether the runtime library can be loaded (tests use this to decide whether to skip).
pub fn runtime_available() -> Result<(), OnnxError> {
    environment().map(|_| ())
}

/// One `f32` output, reused across runs so that steady-state inference does not reallocate.
#[derive(Debug, Clone, Default)]
pub struct OutputTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// An ONNX model opened as a session; owned by one compute thread.
pub struct OnnxModel {
    session: Session,
    path: PathBuf,
}

impl OnnxModel {
    /// Opens `path` with [`INTRA_OP_THREADS`] intra-op threads and spinning off.
    pub fn open(path: &Path) -> Result<Self, OnnxError> {
        let env = environment()?;
        if !path.is_file() {
            return Err(OnnxError::ModelMissing {
                path: path.to_path_buf(),
            });
        }
        let session_error = |reason: String| OnnxError::Session {
            path: path.to_path_buf(),
            reason,
        };
        let fail = |e: &dyn std::fmt::Display| session_error(e.to_string());
        let builder = Session::builder(env).map_err(|e| fail(&e))?;
        let builder = builder
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(|e| fail(&e))?;
        let builder = builder
            .with_intra_threads(INTRA_OP_THREADS)
            .map_err(|e| fail(&e))?;
        let builder = builder.with_inter_threads(1).map_err(|e| fail(&e))?;
        let builder = builder
            .with_intra_op_spinning(false)
            .map_err(|e| fail(&e))?;
        let mut builder = builder
            .with_inter_op_spinning(false)
            .map_err(|e| fail(&e))?;
        let session = builder.commit_from_file(path).map_err(|e| fail(&e))?;
        Ok(Self {
            session,
            path: path.to_path_buf(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Runs the model on one input tensor and copies the named outputs into `outputs` (same order
    /// as `names`).
    pub fn run(
        &mut self,
        input_shape: &[usize],
        input: &[f32],
        names: &[&str],
        outputs: &mut [OutputTensor],
    ) -> Result<(), OnnxError> {
        self.run_inputs(&[(input_shape, input)], names, outputs)
    }

    /// Runs the model on its inputs in declaration order (shape, data) and copies the named
    /// outputs into `outputs`. The input list is the only per-run allocation (a few pointers).
    pub fn run_inputs(
        &mut self,
        inputs: &[(&[usize], &[f32])],
        names: &[&str],
        outputs: &mut [OutputTensor],
    ) -> Result<(), OnnxError> {
        let run_error = |reason: String| OnnxError::Run {
            path: self.path.clone(),
            reason,
        };
        let values = inputs
            .iter()
            .map(|&(shape, data)| {
                TensorRef::from_array_view((shape, data))
                    .map(SessionInputValue::from)
                    .map_err(|e| run_error(e.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let results = self
            .session
            .run(&values[..])
            .map_err(|e| run_error(e.to_string()))?;
        for (name, out) in names.iter().zip(outputs.iter_mut()) {
            let value = results.get(name).ok_or_else(|| OnnxError::Output {
                path: self.path.clone(),
                what: format!("output named `{name}`"),
            })?;
            let (shape, data) =
                value
                    .try_extract_tensor::<f32>()
                    .map_err(|e| OnnxError::Output {
                        path: self.path.clone(),
                        what: format!("f32 tensor output `{name}` ({e})"),
                    })?;
            out.shape.clear();
            out.shape
                .extend(shape.iter().map(|&d| usize::try_from(d).unwrap_or(0)));
            out.data.clear();
            out.data.extend_from_slice(data);
        }
        Ok(())
    }
}

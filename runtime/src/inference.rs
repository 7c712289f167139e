//! ONNX model inference: **the only module that names `ort`** (ONNX Runtime 1.31, loaded at run
//! time).
//!
//! - The library: [`init_runtime`] loads it once per process, from the first of
//!   `vision.onnxruntime_library` (config) → `ORT_DYLIB_PATH` → the copy `runtime/build.rs`
//!   fetched from PyPI at build time. A missing file, a library that is not ONNX Runtime, or one
//!   older than 1.31 is a [`RuntimeInitError`] that says what to do; nothing here panics.
//!   ONNX Runtime allows one environment per process, even after it is dropped: it lives in a
//!   `OnceLock` for the process's lifetime.
//! - A model: [`OnnxModel::load`] checks the file's inputs and outputs against a [`ModelDesc`]
//!   (names, element type, rank, fixed dims; a dim the model leaves dynamic accepts the described
//!   value) and names the exact mismatch ([`Mismatch`]). [`OnnxModel::run`] reads the caller's
//!   input slices in place (no copy into ONNX Runtime) and copies each output into a buffer
//!   allocated at load; outputs whose shape is known are preallocated on the ONNX Runtime side too.

use ort::memory::Allocator;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::{HasSelectedOutputs, OutputSelector, RunOptions, Session};
use ort::value::{Tensor, TensorElementType, TensorRef, ValueType};
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

pub use crate::vision::model::{Dim, ModelDesc, TensorDesc};
use crate::vision::{ModelSetup, Pipeline, VisionSetup};
use crate::vision_config::{ExecutionMode, OnnxRuntimeConfig, OptimizationLevel};

/// The ONNX Runtime release this build is made for (and fetches).
pub const ORT_VERSION: &str = env!("HAPTICS_ORT_VERSION");
/// Where `runtime/build.rs` put the library it fetched (empty when it could not locate a cache).
const FETCHED_LIBRARY: &str = env!("HAPTICS_ORT_FETCHED_LIBRARY");

/// The command that fetches the library by hand, for error messages.
pub const FETCH_HINT: &str = "python3 -m pip download onnxruntime==1.31.1 --no-deps --only-binary=:all: --python-version 3.12 --platform manylinux_2_28_x86_64 -d DIR && unzip -j DIR/onnxruntime-1.31.1-*.whl onnxruntime/capi/libonnxruntime.so.1.31.1 -d DIR";

/// Where the ONNX Runtime library was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LibraryOrigin {
    /// `vision.onnxruntime_library` in the config.
    Config,
    /// The `ORT_DYLIB_PATH` environment variable.
    Environment,
    /// Fetched from PyPI by the build script into the target directory.
    BuildFetched,
}

impl fmt::Display for LibraryOrigin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Config => "vision.onnxruntime_library",
            Self::Environment => "ORT_DYLIB_PATH",
            Self::BuildFetched => "fetched at build time",
        })
    }
}

/// ONNX Runtime cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RuntimeInitError {
    #[error(
        "ONNX Runtime {ORT_VERSION} not found: set ORT_DYLIB_PATH or vision.onnxruntime_library to libonnxruntime.so.1.31.x, or run `{FETCH_HINT}` (the build's own fetch {fetched})"
    )]
    NotFound { fetched: String },
    #[error("ONNX Runtime library {} (from {origin}) does not exist", path.display())]
    Missing { path: PathBuf, origin: LibraryOrigin },
    #[error("ONNX Runtime library {} (from {origin}) cannot be loaded: {message}", path.display())]
    Load { path: PathBuf, origin: LibraryOrigin, message: String },
    #[error(
        "ONNX Runtime library {} (from {origin}) is version {found}; this build needs 1.31 or newer (e.g. onnxruntime=={ORT_VERSION} from PyPI)", path.display()
    )]
    WrongVersion { path: PathBuf, origin: LibraryOrigin, found: String },
    #[error("ONNX Runtime environment cannot be created: {message}")]
    Environment { message: String },
}

/// The process's ONNX Runtime: the loaded library and its one environment.
pub struct OrtRuntime {
    env: ort::environment::Environment,
    library: PathBuf,
    origin: LibraryOrigin,
}

impl OrtRuntime {
    /// The library file that was loaded.
    pub fn library(&self) -> &Path {
        &self.library
    }

    pub fn origin(&self) -> LibraryOrigin {
        self.origin
    }
}

static RUNTIME: OnceLock<OrtRuntime> = OnceLock::new();
static RUNTIME_INIT: Mutex<()> = Mutex::new(());

/// Which library file to load: `configured` (from config) → `ORT_DYLIB_PATH` → the build-time
/// fetch. A path that is named but does not exist is an error, never silently skipped.
pub fn resolve_library(configured: Option<&Path>) -> Result<(PathBuf, LibraryOrigin), RuntimeInitError> {
    let (path, origin) = if let Some(p) = configured {
        (p.to_owned(), LibraryOrigin::Config)
    } else if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        (PathBuf::from(p), LibraryOrigin::Environment)
    } else if !FETCHED_LIBRARY.is_empty() && Path::new(FETCHED_LIBRARY).is_file() {
        return Ok((PathBuf::from(FETCHED_LIBRARY), LibraryOrigin::BuildFetched));
    } else {
        let fetched = if FETCHED_LIBRARY.is_empty() {
            "had no cache directory".to_owned()
        } else {
            format!("found nothing at {}; see the build's warnings", FETCHED_LIBRARY)
        };
        return Err(RuntimeInitError::NotFound { fetched });
    };
    if !path.is_file() {
        return Err(RuntimeInitError::Missing { path, origin });
    }
    Ok((path, origin))
}

/// Loads ONNX Runtime (once per process) and creates its environment. Later calls return the
/// runtime loaded first, whatever they pass: a process holds one ONNX Runtime.
pub fn init_runtime(configured: Option<&Path>) -> Result<&'static OrtRuntime, RuntimeInitError> {
    if let Some(rt) = RUNTIME.get() {
        return Ok(rt);
    }
    let _guard = RUNTIME_INIT.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(rt) = RUNTIME.get() {
        return Ok(rt);
    }
    let (library, origin) = resolve_library(configured)?;
    let builder = ort::init_from(&library).map_err(|e| match e {
        ort::LoadDynamicError::BadVersion { version_str, .. } => {
            RuntimeInitError::WrongVersion { path: library.clone(), origin, found: version_str }
        }
        other => RuntimeInitError::Load { path: library.clone(), origin, message: other.to_string() },
    })?;
    let env = builder
        .with_name("haptics-vision")
        .with_telemetry(false)
        .build()
        .map_err(|e| RuntimeInitError::Environment { message: e.to_string() })?;
    Ok(RUNTIME.get_or_init(|| OrtRuntime { env, library, origin }))
}

/// The runtime if [`init_runtime`] succeeded before.
pub fn runtime() -> Option<&'static OrtRuntime> {
    RUNTIME.get()
}

/// How a model file differs from its description.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Mismatch {
    /// A described input or output is not in the model.
    MissingTensor {
        kind: &'static str,
        name: String,
        available: Vec<String>,
    },
    /// The model takes an input that the description does not feed.
    UnexpectedInput {
        name: String,
    },
    /// Not a float32 tensor.
    ElementType {
        kind: &'static str,
        name: String,
        found: String,
    },
    Rank {
        kind: &'static str,
        name: String,
        expected: Vec<Dim>,
        found: Vec<i64>,
    },
    Dim {
        kind: &'static str,
        name: String,
        axis: usize,
        expected: Vec<Dim>,
        found: Vec<i64>,
    },
}

fn shape_text(dims: &[i64]) -> String {
    let parts: Vec<String> = dims.iter().map(|d| if *d < 0 { "dynamic".to_owned() } else { d.to_string() }).collect();
    format!("[{}]", parts.join(", "))
}

fn dims_text(dims: &[Dim]) -> String {
    let parts: Vec<String> = dims.iter().map(Dim::to_string).collect();
    format!("[{}]", parts.join(", "))
}

impl fmt::Display for Mismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::MissingTensor { kind, name, available } => {
                write!(f, "has no {kind} named `{name}` (its {kind}s: {})", available.join(", "))
            }
            Self::UnexpectedInput { name } => {
                write!(f, "takes an input `{name}` that the description does not provide")
            }
            Self::ElementType { kind, name, found } => {
                write!(f, "{kind} `{name}` is {found}, expected a float32 tensor")
            }
            Self::Rank { kind, name, expected, found } => write!(
                f,
                "{kind} `{name}` has rank {} {}, expected rank {} {}",
                found.len(),
                shape_text(found),
                expected.len(),
                dims_text(expected)
            ),
            Self::Dim { kind, name, axis, expected, found } => write!(
                f,
                "{kind} `{name}` has shape {}, expected {}: dim {axis} is {}, expected {}",
                shape_text(found),
                dims_text(expected),
                found[*axis],
                expected[*axis]
            ),
        }
    }
}

/// A model cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelLoadError {
    #[error(transparent)]
    Runtime(#[from] RuntimeInitError),
    #[error("{role} model {} does not exist", file.display())]
    Missing { role: String, file: PathBuf },
    #[error("{role} model {} cannot be read: {message}", file.display())]
    Unreadable { role: String, file: PathBuf, message: String },
    #[error("{role} model {} is not a valid ONNX model: {message}", file.display())]
    NotOnnx { role: String, file: PathBuf, message: String },
    #[error("{role} model {} does not match its description: it {mismatch}", file.display())]
    Mismatch { role: String, file: PathBuf, mismatch: Box<Mismatch> },
    #[error("{role} model {}: the description is unusable: {message}", file.display())]
    Description { role: String, file: PathBuf, message: String },
    #[error("{role} model {}: ONNX Runtime session setup failed: {message}", file.display())]
    Session { role: String, file: PathBuf, message: String },
    /// The probe inference at load (inputs all 0, then all 0.5) gave a non-finite or absurd
    /// value: broken weights (NaN, ±inf, ~3e38) are refused before the model serves a frame.
    #[error("{role} model {}: probe inference at load is not sane: {message}", file.display())]
    Probe { role: String, file: PathBuf, message: String },
}

/// Largest magnitude a probe output may have; beyond it the weights are broken, not the input.
const PROBE_LIMIT: f32 = 1e30;

/// One inference call failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InferenceError {
    #[error("{role} model: {given} input slices given, it takes {expected}")]
    InputCount { role: String, expected: usize, given: usize },
    #[error("{role} model: input `{input}` holds {given} values, its shape {shape:?} needs {expected}")]
    InputLength { role: String, input: String, shape: Vec<usize>, expected: usize, given: usize },
    #[error("{role} model: inference failed: {message}")]
    Run { role: String, message: String },
    #[error("{role} model: output `{output}` has shape {found:?}, expected {}", dims_text(expected))]
    OutputShape { role: String, output: String, expected: Vec<Dim>, found: Vec<usize> },
}

/// A float32 output, copied out of ONNX Runtime after each run.
#[derive(Debug, Clone, Default)]
struct OutputBuffer {
    shape: Vec<usize>,
    data: Vec<f32>,
}

/// A loaded, checked model, ready to run on the caller's buffers.
pub struct OnnxModel {
    desc: ModelDesc,
    session: Session,
    input_shapes: Vec<Vec<usize>>,
    options: RunOptions<HasSelectedOutputs>,
    outputs: Vec<OutputBuffer>,
}

fn build_session(
    env: &ort::environment::Environment,
    file: &Path,
    threads: usize,
    options: &OnnxRuntimeConfig,
) -> ort::Result<Session> {
    let level = match options.optimization_level {
        OptimizationLevel::Disable => GraphOptimizationLevel::Disable,
        OptimizationLevel::Basic => GraphOptimizationLevel::Level1,
        OptimizationLevel::Extended => GraphOptimizationLevel::Level2,
        OptimizationLevel::Layout => GraphOptimizationLevel::Level3,
        OptimizationLevel::All => GraphOptimizationLevel::All,
    };
    // The CPU provider's registration is where ONNX Runtime's C API takes the arena switch.
    let cpu = ort::ep::CPU::default().with_arena_allocator(options.memory_arena).build().error_on_failure();
    Session::builder(env)?
        .with_execution_providers([cpu])?
        .with_optimization_level(level)?
        .with_intra_threads(threads)?
        .with_inter_threads(options.inter_op_threads)?
        .with_parallel_execution(options.execution_mode == ExecutionMode::Parallel)?
        .with_intra_op_spinning(options.intra_op_spinning)?
        .with_inter_op_spinning(options.inter_op_spinning)?
        .with_memory_pattern(options.memory_pattern)?
        .commit_from_file(file)
}

/// (element type text or None for float32, dims) of an outlet; None when not a tensor.
fn outlet_tensor(dtype: &ValueType) -> (Option<String>, Vec<i64>) {
    match dtype {
        ValueType::Tensor { ty, shape, .. } => {
            let ty_text = (*ty != TensorElementType::Float32).then(|| format!("{ty:?}").to_lowercase());
            (ty_text, shape.iter().copied().collect())
        }
        other => (Some(format!("{other:?}")), vec![]),
    }
}

fn check_tensor(kind: &'static str, desc: &TensorDesc, dtype: &ValueType) -> Result<(), Mismatch> {
    let (bad_type, found) = outlet_tensor(dtype);
    if let Some(found) = bad_type {
        return Err(Mismatch::ElementType { kind, name: desc.name.clone(), found });
    }
    if found.len() != desc.dims.len() {
        return Err(Mismatch::Rank { kind, name: desc.name.clone(), expected: desc.dims.clone(), found });
    }
    for (axis, (want, have)) in desc.dims.iter().zip(&found).enumerate() {
        if let Dim::Fixed(n) = want
            && *have >= 0
            && *have as usize != *n
        {
            return Err(Mismatch::Dim { kind, name: desc.name.clone(), axis, expected: desc.dims.clone(), found });
        }
    }
    Ok(())
}

impl OnnxModel {
    /// Loads `desc.file` with `threads` intra-op threads (1 = the calling thread only) and the
    /// session `options`, and checks it against `desc`. Initialises ONNX Runtime with the default
    /// resolution if [`init_runtime`] has not run yet.
    pub fn load(desc: &ModelDesc, threads: usize, options: &OnnxRuntimeConfig) -> Result<Self, ModelLoadError> {
        let role = desc.role.clone();
        let file = desc.file.clone();
        let description =
            |message: String| ModelLoadError::Description { role: role.clone(), file: file.clone(), message };
        let mut input_shapes = Vec::with_capacity(desc.inputs.len());
        for input in &desc.inputs {
            input_shapes.push(
                input
                    .fixed_dims()
                    .ok_or_else(|| description(format!("input `{}` needs every dim fixed", input.name)))?,
            );
        }
        if threads == 0 {
            return Err(description("threads must be at least 1".into()));
        }
        match std::fs::metadata(&desc.file) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(ModelLoadError::Missing { role, file }),
            Err(e) => return Err(ModelLoadError::Unreadable { role, file, message: e.to_string() }),
            Ok(m) if !m.is_file() => {
                return Err(ModelLoadError::Unreadable { role, file, message: "not a regular file".into() });
            }
            Ok(_) => {}
        }
        let rt = init_runtime(None)?;
        let session = build_session(&rt.env, &desc.file, threads, options).map_err(|e| {
            use ort::error::ErrorCode;
            match e.code() {
                ErrorCode::InvalidProtobuf | ErrorCode::InvalidGraph | ErrorCode::NoModel => {
                    ModelLoadError::NotOnnx { role: role.clone(), file: file.clone(), message: e.message().to_owned() }
                }
                ErrorCode::NoSuchFile => ModelLoadError::Missing { role: role.clone(), file: file.clone() },
                _ => ModelLoadError::Session { role: role.clone(), file: file.clone(), message: e.to_string() },
            }
        })?;
        let mismatch = |mismatch: Mismatch| ModelLoadError::Mismatch {
            role: role.clone(),
            file: file.clone(),
            mismatch: Box::new(mismatch),
        };
        let names = |outlets: &[ort::value::Outlet]| outlets.iter().map(|o| o.name().to_owned()).collect::<Vec<_>>();
        for input in &desc.inputs {
            let Some(outlet) = session.inputs().iter().find(|o| o.name() == input.name) else {
                return Err(mismatch(Mismatch::MissingTensor {
                    kind: "input",
                    name: input.name.clone(),
                    available: names(session.inputs()),
                }));
            };
            check_tensor("input", input, outlet.dtype()).map_err(mismatch)?;
        }
        if let Some(extra) = session.inputs().iter().find(|o| !desc.inputs.iter().any(|i| i.name == o.name())) {
            return Err(mismatch(Mismatch::UnexpectedInput { name: extra.name().to_owned() }));
        }
        let mut selector = OutputSelector::no_default();
        let mut outputs = Vec::with_capacity(desc.outputs.len());
        for output in &desc.outputs {
            let Some(outlet) = session.outputs().iter().find(|o| o.name() == output.name) else {
                return Err(mismatch(Mismatch::MissingTensor {
                    kind: "output",
                    name: output.name.clone(),
                    available: names(session.outputs()),
                }));
            };
            check_tensor("output", output, outlet.dtype()).map_err(mismatch)?;
            selector = selector.with(output.name.clone());
            let mut buffer = OutputBuffer::default();
            if let Some(shape) = output.fixed_dims() {
                let tensor = Tensor::<f32>::new(&Allocator::default(), shape.clone()).map_err(|e| {
                    ModelLoadError::Session { role: role.clone(), file: file.clone(), message: e.to_string() }
                })?;
                selector = selector.preallocate(output.name.clone(), tensor);
                buffer.data = vec![0.0; shape.iter().product()];
                buffer.shape = shape;
            }
            outputs.push(buffer);
        }
        let options = RunOptions::new()
            .map_err(|e| ModelLoadError::Session { role: role.clone(), file: file.clone(), message: e.to_string() })?
            .with_outputs(selector);
        let mut model = Self { desc: desc.clone(), session, input_shapes, options, outputs };
        model.probe().map_err(|message| ModelLoadError::Probe { role: role.clone(), file: file.clone(), message })?;
        Ok(model)
    }

    /// Runs the model on constant inputs (0, then 0.5) and checks every output is finite and of
    /// plausible magnitude. At load only (allocates).
    fn probe(&mut self) -> Result<(), String> {
        for fill in [0.0f32, 0.5] {
            let inputs: Vec<Vec<f32>> =
                self.input_shapes.iter().map(|shape| vec![fill; shape.iter().product()]).collect();
            let views: Vec<&[f32]> = inputs.iter().map(Vec::as_slice).collect();
            self.run(&views).map_err(|e| format!("the probe on inputs of {fill} failed: {e}"))?;
            for (desc, buffer) in self.desc.outputs.iter().zip(&self.outputs) {
                if let Some(v) = buffer.data.iter().find(|v| !v.is_finite() || v.abs() > PROBE_LIMIT) {
                    return Err(format!(
                        "output `{}` is {v} on inputs of {fill} (broken weights: NaN, inf or huge)",
                        desc.name
                    ));
                }
            }
        }
        Ok(())
    }

    pub fn desc(&self) -> &ModelDesc {
        &self.desc
    }

    /// Runs the model on one slice per described input (row-major, the described shape), read in
    /// place. Outputs land in buffers allocated at load (re-sized only if an output whose shape
    /// was not described changes size).
    pub fn run(&mut self, inputs: &[&[f32]]) -> Result<(), InferenceError> {
        let role = &self.desc.role;
        if inputs.len() != self.desc.inputs.len() {
            return Err(InferenceError::InputCount {
                role: role.clone(),
                expected: self.desc.inputs.len(),
                given: inputs.len(),
            });
        }
        let run_err = |e: ort::Error| InferenceError::Run { role: role.clone(), message: e.to_string() };
        let mut values = Vec::with_capacity(inputs.len());
        for ((data, shape), desc) in inputs.iter().zip(&self.input_shapes).zip(&self.desc.inputs) {
            let expected: usize = shape.iter().product();
            if data.len() != expected {
                return Err(InferenceError::InputLength {
                    role: role.clone(),
                    input: desc.name.clone(),
                    shape: shape.clone(),
                    expected,
                    given: data.len(),
                });
            }
            let value = TensorRef::from_array_view((shape.as_slice(), *data)).map_err(run_err)?;
            values.push((desc.name.as_str(), value));
        }
        let results = self.session.run_with_options(values, &self.options).map_err(run_err)?;
        for (desc, buffer) in self.desc.outputs.iter().zip(&mut self.outputs) {
            let Some(value) = results.get(&desc.name) else {
                return Err(InferenceError::Run {
                    role: role.clone(),
                    message: format!("output `{}` was not produced", desc.name),
                });
            };
            let (shape, data) = value.try_extract_tensor::<f32>().map_err(run_err)?;
            let fits = shape.len() == desc.dims.len()
                && shape
                    .iter()
                    .zip(&desc.dims)
                    .all(|(s, d)| *s >= 0 && matches!(d, Dim::Any) || *d == Dim::Fixed(*s as usize));
            if !fits {
                return Err(InferenceError::OutputShape {
                    role: role.clone(),
                    output: desc.name.clone(),
                    expected: desc.dims.clone(),
                    found: shape.iter().map(|&s| s.max(0) as usize).collect(),
                });
            }
            if buffer.data.len() != data.len() {
                buffer.data.resize(data.len(), 0.0);
            }
            buffer.data.copy_from_slice(data);
            if buffer.shape.len() != shape.len() || buffer.shape.iter().zip(shape.iter()).any(|(a, b)| *a as i64 != *b)
            {
                buffer.shape = shape.iter().map(|&s| s as usize).collect();
            }
        }
        Ok(())
    }

    /// Output `i` (in the description's order) of the last run: (shape, row-major values).
    pub fn output(&self, i: usize) -> (&[usize], &[f32]) {
        let b = &self.outputs[i];
        (&b.shape, &b.data)
    }
}

impl fmt::Debug for OnnxModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("OnnxModel").field("desc", &self.desc).finish_non_exhaustive()
    }
}

impl crate::vision::Model for OnnxModel {
    type Error = InferenceError;

    fn run(&mut self, inputs: &[&[f32]]) -> Result<(), InferenceError> {
        OnnxModel::run(self, inputs)
    }

    fn output(&self, i: usize) -> (&[usize], &[f32]) {
        OnnxModel::output(self, i)
    }
}

/// The pipeline could not be built from its models.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PipelineLoadError {
    #[error(transparent)]
    Model(#[from] ModelLoadError),
    #[error("vision pipeline: {0}")]
    Pipeline(String),
}

/// Loads every model of `setup` (initialising ONNX Runtime from `library` or the default
/// resolution) into a pipeline; `on_loaded` hears of each model as it loads, for the log.
pub fn load_pipeline(
    setup: VisionSetup,
    library: Option<&Path>,
    on_loaded: &mut dyn FnMut(&ModelSetup),
) -> Result<Pipeline<OnnxModel>, PipelineLoadError> {
    init_runtime(library).map_err(ModelLoadError::from)?;
    let mut load = |m: &ModelSetup| -> Result<OnnxModel, ModelLoadError> {
        let model = OnnxModel::load(&m.desc, m.threads, &m.session)?;
        on_loaded(m);
        Ok(model)
    };
    let keypoints = load(&setup.keypoints)?;
    let contact = setup.contact.as_ref().map(&mut load).transpose()?;
    let position = setup.position.as_ref().map(&mut load).transpose()?;
    let region = setup.roi.as_ref().map(|(m, params)| Ok::<_, ModelLoadError>((load(m)?, *params))).transpose()?;
    let pipeline = Pipeline::new(setup.params, keypoints, contact, position).map_err(PipelineLoadError::Pipeline)?;
    Ok(match region {
        Some((model, params)) => pipeline.with_region_of_interest(model, crate::vision::roi::RoiTracker::new(params)),
        None => pipeline,
    })
}

//! The two engines behind `ort`, chosen at run time, and one graph's session with pre-allocated
//! input and output tensors.
//!
//! ort's API table (`ort::set_api`) and its `Environment` are process-global and set once: a
//! process runs tract *or* ONNX Runtime, whichever [`Runtime::init`] installs first. Asking for
//! the other one afterwards is [`OnnxError::EngineConflict`]. Tools that compare the engines run
//! each in its own process (the parity test re-executes its own test binary).

use std::ffi::{CString, c_char};
use std::path::{Path, PathBuf};
use std::ptr::{self, NonNull};
use std::sync::OnceLock;

use ort::AsPointer;
use ort::environment::Environment;
use ort::ep::ExecutionProvider;
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::sys::{OrtStatus, OrtValue};
use ort::value::Tensor;
use serde::{Deserialize, Serialize};

use crate::contract::{Contract, GraphMeta};
use crate::error::{GraphId, NonFinite, OnnxError, TickError};
use crate::manifest::Manifest;
use crate::proto;

/// Which engine runs the graphs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EngineKind {
    /// tract through `ort-tract`: pure Rust, built in, needs nothing installed.
    #[default]
    Tract,
    /// ONNX Runtime, `libonnxruntime.so` loaded at run time.
    #[serde(rename = "onnxruntime", alias = "ort")]
    OnnxRuntime,
}

impl EngineKind {
    /// Short name.
    pub const fn name(self) -> &'static str {
        match self {
            EngineKind::Tract => "tract",
            EngineKind::OnnxRuntime => "onnxruntime",
        }
    }
}

/// Engine configuration (e.g. an `[onnx]` table of the daemon's TOML).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EngineConfig {
    /// `"tract"` (default) or `"onnxruntime"`.
    pub engine: EngineKind,
    /// Path of `libonnxruntime.so` for the ONNX Runtime engine; if unset, `ORT_DYLIB_PATH`.
    pub ort_library: Option<PathBuf>,
    /// ONNX Runtime intra-op threads (1: the run happens on the calling thread only).
    pub intra_op_threads: usize,
    /// ONNX Runtime inter-op threads (only used with parallel execution, which stays off).
    pub inter_op_threads: usize,
    /// ONNX Runtime thread-pool spinning (`session.intra_op.allow_spinning`); off by default.
    pub allow_spinning: bool,
    /// Try the CUDA execution provider when the loaded library has it; falls back to CPU.
    pub cuda: bool,
    /// CUDA device index.
    pub cuda_device: i32,
    /// Runs of each graph on zero inputs before use.
    pub warmup_runs: u32,
}

impl Default for EngineConfig {
    fn default() -> Self {
        Self {
            engine: EngineKind::Tract,
            ort_library: None,
            intra_op_threads: 1,
            inter_op_threads: 1,
            allow_spinning: false,
            cuda: false,
            cuda_device: 0,
            warmup_runs: 3,
        }
    }
}

/// The process's engine, installed once.
#[derive(Debug)]
pub struct Runtime {
    kind: EngineKind,
    env: Environment,
    version: String,
    library: Option<PathBuf>,
    cuda_available: bool,
}

static RUNTIME: OnceLock<Runtime> = OnceLock::new();
static INIT_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

impl Runtime {
    /// Installs the configured engine in this process (or returns the one installed, if it is the
    /// same kind). A missing or unusable ONNX Runtime library is an error here, at start-up.
    pub fn init(cfg: &EngineConfig) -> Result<&'static Runtime, OnnxError> {
        let _g = INIT_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(rt) = RUNTIME.get() {
            if rt.kind != cfg.engine {
                return Err(OnnxError::EngineConflict {
                    wanted: cfg.engine.name(),
                    active: rt.kind.name(),
                });
            }
            if rt.kind == EngineKind::OnnxRuntime {
                let wanted = cfg
                    .ort_library
                    .clone()
                    .or_else(|| std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from));
                if let (Some(w), Some(have)) = (wanted, &rt.library)
                    && &w != have
                {
                    return Err(OnnxError::Library {
                        path: w.display().to_string(),
                        why: format!(
                            "this process already loaded ONNX Runtime from {} (one library per process)",
                            have.display()
                        ),
                    });
                }
            }
            return Ok(rt);
        }
        let rt = match cfg.engine {
            EngineKind::Tract => {
                if !ort::set_api(ort_tract::api()) {
                    return Err(OnnxError::EngineConflict {
                        wanted: "tract",
                        active: "another ort backend (set outside awm-onnx)",
                    });
                }
                let env = ort::init()
                    .with_name("awm")
                    .with_telemetry(false)
                    .build()
                    .map_err(|e| OnnxError::Ort(e.to_string()))?;
                Runtime {
                    kind: EngineKind::Tract,
                    env,
                    version: format!("ort-tract {}", ort::info()),
                    library: None,
                    cuda_available: false,
                }
            }
            EngineKind::OnnxRuntime => {
                let path = match &cfg.ort_library {
                    Some(p) => p.clone(),
                    None => match std::env::var_os("ORT_DYLIB_PATH") {
                        Some(p) if !p.is_empty() => PathBuf::from(p),
                        _ => {
                            return Err(OnnxError::Library {
                                path: "(none)".into(),
                                why: "engine \"onnxruntime\" needs `ort_library` in the config or ORT_DYLIB_PATH set (libonnxruntime.so from the PyPI wheel onnxruntime==1.31.1, onnxruntime/capi/)".into(),
                            });
                        }
                    },
                };
                let (api, version) = load_ort_api(&path)?;
                if !ort::set_api(api) {
                    return Err(OnnxError::EngineConflict {
                        wanted: "onnxruntime",
                        active: "another ort backend (set outside awm-onnx)",
                    });
                }
                let env = ort::init()
                    .with_name("awm")
                    .with_telemetry(false)
                    .build()
                    .map_err(|e| OnnxError::Ort(e.to_string()))?;
                let cuda_available = ort::ep::CUDA::is_available().unwrap_or(false);
                Runtime {
                    kind: EngineKind::OnnxRuntime,
                    env,
                    version,
                    library: Some(path),
                    cuda_available,
                }
            }
        };
        tracing::info!(engine = rt.kind.name(), version = %rt.version, "awm-onnx engine installed");
        Ok(RUNTIME.get_or_init(|| rt))
    }

    /// The engine installed in this process, if any.
    pub fn current() -> Option<&'static Runtime> {
        RUNTIME.get()
    }

    /// Engine kind.
    pub fn kind(&self) -> EngineKind {
        self.kind
    }

    /// Engine version string (ONNX Runtime's `GetVersionString`, or ort-tract's build info).
    pub fn version(&self) -> &str {
        &self.version
    }

    /// Library path of the ONNX Runtime engine.
    pub fn library(&self) -> Option<&Path> {
        self.library.as_deref()
    }

    /// Whether the loaded library lists the CUDA execution provider.
    pub fn cuda_available(&self) -> bool {
        self.cuda_available
    }
}

/// dlopens ONNX Runtime, checks it, and copies out its API table for `ort::set_api`.
fn load_ort_api(path: &Path) -> Result<(ort::sys::OrtApi, String), OnnxError> {
    let lib_err = |why: String| OnnxError::Library {
        path: path.display().to_string(),
        why,
    };
    if !path.exists() {
        return Err(lib_err("no such file".into()));
    }
    let mut head = [0u8; 4];
    let is_elf = std::fs::File::open(path)
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut head))
        .is_ok()
        && head == *b"\x7fELF";
    if !is_elf {
        return Err(lib_err("not a shared library (no ELF header)".into()));
    }
    // ort's own loader: dlopen + version check (>= 1.24 for api-24), clear errors, no panic. It
    // keeps the handle for the process (ort's EP helpers use it).
    ort::init_from(path).map_err(|e| lib_err(e.to_string()))?;
    // SAFETY: the same library again (dlopen refcounts; never unloaded since ort holds it).
    let lib = unsafe { libloading::Library::new(path) }.map_err(|e| lib_err(e.to_string()))?;
    type GetBase = unsafe extern "C" fn() -> *const ort::sys::OrtApiBase;
    // SAFETY: `OrtGetApiBase` has this signature in every ONNX Runtime release.
    let get: libloading::Symbol<GetBase> = unsafe { lib.get(b"OrtGetApiBase") }
        .map_err(|_| lib_err("does not export OrtGetApiBase (not ONNX Runtime)".into()))?;
    // SAFETY: plain C calls of ONNX Runtime's documented entry points.
    let base = unsafe { get() };
    if base.is_null() {
        return Err(lib_err("OrtGetApiBase returned null".into()));
    }
    // SAFETY: `base` is non-null and points at the library's static OrtApiBase.
    let version = unsafe { std::ffi::CStr::from_ptr(((*base).GetVersionString)()) }
        .to_string_lossy()
        .into_owned();
    // SAFETY: as above; GetApi returns null for an unsupported API version.
    let api = unsafe { ((*base).GetApi)(ort::sys::ORT_API_VERSION) };
    if api.is_null() {
        return Err(lib_err(format!(
            "version {version} does not provide ORT API version {}",
            ort::sys::ORT_API_VERSION
        )));
    }
    // Keep the library mapped for the life of the process.
    std::mem::forget(lib);
    // SAFETY: `api` points at the library's static OrtApi of at least version ORT_API_VERSION,
    // which is the struct ort-sys declares.
    Ok((unsafe { std::ptr::read(api) }, version))
}

/// The execution provider a session ended up with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Provider {
    /// tract (CPU, calling thread).
    Tract,
    /// ONNX Runtime CPU.
    Cpu,
    /// ONNX Runtime CUDA.
    Cuda,
    /// CUDA was asked for but not used; the reason; running on CPU.
    CpuFallback(String),
}

/// One graph loaded, checked and warmed up, with its input and output tensors allocated once.
///
/// Per run: write inputs through [`GraphSession::input_mut`], call [`GraphSession::run`], read
/// [`GraphSession::output`]. The run path calls ONNX Runtime's C `Run` directly with the
/// pre-created tensors (ONNX Runtime writes into the pre-allocated outputs); with tract, which
/// returns new output values, the values are copied into the pre-allocated outputs and released.
#[derive(Debug)]
pub struct GraphSession {
    id: GraphId,
    meta: GraphMeta,
    provider: Provider,
    session: Session,
    _in_names: Vec<CString>,
    in_name_ptrs: Vec<*const c_char>,
    _out_names: Vec<CString>,
    out_name_ptrs: Vec<*const c_char>,
    inputs: Vec<Tensor<f32>>,
    in_ptrs: Vec<*const OrtValue>,
    outputs: Vec<Tensor<f32>>,
    out_own: Vec<*mut OrtValue>,
    out_ptrs: Vec<*mut OrtValue>,
    in_lens: Vec<usize>,
    out_lens: Vec<usize>,
    last_error: Option<String>,
    runs: u64,
}

// SAFETY: the raw pointers point into tensors and strings owned by this struct; ort's Session and
// Tensor are Send; a GraphSession is used by one thread at a time (`&mut self` to run).
unsafe impl Send for GraphSession {}

fn status_result(status: *mut OrtStatus) -> Result<(), String> {
    if status.is_null() {
        return Ok(());
    }
    let api = ort::api();
    // SAFETY: non-null status from the engine; read its message, then release it.
    let msg = unsafe { std::ffi::CStr::from_ptr((api.GetErrorMessage)(status)) }
        .to_string_lossy()
        .into_owned();
    // SAFETY: as above.
    unsafe { (api.ReleaseStatus)(status) };
    Err(msg)
}

fn tensor_data(v: *mut OrtValue) -> Result<*mut f32, ()> {
    let mut p: *mut std::ffi::c_void = ptr::null_mut();
    // SAFETY: `v` is a live tensor value; GetTensorMutableData only writes `p`.
    let st = unsafe { (ort::api().GetTensorMutableData)(v, &mut p) };
    if status_result(st.0).is_err() || p.is_null() {
        return Err(());
    }
    Ok(p.cast())
}

impl GraphSession {
    /// Reads `path`, checks it against the contract as graph `id`, builds the session on the
    /// installed engine and warms it up.
    ///
    /// With a `manifest` the file's bytes must first be the ones it lists for `id` (SHA-256 and
    /// size, [`Manifest::verify`]); the same bytes are then checked and loaded.
    pub fn load(
        rt: &Runtime,
        cfg: &EngineConfig,
        contract: &Contract,
        id: GraphId,
        path: &Path,
        manifest: Option<&Manifest>,
    ) -> Result<GraphSession, OnnxError> {
        let bytes = std::fs::read(path).map_err(|e| OnnxError::Io {
            graph: id.name().into(),
            path: path.display().to_string(),
            why: e.to_string(),
        })?;
        if let Some(m) = manifest {
            m.verify(id, path, &bytes)?;
        }
        let info = proto::parse_model(&bytes).map_err(|why| OnnxError::Corrupt {
            graph: id.name().into(),
            path: path.display().to_string(),
            why,
        })?;
        let meta = contract.check(id.name(), &info, &path.display().to_string())?;
        Self::from_bytes(rt, cfg, id, meta, &info, &bytes, path)
    }

    fn from_bytes(
        rt: &Runtime,
        cfg: &EngineConfig,
        id: GraphId,
        meta: GraphMeta,
        info: &proto::ModelInfo,
        bytes: &[u8],
        path: &Path,
    ) -> Result<GraphSession, OnnxError> {
        let load_err = |why: String| OnnxError::Load {
            graph: id.name().into(),
            path: path.display().to_string(),
            engine: rt.kind.name(),
            why,
        };
        if rt.kind == EngineKind::Tract {
            let unsupported = tract_unsupported_ops(info);
            if !unsupported.is_empty() {
                return Err(load_err(format!(
                    "operator(s) not supported by tract: {}",
                    unsupported.join(", ")
                )));
            }
            if let Some(why) = tract_analysis_panics(bytes) {
                return Err(load_err(why));
            }
        }
        let ort_err =
            |e: ort::Error<ort::session::builder::SessionBuilder>| load_err(e.to_string());
        let mut b = Session::builder(&rt.env).map_err(|e| load_err(e.to_string()))?;
        let mut provider = Provider::Tract;
        if rt.kind == EngineKind::OnnxRuntime {
            b = b
                .with_optimization_level(GraphOptimizationLevel::Level3)
                .map_err(ort_err)?
                .with_intra_threads(cfg.intra_op_threads.max(1))
                .map_err(ort_err)?
                .with_inter_threads(cfg.inter_op_threads.max(1))
                .map_err(ort_err)?
                .with_parallel_execution(false)
                .map_err(ort_err)?
                .with_intra_op_spinning(cfg.allow_spinning)
                .map_err(ort_err)?
                .with_inter_op_spinning(cfg.allow_spinning)
                .map_err(ort_err)?;
            provider = Provider::Cpu;
            if cfg.cuda {
                if rt.cuda_available {
                    let ep = ort::ep::CUDA::default()
                        .with_device_id(cfg.cuda_device)
                        .build()
                        .error_on_failure();
                    match b.with_execution_providers([ep]) {
                        Ok(nb) => {
                            b = nb;
                            provider = Provider::Cuda;
                        }
                        Err(e) => {
                            let why = e.to_string();
                            b = e.recover();
                            provider = Provider::CpuFallback(why);
                        }
                    }
                } else {
                    provider = Provider::CpuFallback(format!(
                        "CUDA execution provider not in ONNX Runtime {} ({})",
                        rt.version,
                        rt.library.as_deref().unwrap_or(Path::new("?")).display()
                    ));
                }
                if let Provider::CpuFallback(why) = &provider {
                    tracing::warn!(graph = id.name(), %why, "CUDA requested; running on CPU");
                }
            }
        } else {
            // tract: optimised plan; runs single-threaded on the calling thread.
            b = b
                .with_optimization_level(GraphOptimizationLevel::Level3)
                .map_err(ort_err)?;
        }
        let session = b.commit_from_memory(bytes).map_err(|e| {
            let msg = e.to_string();
            // Name the failing operator where the engine message mentions one of the graph's ops.
            let mut ops: Vec<&str> = info.ops.iter().map(|(_, o)| o.as_str()).collect();
            ops.sort_unstable();
            ops.dedup();
            let named: Vec<&str> = ops.iter().copied().filter(|o| msg.contains(o)).collect();
            if named.is_empty() {
                load_err(msg)
            } else {
                load_err(format!(
                    "{msg} (operator(s) involved: {})",
                    named.join(", ")
                ))
            }
        })?;

        let mut gs = GraphSession {
            id,
            provider,
            session,
            _in_names: Vec::new(),
            in_name_ptrs: Vec::new(),
            _out_names: Vec::new(),
            out_name_ptrs: Vec::new(),
            inputs: Vec::new(),
            in_ptrs: Vec::new(),
            outputs: Vec::new(),
            out_own: Vec::new(),
            out_ptrs: Vec::new(),
            in_lens: Vec::new(),
            out_lens: Vec::new(),
            last_error: None,
            runs: 0,
            meta,
        };
        let mk = |shape: &[usize]| -> Result<Tensor<f32>, OnnxError> {
            let n: usize = shape.iter().product();
            Tensor::from_array((shape.to_vec(), vec![0.0_f32; n]))
                .map_err(|e| OnnxError::Ort(e.to_string()))
        };
        for (name, shape) in gs.meta.inputs.clone() {
            let c = CString::new(name.as_str()).map_err(|e| OnnxError::Ort(e.to_string()))?;
            gs.in_name_ptrs.push(c.as_ptr());
            gs._in_names.push(c);
            let t = mk(&shape)?;
            gs.in_ptrs.push(t.ptr());
            gs.in_lens.push(shape.iter().product());
            gs.inputs.push(t);
        }
        for (name, shape) in gs.meta.outputs.clone() {
            let c = CString::new(name.as_str()).map_err(|e| OnnxError::Ort(e.to_string()))?;
            gs.out_name_ptrs.push(c.as_ptr());
            gs._out_names.push(c);
            let mut t = mk(&shape)?;
            gs.out_own.push(t.ptr_mut());
            gs.out_ptrs.push(t.ptr_mut());
            gs.out_lens.push(shape.iter().product());
            gs.outputs.push(t);
        }
        // The engine must agree with the contract check on the names (it parsed the file itself).
        for (side, want, have) in [
            (
                "input",
                gs.meta
                    .inputs
                    .iter()
                    .map(|(n, _)| n.clone())
                    .collect::<Vec<_>>(),
                gs.session
                    .inputs()
                    .iter()
                    .map(|o| o.name().to_string())
                    .collect::<Vec<_>>(),
            ),
            (
                "output",
                gs.meta.outputs.iter().map(|(n, _)| n.clone()).collect(),
                gs.session
                    .outputs()
                    .iter()
                    .map(|o| o.name().to_string())
                    .collect(),
            ),
        ] {
            let mut w = want.clone();
            let mut h = have.clone();
            w.sort();
            h.sort();
            if w != h {
                return Err(load_err(format!(
                    "engine sees {side}s {have:?}, contract check saw {want:?}"
                )));
            }
        }
        for _ in 0..cfg.warmup_runs {
            match gs.run() {
                Ok(()) | Err(TickError::NonFinite(_)) => {}
                Err(_) => {
                    return Err(load_err(format!(
                        "warm-up run failed: {}",
                        gs.last_error.clone().unwrap_or_default()
                    )));
                }
            }
        }
        Ok(gs)
    }

    /// The graph.
    pub fn id(&self) -> GraphId {
        self.id
    }

    /// Checked metadata and resolved shapes.
    pub fn meta(&self) -> &GraphMeta {
        &self.meta
    }

    /// The execution provider in use.
    pub fn provider(&self) -> &Provider {
        &self.provider
    }

    /// Runs so far (warm-up included).
    pub fn runs(&self) -> u64 {
        self.runs
    }

    /// Message of the last engine failure.
    pub fn last_error(&self) -> Option<&str> {
        self.last_error.as_deref()
    }

    /// Index of input `name`.
    pub fn input_index(&self, name: &str) -> Option<usize> {
        self.meta.inputs.iter().position(|(n, _)| n == name)
    }

    /// Index of output `name`.
    pub fn output_index(&self, name: &str) -> Option<usize> {
        self.meta.outputs.iter().position(|(n, _)| n == name)
    }

    /// The pre-allocated input `i` (contract order), to be filled before [`GraphSession::run`].
    pub fn input_mut(&mut self, i: usize) -> &mut [f32] {
        let Some(&n) = self.in_lens.get(i) else {
            return &mut [];
        };
        match tensor_data(self.inputs[i].ptr_mut()) {
            // SAFETY: the tensor holds `n` f32 values (created with this shape) and lives in self.
            Ok(p) => unsafe { std::slice::from_raw_parts_mut(p, n) },
            Err(()) => &mut [],
        }
    }

    /// Output `i` (contract order) of the last successful run.
    pub fn output(&self, i: usize) -> &[f32] {
        let Some(&n) = self.out_lens.get(i) else {
            return &[];
        };
        match tensor_data(self.out_own[i]) {
            // SAFETY: as in `input_mut`; shared borrow of self keeps it alive and unaliased.
            Ok(p) => unsafe { std::slice::from_raw_parts(p, n) },
            Err(()) => &[],
        }
    }

    /// Copies `src` into input `i`.
    pub fn set_input(&mut self, i: usize, src: &[f32]) -> Result<(), TickError> {
        let id = self.id;
        let dst = self.input_mut(i);
        if dst.len() != src.len() {
            return Err(TickError::BadBuffer(id));
        }
        dst.copy_from_slice(src);
        Ok(())
    }

    /// One run. Checks every output for NaN/Inf and returns [`TickError::NonFinite`] naming this
    /// graph if one is found. Allocates nothing in this crate.
    pub fn run(&mut self) -> Result<(), TickError> {
        self.run_step(0)
    }

    /// [`GraphSession::run`], with the integration step recorded in a non-finite error.
    pub fn run_step(&mut self, step: u32) -> Result<(), TickError> {
        let api = ort::api();
        self.out_ptrs.copy_from_slice(&self.out_own);
        // SAFETY: names, values and output slots are arrays of the stated lengths owned by self;
        // the session pointer is live; output slots hold our pre-allocated tensors.
        let st = unsafe {
            (api.Run)(
                self.session.ptr().cast_mut(),
                ptr::null(),
                self.in_name_ptrs.as_ptr(),
                self.in_ptrs.as_ptr(),
                self.in_ptrs.len(),
                self.out_name_ptrs.as_ptr(),
                self.out_name_ptrs.len(),
                self.out_ptrs.as_mut_ptr(),
            )
        };
        self.runs += 1;
        if let Err(msg) = status_result(st.0) {
            self.fail(msg);
            return Err(TickError::Engine(self.id));
        }
        // Outputs the engine returned as new values (tract): copy into ours and release them.
        let mut bad = false;
        for i in 0..self.out_ptrs.len() {
            let got = self.out_ptrs[i];
            if got == self.out_own[i] {
                continue;
            }
            let Some(got_nn) = NonNull::new(got) else {
                bad = true;
                continue;
            };
            let n = self.out_lens[i];
            let ok = (|| {
                let count = value_len(got_nn.as_ptr())?;
                if count != n {
                    return Err(());
                }
                let src = tensor_data(got_nn.as_ptr())?;
                let dst = tensor_data(self.out_own[i])?;
                // SAFETY: both hold `n` f32 values and are distinct allocations.
                unsafe { ptr::copy_nonoverlapping(src, dst, n) };
                Ok(())
            })();
            // SAFETY: the engine gave us ownership of this value.
            unsafe { (api.ReleaseValue)(got_nn.as_ptr()) };
            bad |= ok.is_err();
        }
        if bad {
            self.fail("an output has a different size than the contract's".to_string());
            return Err(TickError::Engine(self.id));
        }
        for i in 0..self.outputs.len() {
            if let Some(index) = self.output(i).iter().position(|v| !v.is_finite()) {
                return Err(TickError::NonFinite(NonFinite {
                    graph: self.id,
                    index,
                    step,
                }));
            }
        }
        Ok(())
    }

    #[cold]
    fn fail(&mut self, msg: String) {
        tracing::error!(graph = self.id.name(), %msg, "engine run failed");
        self.last_error = Some(msg);
    }
}

fn value_len(v: *mut OrtValue) -> Result<usize, ()> {
    let api = ort::api();
    let mut info = ptr::null_mut();
    // SAFETY: live value; writes `info`.
    status_result(unsafe { (api.GetTensorTypeAndShape)(v, &mut info) }.0).map_err(|_| ())?;
    let mut n = 0usize;
    // SAFETY: `info` from the call above.
    let r = status_result(unsafe { (api.GetTensorShapeElementCount)(info, &mut n) }.0);
    // SAFETY: release what GetTensorTypeAndShape created.
    unsafe { (api.ReleaseTensorTypeAndShapeInfo)(info) };
    r.map(|()| n).map_err(|_| ())
}

/// Runs tract's own analysis of the graph (parse, then type and shape inference: tens of ms for
/// a 2,000-node graph in a release build, against seconds for the optimisation that follows)
/// under `catch_unwind`, and returns why it panicked, if it did. ort-tract runs the same analysis
/// inside an `extern "C"` function, where a panic cannot unwind and aborts the process: tract
/// 0.23.10 divides by zero on a ReduceSum or ReduceMean over an axis of size 0 (a graph that sums
/// the rows of an empty slice). An analysis that fails without panicking is left to the loader,
/// which reports it with the engine's own message.
pub fn tract_analysis_panics(bytes: &[u8]) -> Option<String> {
    use tract_onnx::prelude::{Framework, InferenceModelExt};
    let run = std::panic::catch_unwind(|| {
        let model = tract_onnx::onnx().model_for_read(&mut &bytes[..]).ok()?;
        model.into_typed().err()
    });
    match run {
        Ok(_) => None,
        Err(payload) => {
            let msg = payload
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| payload.downcast_ref::<&str>().map(|s| (*s).to_string()))
                .unwrap_or_else(|| "(no message)".to_string());
            Some(format!(
                "tract panicked analysing the graph ({msg}); loaded through ort-tract it would \
                 abort the process. tract 0.23 does this on a ReduceSum or ReduceMean over an \
                 axis of size 0: re-export without it, or use --engine onnxruntime"
            ))
        }
    }
}

/// Operators of the graph that tract's ONNX front end does not know.
pub fn tract_unsupported_ops(info: &proto::ModelInfo) -> Vec<String> {
    static KNOWN: OnceLock<std::collections::HashSet<String>> = OnceLock::new();
    let known = KNOWN.get_or_init(|| tract_onnx::onnx().op_register.0.keys().cloned().collect());
    let mut out: Vec<String> = Vec::new();
    for (domain, op) in &info.ops {
        let std_domain = domain.is_empty() || domain == "ai.onnx";
        if (!std_domain || !known.contains(op)) && !out.iter().any(|o| o.starts_with(op.as_str())) {
            out.push(if std_domain {
                op.clone()
            } else {
                format!("{op} (domain {domain})")
            });
        }
    }
    out
}

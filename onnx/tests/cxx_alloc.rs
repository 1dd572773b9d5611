//! Heap allocations inside the engines, C++ included, per run and per tick after warm-up.
//!
//! A Rust `#[global_allocator]` sees only Rust allocations; ONNX Runtime's C++ (`operator new` →
//! `malloc`) goes straight to glibc. This test binary therefore interposes the C allocator for the
//! whole process: it defines `malloc`, `calloc`, `realloc`, `free`, `posix_memalign`,
//! `aligned_alloc`, `memalign`, `valloc` and `pvalloc` itself, forwarding to glibc's `__libc_*`
//! entry points. Symbols of the executable take precedence over libc's for every shared object,
//! `dlopen`ed `libonnxruntime.so` included, and Rust's `System` allocator calls them too, so the
//! counts cover C, C++ and Rust alike. Counting allocates nothing: a global "armed" flag, the armed
//! thread's `pthread_self()` and static atomics (allocations on the armed thread vs on any other
//! thread while armed).
//!
//! Positive controls: a `malloc` from Rust is counted; building the ONNX Runtime sessions counts
//! thousands of allocations (so the interposer really sees libonnxruntime's C++).
//!
//! ort's API is process-global, so the parent test re-executes this binary per case
//! (`AWM_CXX_ALLOC_CHILD=ort|ort_options|tract`, test `child`):
//! - `ort`: the production path (`Pipeline`, pre-allocated I/O, the crate's session options);
//! - `ort_options`: the same graphs as raw sessions with other ONNX Runtime session options
//!   (memory pattern off, CPU arena off, `session.use_env_allocators`), to see which one changes the
//!   per-run count;
//! - `tract`: the tract engine (its counts include Rust allocations of ort-tract and tract).
//!
//! The ONNX Runtime cases need `ORT_DYLIB_PATH`; without it they print a loud SKIP and pass, or
//! fail under `CI=true` (`awm_tests::skip_or_fail`).

use std::ffi::{CString, c_char, c_void};
use std::path::{Path, PathBuf};
use std::process::Command;

use awm_onnx::{
    Contract, EngineConfig, EngineKind, GraphId, Pipeline, PipelineConfig, TickInput, TickOutput,
};

// ---------------------------------------------------------------------------------------------
// The interposer (shared with the streamer's test: `awm_core::c_alloc`).

awm_core::c_alloc_interposer!();

use awm_core::c_alloc::{CCounts as Counts, counted};

/// Serialises the armed sections of this process (the globals are shared).
static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

// ---------------------------------------------------------------------------------------------
// Helpers.

fn bundled() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models/realtime")
}

fn ort_path() -> Option<PathBuf> {
    std::env::var_os("ORT_DYLIB_PATH")
        .filter(|p| !p.is_empty())
        .map(PathBuf::from)
}

fn loud_skip(what: &str) {
    awm_tests::skip_or_fail(format!(
        "ORT_DYLIB_PATH is not set: {what} was NOT measured \
         (set it to libonnxruntime.so.1.31.1 from the PyPI wheel onnxruntime==1.31.1)"
    ));
}

/// Runs each graph `n` times after the pipeline's warm-up and returns the counts per run.
fn per_run(p: &mut Pipeline, g: GraphId, n: usize) -> Vec<Counts> {
    let s = p.session_mut(g);
    (0..n).map(|_| counted(|| s.run().unwrap()).1).collect()
}

fn ticks(p: &mut Pipeline, inp: &TickInput<'_>, out: &mut TickOutput, n: usize) -> Vec<Counts> {
    (0..n)
        .map(|_| counted(|| p.tick(inp, out).unwrap()).1)
        .collect()
}

fn show(label: &str, c: &[Counts]) -> String {
    let mine: Vec<u64> = c.iter().map(|c| c.mine).collect();
    let other: Vec<u64> = c.iter().map(|c| c.other).collect();
    let frees: Vec<u64> = c.iter().map(|c| c.frees).collect();
    format!("{label:36} allocs {mine:?}  frees {frees:?}  other threads {other:?}")
}

/// Constant per run (after the first measured one) and at most `bound`; returns the count.
fn assert_steady(label: &str, c: &[Counts], bound: u64) -> u64 {
    let tail = &c[1..];
    assert!(
        tail.iter().all(|x| x.mine == tail[0].mine),
        "{label}: allocations per run not constant after warm-up: {c:?}"
    );
    assert!(
        c.iter().all(|x| x.mine <= bound),
        "{label}: more than {bound} allocations per run: {c:?}"
    );
    assert!(
        c.iter().all(|x| x.other == 0),
        "{label}: allocations on other threads (a thread pool woke up?): {c:?}"
    );
    tail[0].mine
}

fn run_child(case: &str) -> String {
    let exe = std::env::current_exe().unwrap();
    let out = Command::new(exe)
        .args(["--exact", "child", "--nocapture", "--test-threads", "1"])
        .env("AWM_CXX_ALLOC_CHILD", case)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("---- child {case} ----\n{text}");
    assert!(out.status.success(), "child {case} failed:\n{text}");
    text
}

// ---------------------------------------------------------------------------------------------
// Tests (parent side).

#[test]
fn interposer_counts_c_and_rust_allocations() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    // SAFETY: plain malloc/free through the C symbols (our interposer).
    let ((), c) = counted(|| unsafe {
        // black_box: LLVM would otherwise elide the malloc/free pair.
        let p = std::hint::black_box(libc_malloc(std::hint::black_box(64)));
        assert!(!p.is_null());
        libc_free(std::hint::black_box(p));
    });
    assert_eq!((c.mine, c.frees), (1, 1), "C malloc not counted: {c:?}");
    let (v, c) = counted(|| vec![1u8; 1000]);
    assert_eq!(c.mine, 1, "Rust Vec allocation not counted: {c:?}");
    drop(v);
    let (_, c) = counted(|| std::thread::spawn(|| vec![0u8; 10]).join().unwrap());
    assert!(c.other >= 1, "allocation on another thread not seen: {c:?}");
}

unsafe extern "C" {
    #[link_name = "malloc"]
    fn libc_malloc(n: usize) -> *mut c_void;
    #[link_name = "free"]
    fn libc_free(p: *mut c_void);
}

#[test]
fn onnx_runtime_allocations_per_run() {
    if ort_path().is_none() {
        loud_skip("ONNX Runtime's C++ allocations");
        return;
    }
    let a = run_child("ort");
    assert!(a.contains("ORT-RESULT"), "{a}");
    let b = run_child("ort_options");
    assert!(b.contains("OPTIONS-RESULT"), "{b}");
}

#[test]
fn tract_allocations_per_run() {
    let t = run_child("tract");
    assert!(t.contains("TRACT-RESULT"), "{t}");
}

// ---------------------------------------------------------------------------------------------
// Children (one engine per process).

#[test]
fn child() {
    let Some(case) = std::env::var_os("AWM_CXX_ALLOC_CHILD") else {
        return; // not a child run
    };
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    match case.to_str().unwrap() {
        "ort" => child_pipeline(EngineKind::OnnxRuntime),
        "tract" => child_pipeline(EngineKind::Tract),
        "ort_options" => child_options(),
        c => panic!("unknown child case {c}"),
    }
}

fn child_pipeline(engine: EngineKind) {
    let cfg = PipelineConfig {
        engine: EngineConfig {
            engine,
            ort_library: ort_path(),
            ..EngineConfig::default()
        },
        model_dir: bundled(),
        ..PipelineConfig::default()
    };
    let (p, load) = counted(|| Pipeline::load(&cfg));
    let mut p = p.unwrap();
    eprintln!(
        "{}: Pipeline::load (6 sessions + warm-up): {} allocations on this thread, {} on others",
        engine.name(),
        load.mine,
        load.other
    );
    // Positive control: session creation must be seen (C++ for ONNX Runtime).
    assert!(
        load.mine + load.other > 1000,
        "interposer did not see the engine's allocations: {load:?}"
    );
    let (spec, image, fc) = (
        vec![0.1_f32; 128 * 128],
        vec![0.2_f32; 3 * 224 * 224],
        vec![0.01_f32; 32 * 6],
    );
    let inp = TickInput {
        spec: &spec,
        image: &image,
        frame_cond: &fc,
    };
    let mut out = p.new_output();
    for _ in 0..5 {
        p.tick(&inp, &mut out).unwrap();
    }
    // Bounds: ONNX Runtime with our pre-allocated I/O is expected to be small and constant; tract
    // allocates its intermediates and ort-tract clones inputs and boxes outputs.
    let bound = if engine == EngineKind::OnnxRuntime {
        2000
    } else {
        5000
    };
    let mut per = Vec::new();
    for g in GraphId::ALL {
        let c = per_run(&mut p, g, 12);
        eprintln!("{}", show(&format!("{} {g} run()", engine.name()), &c));
        per.push((g, assert_steady(g.name(), &c, bound)));
    }
    let c = ticks(&mut p, &inp, &mut out, 6);
    eprintln!(
        "{}",
        show(
            &format!(
                "{} tick ({}+{} Euler)",
                engine.name(),
                p.world_steps(),
                p.policy_steps()
            ),
            &c
        )
    );
    let tick = assert_steady("tick", &c, bound * 20);
    let expect: u64 = per
        .iter()
        .map(|&(g, n)| {
            n * match g {
                GraphId::WorldModelField => u64::from(p.world_steps()),
                GraphId::PolicyField => u64::from(p.policy_steps()),
                _ => 1,
            }
        })
        .sum();
    let tag = if engine == EngineKind::OnnxRuntime {
        "ORT-RESULT"
    } else {
        "TRACT-RESULT"
    };
    eprintln!(
        "{tag} {}: per run {:?}; per tick {tick} (Σ runs × steps = {expect})",
        engine.name(),
        per.iter()
            .map(|(g, n)| format!("{g}={n}"))
            .collect::<Vec<_>>()
    );
    assert_eq!(
        tick, expect,
        "the tick allocates outside the graph runs (or a run count differs inside the tick)"
    );
}

// ---- raw ONNX Runtime sessions with other options -------------------------------------------

struct Raw {
    session: ort::session::Session,
    _names: Vec<CString>,
    in_names: Vec<*const c_char>,
    out_names: Vec<*const c_char>,
    _tensors: Vec<ort::value::Tensor<f32>>,
    ins: Vec<*const ort::sys::OrtValue>,
    outs: Vec<*mut ort::sys::OrtValue>,
    outs_own: Vec<*mut ort::sys::OrtValue>,
}

impl Raw {
    fn run(&mut self) {
        use ort::AsPointer;
        self.outs.copy_from_slice(&self.outs_own);
        let api = ort::api();
        // SAFETY: arrays owned by self of the stated lengths, live session.
        let st = unsafe {
            (api.Run)(
                self.session.ptr().cast_mut(),
                std::ptr::null(),
                self.in_names.as_ptr(),
                self.ins.as_ptr(),
                self.ins.len(),
                self.out_names.as_ptr(),
                self.out_names.len(),
                self.outs.as_mut_ptr(),
            )
        };
        assert!(st.0.is_null(), "Run failed");
        assert_eq!(
            self.outs, self.outs_own,
            "ORT replaced a pre-allocated output"
        );
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Variant {
    /// The crate's options (level 3, 1 intra / 1 inter thread, sequential, no spinning).
    Crate,
    /// + DisableMemPattern.
    NoMemPattern,
    /// + DisableCpuMemArena.
    NoArena,
    /// + DisableCpuMemArena + DisableMemPattern.
    NoArenaNoPattern,
    /// + session.use_env_allocators = 1 with a registered shared CPU arena allocator.
    EnvAllocators,
}

fn raw_session(
    env: &ort::environment::Environment,
    contract: &Contract,
    g: GraphId,
    v: Variant,
) -> Raw {
    use ort::AsPointer;
    use ort::session::Session;
    use ort::session::builder::GraphOptimizationLevel;
    let (meta, bytes) = contract
        .check_file(g.name(), &bundled().join(format!("{}.onnx", g.name())))
        .unwrap();
    let mut b = Session::builder(env)
        .unwrap()
        .with_optimization_level(GraphOptimizationLevel::Level3)
        .unwrap()
        .with_intra_threads(1)
        .unwrap()
        .with_inter_threads(1)
        .unwrap()
        .with_parallel_execution(false)
        .unwrap()
        .with_intra_op_spinning(false)
        .unwrap()
        .with_inter_op_spinning(false)
        .unwrap();
    let api = ort::api();
    if matches!(v, Variant::NoMemPattern | Variant::NoArenaNoPattern) {
        b = b.with_memory_pattern(false).unwrap();
    }
    if matches!(v, Variant::NoArena | Variant::NoArenaNoPattern) {
        // SAFETY: live session options.
        let st = unsafe { (api.DisableCpuMemArena)(b.ptr_mut()) };
        assert!(st.0.is_null());
    }
    if v == Variant::EnvAllocators {
        b = b.with_env_allocators().unwrap();
    }
    let mut session = b.commit_from_memory(&bytes).unwrap();
    let _ = &mut session;
    let mut names = Vec::new();
    let mut in_names = Vec::new();
    let mut out_names = Vec::new();
    let mut tensors = Vec::new();
    let mut ins = Vec::new();
    let mut outs_own = Vec::new();
    for (name, shape) in &meta.inputs {
        let c = CString::new(name.as_str()).unwrap();
        in_names.push(c.as_ptr());
        names.push(c);
        let n: usize = shape.iter().product();
        let t = ort::value::Tensor::from_array((shape.clone(), vec![0.1_f32; n])).unwrap();
        ins.push(t.ptr());
        tensors.push(t);
    }
    for (name, shape) in &meta.outputs {
        let c = CString::new(name.as_str()).unwrap();
        out_names.push(c.as_ptr());
        names.push(c);
        let n: usize = shape.iter().product();
        let mut t = ort::value::Tensor::from_array((shape.clone(), vec![0.0_f32; n])).unwrap();
        outs_own.push(t.ptr_mut());
        tensors.push(t);
    }
    let outs = outs_own.clone();
    Raw {
        session,
        _names: names,
        in_names,
        out_names,
        _tensors: tensors,
        ins,
        outs,
        outs_own,
    }
}

/// Installs ONNX Runtime the way awm-onnx does (its `Runtime` keeps the `Environment` private,
/// so this child does it itself) and returns the environment.
fn install_ort(path: &Path) -> ort::environment::Environment {
    ort::init_from(path).unwrap();
    // SAFETY: the library stays loaded (forgotten); OrtGetApiBase's documented signature.
    let lib = unsafe { libloading::Library::new(path) }.unwrap();
    type GetBase = unsafe extern "C" fn() -> *const ort::sys::OrtApiBase;
    // SAFETY: as above.
    let get: libloading::Symbol<GetBase> = unsafe { lib.get(b"OrtGetApiBase") }.unwrap();
    // SAFETY: C entry points of ONNX Runtime.
    let api = unsafe { ((*get()).GetApi)(ort::sys::ORT_API_VERSION) };
    assert!(!api.is_null());
    std::mem::forget(lib);
    // SAFETY: a static OrtApi of at least ORT_API_VERSION.
    assert!(ort::set_api(unsafe { std::ptr::read(api) }));
    ort::init()
        .with_name("cxx_alloc")
        .with_telemetry(false)
        .build()
        .unwrap()
}

fn child_options() {
    use ort::AsPointer;
    let Some(path) = ort_path() else {
        loud_skip("ONNX Runtime session options");
        return;
    };
    let env = install_ort(&path);
    let api = ort::api();
    // A shared CPU arena allocator for the use_env_allocators variant.
    {
        let mut mi = std::ptr::null_mut();
        // SAFETY: documented C calls; outputs written by ORT.
        unsafe {
            let st = (api.CreateCpuMemoryInfo)(
                ort::sys::OrtAllocatorType::OrtArenaAllocator,
                ort::sys::OrtMemType::OrtMemTypeDefault,
                &mut mi,
            );
            assert!(st.0.is_null());
            let st = (api.CreateAndRegisterAllocator)(env.ptr().cast_mut(), mi, std::ptr::null());
            assert!(st.0.is_null(), "CreateAndRegisterAllocator failed");
            (api.ReleaseMemoryInfo)(mi);
        }
    }
    let contract = Contract::embedded().unwrap();
    let variants = [
        Variant::Crate,
        Variant::NoMemPattern,
        Variant::NoArena,
        Variant::NoArenaNoPattern,
        Variant::EnvAllocators,
    ];
    let mut lines = Vec::new();
    for v in variants {
        let mut row = Vec::new();
        for g in GraphId::ALL {
            let mut r = raw_session(&env, &contract, g, v);
            for _ in 0..5 {
                r.run();
            }
            let c: Vec<Counts> = (0..10).map(|_| counted(|| r.run()).1).collect();
            let mine: Vec<u64> = c.iter().map(|c| c.mine).collect();
            let constant = mine[1..].iter().all(|&m| m == mine[1]);
            row.push(format!(
                "{g}={}{}",
                mine[1],
                if constant { "" } else { "(varies)" }
            ));
            if !constant {
                eprintln!("  {v:?} {g}: {mine:?}");
            }
        }
        let line = format!("OPTIONS-RESULT {v:?}: {}", row.join(" "));
        eprintln!("{line}");
        lines.push(line);
    }
}

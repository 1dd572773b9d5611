//! Real-time settings of the control thread: SCHED_FIFO priority, `mlockall`, CPU affinity and a
//! `/dev/cpu_dma_latency` request.
//!
//! [`apply_rt`] applies each setting that the [`RtConfig`] asks for and reports, per setting, whether
//! it was applied, not permitted (with the errno text) or failed for another reason — it never
//! panics and never fails silently. The scheduling policy and the affinity are **per thread** on
//! Linux: call [`apply_rt`] on the thread that runs the loop (threads it spawns afterwards inherit
//! both). `mlockall` and the DMA-latency request are process-wide.

use std::fmt;
use std::fs::File;
use std::io::{self, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};

/// Where the kernel's CPU DMA-latency PM QoS request lives.
pub const CPU_DMA_LATENCY_PATH: &str = "/dev/cpu_dma_latency";

/// The real-time settings of the daemon (the `[rt]` table of its configuration).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RtConfig {
    /// Run the calling thread under SCHED_FIFO at this priority (1..=99). `None`: leave the policy.
    pub sched_fifo_priority: Option<u8>,
    /// Lock all current and future pages into RAM (`mlockall(MCL_CURRENT | MCL_FUTURE)`).
    pub mlockall: bool,
    /// Pin the calling thread to these CPUs. `None`: leave the affinity.
    pub cpu_affinity: Option<Vec<usize>>,
    /// Hold `/dev/cpu_dma_latency` open with this value (µs; 0 keeps the CPUs out of deep C-states)
    /// for as long as the returned guard lives. `None`: no request.
    pub cpu_dma_latency_us: Option<u32>,
    /// The period waker sleeps to (deadline − this many µs) and spins on the clock for the rest;
    /// 0 disables spinning. Applied by [`crate::period::Periodic`], only reported here.
    pub spin_before_deadline_us: u32,
}

/// Why a real-time setting could not be applied.
#[derive(Debug, thiserror::Error)]
pub enum RtError {
    /// A system call failed.
    #[error("{what}: {call} failed: {source}")]
    Syscall {
        /// The setting being applied (e.g. "SCHED_FIFO priority 80").
        what: String,
        /// The system call.
        call: &'static str,
        /// The errno, as an `io::Error` (its text names the errno).
        #[source]
        source: io::Error,
    },
    /// The priority is outside what the kernel accepts for SCHED_FIFO.
    #[error("SCHED_FIFO priority {priority} is outside {min}..={max}")]
    InvalidPriority {
        /// The requested priority.
        priority: u8,
        /// The lowest valid priority.
        min: i32,
        /// The highest valid priority.
        max: i32,
    },
    /// A CPU index is beyond what a `cpu_set_t` can hold or the list is empty.
    #[error("CPU affinity {cpus:?}: {reason}")]
    InvalidCpuSet {
        /// The requested CPUs.
        cpus: Vec<usize>,
        /// What is wrong with them.
        reason: String,
    },
    /// Opening or writing the DMA-latency device failed.
    #[error("cpu_dma_latency {value_us} µs: {op} {path} failed: {source}")]
    DmaLatency {
        /// The requested latency.
        value_us: u32,
        /// "open" or "write".
        op: &'static str,
        /// The device path.
        path: String,
        /// The errno.
        #[source]
        source: io::Error,
    },
}

impl RtError {
    /// The OS errno behind the error, if there is one.
    pub fn errno(&self) -> Option<i32> {
        match self {
            RtError::Syscall { source, .. } | RtError::DmaLatency { source, .. } => {
                source.raw_os_error()
            }
            _ => None,
        }
    }

    /// Whether the error means "the process may not do this" (EPERM / EACCES, or mlockall's
    /// ENOMEM beyond RLIMIT_MEMLOCK) rather than a bad request or a missing facility.
    pub fn is_permission(&self) -> bool {
        match self.errno() {
            Some(libc::EPERM) | Some(libc::EACCES) => true,
            Some(libc::ENOMEM) => matches!(
                self,
                RtError::Syscall {
                    call: "mlockall",
                    ..
                }
            ),
            _ => false,
        }
    }
}

/// The outcome of one setting.
#[derive(Debug)]
pub enum Outcome {
    /// The configuration did not ask for it.
    NotRequested,
    /// Applied; the text says what is now in force.
    Applied(String),
    /// The process lacks the privilege (capability, rlimit, file permission); the error carries the
    /// errno text.
    NotPermitted(RtError),
    /// Failed for another reason (invalid value, missing device, ...).
    Failed(RtError),
}

impl Outcome {
    fn from_result(r: Result<String, RtError>) -> Self {
        match r {
            Ok(s) => Outcome::Applied(s),
            Err(e) if e.is_permission() => Outcome::NotPermitted(e),
            Err(e) => Outcome::Failed(e),
        }
    }

    /// Whether the setting is in force.
    pub fn is_applied(&self) -> bool {
        matches!(self, Outcome::Applied(_))
    }

    /// Whether the setting was asked for and is not in force.
    pub fn is_problem(&self) -> bool {
        matches!(self, Outcome::NotPermitted(_) | Outcome::Failed(_))
    }
}

impl fmt::Display for Outcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Outcome::NotRequested => write!(f, "not requested"),
            Outcome::Applied(s) => write!(f, "applied ({s})"),
            Outcome::NotPermitted(e) => write!(f, "NOT PERMITTED: {e}"),
            Outcome::Failed(e) => write!(f, "FAILED: {e}"),
        }
    }
}

/// Holds a `/dev/cpu_dma_latency` request: the kernel honours it while the file stays open and
/// drops it when the guard is dropped (or the process exits).
#[derive(Debug)]
pub struct DmaLatencyGuard {
    _file: File,
    value_us: u32,
}

impl DmaLatencyGuard {
    /// The requested latency in µs.
    pub fn value_us(&self) -> u32 {
        self.value_us
    }
}

/// What [`apply_rt`] did, setting by setting.
#[derive(Debug)]
pub struct RtReport {
    /// SCHED_FIFO priority of the calling thread.
    pub sched_fifo: Outcome,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
    pub mlockall: Outcome,
    /// CPU affinity of the calling thread.
    pub cpu_affinity: Outcome,
    /// The `/dev/cpu_dma_latency` request.
    pub cpu_dma_latency: Outcome,
    /// The spin margin the period waker will use (µs), echoed for the log.
    pub spin_before_deadline_us: u32,
    /// Keep this alive for the process lifetime: dropping it withdraws the DMA-latency request.
    pub dma_latency_guard: Option<DmaLatencyGuard>,
}

impl RtReport {
    /// Whether every requested setting is in force.
    pub fn all_applied(&self) -> bool {
        !self.settings().iter().any(|(_, o)| o.is_problem())
    }

    /// The settings with their names, for logging.
    pub fn settings(&self) -> [(&'static str, &Outcome); 4] {
        [
            ("sched_fifo_priority", &self.sched_fifo),
            ("mlockall", &self.mlockall),
            ("cpu_affinity", &self.cpu_affinity),
            ("cpu_dma_latency_us", &self.cpu_dma_latency),
        ]
    }
}

impl fmt::Display for RtReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (name, o) in self.settings() {
            writeln!(f, "{name}: {o}")?;
        }
        write!(
            f,
            "spin_before_deadline_us: {}",
            self.spin_before_deadline_us
        )
    }
}

/// Applies every setting `cfg` asks for (to the calling thread, or the process where the setting
/// is process-wide) and reports each outcome. Never panics.
pub fn apply_rt(cfg: &RtConfig) -> RtReport {
    let mlockall = if cfg.mlockall {
        Outcome::from_result(lock_all_memory().map(|()| "MCL_CURRENT | MCL_FUTURE".into()))
    } else {
        Outcome::NotRequested
    };
    let cpu_affinity = match &cfg.cpu_affinity {
        Some(cpus) => {
            Outcome::from_result(set_affinity(cpus).map(|()| format!("calling thread on {cpus:?}")))
        }
        None => Outcome::NotRequested,
    };
    let sched_fifo = match cfg.sched_fifo_priority {
        Some(p) => Outcome::from_result(
            set_fifo_priority(p).map(|()| format!("calling thread SCHED_FIFO {p}")),
        ),
        None => Outcome::NotRequested,
    };
    let (cpu_dma_latency, dma_latency_guard) = match cfg.cpu_dma_latency_us {
        Some(us) => match request_cpu_dma_latency(us) {
            Ok(g) => (
                Outcome::Applied(format!("{us} µs held open on {CPU_DMA_LATENCY_PATH}")),
                Some(g),
            ),
            Err(e) => (Outcome::from_result(Err(e)), None),
        },
        None => (Outcome::NotRequested, None),
    };
    RtReport {
        sched_fifo,
        mlockall,
        cpu_affinity,
        cpu_dma_latency,
        spin_before_deadline_us: cfg.spin_before_deadline_us,
        dma_latency_guard,
    }
}

fn last_os_error(what: String, call: &'static str) -> RtError {
    RtError::Syscall {
        what,
        call,
        source: io::Error::last_os_error(),
    }
}

/// Puts the calling thread under SCHED_FIFO at `priority`.
pub fn set_fifo_priority(priority: u8) -> Result<(), RtError> {
    // SAFETY: plain queries without pointers.
    let (min, max) = unsafe {
        (
            libc::sched_get_priority_min(libc::SCHED_FIFO),
            libc::sched_get_priority_max(libc::SCHED_FIFO),
        )
    };
    if i32::from(priority) < min || i32::from(priority) > max {
        return Err(RtError::InvalidPriority { priority, min, max });
    }
    let param = libc::sched_param {
        sched_priority: i32::from(priority),
    };
    // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc != 0 {
        return Err(last_os_error(
            format!("SCHED_FIFO priority {priority}"),
            "sched_setscheduler",
        ));
    }
    Ok(())
}

/// Puts the calling thread back under SCHED_OTHER (nice unchanged).
pub fn set_normal_policy() -> Result<(), RtError> {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: as in `set_fifo_priority`.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) };
    if rc != 0 {
        return Err(last_os_error("SCHED_OTHER".into(), "sched_setscheduler"));
    }
    Ok(())
}

/// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
pub fn lock_all_memory() -> Result<(), RtError> {
    // SAFETY: no pointers involved.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc != 0 {
        return Err(last_os_error("lock all memory".into(), "mlockall"));
    }
    Ok(())
}

/// Pins the calling thread to `cpus`.
pub fn set_affinity(cpus: &[usize]) -> Result<(), RtError> {
    let max = 8 * std::mem::size_of::<libc::cpu_set_t>();
    if cpus.is_empty() {
        return Err(RtError::InvalidCpuSet {
            cpus: cpus.to_vec(),
            reason: "empty list".into(),
        });
    }
    if let Some(&c) = cpus.iter().find(|&&c| c >= max) {
        return Err(RtError::InvalidCpuSet {
            cpus: cpus.to_vec(),
            reason: format!("CPU {c} is beyond cpu_set_t's {max} CPUs"),
        });
    }
    // SAFETY: an all-zero cpu_set_t is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &c in cpus {
        // SAFETY: `c < max` was checked above.
        unsafe { libc::CPU_SET(c, &mut set) };
    }
    // SAFETY: `set` is a valid cpu_set_t of the size passed; pid 0 is the calling thread.
    let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
    if rc != 0 {
        // EINVAL here means none of the CPUs is online/allowed.
        return Err(last_os_error(
            format!("CPU affinity {cpus:?}"),
            "sched_setaffinity",
        ));
    }
    Ok(())
}

/// Opens `/dev/cpu_dma_latency` and writes `value_us` (a native-endian `i32`, the kernel's binary
/// format); the request lasts while the guard lives.
pub fn request_cpu_dma_latency(value_us: u32) -> Result<DmaLatencyGuard, RtError> {
    request_cpu_dma_latency_at(Path::new(CPU_DMA_LATENCY_PATH), value_us)
}

/// [`request_cpu_dma_latency`] on another path (tests).
pub fn request_cpu_dma_latency_at(path: &Path, value_us: u32) -> Result<DmaLatencyGuard, RtError> {
    let err = |op, source| RtError::DmaLatency {
        value_us,
        op,
        path: path.display().to_string(),
        source,
    };
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .map_err(|e| err("open", e))?;
    let v = i32::try_from(value_us).unwrap_or(i32::MAX);
    file.write_all(&v.to_ne_bytes())
        .map_err(|e| err("write", e))?;
    Ok(DmaLatencyGuard {
        _file: file,
        value_us,
    })
}

/// A scheduling policy as the kernel reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Policy {
    /// SCHED_OTHER (the default time-sharing policy).
    Other,
    /// SCHED_FIFO.
    Fifo,
    /// SCHED_RR.
    RoundRobin,
    /// SCHED_BATCH.
    Batch,
    /// SCHED_IDLE.
    Idle,
    /// Anything else (SCHED_DEADLINE, ...), by number.
    Unknown(i32),
}

/// The calling thread's scheduling state, read back from the kernel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchedState {
    /// The policy.
    pub policy: Policy,
    /// The real-time priority (0 for the non-RT policies).
    pub priority: i32,
    /// The CPUs the thread may run on.
    pub affinity: Vec<usize>,
}

/// Reads the calling thread's policy, priority and affinity.
pub fn current_sched() -> Result<SchedState, RtError> {
    // SAFETY: pid 0 is the calling thread.
    let p = unsafe { libc::sched_getscheduler(0) };
    if p < 0 {
        return Err(last_os_error("read policy".into(), "sched_getscheduler"));
    }
    let policy = match p {
        libc::SCHED_OTHER => Policy::Other,
        libc::SCHED_FIFO => Policy::Fifo,
        libc::SCHED_RR => Policy::RoundRobin,
        libc::SCHED_BATCH => Policy::Batch,
        libc::SCHED_IDLE => Policy::Idle,
        n => Policy::Unknown(n),
    };
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: `param` is writable.
    if unsafe { libc::sched_getparam(0, &mut param) } != 0 {
        return Err(last_os_error("read priority".into(), "sched_getparam"));
    }
    // SAFETY: all-zero is the empty set; the kernel fills it.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: `set` is writable and of the size passed.
    if unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) } != 0
    {
        return Err(last_os_error("read affinity".into(), "sched_getaffinity"));
    }
    let max = 8 * std::mem::size_of::<libc::cpu_set_t>();
    // SAFETY: `c < max`; CPU_ISSET only reads the set.
    let affinity = (0..max)
        .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
        .collect();
    Ok(SchedState {
        policy,
        priority: param.sched_priority,
        affinity,
    })
}

/// Whether the process's memory is locked (`VmLck` in `/proc/self/status` is non-zero), for tests.
pub fn memory_locked_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmLck:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

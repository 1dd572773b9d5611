//! `hear_act`: hear → act latency of the running daemon. A click (a short burst of loud noise)
//! is written into the FIFO of a fake ALSA microphone (`scripts/alsa-fifo-mic`'s `.asoundrc`,
//! the `file` plugin reading a FIFO that this process feeds in real time), `awmd` captures it on
//! its real device path (`[audio] source = "device"`) with a click bundle
//! (`onnx/python/click_models.py`: the chunk moves while one of the window's newest 8 frames is
//! loud, and is exactly zero otherwise), and this process receives `awm/twist_cmd` and
//! `awm/telemetry` as the arm driver would. The latency of a click: from the moment its first
//! sample was "heard" to the receipt of the first non-zero `TwistCommand` after it.
//!
//! ```text
//! hear_act --models DIR [--clicks N] [--awmd PATH] [--json PATH] [--gap-ms G] [--jitter-ms J]
//! ```
//!
//! Times (all `CLOCK_MONOTONIC`, shared with awmd):
//! * `t_a`: the write into the FIFO of the 441-sample period holding the click's first sample
//!   (the moment the sound card would hand that period over); the click's first sample sits at
//!   offset `j` in it, so it was heard at `t_s = t_a − (441 − j) / 44100 s`.
//! * `t_f`: the write of the period that completes the first fbank frame (25 ms, hop 10 ms)
//!   holding that sample: the same period when the frame ends in it, else the next one (assumes
//!   awmd's frame grid starts on a period boundary: it reads whole periods).
//! * the responding tick: among the telemetry of ticks that ran the models, the one whose chunk
//!   was ready last before the command was computed; wake = deadline + lateness, ready = wake +
//!   sense + audio + vision + infer + plan.
//! * `C`: the command's header timestamp (when the streamer computed it); `t_r`: its receipt here.
//!
//! Parts: ALSA period `t_a − t_s`, fbank hop `t_f − t_a`, wait for the tick `wake − t_f`
//! (front-end poll, the tick phase, and any tick that missed the click), inference `ready − wake`,
//! wait for the streamer `C − ready`, publish `t_r − C`; they add up to the total.

use std::fs::{File, OpenOptions};
use std::io::Write as _;
use std::os::fd::AsRawFd;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use awm_bench::Report;
use awm_core::MonotonicClock;
use awm_ipc::{AwmNode, IpcSettings, Telemetry, TwistCommand, services};

const USAGE: &str = "hear_act --models DIR [--clicks N] [--awmd PATH] [--json PATH] [--gap-ms G] [--jitter-ms J]\n\
  N clicks (default 200) into a fake ALSA microphone, G + U[0, J) ms apart (default 600 + 400),\n\
  through awmd (source = \"device\") with the click bundle DIR (onnx/python/click_models.py)";

const RATE: u32 = 44_100;
const PERIOD: usize = 441;
/// Offset in a period of the last sample of every fbank frame (frame k: samples
/// [441k, 441k + 1102), 1101 = 2·441 + 219).
const FRAME_LAST: usize = 219;
const STAGES_TO_CHUNK: [usize; 5] = [0, 1, 2, 3, 4]; // sense, audio, vision, infer, plan
/// A command at or below this (m/s, rad/s) is "still": the click bundle's quiet chunk is 0.
const STILL: f64 = 1e-9;

struct Opts {
    clicks: usize,
    models: PathBuf,
    awmd: Option<PathBuf>,
    json: Option<PathBuf>,
    gap_ms: f64,
    jitter_ms: f64,
    burst_ms: f64,
    amplitude: f64,
    noise: f64,
}

fn parse() -> Result<Opts> {
    let mut o = Opts {
        clicks: 200,
        models: PathBuf::new(),
        awmd: None,
        json: None,
        gap_ms: 600.0,
        jitter_ms: 400.0,
        burst_ms: 20.0,
        amplitude: 0.5,
        noise: 1e-4,
    };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut val = |name: &str| it.next().with_context(|| format!("{name} needs a value"));
        match a.as_str() {
            "--clicks" => o.clicks = val("--clicks")?.parse().context("--clicks")?,
            "--models" => o.models = val("--models")?.into(),
            "--awmd" => o.awmd = Some(val("--awmd")?.into()),
            "--json" => o.json = Some(val("--json")?.into()),
            "--gap-ms" => o.gap_ms = val("--gap-ms")?.parse().context("--gap-ms")?,
            "--jitter-ms" => o.jitter_ms = val("--jitter-ms")?.parse().context("--jitter-ms")?,
            "-h" | "--help" => {
                println!("{USAGE}");
                std::process::exit(0);
            }
            other => bail!("unknown argument {other}\n{USAGE}"),
        }
    }
    if o.clicks == 0 {
        bail!("--clicks must be positive");
    }
    if o.models.as_os_str().is_empty() {
        bail!("--models DIR is required (make it with onnx/python/click_models.py)\n{USAGE}");
    }
    if !o.models.join("manifest.json").is_file() {
        bail!(
            "--models {}: no manifest.json (make the bundle with onnx/python/click_models.py)",
            o.models.display()
        );
    }
    let gap_ok = o.gap_ms.is_finite() && o.gap_ms >= 300.0;
    let jitter_ok = o.jitter_ms.is_finite() && o.jitter_ms >= 50.0;
    if !gap_ok || !jitter_ok {
        bail!(
            "--gap-ms must be >= 300 (the response must end first) and --jitter-ms >= 50 (one tick period: random phase)"
        );
    }
    Ok(o)
}

fn root() -> Result<PathBuf> {
    Ok(Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .context("workspace root")?
        .to_path_buf())
}

struct Kill(Child);

impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The shipped configuration with the microphone on the fake device, the click bundle and zero
/// policy noise (the quiet chunk exactly 0); everything else (50 ms period, 40 Hz streamer,
/// tract, no RT settings) as shipped.
fn config(dir: &Path, models: &Path) -> Result<PathBuf> {
    let root = root()?;
    let bundled = std::fs::read_to_string(root.join("daemon/config/awmd.toml"))
        .context("reading daemon/config/awmd.toml")?;
    let wav_line = "wav = \"audio/tests/golden/chirp_200_4000_2s.f32.wav\"";
    let model_line = "model_dir = \"onnx/models/realtime\"";
    if !bundled.contains(wav_line) || !bundled.contains(model_line) {
        bail!(
            "daemon/config/awmd.toml no longer has `{wav_line}` and `{model_line}`: update hear_act's config()"
        );
    }
    let models = models
        .canonicalize()
        .with_context(|| format!("--models {}", models.display()))?;
    let text = bundled
        .replace(
            wav_line,
            &format!(
                "source = \"device\"\ndevice = \"mic\"\nsample_rate = {RATE}\nformat = \"i16\"\n\
                 buffer_frames = {PERIOD}"
            ),
        )
        .replace(
            model_line,
            &format!(
                "model_dir = \"{}\"\npolicy_noise = \"zero\"",
                models.display()
            ),
        )
        .replace("\"calib/", &format!("\"{}/calib/", root.display()));
    let p = dir.join("awmd-hear-act.toml");
    std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
    Ok(p)
}

/// One click as the feeder wrote it.
#[derive(Debug, Clone, Copy, Default)]
struct Click {
    /// Heard: its first sample's capture time, ns.
    t_s: u64,
    /// Its period's write, ns.
    t_a: u64,
    /// The write completing its first frame, ns (0 until written).
    t_f: u64,
    /// Bytes in the FIFO right after its period's write (a standing backlog would delay it).
    backlog: usize,
}

#[derive(Default)]
struct Shared {
    clicks: Vec<Click>,
    max_backlog: usize,
    late_writes: u64,
    dropped_periods: u64,
}

/// xorshift64*: the background noise and the click phases.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn fionread(f: &File) -> usize {
    let mut n: libc::c_int = 0;
    // SAFETY: FIONREAD writes one int into `n`; the fd is live.
    let r = unsafe { libc::ioctl(f.as_raw_fd(), libc::FIONREAD, &mut n) };
    if r == 0 { n.max(0) as usize } else { 0 }
}

struct FeedPlan {
    clicks: usize,
    gap: f64,
    jitter: f64,
    burst: usize,
    amplitude: f64,
    noise: f64,
}

/// Writes one period per 10 ms into the FIFO (absolute schedule), clicks once `start` is set.
fn feed(
    fifo: File,
    plan: FeedPlan,
    start: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    shared: Arc<Mutex<Shared>>,
) {
    let mut fifo = fifo;
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let period = Duration::from_nanos(PERIOD as u64 * 1_000_000_000 / RATE as u64);
    let mut due = Instant::now();
    let mut buf = vec![0u8; PERIOD * 2];
    let mut sample: u64 = 0; // index of the next sample written
    let mut next_click: Option<u64> = None;
    let mut click_end: u64 = 0;
    let mut sent = 0usize;
    // A click whose first frame ends in the next period: fill its t_f at that write.
    let mut pending_frame: Option<usize> = None;
    while !stop.load(Ordering::Relaxed) {
        if next_click.is_none() && sent < plan.clicks && start.load(Ordering::Relaxed) {
            let gap_s = plan.gap + plan.jitter * rng.unit();
            next_click = Some(sample + (gap_s * RATE as f64) as u64);
        }
        let mut onset = None;
        for i in 0..PERIOD {
            let s = sample + i as u64;
            if next_click == Some(s) {
                onset = Some(i);
                click_end = s + plan.burst as u64;
                next_click = None;
                sent += 1;
            }
            let mut x = plan.noise * (2.0 * rng.unit() - 1.0);
            if s < click_end {
                x += plan.amplitude * (2.0 * rng.unit() - 1.0);
            }
            let v = (x * 32767.0).round().clamp(-32767.0, 32767.0) as i16;
            buf[2 * i..2 * i + 2].copy_from_slice(&v.to_le_bytes());
        }
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        let written = match fifo.write(&buf) {
            Ok(n) if n == buf.len() => true,
            Ok(_) => false,
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => false,
            Err(_) => false,
        };
        let t = MonotonicClock::now().nanos();
        let backlog = fionread(&fifo);
        {
            let mut sh = shared.lock().unwrap_or_else(|e| e.into_inner());
            if !written {
                sh.dropped_periods += 1;
            }
            if Instant::now() > due + period {
                sh.late_writes += 1;
            }
            sh.max_backlog = sh.max_backlog.max(backlog);
            if let Some(k) = pending_frame.take()
                && let Some(c) = sh.clicks.get_mut(k)
            {
                c.t_f = t;
            }
            if let Some(j) = onset {
                let heard = t.saturating_sub((PERIOD - j) as u64 * 1_000_000_000 / RATE as u64);
                sh.clicks.push(Click {
                    t_s: heard,
                    t_a: t,
                    t_f: if j <= FRAME_LAST { t } else { 0 },
                    backlog,
                });
                if j > FRAME_LAST {
                    pending_frame = Some(sh.clicks.len() - 1);
                }
            }
        }
        sample += PERIOD as u64;
        due += period;
        if Instant::now() > due + Duration::from_millis(100) {
            due = Instant::now(); // far behind (stopped): do not burst
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Cmd {
    recv: u64,
    computed: u64,
    moving: bool,
}

fn moving(c: &TwistCommand) -> bool {
    c.linear.iter().chain(&c.angular).any(|v| v.abs() > STILL)
}

fn main() -> Result<()> {
    let o = parse()?;
    let exe = std::env::current_exe()?;
    let bin_dir = exe.parent().context("bin dir")?.to_path_buf();
    let awmd = o.awmd.clone().unwrap_or_else(|| bin_dir.join("awmd"));
    if !awmd.is_file() {
        bail!(
            "{} missing: build it with `cargo build --release -p awm-daemon --bin awmd` \
             (scripts/bench-hear-act does)",
            awmd.display()
        );
    }
    let dir = std::env::temp_dir().join(format!("awm-bench-hear-act-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    // The fake microphone's .asoundrc and FIFO, from the script (one definition of the PCM).
    let mic = root()?.join("scripts/alsa-fifo-mic");
    let out = Command::new(&mic)
        .arg(&dir)
        .args([
            "--name",
            "mic",
            "--rate",
            &RATE.to_string(),
            "--channels",
            "1",
        ])
        .args([
            "--format",
            "S16_LE",
            "--period",
            &PERIOD.to_string(),
            "--seconds",
            "0",
        ])
        .output()
        .with_context(|| format!("running {}", mic.display()))?;
    if !out.status.success() {
        bail!(
            "{} failed: {}",
            mic.display(),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    // O_RDWR: every PCM open finds a writer (never EOF); O_NONBLOCK: a full pipe drops a period
    // instead of blocking the schedule.
    let fifo = OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(dir.join("mic.fifo"))
        .context("opening the microphone FIFO")?;
    let cfg = config(&dir, &o.models)?;
    let settings = IpcSettings::new(
        dir.join("iceoryx2"),
        format!("bench_hear_act_{}", std::process::id()),
    );
    let node = AwmNode::open(&settings, "bench-hear-act")?;
    let twist = services::subscriber(&services::twist_cmd(&node)?)?;
    let tele = services::subscriber(&services::telemetry(&node)?)?;

    let start = Arc::new(AtomicBool::new(false));
    let stop = Arc::new(AtomicBool::new(false));
    let shared = Arc::new(Mutex::new(Shared::default()));
    let plan = FeedPlan {
        clicks: o.clicks,
        gap: o.gap_ms * 1e-3,
        jitter: o.jitter_ms * 1e-3,
        burst: (o.burst_ms * 1e-3 * RATE as f64) as usize,
        amplitude: o.amplitude,
        noise: o.noise,
    };
    let feeder = {
        let (start, stop, shared) = (start.clone(), stop.clone(), shared.clone());
        std::thread::Builder::new()
            .name("mic-feeder".into())
            .spawn(move || feed(fifo, plan, start, stop, shared))?
    };

    let log_path = dir.join("awmd.log");
    let log = File::create(&log_path)?;
    let mut awmd_proc = Kill(
        Command::new(&awmd)
            .arg("--config")
            .arg(&cfg)
            .env("HOME", &dir)
            .env_remove("ALSA_CONFIG_PATH")
            .env("AWM_IPC_ROOT", &settings.root_path)
            .env("AWM_IPC_NAMESPACE", &settings.namespace)
            .env("RUST_LOG", "info")
            .env_remove("NOTIFY_SOCKET")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .with_context(|| format!("starting {}", awmd.display()))?,
    );
    let alive = |p: &mut Kill| -> Result<()> {
        if let Some(st) = p.0.try_wait()? {
            bail!(
                "awmd exited ({st}); its log {}:\n{}",
                log_path.display(),
                std::fs::read_to_string(&log_path).unwrap_or_default()
            );
        }
        Ok(())
    };

    // Warm-up: until ticks run the models, then 2 s of steady state (the FIFO drained).
    let t0 = Instant::now();
    loop {
        alive(&mut awmd_proc)?;
        if let Some(t) = services::receive(&tele)?
            && t.stage_ns[awm_ipc::stage::INFER] > 0
        {
            break;
        }
        if t0.elapsed() > Duration::from_secs(120) {
            bail!(
                "awmd ran no model tick within 120 s; its log: {}",
                log_path.display()
            );
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let settle = Instant::now() + Duration::from_secs(2);
    while Instant::now() < settle {
        while services::receive(&tele)?.is_some() {}
        while services::receive(&twist)?.is_some() {}
        std::thread::sleep(Duration::from_millis(2));
    }
    shared.lock().unwrap_or_else(|e| e.into_inner()).max_backlog = 0;
    start.store(true, Ordering::Relaxed);
    eprintln!("hear_act: awmd ready, {} clicks ...", o.clicks);

    let mut cmds: Vec<Cmd> = Vec::new();
    let mut ticks: Vec<Telemetry> = Vec::new();
    let per_click = Duration::from_secs_f64((o.gap_ms + o.jitter_ms) * 1e-3 + 5.0);
    let mut deadline = Instant::now() + per_click;
    let mut seen = 0usize;
    let mut done_at: Option<Instant> = None;
    loop {
        while let Some(c) = services::receive(&twist)? {
            cmds.push(Cmd {
                recv: MonotonicClock::now().nanos(),
                computed: c.header.timestamp_ns,
                moving: moving(&c),
            });
        }
        while let Some(t) = services::receive(&tele)? {
            ticks.push(t);
        }
        let n = shared
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clicks
            .len();
        if n > seen {
            seen = n;
            deadline = Instant::now() + per_click;
            if seen.is_multiple_of(20) {
                eprintln!("hear_act: {seen}/{} clicks", o.clicks);
            }
        }
        if seen >= o.clicks && done_at.is_none() {
            done_at = Some(Instant::now());
        }
        if done_at.is_some_and(|d| d.elapsed() > Duration::from_millis(1500)) {
            break;
        }
        if Instant::now() > deadline {
            bail!("the feeder stopped clicking at {seen}/{}", o.clicks);
        }
        alive(&mut awmd_proc)?;
        std::thread::sleep(Duration::from_micros(200));
    }
    stop.store(true, Ordering::Relaxed);
    let _ = feeder.join();
    let sh = std::mem::take(&mut *shared.lock().unwrap_or_else(|e| e.into_inner()));

    // Per click: the response and its parts.
    let mut total = Vec::new();
    let mut parts: [Vec<u64>; 6] = Default::default();
    let (mut missed, mut not_quiet, mut no_tick, mut negative) = (0usize, 0usize, 0usize, 0usize);
    let mut tick_index = [0usize; 4]; // responding tick: 1st, 2nd, 3rd, later after t_f
    let model_ticks: Vec<(u64, u64, u64)> = ticks
        .iter()
        .filter(|t| t.stage_ns[awm_ipc::stage::INFER] > 0)
        .map(|t| {
            let wake = t.header.timestamp_ns.saturating_add_signed(t.lateness_ns);
            let work: u64 = STAGES_TO_CHUNK.iter().map(|&i| t.stage_ns[i]).sum();
            (t.header.timestamp_ns, wake, wake + work)
        })
        .collect();
    let period_ns = ticks.first().map_or(50_000_000, |t| t.period_ns);
    for (i, c) in sh.clicks.iter().enumerate() {
        let next = sh.clicks.get(i + 1).map_or(u64::MAX, |n| n.t_s);
        // Armed: the last command before the click was still.
        if cmds
            .iter()
            .rev()
            .find(|m| m.computed < c.t_s)
            .is_some_and(|m| m.moving)
        {
            not_quiet += 1;
            continue;
        }
        let Some(r) = cmds
            .iter()
            .find(|m| m.computed > c.t_s && m.computed < next && m.moving)
        else {
            missed += 1;
            continue;
        };
        let Some(&(d, wake, ready)) = model_ticks
            .iter()
            .filter(|(_, _, ready)| *ready <= r.computed)
            .max_by_key(|(_, _, ready)| *ready)
        else {
            no_tick += 1;
            continue;
        };
        let t_f = if c.t_f == 0 { c.t_a } else { c.t_f };
        if wake < t_f || r.computed < ready || r.recv < r.computed {
            negative += 1;
        }
        let first_deadline_after = model_ticks
            .iter()
            .map(|(d, _, _)| *d)
            .filter(|&d| d > t_f)
            .min()
            .unwrap_or(d);
        let k = (d.saturating_sub(first_deadline_after) + period_ns / 2) / period_ns.max(1);
        tick_index[(k as usize).min(3)] += 1;
        total.push(r.recv - c.t_s);
        parts[0].push(c.t_a - c.t_s);
        parts[1].push(t_f - c.t_a);
        parts[2].push(wake.saturating_sub(t_f));
        parts[3].push(ready.saturating_sub(wake));
        parts[4].push(r.computed.saturating_sub(ready));
        parts[5].push(r.recv.saturating_sub(r.computed));
    }

    let mut rep = Report::new("hear_act");
    rep.note(
        "what",
        format!(
            "clicks ({} ms of noise at {}, background noise {}) into a fake ALSA microphone \
             (FIFO, period {PERIOD} at {RATE} Hz) -> awmd (source = device, click bundle {}, \
             shipped 50 ms period, tract) -> awm/twist_cmd received here (polled every 0.2 ms)",
            o.burst_ms,
            o.amplitude,
            o.noise,
            o.models.display()
        ),
    );
    rep.note("clicks_sent", sh.clicks.len().to_string());
    rep.note("clicks_answered", total.len().to_string());
    rep.note("clicks_missed", missed.to_string());
    rep.note("clicks_not_quiet_before", not_quiet.to_string());
    rep.note("clicks_without_tick", no_tick.to_string());
    rep.note(
        "responding tick (after the click's first frame)",
        format!(
            "1st {}, 2nd {}, 3rd {}, later {}",
            tick_index[0], tick_index[1], tick_index[2], tick_index[3]
        ),
    );
    rep.note(
        "clock order violations (part < 0, clamped to 0)",
        negative.to_string(),
    );
    rep.note(
        "feeder",
        format!(
            "max FIFO backlog after a write {} B, after a click's write {} B (one period = {} B); \
             periods dropped {}, written > 1 period late {}",
            sh.max_backlog,
            sh.clicks.iter().map(|c| c.backlog).max().unwrap_or(0),
            PERIOD * 2,
            sh.dropped_periods,
            sh.late_writes
        ),
    );
    let lost = ticks
        .windows(2)
        .map(|w| w[1].tick.saturating_sub(w[0].tick + 1))
        .sum::<u64>();
    rep.note(
        "telemetry",
        format!(
            "{} ticks ({} ran the models), {} lost; overruns {}",
            ticks.len(),
            model_ticks.len(),
            lost,
            ticks.last().map_or(0, |t| t.overruns)
        ),
    );
    rep.note("load average", load_average());
    rep.note("awmd log", log_path.display().to_string());
    rep.row(
        "hear -> act (sound -> command received)",
        "total",
        &mut total,
    );
    let names = [
        "ALSA period (sound -> its period written)",
        "fbank hop (-> period completing its first frame)",
        "wait for the tick (-> responding tick wakes)",
        "inference (wake -> chunk handed off)",
        "wait for the streamer (-> command computed)",
        "publish (-> command received)",
    ];
    for (name, v) in names.iter().zip(parts.iter_mut()) {
        rep.row(name, "part", v);
    }
    print!("{}", rep.table());
    if let Some(p) = &o.json {
        std::fs::write(p, rep.json()).with_context(|| format!("writing {}", p.display()))?;
    }
    drop(awmd_proc);
    drop(twist);
    drop(tele);
    drop(node);
    let _ = std::fs::remove_dir_all(dir.join("iceoryx2"));
    Ok(())
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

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
//!          [--trigger period|audio|both] [--blocks K] [--poll-ms P] [--period-frames F]
//! ```
//!
//! `--trigger both` runs awmd with `control.trigger = "period"` and `"audio"` in K alternating
//! blocks each (a fresh awmd per block) and reports both sides and their ratio.
//!
//! Times (all `CLOCK_MONOTONIC`, shared with awmd):
//! * `t_a`: the write into the FIFO of the period (F samples, `--period-frames`, 441 by default)
//!   holding the click's first sample (the moment the sound card would hand that period over);
//!   the click's first sample sits at offset `j` in it, so it was heard at
//!   `t_s = t_a − (F − j) / 44100 s`.
//! * `t_f`: the write of the period that completes the first fbank frame (25 ms, hop 10 ms)
//!   holding that sample: the same period when the frame ends in it, else a later one (awmd's
//!   frame grid starts at the first sample it read, the feeder's sample 0: a refused write is
//!   retried, never skipped).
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
  [--trigger period|audio|both] [--blocks K] [--poll-ms P] [--period-frames F]\n\
  N clicks (default 200) per trigger into a fake ALSA microphone, G + U[0, J) ms apart (default\n\
  600 + 400), through awmd (source = \"device\", control.trigger as given, default period;\n\
  both: K alternating blocks per trigger, a fresh awmd each; audio.poll_ms P, default 5 as shipped;\n\
  the microphone's ALSA period and awmd's buffer_frames F, default 441 = 10 ms)\n\
  with the click bundle DIR (onnx/python/click_models.py)";

const RATE: u32 = 44_100;
/// The fake microphone's default ALSA period (`--period-frames`): 10 ms.
const PERIOD: usize = 441;
/// The fbank frame grid at 44.1 kHz: frame k holds samples [HOP·k, HOP·k + WIN) (25 ms
/// window, 10 ms shift; awmd reads whole periods from the stream's start, so the grid starts at
/// the first sample written).
const HOP: u64 = 441;
const WIN: u64 = 1102;

/// The last sample of the earliest-ending frame that holds sample `s`.
fn first_frame_end(s: u64) -> u64 {
    let k = s.saturating_sub(WIN - 1).div_ceil(HOP);
    HOP * k + WIN - 1
}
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
    triggers: Vec<Trigger>,
    blocks: usize,
    poll_ms: u64,
    period_frames: usize,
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
        triggers: vec![Trigger::Period],
        blocks: 1,
        poll_ms: 5,
        period_frames: PERIOD,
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
            "--trigger" => {
                o.triggers = match val("--trigger")?.as_str() {
                    "period" => vec![Trigger::Period],
                    "audio" => vec![Trigger::Audio],
                    "both" => vec![Trigger::Period, Trigger::Audio],
                    t => bail!("--trigger {t}: period, audio or both"),
                }
            }
            "--blocks" => o.blocks = val("--blocks")?.parse().context("--blocks")?,
            "--poll-ms" => o.poll_ms = val("--poll-ms")?.parse().context("--poll-ms")?,
            "--period-frames" => {
                o.period_frames = val("--period-frames")?.parse().context("--period-frames")?
            }
            "-h" | "--help" => {
                println!("{USAGE}");
                std::process::exit(0);
            }
            other => bail!("unknown argument {other}\n{USAGE}"),
        }
    }
    if !(32..=4410).contains(&o.period_frames) {
        bail!("--period-frames must be 32..=4410 (0.7 to 100 ms at 44.1 kHz)");
    }
    if o.clicks == 0 || o.blocks == 0 || o.blocks > o.clicks {
        bail!("--clicks and --blocks must be positive, --blocks at most --clicks");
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
fn config(
    dir: &Path,
    models: &Path,
    trigger: Trigger,
    poll_ms: u64,
    period: usize,
) -> Result<PathBuf> {
    let root = root()?;
    let bundled = std::fs::read_to_string(root.join("daemon/config/awmd.toml"))
        .context("reading daemon/config/awmd.toml")?;
    let wav_line = "wav = \"audio/tests/golden/chirp_200_4000_2s.f32.wav\"";
    let model_line = "model_dir = \"onnx/models/realtime\"";
    let period_line = "period_ms = 50\n";
    let poll_line = "poll_ms = 5\n";
    for line in [wav_line, model_line, period_line, poll_line] {
        if !bundled.contains(line) {
            bail!(
                "daemon/config/awmd.toml no longer has `{}`: update hear_act's config()",
                line.trim_end()
            );
        }
    }
    let models = models
        .canonicalize()
        .with_context(|| format!("--models {}", models.display()))?;
    let text = bundled
        .replace(
            wav_line,
            &format!(
                "source = \"device\"\ndevice = \"mic\"\nsample_rate = {RATE}\nformat = \"i16\"\n\
                 buffer_frames = {period}"
            ),
        )
        .replace(
            model_line,
            &format!(
                "model_dir = \"{}\"\npolicy_noise = \"zero\"",
                models.display()
            ),
        )
        .replace(
            period_line,
            &format!("{period_line}trigger = \"{}\"\n", trigger.name()),
        )
        .replace(poll_line, &format!("poll_ms = {poll_ms}\n"))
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
    seed: u64,
    period: usize,
}

/// Writes one period per period time into the FIFO (absolute schedule), clicks once `start` is
/// set. A period the FIFO refused (full) is written again at the next slot, not regenerated, so
/// that `sample` counts exactly the stream awmd reads (its frame grid starts at sample 0).
fn feed(
    fifo: File,
    plan: FeedPlan,
    start: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    shared: Arc<Mutex<Shared>>,
) {
    let mut fifo = fifo;
    let mut rng = Rng(plan.seed | 1);
    let frames = plan.period;
    let period = Duration::from_nanos(frames as u64 * 1_000_000_000 / RATE as u64);
    let mut due = Instant::now();
    let mut buf = vec![0u8; frames * 2];
    let mut sample: u64 = 0; // index of the next sample written
    let mut next_click: Option<u64> = None;
    let mut click_end: u64 = 0;
    let mut sent = 0usize;
    // The click whose first frame is not complete yet, and that frame's last sample: its t_f
    // is the write of the period holding that sample.
    let mut pending_frame: Option<(usize, u64)> = None;
    let mut onset = None;
    // false after a refused write: `buf` still holds the period starting at `sample`, retried.
    let mut fresh = true;
    while !stop.load(Ordering::Relaxed) {
        if fresh {
            onset = None;
            if next_click.is_none() && sent < plan.clicks && start.load(Ordering::Relaxed) {
                let gap_s = plan.gap + plan.jitter * rng.unit();
                next_click = Some(sample + (gap_s * RATE as f64) as u64);
            }
            for i in 0..frames {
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
            fresh = written;
            if let Some(j) = onset.filter(|_| written) {
                let heard = t.saturating_sub((frames - j) as u64 * 1_000_000_000 / RATE as u64);
                sh.clicks.push(Click {
                    t_s: heard,
                    t_a: t,
                    t_f: 0,
                    backlog,
                });
                pending_frame = Some((sh.clicks.len() - 1, first_frame_end(sample + j as u64)));
            }
            if written
                && let Some((k, end)) = pending_frame
                && end < sample + frames as u64
            {
                if let Some(c) = sh.clicks.get_mut(k) {
                    c.t_f = t;
                }
                pending_frame = None;
            }
        }
        if written {
            sample += frames as u64;
        }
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

/// `control.trigger` of the awmd under test.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Trigger {
    Period,
    Audio,
}

impl Trigger {
    fn name(self) -> &'static str {
        match self {
            Trigger::Period => "period",
            Trigger::Audio => "audio",
        }
    }
}

/// One answered click: the total and the six parts (ns), and which tick answered it (0: the
/// first that ran the models after the click's first frame was written).
#[derive(Debug, Clone, Copy)]
struct Answer {
    total: u64,
    parts: [u64; 6],
    tick: usize,
}

/// What one awmd run (a block of clicks) gave.
#[derive(Debug, Default)]
struct Block {
    answers: Vec<Answer>,
    sent: usize,
    missed: usize,
    not_quiet: usize,
    no_tick: usize,
    negative: usize,
    max_backlog: usize,
    click_backlog: usize,
    dropped_periods: u64,
    late_writes: u64,
    ticks: usize,
    model_ticks: usize,
    lost: u64,
    overruns: u64,
    log: PathBuf,
}

impl Block {
    fn add(&mut self, b: Block) {
        self.answers.extend(b.answers);
        self.sent += b.sent;
        self.missed += b.missed;
        self.not_quiet += b.not_quiet;
        self.no_tick += b.no_tick;
        self.negative += b.negative;
        self.max_backlog = self.max_backlog.max(b.max_backlog);
        self.click_backlog = self.click_backlog.max(b.click_backlog);
        self.dropped_periods += b.dropped_periods;
        self.late_writes += b.late_writes;
        self.ticks += b.ticks;
        self.model_ticks += b.model_ticks;
        self.lost += b.lost;
        self.overruns += b.overruns;
        self.log = b.log;
    }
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
    // Several triggers: alternating blocks (period, audio, period, ...), each a fresh awmd, so
    // that the machine's noise falls on both sides alike.
    let mut totals: Vec<(Trigger, Block)> =
        o.triggers.iter().map(|&t| (t, Block::default())).collect();
    let per_block = o.clicks.div_ceil(o.blocks);
    let mut tag = 0;
    for b in 0..o.blocks {
        let n = per_block.min(o.clicks - b * per_block);
        if n == 0 {
            break;
        }
        for (t, acc) in totals.iter_mut() {
            eprintln!(
                "hear_act: block {}/{}, trigger {}, {n} clicks",
                b + 1,
                o.blocks,
                t.name()
            );
            acc.add(block(&o, &awmd, *t, n, tag)?);
            tag += 1;
        }
    }

    let mut rep = Report::new("hear_act");
    rep.note(
        "what",
        format!(
            "clicks ({} ms of noise at {}, background noise {}) into a fake ALSA microphone \
             (FIFO, period {} at {RATE} Hz = buffer_frames) -> awmd (source = device, audio.poll_ms {}, \
             click bundle {}, shipped 50 ms period, tract) -> awm/twist_cmd received here \
             (polled every 0.2 ms); {} block(s) per trigger, alternating, a fresh awmd each",
            o.burst_ms,
            o.amplitude,
            o.noise,
            o.period_frames,
            o.poll_ms,
            o.models.display(),
            o.blocks,
        ),
    );
    let names = [
        "ALSA period (sound -> its period written)",
        "fbank hop (-> period completing its first frame)",
        "wait for the tick (-> responding tick wakes)",
        "inference (wake -> chunk handed off)",
        "wait for the streamer (-> command computed)",
        "publish (-> command received)",
    ];
    let mut summaries = Vec::new();
    for (t, b) in &totals {
        let k = |key: &str| format!("{}: {key}", t.name());
        rep.note(&k("clicks_sent"), b.sent.to_string());
        rep.note(&k("clicks_answered"), b.answers.len().to_string());
        rep.note(&k("clicks_missed"), b.missed.to_string());
        rep.note(&k("clicks_not_quiet_before"), b.not_quiet.to_string());
        rep.note(&k("clicks_without_tick"), b.no_tick.to_string());
        let mut by_tick = [0usize; 4];
        for a in &b.answers {
            by_tick[a.tick.min(3)] += 1;
        }
        rep.note(
            &k("responding tick (after the click's first frame)"),
            format!(
                "1st {}, 2nd {}, 3rd {}, later {}",
                by_tick[0], by_tick[1], by_tick[2], by_tick[3]
            ),
        );
        rep.note(
            &k("clock order violations (part < 0, clamped to 0)"),
            b.negative.to_string(),
        );
        rep.note(
            &k("feeder"),
            format!(
                "max FIFO backlog after a write {} B, after a click's write {} B (one period = {} B); \
                 periods dropped {}, written > 1 period late {}",
                b.max_backlog,
                b.click_backlog,
                o.period_frames * 2,
                b.dropped_periods,
                b.late_writes
            ),
        );
        rep.note(
            &k("telemetry"),
            format!(
                "{} ticks ({} ran the models), {} lost; overruns {}",
                b.ticks, b.model_ticks, b.lost, b.overruns
            ),
        );
        rep.note(&k("awmd log (last block)"), b.log.display().to_string());
        let mut total: Vec<u64> = b.answers.iter().map(|a| a.total).collect();
        let s = rep.row(
            "hear -> act (sound -> command received)",
            t.name(),
            &mut total,
        );
        summaries.push((*t, s));
        for (i, name) in names.iter().enumerate() {
            let mut v: Vec<u64> = b.answers.iter().map(|a| a.parts[i]).collect();
            rep.row(name, t.name(), &mut v);
        }
    }
    rep.note("load average", load_average());
    if let [(ta, a), (tb, b)] = summaries[..] {
        rep.ratio(
            "hear -> act",
            &format!("{}/{}", ta.name(), tb.name()),
            &a,
            &b,
        );
    }
    print!("{}", rep.table());
    if let Some(p) = &o.json {
        std::fs::write(p, rep.json()).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// One awmd with `trigger`, `clicks` clicks through it.
fn block(o: &Opts, awmd: &Path, trigger: Trigger, clicks: usize, tag: usize) -> Result<Block> {
    let dir = std::env::temp_dir().join(format!("awm-bench-hear-act-{}-{tag}", std::process::id()));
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
            &o.period_frames.to_string(),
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
    let cfg = config(&dir, &o.models, trigger, o.poll_ms, o.period_frames)?;
    let settings = IpcSettings::new(
        dir.join("iceoryx2"),
        format!("bench_hear_act_{}_{tag}", std::process::id()),
    );
    let node = AwmNode::open(&settings, "bench-hear-act")?;
    let twist = services::subscriber(&services::twist_cmd(&node)?)?;
    let tele = services::subscriber(&services::telemetry(&node)?)?;

    let start = Arc::new(AtomicBool::new(false));
    let stop = Arc::new(AtomicBool::new(false));
    let shared = Arc::new(Mutex::new(Shared::default()));
    let plan = FeedPlan {
        clicks,
        gap: o.gap_ms * 1e-3,
        jitter: o.jitter_ms * 1e-3,
        burst: (o.burst_ms * 1e-3 * RATE as f64) as usize,
        amplitude: o.amplitude,
        noise: o.noise,
        seed: 0x9E37_79B9_7F4A_7C15 ^ (tag as u64).wrapping_mul(0x1000_0000_01B3),
        period: o.period_frames,
    };
    let feeder = {
        let (start, stop, shared) = (start.clone(), stop.clone(), shared.clone());
        std::thread::Builder::new()
            .name("mic-feeder".into())
            .spawn(move || feed(fifo, plan, start, stop, shared))?
    };
    // Stops the feeder however this block ends.
    struct StopOnDrop(Arc<AtomicBool>);
    impl Drop for StopOnDrop {
        fn drop(&mut self) {
            self.0.store(true, Ordering::Relaxed);
        }
    }
    let _stop_feeder = StopOnDrop(stop.clone());

    let log_path = dir.join("awmd.log");
    let log = File::create(&log_path)?;
    let mut awmd_proc = Kill(
        Command::new(awmd)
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
                eprintln!("hear_act: {seen}/{clicks} clicks");
            }
        }
        if seen >= clicks && done_at.is_none() {
            done_at = Some(Instant::now());
        }
        if done_at.is_some_and(|d| d.elapsed() > Duration::from_millis(1500)) {
            break;
        }
        if Instant::now() > deadline {
            bail!("the feeder stopped clicking at {seen}/{clicks}");
        }
        alive(&mut awmd_proc)?;
        std::thread::sleep(Duration::from_micros(200));
    }
    stop.store(true, Ordering::Relaxed);
    let _ = feeder.join();
    let sh = std::mem::take(&mut *shared.lock().unwrap_or_else(|e| e.into_inner()));

    // Per click: the response and its parts.
    let mut out = Block {
        sent: sh.clicks.len(),
        max_backlog: sh.max_backlog,
        click_backlog: sh.clicks.iter().map(|c| c.backlog).max().unwrap_or(0),
        dropped_periods: sh.dropped_periods,
        late_writes: sh.late_writes,
        ticks: ticks.len(),
        lost: ticks
            .windows(2)
            .map(|w| w[1].tick.saturating_sub(w[0].tick + 1))
            .sum::<u64>(),
        overruns: ticks.last().map_or(0, |t| t.overruns),
        log: log_path.clone(),
        ..Block::default()
    };
    let model_ticks: Vec<(u64, u64, u64)> = ticks
        .iter()
        .filter(|t| t.stage_ns[awm_ipc::stage::INFER] > 0)
        .map(|t| {
            let wake = t.header.timestamp_ns.saturating_add_signed(t.lateness_ns);
            let work: u64 = STAGES_TO_CHUNK.iter().map(|&i| t.stage_ns[i]).sum();
            (t.header.timestamp_ns, wake, wake + work)
        })
        .collect();
    out.model_ticks = model_ticks.len();
    for (i, c) in sh.clicks.iter().enumerate() {
        let next = sh.clicks.get(i + 1).map_or(u64::MAX, |n| n.t_s);
        // Armed: the last command before the click was still.
        if cmds
            .iter()
            .rev()
            .find(|m| m.computed < c.t_s)
            .is_some_and(|m| m.moving)
        {
            out.not_quiet += 1;
            continue;
        }
        let Some(r) = cmds
            .iter()
            .find(|m| m.computed > c.t_s && m.computed < next && m.moving)
        else {
            out.missed += 1;
            continue;
        };
        let Some(&(d, wake, ready)) = model_ticks
            .iter()
            .filter(|(_, _, ready)| *ready <= r.computed)
            .max_by_key(|(_, _, ready)| *ready)
        else {
            out.no_tick += 1;
            continue;
        };
        let t_f = if c.t_f == 0 { c.t_a } else { c.t_f };
        if wake < t_f || r.computed < ready || r.recv < r.computed {
            out.negative += 1;
        }
        // Model ticks that woke after the frame was written and before the responding one.
        let tick = model_ticks
            .iter()
            .filter(|(dd, w, _)| *w > t_f && *dd < d)
            .count();
        out.answers.push(Answer {
            total: r.recv - c.t_s,
            parts: [
                c.t_a - c.t_s,
                t_f - c.t_a,
                wake.saturating_sub(t_f),
                ready.saturating_sub(wake),
                r.computed.saturating_sub(ready),
                r.recv.saturating_sub(r.computed),
            ],
            tick,
        });
    }
    drop(awmd_proc);
    drop(twist);
    drop(tele);
    drop(node);
    let _ = std::fs::remove_dir_all(dir.join("iceoryx2"));
    Ok(out)
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

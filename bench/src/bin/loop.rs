//! `loop`: the running daemon, measured from its own telemetry. Starts `awmd` (release, the
//! embedded default chain: WAV microphone, synthetic camera, bundled models) as a child on a
//! private iceoryx2 namespace, subscribes to its per-tick `Telemetry`, and alternates phases:
//! **idle** (nothing else running) and **loaded** (a busy-loop process pinned to every CPU but
//! the control loop's), `--rounds` times each, so that drift of the host hits both sides.
//!
//! Per phase: wake-up lateness of the loop (p50/p99/max), missed periods, the tick breakdown per
//! stage (sense, audio, vision, infer, plan, smooth, publish, other), the non-inference work of
//! the loop thread per tick (sense + audio + vision + plan + other: what awm's own code costs in
//! the tick), the streamer thread's work per tick (smooth + publish of its two 25 ms cycles) and
//! the whole tick (loop thread). The ratio row is
//! loaded / idle lateness ("how much the other core's load costs").
//!
//! ```text
//! scripts/bench-loop                       # 10 rounds x 60 s per side (10 min idle + 10 min loaded)
//! scripts/bench-loop --rounds 2 --seconds 20 --rt --json out.json
//! ```
//! `--rt`: the loop takes SCHED_FIFO 80, mlockall, CPU 1, /dev/cpu_dma_latency 0 and spins the last
//! 200 µs before each deadline (the daemon says in its log whether it was allowed to).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use awm_bench::{Report, allowed_cpus, pin_thread};
use awm_ipc::{AwmNode, IpcSettings, TELEMETRY_STAGE_NAMES, TELEMETRY_STAGES, Telemetry, services};

const USAGE: &str = "loop [--rounds R] [--seconds S] [--rt] [--loop-cpu C] [--awmd PATH] [--json PATH] [--quick]\n\
  R rounds of S seconds idle, then S seconds with a CPU hog on the other CPUs (default 10 x 60 s)";

/// Stages timed on the streamer thread (its cycles since the previous tick), not in the tick.
const STREAMER_STAGES: [usize; 2] = [awm_ipc::stage::SMOOTH, awm_ipc::stage::PUBLISH];

struct Opts {
    rounds: usize,
    seconds: f64,
    rt: bool,
    loop_cpu: usize,
    awmd: Option<PathBuf>,
    json: Option<PathBuf>,
}

fn parse() -> Result<Opts> {
    let mut o = Opts {
        rounds: 10,
        seconds: 60.0,
        rt: false,
        loop_cpu: 1,
        awmd: None,
        json: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut val = |name: &str| it.next().with_context(|| format!("{name} needs a value"));
        match a.as_str() {
            "--rounds" => o.rounds = val("--rounds")?.parse()?,
            "--seconds" => o.seconds = val("--seconds")?.parse()?,
            "--loop-cpu" => o.loop_cpu = val("--loop-cpu")?.parse()?,
            "--awmd" => o.awmd = Some(val("--awmd")?.into()),
            "--json" => o.json = Some(val("--json")?.into()),
            "--rt" => o.rt = true,
            "--quick" => {
                o.rounds = 1;
                o.seconds = 8.0;
            }
            "--hog" => hog(val("--hog")?.parse()?),
            "-h" | "--help" => {
                println!("{USAGE}");
                std::process::exit(0);
            }
            other => bail!("unknown argument {other}\n{USAGE}"),
        }
    }
    if o.rounds == 0 || o.seconds <= 0.0 {
        bail!("--rounds and --seconds must be positive");
    }
    Ok(o)
}

/// The CPU hog: spins on `cpu` forever (killed by the parent).
fn hog(cpu: usize) -> ! {
    let _ = pin_thread(Some(cpu));
    let mut x = 0u64;
    loop {
        x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
    }
}

struct Kill(Child);

impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn config(dir: &Path, rt: bool, loop_cpu: usize) -> Result<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .context("workspace root")?
        .to_path_buf();
    let bundled = std::fs::read_to_string(root.join("daemon/config/awmd.toml"))
        .context("reading daemon/config/awmd.toml")?;
    let mut text = String::new();
    let mut in_rt = false;
    for line in bundled.lines() {
        if line.starts_with('[') {
            in_rt = line.trim() == "[rt]";
        }
        if !in_rt {
            text.push_str(line);
            text.push('\n');
        }
    }
    // The bundled config's paths are relative to the workspace root; this copy's would resolve
    // against its own folder: absolute.
    text = text.replace("\"audio/", &format!("\"{}/audio/", root.display()));
    text = text.replace("\"onnx/", &format!("\"{}/onnx/", root.display()));
    text = text.replace("\"calib/", &format!("\"{}/calib/", root.display()));
    text.push_str("\n[rt]\n");
    if rt {
        text.push_str(&format!(
            "sched_fifo_priority = 80\nmlockall = true\ncpu_affinity = [{loop_cpu}]\n\
             cpu_dma_latency_us = 0\nspin_before_deadline_us = 200\n"
        ));
    } else {
        text.push_str(&format!(
            "cpu_affinity = [{loop_cpu}]\nspin_before_deadline_us = 0\n"
        ));
    }
    let p = dir.join("awmd-bench.toml");
    std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
    Ok(p)
}

#[derive(Default)]
struct Phase {
    lateness: Vec<u64>,
    stages: [Vec<u64>; TELEMETRY_STAGES],
    non_infer: Vec<u64>,
    streamer: Vec<u64>,
    tick: Vec<u64>,
    missed: u64,
    ticks: u64,
}

impl Phase {
    fn add(&mut self, t: &Telemetry, missed_delta: u64) {
        self.ticks += 1;
        self.missed += missed_delta;
        self.lateness.push(t.lateness_ns.max(0) as u64);
        // Ticks that ran no pipeline (window still filling) carry no stage times.
        if t.stage_ns[awm_ipc::stage::INFER] == 0 {
            return;
        }
        for (v, ns) in self.stages.iter_mut().zip(t.stage_ns) {
            v.push(ns);
        }
        let streamer: u64 = STREAMER_STAGES.iter().map(|&i| t.stage_ns[i]).sum();
        let tick: u64 = t.stage_ns.iter().sum::<u64>() - streamer;
        self.tick.push(tick);
        self.non_infer
            .push(tick - t.stage_ns[awm_ipc::stage::INFER]);
        self.streamer.push(streamer);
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
             (scripts/bench-loop does)",
            awmd.display()
        );
    }
    let dir = std::env::temp_dir().join(format!("awm-bench-loop-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let cfg = config(&dir, o.rt, o.loop_cpu)?;
    let settings = IpcSettings::new(
        dir.join("iceoryx2"),
        format!("bench_loop_{}", std::process::id()),
    );
    let node = AwmNode::open(&settings, "bench-loop")?;
    let sub = services::subscriber(&services::telemetry(&node)?)?;
    let log = std::fs::File::create(dir.join("awmd.log"))?;
    let awmd_proc = Kill(
        Command::new(&awmd)
            .arg("--config")
            .arg(&cfg)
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

    // Warm-up: until ticks run the pipeline.
    let t0 = Instant::now();
    let mut last_overruns = loop {
        if let Some(t) = services::receive(&sub)?
            && t.stage_ns[awm_ipc::stage::INFER] > 0
        {
            break t.overruns;
        }
        if t0.elapsed() > Duration::from_secs(120) {
            bail!(
                "awmd ran no pipeline tick within 120 s; its log: {}",
                dir.join("awmd.log").display()
            );
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    // A few seconds of steady state before measuring.
    let settle = Instant::now() + Duration::from_secs(3);
    while Instant::now() < settle {
        while let Some(t) = services::receive(&sub)? {
            last_overruns = t.overruns;
        }
        std::thread::sleep(Duration::from_millis(5));
    }

    let hog_cpus: Vec<usize> = allowed_cpus()
        .into_iter()
        .filter(|&c| c != o.loop_cpu)
        .collect();
    let mut idle = Phase::default();
    let mut loaded = Phase::default();
    let mut lost = 0u64;
    for round in 0..o.rounds {
        for side in ["idle", "loaded"] {
            let _hogs: Vec<Kill> = if side == "loaded" {
                hog_cpus
                    .iter()
                    .map(|c| {
                        Command::new(&exe)
                            .args(["--hog", &c.to_string()])
                            .stdin(Stdio::null())
                            .spawn()
                            .map(Kill)
                    })
                    .collect::<std::io::Result<_>>()?
            } else {
                Vec::new()
            };
            let phase = if side == "idle" {
                &mut idle
            } else {
                &mut loaded
            };
            let end = Instant::now() + Duration::from_secs_f64(o.seconds);
            let mut last_tick = None::<u64>;
            while Instant::now() < end {
                while let Some(t) = services::receive(&sub)? {
                    if let Some(prev) = last_tick {
                        lost += t.tick.saturating_sub(prev + 1);
                    }
                    last_tick = Some(t.tick);
                    phase.add(&t, t.overruns.saturating_sub(last_overruns));
                    last_overruns = t.overruns;
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            eprintln!("loop: round {}/{} {side} done", round + 1, o.rounds);
        }
    }

    let mut r = Report::new("loop");
    r.note(
        "what",
        format!(
            "awmd (embedded default chain) telemetry, {} rounds x {} s per side, loop on CPU {}, \
             hog on CPUs {hog_cpus:?} in the loaded phases",
            o.rounds, o.seconds, o.loop_cpu
        ),
    );
    r.note(
        "rt",
        if o.rt {
            "SCHED_FIFO 80, mlockall, cpu_dma_latency 0, spin 200 us before the deadline (see awmd.log for what was granted)"
        } else {
            "none (SCHED_OTHER, pinned only)"
        },
    );
    r.note("awmd log", dir.join("awmd.log").display().to_string());
    r.note(
        "ticks",
        format!(
            "idle {} (missed {}), loaded {} (missed {}); telemetry samples lost {lost}",
            idle.ticks, idle.missed, loaded.ticks, loaded.missed
        ),
    );
    let li = r.row("lateness", "idle", &mut idle.lateness);
    let ll = r.row("lateness", "loaded", &mut loaded.lateness);
    r.ratio("lateness", "loaded / idle", &ll, &li);
    let ni = r.row("non-inference work", "idle", &mut idle.non_infer);
    let nl = r.row("non-inference work", "loaded", &mut loaded.non_infer);
    r.ratio("non-inference work", "loaded / idle", &nl, &ni);
    let si = r.row("streamer cycles per tick", "idle", &mut idle.streamer);
    let sl = r.row("streamer cycles per tick", "loaded", &mut loaded.streamer);
    r.ratio("streamer cycles per tick", "loaded / idle", &sl, &si);
    let ti = r.row("tick", "idle", &mut idle.tick);
    let tl = r.row("tick", "loaded", &mut loaded.tick);
    r.ratio("tick", "loaded / idle", &tl, &ti);
    for (i, name) in TELEMETRY_STAGE_NAMES.iter().enumerate() {
        r.row(&format!("stage {name}"), "idle", &mut idle.stages[i]);
        r.row(&format!("stage {name}"), "loaded", &mut loaded.stages[i]);
    }
    print!("{}", r.table());
    if let Some(p) = &o.json {
        std::fs::write(p, r.json()).with_context(|| format!("writing {}", p.display()))?;
    }
    // Stop the daemon, close our ports, then remove the private iceoryx2 root.
    drop(awmd_proc);
    drop(sub);
    drop(node);
    let _ = std::fs::remove_dir_all(dir.join("iceoryx2"));
    Ok(())
}

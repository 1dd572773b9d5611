//! `ipc`: one-way latency of a `TwistCommand` from the publishing process to a receiving process:
//! iceoryx2 through awm's own services (the path from awmd's streamer to awm-arm) against a
//! Unix-domain stream socket carrying the same 80 bytes (the anchor a user would otherwise write),
//! alternated in rounds in the same run. Both receivers busy-poll (the "busy-poll path"); each
//! message is stamped with `CLOCK_MONOTONIC` just before sending and the receiver computes
//! `now − stamp` (the clock is system-wide, so this is the one-way latency).
//!
//! ```text
//! cargo run --release -p awm-bench --bin ipc -- [--rounds R] [--messages N] [--gap-us G] [--json PATH]
//! ```
//! "lost" counts iceoryx2 samples the subscriber never saw (its queue overflows safely when the
//! receiver is descheduled); a stream socket cannot drop.

use std::io::{BufRead, BufReader, ErrorKind, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use awm_bench::{Report, allowed_cpus, pin_thread};
use awm_core::MonotonicClock;
use awm_ipc::{AwmNode, Frame, IpcSettings, TwistCommand, services};

const MSG: usize = size_of::<TwistCommand>();
const USAGE: &str = "ipc [--rounds R] [--messages N] [--gap-us G] [--rt] [--json PATH] [--quick]\n  \
     --rt: SCHED_FIFO 80 for the publisher and (inherited) both receivers; the kernel's RT\n  \
     throttling (kernel.sched_rt_runtime_us, 950000 of 1000000 by default) then stops the spinning\n  \
     receivers for up to 50 ms a second: their samples are late or lost";

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("child") {
        return child(&args[2..]);
    }
    let (mut rounds, mut n, mut gap_us, mut json) = (6usize, 10_000usize, 50u64, None::<PathBuf>);
    let mut rt = false;
    let mut it = args.iter().skip(1);
    while let Some(a) = it.next() {
        let mut val = |name: &str| it.next().with_context(|| format!("{name} needs a value"));
        match a.as_str() {
            "--rounds" => rounds = val("--rounds")?.parse()?,
            "--messages" => n = val("--messages")?.parse()?,
            "--gap-us" => gap_us = val("--gap-us")?.parse()?,
            "--json" => json = Some(val("--json")?.into()),
            "--quick" => (rounds, n) = (2, 2000),
            "--rt" => rt = true,
            "-h" | "--help" => {
                println!("{USAGE}");
                return Ok(());
            }
            other => bail!("unknown argument {other}\n{USAGE}"),
        }
    }
    let dir = std::env::temp_dir().join(format!("awm-bench-ipc-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    // The publisher on the first allowed CPU, each receiver on the last one. The receiver must
    // be pinned explicitly: a child inherits the CPU mask of the thread that spawns it, so an
    // "unpinned" receiver would share the publisher's CPU and poll only when the publisher is
    // descheduled (a scheduler tick, ~4 ms, instead of the transport's latency).
    let cpus = allowed_cpus();
    let (pub_cpu, recv_cpu) = (cpus[0], *cpus.last().unwrap_or(&cpus[0]));
    let pinned = pin_thread(Some(pub_cpu));
    let fifo = if rt {
        // SAFETY: sched_param is plain data; sched_setscheduler on this thread (pid 0).
        let rc = unsafe {
            let p = libc::sched_param { sched_priority: 80 };
            libc::sched_setscheduler(0, libc::SCHED_FIFO, &p)
        };
        if rc == 0 {
            "SCHED_FIFO 80 (publisher and receivers)".to_string()
        } else {
            format!("SCHED_FIFO refused: {}", std::io::Error::last_os_error())
        }
    } else {
        "SCHED_OTHER".to_string()
    };

    let settings = IpcSettings::new(dir.join("iceoryx2"), format!("ipc{}", std::process::id()));
    let node = AwmNode::open(&settings, "bench-pub")?;
    let publisher = services::publisher(&services::twist_cmd(&node)?)?;
    let sock = dir.join("bench.sock");
    let listener = UnixListener::bind(&sock)?;

    let (mut iox, mut uds) = (Vec::new(), Vec::new());
    let (mut iox_lost, mut uds_lost) = (0usize, 0usize);
    // The CPU mask the receivers report (the same every round: they pin themselves).
    let mut seen = String::new();
    for round in 0..rounds {
        let root = settings.root_path.display().to_string();
        let out = dir.join(format!("iox{round}.bin"));
        let cpu = recv_cpu.to_string();
        let got = side(
            &mut seen,
            &[&cpu, "iox", &root, &settings.namespace],
            n,
            gap_us,
            &out,
            |i| {
                let cmd =
                    TwistCommand::new(MonotonicClock::now(), i, Frame::Tool, [0.1; 3], [0.0; 3]);
                services::send(&publisher, cmd).map_err(Into::into)
            },
        )?;
        iox_lost += n - got.len();
        iox.extend(got);

        let out = dir.join(format!("uds{round}.bin"));
        let mut stream: Option<UnixStream> = None;
        let got = side(
            &mut seen,
            &[&cpu, "uds", &sock.display().to_string()],
            n,
            gap_us,
            &out,
            |i| {
                if stream.is_none() {
                    stream = Some(listener.accept()?.0);
                }
                let s = stream.as_mut().context("stream")?;
                let cmd =
                    TwistCommand::new(MonotonicClock::now(), i, Frame::Tool, [0.1; 3], [0.0; 3]);
                s.write_all(as_bytes(&cmd))?;
                Ok(())
            },
        )?;
        uds_lost += n - got.len();
        uds.extend(got);
        eprintln!("ipc: round {}/{rounds} done", round + 1);
    }

    let mut r = Report::new("ipc");
    r.note(
        "what",
        format!(
            "TwistCommand ({MSG} B) one-way latency, publisher -> another process, receivers \
             busy-poll; {rounds} rounds x {n} messages per side, {gap_us} us apart, alternated"
        ),
    );
    r.note(
        "pinning",
        match pinned {
            Ok(c) if seen == c.to_string() => {
                format!("publisher and receivers on CPU {c}: one CPU, the numbers are scheduling")
            }
            Ok(c) => format!("publisher on CPU {c}, receivers on CPU {seen}"),
            Err(e) => format!("publisher not pinned: {e}; receivers on CPU {seen}"),
        },
    );
    r.note("scheduling", fifo);
    r.note(
        "lost",
        format!("iceoryx2 {iox_lost}, uds {uds_lost} of {}", rounds * n),
    );
    let a = r.row("publish -> receive", "uds stream (anchor)", &mut uds);
    let o = r.row("publish -> receive", "iceoryx2 (awm)", &mut iox);
    // `row` sorted `iox`. A lost sample never arrived: count it as later than every received one.
    r.note(
        "iceoryx2 p99 with lost samples counted as late",
        match p99_with_lost(&iox, iox_lost) {
            Some(ns) => format!("{:.2} us", ns as f64 / 1e3),
            None => "beyond every received sample (over 1 % lost)".to_string(),
        },
    );
    r.ratio("publish -> receive", "uds / iceoryx2", &a, &o);
    print!("{}", r.table());
    if let Some(p) = json {
        std::fs::write(&p, r.json()).with_context(|| format!("writing {}", p.display()))?;
    }
    drop(publisher);
    drop(node);
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

/// `TwistCommand` has no implicit padding (`reserved` is explicit), so every byte is initialised.
fn as_bytes(cmd: &TwistCommand) -> &[u8] {
    // SAFETY: `cmd` is a valid, fully initialised `repr(C)` value without padding bytes.
    unsafe { std::slice::from_raw_parts((cmd as *const TwistCommand).cast::<u8>(), MSG) }
}

/// Runs one side: starts the receiver child, sends `n` messages `gap_us` apart, returns the
/// latencies the child recorded (ns). `receiver_cpus` gets the CPUs the child said it may run on.
fn side(
    receiver_cpus: &mut String,
    child_args: &[&str],
    n: usize,
    gap_us: u64,
    out: &Path,
    mut send: impl FnMut(u64) -> Result<()>,
) -> Result<Vec<u64>> {
    let mut child = Command::new(std::env::current_exe()?)
        .arg("child")
        .args(child_args)
        .arg(n.to_string())
        .arg(out)
        .stdout(Stdio::piped())
        .spawn()?;
    let mut lines = BufReader::new(child.stdout.take().context("child stdout")?);
    let mut line = String::new();
    lines.read_line(&mut line)?;
    let Some(cpus) = line.trim().strip_prefix("READY ") else {
        bail!("receiver {child_args:?} said {line:?}");
    };
    *receiver_cpus = cpus.to_string();
    std::thread::sleep(Duration::from_millis(100));
    let mut next = Instant::now();
    for i in 0..n as u64 {
        next += Duration::from_micros(gap_us);
        while Instant::now() < next {
            std::hint::spin_loop();
        }
        send(i)?;
    }
    let status = child.wait()?;
    if !status.success() {
        bail!("receiver {child_args:?} failed: {status}");
    }
    let bytes = std::fs::read(out)?;
    Ok(bytes
        .chunks_exact(8)
        .map(|c| u64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
        .collect())
}

/// The nearest-rank 99th percentile of `sorted` received latencies plus `lost` samples that count
/// as later than all of them; `None` when the rank falls among the lost.
fn p99_with_lost(sorted: &[u64], lost: usize) -> Option<u64> {
    let total = sorted.len() + lost;
    let rank = ((0.99 * total as f64).ceil() as usize).max(1);
    sorted.get(rank - 1).copied()
}

/// The allowed CPUs of this thread, comma-separated (what a receiver reports).
fn mask() -> String {
    let v: Vec<String> = allowed_cpus().iter().map(usize::to_string).collect();
    v.join(",")
}

/// A receiver: `child CPU iox ROOT NAMESPACE N OUT` or `child CPU uds SOCKET N OUT`.
fn child(args: &[String]) -> Result<()> {
    let cpu: usize = args.first().context("receiver CPU")?.parse()?;
    pin_thread(Some(cpu)).map_err(anyhow::Error::msg)?;
    let args = &args[1..];
    let idle = Duration::from_secs(5);
    let (n, out): (usize, &String) = match args[0].as_str() {
        "iox" => (args[3].parse()?, &args[4]),
        "uds" => (args[2].parse()?, &args[3]),
        other => bail!("unknown receiver {other}"),
    };
    let mut lat: Vec<u64> = Vec::with_capacity(n);
    let mut last = Instant::now();
    match args[0].as_str() {
        "iox" => {
            let settings = IpcSettings::new(&args[1], args[2].clone());
            let node = AwmNode::open(&settings, "bench-sub")?;
            let sub = services::subscriber(&services::twist_cmd(&node)?)?;
            println!("READY {}", mask());
            std::io::stdout().flush()?;
            while lat.len() < n && last.elapsed() < idle {
                if let Some(cmd) = services::receive(&sub)? {
                    lat.push(MonotonicClock::now().since(cmd.header.timestamp()));
                    last = Instant::now();
                    if cmd.header.sequence + 1 == n as u64 {
                        break;
                    }
                }
            }
        }
        _ => {
            let mut s = UnixStream::connect(&args[1])?;
            println!("READY {}", mask());
            std::io::stdout().flush()?;
            s.set_nonblocking(true)?;
            let mut buf = [0u8; MSG];
            let mut have = 0;
            while lat.len() < n && last.elapsed() < idle {
                match s.read(&mut buf[have..]) {
                    Ok(0) => break,
                    Ok(k) => {
                        have += k;
                        if have == MSG {
                            let now = MonotonicClock::now();
                            // SAFETY: any 80 bytes are a valid TwistCommand bit pattern (plain
                            // integers and floats); read_unaligned copes with the byte buffer.
                            let cmd: TwistCommand =
                                unsafe { std::ptr::read_unaligned(buf.as_ptr().cast()) };
                            lat.push(now.since(cmd.header.timestamp()));
                            have = 0;
                            last = Instant::now();
                        }
                    }
                    Err(e) if e.kind() == ErrorKind::WouldBlock => std::hint::spin_loop(),
                    Err(e) => return Err(e.into()),
                }
            }
        }
    }
    let bytes: Vec<u8> = lat.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(out, bytes)?;
    Ok(())
}

//! One-way latency of a `TwistCommand` from one process to another: iceoryx2 (awm services)
//! against a Unix-domain stream socket, both receivers busy-polling, in the same run.
//!
//! ```text
//! cargo run --release -p awm-ipc --example latency [-- N]
//! ```
//!
//! The parent publishes N commands (default 20 000), one every 50 µs, each stamped with
//! `CLOCK_MONOTONIC` just before sending; a child process (this binary re-executed) receives them
//! and computes `now − header.timestamp` (the monotonic clock is system-wide, so this is the
//! one-way latency). Both children spin on a non-blocking receive, so each holds one core. The
//! host can stall a vCPU for milliseconds: look at p99.9 and max, not only p50.

use std::io::{BufRead, BufReader, ErrorKind, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use awm_core::MonotonicClock;
use awm_ipc::{AwmNode, Frame, IpcSettings, TwistCommand, services};

const MSG: usize = size_of::<TwistCommand>();

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("child") {
        child(&args[2..]);
        return;
    }
    let n: usize = args.get(1).map(|s| s.parse().unwrap()).unwrap_or(20_000);
    let dir = std::env::temp_dir().join(format!("awm-ipc-latency-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();

    println!("one-way latency, {n} messages of {MSG} bytes, 50 µs apart, receivers busy-poll");
    println!(
        "{:<12} {:>8} {:>8} {:>8} {:>8} {:>6}",
        "transport", "p50 µs", "p99 µs", "p99.9 µs", "max µs", "lost"
    );

    // iceoryx2
    {
        let settings = IpcSettings::new(dir.join("iceoryx2"), format!("lat{}", std::process::id()));
        let node = AwmNode::open(&settings, "latency-pub").unwrap();
        let svc = services::twist_cmd(&node).unwrap();
        let publisher = services::publisher(&svc).unwrap();
        let root = settings.root_path.to_str().unwrap().to_string();
        run(
            "iceoryx2",
            &["iox", &root, &settings.namespace, &n.to_string()],
            n,
            |i| {
                let cmd =
                    TwistCommand::new(MonotonicClock::now(), i, Frame::Tool, [0.1; 3], [0.0; 3]);
                services::send(&publisher, cmd).unwrap();
            },
        );
    }

    // Unix-domain socket
    let sock = dir.join("latency.sock");
    let listener = UnixListener::bind(&sock).unwrap();
    let sock_s = sock.to_str().unwrap().to_string();
    let mut stream: Option<UnixStream> = None;
    run("uds-stream", &["uds", &sock_s, &n.to_string()], n, |i| {
        let s = stream.get_or_insert_with(|| listener.accept().unwrap().0);
        let cmd = TwistCommand::new(MonotonicClock::now(), i, Frame::Tool, [0.1; 3], [0.0; 3]);
        s.write_all(as_bytes(&cmd)).unwrap();
    });
    drop(stream);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `TwistCommand` has no implicit padding (`reserved` is explicit), so every byte is initialised.
fn as_bytes(cmd: &TwistCommand) -> &[u8] {
    // SAFETY: `cmd` is a valid, fully initialised `repr(C)` value without padding bytes.
    unsafe { std::slice::from_raw_parts((cmd as *const TwistCommand).cast::<u8>(), MSG) }
}

fn run(label: &str, child_args: &[&str], n: usize, mut send: impl FnMut(u64)) {
    let mut child = Command::new(std::env::current_exe().unwrap())
        .arg("child")
        .args(child_args)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    assert_eq!(line.trim(), "READY", "{label} child: {line}");
    std::thread::sleep(Duration::from_millis(100));
    let mut next = Instant::now();
    for i in 0..n as u64 {
        next += Duration::from_micros(50);
        while Instant::now() < next {
            std::hint::spin_loop();
        }
        send(i);
    }
    line.clear();
    out.read_line(&mut line).unwrap();
    println!("{label:<12} {}", line.trim());
    child.wait().unwrap();
}

fn report(mut lat: Vec<u64>, expected: usize) {
    lat.sort_unstable();
    let q = |p: f64| {
        if lat.is_empty() {
            f64::NAN
        } else {
            lat[((lat.len() - 1) as f64 * p).round() as usize] as f64 / 1000.0
        }
    };
    println!(
        "{:>8.2} {:>8.2} {:>8.2} {:>8.1} {:>6}",
        q(0.5),
        q(0.99),
        q(0.999),
        q(1.0),
        expected - lat.len()
    );
}

fn child(args: &[String]) {
    let idle = Duration::from_secs(5);
    match args[0].as_str() {
        "iox" => {
            let n: usize = args[3].parse().unwrap();
            let settings = IpcSettings::new(&args[1], args[2].clone());
            let node = AwmNode::open(&settings, "latency-sub").unwrap();
            let svc = services::twist_cmd(&node).unwrap();
            let sub = services::subscriber(&svc).unwrap();
            println!("READY");
            std::io::stdout().flush().unwrap();
            let mut lat = Vec::with_capacity(n);
            let mut last = Instant::now();
            while lat.len() < n && last.elapsed() < idle {
                if let Some(cmd) = services::receive(&sub).unwrap() {
                    lat.push(MonotonicClock::now().since(cmd.header.timestamp()));
                    last = Instant::now();
                }
            }
            report(lat, n);
        }
        "uds" => {
            let n: usize = args[2].parse().unwrap();
            let mut s = UnixStream::connect(&args[1]).unwrap();
            println!("READY");
            std::io::stdout().flush().unwrap();
            s.set_nonblocking(true).unwrap();
            let mut buf = [0u8; MSG];
            let mut have = 0;
            let mut lat = Vec::with_capacity(n);
            let mut last = Instant::now();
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
                    Err(e) => panic!("uds read: {e}"),
                }
            }
            report(lat, n);
        }
        other => panic!("unknown child role {other}"),
    }
}

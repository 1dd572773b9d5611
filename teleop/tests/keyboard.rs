//! Keyboard teleop: key bytes through a pipe and through a pseudo-terminal in raw mode.

use std::ffi::CStr;
use std::fs::{File, OpenOptions};
use std::io::{PipeReader, PipeWriter, Write};
use std::os::fd::{AsRawFd, FromRawFd};
use std::os::unix::fs::OpenOptionsExt;
use std::path::Path;

use awm_core::Timestamp;
use awm_teleop::keyboard::{
    DeadmanMode, Keyboard, KeyboardConfig, RawMode, buttons, default_mapping,
};
use awm_teleop::{Device, DeviceError, Teleop, TeleopError};

fn ms(t: u64) -> Timestamp {
    Timestamp(t * 1_000_000)
}

fn set_nonblocking(fd: i32) {
    // SAFETY: fcntl on an open descriptor.
    unsafe {
        let fl = libc::fcntl(fd, libc::F_GETFL);
        assert!(libc::fcntl(fd, libc::F_SETFL, fl | libc::O_NONBLOCK) == 0);
    }
}

fn keyboard(cfg: &KeyboardConfig) -> (Teleop<Keyboard<PipeReader>>, PipeWriter) {
    let (r, w) = std::io::pipe().unwrap();
    set_nonblocking(r.as_raw_fd());
    let k = Keyboard::from_reader(r, Path::new("pipe"), cfg).unwrap();
    (Teleop::new(k, default_mapping()).unwrap(), w)
}

#[test]
fn keys_to_twist_with_toggled_deadman() {
    let (mut t, mut w) = keyboard(&KeyboardConfig::default());
    w.write_all(b"w").unwrap();
    let s = t.poll(ms(0)).unwrap();
    assert!(!s.deadman, "dead-man starts off");
    assert_eq!(s.twist.to_array(), [0.0; 6]);
    assert_eq!(t.device().inputs().axes[0], 1.0);
    w.write_all(b" ").unwrap();
    let s = t.poll(ms(10)).unwrap();
    assert!(s.deadman);
    assert_eq!(s.twist.to_array(), [0.05, 0.0, 0.0, 0.0, 0.0, 0.0]);
    // Rotation keys; minus keys give minus.
    w.write_all(b"k").unwrap();
    let s = t.poll(ms(20)).unwrap();
    assert_eq!(s.twist.to_array(), [0.05, 0.0, 0.0, -0.25, 0.0, 0.0]);
    // Uppercase counts (caps lock); w is still held, so (vx, vy) is clamped to 0.05 m/s.
    w.write_all(b"D").unwrap();
    let s = t.poll(ms(30)).unwrap();
    let h = 0.05 / 2f64.sqrt();
    assert!(
        (s.twist.linear[0] - h).abs() < 1e-12 && (s.twist.linear[1] + h).abs() < 1e-12,
        "{:?}",
        s.twist
    );
    // The space again toggles off.
    w.write_all(b" ").unwrap();
    // Within the first-repeat window the second space would read as a repeat: wait past it.
    let s = t.poll(ms(700)).unwrap();
    assert!(!s.deadman, "space at 700 ms after 10 ms is a new press");
    assert_eq!(s.twist.to_array(), [0.0; 6]);
}

#[test]
fn repeat_timeout_releases() {
    let cfg = KeyboardConfig::default(); // first repeat 600 ms, then 100 ms
    let (mut t, mut w) = keyboard(&cfg);
    w.write_all(b" ").unwrap();
    assert!(t.poll(ms(0)).unwrap().deadman);
    w.write_all(b"r").unwrap();
    assert_eq!(t.poll(ms(1000)).unwrap().twist.linear[2], 0.05);
    // No repeat yet: held up to 600 ms after the byte.
    assert_eq!(t.poll(ms(1600)).unwrap().twist.linear[2], 0.05);
    assert_eq!(t.poll(ms(1601)).unwrap().twist.linear[2], 0.0);
    // A repeating key: released 100 ms after its last repeat.
    w.write_all(b"f").unwrap();
    assert_eq!(t.poll(ms(2000)).unwrap().twist.linear[2], -0.05);
    w.write_all(b"f").unwrap();
    assert_eq!(t.poll(ms(2050)).unwrap().twist.linear[2], -0.05);
    assert_eq!(t.poll(ms(2150)).unwrap().twist.linear[2], -0.05);
    let s = t.poll(ms(2151)).unwrap();
    assert_eq!(s.twist.linear[2], 0.0);
    assert!(s.deadman, "toggle mode keeps the dead-man on");
}

#[test]
fn hold_mode_deadman_releases_with_the_key() {
    let cfg = KeyboardConfig {
        deadman_mode: DeadmanMode::Hold,
        ..KeyboardConfig::default()
    };
    let (mut t, mut w) = keyboard(&cfg);
    w.write_all(b" w").unwrap();
    let s = t.poll(ms(0)).unwrap();
    assert!(s.deadman);
    assert_eq!(s.twist.linear[0], 0.05);
    w.write_all(b" ").unwrap();
    assert!(t.poll(ms(550)).unwrap().deadman);
    // The space repeats, w does not: w goes at 600, the dead-man 100 ms after its repeat.
    let s = t.poll(ms(601)).unwrap();
    assert!(s.deadman && s.twist.linear[0] == 0.0);
    let s = t.poll(ms(651)).unwrap();
    assert!(!s.deadman);
}

#[test]
fn label_and_quit_keys_are_events_once() {
    let (mut t, mut w) = keyboard(&KeyboardConfig::default());
    w.write_all(b"1").unwrap();
    let s = t.poll(ms(0)).unwrap();
    assert!(s.events.start && !s.events.stop);
    assert!(s.buttons.contains(buttons::START));
    w.write_all(b"1").unwrap(); // its repeat
    assert!(!t.poll(ms(40)).unwrap().events.start);
    w.write_all(b"2yn").unwrap();
    let s = t.poll(ms(80)).unwrap();
    assert!(s.events.stop && s.events.success && s.events.failure && !s.events.quit);
    w.write_all(b"q").unwrap();
    assert!(t.poll(ms(100)).unwrap().events.quit);
    let (mut t, mut w) = keyboard(&KeyboardConfig::default());
    w.write_all(&[0x03]).unwrap();
    assert!(t.poll(ms(0)).unwrap().events.quit, "Ctrl-C as a byte quits");
}

#[test]
fn escape_sequences_are_not_keys() {
    let (mut t, mut w) = keyboard(&KeyboardConfig::default());
    // Up arrow (ESC [ A), F5 (ESC [ 1 5 ~), SS3 arrow (ESC O D): 'A', '~' and 'D' are no keys.
    w.write_all(b" \x1b[A\x1b[15~\x1bOD").unwrap();
    let s = t.poll(ms(0)).unwrap();
    assert!(s.deadman);
    assert_eq!(s.twist.to_array(), [0.0; 6]);
    w.write_all(b"a").unwrap();
    assert_eq!(
        t.poll(ms(10)).unwrap().twist.linear[1],
        0.05,
        "a after the sequences is a key"
    );
}

#[test]
fn end_of_input_is_disconnected() {
    let (mut t, mut w) = keyboard(&KeyboardConfig::default());
    w.write_all(b" w").unwrap();
    drop(w);
    assert_eq!(
        t.poll(ms(0)).unwrap().twist.linear[0],
        0.05,
        "keys before the end count"
    );
    let e = t.poll(ms(1)).unwrap_err();
    assert!(
        matches!(e, TeleopError::Device(DeviceError::Disconnected { .. })),
        "{e:?}"
    );
    assert!(e.to_string().contains("keyboard pipe"), "{e}");
}

#[test]
fn key_map_from_toml_and_conflicts() {
    let cfg: KeyboardConfig = toml::from_str(
        r#"
        axes = ["ws", "ad", "eq", "ik", "jl", "uo"]
        deadman_mode = "hold"
        quit = "x"
        repeat_ms = 80
        "#,
    )
    .unwrap();
    cfg.validate().unwrap();
    assert_eq!(cfg.deadman_mode, DeadmanMode::Hold);
    let dup = KeyboardConfig {
        quit: 'w',
        ..KeyboardConfig::default()
    };
    let e = dup.validate().unwrap_err().to_string();
    assert!(
        e.contains("keyboard.quit") && e.contains("already bound"),
        "{e}"
    );
    let three = KeyboardConfig {
        axes: ["wsx", "ad", "rf", "ik", "jl", "uo"].map(String::from),
        ..KeyboardConfig::default()
    };
    let e = three.validate().unwrap_err().to_string();
    assert!(e.contains("axes[0]") && e.contains("vx"), "{e}");
    assert!(toml::from_str::<KeyboardConfig>("speed = 2").is_err());
}

/// A pseudo-terminal pair: (master, slave).
fn pty() -> (File, File) {
    // SAFETY: plain libc calls; the returned descriptors are checked and owned by the Files.
    unsafe {
        let m = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY);
        assert!(m >= 0, "posix_openpt: {}", std::io::Error::last_os_error());
        assert_eq!(libc::grantpt(m), 0);
        assert_eq!(libc::unlockpt(m), 0);
        let name = CStr::from_ptr(libc::ptsname(m))
            .to_str()
            .unwrap()
            .to_string();
        let master = File::from_raw_fd(m);
        let slave = OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(libc::O_NOCTTY | libc::O_NONBLOCK)
            .open(name)
            .unwrap();
        (master, slave)
    }
}

fn lflag(f: &File) -> libc::tcflag_t {
    // SAFETY: tcgetattr on an open terminal into a zeroed termios.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        assert_eq!(libc::tcgetattr(f.as_raw_fd(), &mut t), 0);
        t.c_lflag
    }
}

#[test]
fn raw_mode_guard_restores_the_terminal() {
    let (_master, slave) = pty();
    let before = lflag(&slave);
    assert!(before & libc::ICANON != 0 && before & libc::ECHO != 0);
    {
        let _raw = RawMode::enable(&slave, "pty").unwrap();
        let during = lflag(&slave);
        assert_eq!(during & (libc::ICANON | libc::ECHO), 0);
        assert!(during & libc::ISIG != 0, "signals kept");
    }
    assert_eq!(lflag(&slave), before, "restored on drop");
}

#[test]
fn keys_through_a_raw_mode_pty() {
    let (mut master, slave) = pty();
    let raw = RawMode::enable(&slave, "pty").unwrap();
    let k = Keyboard::from_reader(
        slave.try_clone().unwrap(),
        Path::new("pty"),
        &KeyboardConfig::default(),
    )
    .unwrap();
    let mut t = Teleop::new(k, default_mapping()).unwrap();
    // No newline: in canonical mode these bytes would wait for one.
    master.write_all(b" u").unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
    let s = loop {
        let s = t.poll(ms(1)).unwrap();
        if s.twist.angular[2] != 0.0 || std::time::Instant::now() > deadline {
            break s;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    };
    assert!(s.deadman);
    assert_eq!(s.twist.to_array(), [0.0, 0.0, 0.0, 0.0, 0.0, 0.25]);
    drop(raw);
    assert!(lflag(&slave) & libc::ICANON != 0);
}

//! `awmd`'s camera sources beside synthetic and IPC, through its one camera thread:
//!
//! * `source = "images"` with `looped = false`: three PNGs at 10 fps, then the sequence ends
//!   (a camera that stops delivering). While the frames come the models run; afterwards the
//!   frames go stale after `control.camera_max_age_ms`, every tick skips (`skipped_stale`
//!   grows, `ok` does not) and the supervisor warns that the sequence ended.
//! * `source = "v4l2"` on a node that does not exist: the start-up fails with an error naming
//!   the device path (there is no `/dev/video*` here; capture itself cannot run).
//!
//! No timing is asserted: every wait is a generous timeout.

use std::process::Stdio;
use std::time::{Duration, Instant};

use awm_daemon::config::EMBEDDED_DEFAULT;
use awm_tests::{IpcEnv, Proc};

const AWMD: &str = env!("CARGO_BIN_EXE_awmd");
const TIMEOUT: Duration = Duration::from_secs(90);

fn with_camera(camera: &str) -> String {
    let text = EMBEDDED_DEFAULT.replace(
        "source = \"synthetic\"\nwidth = 640\nheight = 480\nfps = 30.0",
        camera,
    );
    assert!(text.contains(camera));
    text
}

fn num(line: &str, key: &str) -> u64 {
    line.split_whitespace()
        .find_map(|t| t.strip_prefix(key)?.strip_prefix('=')?.parse().ok())
        .unwrap_or_else(|| panic!("no {key}= in {line}"))
}

fn wait_status(env: &IpcEnv, d: &mut Proc, what: &str, want: impl Fn(&str) -> bool) -> String {
    let t0 = Instant::now();
    loop {
        let log = env.log("awmd");
        if let Some(l) = log.lines().rev().find(|l| l.contains("status: ticks="))
            && want(l)
        {
            return l.to_owned();
        }
        assert!(d.try_wait().is_none(), "awmd exited ({what}):\n{log}");
        assert!(t0.elapsed() < TIMEOUT, "{what} within {TIMEOUT:?}:\n{log}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn an_image_sequence_that_ends_makes_the_ticks_skip_as_stale() {
    let env = IpcEnv::new("cam-images");
    let frames = env.dir().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let png = awm_tests::root().join("water/docs/timeline.png");
    for i in 0..3 {
        std::fs::copy(&png, frames.join(format!("f{i:02}.png"))).unwrap();
    }
    let text = with_camera(&format!(
        "source = \"images\"\npath = \"{}\"\nlooped = false\nfps = 10.0",
        frames.display()
    ));
    let config = env.write_config("awmd.toml", &text);
    let mut d = env.spawn(
        AWMD,
        &["--config".as_ref(), config.as_os_str()],
        "awmd",
        Stdio::null(),
    );
    // The 3 frames arrive; once the window is full the models run only while the newest frame
    // is fresh (≤ 200 ms), so the ticks soon skip as stale.
    let line = wait_status(&env, &mut d, "stale skips after the last image", |l| {
        num(l, "camera_frames") == 3 && num(l, "skipped_stale") >= 10
    });
    let ok = num(&line, "ok");
    let stale = num(&line, "skipped_stale");
    let later = wait_status(&env, &mut d, "more stale skips", |l| {
        num(l, "skipped_stale") >= stale + 20
    });
    assert_eq!(
        num(&later, "ok"),
        ok,
        "a tick ran on a stale frame: {later}"
    );
    assert_eq!(num(&later, "camera_frames"), 3, "{later}");
    let (status, _) = d.sigterm_and_wait();
    let log = env.log("awmd");
    assert!(status.success(), "awmd exit {status:?}:\n{log}");
    assert!(
        log.contains("camera: the image sequence ended"),
        "no warning about the ended camera:\n{log}"
    );
}

#[test]
fn a_missing_v4l2_node_fails_the_start_naming_the_device_path() {
    let env = IpcEnv::new("cam-v4l2");
    let node = "/dev/video-awm-test-missing";
    let text = with_camera(&format!(
        "source = \"v4l2\"\npath = \"{node}\"\nformat = \"mjpeg\"\nwidth = 640\nheight = 480\n\
         fps = 30.0"
    ));
    let config = env.write_config("awmd.toml", &text);
    let mut d = env.spawn(
        AWMD,
        &["--config".as_ref(), config.as_os_str()],
        "awmd",
        Stdio::null(),
    );
    let (status, _) = d.wait_exit(TIMEOUT);
    let log = env.log("awmd");
    assert!(!status.success(), "awmd started without its camera:\n{log}");
    assert!(
        log.contains("camera") && log.contains(node),
        "the error does not name the device path:\n{log}"
    );
}

//! The evdev gamepad reader fed `input_event` records (24 bytes, 64-bit layout) through a
//! non-blocking pipe, framed by SYN_REPORT as the kernel frames them.

use std::io::{PipeReader, PipeWriter, Write};
use std::os::fd::AsRawFd;
use std::path::Path;

use awm_core::Timestamp;
use awm_teleop::evdev::{
    EV_ABS, EV_KEY, EV_MSC, EV_REL, EV_SYN, EVENT_BYTES, Gamepad, GamepadConfig, InputEvent,
    SYN_DROPPED, abs, btn, default_mapping,
};
use awm_teleop::{Device, DeviceError, Teleop, TeleopError};

fn ms(t: u64) -> Timestamp {
    Timestamp(t * 1_000_000)
}

fn pipe() -> (PipeReader, PipeWriter) {
    let (r, w) = std::io::pipe().unwrap();
    // SAFETY: fcntl on an open descriptor we own.
    unsafe {
        let fd = r.as_raw_fd();
        let fl = libc::fcntl(fd, libc::F_GETFL);
        assert!(libc::fcntl(fd, libc::F_SETFL, fl | libc::O_NONBLOCK) == 0);
    }
    (r, w)
}

fn send(w: &mut PipeWriter, evs: &[InputEvent]) {
    for e in evs {
        w.write_all(&e.encode()).unwrap();
    }
}

fn abs_ev(code: u16, v: i32) -> InputEvent {
    InputEvent::new(EV_ABS, code, v)
}

fn key(code: u16, v: i32) -> InputEvent {
    InputEvent::new(EV_KEY, code, v)
}

fn pad() -> (Teleop<Gamepad<PipeReader>>, PipeWriter) {
    let (r, w) = pipe();
    let cfg = GamepadConfig::new("/dev/input/event-test");
    let dev = Gamepad::from_reader(r, Path::new("/dev/input/event-test"), &cfg).unwrap();
    let mut m = default_mapping();
    m.max_linear = 10.0; // not limiting here
    (Teleop::new(dev, m).unwrap(), w)
}

/// A stick value through the default calibration (-32768..32767, flat 128) and the mapping's
/// 10 % dead band, written out independently of the crate.
fn stick(v: i32) -> f64 {
    let n = ((v as f64 + 0.5) / 32767.5).clamp(-1.0, 1.0);
    let f = 128.0 / 32767.5;
    let a = if n.abs() <= f {
        0.0
    } else {
        n.signum() * (n.abs() - f) / (1.0 - f)
    };
    if a.abs() <= 0.1 {
        0.0
    } else {
        a.signum() * (a.abs() - 0.1) / 0.9
    }
}

#[test]
fn records_apply_at_syn_report() {
    let (mut t, mut w) = pad();
    assert_eq!(std::mem::size_of::<libc::input_event>(), EVENT_BYTES);
    // A report in flight (no SYN yet) changes nothing.
    send(
        &mut w,
        &[
            key(btn::TL, 1),
            abs_ev(abs::Y, -32768),
            abs_ev(abs::X, 16384),
        ],
    );
    let s = t.poll(ms(1)).unwrap();
    assert!(!s.deadman);
    assert_eq!(s.twist.to_array(), [0.0; 6]);
    assert_eq!(
        t.device().inputs().axes[abs::Y as usize],
        0.0,
        "not before SYN_REPORT"
    );
    assert!(t.device().inputs().last_report.is_none());
    send(&mut w, &[InputEvent::syn()]);
    let s = t.poll(ms(2)).unwrap();
    assert!(s.deadman);
    let want_vx = 0.1 * -stick(-32768);
    let want_vy = 0.1 * -stick(16384);
    assert!((s.twist.linear[0] - want_vx).abs() < 1e-9, "{:?}", s.twist);
    assert!((s.twist.linear[1] - want_vy).abs() < 1e-9, "{:?}", s.twist);
    assert!(
        (s.twist.linear[0] - 0.1).abs() < 1e-9,
        "full forward is full speed"
    );
    // Next report: only ABS_RX moves; the others keep their values.
    send(&mut w, &[abs_ev(abs::RX, 32767), InputEvent::syn()]);
    let s = t.poll(ms(3)).unwrap();
    assert!((s.twist.linear[0] - want_vx).abs() < 1e-9);
    assert!((s.twist.angular[2] + 0.5).abs() < 1e-9, "{:?}", s.twist);
    // Two reports in one read: the last wins.
    send(
        &mut w,
        &[
            abs_ev(abs::RX, 0),
            InputEvent::syn(),
            abs_ev(abs::Y, 0),
            InputEvent::syn(),
        ],
    );
    let s = t.poll(ms(4)).unwrap();
    assert_eq!(s.twist.linear[0], 0.0);
    assert_eq!(s.twist.angular[2], 0.0);
    assert_eq!(t.device().counts().reports, 4);
}

#[test]
fn dead_band_and_deadman_release() {
    let (mut t, mut w) = pad();
    // 8 % deflection: inside the 10 % dead band.
    send(
        &mut w,
        &[key(btn::TL, 1), abs_ev(abs::Y, -2621), InputEvent::syn()],
    );
    let s = t.poll(ms(1)).unwrap();
    assert!(s.deadman);
    assert_eq!(s.twist.to_array(), [0.0; 6]);
    // Just past it: small, not a step.
    send(&mut w, &[abs_ev(abs::Y, -3700), InputEvent::syn()]);
    let s = t.poll(ms(2)).unwrap();
    assert!(
        s.twist.linear[0] > 0.0 && s.twist.linear[0] < 0.002,
        "{:?}",
        s.twist
    );
    // Full deflection, then the dead-man released with the stick still deflected.
    send(&mut w, &[abs_ev(abs::Y, -32768), InputEvent::syn()]);
    assert!(t.poll(ms(3)).unwrap().twist.linear[0] > 0.09);
    send(&mut w, &[key(btn::TL, 0), InputEvent::syn()]);
    let s = t.poll(ms(4)).unwrap();
    assert!(!s.deadman);
    assert_eq!(s.twist.to_array(), [0.0; 6]);
    assert_eq!(t.device().inputs().axes[abs::Y as usize], -1.0);
}

#[test]
fn label_buttons_are_edges_and_autorepeat_is_not() {
    let (mut t, mut w) = pad();
    send(&mut w, &[key(btn::START, 1), InputEvent::syn()]);
    let s = t.poll(ms(1)).unwrap();
    assert!(s.events.start && !s.events.stop);
    send(&mut w, &[key(btn::START, 2), InputEvent::syn()]);
    assert!(
        !t.poll(ms(2)).unwrap().events.start,
        "value 2 is a repeat, not a press"
    );
    // Pressed and released between two polls: still one success event.
    send(
        &mut w,
        &[
            key(btn::START, 0),
            key(btn::SOUTH, 1),
            InputEvent::syn(),
            key(btn::SOUTH, 0),
            InputEvent::syn(),
        ],
    );
    let s = t.poll(ms(3)).unwrap();
    assert!(s.events.success && !s.events.start && !s.buttons.contains(btn::SOUTH));
    assert!(!t.poll(ms(4)).unwrap().events.any());
}

#[test]
fn unknown_event_types_are_ignored() {
    let (mut t, mut w) = pad();
    send(
        &mut w,
        &[
            key(btn::TL, 1),
            InputEvent::new(EV_MSC, 4, 0x90001), // MSC_SCAN
            InputEvent::new(EV_REL, 0, 5),       // REL_X
            InputEvent::new(0x15, 0x50, 1),      // EV_FF
            abs_ev(0x28, 7),                     // ABS_MISC, not configured
            abs_ev(abs::Y, -32768),
            InputEvent::syn(),
        ],
    );
    let s = t.poll(ms(1)).unwrap();
    assert!(s.deadman);
    assert!((s.twist.linear[0] - 0.1).abs() < 1e-9);
    assert_eq!(s.twist.to_array()[1..], [0.0; 5]);
    assert_eq!(t.device().counts().skipped, 4);
}

#[test]
fn syn_dropped_resets_to_neutral() {
    let (mut t, mut w) = pad();
    send(
        &mut w,
        &[key(btn::TL, 1), abs_ev(abs::Y, -32768), InputEvent::syn()],
    );
    assert!(t.poll(ms(1)).unwrap().twist.linear[0] > 0.09);
    send(
        &mut w,
        &[
            InputEvent::new(EV_SYN, SYN_DROPPED, 0),
            abs_ev(abs::X, 32767),
            InputEvent::syn(),
        ],
    );
    let s = t.poll(ms(2)).unwrap();
    assert!(!s.deadman);
    assert_eq!(s.twist.to_array(), [0.0; 6]);
    assert_eq!(
        t.device().inputs().axes[abs::X as usize],
        0.0,
        "events after the drop skipped"
    );
    assert_eq!(t.device().counts().dropped, 1);
    // Reports after the resync apply again.
    send(
        &mut w,
        &[key(btn::TL, 1), abs_ev(abs::X, 32767), InputEvent::syn()],
    );
    assert!(t.poll(ms(3)).unwrap().twist.linear[1] < -0.09);
}

#[test]
fn truncated_record_at_eof_is_an_error() {
    let (mut t, mut w) = pad();
    send(&mut w, &[key(btn::TL, 1), InputEvent::syn()]);
    w.write_all(&abs_ev(abs::X, 100).encode()[..10]).unwrap();
    drop(w);
    // The complete report is delivered first, then the error.
    assert!(t.poll(ms(1)).unwrap().deadman);
    let e = t.poll(ms(2)).unwrap_err();
    match &e {
        TeleopError::Device(DeviceError::Truncated { have, need, .. }) => {
            assert_eq!((*have, *need), (10, 24))
        }
        other => panic!("{other:?}"),
    }
    let text = e.to_string();
    assert!(
        text.contains("input_event") && text.contains("10 of 24"),
        "{text}"
    );
    assert!(text.contains("/dev/input/event-test"), "{text}");
    let (z, _) = t.poll_or_zero(ms(3));
    assert!(!z.deadman && z.twist.to_array() == [0.0; 6]);
}

#[test]
fn clean_eof_is_disconnected() {
    let (mut t, w) = pad();
    drop(w);
    let e = t.poll(ms(1)).unwrap_err();
    assert!(
        matches!(e, TeleopError::Device(DeviceError::Disconnected { .. })),
        "{e:?}"
    );
    assert!(t.has_failed());
}

#[test]
fn axis_config_from_toml_and_bad_ranges() {
    let cfg: GamepadConfig = toml::from_str(
        r#"
        path = "/dev/input/event5"
        axes = [
          { code = 0, min = -32768, max = 32767, flat = 128 },
          { code = 2, min = 0, max = 255, unipolar = true },
        ]
        "#,
    )
    .unwrap();
    cfg.validate().unwrap();
    assert_eq!(cfg.axes[1].normalise(255), 1.0);
    assert_eq!(cfg.axes[1].normalise(0), 0.0);
    assert!((cfg.axes[1].normalise(51) - 0.2).abs() < 1e-12);
    assert_eq!(cfg.axes[0].normalise(100), 0.0, "inside flat");
    let bad: GamepadConfig =
        toml::from_str("path = \"/x\"\naxes = [{ code = 1, min = 5, max = 5 }]").unwrap();
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("axes[0]") && e.contains("min 5"), "{e}");
    assert!(toml::from_str::<GamepadConfig>("path = \"/x\"\nrate = 3").is_err());
    let e = Gamepad::open(&GamepadConfig::new("/nonexistent/event9")).unwrap_err();
    assert!(e.to_string().contains("/nonexistent/event9"), "{e}");
}

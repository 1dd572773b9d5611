//! The mapping and `Teleop` on a scripted device: dead-band continuity, norm clamping,
//! non-finite input, staleness, configuration errors, and the README's TOML examples.

use awm_core::Timestamp;
use awm_teleop::{
    AxisMap, Buttons, Device, DeviceError, DeviceKind, Inputs, MAX_AXES, Mapping, Teleop,
    TeleopConfig, TeleopError,
};
use serde::Deserialize;

fn ms(t: u64) -> Timestamp {
    Timestamp(t * 1_000_000)
}

/// A device whose next report the test sets.
#[derive(Debug, Default)]
struct Scripted {
    inputs: Inputs,
    next: Option<([f64; MAX_AXES], Buttons)>,
    presses: Buttons,
}

impl Scripted {
    fn report(&mut self, axes: &[(usize, f64)], buttons: &[u16]) {
        let mut a = [0.0; MAX_AXES];
        for &(i, v) in axes {
            a[i] = v;
        }
        let mut b = Buttons::new();
        for &c in buttons {
            if !self.inputs.buttons.contains(c) {
                self.presses.set(c, true);
            }
            b.set(c, true);
        }
        self.next = Some((a, b));
    }
}

impl Device for Scripted {
    fn poll(&mut self, now: Timestamp) -> Result<bool, DeviceError> {
        Ok(match self.next.take() {
            Some((a, b)) => {
                self.inputs.axes = a;
                self.inputs.buttons = b;
                self.inputs.last_report = Some(now);
                true
            }
            None => false,
        })
    }
    fn inputs(&self) -> &Inputs {
        &self.inputs
    }
    fn take_presses(&mut self) -> Buttons {
        std::mem::take(&mut self.presses)
    }
    fn describe(&self) -> &str {
        "scripted device"
    }
}

const DM: u16 = 7;

fn mapping() -> Mapping {
    Mapping {
        vx: Some(AxisMap::new(0, 0.2).with_dead_band(0.2)),
        vy: Some(AxisMap::new(1, 0.2)),
        vz: Some(AxisMap::new(2, 0.2).inverted()),
        wx: Some(AxisMap::new(3, 1.0)),
        wy: Some(AxisMap::new(4, 1.0)),
        wz: None,
        max_linear: 0.1,
        max_angular: 0.5,
        deadman: DM,
        start: Some(1),
        stop: Some(2),
        success: None,
        failure: None,
        quit: None,
        stale_after_ms: 0,
    }
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

#[test]
fn dead_band_has_no_jump() {
    let mut m = mapping();
    m.max_linear = 10.0;
    let mut axes = [0.0; MAX_AXES];
    let mut prev = 0.0;
    let n = 10_000;
    for i in 0..=n {
        axes[0] = i as f64 / n as f64;
        let vx = m.twist(&axes).unwrap().linear[0];
        if axes[0] <= 0.2 {
            assert_eq!(vx, 0.0, "inside the band at {}", axes[0]);
        }
        // The largest step of a continuous ramp: 0.2 m/s over 0.8 of travel in 1e-4 steps.
        assert!(
            vx - prev <= 0.2 / 0.8 / n as f64 + 1e-12,
            "jump at {}",
            axes[0]
        );
        assert!(vx >= prev);
        prev = vx;
    }
    assert!((prev - 0.2).abs() < 1e-12, "full deflection is full scale");
    axes[0] = -1.0;
    assert!((m.twist(&axes).unwrap().linear[0] + 0.2).abs() < 1e-12);
    // Values past ±1 are clamped to ±1 first.
    axes[0] = 3.0;
    assert!((m.twist(&axes).unwrap().linear[0] - 0.2).abs() < 1e-12);
}

#[test]
fn norms_are_clamped_separately_keeping_direction() {
    let m = mapping();
    let mut axes = [0.0; MAX_AXES];
    axes[1] = 1.0; // vy 0.2
    axes[2] = 1.0; // vz -0.2 (inverted)
    axes[3] = 0.3; // wx 0.3
    axes[4] = 0.4; // wy 0.4 → |w| = 0.5: at the limit, unchanged
    let t = m.twist(&axes).unwrap().to_array();
    assert!((norm(&t[..3]) - 0.1).abs() < 1e-12, "{t:?}");
    assert!(
        (t[1] + t[2]).abs() < 1e-12 && t[1] > 0.0,
        "direction kept: {t:?}"
    );
    assert!(
        (t[3] - 0.3).abs() < 1e-12 && (t[4] - 0.4).abs() < 1e-12,
        "{t:?}"
    );
    axes[4] = 1.0;
    let t = m.twist(&axes).unwrap().to_array();
    assert!((norm(&t[3..]) - 0.5).abs() < 1e-12, "{t:?}");
    assert!((t[4] / t[3] - 1.0 / 0.3).abs() < 1e-9);
}

#[test]
fn non_finite_input_is_refused_and_zeroed() {
    let mut t = Teleop::new(Scripted::default(), mapping()).unwrap();
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        t.device_mut().report(&[(0, 0.5), (3, bad)], &[DM, 1]);
        let e = t.poll(ms(1)).unwrap_err();
        match &e {
            TeleopError::NonFinite { axis, .. } => assert_eq!(*axis, 3),
            other => panic!("{other:?}"),
        }
        assert!(e.to_string().contains("scripted device"), "{e}");
        let (z, err) = t.poll_or_zero(ms(2));
        // The bad value is still the device's state: still refused, zero commanded.
        assert!(err.is_some());
        assert_eq!(z.twist.to_array(), [0.0; 6]);
        assert!(!z.deadman);
    }
    // A good report: the start press made during the bad ones is still reported.
    t.device_mut().report(&[(0, 1.0)], &[DM, 1]);
    let s = t.poll(ms(3)).unwrap();
    assert!(s.events.start, "label press kept across refused polls");
    assert!((s.twist.linear[0] - 0.1).abs() < 1e-12);
    // An unmapped axis may be anything.
    t.device_mut().report(&[(0, 1.0), (9, f64::NAN)], &[DM]);
    assert!(t.poll(ms(4)).is_ok());
    // Not finite but the dead-man is up: zero, no error (the twist is not computed).
    t.device_mut().report(&[(0, f64::NAN)], &[]);
    let s = t.poll(ms(5)).unwrap();
    assert_eq!(s.twist.to_array(), [0.0; 6]);
}

#[test]
fn stale_device_gives_zero_and_no_deadman() {
    let mut m = mapping();
    m.stale_after_ms = 50;
    let mut t = Teleop::new(Scripted::default(), m).unwrap();
    let s = t.poll(ms(0)).unwrap();
    assert!(s.stale && !s.deadman, "no report yet is stale");
    t.device_mut().report(&[(0, 1.0)], &[DM]);
    let s = t.poll(ms(1000)).unwrap();
    assert!(!s.stale && s.deadman && s.twist.linear[0] > 0.0);
    let s = t.poll(ms(1050)).unwrap();
    assert!(!s.stale && s.deadman && s.twist.linear[0] > 0.0);
    let s = t.poll(ms(1051)).unwrap();
    assert!(s.stale && !s.deadman);
    assert_eq!(s.twist.to_array(), [0.0; 6]);
    // A fresh report recovers.
    t.device_mut().report(&[(0, 1.0)], &[DM]);
    assert!(t.poll(ms(1060)).unwrap().deadman);
}

#[test]
fn deadman_released_is_zero() {
    let mut t = Teleop::new(Scripted::default(), mapping()).unwrap();
    t.device_mut().report(&[(0, 1.0), (3, 1.0)], &[]);
    let s = t.poll(ms(1)).unwrap();
    assert!(!s.deadman);
    assert_eq!(s.twist.to_array(), [0.0; 6]);
    t.device_mut().report(&[(0, 1.0), (3, 1.0)], &[DM]);
    let s = t.poll(ms(2)).unwrap();
    assert!(s.deadman && s.twist.linear[0] > 0.0 && s.twist.angular[0] > 0.0);
}

#[test]
fn bad_mappings_are_named() {
    type Edit = fn(&mut Mapping);
    let cases: [(&str, Edit); 5] = [
        ("mapping.vx.dead_band", |m| {
            m.vx = Some(AxisMap::new(0, 0.1).with_dead_band(1.0))
        }),
        ("mapping.vy.scale", |m| {
            m.vy = Some(AxisMap::new(0, f64::NAN))
        }),
        ("mapping.wz.source", |m| m.wz = Some(AxisMap::new(64, 0.1))),
        ("mapping.max_linear", |m| m.max_linear = -1.0),
        ("mapping.start", |m| m.start = Some(5000)),
    ];
    for (field, f) in cases {
        let mut m = mapping();
        f(&mut m);
        let e = Teleop::new(Scripted::default(), m).unwrap_err().to_string();
        assert!(e.contains(field), "{field}: {e}");
    }
    assert!(
        toml::from_str::<Mapping>("max_linear = 1.0\nmax_angular = 1.0\ndeadman = 0\nfoo = 1")
            .is_err()
    );
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    teleop: TeleopConfig,
}

#[test]
fn readme_toml_examples_parse_and_validate() {
    let readme = include_str!("../README.md");
    let mut blocks = Vec::new();
    let mut rest = readme;
    while let Some(i) = rest.find("```toml\n") {
        let body = &rest[i + 8..];
        let end = body.find("```").unwrap();
        blocks.push(&body[..end]);
        rest = &body[end + 3..];
    }
    assert_eq!(blocks.len(), 3, "the README's three examples");
    let mut kinds = Vec::new();
    for b in blocks {
        let f: File = toml::from_str(b).unwrap_or_else(|e| panic!("{e}\n{b}"));
        f.teleop.validate().unwrap_or_else(|e| panic!("{e}\n{b}"));
        kinds.push(f.teleop.device);
    }
    assert_eq!(
        kinds,
        [
            DeviceKind::Spacenav,
            DeviceKind::Gamepad,
            DeviceKind::Keyboard
        ]
    );
    // A gamepad without its path is refused by name.
    let f: File = toml::from_str("[teleop]\ndevice = \"gamepad\"").unwrap();
    let e = f.teleop.validate().unwrap_err().to_string();
    assert!(e.contains("teleop.gamepad"), "{e}");
    // The defaults validate.
    for m in [
        awm_teleop::spacenav::default_mapping(),
        awm_teleop::evdev::default_mapping(),
        awm_teleop::keyboard::default_mapping(),
    ] {
        m.validate().unwrap();
    }
}

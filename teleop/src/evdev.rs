//! A gamepad read as Linux evdev `struct input_event` records, from `/dev/input/eventN` or any
//! byte stream that carries them (a pipe in the tests).
//!
//! Record layout on 64-bit Linux (`linux/input.h`, `Documentation/input/input.rst`): a
//! `struct timeval` (two `long`s, 16 bytes), `__u16 type`, `__u16 code`, `__s32 value`: 24
//! bytes, native-endian. Events between two `EV_SYN`/`SYN_REPORT` records form one report and are
//! applied together; `SYN_DROPPED` means the kernel's buffer overflowed and events were lost: the
//! events up to the next `SYN_REPORT` are discarded and the pad is reset to neutral (axes centred,
//! buttons released) until it reports again, since re-reading the true state needs the
//! `EVIOCG*` ioctls of a real device. `EV_KEY` values: 0 released, 1 pressed, 2 auto-repeat.
//!
//! The records are parsed here rather than through the `evdev` crate: that crate opens a real
//! device node and issues ioctls (`EVIOCGABS` for axis ranges, `EVIOCGBIT`, `EVIOCGRAB`) that a
//! pipe cannot answer, and this machine has neither `/dev/input` nor `/dev/uinput`. Axis ranges
//! come from the configuration instead (defaults: an Xbox-style pad under the `xpad` driver).

use std::fs::OpenOptions;
use std::io::Read;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

use awm_core::Timestamp;
use serde::{Deserialize, Serialize};

use crate::mapping::dead_band;
use crate::stream::{Link, Stream, Wire, link_in_field};
use crate::{AxisMap, Buttons, ConfigError, DeviceError, Inputs, MAX_AXES, Mapping};

#[cfg(not(target_pointer_width = "64"))]
compile_error!("awm-teleop's evdev reader assumes the 64-bit input_event layout (24 bytes)");

/// Bytes in one `input_event` on 64-bit Linux.
pub const EVENT_BYTES: usize = 24;

const _: () = assert!(std::mem::size_of::<libc::input_event>() == EVENT_BYTES);

/// Event type: synchronisation.
pub const EV_SYN: u16 = 0;
/// Event type: key or button.
pub const EV_KEY: u16 = 1;
/// Event type: relative axis.
pub const EV_REL: u16 = 2;
/// Event type: absolute axis.
pub const EV_ABS: u16 = 3;
/// Event type: miscellaneous (scan codes).
pub const EV_MSC: u16 = 4;
/// `EV_SYN` code: end of a report.
pub const SYN_REPORT: u16 = 0;
/// `EV_SYN` code: the kernel dropped events.
pub const SYN_DROPPED: u16 = 3;

/// Absolute axis codes (`linux/input-event-codes.h`).
pub mod abs {
    /// Left stick x.
    pub const X: u16 = 0x00;
    /// Left stick y (down is positive).
    pub const Y: u16 = 0x01;
    /// Left trigger on `xpad`.
    pub const Z: u16 = 0x02;
    /// Right stick x.
    pub const RX: u16 = 0x03;
    /// Right stick y (down is positive).
    pub const RY: u16 = 0x04;
    /// Right trigger on `xpad`.
    pub const RZ: u16 = 0x05;
    /// D-pad x.
    pub const HAT0X: u16 = 0x10;
    /// D-pad y.
    pub const HAT0Y: u16 = 0x11;
}

/// Gamepad button codes (`linux/input-event-codes.h`).
pub mod btn {
    /// A.
    pub const SOUTH: u16 = 0x130;
    /// B.
    pub const EAST: u16 = 0x131;
    /// X.
    pub const NORTH: u16 = 0x133;
    /// Y.
    pub const WEST: u16 = 0x134;
    /// Left bumper.
    pub const TL: u16 = 0x136;
    /// Right bumper.
    pub const TR: u16 = 0x137;
    /// Back / View.
    pub const SELECT: u16 = 0x13a;
    /// Start / Menu.
    pub const START: u16 = 0x13b;
    /// Guide / Xbox.
    pub const MODE: u16 = 0x13c;
}

/// One `input_event`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputEvent {
    /// `time.tv_sec` (the kernel stamps CLOCK_REALTIME unless told otherwise by EVIOCSCLOCKID).
    pub sec: i64,
    /// `time.tv_usec`.
    pub usec: i64,
    /// `type`.
    pub kind: u16,
    /// `code`.
    pub code: u16,
    /// `value`.
    pub value: i32,
}

impl InputEvent {
    /// An event with a zero time.
    pub const fn new(kind: u16, code: u16, value: i32) -> Self {
        Self {
            sec: 0,
            usec: 0,
            kind,
            code,
            value,
        }
    }

    /// `SYN_REPORT`.
    pub const fn syn() -> Self {
        Self::new(EV_SYN, SYN_REPORT, 0)
    }

    /// Decodes 24 native-endian bytes.
    pub fn decode(b: &[u8; EVENT_BYTES]) -> Self {
        let i64_at = |o: usize| i64::from_ne_bytes(b[o..o + 8].try_into().unwrap());
        Self {
            sec: i64_at(0),
            usec: i64_at(8),
            kind: u16::from_ne_bytes([b[16], b[17]]),
            code: u16::from_ne_bytes([b[18], b[19]]),
            value: i32::from_ne_bytes([b[20], b[21], b[22], b[23]]),
        }
    }

    /// Encodes it as the kernel does (for tests and stand-ins).
    pub fn encode(&self) -> [u8; EVENT_BYTES] {
        let mut b = [0u8; EVENT_BYTES];
        b[0..8].copy_from_slice(&self.sec.to_ne_bytes());
        b[8..16].copy_from_slice(&self.usec.to_ne_bytes());
        b[16..18].copy_from_slice(&self.kind.to_ne_bytes());
        b[18..20].copy_from_slice(&self.code.to_ne_bytes());
        b[20..24].copy_from_slice(&self.value.to_ne_bytes());
        b
    }
}

/// The range of one absolute axis, as `EVIOCGABS` would report it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AbsAxis {
    /// The ABS code.
    pub code: u16,
    /// Smallest value.
    pub min: i32,
    /// Largest value.
    pub max: i32,
    /// Values within this of the centre (of `min` for a unipolar axis) read as zero; the rest
    /// of the travel is rescaled, so there is no step.
    #[serde(default)]
    pub flat: i32,
    /// A trigger: `min`..`max` → 0..1 instead of -1..1.
    #[serde(default)]
    pub unipolar: bool,
}

impl AbsAxis {
    /// `value` normalised to [-1, 1] ([0, 1] when unipolar), flat removed.
    pub fn normalise(&self, value: i32) -> f64 {
        let (min, max, v) = (self.min as f64, self.max as f64, value as f64);
        let span = max - min;
        if self.unipolar {
            let n = ((v - min) / span).clamp(0.0, 1.0);
            dead_band(n, (self.flat as f64 / span).clamp(0.0, 0.99))
        } else {
            let half = span / 2.0;
            let n = ((v - (min + max) / 2.0) / half).clamp(-1.0, 1.0);
            dead_band(n, (self.flat as f64 / half).clamp(0.0, 0.99))
        }
    }
}

fn default_axes() -> Vec<AbsAxis> {
    let stick = |code| AbsAxis {
        code,
        min: -32768,
        max: 32767,
        flat: 128,
        unipolar: false,
    };
    let trigger = |code| AbsAxis {
        code,
        min: 0,
        max: 1023,
        flat: 0,
        unipolar: true,
    };
    let hat = |code| AbsAxis {
        code,
        min: -1,
        max: 1,
        flat: 0,
        unipolar: false,
    };
    vec![
        stick(abs::X),
        stick(abs::Y),
        stick(abs::RX),
        stick(abs::RY),
        trigger(abs::Z),
        trigger(abs::RZ),
        hat(abs::HAT0X),
        hat(abs::HAT0Y),
    ]
}

/// Where the pad is and its axis ranges.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GamepadConfig {
    /// The event device, e.g. `/dev/input/by-id/usb-...-event-joystick`.
    pub path: PathBuf,
    /// The axes read; others are ignored. Default: an Xbox-style pad under `xpad` (sticks
    /// ±32767 with flat 128, triggers ABS_Z/ABS_RZ 0..1023 as on an Xbox One pad (an Xbox 360 pad
    /// reports 0..255), d-pad hat ±1).
    #[serde(default = "default_axes")]
    pub axes: Vec<AbsAxis>,
}

impl GamepadConfig {
    /// The default axes at `path`.
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self {
            path: path.into(),
            axes: default_axes(),
        }
    }

    /// Checks the axis ranges.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (i, a) in self.axes.iter().enumerate() {
            let bad = |why: String| ConfigError::Invalid {
                field: format!("gamepad.axes[{i}] (code {:#x})", a.code),
                why,
            };
            if a.code as usize >= MAX_AXES {
                return Err(bad(format!("code is not below {MAX_AXES}")));
            }
            if a.min >= a.max {
                return Err(bad(format!("min {} is not below max {}", a.min, a.max)));
            }
            if a.flat < 0 {
                return Err(bad(format!("flat {} is negative", a.flat)));
            }
            if self.axes[..i].iter().any(|b| b.code == a.code) {
                return Err(bad("the code is listed twice".into()));
            }
        }
        Ok(())
    }
}

/// Counters of what the stream carried.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct GamepadCounts {
    /// `SYN_REPORT`s applied.
    pub reports: u64,
    /// `SYN_DROPPED`s seen.
    pub dropped: u64,
    /// Events of types other than `EV_SYN`, `EV_KEY`, `EV_ABS`, or for axes not configured, or
    /// for key codes out of range: skipped.
    pub skipped: u64,
}

/// A gamepad read from `R`, which must not block (the device node opened `O_NONBLOCK`, or a
/// non-blocking pipe): `WouldBlock` ends a poll.
#[derive(Debug)]
pub struct Gamepad<R> {
    link: Link<R>,
    axes: [Option<AbsAxis>; MAX_AXES],
    stage: Inputs,
    stage_presses: Buttons,
    dropping: bool,
    last_time: (i64, i64),
    counts: GamepadCounts,
}

impl Gamepad<std::fs::File> {
    /// Opens `cfg.path` read-only and non-blocking.
    pub fn open(cfg: &GamepadConfig) -> Result<Self, DeviceError> {
        let file = OpenOptions::new()
            .read(true)
            .custom_flags(libc::O_NONBLOCK | libc::O_CLOEXEC)
            .open(&cfg.path)
            .map_err(|source| DeviceError::Open {
                device: describe(&cfg.path),
                source,
            })?;
        Self::from_reader(file, &cfg.path, cfg)
    }
}

fn describe(path: &Path) -> String {
    format!("evdev {}", path.display())
}

impl<R: Read> Gamepad<R> {
    /// Reads records from `reader` (`path` only names it in messages).
    pub fn from_reader(reader: R, path: &Path, cfg: &GamepadConfig) -> Result<Self, DeviceError> {
        let who = describe(path);
        cfg.validate().map_err(|source| DeviceError::Config {
            device: who.clone(),
            source,
        })?;
        let mut axes = [None; MAX_AXES];
        for a in &cfg.axes {
            axes[a.code as usize] = Some(*a);
        }
        Ok(Self {
            link: Link::new(reader, who),
            axes,
            stage: Inputs::default(),
            stage_presses: Buttons::new(),
            dropping: false,
            last_time: (0, 0),
            counts: GamepadCounts::default(),
        })
    }

    /// What the stream carried so far.
    pub fn counts(&self) -> GamepadCounts {
        self.counts
    }

    /// The kernel's time stamp of the last `SYN_REPORT` (seconds, microseconds).
    pub fn last_event_time(&self) -> (i64, i64) {
        self.last_time
    }

    /// Applies one event; true when it completed a report.
    fn apply(&mut self, ev: InputEvent) -> bool {
        if ev.kind == EV_SYN {
            match ev.code {
                SYN_REPORT => {
                    if self.dropping {
                        self.dropping = false;
                        self.stage = Inputs::default();
                        self.stage_presses.clear();
                    }
                    self.link.inputs.axes = self.stage.axes;
                    self.link.inputs.buttons = self.stage.buttons;
                    self.link.presses.union_with(&self.stage_presses);
                    self.stage_presses.clear();
                    self.last_time = (ev.sec, ev.usec);
                    self.counts.reports += 1;
                    return true;
                }
                SYN_DROPPED => {
                    self.dropping = true;
                    self.counts.dropped += 1;
                }
                _ => {}
            }
            return false;
        }
        if self.dropping {
            return false;
        }
        match ev.kind {
            EV_ABS => match self.axes.get(ev.code as usize).copied().flatten() {
                Some(a) => self.stage.axes[ev.code as usize] = a.normalise(ev.value),
                None => self.counts.skipped += 1,
            },
            EV_KEY => {
                let was = self.stage.buttons.contains(ev.code);
                let on = ev.value != 0;
                if self.stage.buttons.set(ev.code, on) {
                    if on && !was {
                        self.stage_presses.set(ev.code, true);
                    }
                } else {
                    self.counts.skipped += 1;
                }
            }
            _ => self.counts.skipped += 1,
        }
        false
    }
}

impl<R: Read> Stream for Gamepad<R> {
    type Reader = R;
    const WIRE: Wire = Wire {
        chunk: 64 * EVENT_BYTES,
        record: EVENT_BYTES,
        record_name: "input_event",
        end: "end of stream",
    };

    link_in_field!(R);

    fn record(&mut self, rec: &[u8], _now: Timestamp) -> bool {
        self.apply(InputEvent::decode(rec.try_into().expect("one input_event")))
    }
}

/// A starting mapping for an Xbox-style pad, in the base frame with x forward, y left, z up:
/// left stick up/down → vx, left/right → vy, right stick up/down → vz, right stick left/right →
/// wz, d-pad → wx and wy; up to 0.1 m/s and 0.5 rad/s with a 10 % dead band on the sticks. Left
/// bumper the dead-man (held); Start = start, Back = stop, A = success, B = failure, Guide =
/// quit. Staleness off: evdev reports only changes, so a stick held still sends nothing.
pub fn default_mapping() -> Mapping {
    let stick = |code: u16, scale| Some(AxisMap::new(code as usize, scale).with_dead_band(0.1));
    Mapping {
        vx: stick(abs::Y, 0.1).map(AxisMap::inverted),
        vy: stick(abs::X, 0.1).map(AxisMap::inverted),
        vz: stick(abs::RY, 0.1).map(AxisMap::inverted),
        wx: Some(AxisMap::new(abs::HAT0X as usize, 0.5)),
        wy: Some(AxisMap::new(abs::HAT0Y as usize, 0.5).inverted()),
        wz: stick(abs::RX, 0.5).map(AxisMap::inverted),
        max_linear: 0.1,
        max_angular: 0.5,
        deadman: btn::TL,
        start: Some(btn::START),
        stop: Some(btn::SELECT),
        success: Some(btn::SOUTH),
        failure: Some(btn::EAST),
        quit: Some(btn::MODE),
        stale_after_ms: 0,
    }
}

//! Teleoperation input devices and their mapping to a 6-DoF tool twist.
//!
//! Three devices, each read without blocking from a control loop:
//! - [`spacenav::SpaceNav`]: a 3Dconnexion SpaceMouse through spacenavd's AF_UNIX socket;
//! - [`evdev::Gamepad`]: a gamepad through Linux evdev `input_event` records;
//! - [`keyboard::Keyboard`]: keys from a raw-mode terminal (or any byte stream).
//!
//! Each implements [`Device`]: `poll(now)` drains what the device has sent, and [`Inputs`] holds
//! its axes (normalised to [-1, 1]) and buttons after the last complete report. A [`Teleop`]
//! wraps a device with a [`Mapping`] and turns every poll into a [`TeleopState`]: the twist
//! (dead-banded, scaled, norm-clamped), the dead-man, the buttons held and the label events
//! (start/stop/success/failure/quit, each edge reported once).
//!
//! The twist is awm-core's [`Twist`] (`linear` m/s, `angular` rad/s), the one twist type of the
//! workspace.
//!
//! None of this has met real hardware; the tests speak the wire formats through sockets, pipes
//! and a pseudo-terminal.

pub mod config;
pub mod evdev;
pub mod keyboard;
pub mod mapping;
pub mod spacenav;
mod stream;

use std::io;

use awm_core::Timestamp;
pub use awm_core::Twist;

pub use config::{AnyDevice, DeviceKind, OpenError, TeleopConfig};
pub use mapping::{AxisMap, ConfigError, Mapping};

/// Number of axis slots in [`Inputs`] (evdev's `ABS_CNT`: every ABS code fits).
pub const MAX_AXES: usize = 64;

/// Number of button codes [`Buttons`] holds (evdev's `KEY_CNT`: every key/button code fits).
pub const MAX_BUTTONS: usize = 768;

const BUTTON_WORDS: usize = MAX_BUTTONS / 64;

/// A set of button codes below [`MAX_BUTTONS`]: evdev key codes, spacenavd button numbers or
/// the keyboard's own codes ([`keyboard::buttons`]).
#[derive(Clone, Copy, PartialEq, Eq, Default, Hash)]
pub struct Buttons([u64; BUTTON_WORDS]);

impl Buttons {
    /// The empty set.
    pub const fn new() -> Self {
        Self([0; BUTTON_WORDS])
    }

    /// Whether `code` is in the set (codes out of range never are).
    pub fn contains(&self, code: u16) -> bool {
        let c = code as usize;
        c < MAX_BUTTONS && self.0[c / 64] & (1 << (c % 64)) != 0
    }

    /// Adds or removes `code`; returns false (and does nothing) when it is out of range.
    pub fn set(&mut self, code: u16, on: bool) -> bool {
        let c = code as usize;
        if c >= MAX_BUTTONS {
            return false;
        }
        if on {
            self.0[c / 64] |= 1 << (c % 64);
        } else {
            self.0[c / 64] &= !(1 << (c % 64));
        }
        true
    }

    /// Whether the set is empty.
    pub fn is_empty(&self) -> bool {
        self.0.iter().all(|w| *w == 0)
    }

    /// Removes every code.
    pub fn clear(&mut self) {
        self.0 = [0; BUTTON_WORDS];
    }

    /// Adds every code of `other`.
    pub fn union_with(&mut self, other: &Buttons) {
        for (a, b) in self.0.iter_mut().zip(other.0.iter()) {
            *a |= *b;
        }
    }

    /// The codes in the set, ascending.
    pub fn iter(&self) -> impl Iterator<Item = u16> + '_ {
        (0..MAX_BUTTONS as u16).filter(|c| self.contains(*c))
    }
}

impl std::fmt::Debug for Buttons {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_set().entries(self.iter()).finish()
    }
}

/// What a device reported, as of its last complete report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inputs {
    /// Axis values normalised to [-1, 1] (unipolar axes to [0, 1]), indexed by the device's
    /// axis number (spacenavd: 0..6 = x y z rx ry rz; evdev: the ABS code; keyboard: 0..6).
    pub axes: [f64; MAX_AXES],
    /// The buttons held.
    pub buttons: Buttons,
    /// When the last complete report was read (the `now` given to [`Device::poll`]); `None`
    /// before the first.
    pub last_report: Option<Timestamp>,
}

impl Default for Inputs {
    fn default() -> Self {
        Self {
            axes: [0.0; MAX_AXES],
            buttons: Buttons::new(),
            last_report: None,
        }
    }
}

/// A teleoperation input device read without blocking. The crate's three devices share one
/// implementation of it (the crate-private `stream` module).
pub trait Device {
    /// Reads everything the device has sent so far without blocking and folds the complete
    /// reports into [`Device::inputs`]. `Ok(true)` when at least one report arrived. An error
    /// (the device disappeared, a malformed stream) is returned only after the reports read
    /// before it have been delivered by an `Ok` poll, and is sticky.
    fn poll(&mut self, now: Timestamp) -> Result<bool, DeviceError>;

    /// The state after the last complete report.
    fn inputs(&self) -> &Inputs;

    /// Buttons pressed (released → pressed edges) since the last call, so that a press and a
    /// release between two polls still counts once.
    fn take_presses(&mut self) -> Buttons;

    /// What and where the device is, for messages (e.g. `spacenavd socket /var/run/spnav.sock`).
    fn describe(&self) -> &str;
}

/// A device could not be opened or read.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// Opening or connecting failed.
    #[error("{device}: cannot open: {source}")]
    Open {
        /// The device and its path.
        device: String,
        /// Why.
        source: io::Error,
    },
    /// Setting the device up (non-blocking mode, terminal attributes) failed.
    #[error("{device}: {what} failed: {source}")]
    Setup {
        /// The device and its path.
        device: String,
        /// The call that failed.
        what: &'static str,
        /// Why.
        source: io::Error,
    },
    /// The device's configuration is unusable.
    #[error("{device}: {source}")]
    Config {
        /// The device and its path.
        device: String,
        /// What is wrong.
        source: ConfigError,
    },
    /// The device or its daemon went away (end of stream, connection reset, device unplugged).
    #[error("{device}: disconnected: {why}")]
    Disconnected {
        /// The device and its path.
        device: String,
        /// What was seen (`end of stream`, the errno text).
        why: String,
    },
    /// The stream ended in the middle of a fixed-size record.
    #[error("{device}: stream ended inside a {record}: {have} of {need} bytes")]
    Truncated {
        /// The device and its path.
        device: String,
        /// The record kind (`spacenavd event`, `input_event`).
        record: &'static str,
        /// Bytes of it received.
        have: usize,
        /// Its size.
        need: usize,
    },
    /// A read failed for another reason.
    #[error("{device}: read failed: {source}")]
    Read {
        /// The device and its path.
        device: String,
        /// Why.
        source: io::Error,
    },
}

/// Polling a [`Teleop`] failed; the caller commands zero ([`TeleopState::zero`]) and marks
/// the episode.
#[derive(Debug, thiserror::Error)]
pub enum TeleopError {
    /// The device failed (this poll).
    #[error(transparent)]
    Device(#[from] DeviceError),
    /// The device failed at an earlier poll and stays failed.
    #[error("{device}: failed earlier and stays failed: {first}")]
    Failed {
        /// The device and its path.
        device: String,
        /// The first error's text.
        first: String,
    },
    /// An axis value the mapping uses is NaN or infinite.
    #[error("{device}: axis {axis} is not finite ({value}); twist zeroed")]
    NonFinite {
        /// The device and its path.
        device: String,
        /// The device's axis number.
        axis: usize,
        /// The value.
        value: f64,
    },
}

/// Label edges since the previous poll, each reported once.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Events {
    /// The start button was pressed.
    pub start: bool,
    /// The stop button was pressed.
    pub stop: bool,
    /// The success label button was pressed.
    pub success: bool,
    /// The failure label button was pressed.
    pub failure: bool,
    /// The quit button was pressed.
    pub quit: bool,
}

impl Events {
    /// Whether any event is set.
    pub fn any(&self) -> bool {
        self.start || self.stop || self.success || self.failure || self.quit
    }
}

/// One poll's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeleopState {
    /// `[vx, vy, vz, wx, wy, wz]`, m/s and rad/s; zero unless `deadman`.
    pub twist: Twist,
    /// The dead-man button is held and the device is not stale.
    pub deadman: bool,
    /// No report for longer than the mapping's `stale_after_ms`.
    pub stale: bool,
    /// The buttons held.
    pub buttons: Buttons,
    /// Label edges since the previous poll.
    pub events: Events,
    /// The poll's time.
    pub timestamp: Timestamp,
}

impl TeleopState {
    /// Zero twist, dead-man released, nothing held: what to command when polling failed.
    pub fn zero(now: Timestamp) -> Self {
        Self {
            twist: Twist::ZERO,
            deadman: false,
            stale: false,
            buttons: Buttons::new(),
            events: Events::default(),
            timestamp: now,
        }
    }
}

/// A device and its mapping.
#[derive(Debug)]
pub struct Teleop<D> {
    device: D,
    mapping: Mapping,
    failed: Option<String>,
}

impl<D: Device> Teleop<D> {
    /// Wraps `device`; the mapping is checked first.
    pub fn new(device: D, mapping: Mapping) -> Result<Self, ConfigError> {
        mapping.validate()?;
        Ok(Self {
            device,
            mapping,
            failed: None,
        })
    }

    /// The device.
    pub fn device(&self) -> &D {
        &self.device
    }

    /// The device, mutably.
    pub fn device_mut(&mut self) -> &mut D {
        &mut self.device
    }

    /// The mapping.
    pub fn mapping(&self) -> &Mapping {
        &self.mapping
    }

    /// Whether the device has failed (every later poll fails too).
    pub fn has_failed(&self) -> bool {
        self.failed.is_some()
    }

    /// Reads the device and maps its state. On `Err` the caller commands
    /// [`TeleopState::zero`]; label presses are kept for the next successful poll when the
    /// error is a non-finite axis.
    pub fn poll(&mut self, now: Timestamp) -> Result<TeleopState, TeleopError> {
        if let Some(first) = &self.failed {
            return Err(TeleopError::Failed {
                device: self.device.describe().to_string(),
                first: first.clone(),
            });
        }
        if let Err(e) = self.device.poll(now) {
            self.failed = Some(e.to_string());
            return Err(e.into());
        }
        let inputs = *self.device.inputs();
        let stale = self.mapping.stale_after_ms > 0
            && match inputs.last_report {
                None => true,
                Some(t) => now.since(t) > self.mapping.stale_after_ms * 1_000_000,
            };
        let deadman = !stale && inputs.buttons.contains(self.mapping.deadman);
        let twist = if deadman {
            self.mapping
                .twist(&inputs.axes)
                .map_err(|(axis, value)| TeleopError::NonFinite {
                    device: self.device.describe().to_string(),
                    axis,
                    value,
                })?
        } else {
            Twist::ZERO
        };
        let presses = self.device.take_presses();
        let edge = |b: Option<u16>| b.is_some_and(|c| presses.contains(c));
        let events = Events {
            start: edge(self.mapping.start),
            stop: edge(self.mapping.stop),
            success: edge(self.mapping.success),
            failure: edge(self.mapping.failure),
            quit: edge(self.mapping.quit),
        };
        Ok(TeleopState {
            twist,
            deadman,
            stale,
            buttons: inputs.buttons,
            events,
            timestamp: now,
        })
    }

    /// [`Teleop::poll`], with [`TeleopState::zero`] in place of a failed poll's state.
    pub fn poll_or_zero(&mut self, now: Timestamp) -> (TeleopState, Option<TeleopError>) {
        match self.poll(now) {
            Ok(s) => (s, None),
            Err(e) => (TeleopState::zero(now), Some(e)),
        }
    }
}

//! Keyboard teleoperation from a terminal: bytes from a raw-mode tty (or any non-blocking byte
//! stream) → the held keys → axes and buttons.
//!
//! A terminal sends a byte when a key goes down and then, while it stays down, repeats it
//! (after the repeat delay, typically 250–600 ms, then every 30–50 ms); it never says when a key
//! goes up. So a key counts as held from its byte until no byte of it came for
//! `first_repeat_ms` (before its first repeat) or `repeat_ms` (once it repeats). A terminal
//! repeats only the key pressed last: holding two motion keys moves along the later one only.
//!
//! Default keys: w/s a/d r/f = +/- x y z, i/k j/l u/o = +/- rotation about x y z, space = the
//! dead-man (toggled by default, or held), 1 = start, 2 = stop, y = success, n = failure,
//! q (or Ctrl-C as a byte) = quit. Escape sequences (arrow and function keys) are skipped.

use std::fs::{File, OpenOptions};
use std::io::Read;
use std::os::fd::{AsFd, AsRawFd, OwnedFd};
use std::os::unix::fs::OpenOptionsExt;
use std::path::Path;

use awm_core::Timestamp;
use serde::{Deserialize, Serialize};

use crate::mapping::COMPONENTS;
use crate::stream::{Link, Stream, Wire, link_in_field};
use crate::{AxisMap, Buttons, ConfigError, DeviceError, Mapping};

/// The keyboard's button codes (its [`Inputs::buttons`](crate::Inputs::buttons)).
pub mod buttons {
    /// The dead-man key (held, or toggled on).
    pub const DEADMAN: u16 = 0;
    /// Start.
    pub const START: u16 = 1;
    /// Stop.
    pub const STOP: u16 = 2;
    /// Success label.
    pub const SUCCESS: u16 = 3;
    /// Failure label.
    pub const FAILURE: u16 = 4;
    /// Quit.
    pub const QUIT: u16 = 5;
}

/// How the dead-man key acts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeadmanMode {
    /// Each press flips it (the terminal's repeats of a held key do not).
    Toggle,
    /// Held while the key repeats (needs the terminal's auto-repeat).
    Hold,
}

fn default_axes() -> [String; 6] {
    ["ws", "ad", "rf", "ik", "jl", "uo"].map(String::from)
}
const fn c_space() -> char {
    ' '
}
const fn c_start() -> char {
    '1'
}
const fn c_stop() -> char {
    '2'
}
const fn c_success() -> char {
    'y'
}
const fn c_failure() -> char {
    'n'
}
const fn c_quit() -> char {
    'q'
}
const fn toggle() -> DeadmanMode {
    DeadmanMode::Toggle
}
const fn first_repeat() -> u64 {
    600
}
const fn repeat() -> u64 {
    100
}

/// The key map and repeat timing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeyboardConfig {
    /// Per twist component (vx vy vz wx wy wz), two keys: the + key then the - key.
    #[serde(default = "default_axes")]
    pub axes: [String; 6],
    /// The dead-man key.
    #[serde(default = "c_space")]
    pub deadman: char,
    /// Toggle or hold.
    #[serde(default = "toggle")]
    pub deadman_mode: DeadmanMode,
    /// Start key.
    #[serde(default = "c_start")]
    pub start: char,
    /// Stop key.
    #[serde(default = "c_stop")]
    pub stop: char,
    /// Success key.
    #[serde(default = "c_success")]
    pub success: char,
    /// Failure key.
    #[serde(default = "c_failure")]
    pub failure: char,
    /// Quit key.
    #[serde(default = "c_quit")]
    pub quit: char,
    /// A key is released when no byte of it came for this long after its first byte (the
    /// terminal's repeat delay must be shorter).
    #[serde(default = "first_repeat")]
    pub first_repeat_ms: u64,
    /// ... or for this long once it repeats (the repeat interval must be shorter).
    #[serde(default = "repeat")]
    pub repeat_ms: u64,
}

impl Default for KeyboardConfig {
    fn default() -> Self {
        Self {
            axes: default_axes(),
            deadman: c_space(),
            deadman_mode: toggle(),
            start: c_start(),
            stop: c_stop(),
            success: c_success(),
            failure: c_failure(),
            quit: c_quit(),
            first_repeat_ms: first_repeat(),
            repeat_ms: repeat(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    None,
    Axis(usize, i8),
    Button(u16),
}

fn key_byte(field: &str, c: char) -> Result<u8, ConfigError> {
    if c.is_ascii_graphic() || c == ' ' {
        Ok(c.to_ascii_lowercase() as u8)
    } else {
        Err(ConfigError::Invalid {
            field: format!("keyboard.{field}"),
            why: format!("{c:?} is not a printable ASCII key"),
        })
    }
}

impl KeyboardConfig {
    fn table(&self) -> Result<[Role; 128], ConfigError> {
        let mut t = [Role::None; 128];
        let mut put = |field: String, c: char, role: Role| -> Result<(), ConfigError> {
            let b = key_byte(&field, c)?;
            if t[b as usize] != Role::None {
                return Err(ConfigError::Invalid {
                    field: format!("keyboard.{field}"),
                    why: format!("key {c:?} is already bound"),
                });
            }
            t[b as usize] = role;
            Ok(())
        };
        for (i, keys) in self.axes.iter().enumerate() {
            let cs: Vec<char> = keys.chars().collect();
            if cs.len() != 2 {
                return Err(ConfigError::Invalid {
                    field: format!("keyboard.axes[{i}] ({})", COMPONENTS[i]),
                    why: format!("{keys:?} is not two keys (+ then -)"),
                });
            }
            put(format!("axes[{i}]"), cs[0], Role::Axis(i, 1))?;
            put(format!("axes[{i}]"), cs[1], Role::Axis(i, -1))?;
        }
        put(
            "deadman".into(),
            self.deadman,
            Role::Button(buttons::DEADMAN),
        )?;
        put("start".into(), self.start, Role::Button(buttons::START))?;
        put("stop".into(), self.stop, Role::Button(buttons::STOP))?;
        put(
            "success".into(),
            self.success,
            Role::Button(buttons::SUCCESS),
        )?;
        put(
            "failure".into(),
            self.failure,
            Role::Button(buttons::FAILURE),
        )?;
        put("quit".into(), self.quit, Role::Button(buttons::QUIT))?;
        if self.first_repeat_ms == 0 || self.repeat_ms == 0 {
            return Err(ConfigError::Invalid {
                field: "keyboard.first_repeat_ms / repeat_ms".into(),
                why: "must be above 0".into(),
            });
        }
        Ok(t)
    }

    /// Checks the key map.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.table().map(|_| ())
    }
}

#[derive(Debug, Clone, Copy)]
struct Held {
    last: Timestamp,
    repeated: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum EscState {
    Ground,
    AfterEsc,
    InSequence,
}

/// Keys read from `R` (non-blocking: `WouldBlock` ends a poll).
#[derive(Debug)]
pub struct Keyboard<R> {
    link: Link<R>,
    table: [Role; 128],
    mode: DeadmanMode,
    first_repeat_ns: u64,
    repeat_ns: u64,
    held: [Option<Held>; 128],
    toggled: bool,
    esc: EscState,
    _raw: Option<RawMode>,
}

impl Keyboard<File> {
    /// Opens the controlling terminal (`/dev/tty`, its own non-blocking file description, so
    /// the shell's stdin stays blocking) and puts it in raw mode until this is dropped.
    pub fn open_tty(cfg: &KeyboardConfig) -> Result<Self, DeviceError> {
        let path = Path::new("/dev/tty");
        let who = describe(path);
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY | libc::O_CLOEXEC)
            .open(path)
            .map_err(|source| DeviceError::Open {
                device: who.clone(),
                source,
            })?;
        let raw = RawMode::enable(&file, &who)?;
        let mut k = Self::from_reader(file, path, cfg)?;
        k._raw = Some(raw);
        Ok(k)
    }
}

fn describe(path: &Path) -> String {
    format!("keyboard {}", path.display())
}

impl<R: Read> Keyboard<R> {
    /// Reads key bytes from `reader` (`path` only names it in messages).
    pub fn from_reader(reader: R, path: &Path, cfg: &KeyboardConfig) -> Result<Self, DeviceError> {
        let who = describe(path);
        let table = cfg.table().map_err(|source| DeviceError::Config {
            device: who.clone(),
            source,
        })?;
        Ok(Self {
            link: Link::new(reader, who),
            table,
            mode: cfg.deadman_mode,
            first_repeat_ns: cfg.first_repeat_ms * 1_000_000,
            repeat_ns: cfg.repeat_ms * 1_000_000,
            held: [None; 128],
            toggled: false,
            esc: EscState::Ground,
            _raw: None,
        })
    }

    /// Whether the dead-man is toggled on (toggle mode).
    pub fn deadman_toggled(&self) -> bool {
        self.toggled
    }

    fn key(&mut self, b: u8, now: Timestamp) {
        // Escape sequences: ESC [ params final, ESC O x, ESC x.
        match self.esc {
            EscState::AfterEsc => {
                self.esc = if b == b'[' || b == b'O' {
                    EscState::InSequence
                } else {
                    EscState::Ground
                };
                return;
            }
            EscState::InSequence => {
                if (0x40..=0x7e).contains(&b) {
                    self.esc = EscState::Ground;
                }
                return;
            }
            EscState::Ground => {}
        }
        if b == 0x1b {
            self.esc = EscState::AfterEsc;
            return;
        }
        let b = if b == 0x03 {
            // Ctrl-C as a byte (ISIG off, or a pipe): quit.
            self.table
                .iter()
                .position(|r| *r == Role::Button(buttons::QUIT))
                .map_or(b, |i| i as u8)
        } else {
            b.to_ascii_lowercase()
        };
        if b >= 128 || self.table[b as usize] == Role::None {
            return;
        }
        // A byte after the key's timeout is a new press, even when no poll expired it yet.
        if let Some(h) = self.held[b as usize]
            && now.since(h.last) > self.timeout(h)
        {
            self.held[b as usize] = None;
        }
        match &mut self.held[b as usize] {
            Some(h) => {
                h.last = now;
                h.repeated = true;
            }
            slot @ None => {
                *slot = Some(Held {
                    last: now,
                    repeated: false,
                });
                if let Role::Button(code) = self.table[b as usize] {
                    self.link.presses.set(code, true);
                    if code == buttons::DEADMAN && self.mode == DeadmanMode::Toggle {
                        self.toggled = !self.toggled;
                    }
                }
            }
        }
    }

    fn timeout(&self, h: Held) -> u64 {
        if h.repeated {
            self.repeat_ns
        } else {
            self.first_repeat_ns
        }
    }

    fn expire_and_build(&mut self, now: Timestamp) {
        let mut axes = [0.0f64; 6];
        let mut held_buttons = Buttons::new();
        for (b, slot) in self.held.iter_mut().enumerate() {
            let Some(h) = slot else { continue };
            let timeout = if h.repeated {
                self.repeat_ns
            } else {
                self.first_repeat_ns
            };
            if now.since(h.last) > timeout {
                *slot = None;
                continue;
            }
            match self.table[b] {
                Role::Axis(i, s) => axes[i] += s as f64,
                Role::Button(code) => {
                    held_buttons.set(code, true);
                }
                Role::None => {}
            }
        }
        if self.mode == DeadmanMode::Toggle {
            held_buttons.set(buttons::DEADMAN, self.toggled);
        }
        self.link.inputs.axes[..6].copy_from_slice(&axes);
        self.link.inputs.buttons = held_buttons;
    }
}

impl<R: Read> Stream for Keyboard<R> {
    type Reader = R;
    const WIRE: Wire = Wire {
        chunk: 256,
        record: 1,
        record_name: "key byte",
        end: "end of input",
    };

    link_in_field!(R);

    /// Every byte counts as a report, a key or not (`last_report` is the last byte's time).
    fn record(&mut self, rec: &[u8], now: Timestamp) -> bool {
        self.key(rec[0], now);
        true
    }

    /// Releases the keys whose repeats stopped; reports a change of the axes or buttons.
    fn settle(&mut self, now: Timestamp) -> bool {
        let before = (self.link.inputs.axes, self.link.inputs.buttons);
        self.expire_and_build(now);
        before != (self.link.inputs.axes, self.link.inputs.buttons)
    }
}

/// Terminal raw mode (no line buffering, no echo, no CR→NL, no flow control; signals and output
/// processing kept) until dropped, which restores the attributes saved at [`RawMode::enable`].
/// It keeps its own duplicate of the descriptor, so the terminal is restored even when the
/// original is closed first.
#[derive(Debug)]
pub struct RawMode {
    fd: OwnedFd,
    saved: libc::termios,
}

impl RawMode {
    /// Saves `tty`'s attributes and switches it to raw mode.
    pub fn enable(tty: &impl AsFd, who: &str) -> Result<Self, DeviceError> {
        let setup = |what, source| DeviceError::Setup {
            device: who.to_string(),
            what,
            source,
        };
        let fd = tty
            .as_fd()
            .try_clone_to_owned()
            .map_err(|e| setup("dup", e))?;
        // SAFETY: an all-zero termios is a valid value for tcgetattr to overwrite.
        let mut saved: libc::termios = unsafe { std::mem::zeroed() };
        // SAFETY: `fd` is an open descriptor and `saved` a writable termios.
        if unsafe { libc::tcgetattr(fd.as_raw_fd(), &mut saved) } != 0 {
            return Err(setup("tcgetattr", std::io::Error::last_os_error()));
        }
        let mut raw = saved;
        raw.c_lflag &= !(libc::ICANON | libc::ECHO | libc::IEXTEN);
        raw.c_iflag &= !(libc::IXON | libc::ICRNL | libc::INLCR | libc::ISTRIP);
        raw.c_cc[libc::VMIN] = 1;
        raw.c_cc[libc::VTIME] = 0;
        // SAFETY: `fd` is an open descriptor and `raw` a valid termios.
        if unsafe { libc::tcsetattr(fd.as_raw_fd(), libc::TCSANOW, &raw) } != 0 {
            return Err(setup("tcsetattr", std::io::Error::last_os_error()));
        }
        Ok(Self { fd, saved })
    }
}

impl Drop for RawMode {
    fn drop(&mut self) {
        // SAFETY: `self.fd` is open (owned) and `saved` came from tcgetattr on it.
        unsafe {
            libc::tcsetattr(self.fd.as_raw_fd(), libc::TCSANOW, &self.saved);
        }
    }
}

/// The mapping for [`KeyboardConfig`]'s buttons and axes: each key gives full deflection,
/// scaled to 0.05 m/s and 0.25 rad/s (clamped at the same), the dead-man button
/// [`buttons::DEADMAN`] and the label buttons wired to [`buttons`]. Staleness off (no keys
/// pressed sends nothing).
pub fn default_mapping() -> Mapping {
    let lin = |i| Some(AxisMap::new(i, 0.05));
    let ang = |i| Some(AxisMap::new(i, 0.25));
    Mapping {
        vx: lin(0),
        vy: lin(1),
        vz: lin(2),
        wx: ang(3),
        wy: ang(4),
        wz: ang(5),
        max_linear: 0.05,
        max_angular: 0.25,
        deadman: buttons::DEADMAN,
        start: Some(buttons::START),
        stop: Some(buttons::STOP),
        success: Some(buttons::SUCCESS),
        failure: Some(buttons::FAILURE),
        quit: Some(buttons::QUIT),
        stale_after_ms: 0,
    }
}

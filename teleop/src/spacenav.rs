//! A client of spacenavd, the free 3Dconnexion SpaceMouse daemon, over its AF_UNIX socket.
//!
//! Wire format (spacenavd `src/proto_unix.c` `send_uevent`, `src/proto.h`; libspnav
//! `src/spnav.c` `proc_event`): the daemon writes events of eight native-endian `int32`s,
//! 32 bytes each. `data[0]` is the type: 0 = motion, then x y z rx ry rz and the period (ms since
//! the previous motion event); 1 = button press and 2 = button release, then the button number.
//! Types 3 (device change) and 4 (configuration change) exist only in protocol 1 and only for
//! clients that asked for them.
//!
//! This client speaks protocol 0 and never writes to the socket. spacenavd starts every client
//! at protocol 0 and switches only when the client sends the magic `0x7faa5500 | version` word;
//! in protocol 1 replies to requests (32-byte `reqresp` records) come interleaved with events on
//! the same stream, and none of the requests (names, sensitivity, device queries) is needed to
//! steer an arm. Protocol 0 is what every spacenavd version speaks. Types other than 0, 1, 2 are
//! counted and skipped.

use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};

use awm_core::Timestamp;
use serde::{Deserialize, Serialize};

use crate::stream::{Link, Stream, Wire, link_in_field};
use crate::{AxisMap, DeviceError, Mapping};

/// spacenavd's default socket (libspnav's `SPNAV_SOCK_PATH`).
pub const DEFAULT_SOCKET: &str = "/var/run/spnav.sock";

/// Bytes in one event: eight `int32`.
pub const EVENT_BYTES: usize = 32;

/// Event type: motion.
pub const UEV_MOTION: i32 = 0;
/// Event type: button pressed.
pub const UEV_PRESS: i32 = 1;
/// Event type: button released.
pub const UEV_RELEASE: i32 = 2;

fn default_socket() -> PathBuf {
    PathBuf::from(DEFAULT_SOCKET)
}

fn default_full_scale() -> f64 {
    350.0
}

/// Where spacenavd is and how far the puck goes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpaceNavConfig {
    /// The daemon's socket.
    #[serde(default = "default_socket")]
    pub socket: PathBuf,
    /// The raw motion value taken as full deflection (|value| ≥ it → ±1). spacenavd passes the
    /// device's counts times its sensitivity; about ±350 is a SpaceNavigator's range at
    /// sensitivity 1 (not measured here).
    #[serde(default = "default_full_scale")]
    pub full_scale: f64,
}

impl Default for SpaceNavConfig {
    fn default() -> Self {
        Self {
            socket: default_socket(),
            full_scale: default_full_scale(),
        }
    }
}

/// One decoded event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SpnavEvent {
    /// Motion: x y z rx ry rz, then the period in ms.
    Motion([i32; 6], i32),
    /// A button pressed.
    Press(i32),
    /// A button released.
    Release(i32),
    /// Another type (protocol 1's device and config events).
    Other(i32),
}

impl SpnavEvent {
    /// Decodes a 32-byte event.
    pub fn decode(b: &[u8; EVENT_BYTES]) -> Self {
        let w = |i: usize| i32::from_ne_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]]);
        match w(0) {
            UEV_MOTION => Self::Motion([w(1), w(2), w(3), w(4), w(5), w(6)], w(7)),
            UEV_PRESS => Self::Press(w(1)),
            UEV_RELEASE => Self::Release(w(1)),
            t => Self::Other(t),
        }
    }

    /// Encodes it as the daemon does (for stand-ins and tests).
    pub fn encode(&self) -> [u8; EVENT_BYTES] {
        let mut d = [0i32; 8];
        match *self {
            Self::Motion(m, period) => {
                d[0] = UEV_MOTION;
                d[1..7].copy_from_slice(&m);
                d[7] = period;
            }
            Self::Press(n) => {
                d[0] = UEV_PRESS;
                d[1] = n;
            }
            Self::Release(n) => {
                d[0] = UEV_RELEASE;
                d[1] = n;
            }
            Self::Other(t) => d[0] = t,
        }
        let mut out = [0u8; EVENT_BYTES];
        for (i, v) in d.iter().enumerate() {
            out[4 * i..4 * i + 4].copy_from_slice(&v.to_ne_bytes());
        }
        out
    }
}

/// Counters of what the stream carried.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SpaceNavCounts {
    /// Motion events.
    pub motion: u64,
    /// Press and release events.
    pub buttons: u64,
    /// Events of another type, or with a button number out of range, skipped.
    pub skipped: u64,
}

/// A connection to spacenavd.
#[derive(Debug)]
pub struct SpaceNav {
    link: Link<UnixStream>,
    full_scale: f64,
    last_period_ms: i32,
    counts: SpaceNavCounts,
}

impl SpaceNav {
    /// Connects to the daemon at `cfg.socket`.
    pub fn connect(cfg: &SpaceNavConfig) -> Result<Self, DeviceError> {
        let who = describe(&cfg.socket);
        let stream = UnixStream::connect(&cfg.socket).map_err(|source| DeviceError::Open {
            device: who.clone(),
            source,
        })?;
        Self::from_stream(stream, &cfg.socket, cfg.full_scale)
    }

    /// Uses an already connected stream (`path` only names it in messages).
    pub fn from_stream(
        stream: UnixStream,
        path: &Path,
        full_scale: f64,
    ) -> Result<Self, DeviceError> {
        let who = describe(path);
        stream
            .set_nonblocking(true)
            .map_err(|source| DeviceError::Setup {
                device: who.clone(),
                what: "setting the socket non-blocking",
                source,
            })?;
        Ok(Self {
            link: Link::new(stream, who),
            full_scale: if full_scale.is_finite() && full_scale > 0.0 {
                full_scale
            } else {
                default_full_scale()
            },
            last_period_ms: 0,
            counts: SpaceNavCounts::default(),
        })
    }

    /// What the stream carried so far.
    pub fn counts(&self) -> SpaceNavCounts {
        self.counts
    }

    /// The period field of the last motion event (ms since the one before, per spacenavd).
    pub fn last_period_ms(&self) -> i32 {
        self.last_period_ms
    }

    fn apply(&mut self, ev: SpnavEvent) {
        match ev {
            SpnavEvent::Motion(m, period) => {
                for (a, v) in self.link.inputs.axes.iter_mut().zip(m) {
                    *a = (v as f64 / self.full_scale).clamp(-1.0, 1.0);
                }
                self.last_period_ms = period;
                self.counts.motion += 1;
            }
            SpnavEvent::Press(n) | SpnavEvent::Release(n) => {
                let on = matches!(ev, SpnavEvent::Press(_));
                match u16::try_from(n) {
                    Ok(b) if self.link.inputs.buttons.set(b, on) => {
                        if on {
                            self.link.presses.set(b, true);
                        }
                        self.counts.buttons += 1;
                    }
                    _ => self.counts.skipped += 1,
                }
            }
            SpnavEvent::Other(_) => self.counts.skipped += 1,
        }
    }
}

fn describe(path: &Path) -> String {
    format!("spacenavd socket {}", path.display())
}

impl Stream for SpaceNav {
    type Reader = UnixStream;
    const WIRE: Wire = Wire {
        chunk: 32 * EVENT_BYTES,
        record: EVENT_BYTES,
        record_name: "spacenavd event",
        end: "the daemon closed the connection",
    };

    link_in_field!(UnixStream);

    fn record(&mut self, rec: &[u8], _now: Timestamp) -> bool {
        self.apply(SpnavEvent::decode(rec.try_into().expect("one event")));
        true
    }
}

/// A starting mapping: puck x y z → vx vy vz, rx ry rz → wx wy wz (spacenavd's axes as they
/// come; signs not checked against a real device), up to 0.1 m/s and 0.5 rad/s, 10 % dead band;
/// button 0 the dead-man (held), button 1 start. A SpaceNavigator has only these two buttons:
/// stop and the labels then come from another device or the keyboard; a SpaceMouse Pro has more
/// to assign. Stale after 500 ms: set spacenavd's `repeat-interval` below it (see the README).
pub fn default_mapping() -> Mapping {
    let lin = |i| Some(AxisMap::new(i, 0.1).with_dead_band(0.1));
    let ang = |i| Some(AxisMap::new(i, 0.5).with_dead_band(0.1));
    Mapping {
        vx: lin(0),
        vy: lin(1),
        vz: lin(2),
        wx: ang(3),
        wy: ang(4),
        wz: ang(5),
        max_linear: 0.1,
        max_angular: 0.5,
        deadman: 0,
        start: Some(1),
        stop: None,
        success: None,
        failure: None,
        quit: None,
        stale_after_ms: 500,
    }
}

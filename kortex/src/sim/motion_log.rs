//! The motion log ([`SimConfig::motion_log`](super::SimConfig::motion_log)): one line per
//! set-point change and session event, written by the simulator and read back by tests.

use std::fmt::Write as _;
use std::io::Write;

use super::Shared;
use crate::units::ReferenceFrame;

impl Shared {
    /// Appends one event to the motion log (if any), stamped now. Called with the state lock
    /// held, so the order of the lines is the order of the set-point changes.
    pub(super) fn log_motion(&self, session: u16, kind: MotionKind) {
        let Some(file) = &self.motion_log else {
            return;
        };
        let line = MotionEvent {
            t_ns: awm_core::MonotonicClock::now().nanos(),
            session,
            kind,
        }
        .to_line();
        let mut f = file.lock().unwrap_or_else(|p| p.into_inner());
        // A test tool: a failed write loses one line, never the simulator.
        let _ = f.write_all(line.as_bytes());
    }
}

/// One line of the motion log ([`SimConfig::motion_log`](super::SimConfig::motion_log)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionEvent {
    /// When the simulator applied it, ns of `CLOCK_MONOTONIC` (the clock of
    /// `awm_core::MonotonicClock`, system-wide).
    pub t_ns: u64,
    /// The session it came from (0 for the simulator itself: start, fault, timeouts of no
    /// session).
    pub session: u16,
    /// What happened.
    pub kind: MotionKind,
}

/// What a [`MotionEvent`] records.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MotionKind {
    /// The simulator started serving.
    Started,
    /// A session was created (over UDP if `udp`).
    SessionCreated {
        /// Created on the UDP port.
        udp: bool,
    },
    /// A session was closed with CloseSession.
    SessionClosed,
    /// A session was forgotten by its inactivity timeout (or after its closed connection's
    /// connection timeout).
    SessionExpired,
    /// A twist set-point was accepted, exactly as decoded from the wire (before saturation).
    Twist {
        /// Its reference frame.
        frame: ReferenceFrame,
        /// Linear part, m/s.
        linear: [f32; 3],
        /// Angular part, **deg/s** (wire units).
        angular_deg: [f32; 3],
    },
    /// A joint-speed set-point was accepted.
    JointSpeeds,
    /// `Base.Stop`: motion stopped.
    Stop,
    /// `Base.ApplyEmergencyStop`: motion stopped, arm in fault.
    EmergencyStop,
    /// A fault was injected: motion stopped, arm in fault.
    Fault,
    /// The servoing mode changed (motion stopped) to this wire value.
    ServoingMode(i32),
    /// The connection inactivity timeout of the session stopped its motion.
    ConnectionTimeout,
    /// `Base.SetAdmittance` entered admittance with this wire `AdmittanceMode` (1 CARTESIAN),
    /// or 0: admittance was left by `SetAdmittance(UNSPECIFIED)` or because the session that
    /// entered it ended (Stop, a fault, a servoing-mode change and a connection timeout leave it
    /// too; they are logged as themselves).
    Admittance(i32),
}

fn frame_name(f: ReferenceFrame) -> &'static str {
    match f {
        ReferenceFrame::Base => "base",
        ReferenceFrame::Tool => "tool",
        ReferenceFrame::Mixed => "mixed",
    }
}

fn parse3(s: &str) -> Option<[f32; 3]> {
    let mut it = s.split(',').map(|x| x.parse::<f32>());
    let v = [it.next()?.ok()?, it.next()?.ok()?, it.next()?.ok()?];
    it.next().is_none().then_some(v)
}

impl MotionEvent {
    /// Whether the event leaves the arm without a (non-zero) set-point: Stop, e-stop, fault,
    /// mode change, connection timeout, or a zero twist.
    pub fn stops_motion(&self) -> bool {
        match self.kind {
            MotionKind::Stop
            | MotionKind::EmergencyStop
            | MotionKind::Fault
            | MotionKind::ServoingMode(_)
            | MotionKind::ConnectionTimeout
            | MotionKind::Admittance(0) => true,
            MotionKind::Twist {
                linear,
                angular_deg,
                ..
            } => linear.iter().chain(&angular_deg).all(|v| *v == 0.0),
            _ => false,
        }
    }

    /// Whether the event is a non-zero twist or joint-speed set-point.
    pub fn starts_motion(&self) -> bool {
        matches!(
            self.kind,
            MotionKind::Twist { .. } | MotionKind::JointSpeeds | MotionKind::Admittance(_)
        ) && !self.stops_motion()
    }

    /// The log line, newline-terminated: `<t_ns> <kind> session=<id> [details]`.
    pub fn to_line(&self) -> String {
        let mut l = format!("{} ", self.t_ns);
        let _ = match self.kind {
            MotionKind::Started => write!(l, "started"),
            MotionKind::SessionCreated { udp } => {
                write!(l, "session_created {}", if udp { "udp" } else { "tcp" })
            }
            MotionKind::SessionClosed => write!(l, "session_closed"),
            MotionKind::SessionExpired => write!(l, "session_expired"),
            MotionKind::Twist {
                frame,
                linear: v,
                angular_deg: w,
            } => write!(
                l,
                "twist {} lin={},{},{} ang_deg={},{},{}",
                frame_name(frame),
                v[0],
                v[1],
                v[2],
                w[0],
                w[1],
                w[2]
            ),
            MotionKind::JointSpeeds => write!(l, "joint_speeds"),
            MotionKind::Stop => write!(l, "stop"),
            MotionKind::EmergencyStop => write!(l, "estop"),
            MotionKind::Fault => write!(l, "fault"),
            MotionKind::ServoingMode(m) => write!(l, "servoing_mode {m}"),
            MotionKind::ConnectionTimeout => write!(l, "connection_timeout"),
            MotionKind::Admittance(m) => write!(l, "admittance {m}"),
        };
        let _ = writeln!(l, " session={}", self.session);
        l
    }

    /// Parses a line written by [`to_line`](Self::to_line); `None` if it is not one.
    pub fn parse(line: &str) -> Option<Self> {
        let mut w = line.split_whitespace();
        let t_ns = w.next()?.parse().ok()?;
        let kind = w.next()?;
        let mut rest: Vec<&str> = w.collect();
        let session = rest
            .iter()
            .position(|x| x.starts_with("session="))
            .map(|i| rest.remove(i))?
            .strip_prefix("session=")?
            .parse()
            .ok()?;
        let kind = match (kind, rest.as_slice()) {
            ("started", []) => MotionKind::Started,
            ("session_created", [t]) => MotionKind::SessionCreated { udp: *t == "udp" },
            ("session_closed", []) => MotionKind::SessionClosed,
            ("session_expired", []) => MotionKind::SessionExpired,
            ("twist", [f, lin, ang]) => MotionKind::Twist {
                frame: match *f {
                    "base" => ReferenceFrame::Base,
                    "tool" => ReferenceFrame::Tool,
                    "mixed" => ReferenceFrame::Mixed,
                    _ => return None,
                },
                linear: parse3(lin.strip_prefix("lin=")?)?,
                angular_deg: parse3(ang.strip_prefix("ang_deg=")?)?,
            },
            ("joint_speeds", []) => MotionKind::JointSpeeds,
            ("stop", []) => MotionKind::Stop,
            ("estop", []) => MotionKind::EmergencyStop,
            ("fault", []) => MotionKind::Fault,
            ("servoing_mode", [m]) => MotionKind::ServoingMode(m.parse().ok()?),
            ("connection_timeout", []) => MotionKind::ConnectionTimeout,
            ("admittance", [m]) => MotionKind::Admittance(m.parse().ok()?),
            _ => return None,
        };
        Some(Self {
            t_ns,
            session,
            kind,
        })
    }
}

/// Reads a motion log; lines that do not parse (a partial last line) are skipped.
pub fn read_motion_log(path: &std::path::Path) -> std::io::Result<Vec<MotionEvent>> {
    Ok(std::fs::read_to_string(path)?
        .lines()
        .filter_map(MotionEvent::parse)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn motion_log_lines_round_trip() {
        for kind in [
            MotionKind::Started,
            MotionKind::SessionCreated { udp: true },
            MotionKind::SessionClosed,
            MotionKind::SessionExpired,
            MotionKind::Twist {
                frame: ReferenceFrame::Tool,
                linear: [0.02, -0.0, 1e-7],
                angular_deg: [0.0, 0.0, 2.864_789],
            },
            MotionKind::JointSpeeds,
            MotionKind::Stop,
            MotionKind::EmergencyStop,
            MotionKind::Fault,
            MotionKind::ServoingMode(3),
            MotionKind::ConnectionTimeout,
            MotionKind::Admittance(1),
            MotionKind::Admittance(0),
        ] {
            let e = MotionEvent {
                t_ns: 123_456_789_012,
                session: 7,
                kind,
            };
            assert_eq!(MotionEvent::parse(&e.to_line()), Some(e), "{}", e.to_line());
        }
        assert_eq!(MotionEvent::parse("12 twist base lin=1,2"), None);
        assert_eq!(MotionEvent::parse("garbage"), None);
    }
}

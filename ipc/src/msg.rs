//! The `#[repr(C)]` payloads that travel through shared memory.
//!
//! Every message starts with a [`MsgHeader`] that carries [`SCHEMA_VERSION`], a [`MessageKind`], a
//! `CLOCK_MONOTONIC` timestamp ([`awm_core::Timestamp`] nanoseconds) and a per-publisher sequence
//! number. All types are `Copy`, hold no pointers, spell out their padding as `reserved` fields
//! (always written as zero) and have their size asserted at compile time, so the Rust layout, the
//! Python `ctypes` mirror (`ipc/python/awm_ipc.py`) and the iceoryx2 type check agree.
//!
//! Enums travel as `u32` (0 is never a valid value, so a zeroed message fails [`check`]).
//!
//! [`check`]: TwistCommand::check

use awm_core::Timestamp;
use iceoryx2::prelude::ZeroCopySend;

use crate::IpcError;

/// Version of the wire layout of every awm message. Bumped on any change of a field's meaning,
/// type, order or of a message's size; the iceoryx2 type names carry it too (`awm.TwistCommand.v1`),
/// so peers built against different versions fail to open the service with `IncompatibleTypes`
/// instead of misreading memory.
pub const SCHEMA_VERSION: u32 = 3;

/// Which message a header belongs to (a cross-check against a payload being read as the wrong
/// type).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MessageKind {
    /// [`TwistCommand`].
    TwistCommand = 1,
    /// [`ArmState`].
    ArmState = 2,
    /// [`AudioChunk`].
    AudioChunk = 3,
    /// [`CameraFrameHeader`].
    CameraFrame = 4,
    /// [`Heartbeat`].
    Heartbeat = 5,
    /// [`Telemetry`].
    Telemetry = 6,
    /// [`PianoStep`].
    PianoStep = 7,
    /// [`PianoObs`].
    PianoObs = 8,
    /// [`TeleopState`].
    TeleopState = 9,
}

impl MessageKind {
    /// The kind with the wire value `v`.
    pub fn from_u32(v: u32) -> Option<Self> {
        Some(match v {
            1 => Self::TwistCommand,
            2 => Self::ArmState,
            3 => Self::AudioChunk,
            4 => Self::CameraFrame,
            5 => Self::Heartbeat,
            6 => Self::Telemetry,
            7 => Self::PianoStep,
            8 => Self::PianoObs,
            9 => Self::TeleopState,
            _ => return None,
        })
    }

    /// The message's name, for errors.
    pub const fn name(self) -> &'static str {
        match self {
            Self::TwistCommand => "TwistCommand",
            Self::ArmState => "ArmState",
            Self::AudioChunk => "AudioChunk",
            Self::CameraFrame => "CameraFrame",
            Self::Heartbeat => "Heartbeat",
            Self::Telemetry => "Telemetry",
            Self::PianoStep => "PianoStep",
            Self::PianoObs => "PianoObs",
            Self::TeleopState => "TeleopState",
        }
    }
}

/// The 24-byte header at offset 0 of every message.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("awm.MsgHeader.v1")]
pub struct MsgHeader {
    /// [`SCHEMA_VERSION`] of the writer.
    pub schema_version: u32,
    /// [`MessageKind`] as `u32`.
    pub kind: u32,
    /// `CLOCK_MONOTONIC` nanoseconds ([`awm_core::MonotonicClock`]); for [`AudioChunk`] the time
    /// of the first sample, for [`CameraFrameHeader`] the exposure time.
    pub timestamp_ns: u64,
    /// Per-publisher counter, +1 per message; gaps mean dropped messages.
    pub sequence: u64,
}

impl MsgHeader {
    /// A header of the current schema.
    pub const fn new(kind: MessageKind, timestamp: Timestamp, sequence: u64) -> Self {
        Self {
            schema_version: SCHEMA_VERSION,
            kind: kind as u32,
            timestamp_ns: timestamp.0,
            sequence,
        }
    }

    /// The timestamp.
    pub const fn timestamp(&self) -> Timestamp {
        Timestamp(self.timestamp_ns)
    }

    /// Rejects a foreign schema version or a header of another message kind.
    pub fn check(&self, expected: MessageKind) -> Result<(), IpcError> {
        if self.schema_version != SCHEMA_VERSION {
            return Err(IpcError::SchemaVersion {
                message: expected.name(),
                found: self.schema_version,
                expected: SCHEMA_VERSION,
            });
        }
        if self.kind != expected as u32 {
            return Err(IpcError::WrongKind {
                message: expected.name(),
                found: self.kind,
            });
        }
        Ok(())
    }
}

fn finite(message: &'static str, field: &'static str, v: &[f64]) -> Result<(), IpcError> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(IpcError::NonFinite {
            message,
            field,
            index: i,
        }),
    }
}

fn unknown(message: &'static str, field: &'static str, value: u32) -> IpcError {
    IpcError::UnknownEnum {
        message,
        field,
        value,
    }
}

macro_rules! wire_enum {
    ($(#[$m:meta])* $name:ident { $($(#[$vm:meta])* $var:ident = $val:literal),+ $(,)? }) => {
        $(#[$m])*
        #[repr(u32)]
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum $name { $($(#[$vm])* $var = $val),+ }

        impl $name {
            /// Every variant.
            pub const ALL: &'static [$name] = &[$($name::$var),+];

            /// The variant with the wire value `v`.
            pub fn from_u32(v: u32) -> Option<Self> {
                match v { $($val => Some(Self::$var),)+ _ => None }
            }
        }
    };
}

/// The frame a [`TwistCommand`] is expressed in (wire values `Tool` = 1, `Base` = 2): awm-core's,
/// the one definition the config, the calibration and the streamer use too.
pub use awm_core::Frame;

// ---------------------------------------------------------------------------------------------

/// A 6-DoF velocity command from `awmd` to the arm driver (80 bytes).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("awm.TwistCommand.v1")]
pub struct TwistCommand {
    /// Kind [`MessageKind::TwistCommand`]; timestamp = when the command was computed.
    pub header: MsgHeader,
    /// Linear velocity x, y, z in m/s.
    pub linear: [f64; 3],
    /// Angular velocity about x, y, z in rad/s.
    pub angular: [f64; 3],
    /// [`Frame`] as `u32`.
    pub frame: u32,
    /// Zero.
    pub reserved: u32,
}
const _: () = assert!(size_of::<TwistCommand>() == 80 && align_of::<TwistCommand>() == 8);

impl TwistCommand {
    /// A command of the current schema.
    pub const fn new(
        timestamp: Timestamp,
        sequence: u64,
        frame: Frame,
        linear: [f64; 3],
        angular: [f64; 3],
    ) -> Self {
        Self {
            header: MsgHeader::new(MessageKind::TwistCommand, timestamp, sequence),
            linear,
            angular,
            frame: frame as u32,
            reserved: 0,
        }
    }

    /// The zero twist ("stop") in `frame`.
    pub const fn zero(timestamp: Timestamp, sequence: u64, frame: Frame) -> Self {
        Self::new(timestamp, sequence, frame, [0.0; 3], [0.0; 3])
    }

    /// The frame, if known.
    pub fn frame(&self) -> Option<Frame> {
        Frame::from_u32(self.frame)
    }

    /// Rejects a wrong schema version or kind, NaN/Inf components and an unknown frame.
    pub fn check(&self) -> Result<(), IpcError> {
        const M: &str = "TwistCommand";
        self.header.check(MessageKind::TwistCommand)?;
        finite(M, "linear", &self.linear)?;
        finite(M, "angular", &self.angular)?;
        self.frame()
            .ok_or_else(|| unknown(M, "frame", self.frame))?;
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------

wire_enum! {
    /// What the arm driver is doing.
    ArmMode {
        /// Connected, not moving, accepting no commands.
        Idle = 1,
        /// Following [`TwistCommand`]s.
        Velocity = 2,
        /// Holding position (e.g. commands went stale).
        Holding = 3,
        /// Stopped because of a fault (see [`ArmState::fault_flags`]).
        Fault = 4,
        /// The driver lost its connection to the arm.
        Disconnected = 5,
        /// The arm is hand-guided (Kortex admittance, kinesthetic teaching): the pose and twist
        /// are the operator's motion, and the driver sends no twist (every command is refused).
        /// Added in schema version 2.
        Guided = 6,
    }
}

/// Bits of [`ArmState::fault_flags`].
#[derive(Debug, Clone, Copy)]
pub struct FaultFlags;

impl FaultFlags {
    /// The emergency stop is pressed.
    pub const ESTOP: u32 = 1 << 0;
    /// A joint or workspace limit was hit.
    pub const LIMIT: u32 = 1 << 1;
    /// Commands arrived too late or not at all.
    pub const COMMAND_TIMEOUT: u32 = 1 << 2;
    /// A command failed [`TwistCommand::check`].
    pub const INVALID_COMMAND: u32 = 1 << 3;
    /// The controller reported a fault.
    pub const CONTROLLER: u32 = 1 << 4;
    /// Communication with the arm failed.
    pub const COMMUNICATION: u32 = 1 << 5;
    /// Every defined bit.
    pub const ALL: u32 = (1 << 6) - 1;
}

/// The arm driver's measured state (136 bytes). Orientation is a unit quaternion in
/// `[x, y, z, w]` order (scalar last, as ROS and Eigen's `coeffs()`), rotating tool-frame vectors
/// into the base frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("awm.ArmState.v2")]
pub struct ArmState {
    /// Kind [`MessageKind::ArmState`]; timestamp = when the state was measured.
    pub header: MsgHeader,
    /// Tool position in the base frame, m.
    pub position: [f64; 3],
    /// Tool orientation, unit quaternion `[x, y, z, w]`.
    pub orientation: [f64; 4],
    /// Measured linear tool velocity in the base frame, m/s.
    pub twist_linear: [f64; 3],
    /// Measured angular tool velocity in the base frame, rad/s.
    pub twist_angular: [f64; 3],
    /// [`ArmMode`] as `u32`.
    pub mode: u32,
    /// [`FaultFlags`] bits.
    pub fault_flags: u32,
}
const _: () = assert!(size_of::<ArmState>() == 136 && align_of::<ArmState>() == 8);

impl ArmState {
    /// The mode, if known.
    pub fn mode(&self) -> Option<ArmMode> {
        ArmMode::from_u32(self.mode)
    }

    /// Rejects a wrong schema version or kind, NaN/Inf, a quaternion whose norm is off 1 by more
    /// than 1e-3, an unknown mode and undefined fault bits.
    pub fn check(&self) -> Result<(), IpcError> {
        const M: &str = "ArmState";
        self.header.check(MessageKind::ArmState)?;
        finite(M, "position", &self.position)?;
        finite(M, "orientation", &self.orientation)?;
        finite(M, "twist_linear", &self.twist_linear)?;
        finite(M, "twist_angular", &self.twist_angular)?;
        let norm = self.orientation.iter().map(|x| x * x).sum::<f64>().sqrt();
        if (norm - 1.0).abs() > 1e-3 {
            return Err(IpcError::Invalid {
                message: M,
                field: "orientation",
                why: "quaternion norm is not 1",
            });
        }
        self.mode().ok_or_else(|| unknown(M, "mode", self.mode))?;
        if self.fault_flags & !FaultFlags::ALL != 0 {
            return Err(unknown(M, "fault_flags", self.fault_flags));
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------

/// Capacity of [`AudioChunk::samples`] (23 ms at 44.1 kHz).
pub const AUDIO_MAX_SAMPLES: usize = 1024;

/// A block of mono audio samples of one channel (4136 bytes).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("awm.AudioChunk.v1")]
pub struct AudioChunk {
    /// Kind [`MessageKind::AudioChunk`]; timestamp = capture time of `samples[0]`.
    pub header: MsgHeader,
    /// Sample rate, Hz (> 0).
    pub sample_rate_hz: u32,
    /// Which input channel (0-based) the samples belong to.
    pub channel: u32,
    /// How many entries of `samples` are valid (≤ [`AUDIO_MAX_SAMPLES`]).
    pub count: u32,
    /// Zero.
    pub reserved: u32,
    /// Samples in [-1, 1] (not enforced), only the first `count` are meaningful.
    pub samples: [f32; AUDIO_MAX_SAMPLES],
}
const _: () = assert!(size_of::<AudioChunk>() == 40 + 4 * AUDIO_MAX_SAMPLES);
const _: () = assert!(align_of::<AudioChunk>() == 8);

impl AudioChunk {
    /// A chunk holding `samples` (at most [`AUDIO_MAX_SAMPLES`]; the rest is zero).
    pub fn new(
        timestamp: Timestamp,
        sequence: u64,
        sample_rate_hz: u32,
        channel: u32,
        samples: &[f32],
    ) -> Result<Self, IpcError> {
        if samples.len() > AUDIO_MAX_SAMPLES {
            return Err(IpcError::OutOfRange {
                message: "AudioChunk",
                field: "count",
                value: samples.len() as u64,
                max: AUDIO_MAX_SAMPLES as u64,
            });
        }
        let mut s = [0.0; AUDIO_MAX_SAMPLES];
        s[..samples.len()].copy_from_slice(samples);
        Ok(Self {
            header: MsgHeader::new(MessageKind::AudioChunk, timestamp, sequence),
            sample_rate_hz,
            channel,
            count: samples.len() as u32,
            reserved: 0,
            samples: s,
        })
    }

    /// The valid samples (clamped to the capacity).
    pub fn samples(&self) -> &[f32] {
        &self.samples[..(self.count as usize).min(AUDIO_MAX_SAMPLES)]
    }

    /// Rejects a wrong schema version or kind, `count` over capacity, a zero sample rate and
    /// NaN/Inf samples.
    pub fn check(&self) -> Result<(), IpcError> {
        const M: &str = "AudioChunk";
        self.header.check(MessageKind::AudioChunk)?;
        if self.count as usize > AUDIO_MAX_SAMPLES {
            return Err(IpcError::OutOfRange {
                message: M,
                field: "count",
                value: self.count.into(),
                max: AUDIO_MAX_SAMPLES as u64,
            });
        }
        if self.sample_rate_hz == 0 {
            return Err(IpcError::Invalid {
                message: M,
                field: "sample_rate_hz",
                why: "is zero",
            });
        }
        if let Some(i) = self.samples().iter().position(|x| !x.is_finite()) {
            return Err(IpcError::NonFinite {
                message: M,
                field: "samples",
                index: i,
            });
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------

wire_enum! {
    /// Pixel layout of a [`CameraFrameHeader`]'s payload.
    PixelFormat {
        /// 3 bytes per pixel, R G B.
        Rgb8 = 1,
        /// 3 bytes per pixel, B G R.
        Bgr8 = 2,
        /// 1 byte per pixel.
        Gray8 = 3,
    }
}

impl PixelFormat {
    /// Bytes per pixel.
    pub const fn bytes_per_pixel(self) -> u32 {
        match self {
            Self::Rgb8 | Self::Bgr8 => 3,
            Self::Gray8 => 1,
        }
    }
}

/// Largest frame the camera service carries: 640×480 RGB8 (921 600 bytes). Publishers reserve
/// this much per sample.
pub const CAMERA_MAX_BYTES: usize = 640 * 480 * 3;

/// The iceoryx2 *user header* of a camera frame (48 bytes). The pixels are the sample's payload, a
/// dynamic `[u8]` slice of exactly `byte_len` bytes, so small frames do not copy or reserve a
/// fixed 900 KB struct on any stack, and a sample holds only the bytes that were written.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("awm.CameraFrameHeader.v1")]
pub struct CameraFrameHeader {
    /// Kind [`MessageKind::CameraFrame`]; timestamp = exposure time.
    pub header: MsgHeader,
    /// Pixels per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Bytes per row (≥ width × bytes per pixel).
    pub stride: u32,
    /// [`PixelFormat`] as `u32`.
    pub format: u32,
    /// Payload length = stride × height (≤ [`CAMERA_MAX_BYTES`]).
    pub byte_len: u32,
    /// Zero.
    pub reserved: u32,
}
const _: () = assert!(size_of::<CameraFrameHeader>() == 48);
const _: () = assert!(align_of::<CameraFrameHeader>() == 8);

impl CameraFrameHeader {
    /// A header for a tightly packed frame (stride = width × bytes per pixel).
    pub const fn new(
        timestamp: Timestamp,
        sequence: u64,
        width: u32,
        height: u32,
        format: PixelFormat,
    ) -> Self {
        let stride = width * format.bytes_per_pixel();
        Self {
            header: MsgHeader::new(MessageKind::CameraFrame, timestamp, sequence),
            width,
            height,
            stride,
            format: format as u32,
            byte_len: stride * height,
            reserved: 0,
        }
    }

    /// The pixel format, if known.
    pub fn format(&self) -> Option<PixelFormat> {
        PixelFormat::from_u32(self.format)
    }

    /// Rejects a wrong schema version or kind, an unknown format, inconsistent geometry and a
    /// payload of another length than `byte_len`.
    pub fn check(&self, payload_len: usize) -> Result<(), IpcError> {
        const M: &str = "CameraFrame";
        self.header.check(MessageKind::CameraFrame)?;
        let f = self
            .format()
            .ok_or_else(|| unknown(M, "format", self.format))?;
        let invalid = |field, why| IpcError::Invalid {
            message: M,
            field,
            why,
        };
        if u64::from(self.stride) < u64::from(self.width) * u64::from(f.bytes_per_pixel()) {
            return Err(invalid("stride", "shorter than a row"));
        }
        if u64::from(self.byte_len) != u64::from(self.stride) * u64::from(self.height) {
            return Err(invalid("byte_len", "is not stride × height"));
        }
        if self.byte_len as usize > CAMERA_MAX_BYTES {
            return Err(IpcError::OutOfRange {
                message: M,
                field: "byte_len",
                value: self.byte_len.into(),
                max: CAMERA_MAX_BYTES as u64,
            });
        }
        if payload_len != self.byte_len as usize {
            return Err(invalid("payload", "length is not byte_len"));
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------

wire_enum! {
    /// Life-cycle state of `awmd` as announced by its [`Heartbeat`].
    DaemonState {
        /// Initialising; not commanding the arm yet.
        Starting = 1,
        /// Control loop running.
        Running = 2,
        /// Running with a degraded input (e.g. a sensor is missing).
        Degraded = 3,
        /// Shutting down; peers should stop the arm.
        Stopping = 4,
        /// Stopped by a fault.
        Faulted = 5,
    }
}

/// Daemon liveness, published every control tick or at a fixed rate (40 bytes).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("awm.Heartbeat.v1")]
pub struct Heartbeat {
    /// Kind [`MessageKind::Heartbeat`]; timestamp = when it was sent.
    pub header: MsgHeader,
    /// Process id of the sender.
    pub pid: u32,
    /// [`DaemonState`] as `u32`.
    pub state: u32,
    /// Control-loop tick counter (monotonic, may skip when ticks overrun).
    pub tick: u64,
}
const _: () = assert!(size_of::<Heartbeat>() == 40 && align_of::<Heartbeat>() == 8);

impl Heartbeat {
    /// A heartbeat of this process (`getpid(2)` on each call; a real-time sender reads its pid
    /// once and uses [`Heartbeat::of_pid`]).
    pub fn new(timestamp: Timestamp, sequence: u64, state: DaemonState, tick: u64) -> Self {
        Self::of_pid(std::process::id(), timestamp, sequence, state, tick)
    }

    /// A heartbeat of process `pid`: no system call.
    pub fn of_pid(
        pid: u32,
        timestamp: Timestamp,
        sequence: u64,
        state: DaemonState,
        tick: u64,
    ) -> Self {
        Self {
            header: MsgHeader::new(MessageKind::Heartbeat, timestamp, sequence),
            pid,
            state: state as u32,
            tick,
        }
    }

    /// The state, if known.
    pub fn state(&self) -> Option<DaemonState> {
        DaemonState::from_u32(self.state)
    }

    /// Rejects a wrong schema version or kind and an unknown state.
    pub fn check(&self) -> Result<(), IpcError> {
        self.header.check(MessageKind::Heartbeat)?;
        self.state()
            .ok_or_else(|| unknown("Heartbeat", "state", self.state))?;
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------

/// Number of stage slots in [`Telemetry`].
pub const TELEMETRY_STAGES: usize = 8;

/// The stage slots of [`Telemetry::stage_ns`]: the index of each stage, for the daemon that
/// fills them and every reader (the one definition; [`TELEMETRY_STAGE_NAMES`] names them).
pub mod stage {
    /// Window snapshot.
    pub const SENSE: usize = 0;
    /// The audio front end (0 in real time, where it runs on its own thread).
    pub const AUDIO: usize = 1;
    /// Camera frame handoff → model input.
    pub const VISION: usize = 2;
    /// The graphs' runs (all six).
    pub const INFER: usize = 3;
    /// Frame condition, policy prefix, chunk handoff.
    pub const PLAN: usize = 4;
    /// The streamer cycles since the previous telemetry message.
    pub const SMOOTH: usize = 5;
    /// Publishing those cycles' commands.
    pub const PUBLISH: usize = 6;
    /// The rest of the tick (bookkeeping; in `awmd` also the handoff to the inference worker).
    pub const OTHER: usize = 7;
}

/// What each [`Telemetry`] stage slot measures (index = slot, [`stage`]). Renaming a slot's
/// meaning is a schema change.
pub const TELEMETRY_STAGE_NAMES: [&str; TELEMETRY_STAGES] = {
    let mut n = [""; TELEMETRY_STAGES];
    n[stage::SENSE] = "sense";
    n[stage::AUDIO] = "audio";
    n[stage::VISION] = "vision";
    n[stage::INFER] = "infer";
    n[stage::PLAN] = "plan";
    n[stage::SMOOTH] = "smooth";
    n[stage::PUBLISH] = "publish";
    n[stage::OTHER] = "other";
    n
};

/// Number of skip kinds counted in [`Telemetry::skips`].
pub const TELEMETRY_SKIPS: usize = 6;

/// What each [`Telemetry::skips`] slot counts (index = slot): ticks that did not hand over a
/// chunk, by reason. [`Telemetry::outcome`] is 0 for a tick that did, else 1 + the slot.
pub const TELEMETRY_SKIP_NAMES: [&str; TELEMETRY_SKIPS] = [
    "filling",
    "stale_audio",
    "bad_audio",
    "stale_camera",
    "stale_arm",
    "failed",
];

/// Control-loop timing and faults of one tick (192 bytes).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("awm.Telemetry.v2")]
pub struct Telemetry {
    /// Kind [`MessageKind::Telemetry`]; timestamp = tick deadline.
    pub header: MsgHeader,
    /// Control-loop tick this describes.
    pub tick: u64,
    /// Nominal tick period, ns.
    pub period_ns: u64,
    /// Wake-up minus deadline of this tick, ns (negative = early).
    pub lateness_ns: i64,
    /// Largest lateness since start, ns.
    pub max_lateness_ns: i64,
    /// Duration of each stage in this tick, ns ([`TELEMETRY_STAGE_NAMES`]); 0 = not run.
    pub stage_ns: [u64; TELEMETRY_STAGES],
    /// Ticks that missed their deadline since start.
    pub overruns: u64,
    /// Per-stage count of ticks where the stage exceeded its budget since start.
    pub stage_overruns: [u32; TELEMETRY_STAGES],
    /// This tick: 0 = the models ran and handed over a chunk; else 1 + its
    /// [`TELEMETRY_SKIP_NAMES`] slot (stale or bad audio, stale camera, ...).
    pub outcome: u32,
    /// Stalls the streamer detected since start (a gap between its cycles longer than the
    /// daemon's stall limit: the plan was dropped and the arm restarted from rest).
    pub stalls: u32,
    /// Ticks of each skip kind since start ([`TELEMETRY_SKIP_NAMES`]).
    pub skips: [u32; TELEMETRY_SKIPS],
}
const _: () = assert!(size_of::<Telemetry>() == 192 && align_of::<Telemetry>() == 8);

impl Telemetry {
    /// All-zero counters for `tick`.
    pub const fn new(timestamp: Timestamp, sequence: u64, tick: u64, period_ns: u64) -> Self {
        Self {
            header: MsgHeader::new(MessageKind::Telemetry, timestamp, sequence),
            tick,
            period_ns,
            lateness_ns: 0,
            max_lateness_ns: 0,
            stage_ns: [0; TELEMETRY_STAGES],
            overruns: 0,
            stage_overruns: [0; TELEMETRY_STAGES],
            outcome: 0,
            stalls: 0,
            skips: [0; TELEMETRY_SKIPS],
        }
    }

    /// Rejects a wrong schema version or kind.
    pub fn check(&self) -> Result<(), IpcError> {
        self.header.check(MessageKind::Telemetry)
    }
}

// ---------------------------------------------------------------------------------------------
// Teleoperation (issue 23): what the teleop device commanded, for recorders and viewers.

wire_enum! {
    /// The kind of teleop device a [`TeleopState`] comes from (awm-teleop's `DeviceKind`).
    TeleopDevice {
        /// A 3Dconnexion SpaceMouse through spacenavd.
        Spacenav = 1,
        /// An evdev gamepad.
        Gamepad = 2,
        /// A terminal's keyboard.
        Keyboard = 3,
    }
}

/// Bits of [`TeleopState::flags`].
#[derive(Debug, Clone, Copy)]
pub struct TeleopFlags;

impl TeleopFlags {
    /// The dead-man button is held (and the device is not stale).
    pub const DEADMAN: u32 = 1 << 0;
    /// No report from the device for longer than its mapping's `stale_after_ms`.
    pub const STALE: u32 = 1 << 1;
    /// The poll failed, or the device is closed and being reopened (the twist is zero).
    pub const FAILED: u32 = 1 << 2;
    /// Every defined bit.
    pub const ALL: u32 = (1 << 3) - 1;
}

/// The longest lag [`TeleopState::lag_ms`] may carry, ms (daemon's `[teleop.lag]` refuses more).
pub const TELEOP_LAG_MAX_MS: u32 = 2_000;

/// Number of label events counted in [`TeleopState::event_counts`].
pub const TELEOP_EVENTS: usize = 5;

/// The label events of a [`TeleopState`]: slot `i` of [`TeleopState::event_counts`] counts
/// `TELEOP_EVENT_NAMES[i]`, bit `1 << i` of [`TeleopState::events`] is set when it happened in
/// this poll. Renaming or reordering a slot is a schema change.
pub const TELEOP_EVENT_NAMES: [&str; TELEOP_EVENTS] =
    ["start", "stop", "success", "failure", "quit"];

/// Slots of [`TELEOP_EVENT_NAMES`] (indices into [`TeleopState::event_counts`]).
pub mod teleop_event {
    /// Start an episode.
    pub const START: usize = 0;
    /// Stop the episode.
    pub const STOP: usize = 1;
    /// Label the episode a success.
    pub const SUCCESS: usize = 2;
    /// Label the episode a failure.
    pub const FAILURE: usize = 3;
    /// Quit (end the session).
    pub const QUIT: usize = 4;
}

/// One poll of the teleop device in `awmd`'s teleop mode (128 bytes), published by its teleop
/// thread on `awm/teleop` after every poll.
///
/// The twist is the device's, as mapped (dead-banded, scaled, norm-clamped by awm-teleop)
/// **before** the streamer's limits, frames and ruckig: the operator's command, not the executed
/// one (that is `awm/twist_cmd`). It is zero unless the dead-man is held.
///
/// **Events are not lost to a slow subscriber**: the service overwrites the oldest queued sample
/// when a subscriber's buffer is full (safe overflow), so a reader may miss samples, but every
/// sample carries the running count of each label event since `awmd` started
/// ([`TeleopState::event_counts`]). A subscriber compares the counts of the sample it receives
/// with those of the previous one it received: the difference is how many presses of each label
/// happened in between, whether or not it saw the samples that carried the `events` bits. A gap
/// in `header.sequence` shows that samples were missed.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("awm.TeleopState.v2")]
pub struct TeleopState {
    /// Kind [`MessageKind::TeleopState`]; timestamp = when the device was polled.
    pub header: MsgHeader,
    /// Commanded linear velocity x, y, z, m/s (the teleop mapping's frame, see daemon/README.md).
    pub linear: [f64; 3],
    /// Commanded angular velocity about x, y, z, rad/s.
    pub angular: [f64; 3],
    /// [`TeleopDevice`] as `u32`.
    pub device: u32,
    /// [`TeleopFlags`] bits.
    pub flags: u32,
    /// Label events of this poll: bit `1 << i` for slot `i` of [`TELEOP_EVENT_NAMES`].
    pub events: u32,
    /// The lag injected into the executed command at this poll, ms (`[teleop.lag]`,
    /// daemon/README.md): the streamer is given the device's twist of this long ago while this
    /// message carries the device's twist now. 0: none. At most [`TELEOP_LAG_MAX_MS`].
    pub lag_ms: u32,
    /// Running count of each label event since the publisher started ([`TELEOP_EVENT_NAMES`]
    /// order); never decreases for one publisher.
    pub event_counts: [u64; TELEOP_EVENTS],
}
const _: () = assert!(size_of::<TeleopState>() == 128 && align_of::<TeleopState>() == 8);

impl TeleopState {
    /// A state of the current schema: no flags, no events, zero counts.
    pub const fn new(
        timestamp: Timestamp,
        sequence: u64,
        device: TeleopDevice,
        linear: [f64; 3],
        angular: [f64; 3],
    ) -> Self {
        Self {
            header: MsgHeader::new(MessageKind::TeleopState, timestamp, sequence),
            linear,
            angular,
            device: device as u32,
            flags: 0,
            events: 0,
            lag_ms: 0,
            event_counts: [0; TELEOP_EVENTS],
        }
    }

    /// The device kind, if known.
    pub fn device(&self) -> Option<TeleopDevice> {
        TeleopDevice::from_u32(self.device)
    }

    /// Whether the dead-man is held.
    pub const fn deadman(&self) -> bool {
        self.flags & TeleopFlags::DEADMAN != 0
    }

    /// Whether the device is stale.
    pub const fn stale(&self) -> bool {
        self.flags & TeleopFlags::STALE != 0
    }

    /// Whether the poll failed (or the device is being reopened).
    pub const fn failed(&self) -> bool {
        self.flags & TeleopFlags::FAILED != 0
    }

    /// Whether event slot `slot` ([`teleop_event`]) happened in this poll.
    pub const fn has_event(&self, slot: usize) -> bool {
        slot < TELEOP_EVENTS && self.events & (1 << slot) != 0
    }

    /// Rejects a wrong schema version or kind, NaN/Inf twist components, an unknown device and
    /// undefined flag or event bits.
    pub fn check(&self) -> Result<(), IpcError> {
        const M: &str = "TeleopState";
        self.header.check(MessageKind::TeleopState)?;
        finite(M, "linear", &self.linear)?;
        finite(M, "angular", &self.angular)?;
        self.device()
            .ok_or_else(|| unknown(M, "device", self.device))?;
        if self.flags & !TeleopFlags::ALL != 0 {
            return Err(unknown(M, "flags", self.flags));
        }
        if self.events & !((1 << TELEOP_EVENTS) - 1) != 0 {
            return Err(unknown(M, "events", self.events));
        }
        if self.lag_ms > TELEOP_LAG_MAX_MS {
            return Err(IpcError::OutOfRange {
                message: M,
                field: "lag_ms",
                value: self.lag_ms.into(),
                max: TELEOP_LAG_MAX_MS.into(),
            });
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// The piano duet (issue 7): the daemon and the RoboPianist simulator process in lock step.

/// Values of a RoboPianist action: 22 joint targets per Shadow Hand (right, then left) and the
/// sustain pedal (45), rounded up to 48.
pub const PIANO_ACTION_MAX: usize = 48;
/// Rows of 89 (88 keys + sustain) of lookahead a [`PianoStep`] carries at most: 6.4 s of 50 ms
/// steps, the whole future the bundled MIDI world model predicts (64 blocks of 2 steps).
pub const PIANO_LOOKAHEAD_MAX: usize = 128;
/// Width of one goal row: 88 keys and the sustain pedal.
pub const PIANO_ROW: usize = 89;
/// Floats of a flattened RoboPianist observation a [`PianoObs`] carries at most.
pub const PIANO_OBS_MAX: usize = 1536;
/// Bytes of the simulator's error text in a [`PianoObs`].
pub const PIANO_ERROR_BYTES: usize = 128;

wire_enum! {
    /// What a [`PianoStep`] asks the simulator to do.
    PianoCommand {
        /// Reset the episode (seed in `episode_seed`) and answer with the first observation.
        Reset = 1,
        /// Apply this step's action and answer with the next observation.
        Step = 2,
        /// End: the simulator answers with a final [`PianoStatus::Stopped`] and exits.
        Stop = 3,
    }
}

wire_enum! {
    /// Who chooses the action of a [`PianoCommand::Step`].
    PianoPolicy {
        /// The daemon: `action[..action_len]`, canonical [-1, 1] (an imported actor graph).
        Daemon = 1,
        /// The simulator's scripted pianist (it needs MuJoCo's kinematics, so it runs beside the
        /// physics), fed the daemon's lookahead rows `future[..lookahead_rows * 89]`.
        Scripted = 2,
    }
}

wire_enum! {
    /// The state a [`PianoObs`] reports.
    PianoStatus {
        /// Mid-episode: `observation` is the state after the step.
        Running = 1,
        /// The episode's last step: `f1`, `precision`, `recall` are RoboPianist's final metrics.
        Last = 2,
        /// Answer to [`PianoCommand::Stop`].
        Stopped = 3,
        /// The simulator failed; `error` says why.
        Error = 4,
    }
}

/// Daemon → simulator, one per control step (45 816 bytes).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("awm.PianoStep.v2")]
pub struct PianoStep {
    /// Kind [`MessageKind::PianoStep`]; timestamp = the daemon's (virtual) time of the step;
    /// sequence = request number, echoed by the answer.
    pub header: MsgHeader,
    /// [`PianoCommand`] as `u32`.
    pub command: u32,
    /// [`PianoPolicy`] as `u32`.
    pub policy: u32,
    /// Seed of the episode (used by [`PianoCommand::Reset`]).
    pub episode_seed: u64,
    /// The control step this action is for (the step of the observation it answers).
    pub step: u64,
    /// Values used in `action`.
    pub action_len: u32,
    /// Rows used in `future`.
    pub lookahead_rows: u32,
    /// Canonical action in [-1, 1] ([`PianoPolicy::Daemon`]).
    pub action: [f32; PIANO_ACTION_MAX],
    /// Lookahead rows t+1 … t+`lookahead_rows`, 89 values each ([`PianoPolicy::Scripted`]).
    pub future: [f32; PIANO_LOOKAHEAD_MAX * PIANO_ROW],
}
const _: () = assert!(size_of::<PianoStep>() == 45816 && align_of::<PianoStep>() == 8);

impl PianoStep {
    /// A request of the current schema with no action and no lookahead.
    pub const fn new(
        timestamp: Timestamp,
        sequence: u64,
        command: PianoCommand,
        policy: PianoPolicy,
        episode_seed: u64,
        step: u64,
    ) -> Self {
        Self {
            header: MsgHeader::new(MessageKind::PianoStep, timestamp, sequence),
            command: command as u32,
            policy: policy as u32,
            episode_seed,
            step,
            action_len: 0,
            lookahead_rows: 0,
            action: [0.0; PIANO_ACTION_MAX],
            future: [0.0; PIANO_LOOKAHEAD_MAX * PIANO_ROW],
        }
    }

    /// Rejects a wrong header, unknown enums, lengths over capacity and non-finite values in
    /// the used parts.
    pub fn check(&self) -> Result<(), IpcError> {
        const M: &str = "PianoStep";
        self.header.check(MessageKind::PianoStep)?;
        PianoCommand::from_u32(self.command).ok_or_else(|| unknown(M, "command", self.command))?;
        PianoPolicy::from_u32(self.policy).ok_or_else(|| unknown(M, "policy", self.policy))?;
        let a = self.action_len as usize;
        if a > PIANO_ACTION_MAX {
            return Err(out_of_range(M, "action_len", a, PIANO_ACTION_MAX));
        }
        let r = self.lookahead_rows as usize;
        if r > PIANO_LOOKAHEAD_MAX {
            return Err(out_of_range(M, "lookahead_rows", r, PIANO_LOOKAHEAD_MAX));
        }
        finite32(M, "action", &self.action[..a])?;
        finite32(M, "future", &self.future[..r * PIANO_ROW])?;
        Ok(())
    }
}

/// Simulator → daemon, the answer to each [`PianoStep`] (6 352 bytes).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("awm.PianoObs.v1")]
pub struct PianoObs {
    /// Kind [`MessageKind::PianoObs`]; sequence = the answered request's sequence.
    pub header: MsgHeader,
    /// The control step of this observation (0 after a reset).
    pub step: u64,
    /// [`PianoStatus`] as `u32`.
    pub status: u32,
    /// Floats used in `observation`.
    pub obs_len: u32,
    /// RoboPianist's reward of the step that led here (0 after a reset).
    pub reward: f64,
    /// Key-press F1 of the episode ([`PianoStatus::Last`]; RoboPianist's own evaluation).
    pub f1: f64,
    /// Key-press precision ([`PianoStatus::Last`]).
    pub precision: f64,
    /// Key-press recall ([`PianoStatus::Last`]).
    pub recall: f64,
    /// Steps of the song (the episode's length), known from the reset on.
    pub song_steps: u64,
    /// The flattened observation (RoboPianist's keys in sorted order, each row-major).
    pub observation: [f32; PIANO_OBS_MAX],
    /// UTF-8 error text, zero-padded ([`PianoStatus::Error`]).
    pub error: [u8; PIANO_ERROR_BYTES],
}
const _: () = assert!(size_of::<PianoObs>() == 6352 && align_of::<PianoObs>() == 8);

impl PianoObs {
    /// An answer of the current schema with an empty observation.
    pub const fn new(timestamp: Timestamp, sequence: u64, status: PianoStatus, step: u64) -> Self {
        Self {
            header: MsgHeader::new(MessageKind::PianoObs, timestamp, sequence),
            step,
            status: status as u32,
            obs_len: 0,
            reward: 0.0,
            f1: 0.0,
            precision: 0.0,
            recall: 0.0,
            song_steps: 0,
            observation: [0.0; PIANO_OBS_MAX],
            error: [0; PIANO_ERROR_BYTES],
        }
    }

    /// The status, if known.
    pub fn status(&self) -> Option<PianoStatus> {
        PianoStatus::from_u32(self.status)
    }

    /// The error text (up to the first zero byte, lossy UTF-8).
    pub fn error_text(&self) -> String {
        let n = self
            .error
            .iter()
            .position(|b| *b == 0)
            .unwrap_or(PIANO_ERROR_BYTES);
        String::from_utf8_lossy(&self.error[..n]).into_owned()
    }

    /// Rejects a wrong header, an unknown status, a length over capacity and non-finite values.
    pub fn check(&self) -> Result<(), IpcError> {
        const M: &str = "PianoObs";
        self.header.check(MessageKind::PianoObs)?;
        self.status()
            .ok_or_else(|| unknown(M, "status", self.status))?;
        let n = self.obs_len as usize;
        if n > PIANO_OBS_MAX {
            return Err(out_of_range(M, "obs_len", n, PIANO_OBS_MAX));
        }
        finite(
            M,
            "metrics",
            &[self.reward, self.f1, self.precision, self.recall],
        )?;
        finite32(M, "observation", &self.observation[..n])?;
        Ok(())
    }
}

fn finite32(message: &'static str, field: &'static str, v: &[f32]) -> Result<(), IpcError> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(IpcError::NonFinite {
            message,
            field,
            index: i,
        }),
    }
}

fn out_of_range(message: &'static str, field: &'static str, value: usize, max: usize) -> IpcError {
    IpcError::OutOfRange {
        message,
        field,
        value: value as u64,
        max: max as u64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn twist() -> TwistCommand {
        TwistCommand::new(
            Timestamp(5),
            1,
            Frame::Tool,
            [0.1, 0.2, 0.3],
            [0.0, 0.0, 1.0],
        )
    }

    #[test]
    fn twist_check_rejects_bad_values() {
        assert!(twist().check().is_ok());
        let mut t = twist();
        t.linear[1] = f64::NAN;
        assert!(matches!(
            t.check(),
            Err(IpcError::NonFinite {
                field: "linear",
                index: 1,
                ..
            })
        ));
        let mut t = twist();
        t.angular[2] = f64::INFINITY;
        assert!(matches!(t.check(), Err(IpcError::NonFinite { .. })));
        let mut t = twist();
        t.header.schema_version = SCHEMA_VERSION + 1;
        assert!(matches!(
            t.check(),
            Err(IpcError::SchemaVersion { found, .. }) if found == SCHEMA_VERSION + 1
        ));
        let mut t = twist();
        t.frame = 7;
        assert!(matches!(
            t.check(),
            Err(IpcError::UnknownEnum {
                field: "frame",
                value: 7,
                ..
            })
        ));
        let mut t = twist();
        t.header.kind = MessageKind::ArmState as u32;
        assert!(matches!(t.check(), Err(IpcError::WrongKind { .. })));
        // A zeroed message is never valid.
        let z: TwistCommand = unsafe { std::mem::zeroed() };
        assert!(z.check().is_err());
    }

    #[test]
    fn other_checks() {
        let mut a = ArmState {
            header: MsgHeader::new(MessageKind::ArmState, Timestamp(1), 0),
            position: [0.0; 3],
            orientation: [0.0, 0.0, 0.0, 1.0],
            twist_linear: [0.0; 3],
            twist_angular: [0.0; 3],
            mode: ArmMode::Velocity as u32,
            fault_flags: FaultFlags::ESTOP | FaultFlags::LIMIT,
        };
        assert!(a.check().is_ok());
        a.orientation = [0.0, 0.0, 0.0, 2.0];
        assert!(a.check().is_err());
        a.orientation = [0.0, 0.0, 0.0, 1.0];
        a.fault_flags = 1 << 31;
        assert!(a.check().is_err());

        let c = AudioChunk::new(Timestamp(1), 0, 48_000, 0, &[0.5; 10]).unwrap();
        assert_eq!(c.samples().len(), 10);
        assert!(c.check().is_ok());
        assert!(AudioChunk::new(Timestamp(1), 0, 48_000, 0, &[0.0; 1025]).is_err());
        let mut c2 = c;
        c2.count = 2000;
        assert!(c2.check().is_err());
        c2.count = 10;
        c2.samples[3] = f32::NAN;
        assert!(c2.check().is_err());

        let h = CameraFrameHeader::new(Timestamp(1), 0, 640, 480, PixelFormat::Rgb8);
        assert_eq!(h.byte_len as usize, CAMERA_MAX_BYTES);
        assert!(h.check(CAMERA_MAX_BYTES).is_ok());
        assert!(h.check(10).is_err());
        let big = CameraFrameHeader::new(Timestamp(1), 0, 1280, 720, PixelFormat::Rgb8);
        assert!(big.check(big.byte_len as usize).is_err());

        let hb = Heartbeat::new(Timestamp(1), 0, DaemonState::Running, 3);
        assert!(hb.check().is_ok());
        assert_eq!(hb.pid, std::process::id());
        assert!(Telemetry::new(Timestamp(1), 0, 1, 1).check().is_ok());
    }

    fn teleop() -> TeleopState {
        let mut t = TeleopState::new(
            Timestamp(7),
            3,
            TeleopDevice::Spacenav,
            [0.01, 0.0, -0.02],
            [0.0, 0.1, 0.0],
        );
        t.flags = TeleopFlags::DEADMAN;
        t.events = 1 << teleop_event::SUCCESS;
        t.event_counts[teleop_event::SUCCESS] = 2;
        t
    }

    #[test]
    fn teleop_state_layout_and_check() {
        assert_eq!(size_of::<TeleopState>(), 128);
        assert_eq!(std::mem::offset_of!(TeleopState, linear), 24);
        assert_eq!(std::mem::offset_of!(TeleopState, device), 72);
        assert_eq!(std::mem::offset_of!(TeleopState, events), 80);
        assert_eq!(std::mem::offset_of!(TeleopState, lag_ms), 84);
        assert_eq!(std::mem::offset_of!(TeleopState, event_counts), 88);
        let t = teleop();
        assert!(t.check().is_ok());
        assert!(t.deadman() && !t.stale() && !t.failed());
        assert!(t.has_event(teleop_event::SUCCESS) && !t.has_event(teleop_event::START));
        assert!(!t.has_event(TELEOP_EVENTS));

        let mut b = teleop();
        b.linear[2] = f64::NAN;
        assert!(matches!(
            b.check(),
            Err(IpcError::NonFinite {
                message: "TeleopState",
                field: "linear",
                index: 2
            })
        ));
        let mut b = teleop();
        b.angular[0] = f64::NEG_INFINITY;
        assert!(matches!(
            b.check(),
            Err(IpcError::NonFinite {
                field: "angular",
                ..
            })
        ));
        let mut b = teleop();
        b.header.kind = MessageKind::TwistCommand as u32;
        assert!(matches!(
            b.check(),
            Err(IpcError::WrongKind { found: 1, .. })
        ));
        let mut b = teleop();
        b.header.schema_version = 1;
        assert!(matches!(
            b.check(),
            Err(IpcError::SchemaVersion { found: 1, .. })
        ));
        let mut b = teleop();
        b.lag_ms = TELEOP_LAG_MAX_MS;
        assert!(b.check().is_ok());
        b.lag_ms = TELEOP_LAG_MAX_MS + 1;
        assert!(matches!(
            b.check(),
            Err(IpcError::OutOfRange {
                field: "lag_ms",
                value: 2_001,
                max: 2_000,
                ..
            })
        ));
        let mut b = teleop();
        b.device = 4;
        assert!(matches!(
            b.check(),
            Err(IpcError::UnknownEnum {
                field: "device",
                value: 4,
                ..
            })
        ));
        let mut b = teleop();
        b.flags = 1 << 3;
        assert!(matches!(
            b.check(),
            Err(IpcError::UnknownEnum { field: "flags", .. })
        ));
        let mut b = teleop();
        b.events = 1 << TELEOP_EVENTS;
        assert!(matches!(
            b.check(),
            Err(IpcError::UnknownEnum {
                field: "events",
                ..
            })
        ));
        let z: TeleopState = unsafe { std::mem::zeroed() };
        assert!(z.check().is_err());
        assert_eq!(MessageKind::from_u32(9), Some(MessageKind::TeleopState));
    }
}

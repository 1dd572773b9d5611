//! Every awm service: its name and limits, in one place, and one opener per service.
//!
//! The full name is `<namespace>/<suffix>` (namespace `awm` unless `AWM_IPC_NAMESPACE` is set),
//! e.g. `awm/twist_cmd`. Openers use `open_or_create` with the limits below, so whichever process
//! starts first creates the service and every other one opens it with the same requirements; a
//! peer built with other limits or another schema fails loudly (`IncompatibleTypes`,
//! `DoesNotSupportRequested...`) instead of connecting.
//!
//! A service that already exists must be this user's: before and after opening it, the opener
//! checks the owner of the service's static config file (`<root>/services/iox2_<hash>.service`,
//! written by the process that created the service, mode 0400), and refuses a service created by
//! another uid (root excepted) with [`IpcError::ServiceSquatted`] instead of silently joining a
//! squatter's service.

use core::fmt::Debug;
use std::ffi::OsStr;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::MetadataExt;
use std::path::PathBuf;

use iceoryx2::config::Config;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::{
    AllocationStrategy, MessagingPattern, PortFactory as _, SemanticString, ServiceName,
    ZeroCopySend,
};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::service_hash::ServiceHash;

use crate::config::euid;
use crate::msg::*;
use crate::{AwmNode, IpcError, Svc};

/// Name suffix and limits of one publish-subscribe service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServiceSpec {
    /// Name after `<namespace>/`.
    pub suffix: &'static str,
    /// Publishers that may exist at once (a restarting publisher overlaps its dead predecessor
    /// until cleanup, hence ≥ 2).
    pub max_publishers: usize,
    /// Subscribers that may exist at once.
    pub max_subscribers: usize,
    /// Samples queued per subscriber; when full the oldest is overwritten (safe overflow), so a
    /// slow reader sees the newest data, never blocks the publisher.
    pub subscriber_buffer: usize,
    /// Samples a subscriber may hold (borrow) at once.
    pub subscriber_max_borrowed: usize,
    /// Samples a late-joining subscriber receives from the past (0 = none).
    pub history: usize,
    /// Processes that may open the service at once.
    pub max_nodes: usize,
}

/// `awm/twist_cmd`: [`TwistCommand`] from `awmd` to `awm-arm`. No history: a driver that starts
/// late must never execute an old velocity command.
pub const TWIST_CMD: ServiceSpec = ServiceSpec {
    suffix: "twist_cmd",
    max_publishers: 2,
    max_subscribers: 4,
    subscriber_buffer: 4,
    subscriber_max_borrowed: 2,
    history: 0,
    max_nodes: 16,
};

/// `awm/arm_state`: [`ArmState`] from `awm-arm`. History 1 so a late `awmd` gets the last state
/// (check its timestamp).
pub const ARM_STATE: ServiceSpec = ServiceSpec {
    suffix: "arm_state",
    max_publishers: 2,
    max_subscribers: 4,
    subscriber_buffer: 4,
    subscriber_max_borrowed: 2,
    history: 1,
    max_nodes: 16,
};

/// `awm/audio`: [`AudioChunk`] from an audio capture process, or from `awmd` itself when it owns
/// the microphone (`[ipc] publish_sensors`). 64 chunks of 1024 samples ≈ 1.5 s of buffering at
/// 44.1 kHz (0.34 s at 192 kHz): enough for a recorder to ride out a disk stall without losing
/// audio (16, before recorders, was 370 ms); it costs 64 × 4 KB per subscriber. Subscribers:
/// `awmd` (only with `source = "ipc"`, and then it does not publish), a recorder, a viewer.
pub const AUDIO: ServiceSpec = ServiceSpec {
    suffix: "audio",
    max_publishers: 2,
    max_subscribers: 4,
    subscriber_buffer: 64,
    subscriber_max_borrowed: 4,
    history: 0,
    max_nodes: 16,
};

/// `awm/camera`: [`CameraFrameHeader`] + pixel slice, from a capture process or from `awmd`
/// when it owns the camera (`[ipc] publish_sensors`). Buffer 2: a subscriber wants the newest
/// frame (the recorder samples at the control rate, a viewer at its own), and every queued
/// sample is 900 KB of shared memory. Each sample reserves
/// [`CAMERA_MAX_BYTES`]; a publisher preallocates about (subscribers × buffer + borrowed + 2)
/// samples, ≈ 12 MB here.
pub const CAMERA: ServiceSpec = ServiceSpec {
    suffix: "camera",
    max_publishers: 2,
    max_subscribers: 4,
    subscriber_buffer: 2,
    subscriber_max_borrowed: 1,
    history: 0,
    max_nodes: 16,
};

/// `awm/heartbeat`: [`Heartbeat`] of `awmd`. History 1 so a new peer sees the daemon's state at
/// once.
pub const HEARTBEAT: ServiceSpec = ServiceSpec {
    suffix: "heartbeat",
    max_publishers: 2,
    max_subscribers: 8,
    subscriber_buffer: 2,
    subscriber_max_borrowed: 2,
    history: 1,
    max_nodes: 16,
};

/// `awm/telemetry`: [`Telemetry`] of `awmd`, one per tick.
pub const TELEMETRY: ServiceSpec = ServiceSpec {
    suffix: "telemetry",
    max_publishers: 2,
    max_subscribers: 4,
    subscriber_buffer: 16,
    subscriber_max_borrowed: 4,
    history: 0,
    max_nodes: 16,
};

/// `awm/piano_step`: [`PianoStep`] from the daemon to the RoboPianist simulator process (issue
/// 7), one request at a time (lock step). No history: a simulator that starts late must not act
/// on an old request.
pub const PIANO_STEP: ServiceSpec = ServiceSpec {
    suffix: "piano_step",
    max_publishers: 2,
    max_subscribers: 2,
    subscriber_buffer: 4,
    subscriber_max_borrowed: 2,
    history: 0,
    max_nodes: 8,
};

/// `awm/piano_obs`: [`PianoObs`], the simulator's answer to each [`PianoStep`].
pub const PIANO_OBS: ServiceSpec = ServiceSpec {
    suffix: "piano_obs",
    max_publishers: 2,
    max_subscribers: 2,
    subscriber_buffer: 4,
    subscriber_max_borrowed: 2,
    history: 0,
    max_nodes: 8,
};

/// `awm/teleop`: [`TeleopState`] from `awmd`'s teleop thread, one per device poll (every
/// `teleop.poll_ms`, 5 ms by default), for recorders and viewers. 64 samples ≈ 320 ms at 200 Hz,
/// so a recorder draining it every control period (50 ms) or a viewer at 10 Hz keeps every
/// poll; one that falls further behind loses samples but no label event (the running counts in
/// every sample, [`TeleopState`]). No history: a late subscriber starts from the next poll.
/// Subscribers: a recorder and one or two viewers (awmd itself does not subscribe).
pub const TELEOP: ServiceSpec = ServiceSpec {
    suffix: "teleop",
    max_publishers: 2,
    max_subscribers: 4,
    subscriber_buffer: 64,
    subscriber_max_borrowed: 4,
    history: 0,
    max_nodes: 16,
};

/// Every service, for tools that list or remove them.
pub const ALL: [ServiceSpec; 9] = [
    TWIST_CMD, ARM_STATE, AUDIO, CAMERA, HEARTBEAT, TELEMETRY, PIANO_STEP, PIANO_OBS, TELEOP,
];

/// A fixed-size message and the service it travels on.
pub trait Message: Debug + Copy + ZeroCopySend + 'static {
    /// Its service.
    const SPEC: ServiceSpec;
    /// The message's own validation (`TwistCommand::check`, ...).
    fn validate(&self) -> Result<(), IpcError>;
}

macro_rules! message {
    ($t:ty, $spec:expr) => {
        impl Message for $t {
            const SPEC: ServiceSpec = $spec;
            fn validate(&self) -> Result<(), IpcError> {
                self.check()
            }
        }
    };
}
message!(TwistCommand, TWIST_CMD);
message!(ArmState, ARM_STATE);
message!(AudioChunk, AUDIO);
message!(Heartbeat, HEARTBEAT);
message!(Telemetry, TELEMETRY);
message!(PianoStep, PIANO_STEP);
message!(PianoObs, PIANO_OBS);
message!(TeleopState, TELEOP);

/// Opens (or creates) `awm/piano_step`.
pub fn piano_step(node: &AwmNode) -> Result<Service<PianoStep>, IpcError> {
    open(node)
}

/// Opens (or creates) `awm/piano_obs`.
pub fn piano_obs(node: &AwmNode) -> Result<Service<PianoObs>, IpcError> {
    open(node)
}

/// The port factory of a fixed-size message's service.
pub type Service<T> = PortFactory<Svc, T, ()>;
/// The port factory of the camera service.
pub type CameraService = PortFactory<Svc, [u8], CameraFrameHeader>;

fn service_name(node: &AwmNode, spec: &ServiceSpec) -> Result<(String, ServiceName), IpcError> {
    let full = node.settings().service_name(spec.suffix);
    let name = ServiceName::new(&full).map_err(|e| IpcError::BadName {
        what: "service name",
        value: full.clone(),
        why: format!("{e:?}"),
    })?;
    Ok((full, name))
}

macro_rules! apply_limits {
    ($builder:expr, $spec:expr) => {
        $builder
            .max_publishers($spec.max_publishers)
            .max_subscribers($spec.max_subscribers)
            .subscriber_max_buffer_size($spec.subscriber_buffer)
            .subscriber_max_borrowed_samples($spec.subscriber_max_borrowed)
            .history_size($spec.history)
            .max_nodes($spec.max_nodes)
            .enable_safe_overflow(true)
    };
}

/// The hash iceoryx2 names a publish-subscribe service's files after.
pub fn service_hash(name: &ServiceName) -> ServiceHash {
    ServiceHash::new::<<Svc as iceoryx2::service::Service>::ServiceNameHasher>(
        name,
        MessagingPattern::PublishSubscribe,
    )
}

/// Where iceoryx2 0.10 keeps the static config of the service with `hash` under `config`'s root:
/// `<root>/services/<prefix><hash><suffix>` (`iox2_<hash>.service` with the defaults).
pub fn static_config_path(config: &Config, hash: &ServiceHash) -> PathBuf {
    let g = &config.global;
    let mut file = Vec::new();
    file.extend_from_slice(g.prefix.as_bytes());
    file.extend_from_slice(hash.as_str().as_bytes());
    file.extend_from_slice(g.service.static_config_storage_suffix.as_bytes());
    PathBuf::from(OsStr::from_bytes(g.service_dir().as_bytes())).join(OsStr::from_bytes(&file))
}

/// `Ok(true)` if the service's static config exists and belongs to this user (or root),
/// `Ok(false)` if it does not exist, [`IpcError::ServiceSquatted`] if another uid created it.
fn check_owner(node: &AwmNode, service: &str, hash: &ServiceHash) -> Result<bool, IpcError> {
    let path = static_config_path(node.node().config(), hash);
    let meta = match std::fs::symlink_metadata(&path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
        Err(source) => return Err(IpcError::Inspect { path, source }),
    };
    let me = euid();
    if meta.uid() != me && meta.uid() != 0 {
        return Err(IpcError::ServiceSquatted {
            service: service.to_string(),
            what: "its static config".to_string(),
            path,
            owner: meta.uid(),
            euid: me,
        });
    }
    Ok(true)
}

/// Opens (or creates) the service `full`/`name` with `open_or_create`, refusing a service that
/// another user created (checked before, so that a squatter's service is named rather than
/// iceoryx2's permission error, and after, on the file the opened service really uses).
fn open_checked<F: iceoryx2::prelude::PortFactory>(
    node: &AwmNode,
    full: String,
    name: &ServiceName,
    open_or_create: impl FnOnce() -> Result<
        F,
        iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError,
    >,
) -> Result<F, IpcError> {
    check_owner(node, &full, &service_hash(name))?;
    let factory = open_or_create().map_err(|source| IpcError::Service {
        service: full.clone(),
        source,
    })?;
    if !check_owner(node, &full, factory.service_hash())? {
        return Err(IpcError::Inspect {
            path: static_config_path(node.node().config(), factory.service_hash()),
            source: std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!(
                    "the static config of the open service {full} is not where awm-ipc looks for \
                     it (has iceoryx2's file layout changed?)"
                ),
            ),
        });
    }
    Ok(factory)
}

/// Opens (or creates) the service of `T` with [`Message::SPEC`]'s limits; a service created by
/// another user is refused ([`IpcError::ServiceSquatted`]).
pub fn open<T: Message>(node: &AwmNode) -> Result<Service<T>, IpcError> {
    let spec = T::SPEC;
    let (full, name) = service_name(node, &spec)?;
    open_checked(node, full, &name, || {
        apply_limits!(
            node.node().service_builder(&name).publish_subscribe::<T>(),
            spec
        )
        .open_or_create()
    })
}

/// `awm/twist_cmd`.
pub fn twist_cmd(node: &AwmNode) -> Result<Service<TwistCommand>, IpcError> {
    open::<TwistCommand>(node)
}

/// `awm/arm_state`.
pub fn arm_state(node: &AwmNode) -> Result<Service<ArmState>, IpcError> {
    open::<ArmState>(node)
}

/// `awm/audio`.
pub fn audio(node: &AwmNode) -> Result<Service<AudioChunk>, IpcError> {
    open::<AudioChunk>(node)
}

/// `awm/heartbeat`.
pub fn heartbeat(node: &AwmNode) -> Result<Service<Heartbeat>, IpcError> {
    open::<Heartbeat>(node)
}

/// `awm/telemetry`.
pub fn telemetry(node: &AwmNode) -> Result<Service<Telemetry>, IpcError> {
    open::<Telemetry>(node)
}

/// `awm/teleop`.
pub fn teleop(node: &AwmNode) -> Result<Service<TeleopState>, IpcError> {
    open::<TeleopState>(node)
}

/// `awm/camera`: user header [`CameraFrameHeader`], payload a `[u8]` slice.
pub fn camera(node: &AwmNode) -> Result<CameraService, IpcError> {
    let (full, name) = service_name(node, &CAMERA)?;
    open_checked(node, full, &name, || {
        apply_limits!(
            node.node()
                .service_builder(&name)
                .publish_subscribe::<[u8]>()
                .user_header::<CameraFrameHeader>(),
            CAMERA
        )
        .open_or_create()
    })
}

/// A publisher on a fixed-size message's service.
pub fn publisher<T: Message>(service: &Service<T>) -> Result<Publisher<Svc, T, ()>, IpcError> {
    service
        .publisher_builder()
        .create()
        .map_err(|source| IpcError::Publisher {
            service: service.name().to_string(),
            source,
        })
}

/// A subscriber with the service's full buffer.
pub fn subscriber<T: Message>(service: &Service<T>) -> Result<Subscriber<Svc, T, ()>, IpcError> {
    service
        .subscriber_builder()
        .buffer_size(T::SPEC.subscriber_buffer)
        .create()
        .map_err(|source| IpcError::Subscriber {
            service: service.name().to_string(),
            source,
        })
}

/// A camera publisher whose samples hold up to [`CAMERA_MAX_BYTES`], preallocated (no growth at
/// run time).
pub fn camera_publisher(
    service: &CameraService,
) -> Result<Publisher<Svc, [u8], CameraFrameHeader>, IpcError> {
    service
        .publisher_builder()
        .initial_max_slice_len(CAMERA_MAX_BYTES)
        .allocation_strategy(AllocationStrategy::Static)
        .create()
        .map_err(|source| IpcError::Publisher {
            service: service.name().to_string(),
            source,
        })
}

/// A camera subscriber.
pub fn camera_subscriber(
    service: &CameraService,
) -> Result<Subscriber<Svc, [u8], CameraFrameHeader>, IpcError> {
    service
        .subscriber_builder()
        .buffer_size(CAMERA.subscriber_buffer)
        .create()
        .map_err(|source| IpcError::Subscriber {
            service: service.name().to_string(),
            source,
        })
}

/// Sends `msg` (copied once into shared memory).
pub fn send<T: Message>(publisher: &Publisher<Svc, T, ()>, msg: T) -> Result<(), IpcError> {
    publisher
        .send_copy(msg)
        .map(|_| ())
        .map_err(|source| IpcError::Send {
            service: T::SPEC.suffix.to_string(),
            source,
        })
}

/// Sends one camera frame: `header` plus `pixels` (`pixels.len()` must equal `header.byte_len`).
pub fn send_camera_frame(
    publisher: &Publisher<Svc, [u8], CameraFrameHeader>,
    header: CameraFrameHeader,
    pixels: &[u8],
) -> Result<(), IpcError> {
    header.check(pixels.len())?;
    let mut sample = publisher
        .loan_slice_uninit(pixels.len())
        .map_err(|source| IpcError::Loan {
            service: CAMERA.suffix.to_string(),
            source,
        })?;
    *sample.user_header_mut() = header;
    let sample = sample.write_from_slice(pixels);
    sample.send().map(|_| ()).map_err(|source| IpcError::Send {
        service: CAMERA.suffix.to_string(),
        source,
    })
}

/// Takes the next message, if any, and validates it. `Ok(None)` = nothing queued; `Err` with a
/// check error = a message arrived but is invalid (it is consumed).
pub fn receive<T: Message>(subscriber: &Subscriber<Svc, T, ()>) -> Result<Option<T>, IpcError> {
    match subscriber.receive() {
        Ok(None) => Ok(None),
        Ok(Some(sample)) => {
            let m = *sample.payload();
            m.validate()?;
            Ok(Some(m))
        }
        Err(source) => Err(IpcError::Receive {
            service: T::SPEC.suffix.to_string(),
            source,
        }),
    }
}

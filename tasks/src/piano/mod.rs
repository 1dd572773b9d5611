//! The piano duet's task profile (issue 7): the daemon's fixed-period loop driving RoboPianist.
//!
//! The profile swaps the water task's parts for the piano's, and keeps the engine:
//!
//! | stage | water profile | piano profile |
//! |---|---|---|
//! | front end | audio → fbank window | MIDI file → piano roll on the 50 ms grid ([`awm_midi`], bit-exact with RoboPianist) |
//! | world model | audio latents, flow matching | `midi_world_model` graph: past roll → next notes ([`WorldModelFuture`]) |
//! | policy | flow-matching twist chunk | `piano_actor` graph (an imported SAC actor), or the scripted pianist beside the simulator |
//! | output | twist streamer → arm over iceoryx2 | joint targets at 20 Hz → the simulator over iceoryx2 ([`SimProcess`]) |
//!
//! The loop wakes through [`Periodic`](awm_rt::period::Periodic) on absolute 50 ms deadlines, on
//! a [`VirtualClock`](awm_rt::period::VirtualClock) (as fast as the simulator steps,
//! deterministic) or on the monotonic clock (real time); the graphs run through
//! [`awm_onnx::GraphSession`] with the contract checked at load; the simulator is its own process
//! (`midi/python/sim_server.py`) that exchanges one [`PianoStep`](awm_ipc::PianoStep) and one
//! [`PianoObs`](awm_ipc::PianoObs) per step with the daemon over iceoryx2, in lock step.
//!
//! Where the policy runs: an imported actor graph runs here, in the daemon, on the observation the
//! simulator returns. The scripted pianist (the stand-in for the SAC agent nobody can train here)
//! needs MuJoCo's kinematics of the hands, so it runs in the simulator process; the daemon sends it
//! the lookahead rows each step — the song's own future, the world model's generated one, or none —
//! so what the comparison varies (the source of the goal states) stays in the daemon.
//!
//! A simulator that dies, stalls, answers out of order or reports an error ends the episode with
//! a [`PianoError`] naming the step; nothing waits forever (`step_timeout`), and the child process is
//! always stopped and reaped.
//!
//! One file per concern: `sim_process.rs` (the simulator process, its ready line and the lock-step
//! exchange, [`SimProcess`]), `future.rs` (the lookahead sources, [`FutureSource`]), `live.rs` (a
//! partner heard through the live MIDI path, [`LivePartner`]), `actor.rs` (the imported actor
//! graph, [`Actor`]) and `episode.rs` (the loop, [`PianoEpisode`]); this file holds what they all
//! use (the options' enums, [`PianoError`]) and re-exports the rest.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use awm_ipc::IpcError;
use awm_midi::MidiError;
use awm_onnx::{Contract, EngineConfig, GraphId, GraphSession, OnnxError, Runtime, TickError};

mod actor;
mod episode;
mod future;
mod live;
mod sim_process;

pub use actor::{Actor, OBS_LOOKAHEAD_MAX};
pub use awm_midi::Hand;
pub use episode::{
    EpisodeOptions, PianoEpisode, PianoReport, load_parts, load_roll, run_real_time, run_virtual,
};
pub use future::{
    FutureSource, GroundTruthFuture, KeyRows, NoFuture, PartFilter, WorldModelFuture,
    WorldModelGraph, expand_future, expand_future_lagged, midi_step_k, or_past_blocks, past_blocks,
};
pub use live::{LivePartner, LiveReport, MidiIn};
pub use sim_process::{Ready, SimProcess, SimSpec};

/// RoboPianist's control step.
pub const CONTROL_DT_S: f64 = 0.05;

/// Where the lookahead rows (steps t+1 … t+H) come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lookahead {
    /// The song's own future (the daemon's MIDI front end).
    GroundTruth,
    /// The MIDI world model's generated future.
    WorldModel,
    /// No lookahead: the policy reads only the current step.
    None,
}

impl Lookahead {
    /// The CLI name.
    pub const fn name(self) -> &'static str {
        match self {
            Lookahead::GroundTruth => "groundtruth",
            Lookahead::WorldModel => "worldmodel",
            Lookahead::None => "none",
        }
    }
}

impl FromStr for Lookahead {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "groundtruth" => Ok(Lookahead::GroundTruth),
            "worldmodel" => Ok(Lookahead::WorldModel),
            "none" => Ok(Lookahead::None),
            _ => Err(format!(
                "unknown lookahead {s:?}: expected groundtruth, worldmodel or none"
            )),
        }
    }
}

/// Who chooses the joint targets.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PolicySpec {
    /// The scripted pianist in the simulator process, fed the daemon's lookahead rows.
    Scripted,
    /// An imported actor graph (`piano_actor` of the contract) run by the daemon.
    Actor(PathBuf),
}

/// Why a piano episode could not run or stopped. Every message names the step or the file.
#[derive(Debug, thiserror::Error)]
pub enum PianoError {
    /// An option is out of range.
    #[error("piano: {0}")]
    Options(String),
    /// The simulator process could not be started or did not become ready.
    #[error("piano: simulator {what}: {why}")]
    Start {
        /// What failed (`spawn`, `ready line`, ...).
        what: &'static str,
        /// Why (with the simulator's last stderr lines where there are any).
        why: String,
    },
    /// No answer within the step timeout; the episode was stopped.
    #[error(
        "piano: the simulator did not answer step {step} within {timeout_s:.1} s (stalled); \
         episode stopped and the simulator killed"
    )]
    Stalled {
        /// The unanswered step.
        step: u64,
        /// The timeout.
        timeout_s: f64,
    },
    /// The simulator process exited mid-episode.
    #[error("piano: the simulator process exited ({status}) while step {step} was pending{tail}")]
    Died {
        /// The pending step.
        step: u64,
        /// Its exit status.
        status: String,
        /// Its last stderr lines.
        tail: String,
    },
    /// The simulator answered with an error.
    #[error("piano: the simulator failed at step {step}: {text}")]
    Remote {
        /// The step.
        step: u64,
        /// Its error text.
        text: String,
    },
    /// The answer is malformed, out of order or inconsistent.
    #[error("piano: simulator answer to step {step}: {why}")]
    BadAnswer {
        /// The step.
        step: u64,
        /// What is wrong.
        why: String,
    },
    /// The MIDI front end refused the song.
    #[error("piano: {0}")]
    Midi(#[from] MidiError),
    /// A graph could not be loaded or does not fit the simulator.
    #[error("piano: {0}")]
    Onnx(#[from] OnnxError),
    /// A graph failed (or returned NaN/Inf) during the episode; the episode was stopped.
    #[error("piano: step {step}: {source}; episode stopped")]
    Graph {
        /// The step.
        step: u64,
        /// The error.
        source: TickError,
    },
    /// The shared-memory link failed.
    #[error("piano: iceoryx2: {0}")]
    Ipc(#[from] IpcError),
    /// The daemon's front end and the simulator disagree about the song or the spaces.
    #[error("piano: the daemon and the simulator disagree: {0}")]
    Mismatch(String),
}

/// Loads one of the piano graphs (`midi_world_model`, `piano_actor`) checked against the
/// contract.
fn load_graph(engine: &EngineConfig, id: GraphId, path: &Path) -> Result<GraphSession, PianoError> {
    let rt = Runtime::init(engine)?;
    let contract = Contract::embedded()?;
    // The piano graphs drive the simulator, never the arm; their manifests (onnx/models/midi)
    // predate the integrity check's format: not checked yet (daemon/README.md).
    let manifest = None;
    Ok(GraphSession::load(
        rt, engine, &contract, id, path, manifest,
    )?)
}

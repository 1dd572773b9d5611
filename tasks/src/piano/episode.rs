//! The episode loop ([`PianoEpisode`]): the simulator started, the roll built from the MIDI file
//! it plays, the lookahead source and the actor loaded ([`EpisodeOptions`]), then one 50 ms
//! period per step until the simulator reports the last step ([`PianoReport`]).
//!
//! Shared with awmd's loop (daemon/src/tick.rs, run.rs, virtual_time.rs): the waker ([`Periodic`] on a
//! [`VirtualClock`] or the monotonic clock), the `awm/telemetry` record ([`Telemetry`], its stage
//! slots by `awm_ipc::stage` id) and the graph engine (`awm_onnx`). Its own loop: it runs in lock
//! step with a simulator process and sends joint targets at 20 Hz, not twist chunks through the
//! streamer, so awmd's record builder (`awm_daemon::stream::TelemetryAcc`, fed a `TickReport` and
//! the streamer's cycles) does not fit; the record is filled in [`PianoEpisode::run`]'s loop.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use awm_core::Timestamp;
use awm_ipc::{
    PIANO_ROW, PianoCommand, PianoPolicy, PianoStatus, PianoStep, TELEMETRY_STAGES, Telemetry,
};
use awm_midi::{LoadOptions, OutOfRange, PianoRoll, RollConfig, Song};
use awm_onnx::EngineConfig;
use awm_rt::period::{LatencyHistogram, Periodic, Summary, VirtualClock, WaitClock};

use super::live::check_port;
use super::{
    Actor, FutureSource, GroundTruthFuture, Hand, LivePartner, LiveReport, Lookahead, MidiIn,
    NoFuture, PianoError, PolicySpec, Ready, SimProcess, SimSpec, WorldModelFuture,
    WorldModelGraph,
};

const CONTROL_DT_NS: u64 = 50_000_000;

/// What an episode measured.
#[derive(Debug, Clone)]
pub struct PianoReport {
    /// RoboPianist's key-press F1 at the episode's last step.
    pub f1: f64,
    /// Key-press precision.
    pub precision: f64,
    /// Key-press recall.
    pub recall: f64,
    /// Control steps run.
    pub steps: u64,
    /// Lookahead rows the policy read each step (an imported actor's own goal rows).
    pub horizon: usize,
    /// Steps of the song.
    pub song_steps: u64,
    /// Sum of RoboPianist's rewards.
    pub reward: f64,
    /// Steps where the simulator's goal row 0 differed from the daemon's front end (0 when the
    /// front end is bit-exact; checked each step).
    pub goal_mismatches: u64,
    /// Periods the loop missed (real time only).
    pub missed_periods: u64,
    /// Wall time of each whole step (lookahead + policy + the simulator's round trip), ns.
    pub step_ns: Summary,
    /// Wall time of each lookahead fill, ns.
    pub lookahead_ns: Summary,
    /// Wall time of the episode.
    pub wall: Duration,
    /// Action values the actor graph produced outside [-1, 1] (clipped).
    pub clipped: u64,
    /// The live partner's counters (`--midi-in`).
    pub live: Option<LiveReport>,
}

/// The episode's parts, ready to run.
pub struct PianoEpisode {
    sim: SimProcess,
    roll: Arc<PianoRoll>,
    future: Box<dyn FutureSource>,
    actor: Option<Actor>,
    seed: u64,
    goal_offset: Option<usize>,
}

impl std::fmt::Debug for PianoEpisode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PianoEpisode")
            .field("sim", &self.sim)
            .field("seed", &self.seed)
            .finish_non_exhaustive()
    }
}

/// Everything an episode needs.
#[derive(Debug, Clone)]
pub struct EpisodeOptions {
    /// The simulator.
    pub sim: SimSpec,
    /// Where the lookahead comes from.
    pub lookahead: Lookahead,
    /// Rows of lookahead (ignored for [`Lookahead::None`]).
    pub horizon: usize,
    /// The policy.
    pub policy: PolicySpec,
    /// `midi_world_model.onnx` ([`Lookahead::WorldModel`]).
    pub world_model: PathBuf,
    /// The graph engine.
    pub engine: EngineConfig,
    /// Hear the partner through the live MIDI path instead of reading the song's roll
    /// ([`Lookahead::WorldModel`] only).
    pub midi_in: Option<MidiIn>,
    /// The duet (issue 25): the robot plays this hand's part of the song (the simulator's
    /// goals and F1 are that part alone) and hears the other hand's part, its partner, through
    /// the live MIDI path (`midi_in`, a replay when `None`); the world model predicts from both
    /// parts' past and the robot's lookahead keeps its own part's keys ([`PartFilter`]).
    /// `None`: the robot plays the whole song.
    pub duet: Option<Hand>,
}

/// Loads the song through the daemon's front end as RoboPianist loads it (notes outside the 88
/// keys dropped, `music.load`'s transpose) on the 50 ms grid.
pub fn load_roll(midi: &Path) -> Result<PianoRoll, PianoError> {
    let song = Song::from_file(
        midi,
        &LoadOptions {
            out_of_range: OutOfRange::Drop,
        },
    )?;
    Ok(PianoRoll::build(&song, &RollConfig::default())?)
}

/// The duet's two parts of `midi` (loaded as [`load_roll`] loads it): the notes `hand` plays and
/// the other hand's, split by `fingering`, the simulator's fingers in NoteSequence order (its ready
/// line's).
pub fn load_parts(midi: &Path, fingering: &[u8], hand: Hand) -> Result<(Song, Song), PianoError> {
    let mut song = Song::from_file(
        midi,
        &LoadOptions {
            out_of_range: OutOfRange::Drop,
        },
    )?;
    awm_midi::fingering::set_in_order(&mut song, "the simulator's ready line", fingering)?;
    let (own, partner) = (song.part(hand), song.part(hand.other()));
    if own.notes.is_empty() || partner.notes.is_empty() {
        return Err(PianoError::Mismatch(format!(
            "{}: the duet needs notes in both hands ({} {}, {} {})",
            midi.display(),
            own.notes.len(),
            hand.name(),
            partner.notes.len(),
            hand.other().name()
        )));
    }
    Ok((own, partner))
}

impl PianoEpisode {
    /// Starts the simulator, builds the roll from the MIDI file it plays, loads the graphs and
    /// checks that the daemon and the simulator agree on the song's length.
    pub fn prepare(opts: &EpisodeOptions) -> Result<PianoEpisode, PianoError> {
        Self::prepare_for(opts, false)
    }

    /// [`Self::prepare`] for a run on the wall clock (`real_time`) or in virtual time.
    pub fn prepare_for(opts: &EpisodeOptions, real_time: bool) -> Result<PianoEpisode, PianoError> {
        // An imported actor loads first: its observation layout says how many future goal rows
        // it reads, and that is the lookahead's horizon (the daemon overwrites those rows).
        let actor = match &opts.policy {
            PolicySpec::Scripted => None,
            PolicySpec::Actor(p) => Some(Actor::open(p, &opts.engine)?),
        };
        let horizon = match (opts.lookahead, &actor) {
            (Lookahead::None, _) => 0,
            (l, Some(a)) => {
                if a.obs_lookahead() == 0 {
                    return Err(PianoError::Options(format!(
                        "the actor's observation has no future goal rows: it plays with \
                         --lookahead none, not {}",
                        l.name()
                    )));
                }
                a.obs_lookahead()
            }
            (_, None) => opts.horizon,
        };
        if opts.lookahead != Lookahead::None && horizon == 0 {
            return Err(PianoError::Options(format!(
                "lookahead {} needs a horizon >= 1",
                opts.lookahead.name()
            )));
        }
        // A live input's options are checked before the simulator starts.
        if let Some(input) = &opts.midi_in {
            if opts.lookahead != Lookahead::WorldModel {
                return Err(PianoError::Options(format!(
                    "a live MIDI input feeds the world model: it needs --lookahead worldmodel, \
                     not {}",
                    opts.lookahead.name()
                )));
            }
            if let MidiIn::Port(name) = input {
                check_port(name, real_time)?;
            }
        }
        let mut spec = opts.sim.clone();
        spec.part = opts.duet;
        spec.horizon = match opts.policy {
            PolicySpec::Scripted => horizon,
            PolicySpec::Actor(_) => 0,
        };
        spec.lazy_policy = matches!(opts.policy, PolicySpec::Actor(_));
        spec.obs_lookahead = actor.as_ref().map_or(1, Actor::obs_lookahead);
        // The world model loads first (seconds in tract): the simulator's idle timeout starts
        // with its ready line and must not count it.
        let mut wm_graph = match opts.lookahead {
            Lookahead::WorldModel => Some(WorldModelGraph::load(
                &opts.world_model,
                &opts.engine,
                horizon,
            )?),
            _ => None,
        };
        let sim = SimProcess::start(&spec)?;
        let (roll, partner) = match opts.duet {
            None => (load_roll(&sim.ready().midi)?, None),
            Some(hand) => {
                let (own, partner) = load_parts(&sim.ready().midi, &sim.ready().fingering, hand)?;
                (
                    PianoRoll::build(&own, &RollConfig::default())?,
                    Some((partner, hand)),
                )
            }
        };
        let roll = Arc::new(roll);
        if roll.n_steps() as u64 != sim.ready().song_steps {
            return Err(PianoError::Mismatch(format!(
                "{}: the daemon's roll has {} steps, the simulator's episode {}",
                sim.ready().midi.display(),
                roll.n_steps(),
                sim.ready().song_steps
            )));
        }
        let future: Box<dyn FutureSource> = match opts.lookahead {
            Lookahead::None => Box::new(NoFuture),
            Lookahead::GroundTruth => Box::new(GroundTruthFuture::new(Arc::clone(&roll), horizon)),
            Lookahead::WorldModel => {
                let graph = wm_graph.take().ok_or_else(|| {
                    PianoError::Options("the world model was not loaded".to_string())
                })?;
                match (&partner, &opts.midi_in) {
                    (None, None) => Box::new(WorldModelFuture::new(Arc::clone(&roll), graph)),
                    (None, Some(input)) => {
                        Box::new(WorldModelFuture::new(Arc::clone(&roll), graph).with_live(
                            LivePartner::new(input.clone(), &sim.ready().midi, real_time)?,
                        ))
                    }
                    (Some((part, hand)), input) => {
                        let partner_roll =
                            Arc::new(PianoRoll::build(part, &RollConfig::default())?);
                        let input = input.clone().unwrap_or(MidiIn::Replay);
                        Box::new(
                            WorldModelFuture::new(partner_roll, graph)
                                .with_duet(Arc::clone(&roll), *hand)
                                .with_live(LivePartner::from_song(input, part, real_time)?),
                        )
                    }
                }
            }
        };
        if let (Some(a), PolicySpec::Actor(p)) = (&actor, &opts.policy) {
            a.check(p, sim.ready())?;
        }
        let mut off = 0;
        let mut goal_offset = None;
        for (key, n) in &sim.ready().obs_layout {
            if key == "goal" && *n >= PIANO_ROW {
                goal_offset = Some(off);
            }
            off += n;
        }
        Ok(PianoEpisode {
            sim,
            roll,
            future,
            actor,
            seed: spec.seed,
            goal_offset,
        })
    }

    /// The simulator's ready line.
    pub fn ready(&self) -> &Ready {
        self.sim.ready()
    }

    /// The daemon's piano roll of the song.
    pub fn roll(&self) -> &PianoRoll {
        &self.roll
    }

    /// Runs the episode on `clock` (a [`VirtualClock`] for evaluation, the monotonic clock for
    /// real time), one 50 ms period per step, until the simulator reports the last step. The
    /// simulator is stopped whatever happens.
    pub fn run<C: WaitClock>(mut self, clock: C) -> Result<PianoReport, PianoError> {
        let res = self.run_inner(clock);
        self.sim.stop();
        res
    }

    fn run_inner<C: WaitClock>(&mut self, clock: C) -> Result<PianoReport, PianoError> {
        let wall = Instant::now();
        let mut periodic =
            Periodic::new(clock, Duration::from_nanos(CONTROL_DT_NS), Duration::ZERO)
                .map_err(|e| PianoError::Options(e.to_string()))?;
        let policy = if self.actor.is_some() {
            PianoPolicy::Daemon
        } else {
            PianoPolicy::Scripted
        };
        let h = self.future.horizon();
        let mut req = PianoStep::new(Timestamp(0), 0, PianoCommand::Reset, policy, self.seed, 0);
        let first = self.sim.ready_timeout.max(self.sim.step_timeout);
        let mut obs = *self.sim.exchange_within(&mut req, 0, first)?;
        let song_steps = obs.song_steps;
        let mut goal = vec![0f32; PianoRoll::goal_len(0)];
        let mut step_hist = LatencyHistogram::new();
        let mut look_hist = LatencyHistogram::new();
        let mut reward = 0.0;
        let mut mismatches = 0;
        let mut t = 0u64;
        let mut max_lateness = 0i64;
        let mut sense_ns = 0u64;
        if let Some(off) = self.goal_offset
            && self.roll.n_steps() > 0
        {
            self.roll.fill_goal(0, 0, &mut goal)?;
            if obs.observation[off..off + PIANO_ROW] != goal[..] {
                mismatches += 1;
            }
        }
        loop {
            let wake = periodic.wait();
            let t0 = Instant::now();
            req = PianoStep::new(wake.deadline, 0, PianoCommand::Step, policy, self.seed, t);
            req.lookahead_rows = h as u32;
            let tl = Instant::now();
            self.future.fill(t, &mut req.future[..h * PIANO_ROW])?;
            look_hist.record(tl.elapsed().as_nanos() as u64);
            if let Some(actor) = self.actor.as_mut() {
                req.action_len = actor.action_len as u32;
                actor.act_with_future(
                    t,
                    &obs.observation[..obs.obs_len as usize],
                    &req.future[..h * PIANO_ROW],
                    &mut req.action,
                )?;
            }
            let infer_ns = tl.elapsed().as_nanos() as u64;
            let tx = Instant::now();
            // The first step (the scripted pianist's calibration) and the last (RoboPianist's
            // metrics over the whole song) take seconds: they get the start-up limit.
            obs = if t == 0 || t + 1 >= song_steps {
                *self.sim.exchange_within(&mut req, t + 1, first)?
            } else {
                *self.sim.exchange(&mut req, t + 1)?
            };
            let exchange_ns = tx.elapsed().as_nanos() as u64;
            // The front end's check of the new observation: the simulator's goal row 0 against
            // the daemon's roll.
            let ts = Instant::now();
            if let Some(off) = self.goal_offset
                && ((t + 1) as usize) < self.roll.n_steps()
                && obs.status() != Some(PianoStatus::Last)
            {
                self.roll.fill_goal((t + 1) as usize, 0, &mut goal)?;
                if obs.observation[off..off + PIANO_ROW] != goal[..] {
                    mismatches += 1;
                }
            }
            let check_ns = ts.elapsed().as_nanos() as u64;
            let total_ns = t0.elapsed().as_nanos() as u64;
            step_hist.record(total_ns);
            // Telemetry on the water profile's slots: sense = the front end's goal check,
            // infer = the lookahead and the actor, publish = the simulator's round trip.
            let lateness = i64::try_from(wake.lateness_ns).unwrap_or(i64::MAX);
            max_lateness = max_lateness.max(lateness);
            let mut tm = Telemetry::new(wake.deadline, t, t, CONTROL_DT_NS);
            tm.lateness_ns = lateness;
            tm.max_lateness_ns = max_lateness;
            let mut stage = [0u64; TELEMETRY_STAGES];
            stage[awm_ipc::stage::SENSE] = sense_ns.max(1);
            stage[awm_ipc::stage::INFER] = infer_ns.max(1);
            stage[awm_ipc::stage::PUBLISH] = exchange_ns.max(1);
            stage[awm_ipc::stage::OTHER] = total_ns
                .saturating_sub(infer_ns + exchange_ns + check_ns)
                .max(1);
            tm.stage_ns = stage;
            tm.overruns = periodic.missed_total();
            self.sim.publish_telemetry(tm);
            sense_ns = check_ns;
            reward += obs.reward;
            t += 1;
            if obs.status() == Some(PianoStatus::Last) {
                break;
            }
            if t > song_steps.max(1) * 2 + 1000 {
                return Err(PianoError::BadAnswer {
                    step: t,
                    why: format!("no last step after {t} steps of a {song_steps}-step song"),
                });
            }
        }
        Ok(PianoReport {
            f1: obs.f1,
            precision: obs.precision,
            recall: obs.recall,
            steps: t,
            horizon: h,
            song_steps,
            reward,
            goal_mismatches: mismatches,
            missed_periods: periodic.missed_total(),
            step_ns: step_hist.summary(),
            lookahead_ns: look_hist.summary(),
            wall: wall.elapsed(),
            clipped: self.actor.as_ref().map_or(0, Actor::clipped),
            live: self.future.live_report(),
        })
    }
}

/// Runs one episode in virtual time.
pub fn run_virtual(opts: &EpisodeOptions) -> Result<PianoReport, PianoError> {
    PianoEpisode::prepare(opts)?.run(VirtualClock::new(Timestamp(1_000_000_000)))
}

/// Runs one episode in real time: one step per 50 ms of the monotonic clock (20 Hz), as on the
/// robot PC; a step that overruns its period is counted in `missed_periods`.
pub fn run_real_time(opts: &EpisodeOptions) -> Result<PianoReport, PianoError> {
    PianoEpisode::prepare_for(opts, true)?.run(awm_core::MonotonicClock)
}

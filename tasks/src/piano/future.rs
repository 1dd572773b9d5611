//! The lookahead sources ([`FutureSource`]): the song's own future ([`GroundTruthFuture`]), the
//! MIDI world model's generated one ([`WorldModelFuture`], on the song's roll or on what a
//! [`LivePartner`] played) or none ([`NoFuture`]), and the MIDI grid rule between the 50 ms
//! control steps and the world model's coarser steps (CONTRACT.md, "The MIDI grid").

use std::path::Path;
use std::sync::Arc;

use awm_ipc::PIANO_ROW;
use awm_midi::{Hand, LiveRoll, NUM_KEYS, PianoRoll};
use awm_onnx::{EngineConfig, GraphId, GraphSession};

use super::{CONTROL_DT_S, LivePartner, LiveReport, PianoError, load_graph};

/// Writes the lookahead rows of control step `t`: rows t+1 … t+H, 89 values each (88 keys, then
/// the pedal), zero past the song's end.
pub trait FutureSource {
    /// Rows it writes (H).
    fn horizon(&self) -> usize;
    /// Fills `rows` (`horizon() * 89` values). Must not allocate.
    fn fill(&mut self, t: u64, rows: &mut [f32]) -> Result<(), PianoError>;
    /// The live partner's counters, where the past comes from one.
    fn live_report(&self) -> Option<LiveReport> {
        None
    }
}

/// The song's own future, from the daemon's piano roll.
#[derive(Debug)]
pub struct GroundTruthFuture {
    roll: Arc<PianoRoll>,
    horizon: usize,
    scratch: Vec<f32>,
}

impl GroundTruthFuture {
    /// `horizon` rows of `roll`.
    pub fn new(roll: Arc<PianoRoll>, horizon: usize) -> Self {
        Self {
            roll,
            horizon,
            scratch: vec![0.0; PianoRoll::goal_len(horizon)],
        }
    }
}

impl FutureSource for GroundTruthFuture {
    fn horizon(&self) -> usize {
        self.horizon
    }
    fn fill(&mut self, t: u64, rows: &mut [f32]) -> Result<(), PianoError> {
        let t = t as usize;
        if t >= self.roll.n_steps() {
            rows.fill(0.0);
            return Ok(());
        }
        self.roll.fill_goal(t, self.horizon, &mut self.scratch)?;
        rows.copy_from_slice(&self.scratch[PIANO_ROW..]);
        Ok(())
    }
}

/// The MIDI world model's future: the `midi_world_model` graph on the past `P` world-model steps
/// of the roll, its prediction expanded back onto the control grid (CONTRACT.md, "The MIDI grid").
#[derive(Debug)]
pub struct WorldModelFuture {
    roll: Arc<PianoRoll>,
    live: Option<LivePartner>,
    duet: Option<Duet>,
    session: GraphSession,
    horizon: usize,
    k: usize,
    past: usize,
    future: usize,
}

/// Control steps per world-model step from `awm.midi_step_s`.
pub fn midi_step_k(step_s: &str) -> Result<usize, String> {
    let s: f64 = step_s
        .trim()
        .parse()
        .map_err(|_| format!("awm.midi_step_s {step_s:?} is not a number"))?;
    let k = (s / CONTROL_DT_S).round();
    if !(1.0..=100.0).contains(&k) || (k * CONTROL_DT_S - s).abs() > 1e-6 {
        return Err(format!(
            "awm.midi_step_s {step_s:?} is not a whole multiple (1..=100) of the 0.05 s control step"
        ));
    }
    Ok(k as usize)
}

/// Writes the world model's input at control step `t`: `past` blocks of `k` control steps, the
/// last block being steps t−k+1 … t; a block's key is 1 where the key sounds in any of its steps;
/// steps before 0 or past the roll are silent. `out` is `past × 88`, oldest block first.
pub fn past_blocks<R: KeyRows + ?Sized>(roll: &R, t: u64, past: usize, k: usize, out: &mut [f32]) {
    out.fill(0.0);
    or_past_blocks(roll, t, past, k, out);
}

/// [`past_blocks`] added onto what `out` holds (a key is 1 where either says so): the duet's
/// input is the partner's past and the robot's own.
pub fn or_past_blocks<R: KeyRows + ?Sized>(
    roll: &R,
    t: u64,
    past: usize,
    k: usize,
    out: &mut [f32],
) {
    let t = t as i64;
    for b in 0..past {
        let first = t + 1 - ((past - b) * k) as i64;
        let row = &mut out[b * NUM_KEYS..(b + 1) * NUM_KEYS];
        for s in first..first + k as i64 {
            let Some(keys) = usize::try_from(s).ok().and_then(|s| roll.key_row(s)) else {
                continue;
            };
            for (o, &v) in row.iter_mut().zip(keys) {
                if v > 0 {
                    *o = 1.0;
                }
            }
        }
    }
}

/// A piano roll the world model can read: step `s`'s 88 velocities, `None` where the step is not
/// known (before the start, past a file's end, not yet played or older than a live history).
pub trait KeyRows {
    /// Step `s`'s velocities by key.
    fn key_row(&self, s: usize) -> Option<&[u8]>;
}

impl KeyRows for PianoRoll {
    fn key_row(&self, s: usize) -> Option<&[u8]> {
        (s < self.n_steps()).then(|| self.velocities(s))
    }
}

impl KeyRows for LiveRoll {
    fn key_row(&self, s: usize) -> Option<&[u8]> {
        self.velocities(s)
    }
}

/// Expands the world model's output (`future × 88` probabilities, block 0 right after the current
/// step) onto the control grid: row j−1 (step t+j, j = 1 … H) is block (j−1) div k, a key on where
/// its probability is ≥ 0.5; the pedal column is 0 (the model predicts keys only); blocks past the
/// prediction are silent.
pub fn expand_future(prob: &[f32], future: usize, k: usize, rows: &mut [f32]) {
    expand_future_lagged(prob, future, k, 0, rows);
}

/// [`expand_future`] for a prediction made `lag` steps before the current step (its block 0
/// starts at step t − lag + 1): row j−1 (step t+j) is block (j−1+lag) div k.
pub fn expand_future_lagged(prob: &[f32], future: usize, k: usize, lag: usize, rows: &mut [f32]) {
    rows.fill(0.0);
    for (j, row) in rows.chunks_exact_mut(PIANO_ROW).enumerate() {
        let b = (j + lag) / k;
        if b >= future {
            break;
        }
        for (o, &p) in row[..NUM_KEYS]
            .iter_mut()
            .zip(&prob[b * NUM_KEYS..(b + 1) * NUM_KEYS])
        {
            if p >= 0.5 {
                *o = 1.0;
            }
        }
    }
}

/// A loaded `midi_world_model` graph, not yet bound to a song's roll: loading it (seconds in tract)
/// comes before the simulator starts, so the simulator's idle timeout never counts it.
#[derive(Debug)]
pub struct WorldModelGraph {
    session: GraphSession,
    horizon: usize,
    k: usize,
    past: usize,
    future: usize,
}

impl WorldModelGraph {
    /// Loads `midi_world_model.onnx` (checked against the contract) for `horizon` rows.
    pub fn load(path: &Path, engine: &EngineConfig, horizon: usize) -> Result<Self, PianoError> {
        let session = load_graph(engine, GraphId::MidiWorldModel, path)?;
        let meta = session.meta();
        let dim = |d: &str| meta.dims.get(d).copied().unwrap_or(0) as usize;
        let (past, future) = (dim("P"), dim("F"));
        if dim("K") != NUM_KEYS {
            return Err(PianoError::Mismatch(format!(
                "{}: K = {}, the piano has {NUM_KEYS} keys",
                path.display(),
                dim("K")
            )));
        }
        let k = meta
            .raw
            .get("awm.midi_step_s")
            .ok_or_else(|| PianoError::Options(format!("{}: no awm.midi_step_s", path.display())))
            .and_then(|s| {
                midi_step_k(s).map_err(|e| PianoError::Options(format!("{}: {e}", path.display())))
            })?;
        if horizon > future * k {
            return Err(PianoError::Options(format!(
                "horizon {horizon} steps exceeds what {} predicts ({future} × {k} steps)",
                path.display()
            )));
        }
        Ok(Self {
            session,
            horizon,
            k,
            past,
            future,
        })
    }
}

impl WorldModelFuture {
    /// Loads `midi_world_model.onnx` (checked against the contract) for `horizon` rows.
    pub fn load(
        roll: Arc<PianoRoll>,
        path: &Path,
        engine: &EngineConfig,
        horizon: usize,
    ) -> Result<Self, PianoError> {
        Ok(Self::new(
            roll,
            WorldModelGraph::load(path, engine, horizon)?,
        ))
    }

    /// Binds a loaded graph to the song's roll.
    pub fn new(roll: Arc<PianoRoll>, graph: WorldModelGraph) -> Self {
        let WorldModelGraph {
            session,
            horizon,
            k,
            past,
            future,
        } = graph;
        Self {
            roll,
            live: None,
            duet: None,
            session,
            horizon,
            k,
            past,
            future,
        }
    }

    /// Reads the past from a live partner instead of the song's roll (see [`LivePartner`]).
    pub fn with_live(mut self, live: LivePartner) -> Self {
        self.live = Some(live);
        self
    }

    /// The duet (issue 25): `self`'s roll is the partner's part (heard live when
    /// [`Self::with_live`] is set), `own` the robot's part, played by `hand`. The world model
    /// reads both parts' past as one roll, predicts how the music goes on, and the robot's
    /// lookahead keeps only the predicted keys of its own part ([`PartFilter`]).
    pub fn with_duet(mut self, own: Arc<PianoRoll>, hand: Hand) -> Self {
        self.duet = Some(Duet {
            own,
            filter: PartFilter::new(hand),
        });
        self
    }

    /// The live partner's counters, if the past comes from one.
    pub fn live_report(&self) -> Option<LiveReport> {
        self.live.as_ref().map(LivePartner::report)
    }

    /// Control steps per world-model step.
    pub fn k(&self) -> usize {
        self.k
    }

    /// The probabilities of the last run (`F × 88`).
    pub fn last_prediction(&self) -> &[f32] {
        self.session.output(0)
    }

    /// `(P, F)` of the graph.
    pub fn window(&self) -> (usize, usize) {
        (self.past, self.future)
    }
}

impl FutureSource for WorldModelFuture {
    fn horizon(&self) -> usize {
        self.horizon
    }
    fn fill(&mut self, t: u64, rows: &mut [f32]) -> Result<(), PianoError> {
        let lag = match self.live.as_mut() {
            None => {
                past_blocks(&*self.roll, t, self.past, self.k, self.session.input_mut(0));
                if let Some(d) = &mut self.duet {
                    or_past_blocks(&*d.own, t, self.past, self.k, self.session.input_mut(0));
                    d.filter.hear(&*d.own, &*self.roll, t, t);
                }
                0
            }
            Some(live) => {
                // At step t's deadline the partner has played steps 0 … t−1; step t is being
                // played now. The prediction is made from what has been heard.
                live.hear_until(t, &self.roll)?;
                match t.checked_sub(1) {
                    Some(last) => past_blocks(
                        live.roll(),
                        last,
                        self.past,
                        self.k,
                        self.session.input_mut(0),
                    ),
                    None => self.session.input_mut(0).fill(0.0),
                }
                if let Some(d) = &mut self.duet {
                    // The robot's own part is known to the step it plays now: its past, on the
                    // same blocks as the partner's (the input's last block ends at t − 1).
                    if let Some(last) = t.checked_sub(1) {
                        or_past_blocks(&*d.own, last, self.past, self.k, self.session.input_mut(0));
                    }
                    d.filter.hear(&*d.own, live.roll(), t, t.saturating_sub(1));
                }
                1
            }
        };
        self.session
            .run()
            .map_err(|source| PianoError::Graph { step: t, source })?;
        expand_future_lagged(self.session.output(0), self.future, self.k, lag, rows);
        if let Some(d) = &self.duet {
            d.filter.keep_own(rows);
        }
        Ok(())
    }
    fn live_report(&self) -> Option<LiveReport> {
        WorldModelFuture::live_report(self)
    }
}

#[derive(Debug)]
struct Duet {
    own: Arc<PianoRoll>,
    filter: PartFilter,
}

/// Which predicted keys are the robot's part in the duet: a key belongs to the part whose mean
/// sounding key so far is nearer (a tie goes to the robot). Each part's mean starts from one
/// step of a prior key (MIDI 48 for the left hand, 72 for the right, C3 and C5) and then counts
/// every key-step heard: the robot's own part up to the step it plays, the partner's up to what
/// has been heard. Causal, deterministic, allocation-free.
#[derive(Debug, Clone)]
pub struct PartFilter {
    /// (sum of key indices, count) of the robot's part, then the partner's.
    own: (f64, f64),
    partner: (f64, f64),
    /// The next step to count, per part.
    next_own: u64,
    next_partner: u64,
}

/// The prior mean key (0-based, 0 = A0) of a hand's part.
const fn prior_key(hand: Hand) -> f64 {
    match hand {
        Hand::Left => 27.0,  // MIDI 48, C3
        Hand::Right => 51.0, // MIDI 72, C5
    }
}

/// Key `k` is at least as near mean `own` as mean `other`.
fn nearer(k: usize, own: f64, other: f64) -> bool {
    let k = k as f64;
    (k - own).abs() <= (k - other).abs()
}

impl PartFilter {
    /// A filter for the robot playing `hand`'s part.
    pub fn new(hand: Hand) -> Self {
        Self {
            own: (prior_key(hand), 1.0),
            partner: (prior_key(hand.other()), 1.0),
            next_own: 0,
            next_partner: 0,
        }
    }

    /// Counts the robot's part's steps up to `own_until` and the partner's up to
    /// `partner_until` (inclusive; steps a roll does not know are skipped).
    pub fn hear<A: KeyRows + ?Sized, B: KeyRows + ?Sized>(
        &mut self,
        own: &A,
        partner: &B,
        own_until: u64,
        partner_until: u64,
    ) {
        fn count<R: KeyRows + ?Sized>(roll: &R, next: &mut u64, until: u64, acc: &mut (f64, f64)) {
            while *next <= until {
                if let Some(keys) = usize::try_from(*next).ok().and_then(|s| roll.key_row(s)) {
                    for (k, &v) in keys.iter().enumerate() {
                        if v > 0 {
                            acc.0 += k as f64;
                            acc.1 += 1.0;
                        }
                    }
                }
                *next += 1;
            }
        }
        count(own, &mut self.next_own, own_until, &mut self.own);
        count(
            partner,
            &mut self.next_partner,
            partner_until,
            &mut self.partner,
        );
    }

    /// The mean keys so far: (the robot's part, the partner's).
    pub fn means(&self) -> (f64, f64) {
        (self.own.0 / self.own.1, self.partner.0 / self.partner.1)
    }

    /// Whether key `k` (0-based) is the robot's.
    pub fn is_own(&self, k: usize) -> bool {
        let (o, p) = self.means();
        nearer(k, o, p)
    }

    /// Zeroes the keys of `rows` (89 values each) that are the partner's.
    pub fn keep_own(&self, rows: &mut [f32]) {
        let (o, p) = self.means();
        for row in rows.chunks_exact_mut(PIANO_ROW) {
            for (k, v) in row[..NUM_KEYS].iter_mut().enumerate() {
                if !nearer(k, o, p) {
                    *v = 0.0;
                }
            }
        }
    }
}

/// No lookahead.
#[derive(Debug, Default)]
pub struct NoFuture;

impl FutureSource for NoFuture {
    fn horizon(&self) -> usize {
        0
    }
    fn fill(&mut self, _t: u64, _rows: &mut [f32]) -> Result<(), PianoError> {
        Ok(())
    }
}

//! The imported actor (`--actor FILE`): a `piano_actor` graph (an imported SAC actor) run in the
//! daemon on the observation the simulator returns, checked at load against the simulator's
//! observation layout and action size ([`Actor`]).

use std::path::Path;

use awm_onnx::{EngineConfig, GraphId, GraphSession};

use awm_ipc::PIANO_ROW;

use super::{PianoError, Ready, load_graph};

/// A `piano_actor` graph checked against the simulator's observation layout and action size.
#[derive(Debug)]
pub struct Actor {
    session: GraphSession,
    obs_len: usize,
    pub(super) action_len: usize,
    clipped: u64,
    layout: Vec<(String, usize)>,
    goal_offset: usize,
    obs_lookahead: usize,
    obs: Vec<f32>,
}

/// Future goal rows an actor's observation may carry (as `sim_server.py`'s
/// `OBS_LOOKAHEAD_MAX`): RoboPianist's observation is `(1 + H) × 89` goal values and 151 others
/// (fingering 10, the two hands' joints 2 × 26, the piano's 88 keys and its pedal), and
/// `(1 + 14) × 89 + 151 = 1,486` fits a `PianoObs` (1,536); `H = 15` does not (1,575).
pub const OBS_LOOKAHEAD_MAX: usize = 14;

/// RoboPianist's observation values besides the goal rows.
const OBS_OTHER: usize = 10 + 2 * 26 + 88 + 1;
const _: () = assert!((1 + OBS_LOOKAHEAD_MAX) * PIANO_ROW + OBS_OTHER <= awm_ipc::PIANO_OBS_MAX);
const _: () = assert!((2 + OBS_LOOKAHEAD_MAX) * PIANO_ROW + OBS_OTHER > awm_ipc::PIANO_OBS_MAX);

impl Actor {
    /// Loads `path` and checks `D_o`, `A_p` and `awm.obs_layout` against the simulator's.
    pub fn load(path: &Path, engine: &EngineConfig, ready: &Ready) -> Result<Self, PianoError> {
        let actor = Self::open(path, engine)?;
        actor.check(path, ready)?;
        Ok(actor)
    }

    /// Loads `path` (checked against the contract), before any simulator exists: its
    /// [`Self::obs_lookahead`] says how the simulator must build the observation.
    pub fn open(path: &Path, engine: &EngineConfig) -> Result<Self, PianoError> {
        let session = load_graph(engine, GraphId::PianoActor, path)?;
        let meta = session.meta();
        let d_o = meta.dims.get("D_o").copied().unwrap_or(0) as usize;
        let a_p = meta.dims.get("A_p").copied().unwrap_or(0) as usize;
        let layout = match meta
            .raw
            .get("awm.obs_layout")
            .map(|s| serde_json::from_str::<Vec<(String, usize)>>(s))
        {
            Some(Ok(layout)) => layout,
            Some(Err(e)) => {
                return Err(PianoError::Mismatch(format!(
                    "{}: awm.obs_layout is not a list of [key, size]: {e}",
                    path.display()
                )));
            }
            None => {
                return Err(PianoError::Mismatch(format!(
                    "{}: awm.obs_layout missing",
                    path.display()
                )));
            }
        };
        let mut goal = None;
        let mut off = 0;
        for (key, n) in &layout {
            if key == "goal" {
                if *n == 0 || n % PIANO_ROW != 0 || n / PIANO_ROW - 1 > OBS_LOOKAHEAD_MAX {
                    return Err(PianoError::Mismatch(format!(
                        "{}: awm.obs_layout goal has {n} values: expected (1 + H) × {PIANO_ROW}, \
                         H at most {OBS_LOOKAHEAD_MAX}",
                        path.display()
                    )));
                }
                goal = Some((off, n / PIANO_ROW - 1));
            }
            off += n;
        }
        let Some((goal_offset, obs_lookahead)) = goal else {
            return Err(PianoError::Mismatch(format!(
                "{}: awm.obs_layout has no goal",
                path.display()
            )));
        };
        Ok(Self {
            session,
            obs_len: d_o,
            action_len: a_p,
            clipped: 0,
            layout,
            goal_offset,
            obs_lookahead,
            obs: vec![0.0; d_o],
        })
    }

    /// Future goal rows the actor reads (its layout's goal is `(1 + H) × 89`): the simulator
    /// builds the observation with this lookahead and the daemon overwrites those rows with its
    /// own lookahead source each step.
    pub fn obs_lookahead(&self) -> usize {
        self.obs_lookahead
    }

    /// Checks `D_o`, `A_p` and `awm.obs_layout` against the simulator's ready line.
    pub fn check(&self, path: &Path, ready: &Ready) -> Result<(), PianoError> {
        let (d_o, a_p) = (self.obs_len, self.action_len);
        let meta = self.session.meta();
        let mut bad = Vec::new();
        if d_o != ready.obs_len {
            bad.push(format!(
                "D_o: the graph reads {d_o}, the simulator sends {}",
                ready.obs_len
            ));
        }
        if a_p != ready.action_dim {
            bad.push(format!(
                "A_p: the graph writes {a_p}, the simulator takes {}",
                ready.action_dim
            ));
        }
        if a_p > awm_ipc::PIANO_ACTION_MAX {
            bad.push(format!("A_p {a_p} exceeds {}", awm_ipc::PIANO_ACTION_MAX));
        }
        if self.layout != ready.obs_layout {
            bad.push(format!(
                "awm.obs_layout: the graph reads {:?}, the simulator sends {:?}",
                self.layout, ready.obs_layout
            ));
        }
        match meta.raw.get("awm.action_space").map(String::as_str) {
            Some("canonical_[-1,1]") => {}
            other => bad.push(format!(
                "awm.action_space: expected \"canonical_[-1,1]\", found {other:?}"
            )),
        }
        if !bad.is_empty() {
            return Err(PianoError::Mismatch(format!(
                "{}: {}",
                path.display(),
                bad.join("; ")
            )));
        }
        Ok(())
    }

    /// Runs the actor on the simulator's observation `obs` with goal rows 1 … H replaced by
    /// `future` (the daemon's lookahead rows t+1 …, `rows × 89`; rows past `future` are zero: no
    /// lookahead) and writes the action (clipped to [-1, 1]) into `action`. No allocation.
    pub fn act_with_future(
        &mut self,
        t: u64,
        obs: &[f32],
        future: &[f32],
        action: &mut [f32],
    ) -> Result<(), PianoError> {
        let n = self.obs_len;
        let mut buf = std::mem::take(&mut self.obs);
        buf.copy_from_slice(&obs[..n]);
        let rows = &mut buf
            [self.goal_offset + PIANO_ROW..self.goal_offset + (1 + self.obs_lookahead) * PIANO_ROW];
        let m = future.len().min(rows.len());
        rows[..m].copy_from_slice(&future[..m]);
        rows[m..].fill(0.0);
        let r = self.act(t, &buf, action);
        self.obs = buf;
        r
    }

    /// Runs the actor on `obs` and writes the action (clipped to [-1, 1]) into `action`.
    pub fn act(&mut self, t: u64, obs: &[f32], action: &mut [f32]) -> Result<(), PianoError> {
        self.session
            .input_mut(0)
            .copy_from_slice(&obs[..self.obs_len]);
        self.session
            .run()
            .map_err(|source| PianoError::Graph { step: t, source })?;
        for (a, &v) in action[..self.action_len]
            .iter_mut()
            .zip(self.session.output(0))
        {
            let c = v.clamp(-1.0, 1.0);
            if c != v {
                self.clipped += 1;
            }
            *a = c;
        }
        Ok(())
    }

    /// Action values clipped to [-1, 1] so far.
    pub fn clipped(&self) -> u64 {
        self.clipped
    }
}

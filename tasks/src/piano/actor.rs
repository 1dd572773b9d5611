//! The imported actor (`--actor FILE`): a `piano_actor` graph (an imported SAC actor) run in the
//! daemon on the observation the simulator returns, checked at load against the simulator's
//! observation layout and action size ([`Actor`]).

use std::path::Path;

use awm_onnx::{EngineConfig, GraphId, GraphSession};

use super::{PianoError, Ready, load_graph};

/// A `piano_actor` graph checked against the simulator's observation layout and action size.
#[derive(Debug)]
pub struct Actor {
    session: GraphSession,
    obs_len: usize,
    pub(super) action_len: usize,
    clipped: u64,
}

impl Actor {
    /// Loads `path` and checks `D_o`, `A_p` and `awm.obs_layout` against the simulator's.
    pub fn load(path: &Path, engine: &EngineConfig, ready: &Ready) -> Result<Self, PianoError> {
        let session = load_graph(engine, GraphId::PianoActor, path)?;
        let meta = session.meta();
        let d_o = meta.dims.get("D_o").copied().unwrap_or(0) as usize;
        let a_p = meta.dims.get("A_p").copied().unwrap_or(0) as usize;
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
        match meta
            .raw
            .get("awm.obs_layout")
            .map(|s| serde_json::from_str::<Vec<(String, usize)>>(s))
        {
            Some(Ok(layout)) if layout == ready.obs_layout => {}
            Some(Ok(layout)) => bad.push(format!(
                "awm.obs_layout: the graph reads {layout:?}, the simulator sends {:?}",
                ready.obs_layout
            )),
            Some(Err(e)) => bad.push(format!("awm.obs_layout is not a list of [key, size]: {e}")),
            None => bad.push("awm.obs_layout missing".into()),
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
        Ok(Self {
            session,
            obs_len: d_o,
            action_len: a_p,
            clipped: 0,
        })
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

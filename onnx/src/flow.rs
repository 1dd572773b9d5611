//! Flow-matching integration from t = 0 (noise) to t = 1 (data) of dx/dt = v(x, t).
//!
//! Euler matches the PyTorch reference (`onnx/python/awm_models/integrate.py`) operation for
//! operation: t_k = k/steps as f32, Δt = 1/steps as f32, x ← x + Δt·v in f32.

use serde::{Deserialize, Serialize};

/// The integration scheme.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Integrator {
    /// x ← x + Δt·v(x, t): one field evaluation per step.
    #[default]
    Euler,
    /// Heun (explicit trapezoid): predictor x̃ = x + Δt·v(x, t), x ← x + Δt/2·(v(x, t) + v(x̃, t+Δt)).
    /// Two evaluations per step.
    Heun,
    /// Explicit midpoint: x ← x + Δt·v(x + Δt/2·v(x, t), t + Δt/2). Two evaluations per step.
    Midpoint,
}

impl Integrator {
    /// Field evaluations per step.
    pub const fn evals_per_step(self) -> u32 {
        match self {
            Integrator::Euler => 1,
            Integrator::Heun | Integrator::Midpoint => 2,
        }
    }
}

/// Scratch for [`integrate`], sized once for a state of `n` values.
#[derive(Debug, Clone)]
pub struct FlowScratch {
    v1: Vec<f32>,
    v2: Vec<f32>,
    xt: Vec<f32>,
}

impl FlowScratch {
    /// Scratch for states of `n` values.
    pub fn new(n: usize) -> Self {
        Self {
            v1: vec![0.0; n],
            v2: vec![0.0; n],
            xt: vec![0.0; n],
        }
    }
}

/// Integrates `x` in place from t = 0 to t = 1 in `steps` steps. `field(t, x, v_out, eval)` writes
/// v(x, t) into `v_out`; `eval` counts field evaluations from 0. The first error stops the
/// integration and is returned; `x` is then partly updated and must not be used. Allocates nothing.
pub fn integrate<E>(
    scheme: Integrator,
    steps: u32,
    x: &mut [f32],
    scratch: &mut FlowScratch,
    mut field: impl FnMut(f32, &[f32], &mut [f32], u32) -> Result<(), E>,
) -> Result<(), E> {
    let n = x.len();
    let (v1, v2, xt) = (
        &mut scratch.v1[..n],
        &mut scratch.v2[..n],
        &mut scratch.xt[..n],
    );
    let steps = steps.max(1);
    let dt = 1.0 / steps as f64;
    let mut eval = 0;
    for k in 0..steps {
        // t from the step index, so rounding does not accumulate.
        let t = (k as f64 / steps as f64) as f32;
        let dtf = dt as f32;
        match scheme {
            Integrator::Euler => {
                field(t, x, v1, eval)?;
                eval += 1;
                for (xi, vi) in x.iter_mut().zip(v1.iter()) {
                    *xi += dtf * vi;
                }
            }
            Integrator::Heun => {
                field(t, x, v1, eval)?;
                for ((p, xi), vi) in xt.iter_mut().zip(x.iter()).zip(v1.iter()) {
                    *p = xi + dtf * vi;
                }
                let t1 = ((k + 1) as f64 / steps as f64) as f32;
                field(t1, xt, v2, eval + 1)?;
                eval += 2;
                for ((xi, a), b) in x.iter_mut().zip(v1.iter()).zip(v2.iter()) {
                    *xi += 0.5 * dtf * (a + b);
                }
            }
            Integrator::Midpoint => {
                field(t, x, v1, eval)?;
                for ((p, xi), vi) in xt.iter_mut().zip(x.iter()).zip(v1.iter()) {
                    *p = xi + 0.5 * dtf * vi;
                }
                let tm = ((k as f64 + 0.5) / steps as f64) as f32;
                field(tm, xt, v2, eval + 1)?;
                eval += 2;
                for (xi, b) in x.iter_mut().zip(v2.iter()) {
                    *xi += dtf * b;
                }
            }
        }
    }
    Ok(())
}

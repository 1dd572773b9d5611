//! Named scenes: `default` (the original scene, exactly `SceneConfig::default()`), `shapes`,
//! `flow` and `hard` (every variant, the one-press rule). `awm eval water --scene NAME` picks one.

use crate::config::{Range, SceneConfig};
use crate::error::{WaterError, param};
use crate::variants::{FlowKind, ShapeKind, SuccessRule};

/// A named scene configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenePreset {
    /// The name (`default`, `shapes`, `flow`, `hard`).
    pub name: &'static str,
    /// One line: what is drawn per episode, with the ranges.
    pub summary: &'static str,
    /// The configuration.
    pub config: SceneConfig,
}

const ALL_SHAPES: [ShapeKind; 3] = [ShapeKind::Cylinder, ShapeKind::Shouldered, ShapeKind::Flask];
const CHANGING_FLOWS: [FlowKind; 3] = [FlowKind::Head, FlowKind::Pulsing, FlowKind::Step];

fn shapes() -> SceneConfig {
    let mut c = SceneConfig::default();
    c.bottle.shapes = ALL_SHAPES.to_vec();
    c
}

fn flow() -> SceneConfig {
    let mut c = SceneConfig::default();
    c.flow.laws = CHANGING_FLOWS.to_vec();
    c
}

fn hard() -> SceneConfig {
    let mut c = SceneConfig::default();
    c.bottle.shapes = ALL_SHAPES.to_vec();
    c.flow.laws = CHANGING_FLOWS.to_vec();
    c.success_rule = SuccessRule::OnePress;
    c.success_level = Range::new(0.90, 0.98);
    c
}

/// Every preset, `default` first.
pub fn scene_presets() -> Vec<ScenePreset> {
    vec![
        ScenePreset {
            name: "default",
            summary: "the original scene: a cylinder (H 0.16-0.24 m, r 28-36 mm), constant flow \
                      (full fill 2.5-10 s), success when the water stops in [0.90, 1.00], \
                      top-ups allowed",
            config: SceneConfig::default(),
        },
        ScenePreset {
            name: "shapes",
            summary: "bottle drawn from cylinder / shouldered (shoulder from 0.55-0.70 H, neck \
                      from 0.80-0.88 H) / flask (cone to a neck from 0.72-0.85 H), neck radius \
                      0.35-0.50 r; constant flow; window rule [0.90, 1.00]",
            config: shapes(),
        },
        ScenePreset {
            name: "flow",
            summary: "cylinder; flow drawn from head (q0 sqrt(head), head drop 0.3-0.7 per \
                      bottle) / pulsing (depth 0.4-0.7, 0.6-1.2 Hz) / step (x0.4-2.5 at \
                      1-8 s after the first flow); window rule [0.90, 1.00]",
            config: flow(),
        },
        ScenePreset {
            name: "hard",
            summary: "every shape (cylinder / shouldered / flask) and every changing flow (head \
                      / pulsing / step) drawn per episode, as in `shapes` and `flow`; one press \
                      only, success when the water stops in [0.90, 0.98]",
            config: hard(),
        },
    ]
}

/// The preset called `name`; the error lists the valid names.
pub fn scene_preset(name: &str) -> Result<ScenePreset, WaterError> {
    let all = scene_presets();
    let names: Vec<&str> = all.iter().map(|p| p.name).collect();
    all.into_iter().find(|p| p.name == name).ok_or_else(|| {
        param(
            "scene",
            format!("unknown scene `{name}`; valid: {}", names.join(", ")),
        )
    })
}

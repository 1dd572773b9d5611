//! Tiny conforming graphs built in the test with `awm_onnx::proto::build`.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use awm_onnx::proto::Dim;
use awm_onnx::proto::build::{Attr, Graph, fixed};

pub const F32: i32 = 1;
pub const T_IN: i64 = 8;
pub const M: i64 = 4;
pub const L_IN: i64 = 4;
pub const C: i64 = 8;
pub const T_OUT: i64 = 16;
pub const L_OUT: i64 = 8;
pub const C_F: i64 = 8;
pub const D_IMG: i64 = 3;
pub const D_OBS: i64 = 2 * C + D_IMG;
pub const H: i64 = 16;
pub const A: i64 = 6;

pub fn dims_json() -> String {
    format!(
        r#"{{"T_in": {T_IN}, "T_out": {T_OUT}, "M": {M}, "L_in": {L_IN}, "L_out": {L_OUT}, "C": {C}, "C_f": {C_F}, "D_img": {D_IMG}, "D_obs": {D_OBS}, "H": {H}, "A": {A}}}"#
    )
}

/// Common metadata plus the graph-specific keys.
pub fn meta(g: &mut Graph, name: &str) {
    g.meta("awm.contract_version", "1")
        .meta("awm.graph", name)
        .meta("awm.model_config", "test")
        .meta("awm.trained", "false")
        .meta("awm.dims", &dims_json());
    match name {
        "audio_encoder" | "audio_decoder" => {
            g.meta("awm.fbank", r#"{"num_mel_bins": 4}"#)
                .meta("awm.normalisation", "min_max_[-1,1]");
        }
        "world_model_field" => {
            g.meta("awm.default_steps", "4");
        }
        "image_encoder" => {
            g.meta(
                "awm.image_norm",
                r#"{"mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]}"#,
            );
        }
        "policy_field" => {
            g.meta("awm.default_steps", "4")
                .meta("awm.action_frame", "tool")
                .meta("awm.action_units", "m/s,rad/s");
        }
        _ => {}
    }
}

pub fn audio_encoder() -> Graph {
    let mut g = Graph::new(13);
    g.input("spec", F32, &fixed(&[1, 1, T_IN, M]))
        .output("latents", F32, &fixed(&[1, L_IN, C]))
        .init_i64("shape", &[3], &[1, L_IN, C])
        .init_f32("half", &[1], &[0.5])
        .node("Reshape", &["spec", "shape"], &["r"], &[])
        .node("Mul", &["r", "half"], &["latents"], &[]);
    meta(&mut g, "audio_encoder");
    g
}

pub fn world_model_field() -> Graph {
    let mut g = Graph::new(13);
    g.input("x_t", F32, &fixed(&[1, L_OUT, C]))
        .input("t", F32, &fixed(&[1]))
        .input("context", F32, &fixed(&[1, L_IN, C]))
        .input("frame_cond", F32, &fixed(&[1, L_OUT, C_F]))
        .output("velocity", F32, &fixed(&[1, L_OUT, C]))
        .node("Sub", &["frame_cond", "x_t"], &["a"], &[])
        .node("Add", &["a", "t"], &["b"], &[])
        .node(
            "ReduceMean",
            &["context"],
            &["m"],
            &[("axes", Attr::Ints(vec![1])), ("keepdims", Attr::Int(1))],
        )
        .node("Add", &["b", "m"], &["velocity"], &[]);
    meta(&mut g, "world_model_field");
    g
}

pub fn audio_decoder() -> Graph {
    let mut g = Graph::new(13);
    g.input("latents", F32, &fixed(&[1, L_OUT, C]))
        .output("spec", F32, &fixed(&[1, 1, T_OUT, M]))
        .init_i64("shape", &[4], &[1, 1, T_OUT, M])
        .node("Reshape", &["latents", "shape"], &["r"], &[])
        .node("Tanh", &["r"], &["spec"], &[]);
    meta(&mut g, "audio_decoder");
    g
}

/// features = GlobalAveragePool(image), or Log of it when `log` (NaN for negative images).
pub fn image_encoder(log: bool) -> Graph {
    let mut g = Graph::new(13);
    g.input("image", F32, &fixed(&[1, 3, 224, 224]))
        .output("features", F32, &fixed(&[1, D_IMG]))
        .node("GlobalAveragePool", &["image"], &["p"], &[]);
    if log {
        g.node("Flatten", &["p"], &["f"], &[("axis", Attr::Int(1))])
            .node("Log", &["f"], &["features"], &[]);
    } else {
        g.node("Flatten", &["p"], &["features"], &[("axis", Attr::Int(1))]);
    }
    meta(&mut g, "image_encoder");
    g
}

/// An image encoder using `Det`, which tract does not implement (ONNX Runtime does).
pub fn image_encoder_det() -> Graph {
    let mut g = Graph::new(13);
    g.input("image", F32, &fixed(&[1, 3, 224, 224]))
        .output("features", F32, &fixed(&[1, D_IMG]))
        .node("Det", &["image"], &["features"], &[]);
    meta(&mut g, "image_encoder");
    g
}

pub fn policy_obs() -> Graph {
    policy_obs_graph(false)
}

/// [`policy_obs`] with the contract's optional `tool_position` [1, 3] input: the image part of
/// `obs_cond` is `image_features + Σ tool_position`.
pub fn policy_obs_tool() -> Graph {
    policy_obs_graph(true)
}

/// `obs_cond = [mean current | mean future | image features (+ Σ tool_position)]`.
fn policy_obs_graph(tool: bool) -> Graph {
    let mut g = Graph::new(13);
    let rm = || vec![("axes", Attr::Ints(vec![1])), ("keepdims", Attr::Int(0))];
    g.input("current_latents", F32, &fixed(&[1, L_IN, C]))
        .input("future_latents", F32, &fixed(&[1, L_OUT, C]))
        .input("image_features", F32, &fixed(&[1, D_IMG]));
    let img = if tool {
        g.input("tool_position", F32, &fixed(&[1, 3]))
            .init_i64("sum_axes", &[1], &[1])
            .node(
                "ReduceSum",
                &["tool_position", "sum_axes"],
                &["ts"],
                &[("keepdims", Attr::Int(1))],
            )
            .node("Add", &["image_features", "ts"], &["img"], &[]);
        "img"
    } else {
        "image_features"
    };
    g.output("obs_cond", F32, &fixed(&[1, D_OBS]))
        .node("ReduceMean", &["current_latents"], &["a"], &rm())
        .node("ReduceMean", &["future_latents"], &["b"], &rm())
        .node(
            "Concat",
            &["a", "b", img],
            &["obs_cond"],
            &[("axis", Attr::Int(1))],
        );
    meta(&mut g, "policy_obs");
    g
}

/// v = mean(obs_cond) - x_t + t.
pub fn policy_field() -> Graph {
    let mut g = Graph::new(13);
    g.input("obs_cond", F32, &fixed(&[1, D_OBS]))
        .input("x_t", F32, &fixed(&[1, H, A]))
        .input("t", F32, &fixed(&[1]))
        .output("velocity", F32, &fixed(&[1, H, A]))
        .node(
            "ReduceMean",
            &["obs_cond"],
            &["m"],
            &[("axes", Attr::Ints(vec![1])), ("keepdims", Attr::Int(1))],
        )
        .node("Sub", &["m", "x_t"], &["a"], &[])
        .node("Add", &["a", "t"], &["velocity"], &[]);
    meta(&mut g, "policy_field");
    g
}

/// A policy field graph whose velocity ignores the observation: its inputs and output, and
/// `z` = 0·mean(obs_cond) (shape [1, 1]) for the caller's nodes to add, so that every input is
/// used. The caller writes `velocity` and adds the metadata ([`policy_field_from`]).
fn policy_field_obs_unused() -> Graph {
    let mut g = Graph::new(13);
    g.input("obs_cond", F32, &fixed(&[1, D_OBS]))
        .input("x_t", F32, &fixed(&[1, H, A]))
        .input("t", F32, &fixed(&[1]))
        .output("velocity", F32, &fixed(&[1, H, A]))
        .init_f32("zero", &[1], &[0.0])
        .node(
            "ReduceMean",
            &["obs_cond"],
            &["m"],
            &[("axes", Attr::Ints(vec![1])), ("keepdims", Attr::Int(1))],
        )
        .node("Mul", &["m", "zero"], &["z"], &[]);
    g
}

fn policy_field_from(mut g: Graph) -> Graph {
    meta(&mut g, "policy_field");
    g
}

/// The analytic field v = x + t (+ 0·mean(obs_cond)), exact solution x(1) = (x0 + 1)e − 2.
pub fn policy_field_analytic() -> Graph {
    let mut g = policy_field_obs_unused();
    g.node("Add", &["x_t", "t"], &["a"], &[])
        .node("Add", &["a", "z"], &["velocity"], &[]);
    policy_field_from(g)
}

/// A field that couples every entry of the chunk: v = mean(x_t) over all steps and axes
/// (+ 0·mean(obs_cond)).
pub fn policy_field_mean() -> Graph {
    let mut g = policy_field_obs_unused();
    g.node(
        "ReduceMean",
        &["x_t"],
        &["mx"],
        &[("axes", Attr::Ints(vec![1, 2])), ("keepdims", Attr::Int(1))],
    )
    .node("Mul", &["x_t", "zero"], &["zx"], &[])
    .node("Add", &["mx", "zx"], &["a"], &[])
    .node("Add", &["a", "z"], &["velocity"], &[]);
    policy_field_from(g)
}

pub fn write(dir: &Path, name: &str, g: &Graph) -> PathBuf {
    let p = dir.join(format!("{name}.onnx"));
    std::fs::write(&p, g.to_bytes()).unwrap();
    // The folder is a bundle: its manifest lists every graph written so far (the pipeline
    // refuses a bundle without one).
    awm_onnx::Manifest::seal(dir).unwrap();
    p
}

/// Writes the six tiny graphs into `dir` (image encoder with `Log` when `log_image`).
pub fn write_all(dir: &Path, log_image: bool) {
    write(dir, "audio_encoder", &audio_encoder());
    write(dir, "world_model_field", &world_model_field());
    write(dir, "audio_decoder", &audio_decoder());
    write(dir, "image_encoder", &image_encoder(log_image));
    write(dir, "policy_obs", &policy_obs());
    write(dir, "policy_field", &policy_field());
}

/// Shape with a symbolic dim, for contract tests.
pub fn sym(s: &str) -> Dim {
    Dim::Symbolic(s.to_string())
}

/// An image encoder that adds the sum of an empty slice of its features (0 + x = x): a graph
/// tract 0.23.10's analysis divides by zero on (a ReduceSum over an axis of size 0).
pub fn image_encoder_empty_sum() -> Graph {
    let mut g = Graph::new(13);
    g.input("image", F32, &fixed(&[1, 3, 224, 224]))
        .output("features", F32, &fixed(&[1, D_IMG]))
        .init_i64("one", &[1], &[1])
        .node("GlobalAveragePool", &["image"], &["p"], &[])
        .node("Flatten", &["p"], &["f"], &[("axis", Attr::Int(1))])
        .node("Slice", &["f", "one", "one", "one"], &["empty"], &[])
        .node(
            "ReduceSum",
            &["empty", "one"],
            &["z"],
            &[("keepdims", Attr::Int(1))],
        )
        .node("Add", &["f", "z"], &["features"], &[]);
    meta(&mut g, "image_encoder");
    g
}

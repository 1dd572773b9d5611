//! The graph contract (`onnx/contract.json`, embedded) and the check every graph passes at load.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use crate::error::OnnxError;
use crate::proto::{self, Dim, ModelInfo};

/// The contract JSON compiled into the binary.
pub const CONTRACT_JSON: &str = include_str!("../contract.json");

/// One side (input or output) of a graph in the contract.
#[derive(Debug, Clone, Deserialize)]
pub struct TensorSpec {
    /// Tensor name.
    pub name: String,
    /// Element type name (`float32`).
    pub dtype: String,
    /// Dimensions: numbers or symbolic names resolved from `awm.dims`.
    pub shape: Vec<DimSpec>,
    /// An input a graph may declare or not (`"optional": true`; e.g. `policy_obs`'s
    /// `tool_position`). Declared, it is checked like any other; absent, it is not resolved and
    /// the caller must not feed it.
    #[serde(default)]
    pub optional: bool,
}

/// A contract dimension.
#[derive(Debug, Clone, Deserialize, PartialEq, Eq)]
#[serde(untagged)]
pub enum DimSpec {
    /// A fixed size.
    Fixed(i64),
    /// A symbol of `dims`.
    Symbol(String),
}

/// One graph of the contract.
#[derive(Debug, Clone, Deserialize)]
pub struct GraphSpec {
    /// Inputs, in order.
    pub inputs: Vec<TensorSpec>,
    /// Outputs, in order.
    pub outputs: Vec<TensorSpec>,
    /// Metadata keys required for this graph beyond `metadata_required`.
    #[serde(default)]
    pub metadata: Vec<String>,
}

/// The parsed contract.
#[derive(Debug, Clone, Deserialize)]
pub struct Contract {
    /// Must equal each graph's `awm.contract_version`.
    pub contract_version: i64,
    /// Symbolic dimension names (with their documentation).
    pub dims: BTreeMap<String, String>,
    /// Metadata keys every graph must carry.
    pub metadata_required: Vec<String>,
    /// The graphs by name.
    pub graphs: BTreeMap<String, GraphSpec>,
    /// The graphs of each task profile (`water`: the six audio graphs in tick order; `piano`).
    #[serde(default)]
    pub profiles: BTreeMap<String, Vec<String>>,
}

/// How the world model's `frame_cond` is made from the latest action chunk (`awm.frame_cond`'s
/// `"mode"`, onnx/CONTRACT.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FrameCondMode {
    /// Token `k` = the chunk's planned velocity at `t_now + (k + 0.5)·token` (zeros past its
    /// horizon): the world model is told what the robot is about to do.
    #[default]
    Plan,
    /// Every token = the chunk's velocity at `t_now`, held: the world model predicts what will
    /// be heard if the robot keeps doing what it does now.
    Hold,
}

/// `awm.image_norm`: applied as `(x/255 - mean)/std` per channel.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct ImageNorm {
    /// Per-channel mean (R, G, B).
    pub mean: [f32; 3],
    /// Per-channel standard deviation (R, G, B).
    pub std: [f32; 3],
}

/// What a checked graph declares: its metadata parsed and its tensor shapes resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphMeta {
    /// Contract graph name.
    pub graph: String,
    /// `awm.model_config`.
    pub model_config: String,
    /// `awm.trained`.
    pub trained: bool,
    /// `awm.dims`.
    pub dims: BTreeMap<String, i64>,
    /// `awm.fbank` (JSON), audio graphs.
    pub fbank: Option<serde_json::Value>,
    /// `awm.normalisation`, audio graphs.
    pub normalisation: Option<String>,
    /// `awm.default_steps`, vector-field graphs.
    pub default_steps: Option<u32>,
    /// `awm.action_frame`, policy graphs.
    pub action_frame: Option<String>,
    /// `awm.action_units`, policy graphs.
    pub action_units: Option<String>,
    /// `awm.image_norm`, image encoder.
    pub image_norm: Option<ImageNorm>,
    /// The `"mode"` of `awm.frame_cond` (world model; [`FrameCondMode::Plan`] when absent).
    pub frame_cond: FrameCondMode,
    /// Every metadata entry as found.
    pub raw: BTreeMap<String, String>,
    /// Input names and resolved shapes, contract order.
    pub inputs: Vec<(String, Vec<usize>)>,
    /// Output names and resolved shapes, contract order.
    pub outputs: Vec<(String, Vec<usize>)>,
}

impl Contract {
    /// The contract embedded in this build.
    pub fn embedded() -> Result<Contract, OnnxError> {
        Contract::from_json(CONTRACT_JSON, "embedded onnx/contract.json")
    }

    /// Parses a contract JSON text.
    pub fn from_json(text: &str, what: &str) -> Result<Contract, OnnxError> {
        let c: Contract = serde_json::from_str(text).map_err(|e| OnnxError::Contract {
            what: what.to_string(),
            why: e.to_string(),
        })?;
        for (g, spec) in &c.graphs {
            for t in spec.inputs.iter().chain(&spec.outputs) {
                if proto::elem_type_code(&t.dtype).is_none() {
                    return Err(OnnxError::Contract {
                        what: what.to_string(),
                        why: format!("graph {g} tensor {}: unknown dtype {:?}", t.name, t.dtype),
                    });
                }
                for d in &t.shape {
                    if let DimSpec::Symbol(s) = d
                        && !c.dims.contains_key(s)
                    {
                        return Err(OnnxError::Contract {
                            what: what.to_string(),
                            why: format!("graph {g} tensor {}: dim {s:?} is not in 'dims'", t.name),
                        });
                    }
                }
            }
        }
        Ok(c)
    }

    /// The spec of graph `name`.
    pub fn graph(&self, name: &str) -> Option<&GraphSpec> {
        self.graphs.get(name)
    }

    /// Reads `path`, parses the ONNX protobuf and checks it as graph `graph`.
    pub fn check_file(&self, graph: &str, path: &Path) -> Result<(GraphMeta, Vec<u8>), OnnxError> {
        let bytes = std::fs::read(path).map_err(|e| OnnxError::Io {
            graph: graph.to_string(),
            path: path.display().to_string(),
            why: e.to_string(),
        })?;
        let info = proto::parse_model(&bytes).map_err(|why| OnnxError::Corrupt {
            graph: graph.to_string(),
            path: path.display().to_string(),
            why,
        })?;
        let meta = self.check(graph, &info, &path.display().to_string())?;
        Ok((meta, bytes))
    }

    /// Checks a parsed model as graph `graph`; on mismatch the error lists every problem.
    pub fn check(&self, graph: &str, info: &ModelInfo, path: &str) -> Result<GraphMeta, OnnxError> {
        let spec = self
            .graphs
            .get(graph)
            .ok_or_else(|| OnnxError::ContractMismatch {
                graph: graph.to_string(),
                path: path.to_string(),
                mismatches: vec![format!(
                    "graph name: expected one of {:?}, found {graph:?}",
                    self.graphs.keys().collect::<Vec<_>>()
                )],
            })?;
        let mut bad = Vec::new();
        let md = &info.metadata;
        for k in self.metadata_required.iter().chain(&spec.metadata) {
            if !md.contains_key(k) {
                bad.push(format!("metadata {k}: expected present, found missing"));
            }
        }
        if let Some(v) = md.get("awm.contract_version")
            && v.trim().parse::<i64>().ok() != Some(self.contract_version)
        {
            bad.push(format!(
                "metadata awm.contract_version: expected {}, found {v:?}",
                self.contract_version
            ));
        }
        if let Some(v) = md.get("awm.graph")
            && v != graph
        {
            bad.push(format!(
                "metadata awm.graph: expected {graph:?}, found {v:?}"
            ));
        }
        let trained = match md.get("awm.trained").map(String::as_str) {
            Some("true") => true,
            Some("false") | None => false,
            Some(v) => {
                bad.push(format!(
                    "metadata awm.trained: expected \"true\" or \"false\", found {v:?}"
                ));
                false
            }
        };
        let mut dims = BTreeMap::new();
        if let Some(v) = md.get("awm.dims") {
            match serde_json::from_str::<BTreeMap<String, serde_json::Value>>(v) {
                Ok(m) => {
                    for (k, val) in m {
                        match val.as_i64() {
                            Some(i) if i > 0 => {
                                dims.insert(k, i);
                            }
                            _ => bad.push(format!(
                                "metadata awm.dims[{k}]: expected a positive integer, found {val}"
                            )),
                        }
                    }
                }
                Err(e) => bad.push(format!(
                    "metadata awm.dims: expected a JSON object of integers, found {v:?} ({e})"
                )),
            }
        }
        let fbank = md.get("awm.fbank").and_then(|v| {
            serde_json::from_str::<serde_json::Value>(v)
                .map_err(|e| {
                    bad.push(format!(
                        "metadata awm.fbank: expected JSON, found {v:?} ({e})"
                    ))
                })
                .ok()
        });
        let default_steps =
            md.get("awm.default_steps")
                .and_then(|v| match v.trim().parse::<u32>() {
                    Ok(n) if n >= 1 => Some(n),
                    _ => {
                        bad.push(format!(
                            "metadata awm.default_steps: expected an integer >= 1, found {v:?}"
                        ));
                        None
                    }
                });
        let image_norm = md.get("awm.image_norm").and_then(|v| {
            match serde_json::from_str::<ImageNorm>(v) {
                Ok(n) if n.std.iter().all(|s| *s > 0.0) => Some(n),
                Ok(_) => {
                    bad.push(format!("metadata awm.image_norm: expected std > 0, found {v:?}"));
                    None
                }
                Err(e) => {
                    bad.push(format!(
                        "metadata awm.image_norm: expected {{\"mean\": [r,g,b], \"std\": [r,g,b]}}, found {v:?} ({e})"
                    ));
                    None
                }
            }
        });

        let frame_cond = match md.get("awm.frame_cond") {
            None => FrameCondMode::Plan,
            Some(v) => match serde_json::from_str::<serde_json::Value>(v) {
                Ok(doc) => match doc.get("mode") {
                    None => FrameCondMode::Plan,
                    Some(m) if m == "plan" => FrameCondMode::Plan,
                    Some(m) if m == "hold" => FrameCondMode::Hold,
                    Some(m) => {
                        bad.push(format!(
                            "metadata awm.frame_cond: expected \"mode\" \"plan\" or \"hold\", found {m}"
                        ));
                        FrameCondMode::Plan
                    }
                },
                Err(e) => {
                    bad.push(format!(
                        "metadata awm.frame_cond: expected JSON, found {v:?} ({e})"
                    ));
                    FrameCondMode::Plan
                }
            },
        };

        let inputs = check_side("input", &spec.inputs, &info.inputs, &dims, &mut bad);
        let outputs = check_side("output", &spec.outputs, &info.outputs, &dims, &mut bad);

        if !bad.is_empty() {
            return Err(OnnxError::ContractMismatch {
                graph: graph.to_string(),
                path: path.to_string(),
                mismatches: bad,
            });
        }
        Ok(GraphMeta {
            graph: graph.to_string(),
            model_config: md.get("awm.model_config").cloned().unwrap_or_default(),
            trained,
            dims,
            fbank,
            normalisation: md.get("awm.normalisation").cloned(),
            default_steps,
            action_frame: md.get("awm.action_frame").cloned(),
            action_units: md.get("awm.action_units").cloned(),
            image_norm,
            frame_cond,
            raw: md.clone(),
            inputs,
            outputs,
        })
    }
}

fn fmt_shape(s: &[Dim]) -> String {
    let v: Vec<String> = s.iter().map(ToString::to_string).collect();
    format!("[{}]", v.join(", "))
}

fn check_side(
    side: &str,
    expected: &[TensorSpec],
    found: &[proto::ValueInfo],
    dims: &BTreeMap<String, i64>,
    bad: &mut Vec<String>,
) -> Vec<(String, Vec<usize>)> {
    let mut resolved = Vec::new();
    for e in expected {
        let mut shape = Vec::new();
        let mut exp_txt = Vec::new();
        for d in &e.shape {
            match d {
                DimSpec::Fixed(v) => {
                    shape.push(*v);
                    exp_txt.push(v.to_string());
                }
                DimSpec::Symbol(s) => match dims.get(s) {
                    Some(v) => {
                        shape.push(*v);
                        exp_txt.push(format!("{v} ({s})"));
                    }
                    None => {
                        bad.push(format!(
                            "{side} {}: dim {s}: expected in metadata awm.dims, found missing",
                            e.name
                        ));
                        shape.push(-1);
                        exp_txt.push(format!("? ({s})"));
                    }
                },
            }
        }
        let exp_txt = format!("[{}]", exp_txt.join(", "));
        if e.optional && !found.iter().any(|f| f.name == e.name) {
            continue;
        }
        resolved.push((
            e.name.clone(),
            shape.iter().map(|&v| v.max(0) as usize).collect(),
        ));
        let Some(f) = found.iter().find(|f| f.name == e.name) else {
            let names: Vec<&str> = found.iter().map(|f| f.name.as_str()).collect();
            bad.push(format!(
                "{side} {}: expected present ({} {exp_txt}), found missing (the graph's {side}s are {names:?})",
                e.name, e.dtype
            ));
            continue;
        };
        let code = proto::elem_type_code(&e.dtype).unwrap_or(0);
        if f.elem_type != code {
            bad.push(format!(
                "{side} {}: dtype: expected {}, found {}",
                e.name,
                e.dtype,
                proto::elem_type_name(f.elem_type)
            ));
        }
        match &f.shape {
            None => bad.push(format!(
                "{side} {}: shape: expected {exp_txt}, found no shape",
                e.name
            )),
            Some(fs) => {
                let ok = fs.len() == e.shape.len()
                    && fs
                        .iter()
                        .zip(&e.shape)
                        .zip(&shape)
                        .all(|((fd, ed), &v)| match fd {
                            Dim::Fixed(x) => *x == v,
                            Dim::Symbolic(s) => matches!(ed, DimSpec::Symbol(es) if es == s),
                            Dim::Unknown => false,
                        });
                if !ok {
                    bad.push(format!(
                        "{side} {}: shape: expected {exp_txt}, found {}",
                        e.name,
                        fmt_shape(fs)
                    ));
                }
            }
        }
    }
    for f in found {
        if !expected.iter().any(|e| e.name == f.name) {
            let names: Vec<&str> = expected.iter().map(|e| e.name.as_str()).collect();
            bad.push(format!(
                "{side} {}: expected absent (the contract's {side}s are {names:?}), found present",
                f.name
            ));
        }
    }
    resolved
}

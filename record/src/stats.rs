//! `meta/stats.json`: per feature and per value `min`, `max`, `mean`, `std` and `count`, as
//! LeRobot's compute_stats gives them (images per channel in [0, 1], shaped `[3][1][1]`). Kept
//! exactly by merging each finished episode's sums into the dataset's (LeRobot's aggregation:
//! count-weighted mean, pooled variance). LeRobot's optional quantiles are not written.

use std::collections::BTreeMap;
use std::path::Path;

use serde_json::{Value, json};

use crate::error::{RecordError, Result};

/// Running sums of one feature's values.
#[derive(Debug, Clone, PartialEq)]
pub struct Acc {
    /// Values counted (per component).
    pub count: u64,
    /// Minimum per component.
    pub min: Vec<f64>,
    /// Maximum per component.
    pub max: Vec<f64>,
    /// Mean per component.
    pub mean: Vec<f64>,
    /// Sum of squared deviations from the mean per component (Welford's M2).
    pub m2: Vec<f64>,
    /// Whether this is an image's per-channel statistic (`[3][1][1]` in the JSON).
    pub image: bool,
}

impl Acc {
    /// No values yet, `dim` components.
    pub fn new(dim: usize, image: bool) -> Self {
        Self {
            count: 0,
            min: vec![f64::INFINITY; dim],
            max: vec![f64::NEG_INFINITY; dim],
            mean: vec![0.0; dim],
            m2: vec![0.0; dim],
            image,
        }
    }

    /// Adds one sample of all components.
    pub fn push(&mut self, v: &[f64]) {
        self.count += 1;
        let n = self.count as f64;
        for (i, &x) in v.iter().enumerate().take(self.mean.len()) {
            self.min[i] = self.min[i].min(x);
            self.max[i] = self.max[i].max(x);
            let d = x - self.mean[i];
            self.mean[i] += d / n;
            self.m2[i] += d * (x - self.mean[i]);
        }
    }

    /// Merges `other` into `self` (Chan et al.'s pairwise update).
    pub fn merge(&mut self, other: &Acc) {
        if other.count == 0 {
            return;
        }
        if self.count == 0 {
            *self = other.clone();
            return;
        }
        let (na, nb) = (self.count as f64, other.count as f64);
        let n = na + nb;
        for i in 0..self.mean.len().min(other.mean.len()) {
            let d = other.mean[i] - self.mean[i];
            self.mean[i] += d * nb / n;
            self.m2[i] += other.m2[i] + d * d * na * nb / n;
            self.min[i] = self.min[i].min(other.min[i]);
            self.max[i] = self.max[i].max(other.max[i]);
        }
        self.count += other.count;
    }

    fn to_json(&self) -> Value {
        let std: Vec<f64> = self
            .m2
            .iter()
            .map(|m| {
                if self.count > 0 {
                    (m / self.count as f64).sqrt()
                } else {
                    0.0
                }
            })
            .collect();
        let shape = |v: &[f64]| -> Value {
            if self.image {
                Value::Array(v.iter().map(|x| json!([[x]])).collect())
            } else {
                json!(v)
            }
        };
        json!({
            "min": shape(&self.min),
            "max": shape(&self.max),
            "mean": shape(&self.mean),
            "std": shape(&std),
            "count": [self.count],
        })
    }

    fn from_json(path: &Path, name: &str, v: &Value) -> Result<Self> {
        let bad = |what: &str| {
            RecordError::field(path, format!("{name}.{what}"), "missing or not numbers")
        };
        let flat = |key: &str| -> Result<Vec<f64>> {
            fn walk(v: &Value, out: &mut Vec<f64>) -> bool {
                match v {
                    Value::Number(n) => n.as_f64().map(|x| out.push(x)).is_some(),
                    Value::Array(a) => a.iter().all(|x| walk(x, out)),
                    _ => false,
                }
            }
            let mut out = Vec::new();
            if v.get(key).is_some_and(|x| walk(x, &mut out)) {
                Ok(out)
            } else {
                Err(bad(key))
            }
        };
        let image = v
            .get("mean")
            .and_then(|m| m.get(0))
            .is_some_and(Value::is_array);
        let count = flat("count")?
            .first()
            .copied()
            .ok_or_else(|| bad("count"))? as u64;
        let std = flat("std")?;
        Ok(Self {
            count,
            min: flat("min")?,
            max: flat("max")?,
            mean: flat("mean")?,
            m2: std.iter().map(|s| s * s * count as f64).collect(),
            image,
        })
    }
}

/// All features' accumulators.
pub type Stats = BTreeMap<String, Acc>;

/// Reads `stats.json` (an absent file is no stats yet).
pub fn load(path: &Path) -> Result<Stats> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Stats::new()),
        Err(e) => return Err(RecordError::io(path, "read", e)),
    };
    let v: Value = serde_json::from_str(&text).map_err(|e| RecordError::Json {
        path: path.to_path_buf(),
        source: e,
    })?;
    let obj = v
        .as_object()
        .ok_or_else(|| RecordError::field(path, "(top level)", "not an object"))?;
    obj.iter()
        .map(|(k, s)| Ok((k.clone(), Acc::from_json(path, k, s)?)))
        .collect()
}

/// The JSON text of `stats`.
pub fn to_json(stats: &Stats) -> String {
    let m: serde_json::Map<String, Value> = stats
        .iter()
        .map(|(k, a)| (k.clone(), a.to_json()))
        .collect();
    serde_json::to_string_pretty(&Value::Object(m)).unwrap_or_default()
}

//! A bundle's `manifest.json`: what the export wrote about each graph, and the integrity check
//! that every graph loaded is byte for byte the one the manifest describes (its SHA-256).
//!
//! A bundle is a folder of graphs plus `manifest.json` (written by `onnx/python/export.py`,
//! `train_water.py`, `train_midi.py`, `fault_models.py`, or [`Manifest::seal`]). With
//! [`Integrity::Manifest`] (the default) a missing, unreadable or invalid manifest refuses the
//! bundle, and so does a graph that the manifest does not list or whose SHA-256 differs: a model
//! that was not exported as this bundle never drives the arm. [`Integrity::Unchecked`] is the
//! development opt-out; its users log that they took it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{GraphId, OnnxError};

/// The manifest's file name inside a bundle folder.
pub const MANIFEST_FILE: &str = "manifest.json";

/// Whether graphs are checked against their bundle's manifest when loaded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Integrity {
    /// The bundle's `manifest.json` must exist and list every graph loaded with its SHA-256;
    /// any difference refuses the load.
    #[default]
    Manifest,
    /// No check (development only: whoever loads with it says so in its log).
    Unchecked,
}

/// One graph's entry.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ManifestGraph {
    /// File name inside the bundle.
    pub file: String,
    /// SHA-256 of the file, lower-case hex.
    pub sha256: String,
    /// Size in bytes, where the manifest gives it.
    pub bytes: Option<u64>,
}

/// A parsed `manifest.json` (only the fields the integrity check reads; the rest is kept by
/// whoever wrote it).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Manifest {
    /// Where it was read from.
    pub path: PathBuf,
    /// Graph name → entry.
    pub graphs: BTreeMap<String, ManifestGraph>,
}

fn invalid(path: &Path, why: impl Into<String>) -> OnnxError {
    OnnxError::Manifest {
        path: path.display().to_string(),
        why: why.into(),
    }
}

/// Lower-case hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    let d = Sha256::digest(bytes);
    let mut s = String::with_capacity(64);
    for b in d {
        s.push_str(&format!("{b:02x}"));
    }
    s
}

impl Manifest {
    /// Reads and validates `<dir>/manifest.json`.
    pub fn load(dir: &Path) -> Result<Manifest, OnnxError> {
        let path = dir.join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| {
            invalid(
                &path,
                if e.kind() == std::io::ErrorKind::NotFound {
                    "missing: a bundle must carry the manifest its export wrote \
                     (`[pipeline] integrity = \"unchecked\"` skips the check, for development \
                     only)"
                        .to_owned()
                } else {
                    format!("cannot read: {e}")
                },
            )
        })?;
        Self::parse(&text, &path)
    }

    /// Parses a manifest's text (`path` for messages).
    pub fn parse(text: &str, path: &Path) -> Result<Manifest, OnnxError> {
        let v: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| invalid(path, format!("not valid JSON: {e}")))?;
        let graphs = v
            .get("graphs")
            .and_then(|g| g.as_object())
            .ok_or_else(|| invalid(path, "no \"graphs\" object"))?;
        if graphs.is_empty() {
            return Err(invalid(path, "\"graphs\" lists no graph"));
        }
        let mut out = BTreeMap::new();
        for (name, g) in graphs {
            let field = |f: &str| format!("graphs.{name}.{f}");
            let file = g.get("file").and_then(|f| f.as_str()).ok_or_else(|| {
                invalid(path, format!("{}: missing or not a string", field("file")))
            })?;
            if file.is_empty() || file.contains('/') || file.contains('\\') || file == ".." {
                return Err(invalid(
                    path,
                    format!(
                        "{}: {file:?} is not a file name inside the bundle",
                        field("file")
                    ),
                ));
            }
            let sha = g.get("sha256").and_then(|f| f.as_str()).ok_or_else(|| {
                invalid(
                    path,
                    format!("{}: missing or not a string", field("sha256")),
                )
            })?;
            if sha.len() != 64 || !sha.bytes().all(|b| b.is_ascii_hexdigit()) {
                return Err(invalid(
                    path,
                    format!("{}: {sha:?} is not 64 hex digits", field("sha256")),
                ));
            }
            let bytes = match g.get("bytes") {
                None => None,
                Some(b) => Some(b.as_u64().ok_or_else(|| {
                    invalid(path, format!("{}: not a byte count", field("bytes")))
                })?),
            };
            out.insert(
                name.clone(),
                ManifestGraph {
                    file: file.to_owned(),
                    sha256: sha.to_ascii_lowercase(),
                    bytes,
                },
            );
        }
        Ok(Manifest {
            path: path.to_path_buf(),
            graphs: out,
        })
    }

    /// Checks that `bytes`, read from `file`, are the graph `graph` this manifest describes.
    pub fn verify(&self, graph: GraphId, file: &Path, bytes: &[u8]) -> Result<(), OnnxError> {
        let mismatch = |why: String| OnnxError::Integrity {
            graph: graph.name().into(),
            path: file.display().to_string(),
            manifest: self.path.display().to_string(),
            why,
        };
        let entry = self
            .graphs
            .get(graph.name())
            .ok_or_else(|| mismatch("the manifest does not list this graph".into()))?;
        if let Some(n) = entry.bytes
            && n != bytes.len() as u64
        {
            return Err(mismatch(format!(
                "size: expected {n} bytes, found {}",
                bytes.len()
            )));
        }
        let found = sha256_hex(bytes);
        if found != entry.sha256 {
            return Err(mismatch(format!(
                "sha256: expected {}, found {found}",
                entry.sha256
            )));
        }
        Ok(())
    }

    /// Writes a minimal `manifest.json` into `dir` for every `*.onnx` file there (graph name =
    /// file stem), with its SHA-256 and size: for bundles assembled by hand (tests, tools), so
    /// that they load with [`Integrity::Manifest`] like an exported one. Returns its path.
    pub fn seal(dir: &Path) -> Result<PathBuf, OnnxError> {
        let path = dir.join(MANIFEST_FILE);
        let io = |p: &Path, e: std::io::Error| invalid(p, format!("sealing: {e}"));
        let mut graphs = serde_json::Map::new();
        let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| io(dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "onnx"))
            .collect();
        entries.sort();
        for p in entries {
            let bytes = std::fs::read(&p).map_err(|e| io(&p, e))?;
            let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or_default();
            let file = p.file_name().and_then(|s| s.to_str()).unwrap_or_default();
            graphs.insert(
                stem.to_owned(),
                serde_json::json!({
                    "file": file,
                    "sha256": sha256_hex(&bytes),
                    "bytes": bytes.len(),
                }),
            );
        }
        let doc = serde_json::json!({ "sealed": true, "graphs": graphs });
        let text = serde_json::to_string_pretty(&doc).map_err(|e| invalid(&path, e.to_string()))?;
        std::fs::write(&path, text + "\n").map_err(|e| io(&path, e))?;
        Ok(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sha256_of_the_standard_vectors() {
        assert_eq!(
            sha256_hex(b""),
            "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855"
        );
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    fn one(sha: &str) -> String {
        format!(
            r#"{{"graphs": {{"policy_field": {{"file": "policy_field.onnx", "sha256": "{sha}", "bytes": 3}}}}}}"#
        )
    }

    #[test]
    fn a_graph_verifies_only_with_its_own_digest_and_size() {
        let p = Path::new("b/manifest.json");
        let m = Manifest::parse(&one(&sha256_hex(b"abc")), p).unwrap();
        let f = Path::new("b/policy_field.onnx");
        m.verify(GraphId::PolicyField, f, b"abc").unwrap();
        let e = m
            .verify(GraphId::PolicyField, f, b"abd")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("policy_field") && e.contains("sha256: expected ba7816"),
            "{e}"
        );
        let e = m
            .verify(GraphId::PolicyField, f, b"abcd")
            .unwrap_err()
            .to_string();
        assert!(e.contains("size: expected 3 bytes, found 4"), "{e}");
        let e = m
            .verify(GraphId::PolicyObs, f, b"abc")
            .unwrap_err()
            .to_string();
        assert!(e.contains("does not list this graph"), "{e}");
    }

    #[test]
    fn invalid_manifests_are_refused_with_the_field_named() {
        let p = Path::new("b/manifest.json");
        for (text, needle) in [
            ("{", "not valid JSON"),
            ("{}", "no \"graphs\" object"),
            (r#"{"graphs": {}}"#, "lists no graph"),
            (&one("abc"), "graphs.policy_field.sha256"),
            (
                r#"{"graphs": {"policy_field": {"file": "../x.onnx", "sha256": "00"}}}"#,
                "graphs.policy_field.file",
            ),
            (
                r#"{"graphs": {"policy_field": {"sha256": "00"}}}"#,
                "graphs.policy_field.file: missing",
            ),
        ] {
            let e = Manifest::parse(text, p).unwrap_err().to_string();
            assert!(
                e.contains("b/manifest.json") && e.contains(needle),
                "{text}: {e}"
            );
        }
    }

    #[test]
    fn a_missing_manifest_names_the_path_and_the_opt_out() {
        let d = tempfile::tempdir().unwrap();
        let e = Manifest::load(d.path()).unwrap_err().to_string();
        assert!(e.contains("manifest.json") && e.contains("missing"), "{e}");
        assert!(e.contains("integrity = \"unchecked\""), "{e}");
    }

    #[test]
    fn a_sealed_folder_verifies_its_graphs() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("policy_obs.onnx"), b"graph bytes").unwrap();
        Manifest::seal(d.path()).unwrap();
        let m = Manifest::load(d.path()).unwrap();
        m.verify(GraphId::PolicyObs, Path::new("x"), b"graph bytes")
            .unwrap();
        assert!(
            m.verify(GraphId::PolicyObs, Path::new("x"), b"graph bytez")
                .is_err()
        );
    }
}

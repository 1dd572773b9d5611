//! Targets built without their unit-test binary (`test = false` in a crate's Cargo.toml, to save
//! CI a compile and a link per target) must have no unit tests: a `#[test]` or `#[cfg(test)]` in
//! such a target would never run, and this test fails instead.
//!
//! The targets come from `cargo metadata` (its `test` flag per target); a library's sources are
//! every `.rs` file under its folder except `src/bin/`, a binary's the file it names, or its
//! whole folder when it is a `main.rs` of its own (`src/bin/NAME/main.rs`).

use std::path::{Path, PathBuf};
use std::process::Command;

use awm_tests::root;
use serde_json::Value;

fn rs_files(dir: &Path, skip: Option<&Path>, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if Some(p.as_path()) == skip {
            continue;
        }
        if p.is_dir() {
            rs_files(&p, skip, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The source files of a target, from its `src_path` and kind.
fn sources(src_path: &Path, is_lib: bool) -> Vec<PathBuf> {
    let dir = src_path.parent().unwrap_or(Path::new("."));
    let mut out = Vec::new();
    if is_lib {
        rs_files(dir, Some(&dir.join("bin")), &mut out);
    } else if src_path.file_name().is_some_and(|n| n == "main.rs")
        && dir.file_name().is_some_and(|n| n != "src")
    {
        rs_files(dir, None, &mut out);
    } else {
        out.push(src_path.to_path_buf());
    }
    out
}

/// `(file, line number)` of every unit-test marker in `text`.
fn markers(text: &str) -> Vec<usize> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| {
            let l = l.trim_start();
            l.starts_with("#[test]") || l.starts_with("#[cfg(test)]")
        })
        .map(|(i, _)| i + 1)
        .collect()
}

#[test]
fn no_target_built_without_its_test_binary_has_a_unit_test() {
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let out = Command::new(cargo)
        .args([
            "metadata",
            "--no-deps",
            "--format-version",
            "1",
            "--offline",
        ])
        .arg("--manifest-path")
        .arg(root().join("Cargo.toml"))
        .output()
        .expect("running cargo metadata");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: Value = serde_json::from_slice(&out.stdout).expect("cargo metadata's JSON");
    let mut untested = 0;
    let mut found = Vec::new();
    for pkg in meta["packages"].as_array().expect("packages") {
        for t in pkg["targets"].as_array().expect("targets") {
            if t["test"] != false {
                continue;
            }
            let kinds: Vec<&str> = t["kind"]
                .as_array()
                .map(|k| k.iter().filter_map(Value::as_str).collect())
                .unwrap_or_default();
            let is_lib = kinds.iter().any(|k| k.ends_with("lib"));
            if !is_lib && !kinds.contains(&"bin") {
                continue;
            }
            untested += 1;
            let src = PathBuf::from(t["src_path"].as_str().expect("src_path"));
            for f in sources(&src, is_lib) {
                let text = std::fs::read_to_string(&f).unwrap_or_default();
                for line in markers(&text) {
                    found.push(format!(
                        "{}:{line} ({} target `{}` of {} has test = false)",
                        f.display(),
                        kinds.join("/"),
                        t["name"].as_str().unwrap_or("?"),
                        pkg["name"].as_str().unwrap_or("?"),
                    ));
                }
            }
        }
    }
    // The workspace sets `test = false` on a dozen targets; none at all means the metadata was
    // not read as expected.
    assert!(untested > 0, "no target with test = false was found");
    assert!(
        found.is_empty(),
        "unit tests that cargo test would never build or run (remove `test = false` from the \
         target in its Cargo.toml):\n{}",
        found.join("\n")
    );
}

#[test]
fn the_marker_scan_finds_a_test_module_and_a_test() {
    let text = "fn f() {}\n#[cfg(test)]\nmod tests {\n    #[test]\n    fn t() {}\n}\n";
    assert_eq!(markers(text), vec![2, 4]);
    assert!(markers("// #[test] in a comment\nfn g() {}\n").is_empty());
}

//! Builds the ruckig C++ library from the sources shipped in the crates.io package
//! `ruckig` 0.19.4 (a build-dependency, so cargo has downloaded and unpacked it before this script
//! runs), without the cloud client, plus `cpp/ruckig_shim.cpp`, into one static library.
//!
//! The package is located in `$CARGO_HOME/registry/src/*/ruckig-0.19.4` (cargo's unpack
//! directory; `.cargo-ok` marks a complete unpack) or, for vendored builds, at `AWM_RUCKIG_SRC`.

use std::path::{Path, PathBuf};

const RUCKIG_VERSION: &str = "0.19.4";

/// The C++ translation units of the library proper (`cloud_client.cpp` left out on purpose).
const SOURCES: &[&str] = &[
    "brake.cpp",
    "position_first_step1.cpp",
    "position_first_step2.cpp",
    "position_second_step1.cpp",
    "position_second_step2.cpp",
    "position_third_step1.cpp",
    "position_third_step2.cpp",
    "velocity_second_step1.cpp",
    "velocity_second_step2.cpp",
    "velocity_third_step1.cpp",
    "velocity_third_step2.cpp",
];

fn cargo_home() -> Option<PathBuf> {
    if let Some(h) = std::env::var_os("CARGO_HOME") {
        return Some(PathBuf::from(h));
    }
    std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cargo"))
}

fn is_ruckig_package(dir: &Path) -> bool {
    let manifest = dir.join("Cargo.toml");
    let Ok(text) = std::fs::read_to_string(&manifest) else {
        return false;
    };
    text.contains("name = \"ruckig\"")
        && text.contains(&format!("version = \"{RUCKIG_VERSION}\""))
        && dir.join("include/ruckig/ruckig.hpp").is_file()
        && dir.join("src/ruckig/brake.cpp").is_file()
}

fn find_ruckig() -> PathBuf {
    println!("cargo:rerun-if-env-changed=AWM_RUCKIG_SRC");
    if let Some(dir) = std::env::var_os("AWM_RUCKIG_SRC") {
        let dir = PathBuf::from(dir);
        assert!(
            is_ruckig_package(&dir),
            "AWM_RUCKIG_SRC={} is not the ruckig {RUCKIG_VERSION} package",
            dir.display()
        );
        return dir;
    }
    let home = cargo_home().expect("awm-streamer build.rs: neither CARGO_HOME nor HOME is set");
    let src = home.join("registry").join("src");
    let mut candidates: Vec<PathBuf> = std::fs::read_dir(&src)
        .unwrap_or_else(|e| panic!("awm-streamer build.rs: cannot read {}: {e}", src.display()))
        .filter_map(Result::ok)
        .map(|e| e.path().join(format!("ruckig-{RUCKIG_VERSION}")))
        .filter(|d| d.join(".cargo-ok").is_file() && is_ruckig_package(d))
        .collect();
    candidates.sort();
    candidates.into_iter().next().unwrap_or_else(|| {
        panic!(
            "awm-streamer build.rs: ruckig {RUCKIG_VERSION} not found under {} \
             (it is a build-dependency, so cargo should have unpacked it; set AWM_RUCKIG_SRC for vendored sources)",
            src.display()
        )
    })
}

fn main() {
    let ruckig = find_ruckig();
    println!("cargo:rerun-if-changed=cpp/ruckig_shim.cpp");
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rustc-env=AWM_RUCKIG_SRC_USED={}", ruckig.display());

    let mut build = cc::Build::new();
    build
        .cpp(true)
        .std("c++20")
        .opt_level(2)
        .include(ruckig.join("include"))
        // Rename the namespace: our objects can never clash with the official crate's copy.
        .define("ruckig", "awm_ruckig")
        .warnings(false)
        .file("cpp/ruckig_shim.cpp");
    for s in SOURCES {
        build.file(ruckig.join("src/ruckig").join(s));
    }
    build.compile("awm_ruckig_shim");
}

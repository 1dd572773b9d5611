//! Builds the kaldi-native-fbank anchor (`cpp/knf_shim.cc`) when the PyPI wheel is installed, and
//! emits `cfg(have_knf)`; without the wheel it does nothing and the benchmarks run the awm side only.
//!
//! Where the wheel is looked for, first hit wins:
//! 1. `AWM_KNF_DIR`: the `kaldi_native_fbank` package folder (holding `include/` and `lib/`);
//! 2. the Python of `AWM_BENCH_PYTHON`, then `bench/.venv-knf/bin/python` (what
//!    `scripts/bench-frontend` creates), then `python3` on `PATH`, asked for the package folder.
//!
//! The wheel's C++ library is its Python extension module (`lib/_kaldi_native_fbank*.so`): the knf
//! core is linked into it, its `knf::` symbols are exported, and it was built with the old libstdc++
//! ABI. Hence the shim is compiled with `-D_GLIBCXX_USE_CXX11_ABI=0`, and because the module leaves
//! the CPython API undefined, the benchmark also links the (never initialised) `libpython` of the
//! same interpreter. Both are found through rpath at run time.
//!
//! `AWM_BENCH_NO_KNF=1` forces the anchor off.

use std::env;
use std::path::{Path, PathBuf};
use std::process::Command;

const PROBE: &str = r#"
import os, sys, sysconfig, glob
import kaldi_native_fbank as k
d = os.path.dirname(k.__file__)
print(d)
print(sysconfig.get_config_var("LIBDIR") or "")
print(sysconfig.get_config_var("LDLIBRARY") or "")
print(sysconfig.get_config_var("Py_ENABLE_SHARED") or 0)
print(getattr(k, "__version__", "?"))
"#;

struct Knf {
    dir: PathBuf,
    pylib_dir: PathBuf,
    pylib: String,
    version: String,
}

fn warn(msg: &str) {
    println!("cargo:warning=awm-bench: {msg}");
}

fn probe(python: &str) -> Option<Knf> {
    let out = Command::new(python).arg("-c").arg(PROBE).output().ok()?;
    if !out.status.success() {
        return None;
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let mut lines = text.lines().map(str::trim);
    let dir = PathBuf::from(lines.next()?);
    let pylib_dir = PathBuf::from(lines.next()?);
    let ldlibrary = lines.next()?.to_string();
    let shared = lines.next()? == "1";
    let version = lines.next().unwrap_or("?").to_string();
    if !shared || !ldlibrary.ends_with(".so") {
        warn(&format!(
            "{python} has kaldi-native-fbank but no shared libpython ({ldlibrary}); the wheel's \
             module needs it to link. Use a Python built with --enable-shared (pyenv: \
             PYTHON_CONFIGURE_OPTS=--enable-shared)."
        ));
        return None;
    }
    // LDLIBRARY is `libpython3.11.so`; the linker name is `python3.11`.
    let pylib = ldlibrary
        .trim_start_matches("lib")
        .trim_end_matches(".so")
        .to_string();
    Some(Knf {
        dir,
        pylib_dir,
        pylib,
        version,
    })
}

fn find_module(lib: &Path) -> Option<String> {
    std::fs::read_dir(lib).ok()?.find_map(|e| {
        let name = e.ok()?.file_name().into_string().ok()?;
        (name.starts_with("_kaldi_native_fbank") && name.ends_with(".so")).then_some(name)
    })
}

fn main() {
    let manifest = PathBuf::from(env::var("CARGO_MANIFEST_DIR").unwrap());
    println!("cargo:rustc-check-cfg=cfg(have_knf)");
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=cpp/knf_shim.cc");
    for v in ["AWM_KNF_DIR", "AWM_BENCH_PYTHON", "AWM_BENCH_NO_KNF", "CXX"] {
        println!("cargo:rerun-if-env-changed={v}");
    }
    let venv_python = manifest.join(".venv-knf/bin/python");
    if venv_python.exists() {
        println!("cargo:rerun-if-changed={}", venv_python.display());
    }
    if env::var_os("AWM_BENCH_NO_KNF").is_some_and(|v| v != "0") {
        return;
    }

    let mut pythons: Vec<String> = Vec::new();
    if let Ok(p) = env::var("AWM_BENCH_PYTHON") {
        pythons.push(p);
    }
    if venv_python.exists() {
        pythons.push(venv_python.display().to_string());
    }
    pythons.push("python3".into());
    let Some(mut knf) = pythons.iter().find_map(|p| probe(p)) else {
        // Not an error: the benchmark says at run time that the anchor is missing.
        return;
    };
    if let Ok(dir) = env::var("AWM_KNF_DIR") {
        knf.dir = PathBuf::from(dir);
    }
    let include = knf.dir.join("include");
    let lib = knf.dir.join("lib");
    let Some(module) = find_module(&lib) else {
        warn(&format!(
            "no _kaldi_native_fbank*.so under {}",
            lib.display()
        ));
        return;
    };
    println!("cargo:rerun-if-changed={}", lib.join(&module).display());

    // Compile the shim into a static library with the system C++ compiler.
    let out = PathBuf::from(env::var("OUT_DIR").unwrap());
    let obj = out.join("knf_shim.o");
    let cxx = env::var("CXX").unwrap_or_else(|_| "c++".into());
    let status = Command::new(&cxx)
        .args([
            "-std=c++17",
            "-O2",
            "-fPIC",
            "-D_GLIBCXX_USE_CXX11_ABI=0",
            "-c",
        ])
        .arg("-I")
        .arg(&include)
        .arg(manifest.join("cpp/knf_shim.cc"))
        .arg("-o")
        .arg(&obj)
        .status();
    if !matches!(status, Ok(s) if s.success()) {
        warn(&format!(
            "compiling cpp/knf_shim.cc with {cxx} failed; building without the knf anchor"
        ));
        return;
    }
    let archive = out.join("libawm_knf_shim.a");
    let _ = std::fs::remove_file(&archive);
    let ok = Command::new("ar")
        .arg("crs")
        .arg(&archive)
        .arg(&obj)
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        warn("ar failed; building without the knf anchor");
        return;
    }

    println!("cargo:rustc-link-search=native={}", out.display());
    println!("cargo:rustc-link-lib=static=awm_knf_shim");
    println!("cargo:rustc-link-search=native={}", lib.display());
    println!("cargo:rustc-link-lib=dylib:+verbatim={module}");
    println!("cargo:rustc-link-search=native={}", knf.pylib_dir.display());
    println!("cargo:rustc-link-lib=dylib=stdc++");
    // Nothing in the binary calls libpython itself, so keep the linker's --as-needed from
    // dropping it (the module's undefined Py* symbols must resolve at load time).
    println!(
        "cargo:rustc-link-arg=-Wl,--no-as-needed,-l{},--as-needed",
        knf.pylib
    );
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    println!(
        "cargo:rustc-link-arg=-Wl,-rpath,{}",
        knf.pylib_dir.display()
    );
    println!("cargo:rustc-cfg=have_knf");
    println!("cargo:rustc-env=AWM_KNF_VERSION={}", knf.version);
    println!("cargo:rustc-env=AWM_KNF_DIR_BUILT={}", knf.dir.display());
}

//! `awm view`: the live and recorded view in Rerun (issue 23, "A live view"), the Python package
//! `view/python/awm_view` run with the project's interpreter (view/README.md).
//!
//! ```text
//! awm view DIR [--episode N] [--replay REPLAY_DIR] [--save FILE.rrd] [--png FILE.png] [--spawn]
//! awm view --live [--seconds S] [--save FILE.rrd] [--spawn]
//! ```
//!
//! Every argument goes to `python -m awm_view` unchanged, except `--python PATH` (the
//! interpreter; else `$AWM_PYTHON`, else the checkout's `.venv/bin/python`). `AWM_BIN` is set to
//! this binary unless already set, so the spectrogram comes from this `awm fbank`. A missing
//! interpreter or a missing `rerun` package is an error naming the interpreter and the fix.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, bail};
use awm_daemon::config::workspace_root;

#[derive(clap::Args, Debug)]
#[command(disable_help_flag = true)]
pub struct ViewArgs {
    /// Arguments of `python -m awm_view` (`awm view --help` prints its help), plus
    /// `--python PATH`: the interpreter (default $AWM_PYTHON or .venv/bin/python).
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, num_args = 0..)]
    pub args: Vec<OsString>,
}

/// Splits `--python PATH` / `--python=PATH` off the pass-through arguments.
fn take_python(args: Vec<OsString>) -> Result<(Option<PathBuf>, Vec<OsString>)> {
    let mut python = None;
    let mut rest = Vec::with_capacity(args.len());
    let mut it = args.into_iter();
    while let Some(a) = it.next() {
        let s = a.to_string_lossy();
        if s == "--python" {
            let p = it
                .next()
                .context("--python: expected a path to a Python interpreter")?;
            python = Some(PathBuf::from(p));
        } else if let Some(p) = s.strip_prefix("--python=") {
            python = Some(PathBuf::from(p));
        } else {
            rest.push(a);
        }
    }
    Ok((python, rest))
}

/// Whether `python` can import `module` (found, not imported: rerun's import takes a second).
fn has_module(python: &Path, module: &str) -> Result<bool> {
    let status = Command::new(python)
        .arg("-c")
        .arg(format!(
            "import importlib.util, sys; sys.exit(importlib.util.find_spec({module:?}) is None)"
        ))
        .status()
        .with_context(|| format!("running {}", python.display()))?;
    Ok(status.success())
}

pub fn run(args: ViewArgs) -> Result<()> {
    let root = workspace_root();
    let (python, rest) = take_python(args.args)?;
    let (python, from) = match python {
        Some(p) => (p, "--python"),
        None => match std::env::var_os("AWM_PYTHON") {
            Some(p) => (PathBuf::from(p), "AWM_PYTHON"),
            None => (root.join(".venv/bin/python"), "the project's venv"),
        },
    };
    if !python.is_file() {
        bail!(
            "{}: no Python interpreter ({from}): run scripts/setup-python to create the project's \
             venv, or pass --python PATH / set AWM_PYTHON",
            python.display()
        );
    }
    if !has_module(&python, "rerun")? {
        bail!(
            "{}: the Python package rerun-sdk is not installed there ({from}): run \
             scripts/setup-python, or pass --python PATH / set AWM_PYTHON to an interpreter that has it",
            python.display()
        );
    }
    let pkg = root.join("view/python");
    let mut pythonpath = OsString::from(pkg.as_os_str());
    if let Some(old) = std::env::var_os("PYTHONPATH").filter(|p| !p.is_empty()) {
        pythonpath.push(":");
        pythonpath.push(old);
    }
    let mut cmd = Command::new(&python);
    cmd.arg("-m").arg("awm_view").args(&rest);
    cmd.env("PYTHONPATH", pythonpath);
    if std::env::var_os("AWM_BIN").is_none()
        && let Ok(me) = std::env::current_exe()
    {
        cmd.env("AWM_BIN", me);
    }
    let status = cmd
        .status()
        .with_context(|| format!("running {} -m awm_view", python.display()))?;
    if !status.success() {
        // awm_view has said why on stderr.
        bail!("{} -m awm_view exited with {status}", python.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn python_is_split_off_and_the_rest_passes_through() {
        let args = [
            "DIR",
            "--python",
            "/x/py",
            "--episode",
            "2",
            "--python=/y/py",
            "--png",
            "a.png",
        ]
        .map(OsString::from)
        .to_vec();
        let (py, rest) = take_python(args).unwrap();
        assert_eq!(py, Some(PathBuf::from("/y/py")));
        assert_eq!(
            rest,
            ["DIR", "--episode", "2", "--png", "a.png"].map(OsString::from)
        );
        let err = take_python(vec![OsString::from("--python")]).unwrap_err();
        assert!(err.to_string().contains("--python"), "{err}");
    }
}

//! `awmd --check-config` and `scripts/install`: the config check passes the bundled config and
//! refuses an unknown key or a bundle whose manifest does not match its graphs with exit status 2;
//! the install script, run into a temporary prefix with the binaries this test run built, gives a
//! tree whose awmd passes its own check, whose units start the installed binaries with the
//! installed configs and pass `scripts/check-units`, whose awmd publishes twist commands and stops
//! with exit 0 on SIGTERM, and a second run changes nothing but keeps an edited config.
//! No timing assertions: every wait is a generous timeout.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use awm_ipc::services;
use awm_tests::IpcEnv;

const AWMD: &str = env!("CARGO_BIN_EXE_awmd");
const TIMEOUT: Duration = Duration::from_secs(60);

fn root() -> PathBuf {
    awm_tests::root()
}

fn text_of(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// `EXE --check-config FILE` in `cwd`.
fn check_config(exe: &Path, file: &Path, cwd: &Path) -> Output {
    Command::new(exe)
        .arg("--check-config")
        .arg(file)
        .current_dir(cwd)
        .env_remove("RUST_LOG")
        .stdin(Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("running {}: {e}", exe.display()))
}

/// The bundled config with every relative path made absolute into the checkout, and the model
/// dir replaced by `model_dir`.
fn config_text(model_dir: &Path) -> String {
    let text = std::fs::read_to_string(root().join("daemon/config/awmd.toml")).unwrap();
    let r = root().display().to_string();
    let out = text
        .replace(
            "model_dir = \"onnx/models/realtime\"",
            &format!("model_dir = \"{}\"", model_dir.display()),
        )
        .replace("wav = \"audio/", &format!("wav = \"{r}/audio/"))
        .replace("calib = \"calib/", &format!("calib = \"{r}/calib/"));
    assert!(out.contains(&model_dir.display().to_string()), "{out}");
    out
}

#[test]
fn check_config_passes_the_bundled_config_and_refuses_an_unknown_key_with_status_2() {
    let dir = tempfile::tempdir().unwrap();
    let good = root().join("daemon/config/awmd.toml");
    let out = check_config(Path::new(AWMD), &good, dir.path());
    let stdout = text_of(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{stdout}{}",
        text_of(&out.stderr)
    );
    assert!(
        stdout.contains(&format!("ok config {}", good.display())),
        "{stdout}"
    );
    assert!(
        stdout.lines().any(|l| l.starts_with("ok models ")
            && l.contains("onnx/models/realtime")
            && l.contains("(6 graphs, manifest verified)")),
        "{stdout}"
    );
    assert!(stdout.contains("ok audio.wav "), "{stdout}");
    assert!(stdout.contains("ok command.calib "), "{stdout}");

    // An unknown key in [control]: status 2 (not a runtime failure's 1), the file and the key.
    let text_good = std::fs::read_to_string(&good).unwrap();
    let bad_text = text_good.replace("[control]\n", "[control]\nperiod_msec = 50\n");
    assert_ne!(bad_text, text_good);
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, bad_text).unwrap();
    let out = check_config(Path::new(AWMD), &bad, dir.path());
    let stderr = text_of(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}{stderr}",
        text_of(&out.stdout)
    );
    assert!(stderr.starts_with("Error: "), "{stderr}");
    assert!(stderr.contains(&bad.display().to_string()), "{stderr}");
    assert!(stderr.contains("period_msec"), "{stderr}");
    assert!(
        !text_of(&out.stdout).contains("ok config"),
        "{}",
        text_of(&out.stdout)
    );
}

#[test]
fn check_config_names_the_graph_whose_manifest_digest_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    for e in std::fs::read_dir(root().join("onnx/models/realtime")).unwrap() {
        let p = e.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, models.join(p.file_name().unwrap())).unwrap();
        }
    }
    let cfg = dir.path().join("awmd.toml");
    std::fs::write(&cfg, config_text(&models)).unwrap();
    // The intact copy passes: what fails below is the digest alone.
    let out = check_config(Path::new(AWMD), &cfg, dir.path());
    assert_eq!(out.status.code(), Some(0), "{}", text_of(&out.stderr));

    let manifest = models.join("manifest.json");
    let m = std::fs::read_to_string(&manifest).unwrap();
    let v: serde_json::Value = serde_json::from_str(&m).unwrap();
    let sha = v["graphs"]["world_model_field"]["sha256"]
        .as_str()
        .unwrap()
        .to_owned();
    let wrong: String = sha
        .chars()
        .map(|c| if c == '0' { '1' } else { '0' })
        .collect();
    std::fs::write(&manifest, m.replace(&sha, &wrong)).unwrap();
    let out = check_config(Path::new(AWMD), &cfg, dir.path());
    let stderr = text_of(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}{stderr}",
        text_of(&out.stdout)
    );
    assert!(stderr.starts_with("Error: "), "{stderr}");
    assert!(stderr.contains("world_model_field"), "{stderr}");
    assert!(stderr.contains("pipeline.model_dir"), "{stderr}");
    assert!(stderr.contains(&cfg.display().to_string()), "{stderr}");
    let stdout = text_of(&out.stdout);
    assert!(stdout.contains("ok config"), "{stdout}");
    assert!(!stdout.contains("ok models"), "{stdout}");
}

#[test]
fn check_config_opens_the_configured_microphone_and_camera_and_names_the_one_missing() {
    // Devices no machine has: the check must try to open them, not just parse the config.
    let dir = tempfile::tempdir().unwrap();
    let base = config_text(&root().join("onnx/models/realtime"));
    let wav = base
        .lines()
        .find(|l| l.starts_with("wav = "))
        .unwrap()
        .to_owned();
    let cases = [
        (
            base.replace(
                &format!("{wav}\n"),
                "source = \"device\"\ndevice = \"hw:97,0\"\nsample_rate = 48000\n",
            ),
            "audio.device",
            "hw:97,0",
        ),
        (
            base.replace(
                "source = \"synthetic\"\n",
                "source = \"v4l2\"\npath = \"/dev/video97\"\n",
            ),
            "camera.path",
            "/dev/video97",
        ),
    ];
    for (i, (text, field, device)) in cases.into_iter().enumerate() {
        assert!(text.contains(device), "{text}");
        let cfg = dir.path().join(format!("dev{i}.toml"));
        std::fs::write(&cfg, text).unwrap();
        let out = check_config(Path::new(AWMD), &cfg, dir.path());
        let stderr = text_of(&out.stderr);
        assert_eq!(
            out.status.code(),
            Some(2),
            "{}{stderr}",
            text_of(&out.stdout)
        );
        assert!(stderr.starts_with("Error: "), "{stderr}");
        assert!(
            stderr.contains(&format!("field `{field}`")) && stderr.contains(device),
            "{stderr}"
        );
        assert!(text_of(&out.stdout).contains("ok config"));
    }
}

/// `scripts/install --no-build` into `prefix` with the binaries in `bin_dir`.
fn install(prefix: &Path, bin_dir: &Path) -> String {
    let out = Command::new(root().join("scripts/install"))
        .arg("--no-build")
        .arg("--bin-dir")
        .arg(bin_dir)
        .arg("--prefix")
        .arg(prefix)
        .arg("--etc")
        .arg(prefix.join("etc"))
        .arg("--unit-dir")
        .arg(prefix.join("units"))
        .stdin(Stdio::null())
        .output()
        .expect("running scripts/install");
    let all = format!("{}{}", text_of(&out.stdout), text_of(&out.stderr));
    assert!(out.status.success(), "scripts/install failed:\n{all}");
    all
}

/// Every file under `dir` with its content, sorted by path.
fn tree(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut v = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                todo.push(p);
            } else {
                v.push((p.clone(), std::fs::read(&p).unwrap()));
            }
        }
    }
    v.sort();
    v
}

fn exec_start(unit: &Path) -> String {
    let u = std::fs::read_to_string(unit).unwrap();
    let lines: Vec<&str> = u.lines().filter(|l| l.starts_with("ExecStart=")).collect();
    assert_eq!(lines.len(), 1, "{}: {lines:?}", unit.display());
    lines[0].trim_start_matches("ExecStart=").to_owned()
}

#[test]
fn the_installed_tree_checks_its_config_runs_and_reinstalls_to_the_same() {
    let bin_dir = Path::new(AWMD).parent().unwrap().to_path_buf();
    // awm (awm-tasks) and awm-arm are other packages' binaries: built into this profile if
    // `cargo test -p awm-daemon` alone has not built them.
    awm_tests::bin("awm");
    awm_tests::bin("awm-arm");
    let env = IpcEnv::new("install");
    let prefix = env.dir().join("prefix");
    let log = install(&prefix, &bin_dir);
    assert!(log.contains("systemctl enable --now awm-arm awmd"), "{log}");
    let (bin, etc, units) = (prefix.join("bin"), prefix.join("etc"), prefix.join("units"));
    for b in ["awmd", "awm", "awm-arm"] {
        assert_eq!(
            std::fs::read(bin.join(b)).unwrap(),
            std::fs::read(bin_dir.join(b)).unwrap(),
            "{b}"
        );
    }
    let share = prefix.join("share/awm");
    for f in [
        "models/realtime/manifest.json",
        "models/water/manifest.json",
        "models/water-baseline/manifest.json",
        "calib/arm/kinova_gen3.toml",
    ] {
        assert!(share.join(f).is_file(), "{f} not installed:\n{log}");
    }
    assert!(prefix.join("lib/sysusers.d/awm.conf").is_file());
    assert!(
        prefix
            .join("lib/udev/rules.d/99-awm-cpu-dma-latency.rules")
            .is_file()
    );

    // The installed config's paths are the installed share dir's, and the installed awmd passes
    // its own check from a folder that is not the checkout.
    let awmd = bin.join("awmd");
    let cfg = etc.join("awmd.toml");
    let out = check_config(&awmd, &cfg, env.dir());
    let stdout = text_of(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{stdout}{}",
        text_of(&out.stderr)
    );
    let s = share.display().to_string();
    for key in ["ok models ", "ok audio.wav ", "ok command.calib "] {
        let line = stdout
            .lines()
            .find(|l| l.starts_with(key))
            .unwrap_or_else(|| panic!("no {key:?} line:\n{stdout}"));
        assert!(line.contains(&s), "{line}: not under {s}");
    }
    assert!(stdout.contains("(6 graphs, manifest verified)"), "{stdout}");

    // The units start the installed binaries with the installed configs.
    assert_eq!(
        exec_start(&units.join("awmd.service")),
        format!("{} --config {}", awmd.display(), cfg.display())
    );
    assert_eq!(
        exec_start(&units.join("awm-arm.service")),
        format!(
            "{} --config {}",
            bin.join("awm-arm").display(),
            etc.join("awm-arm.toml").display()
        )
    );
    // The installed arm config names its backend (awm-arm refuses one that does not).
    let arm = std::fs::read_to_string(etc.join("awm-arm.toml")).unwrap();
    assert!(arm.contains("backend = \"kortex\""), "{arm}");

    // The project's unit checker (systemd-analyze verify on the installed units, with their real
    // binaries, plus the forbidden and required settings).
    if Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success())
    {
        let out = Command::new(root().join("scripts/check-units"))
            .arg(&units)
            .output()
            .expect("running scripts/check-units");
        let all = format!("{}{}", text_of(&out.stdout), text_of(&out.stderr));
        assert!(
            out.status.success(),
            "check-units on the installed units:\n{all}"
        );
        // Every binary existed: no stand-in was needed.
        assert!(!all.contains("stand-in"), "{all}");
    } else {
        awm_tests::skip_or_fail(
            "systemd-analyze not found: the installed units were not verified (install systemd)",
        );
    }

    // The installed awmd with the installed config publishes twist commands, and SIGTERM ends it
    // with exit 0.
    let node = env.node("test-watcher");
    let twist = services::subscriber(&services::twist_cmd(&node).unwrap()).unwrap();
    let mut cmd = env.command(&awmd);
    cmd.arg("--config").arg(&cfg).current_dir(env.dir());
    let mut d = env.spawn_command(cmd, "awmd", Stdio::null());
    let deadline = Instant::now() + TIMEOUT;
    let mut n = 0;
    while n < 20 {
        assert!(
            Instant::now() < deadline,
            "{n} twist commands within {TIMEOUT:?}:\n{}",
            env.log("awmd")
        );
        assert!(d.try_wait().is_none(), "awmd exited:\n{}", env.log("awmd"));
        while let Some(c) = services::receive(&twist).unwrap() {
            assert!(c.linear.iter().chain(&c.angular).all(|v| v.is_finite()));
            n += 1;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    d.signal(libc::SIGTERM);
    let status = d.wait_timeout(TIMEOUT, || {
        while services::receive(&twist).unwrap().is_some() {}
    });
    let log = env.log("awmd");
    assert!(status.success(), "awmd after SIGTERM: {status}\n{log}");
    assert!(log.contains(&cfg.display().to_string()), "{log}");

    // A second run gives the same tree; an edited config is kept and the new one put beside it.
    let before = tree(&prefix);
    install(&prefix, &bin_dir);
    assert_eq!(tree(&prefix), before, "a second install changed the tree");
    let edited = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("level = \"info\"", "level = \"debug\"");
    std::fs::write(&cfg, &edited).unwrap();
    let log = install(&prefix, &bin_dir);
    assert_eq!(std::fs::read_to_string(&cfg).unwrap(), edited, "{log}");
    let new = etc.join("awmd.toml.new");
    assert!(new.is_file(), "{log}");
    assert!(log.contains("kept"), "{log}");
    let fresh = std::fs::read_to_string(&new).unwrap();
    assert!(fresh.contains("level = \"info\""), "{fresh}");
}

//! Another local user must not be able to lock awm out of its iceoryx2 root or squat its services
//! (issue 22).
//!
//! The squatter is this test binary re-executed as `nobody` (uid/gid 65534) with
//! `AWM_IPC_SQUAT_ROLE` set (the `squatter_role` test does its work and is a no-op otherwise).
//! The tests that need a second uid need root: as another user they fail under `CI=true` and are
//! skipped with a loud message otherwise. Each test has its own root under a temp dir and its own
//! namespace. No timing is asserted; waits time out after 60 s.

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use awm_core::Timestamp;
use awm_ipc::config::{CREATED_ROOT_MODE, NAMESPACE_ENV, ROOT_PATH_ENV};
use awm_ipc::services;
use awm_ipc::*;
use iceoryx2::prelude::{NodeBuilder, NodeName, ServiceName};

const ROLE_ENV: &str = "AWM_IPC_SQUAT_ROLE";
const CHILD_PREFIX: &str = "AWM_SQUATTER ";
const WAIT: Duration = Duration::from_secs(60);
/// `nobody` / `nogroup` on Debian.
const OTHER_UID: u32 = 65534;

fn euid() -> u32 {
    // SAFETY: geteuid(2) cannot fail.
    unsafe { libc::geteuid() }
}

/// True when this process can act as a second user (root). Otherwise fails under `CI=true` and
/// prints a loud SKIP line.
fn can_use_second_uid(test: &str) -> bool {
    if euid() == 0 {
        return true;
    }
    let msg = format!(
        "{test} needs root to run a squatter as uid {OTHER_UID} (running as uid {})",
        euid()
    );
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("{msg}; CI must run this test");
    }
    // Straight to the process's stderr: libtest captures eprintln!.
    let _ = writeln!(
        std::io::stderr(),
        "SKIP: {msg}; run the tests as root (CI does)"
    );
    false
}

/// A temp dir that `nobody` may traverse, and settings with a root inside it.
struct Env {
    dir: tempfile::TempDir,
    settings: IpcSettings,
}

fn env(tag: &str) -> Env {
    let dir = tempfile::Builder::new()
        .prefix("awm-squat-")
        .tempdir()
        .unwrap();
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    let root = dir.path().join("iceoryx2");
    let settings = IpcSettings::new(root, format!("t{}_{tag}", std::process::id()));
    Env { dir, settings }
}

fn mkdir_mode(p: &Path, mode: u32) {
    std::fs::create_dir(p).unwrap();
    std::fs::set_permissions(p, std::fs::Permissions::from_mode(mode)).unwrap();
}

fn owner_and_mode(p: &Path) -> (u32, u32) {
    let m = std::fs::symlink_metadata(p).unwrap();
    (m.uid(), m.mode() & 0o7777)
}

fn twist(i: u64) -> TwistCommand {
    TwistCommand::new(
        Timestamp(1_000 + i),
        i,
        Frame::Tool,
        [0.01 * i as f64, 0.0, 0.0],
        [0.0; 3],
    )
}

// ------------------------------------------------------------------------------------------
// the squatter (child side)

/// The squatter's work; does nothing unless `AWM_IPC_SQUAT_ROLE` is set.
#[test]
fn squatter_role() {
    let Ok(role) = std::env::var(ROLE_ENV) else {
        return;
    };
    let settings = IpcSettings::from_env();
    let say = |what: &str| {
        let mut out = std::io::stdout().lock();
        writeln!(out, "{CHILD_PREFIX}{what}").unwrap();
        out.flush().unwrap();
    };
    let wait_for_eof = || {
        let mut sink = Vec::new();
        std::io::stdin().read_to_end(&mut sink).unwrap();
    };
    match role.as_str() {
        // Any iceoryx2 program pointed at the root: a node (nodes/) and awm's twist service
        // (services/), created with plain iceoryx2, without awm-ipc's checks.
        "plain_iceoryx2" => {
            let config = settings.iceoryx_config().unwrap();
            let node = NodeBuilder::new()
                .name(&NodeName::new("squatter").unwrap())
                .config(&config)
                .create::<Svc>()
                .unwrap();
            let name = ServiceName::new(&settings.service_name("twist_cmd")).unwrap();
            let svc = node
                .service_builder(&name)
                .publish_subscribe::<TwistCommand>()
                .open_or_create()
                .unwrap();
            say(&format!("READY {}", euid()));
            wait_for_eof();
            drop((svc, node));
        }
        // A member of the root's group running awm-ipc itself, first to create awm's services.
        "awm_services" => {
            let node = AwmNode::open(&settings, "squatter").unwrap();
            let twist = services::twist_cmd(&node).unwrap();
            let camera = services::camera(&node).unwrap();
            say(&format!("READY {}", euid()));
            wait_for_eof();
            drop((twist, camera, node));
        }
        other => panic!("unknown {ROLE_ENV} {other:?}"),
    }
}

/// The squatter, running as `nobody`; it has said READY and holds its resources until dropped.
struct Squatter {
    child: Child,
}

impl Squatter {
    fn start(role: &str, settings: &IpcSettings) -> Self {
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "squatter_role",
                "--nocapture",
                "--test-threads=1",
            ])
            .env(ROLE_ENV, role)
            .env(ROOT_PATH_ENV, &settings.root_path)
            .env(NAMESPACE_ENV, &settings.namespace)
            .uid(OTHER_UID)
            .gid(OTHER_UID)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let (tx, rx) = mpsc::channel();
        let out = child.stdout.take().unwrap();
        std::thread::spawn(move || {
            // Reads to the end (also after READY, when nobody listens) so the squatter never
            // writes into a closed pipe.
            for line in BufReader::new(out).lines() {
                let Ok(line) = line else { break };
                let _ = tx.send(line);
            }
        });
        let deadline = Instant::now() + WAIT;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match rx.recv_timeout(left) {
                Ok(line) => {
                    // libtest prints "test squatter_role ... " without a newline first.
                    if let Some(at) = line.find(CHILD_PREFIX) {
                        let said = &line[at + CHILD_PREFIX.len()..];
                        assert_eq!(
                            said,
                            format!("READY {OTHER_UID}"),
                            "squatter is not uid {OTHER_UID}"
                        );
                        break;
                    }
                }
                Err(e) => {
                    let _ = child.kill();
                    let status = child.wait().unwrap();
                    panic!("squatter ({role}) did not get ready ({e}); it exited {status}");
                }
            }
        }
        Self { child }
    }
}

impl Drop for Squatter {
    fn drop(&mut self) {
        drop(self.child.stdin.take());
        let deadline = Instant::now() + WAIT;
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn expect_untrusted(r: Result<AwmNode, IpcError>, path: &Path, what: &str, owner: u32) -> String {
    let e = match r {
        Ok(_) => panic!("start-up accepted the tree ({what} {})", path.display()),
        Err(e) => e,
    };
    let msg = e.to_string();
    match &e {
        IpcError::UntrustedDir {
            what: w,
            path: p,
            owner: o,
            ..
        } => {
            assert_eq!(*w, what, "{msg}");
            assert_eq!(p, &std::fs::canonicalize(path).unwrap(), "{msg}");
            assert_eq!(*o, owner, "{msg}");
        }
        other => panic!(
            "expected UntrustedDir for {}, got {other:?}: {msg}",
            path.display()
        ),
    }
    assert!(msg.contains(&path.file_name().unwrap().to_string_lossy().to_string()));
    assert!(msg.contains(&format!("owner uid {owner}")), "{msg}");
    msg
}

// ------------------------------------------------------------------------------------------
// tests that run as any user

#[test]
fn a_root_created_by_awm_ipc_is_private_and_startup_works() {
    let e = env("normal");
    let node = AwmNode::open(&e.settings, "awmd").unwrap();
    let (owner, mode) = owner_and_mode(&e.settings.root_path);
    assert_eq!(owner, euid());
    assert_eq!(
        mode & !CREATED_ROOT_MODE,
        0,
        "created root has mode {mode:04o}"
    );
    assert_eq!(mode & 0o077, 0, "created root has mode {mode:04o}");

    let svc = services::twist_cmd(&node).unwrap();
    // The file the squat check inspects is the one iceoryx2 made for this service.
    let name = ServiceName::new(&e.settings.service_name("twist_cmd")).unwrap();
    use iceoryx2::prelude::PortFactory as _;
    assert_eq!(&services::service_hash(&name), svc.service_hash());
    let file = services::static_config_path(node.node().config(), svc.service_hash());
    assert_eq!(owner_and_mode(&file).0, euid(), "{}", file.display());
    assert!(file.starts_with(e.settings.root_path.join("services")));

    let publisher = services::publisher(&svc).unwrap();
    let peer = AwmNode::open(&e.settings, "awm-arm").unwrap();
    let sub = services::subscriber(&services::twist_cmd(&peer).unwrap()).unwrap();
    services::send(&publisher, twist(7)).unwrap();
    let deadline = Instant::now() + WAIT;
    let got = loop {
        if let Some(m) = services::receive(&sub).unwrap() {
            break m;
        }
        assert!(Instant::now() < deadline, "no twist within {WAIT:?}");
        std::thread::sleep(Duration::from_millis(1));
    };
    assert_eq!(got, twist(7));
    // The camera service goes through the same check.
    services::camera(&peer).unwrap();
}

#[test]
fn a_world_writable_root_is_refused() {
    let e = env("worldwritable");
    mkdir_mode(&e.settings.root_path, 0o1777);
    let msg = expect_untrusted(
        AwmNode::open(&e.settings, "awmd"),
        &e.settings.root_path,
        "root",
        euid(),
    );
    assert!(msg.contains("mode 1777"), "{msg}");
    assert!(msg.contains("writable by users outside"), "{msg}");
    // Nothing was created in it.
    assert!(!e.settings.root_path.join("nodes").exists());
}

#[test]
fn a_root_group_shared_like_the_units_make_it_is_accepted() {
    let e = env("groupshared");
    mkdir_mode(&e.settings.root_path, 0o770);
    let node = AwmNode::open(&e.settings, "awmd").unwrap();
    services::twist_cmd(&node).unwrap();
    for sub in ["nodes", "services"] {
        let (owner, mode) = owner_and_mode(&e.settings.root_path.join(sub));
        assert_eq!(owner, euid(), "{sub}");
        assert_eq!(mode & 0o002, 0, "{sub} has mode {mode:04o}");
    }
}

// ------------------------------------------------------------------------------------------
// tests with a second uid (root only)

/// The attack: with the old world-writable root, `nobody` creates `nodes/` and
/// `services/` (and the twist service) first. Start-up must name the squatted directory, whether
/// the root is still world-writable or was made 0755 afterwards.
#[test]
fn squatted_nodes_and_services_dirs_are_refused() {
    if !can_use_second_uid("squatted_nodes_and_services_dirs_are_refused") {
        return;
    }
    let e = env("dirs");
    let root = &e.settings.root_path;
    mkdir_mode(root, 0o1777);
    let _squatter = Squatter::start("plain_iceoryx2", &e.settings);
    for sub in ["nodes", "services"] {
        assert_eq!(
            owner_and_mode(&root.join(sub)).0,
            OTHER_UID,
            "squatter made no {sub}/"
        );
    }

    let msg = expect_untrusted(AwmNode::open(&e.settings, "awmd"), root, "root", 0);
    assert!(msg.contains("mode 1777"), "{msg}");

    std::fs::set_permissions(root, std::fs::Permissions::from_mode(0o755)).unwrap();
    let msg = expect_untrusted(
        AwmNode::open(&e.settings, "awmd"),
        &root.join("nodes"),
        "node directory",
        OTHER_UID,
    );
    assert!(msg.contains("owned by another user"), "{msg}");

    // With nodes/ handed back, services/ is still the squatter's.
    std::os::unix::fs::chown(root.join("nodes"), Some(0), Some(0)).unwrap();
    expect_untrusted(
        AwmNode::open(&e.settings, "awmd"),
        &root.join("services"),
        "service directory",
        OTHER_UID,
    );
    // Give nodes/ back so that the squatter can remove its node when it exits.
    std::os::unix::fs::chown(root.join("nodes"), Some(OTHER_UID), Some(OTHER_UID)).unwrap();
}

/// A root directory (or a parent of it) that another user created before awm, e.g. a guessed
/// `AWM_IPC_ROOT` under /tmp.
#[test]
fn a_root_or_parent_owned_by_another_user_is_refused() {
    if !can_use_second_uid("a_root_or_parent_owned_by_another_user_is_refused") {
        return;
    }
    let e = env("owner");
    let root = &e.settings.root_path;
    mkdir_mode(root, 0o755);
    std::os::unix::fs::chown(root, Some(OTHER_UID), Some(OTHER_UID)).unwrap();
    let msg = expect_untrusted(AwmNode::open(&e.settings, "awmd"), root, "root", OTHER_UID);
    assert!(msg.contains("owned by another user"), "{msg}");
    assert!(msg.contains("mode 0755"), "{msg}");

    let parent: PathBuf = e.dir.path().join("theirs");
    mkdir_mode(&parent, 0o755);
    std::os::unix::fs::chown(&parent, Some(OTHER_UID), Some(OTHER_UID)).unwrap();
    let settings = IpcSettings::new(parent.join("iceoryx2"), e.settings.namespace.clone());
    expect_untrusted(
        AwmNode::open(&settings, "awmd"),
        &parent,
        "root's parent",
        OTHER_UID,
    );
}

/// A member of the root's group (here: group `nogroup`, mode 0770, like the units' shared root)
/// with another uid creates awm's services first. The daemon must refuse to join them, naming
/// the service, instead of publishing into (or listening on) the squatter's service.
#[test]
fn a_service_created_by_another_user_is_refused() {
    if !can_use_second_uid("a_service_created_by_another_user_is_refused") {
        return;
    }
    let e = env("service");
    let root = &e.settings.root_path;
    mkdir_mode(root, 0o770);
    for sub in ["nodes", "services"] {
        mkdir_mode(&root.join(sub), 0o770);
    }
    for p in [root.clone(), root.join("nodes"), root.join("services")] {
        std::os::unix::fs::chown(&p, Some(0), Some(OTHER_UID)).unwrap();
    }
    let _squatter = Squatter::start("awm_services", &e.settings);

    // The tree itself is acceptable (root-owned, group-shared): start-up gets past the node.
    let node = AwmNode::open(&e.settings, "awmd").unwrap();
    let name = ServiceName::new(&e.settings.service_name("twist_cmd")).unwrap();
    let file = services::static_config_path(node.node().config(), &services::service_hash(&name));
    assert_eq!(
        owner_and_mode(&file).0,
        OTHER_UID,
        "squatter made no service"
    );

    let full = e.settings.service_name("twist_cmd");
    for (service, r) in [
        (full.clone(), services::twist_cmd(&node).map(drop)),
        (
            e.settings.service_name("camera"),
            services::camera(&node).map(drop),
        ),
    ] {
        let Err(err) = r else {
            panic!("opening {service}, squatted by uid {OTHER_UID}, succeeded");
        };
        let msg = err.to_string();
        match &err {
            IpcError::ServiceSquatted {
                service: s,
                owner,
                path,
                ..
            } => {
                assert_eq!(s, &service, "{msg}");
                assert_eq!(*owner, OTHER_UID, "{msg}");
                assert!(path.starts_with(root.join("services")), "{msg}");
            }
            other => panic!("expected ServiceSquatted for {service}, got {other:?}: {msg}"),
        }
        assert!(msg.contains(&service), "{msg}");
        assert!(msg.contains(&format!("uid {OTHER_UID}")), "{msg}");
    }
    // A service nobody squatted still opens.
    services::heartbeat(&node).unwrap();
}

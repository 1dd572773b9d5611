//! The iceoryx2 configuration every awm process uses, and the start-up cleanup of dead nodes.
//!
//! iceoryx2 keeps its node and service bookkeeping in files under `global.root-path` (default
//! `/tmp/iceoryx2/`) and the payload memory in `/dev/shm`. A systemd unit with `PrivateTmp=yes`
//! gets its own `/tmp`, so with the default root path `awmd` would create services its peers can
//! never see. awm therefore never uses `/tmp`: the root path is [`DEFAULT_ROOT_PATH`]
//! (`/run/awm/iceoryx2/`), which `PrivateTmp=` does not touch and which is a tmpfs (emptied at
//! boot, like the shared memory it describes). `AWM_IPC_ROOT` overrides it, for development as a
//! non-root user or for tests; every process of one system must see the same value.
//!
//! The default is fixed, not "whatever is writable": a fallback chosen per process would let a
//! root daemon and a non-root driver silently pick different directories.

use std::path::{Path, PathBuf};
use std::time::Duration;

use iceoryx2::config::Config;
use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::prelude::{
    CallbackProgression, Node, NodeBuilder, NodeName, SemanticString, SignalHandlingMode,
};

use crate::{IpcError, Svc};

/// Root directory of awm's iceoryx2 state unless `AWM_IPC_ROOT` says otherwise.
pub const DEFAULT_ROOT_PATH: &str = "/run/awm/iceoryx2/";
/// Environment variable overriding [`DEFAULT_ROOT_PATH`].
pub const ROOT_PATH_ENV: &str = "AWM_IPC_ROOT";
/// Prefix of every awm service name (`awm/twist_cmd`, ...).
pub const DEFAULT_NAMESPACE: &str = "awm";
/// Environment variable overriding [`DEFAULT_NAMESPACE`] (tests, two robots on one host).
pub const NAMESPACE_ENV: &str = "AWM_IPC_NAMESPACE";

/// Where awm's iceoryx2 state lives and how its services are named.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IpcSettings {
    /// iceoryx2 `global.root-path`.
    pub root_path: PathBuf,
    /// First component of every service name.
    pub namespace: String,
    /// Let iceoryx2 install its SIGINT/SIGTERM handlers (off by default: the awm processes handle
    /// their own signals).
    pub iceoryx_signal_handlers: bool,
    /// Keep iceoryx2's own dead-node cleanup when a node is created, dropped or a service is
    /// opened (on by default; tests turn it off to observe stale state).
    pub iceoryx_auto_cleanup: bool,
}

impl Default for IpcSettings {
    fn default() -> Self {
        Self {
            root_path: PathBuf::from(DEFAULT_ROOT_PATH),
            namespace: DEFAULT_NAMESPACE.to_string(),
            iceoryx_signal_handlers: false,
            iceoryx_auto_cleanup: true,
        }
    }
}

impl IpcSettings {
    /// The defaults, with `AWM_IPC_ROOT` / `AWM_IPC_NAMESPACE` applied when set and non-empty.
    pub fn from_env() -> Self {
        let mut s = Self::default();
        if let Some(v) = std::env::var_os(ROOT_PATH_ENV).filter(|v| !v.is_empty()) {
            s.root_path = PathBuf::from(v);
        }
        if let Ok(v) = std::env::var(NAMESPACE_ENV)
            && !v.is_empty()
        {
            s.namespace = v;
        }
        s
    }

    /// Settings with an explicit root path and namespace (tests).
    pub fn new(root_path: impl Into<PathBuf>, namespace: impl Into<String>) -> Self {
        Self {
            root_path: root_path.into(),
            namespace: namespace.into(),
            ..Self::default()
        }
    }

    /// `<namespace>/<suffix>`.
    pub fn service_name(&self, suffix: &str) -> String {
        format!("{}/{suffix}", self.namespace)
    }

    /// The root path as iceoryx2 wants it: absolute, ending in `/`.
    fn root_str(&self) -> Result<String, IpcError> {
        let bad = |why: &str| IpcError::BadName {
            what: "root path",
            value: self.root_path.display().to_string(),
            why: why.to_string(),
        };
        let s = self.root_path.to_str().ok_or_else(|| bad("not UTF-8"))?;
        if !self.root_path.is_absolute() {
            return Err(bad("not absolute"));
        }
        Ok(if s.ends_with('/') {
            s.to_string()
        } else {
            format!("{s}/")
        })
    }

    /// The iceoryx2 config: iceoryx2's built-in defaults (no config file is read, so a stray
    /// `iceoryx2.toml` cannot make peers disagree) with `global.root-path` set.
    pub fn iceoryx_config(&self) -> Result<Config, IpcError> {
        let root = self.root_str()?;
        let path =
            iceoryx2::prelude::Path::new(root.as_bytes()).map_err(|e| IpcError::BadName {
                what: "root path",
                value: root.clone(),
                why: format!("{e:?}"),
            })?;
        let mut config = Config::default();
        config.global.set_root_path(&path);
        config.global.node.cleanup_dead_nodes_on_creation = self.iceoryx_auto_cleanup;
        config.global.node.cleanup_dead_nodes_on_destruction = self.iceoryx_auto_cleanup;
        config.global.service.cleanup_dead_nodes_on_open = self.iceoryx_auto_cleanup;
        Ok(config)
    }

    /// Creates the root directory (and missing parents) if missing, with mode
    /// [`CREATED_ROOT_MODE`] (owner only), then checks that the tree is this user's:
    /// [`check_root_tree`]. A directory made by systemd (`RuntimeDirectory=`, tmpfiles) keeps the
    /// mode it was given and must pass the same check.
    pub fn ensure_root_dir(&self) -> Result<(), IpcError> {
        use std::os::unix::fs::DirBuilderExt;
        let p: &Path = &self.root_path;
        if std::fs::symlink_metadata(p).is_err() {
            std::fs::DirBuilder::new()
                .recursive(true)
                .mode(CREATED_ROOT_MODE)
                .create(p)
                .map_err(|source| IpcError::RootDir {
                    path: p.to_path_buf(),
                    source,
                })?;
        }
        check_root_tree(p)
    }
}

/// Mode of a root directory (and of its missing parents) that [`IpcSettings::ensure_root_dir`]
/// creates itself: owner only. A root shared by a group is made by systemd
/// (`RuntimeDirectoryMode=0770`, see `daemon/systemd/`).
pub const CREATED_ROOT_MODE: u32 = 0o700;

/// The effective uid of this process.
pub(crate) fn euid() -> u32 {
    // SAFETY: geteuid(2) has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

fn stat(path: &Path, follow: bool) -> Result<Option<std::fs::Metadata>, IpcError> {
    let r = if follow {
        std::fs::metadata(path)
    } else {
        std::fs::symlink_metadata(path)
    };
    match r {
        Ok(m) => Ok(Some(m)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(IpcError::Inspect {
            path: path.to_path_buf(),
            source,
        }),
    }
}

/// One directory of the iceoryx2 tree: a directory (not a symlink unless `follow`), owned by
/// this process's effective uid or by root, and not writable by users outside its owner and
/// group (`sticky_ok`: unless the sticky bit is set, like `/tmp`, for parents only).
fn check_dir(
    what: &'static str,
    path: &Path,
    meta: &std::fs::Metadata,
    sticky_ok: bool,
) -> Result<(), IpcError> {
    use std::os::unix::fs::MetadataExt;
    let me = euid();
    let untrusted = |why: &'static str| IpcError::UntrustedDir {
        what,
        path: path.to_path_buf(),
        owner: meta.uid(),
        mode: meta.mode() & 0o7777,
        euid: me,
        why,
    };
    if !meta.is_dir() {
        return Err(untrusted("not a directory"));
    }
    if meta.uid() != me && meta.uid() != 0 {
        return Err(untrusted("owned by another user"));
    }
    let others_write = meta.mode() & 0o002 != 0;
    let sticky = meta.mode() & 0o1000 != 0;
    if others_write && !(sticky_ok && sticky) {
        return Err(untrusted("writable by users outside its owner and group"));
    }
    Ok(())
}

/// Checks that nobody but this user (and its group, and root) can have planted or can change
/// awm's iceoryx2 state under `root`, which must exist:
///
/// * `root` itself, and its `nodes/` and `services/` subfolders where they exist (iceoryx2 makes
///   them), must be directories owned by this process's effective uid or by root, and not
///   writable by other users (sticky or not: in a world-writable root anybody can create
///   `nodes/` first and lock every awm process out);
/// * every parent of `root` must be owned by this uid or root and, if others may write to it,
///   be sticky like `/tmp` (else its owner could swap `root` for a directory of their own).
///
/// The error names the path, its owner and its mode.
pub fn check_root_tree(root: &Path) -> Result<(), IpcError> {
    let real = std::fs::canonicalize(root).map_err(|source| IpcError::Inspect {
        path: root.to_path_buf(),
        source,
    })?;
    let meta = stat(&real, true)?.ok_or_else(|| IpcError::Inspect {
        path: real.clone(),
        source: std::io::ErrorKind::NotFound.into(),
    })?;
    for parent in real.ancestors().skip(1) {
        if let Some(m) = stat(parent, true)? {
            check_dir("root's parent", parent, &m, true)?;
        }
    }
    check_dir("root", &real, &meta, false)?;
    let defaults = Config::default();
    for (what, sub) in [
        ("node directory", defaults.global.node.directory),
        ("service directory", defaults.global.service.directory),
    ] {
        let p = real.join(sub.to_string());
        if let Some(m) = stat(&p, false)? {
            check_dir(what, &p, &m, false)?;
        }
    }
    Ok(())
}

/// A node of a dead process whose resources were (or could not be) removed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeadNode {
    /// iceoryx2's node id.
    pub id: String,
    /// Process id of the dead owner, if its details were readable.
    pub pid: Option<i32>,
    /// Node name, if readable.
    pub name: Option<String>,
    /// `Ok` when removed (or already removed by another process), else iceoryx2's error.
    pub result: Result<(), iceoryx2::node::NodeCleanupFailure>,
}

/// What [`cleanup_dead_nodes`] found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CleanupReport {
    /// Nodes whose process is alive.
    pub alive: usize,
    /// Nodes of dead processes, with the outcome of removing their resources.
    pub dead: Vec<DeadNode>,
    /// Nodes this process may not inspect, or in an inconsistent state.
    pub inaccessible: usize,
}

impl CleanupReport {
    /// Dead nodes whose resources were removed.
    pub fn removed(&self) -> usize {
        self.dead.iter().filter(|d| d.result.is_ok()).count()
    }
}

/// Lists every node under `config`'s root path and removes the resources (node files, port slots
/// in services, services nobody else uses) of those whose process died without cleaning up, e.g.
/// after SIGKILL or a crash. Safe to run while peers are alive: only dead nodes are touched, and
/// iceoryx2 serialises concurrent cleaners.
pub fn cleanup_dead_nodes(config: &Config) -> Result<CleanupReport, IpcError> {
    let mut report = CleanupReport::default();
    let mut dead = Vec::new();
    Node::<Svc>::list(config, |state| {
        match state {
            NodeState::Alive(_) => report.alive += 1,
            NodeState::Dead(view) => dead.push(view),
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => report.inaccessible += 1,
        }
        CallbackProgression::Continue
    })
    .map_err(|source| IpcError::NodeList {
        root: config.global.root_path().to_string(),
        source,
    })?;
    for view in dead {
        let id = view.id().to_string();
        let (pid, name) = match view.details() {
            Some(d) => (
                Some(d.process_id().value()),
                Some(d.name().as_str().to_string()),
            ),
            None => (None, None),
        };
        let result = match view.blocking_remove_stale_resources(Duration::from_secs(1)) {
            Err(iceoryx2::node::NodeCleanupFailure::ResourcesAlreadyCleanedUp) => Ok(()),
            r => r,
        };
        report.dead.push(DeadNode {
            id,
            pid,
            name,
            result,
        });
    }
    Ok(report)
}

/// An awm process's iceoryx2 node, created with the awm config after removing dead nodes.
#[derive(Debug)]
pub struct AwmNode {
    node: Node<Svc>,
    settings: IpcSettings,
    cleanup: CleanupReport,
}

impl AwmNode {
    /// The start-up call of every awm process: creates the root directory if needed, removes the
    /// resources of dead nodes ([`cleanup_dead_nodes`]), then creates a node named `name`.
    pub fn open(settings: &IpcSettings, name: &str) -> Result<Self, IpcError> {
        settings.ensure_root_dir()?;
        let config = settings.iceoryx_config()?;
        let cleanup = cleanup_dead_nodes(&config)?;
        Self::create(settings, &config, name, cleanup)
    }

    /// Like [`open`](Self::open) but without the dead-node cleanup (tests that observe stale
    /// state).
    pub fn open_without_cleanup(settings: &IpcSettings, name: &str) -> Result<Self, IpcError> {
        settings.ensure_root_dir()?;
        let config = settings.iceoryx_config()?;
        Self::create(settings, &config, name, CleanupReport::default())
    }

    fn create(
        settings: &IpcSettings,
        config: &Config,
        name: &str,
        cleanup: CleanupReport,
    ) -> Result<Self, IpcError> {
        let node_name = NodeName::new(name).map_err(|e| IpcError::BadName {
            what: "node name",
            value: name.to_string(),
            why: format!("{e:?}"),
        })?;
        let mode = if settings.iceoryx_signal_handlers {
            SignalHandlingMode::HandleTerminationRequests
        } else {
            SignalHandlingMode::Disabled
        };
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(config)
            .signal_handling_mode(mode)
            .create::<Svc>()
            .map_err(|source| IpcError::Node {
                name: name.to_string(),
                root: config.global.root_path().to_string(),
                source,
            })?;
        Ok(Self {
            node,
            settings: settings.clone(),
            cleanup,
        })
    }

    /// The iceoryx2 node.
    pub fn node(&self) -> &Node<Svc> {
        &self.node
    }

    /// The settings it was opened with.
    pub fn settings(&self) -> &IpcSettings {
        &self.settings
    }

    /// What the start-up cleanup removed.
    pub fn cleanup_report(&self) -> &CleanupReport {
        &self.cleanup
    }

    /// Runs [`cleanup_dead_nodes`] again (e.g. when a peer's heartbeat stops).
    pub fn cleanup_dead_nodes(&self) -> Result<CleanupReport, IpcError> {
        cleanup_dead_nodes(self.node.config())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn root_path_is_normalised_and_validated() {
        let s = IpcSettings::new("/run/x/ice", "t");
        let c = s.iceoryx_config().unwrap();
        assert_eq!(c.global.root_path().to_string(), "/run/x/ice/");
        assert!(IpcSettings::new("rel/path", "t").iceoryx_config().is_err());
        assert_eq!(s.service_name("twist_cmd"), "t/twist_cmd");
        let d = IpcSettings::default();
        assert_eq!(d.root_path, PathBuf::from(DEFAULT_ROOT_PATH));
        assert_eq!(d.service_name("twist_cmd"), "awm/twist_cmd");
    }
}

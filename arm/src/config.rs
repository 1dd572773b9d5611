//! The driver's TOML configuration (`awm-arm --config FILE`). Every table and field is optional
//! (defaults below) but two: the backend must be named (`[driver] backend` or `awm-arm
//! --backend`; the driver never picks one by itself), and the kortex backend needs a `[kortex]`
//! table ([`Config::check_backend`]). Unknown fields are errors, and a malformed file names the
//! field and the file.
//!
//! ```toml
//! [driver]
//! backend = "mock"            # or "kortex" (no default); `awm-arm --backend` overrides it
//! node_name = "awm-arm"
//! loop_rate_hz = 200          # poll + ArmState publish rate
//! streamer_period_ms = 25     # awmd's twist period (40 Hz); a command older than 2 periods is dead
//! heartbeat_timeout_ms = 60   # heartbeat older than this → dead-man stop
//!
//! [mock]
//! rate_hz = 1000              # internal integration rate
//! latency_ms = 5              # a command takes effect this long after it was received
//! max_linear_velocity = [0.5, 0.5, 0.5]         # m/s per base axis
//! max_angular_velocity = [1.0, 1.0, 1.0]        # rad/s
//! max_linear_acceleration = [2.6, 2.6, 2.6]     # m/s², also the braking (a Gen3's, README)
//! max_angular_acceleration = [5.2, 5.2, 5.2]    # rad/s²
//! initial_position = [0.4, 0.0, 0.3]            # m, base frame
//! initial_orientation = [0.0, 0.0, 0.0, 1.0]    # [x, y, z, w]
//!
//! [kortex]                    # see `KortexConfig` and arm/config/kortex.toml
//! address = "192.168.1.10"
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::ArmError;

/// The whole file.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// `[driver]`.
    pub driver: DriverConfig,
    /// `[mock]`: the mock backend.
    pub mock: MockConfig,
    /// `[kortex]`: the Kinova Gen3 backend; `None` when the file has no `[kortex]` table (which
    /// the kortex backend refuses: [`Config::check_backend`]).
    pub kortex: Option<KortexConfig>,
}

/// Which [`Backend`](crate::Backend) drives the arm (`[driver] backend`, or `--backend`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    /// [`MockBackend`](crate::MockBackend): a simulated arm inside the driver.
    Mock,
    /// [`KortexBackend`](crate::KortexBackend): a Kinova Gen3 (or `awm-kortex-sim`) over the
    /// Kortex protocol.
    Kortex,
}

impl BackendKind {
    /// The name in the config file and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Mock => "mock",
            Self::Kortex => "kortex",
        }
    }
}

impl std::str::FromStr for BackendKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "mock" => Ok(Self::Mock),
            "kortex" => Ok(Self::Kortex),
            _ => Err(format!(
                "unknown backend `{s}` (expected `mock` or `kortex`)"
            )),
        }
    }
}

/// `[driver]`: loop rate and dead-man thresholds.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriverConfig {
    /// The backend; no default: `None` until the file or `--backend` names one, and
    /// [`Config::check_backend`] refuses to run without it.
    pub backend: Option<BackendKind>,
    /// iceoryx2 node name.
    pub node_name: String,
    /// Rate of the driver loop (receive, dead-man check, ArmState publish), Hz.
    pub loop_rate_hz: f64,
    /// awmd's command period, ms. A command older than 2 periods is stale.
    pub streamer_period_ms: u64,
    /// A heartbeat older than this stops the arm, ms.
    pub heartbeat_timeout_ms: u64,
}

impl Default for DriverConfig {
    fn default() -> Self {
        Self {
            backend: None,
            node_name: "awm-arm".to_string(),
            loop_rate_hz: 200.0,
            streamer_period_ms: 25,
            heartbeat_timeout_ms: 60,
        }
    }
}

impl DriverConfig {
    /// The command age limit: two streamer periods, ns.
    pub fn max_command_age_ns(&self) -> u64 {
        2 * self.streamer_period_ms * 1_000_000
    }

    /// [`heartbeat_timeout_ms`](Self::heartbeat_timeout_ms) in ns.
    pub fn heartbeat_timeout_ns(&self) -> u64 {
        self.heartbeat_timeout_ms * 1_000_000
    }

    /// The loop period, ns.
    pub fn loop_period_ns(&self) -> u64 {
        (1e9 / self.loop_rate_hz).round() as u64
    }
}

/// `[mock]`: the mock backend's model.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct MockConfig {
    /// Integration rate, Hz.
    pub rate_hz: f64,
    /// Command latency, ms.
    pub latency_ms: u64,
    /// Per base axis, m/s.
    pub max_linear_velocity: [f64; 3],
    /// Per base axis, rad/s.
    pub max_angular_velocity: [f64; 3],
    /// Per base axis, m/s²; also the deceleration of a stop. Default 2.6: a Gen3's tool
    /// under its actuators' 5.2 rad/s² (297.94 deg/s²) at a 0.5 m lever (arm/README.md).
    pub max_linear_acceleration: [f64; 3],
    /// Per base axis, rad/s²; also the deceleration of a stop. Default 5.2: the Gen3's
    /// acceleration limit of its large actuators (arm/README.md).
    pub max_angular_acceleration: [f64; 3],
    /// Start position, m.
    pub initial_position: [f64; 3],
    /// Start orientation, unit quaternion `[x, y, z, w]`.
    pub initial_orientation: [f64; 4],
    /// Rigid stops of the environment, per base axis, m: the tool position cannot go below
    /// `stop_min_m` or above `stop_max_m` (e.g. a dispenser's face that the tool presses a
    /// button against); pushing into one stops that axis, and the measured velocity along it
    /// is zero. Default: none (±infinity; TOML writes `inf`).
    pub stop_min_m: [f64; 3],
    /// See `stop_min_m`.
    pub stop_max_m: [f64; 3],
}

impl Default for MockConfig {
    fn default() -> Self {
        Self {
            rate_hz: 1000.0,
            latency_ms: 5,
            max_linear_velocity: [0.5; 3],
            max_angular_velocity: [1.0; 3],
            max_linear_acceleration: [2.6; 3],
            max_angular_acceleration: [5.2; 3],
            initial_position: [0.4, 0.0, 0.3],
            initial_orientation: [0.0, 0.0, 0.0, 1.0],
            stop_min_m: [f64::NEG_INFINITY; 3],
            stop_max_m: [f64::INFINITY; 3],
        }
    }
}

/// Where the Kortex backend reads the arm's state from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FeedbackChannel {
    /// `BaseCyclic.RefreshFeedback` over UDP (port 10001, its own session): pose, measured
    /// twist, arm state and fault banks; the arm's real-time channel.
    Udp,
    /// The same `BaseCyclic.RefreshFeedback` over the TCP session (port 10000; the arm refreshes
    /// it every 25 ms), for networks where UDP is filtered.
    Tcp,
}

/// `kortex.admittance`: kinesthetic teaching, the arm guided by hand (PROTOCOL.md 12).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Admittance {
    /// Normal operation: the driver streams the daemon's twists (the default).
    #[default]
    Off,
    /// `Base.SetAdmittance(CARTESIAN)` after every connect: the operator moves the tool by hand,
    /// ArmState (mode `Guided`) carries the measured pose and twist, and **no twist is ever
    /// sent** (every command is refused and counted). On shutdown the driver leaves admittance
    /// (`SetAdmittance(UNSPECIFIED)`, then zero twist + `Stop`) so the arm holds.
    Cartesian,
}

/// `[kortex]`: the Kinova Gen3 backend (`awm_kortex` client). Every field is optional.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct KortexConfig {
    /// The arm's IP address (factory default 192.168.1.10).
    pub address: String,
    /// TCP port (every service), 10000 on a real arm.
    pub tcp_port: u16,
    /// UDP port (Session and BaseCyclic), 10001 on a real arm.
    pub udp_port: u16,
    /// `CreateSession` user name.
    pub username: String,
    /// `CreateSession` password.
    pub password: String,
    /// The arm forgets a session after this long without frames, ms.
    pub session_inactivity_timeout_ms: u64,
    /// The arm stops motion commanded by a session after this long without frames, ms. The
    /// second line behind the driver's dead-man: it bounds how long the arm moves if awm-arm
    /// dies or hangs. Must be > 0 and ≥ 2 × `keep_alive_interval_ms`.
    pub connection_inactivity_timeout_ms: u64,
    /// How long one RPC may take before the link is considered lost, ms.
    pub rpc_timeout_ms: u64,
    /// TCP connect timeout, ms.
    pub connect_timeout_ms: u64,
    /// The driver loop sends `KeepAlive` when the session was idle this long, ms.
    pub keep_alive_interval_ms: u64,
    /// First delay between reconnect attempts, ms; doubled after each failure.
    pub reconnect_backoff_min_ms: u64,
    /// Longest delay between reconnect attempts, ms.
    pub reconnect_backoff_max_ms: u64,
    /// Put the arm in single-level servoing on every connect, if it is not (twist commands
    /// need it). Off: a wrong mode is reported as an error instead.
    pub set_single_level_servoing: bool,
    /// Feedback channel: `"udp"` or `"tcp"`.
    pub feedback: FeedbackChannel,
    /// Read the arm's Cartesian soft limits on every connect and saturate each twist to them
    /// (PROTOCOL.md 9.4: a client should clamp below the limits itself).
    pub clamp_to_soft_limits: bool,
    /// Kinesthetic teaching: `"off"` (default) or `"cartesian"` (see [`Admittance`]).
    pub admittance: Admittance,
}

impl Default for KortexConfig {
    fn default() -> Self {
        Self {
            address: "192.168.1.10".to_string(),
            tcp_port: 10000,
            udp_port: 10001,
            username: "admin".to_string(),
            password: "admin".to_string(),
            session_inactivity_timeout_ms: 35_000,
            connection_inactivity_timeout_ms: 1_000,
            rpc_timeout_ms: 250,
            connect_timeout_ms: 500,
            keep_alive_interval_ms: 150,
            reconnect_backoff_min_ms: 100,
            reconnect_backoff_max_ms: 2_000,
            set_single_level_servoing: true,
            feedback: FeedbackChannel::Udp,
            clamp_to_soft_limits: true,
            admittance: Admittance::Off,
        }
    }
}

impl KortexConfig {
    /// Range checks; `file` is named in the error.
    pub fn validate(&self, file: &Path) -> Result<(), ArmError> {
        if self.address.parse::<std::net::IpAddr>().is_err() {
            return Err(invalid(
                file,
                "kortex.address",
                format!("{:?} is not an IP address", self.address),
            ));
        }
        if self.tcp_port == 0 {
            return Err(invalid(file, "kortex.tcp_port", "must not be 0"));
        }
        if self.udp_port == 0 {
            return Err(invalid(file, "kortex.udp_port", "must not be 0"));
        }
        if self.username.is_empty() {
            return Err(invalid(file, "kortex.username", "must not be empty"));
        }
        let range = |field: &'static str, v: u64, lo: u64, hi: u64| {
            if (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(invalid(file, field, format!("{v} must be {lo}..={hi}")))
            }
        };
        range(
            "kortex.session_inactivity_timeout_ms",
            self.session_inactivity_timeout_ms,
            1,
            u64::from(u32::MAX),
        )?;
        range(
            "kortex.connection_inactivity_timeout_ms",
            self.connection_inactivity_timeout_ms,
            1,
            60_000,
        )?;
        range("kortex.rpc_timeout_ms", self.rpc_timeout_ms, 1, 10_000)?;
        range(
            "kortex.connect_timeout_ms",
            self.connect_timeout_ms,
            1,
            10_000,
        )?;
        range(
            "kortex.keep_alive_interval_ms",
            self.keep_alive_interval_ms,
            1,
            10_000,
        )?;
        if 2 * self.keep_alive_interval_ms > self.connection_inactivity_timeout_ms {
            return Err(invalid(
                file,
                "kortex.keep_alive_interval_ms",
                format!(
                    "{} must be at most half of connection_inactivity_timeout_ms ({})",
                    self.keep_alive_interval_ms, self.connection_inactivity_timeout_ms
                ),
            ));
        }
        range(
            "kortex.reconnect_backoff_min_ms",
            self.reconnect_backoff_min_ms,
            1,
            60_000,
        )?;
        range(
            "kortex.reconnect_backoff_max_ms",
            self.reconnect_backoff_max_ms,
            self.reconnect_backoff_min_ms,
            600_000,
        )?;
        Ok(())
    }
}

fn invalid(file: &Path, field: &'static str, why: impl Into<String>) -> ArmError {
    ArmError::ConfigInvalid {
        path: file.to_path_buf(),
        field,
        why: why.into(),
    }
}

fn positive(file: &Path, field: &'static str, v: &[f64]) -> Result<(), ArmError> {
    match v.iter().find(|x| !(x.is_finite() && **x > 0.0)) {
        None => Ok(()),
        Some(x) => Err(invalid(file, field, format!("{x} must be finite and > 0"))),
    }
}

impl MockConfig {
    /// Rejects non-positive rates and limits and a non-unit quaternion. `file` is named in the
    /// error.
    pub fn validate(&self, file: &Path) -> Result<(), ArmError> {
        positive(file, "mock.rate_hz", &[self.rate_hz])?;
        positive(file, "mock.max_linear_velocity", &self.max_linear_velocity)?;
        positive(
            file,
            "mock.max_angular_velocity",
            &self.max_angular_velocity,
        )?;
        positive(
            file,
            "mock.max_linear_acceleration",
            &self.max_linear_acceleration,
        )?;
        positive(
            file,
            "mock.max_angular_acceleration",
            &self.max_angular_acceleration,
        )?;
        if !self.initial_position.iter().all(|x| x.is_finite()) {
            return Err(invalid(file, "mock.initial_position", "must be finite"));
        }
        let n = self
            .initial_orientation
            .iter()
            .map(|x| x * x)
            .sum::<f64>()
            .sqrt();
        if !n.is_finite() || (n - 1.0).abs() > 1e-6 {
            return Err(invalid(
                file,
                "mock.initial_orientation",
                format!("quaternion norm {n} is not 1"),
            ));
        }
        if self.latency_ms > 10_000 {
            return Err(invalid(file, "mock.latency_ms", "must be ≤ 10000"));
        }
        for i in 0..3 {
            let (lo, hi, p) = (
                self.stop_min_m[i],
                self.stop_max_m[i],
                self.initial_position[i],
            );
            if lo.is_nan() || hi.is_nan() || lo >= hi {
                return Err(invalid(
                    file,
                    "mock.stop_min_m",
                    format!("axis {i}: the stops [{lo}, {hi}] must be ordered, min < max"),
                ));
            }
            if !(lo..=hi).contains(&p) {
                return Err(invalid(
                    file,
                    "mock.initial_position",
                    format!("axis {i}: {p} lies outside the stops [{lo}, {hi}]"),
                ));
            }
        }
        Ok(())
    }
}

impl Config {
    /// Reads and validates `path`.
    pub fn load(path: &Path) -> Result<Self, ArmError> {
        let text = std::fs::read_to_string(path).map_err(|source| ArmError::ConfigRead {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses and validates `text`; `path` is only used in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ArmError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ArmError::ConfigParse {
            path: path.to_path_buf(),
            field: error_field(text, &e),
            source: Box::new(e),
        })?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// Range checks of every field; `file` is named in the error.
    pub fn validate(&self, file: &Path) -> Result<(), ArmError> {
        let d = &self.driver;
        positive(file, "driver.loop_rate_hz", &[d.loop_rate_hz])?;
        if d.loop_rate_hz > 10_000.0 {
            return Err(invalid(file, "driver.loop_rate_hz", "must be ≤ 10000"));
        }
        if d.streamer_period_ms == 0 || d.streamer_period_ms > 1_000 {
            return Err(invalid(
                file,
                "driver.streamer_period_ms",
                "must be 1..=1000",
            ));
        }
        if d.heartbeat_timeout_ms == 0 || d.heartbeat_timeout_ms > 10_000 {
            return Err(invalid(
                file,
                "driver.heartbeat_timeout_ms",
                "must be 1..=10000",
            ));
        }
        if d.node_name.is_empty() {
            return Err(invalid(file, "driver.node_name", "must not be empty"));
        }
        self.mock.validate(file)?;
        match &self.kortex {
            Some(k) => k.validate(file),
            None => Ok(()),
        }
    }

    /// The backend to run, once the file and `--backend` have had their say: an error naming
    /// `file` when none is named (`driver.backend`), or when it is `kortex` and the file has no
    /// `[kortex]` table (the arm's address and credentials must be written down, never assumed).
    pub fn check_backend(&self, file: &Path) -> Result<BackendKind, ArmError> {
        match self.driver.backend {
            None => Err(invalid(
                file,
                "driver.backend",
                "no backend named: set `backend = \"mock\"` or `\"kortex\"` in [driver], or \
                 pass --backend mock|kortex",
            )),
            Some(BackendKind::Kortex) => self.kortex_section(file).map(|_| BackendKind::Kortex),
            Some(BackendKind::Mock) => Ok(BackendKind::Mock),
        }
    }

    /// The `[kortex]` table, or an error naming `file` and the missing section.
    pub fn kortex_section(&self, file: &Path) -> Result<&KortexConfig, ArmError> {
        self.kortex.as_ref().ok_or_else(|| {
            invalid(
                file,
                "kortex",
                "backend kortex needs the [kortex] section (the arm's address, ports and \
                 credentials; every key with its default: arm/config/kortex.toml), and there \
                 is none",
            )
        })
    }

    /// The defaults, for running without a file.
    pub fn defaults() -> Self {
        Self::default()
    }
}

/// The dotted key the TOML error points at (`driver.loop_rate_hz`), from the error's span, or
/// the unknown field's name; `"?"` when neither is available.
fn error_field(text: &str, e: &toml::de::Error) -> String {
    let msg = e.message();
    if let Some(rest) = msg.strip_prefix("unknown field `")
        && let Some(end) = rest.find('`')
    {
        return rest[..end].to_string();
    }
    let Some(span) = e.span() else {
        return "?".to_string();
    };
    // Walk the lines up to the span: the last `[table]` header and the key on the span's line.
    let mut table = String::new();
    let mut key = String::new();
    let mut offset = 0;
    for line in text.split_inclusive('\n') {
        let trimmed = line.trim();
        if trimmed.starts_with('[') && !trimmed.starts_with("[[") {
            if offset <= span.start {
                table = trimmed
                    .trim_matches(|c| c == '[' || c == ']')
                    .trim()
                    .to_string();
            }
        } else if offset <= span.start
            && span.start < offset + line.len()
            && let Some((k, _)) = trimmed.split_once('=')
        {
            key = k.trim().to_string();
        }
        offset += line.len();
        if offset > span.start {
            break;
        }
    }
    match (table.is_empty(), key.is_empty()) {
        (_, true) if !table.is_empty() => table,
        (true, false) => key,
        (false, false) => format!("{table}.{key}"),
        _ => "?".to_string(),
    }
}

/// The path shown for a run without `--config`.
pub fn builtin_path() -> PathBuf {
    PathBuf::from("<built-in defaults>")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<Config, ArmError> {
        Config::parse(s, Path::new("/etc/awm/arm.toml"))
    }

    #[test]
    fn a_config_round_trips_through_its_toml_text() {
        let kortex = include_str!("../config/kortex.toml");
        let mut stops = Config::default();
        stops.mock.stop_max_m = [0.612, f64::INFINITY, f64::INFINITY];
        stops.mock.initial_position = [0.45, -0.08, 0.42];
        for cfg in [parse("").unwrap(), parse(kortex).unwrap(), stops] {
            let text = toml::to_string(&cfg).unwrap();
            assert_eq!(parse(&text).unwrap(), cfg, "{text}");
        }
    }

    #[test]
    fn empty_file_is_the_defaults_but_names_no_backend() {
        let c = parse("").unwrap();
        assert_eq!(c, Config::default());
        assert_eq!(Config::default().driver.max_command_age_ns(), 50_000_000);
        // An empty file is no deployment: neither backend is chosen for it.
        let e = c
            .check_backend(Path::new("/etc/awm/arm.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("driver.backend") && e.contains("/etc/awm/arm.toml"),
            "{e}"
        );
    }

    #[test]
    fn the_kortex_backend_needs_its_section() {
        let file = Path::new("/etc/awm/arm.toml");
        for text in [
            "[driver]\nbackend = \"kortex\"\n",
            "[mock]\nlatency_ms = 5\n",
            "",
        ] {
            let mut c = parse(text).unwrap();
            c.driver.backend = Some(BackendKind::Kortex); // as --backend kortex does
            let e = c.check_backend(file).unwrap_err().to_string();
            assert!(
                e.contains("field `kortex`") && e.contains("[kortex] section"),
                "{text:?}: {e}"
            );
            assert!(e.contains("/etc/awm/arm.toml"), "{e}");
        }
        // An empty [kortex] table is a decision (all defaults), so it is accepted.
        let c = parse("[driver]\nbackend = \"kortex\"\n[kortex]\n").unwrap();
        assert_eq!(c.check_backend(file).unwrap(), BackendKind::Kortex);
        assert_eq!(c.kortex, Some(KortexConfig::default()));
        let c = parse("[driver]\nbackend = \"mock\"\n").unwrap();
        assert_eq!(c.check_backend(file).unwrap(), BackendKind::Mock);
    }

    #[test]
    fn unknown_field_names_field_and_file() {
        let e = parse("[driver]\nloop_rate = 100\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("/etc/awm/arm.toml"), "{e}");
        assert!(e.contains("loop_rate"), "{e}");
    }

    #[test]
    fn wrong_type_names_dotted_field_and_file() {
        let e = parse("[mock]\nrate_hz = 1000.0\nlatency_ms = \"five\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("/etc/awm/arm.toml"), "{e}");
        assert!(e.contains("mock.latency_ms"), "{e}");
    }

    #[test]
    fn out_of_range_names_field_and_file() {
        let e = parse("[driver]\nstreamer_period_ms = 0\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("driver.streamer_period_ms") && e.contains("arm.toml"),
            "{e}"
        );
        let e = parse("[mock]\ninitial_orientation = [0.0, 0.0, 0.0, 2.0]\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("mock.initial_orientation"), "{e}");
        // Rigid stops: TOML's inf for "none", ordered, the start inside.
        let c =
            parse("[mock]\nstop_max_m = [0.612, inf, inf]\ninitial_position = [0.45, 0.0, 0.4]\n")
                .unwrap();
        assert_eq!(c.mock.stop_max_m[0], 0.612);
        assert_eq!(c.mock.stop_min_m, [f64::NEG_INFINITY; 3]);
        let e =
            parse("[mock]\nstop_max_m = [0.3, inf, inf]\ninitial_position = [0.45, 0.0, 0.4]\n")
                .unwrap_err()
                .to_string();
        assert!(
            e.contains("mock.initial_position") && e.contains("outside the stops"),
            "{e}"
        );
        let e = parse("[mock]\nstop_min_m = [0.0, 0.0, 1.0]\nstop_max_m = [1.0, 1.0, 1.0]\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("mock.stop_min_m") && e.contains("axis 2"), "{e}");
    }

    #[test]
    fn kortex_table_parses_and_is_checked() {
        let c = parse(
            "[driver]\nbackend = \"kortex\"\n[kortex]\naddress = \"127.0.0.1\"\ntcp_port = 20000\n\
             feedback = \"tcp\"\nset_single_level_servoing = false\n",
        )
        .unwrap();
        assert_eq!(c.driver.backend, Some(BackendKind::Kortex));
        let k = c.kortex.unwrap();
        assert_eq!(k.tcp_port, 20000);
        assert_eq!(k.udp_port, 10001);
        assert_eq!(k.feedback, FeedbackChannel::Tcp);
        assert!(!k.set_single_level_servoing);
        for (text, field) in [
            ("[kortex]\naddress = \"arm.local\"\n", "kortex.address"),
            ("[kortex]\nfeedback = \"serial\"\n", "kortex.feedback"),
            ("[driver]\nbackend = \"ros\"\n", "driver.backend"),
            ("[kortex]\npasword = \"x\"\n", "pasword"),
            (
                "[kortex]\nconnection_inactivity_timeout_ms = 0\n",
                "kortex.connection_inactivity_timeout_ms",
            ),
            (
                "[kortex]\nkeep_alive_interval_ms = 600\n",
                "kortex.keep_alive_interval_ms",
            ),
            (
                "[kortex]\nreconnect_backoff_min_ms = 500\nreconnect_backoff_max_ms = 100\n",
                "kortex.reconnect_backoff_max_ms",
            ),
        ] {
            let e = parse(text).unwrap_err().to_string();
            assert!(e.contains(field) && e.contains("arm.toml"), "{text:?}: {e}");
        }
        assert_eq!("kortex".parse::<BackendKind>(), Ok(BackendKind::Kortex));
        // The example file is valid: the defaults, with the Kortex backend.
        let c = parse(include_str!("../config/kortex.toml")).unwrap();
        assert_eq!(c.driver.backend, Some(BackendKind::Kortex));
        assert_eq!(c.kortex, Some(KortexConfig::default()));
        assert!("ros".parse::<BackendKind>().unwrap_err().contains("mock"));
    }

    #[test]
    fn admittance_is_off_by_default_and_cartesian_when_asked() {
        assert_eq!(KortexConfig::default().admittance, Admittance::Off);
        let c = parse("[kortex]\nadmittance = \"cartesian\"\n").unwrap();
        assert_eq!(c.kortex.unwrap().admittance, Admittance::Cartesian);
        let c = parse("[kortex]\nadmittance = \"off\"\n").unwrap();
        assert_eq!(c.kortex.unwrap().admittance, Admittance::Off);
        let e = parse("[kortex]\nadmittance = \"joint\"\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("kortex.admittance") && e.contains("cartesian"),
            "{e}"
        );
    }
}

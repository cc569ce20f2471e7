//! `[bridge]` of a scenario: typed, strict (`deny_unknown_fields` at every level), with
//! defaults for everything but `mode`, and [`BridgeConfig::validate`] for ranges.
//!
//! ```toml
//! [bridge]
//! mode = "px4-sim"             # "px4-sim" | "px4-inner" | "offboard"
//! instance = 0                 # PX4 instance: simulator port 4560 + instance, offboard 14540/14580 + instance
//! [bridge.sim]                 # the simulator link PX4 connects to
//! link = { kind = "tcp-server", bind = "127.0.0.1:4560" }
//! lockstep = true
//! ```

use serde::{Deserialize, Serialize};

use rig::config::{Mode, Scenario, Vehicle};
use rig::msg::ProcessKind;
use sensors::{BaroConfig, FixConfig, FixProfile, ImuConfig, MagConfig};

use crate::error::{BridgeError, ConfigError, Result};
use crate::hil::{ActuatorMap, CollectiveThrustMap};

/// Which loops the bridge stands in for (issue: "modes").
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Serialize,
    Deserialize,
    strum::IntoStaticStr,
    schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
#[strum(serialize_all = "kebab-case")]
pub enum BridgeMode {
    /// PX4 flies: the bridge is PX4's simulator; both rig loops are replaced.
    Px4Sim,
    /// PX4 is the inner loop: our outer loop's setpoints go to PX4 over its offboard link.
    Px4Inner,
    /// An external offboard client is the outer loop; the rig appears as a vehicle.
    Offboard,
}

impl BridgeMode {
    /// Name as in the config.
    pub fn name(self) -> &'static str {
        self.into()
    }

    /// The processes a run in this mode starts: the bridge takes both loops' places in
    /// px4-sim (PX4 flies), the outer loop's in offboard (the client is the outer loop), the
    /// inner loop's in px4-inner (PX4 is the inner loop).
    pub fn processes(self) -> &'static [ProcessKind] {
        use ProcessKind::{Bridge, Inner, Outer, Plant};
        match self {
            BridgeMode::Px4Sim => &[Plant, Bridge],
            BridgeMode::Px4Inner => &[Plant, Outer, Bridge],
            BridgeMode::Offboard => &[Plant, Inner, Bridge],
        }
    }

    /// Whether the mode runs in realtime only: an offboard client cannot follow the rig's
    /// lockstep clock.
    pub fn realtime_only(self) -> bool {
        self == BridgeMode::Offboard
    }
}

/// A byte transport for MAVLink.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Transport {
    /// Listen for one TCP client at a time (`host:port`); a new client replaces a lost one.
    TcpServer {
        /// Address to bind, e.g. `127.0.0.1:4560`.
        bind: String,
    },
    /// Connect to a TCP server, reconnecting after a loss.
    TcpClient {
        /// Address to connect to.
        address: String,
    },
    /// UDP: bind locally; send to `peer` if given, else to the sender it accepted.
    Udp {
        /// Local address, e.g. `127.0.0.1:14540` (`0.0.0.0:14540`: every interface).
        bind: String,
        /// Remote address, e.g. `127.0.0.1:14580`.
        #[serde(default)]
        peer: Option<String>,
        /// Whose datagrams are read (see [`Senders`]). Absent: `"pinned"`.
        #[serde(default)]
        senders: Senders,
    },
    /// A serial device (raw 8N1).
    Serial {
        /// Device path, e.g. `/dev/ttyACM0`.
        device: String,
        /// Baud rate, one of the POSIX rates 9600 … 3000000.
        baud: u32,
    },
}

/// Whose datagrams a UDP link reads.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum Senders {
    /// One sender: the configured `peer`, or else the first that is heard; datagrams from
    /// any other address are dropped and counted (`LinkStats::foreign_datagrams`). A learned
    /// sender silent for [`crate::transport::PIN_RELEASE`] gives its place to the next.
    #[default]
    Pinned,
    /// Every sender (several clients on one link); replies go to `peer`, or else to the last.
    Any,
}

/// Rotor speed law from PX4's normalised motor output `u ∈ [0, 1]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum ActuatorLaw {
    /// `ω = ω_min + u (ω_max − ω_min)`: speed linear in `u` (PX4 `THR_MDL_FAC = 1`).
    Linear,
    /// `ω = √(ω_min² + u (ω_max² − ω_min²))`: thrust linear in `u` (PX4's default
    /// `THR_MDL_FAC = 0` assumes thrust proportional to the output).
    ThrustLinear,
}

/// `[bridge.actuator]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ActuatorConfig {
    /// Output → speed law; default `thrust-linear`.
    pub law: ActuatorLaw,
    /// `ω` at `u = 0` \[rad/s\]; absent: `vehicle.min_rotor_speed_rad_s`.
    pub min_rotor_speed_rad_s: Option<f64>,
    /// `ω` at `u = 1` \[rad/s\]; absent: `vehicle.max_rotor_speed_rad_s`.
    pub max_rotor_speed_rad_s: Option<f64>,
}

impl Default for ActuatorConfig {
    fn default() -> Self {
        Self {
            law: ActuatorLaw::ThrustLinear,
            min_rotor_speed_rad_s: None,
            max_rotor_speed_rad_s: None,
        }
    }
}

/// `[bridge.origin]`: geodetic position of the rig's world origin (default: PX4's SITL home,
/// Zürich).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct GeodeticOrigin {
    /// Latitude \[deg\], [-89, 89].
    pub lat_deg: f64,
    /// Longitude \[deg\], [-180, 180].
    pub lon_deg: f64,
    /// Altitude above mean sea level \[m\], [-500, 9000].
    pub alt_m: f64,
}

impl Default for GeodeticOrigin {
    fn default() -> Self {
        Self {
            lat_deg: 47.397742,
            lon_deg: 8.545594,
            alt_m: sensors::baro::PX4_SITL_HOME_ALTITUDE_M,
        }
    }
}

/// `[bridge.sensors]`: the sensors whose samples HIL_SENSOR and HIL_GPS carry, as the
/// `sensors` library models them (each table in the rig's frames, body FLU, world ENU; the
/// bridge converts to PX4's). Each sensor draws from its own stream of `seed`. Absent, a table
/// is PX4's own SITL sensor (`ImuConfig::PX4_SITL`, `MagConfig::PX4_SITL`,
/// `BaroConfig::PX4_SITL`) and the `gnss` fix profile (`FixConfig::profile`); a table given
/// is given whole.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// Seed of the sensors' noise, any u64; the same seed gives the same samples.
    pub seed: u64,
    /// The accelerometer and gyro (Kalibr noise model).
    pub imu: ImuConfig,
    /// The magnetometer and the Earth's field.
    pub mag: MagConfig,
    /// The barometer.
    pub baro: BaroConfig,
    /// The GNSS receiver: its rate, latency and error; it must measure velocity (PX4 fuses
    /// it), and HIL_GPS reports the fix's σ as `eph`/`epv`. Rate [1, 50] Hz.
    pub gps: FixConfig,
    /// Reported satellites, [6, 40] (PX4 needs ≥ 6 for a usable fix).
    pub gps_satellites: u8,
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            imu: ImuConfig::PX4_SITL,
            mag: MagConfig::PX4_SITL,
            baro: BaroConfig::PX4_SITL,
            gps: FixConfig::profile(FixProfile::Gnss),
            gps_satellites: 10,
        }
    }
}

impl SensorConfig {
    /// PX4's sensors without noise, bias or latency: every sample is the truth (the Earth's
    /// field as PX4's SITL home's, a fix at 5 Hz measured when it arrives), to check frames and
    /// units against what was sent.
    pub fn noise_free() -> Self {
        Self {
            imu: ImuConfig {
                gyro_noise_density_rad_s_sqrt_hz: 0.0,
                gyro_bias_random_walk_rad_s2_sqrt_hz: 0.0,
                gyro_turn_on_bias_rad_s: 0.0,
                accel_noise_density_m_s2_sqrt_hz: 0.0,
                accel_bias_random_walk_m_s3_sqrt_hz: 0.0,
                accel_turn_on_bias_m_s2: 0.0,
            },
            mag: MagConfig {
                noise_density_gauss_sqrt_hz: 0.0,
                bias_random_walk_gauss_s_sqrt_hz: 0.0,
                bias_gauss: [0.0; 3],
                ..MagConfig::PX4_SITL
            },
            baro: BaroConfig {
                noise_pa: 0.0,
                bias_pa: 0.0,
                drift_pa_s: 0.0,
            },
            gps: FixConfig {
                rate_hz: 5.0,
                latency_ms: 0.0,
                white_noise_m: [0.0, 0.0],
                correlated_noise_m: [0.0, 0.0],
                correlation_time_s: 1.0,
                velocity_noise_m_s: Some(0.0),
                attitude_noise_rad: None,
            },
            ..Self::default()
        }
    }
}

/// `[bridge.sim]`: the simulator link PX4 connects to (modes `px4-sim`, `px4-inner`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Transport; absent: TCP server on `127.0.0.1:4560 + instance`.
    pub link: Option<Transport>,
    /// Follow PX4's lockstep protocol: after the first HIL_ACTUATOR_CONTROLS, every
    /// HIL_SENSOR waits for its answer, so PX4's clock is the rig's.
    pub lockstep: bool,
    /// Lockstep: an answer must carry `time_usec ≥` the HIL_SENSOR's (PX4 stamps outputs with
    /// its lockstep clock); older answers are skipped. `false`: take the next one.
    pub match_time: bool,
    /// HIL_SENSOR rate with fresh IMU data \[Hz\], [50, 1000]; must divide the rig's inner rate.
    pub imu_rate_hz: u32,
    /// Fresh magnetometer data \[Hz\], ≤ `imu_rate_hz`.
    pub mag_rate_hz: u32,
    /// Fresh barometer data \[Hz\], ≤ `imu_rate_hz`.
    pub baro_rate_hz: u32,
    /// HIL_STATE_QUATERNION (truth) rate \[Hz\], [0, imu_rate_hz]; 0 disables it.
    pub state_rate_hz: u32,
    /// Lockstep: wait at most this long for PX4's answer \[ms\], [1, 600000].
    pub actuator_timeout_ms: u64,
    /// Wait at most this long for PX4 to connect before the run \[ms\], [0, 3600000].
    pub connect_timeout_ms: u64,
    /// Our MAVLink system id on this link.
    pub system_id: u8,
    /// Our MAVLink component id on this link.
    pub component_id: u8,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            link: None,
            lockstep: true,
            match_time: true,
            imu_rate_hz: 250,
            mag_rate_hz: 125,
            baro_rate_hz: 50,
            state_rate_hz: 50,
            actuator_timeout_ms: 5000,
            connect_timeout_ms: 120_000,
            system_id: 1,
            component_id: 51,
        }
    }
}

/// `[bridge.offboard]`: PX4's offboard link (`px4-inner`) or the rig-as-vehicle link
/// (`offboard`).
///
/// Mode `offboard` follows PX4's ports for instance `n`: the vehicle listens on `14580 + n` and
/// sends to the offboard client on `14540 + n` (MAVSDK's `udpin://0.0.0.0:14540`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct OffboardConfig {
    /// Transport; absent: `px4-inner` binds `127.0.0.1:14540 + instance` and sends to
    /// `127.0.0.1:14580 + instance`; `offboard` binds `127.0.0.1:14580 + instance` and sends to
    /// `127.0.0.1:14540 + instance` (loopback: another interface only when the scenario names
    /// it).
    pub link: Option<Transport>,
    /// Setpoint stream rate \[Hz\], [2, 1000] (PX4 needs ≥ 2 Hz before and during OFFBOARD).
    pub setpoint_rate_hz: u32,
    /// PX4's system id (`px4-inner`), or ours as a vehicle (`offboard`), [1, 255].
    pub vehicle_system_id: u8,
    /// Our component id as a vehicle (`offboard`), [1, 255]; 1 = MAV_COMP_ID_AUTOPILOT1, which
    /// MAVSDK and QGroundControl look for.
    pub vehicle_component_id: u8,
    /// Our system id as the offboard sender (`px4-inner`); must differ from PX4's.
    pub system_id: u8,
    /// Our component id as the offboard sender (`px4-inner`).
    pub component_id: u8,
    /// Heartbeat / status rate \[Hz\], [0.2, 50].
    pub heartbeat_rate_hz: f64,
    /// `offboard`: ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED and GLOBAL_POSITION_INT
    /// rate \[Hz\], [1, 100]; at most the bridge's cycle rate (`rates.outer_hz`).
    pub telemetry_rate_hz: u32,
    /// `offboard`: offboard loss — in OFFBOARD, no valid SET_ATTITUDE_TARGET for this long
    /// switches the vehicle to HOLD \[ms\], [50, 60000] (PX4's `COM_OF_LOSS_T`, default 1 s).
    pub setpoint_timeout_ms: u64,
    /// `offboard`: wait at most this long for the client's first message before the run
    /// \[ms\], [0, 3600000].
    pub connect_timeout_ms: u64,
    /// A link is lost when nothing arrives for this long \[ms\], [100, 600000]; `px4-inner`:
    /// PX4's HEARTBEAT is lost when none arrives for this long (by the run's clock: simulated
    /// time in lockstep).
    pub link_timeout_ms: u64,
    /// `px4-inner`: stream SET_ATTITUDE_TARGET for this long before asking PX4 to arm and to
    /// switch to OFFBOARD \[ms\], [500, 60000] (PX4 refuses OFFBOARD without a stream).
    pub stream_before_switch_ms: u64,
    /// `offboard`: may the client arm, disarm and change the flight mode (default `true`)?
    /// `false`, for benches where the client should only stream setpoints: the rig starts
    /// armed in OFFBOARD, ARM_DISARM and DO_SET_MODE are answered DENIED (counted as
    /// `locked_commands`), and a setpoint stream that stops holds level at hover thrust
    /// until it resumes instead of switching to HOLD.
    pub client_arming: bool,
}

impl Default for OffboardConfig {
    fn default() -> Self {
        Self {
            link: None,
            setpoint_rate_hz: 50,
            vehicle_system_id: 1,
            vehicle_component_id: 1,
            system_id: 255,
            component_id: 190,
            heartbeat_rate_hz: 1.0,
            telemetry_rate_hz: 25,
            setpoint_timeout_ms: 1000,
            connect_timeout_ms: 120_000,
            link_timeout_ms: 3000,
            stream_before_switch_ms: 1000,
            client_arming: true,
        }
    }
}

/// `[bridge.telemetry]`: a ground-station stream (QGroundControl) in every mode, off unless
/// `enabled = true`. Scheduled on simulated time: in lockstep it runs as fast as the rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct TelemetryConfig {
    /// Send telemetry at all (default `false`).
    pub enabled: bool,
    /// Transport; absent: UDP from `127.0.0.1:0` to `127.0.0.1:14550` (QGroundControl's port).
    pub link: Option<Transport>,
    /// ATTITUDE / ATTITUDE_QUATERNION / LOCAL_POSITION_NED / GLOBAL_POSITION_INT rate \[Hz\],
    /// [1, 100]; HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE and HOME_POSITION go at 1 Hz.
    pub rate_hz: u32,
    /// System id of the rig as a vehicle on this link (PX4 SITL itself sends as 1 on 14550).
    pub system_id: u8,
    /// Component id.
    pub component_id: u8,
}

impl Default for TelemetryConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            link: None,
            rate_hz: 10,
            system_id: 1,
            component_id: 1,
        }
    }
}

/// A link of the bridge, as `[bridge.signing] links` names it.
/// Its discriminant is the MAVLink signing link id our frames carry on it.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Serialize,
    Deserialize,
    strum::IntoStaticStr,
    schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
#[strum(serialize_all = "kebab-case")]
#[repr(u8)]
pub enum LinkName {
    /// The simulator link (`[bridge.sim]`; PX4 SITL's simulator link does not sign, a HITL
    /// autopilot's MAVLink instance can).
    Sim = 0,
    /// The offboard link (`[bridge.offboard]`).
    Offboard = 1,
    /// The ground-station link (`[bridge.telemetry]`).
    Telemetry = 2,
}

impl LinkName {
    /// Name as in the config and in `link-stats.json`.
    pub fn name(self) -> &'static str {
        self.into()
    }

    /// The MAVLink signing link id our frames carry on this link (one per link, as the spec
    /// asks of a system with several).
    pub fn link_id(self) -> u8 {
        self as u8
    }
}

/// `[bridge.signing]`: MAVLink 2 message signing on the links it names. Frames we send there
/// are signed; frames we read must be signed with the key and newer than their stream's last,
/// the rest is dropped and counted (`unsigned_dropped`, `bad_signatures`, `replayed_frames` in
/// `link-stats.json`), the first of each kind logged with its source.
///
/// ```toml
/// [bridge.signing]
/// key_file = "keys/bench.key"   # 32 bytes or 64 hex digits; chmod 600
/// links = ["offboard"]
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SigningConfig {
    /// The file holding the 32-byte secret key (never the key itself in the scenario): 32 raw
    /// bytes or 64 hexadecimal digits, readable by its owner only. A relative path is relative
    /// to the scenario file's folder.
    pub key_file: std::path::PathBuf,
    /// The links that sign and verify, each one this mode opens (see
    /// [`BridgeConfig::links`]); at least one.
    pub links: Vec<LinkName>,
    /// The key, read from `key_file` by [`BridgeConfig::from_value`].
    #[serde(skip)]
    key: Option<crate::signing::SecretKey>,
}

/// `[bridge]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BridgeConfig {
    /// Which loops are substituted.
    pub mode: BridgeMode,
    /// PX4 instance `n` (ports 4560 + n, 14540 + n, 14580 + n), [0, 99].
    #[serde(default)]
    pub instance: u16,
    /// Simulator link.
    #[serde(default)]
    pub sim: SimConfig,
    /// Offboard link.
    #[serde(default)]
    pub offboard: OffboardConfig,
    /// Ground-station telemetry.
    #[serde(default)]
    pub telemetry: TelemetryConfig,
    /// Motor output mapping.
    #[serde(default)]
    pub actuator: ActuatorConfig,
    /// Geodetic origin of the rig's world frame.
    #[serde(default)]
    pub origin: GeodeticOrigin,
    /// Sensor models.
    #[serde(default)]
    pub sensors: SensorConfig,
    /// MAVLink 2 signing (absent: no link signs or checks signatures).
    #[serde(default)]
    pub signing: Option<SigningConfig>,
}

/// The error for `key` below `[bridge]`.
fn bad(key: &str, value: impl std::fmt::Display, allowed: &str) -> ConfigError {
    rig::check::bad(key, value, allowed).under("bridge")
}

/// `v` of `key` below `[bridge]` is finite and in `[lo, hi]`.
fn range(key: &str, v: f64, lo: f64, hi: f64) -> std::result::Result<(), ConfigError> {
    rig::check::in_range(key, v, lo, hi, false).map_err(|e| e.under("bridge"))
}

fn check_transport(key: &str, t: &Transport) -> std::result::Result<(), ConfigError> {
    let addr_ok = |a: &str| {
        a.rsplit_once(':')
            .is_some_and(|(_, p)| p.parse::<u16>().is_ok())
    };
    match t {
        Transport::TcpServer { bind } if !addr_ok(bind) => {
            Err(bad(&format!("{key}.bind"), bind, "host:port"))
        }
        Transport::TcpClient { address } if !addr_ok(address) => {
            Err(bad(&format!("{key}.address"), address, "host:port"))
        }
        Transport::Udp { bind, peer, .. } => {
            if !addr_ok(bind) {
                return Err(bad(&format!("{key}.bind"), bind, "host:port"));
            }
            match peer {
                Some(p) if !addr_ok(p) => Err(bad(&format!("{key}.peer"), p, "host:port")),
                _ => Ok(()),
            }
        }
        Transport::Serial { device, baud } => {
            if device.is_empty() {
                return Err(bad(&format!("{key}.device"), "\"\"", "a device path"));
            }
            if crate::transport::baud_constant(*baud).is_none() {
                return Err(bad(
                    &format!("{key}.baud"),
                    baud,
                    "a POSIX rate: 9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000, 1500000, 2000000, 3000000",
                ));
            }
            Ok(())
        }
        _ => Ok(()),
    }
}

impl BridgeConfig {
    /// Parses the scenario's `[bridge]` value, validates it and reads the signing key file,
    /// if any (a relative `signing.key_file` is taken as it is, from the working directory:
    /// the supervisor makes it absolute against the scenario's folder).
    pub fn from_value(value: toml::Value) -> Result<Self> {
        let mut c: BridgeConfig = value
            .try_into()
            .map_err(|e: toml::de::Error| BridgeError::ConfigParse(e.to_string()))?;
        c.validate()?;
        if let Some(sg) = &mut c.signing {
            let key = crate::signing::SecretKey::from_file(&sg.key_file, "signing.key_file")
                .map_err(|e| e.under("bridge"))?;
            sg.key = Some(key);
        }
        Ok(c)
    }

    /// Does link `name` (as [`BridgeConfig::links`] names it) sign and verify?
    pub fn signed(&self, name: &str) -> bool {
        self.signing
            .as_ref()
            .is_some_and(|s| s.links.iter().any(|l| l.name() == name))
    }

    /// The key and link id link `link` signs with, if `[bridge.signing]` names it (and its key
    /// was read: [`BridgeConfig::from_value`]).
    pub fn signing_for(&self, link: LinkName) -> Option<(crate::signing::SecretKey, u8)> {
        let sg = self.signing.as_ref()?;
        let key = sg.key.clone()?;
        sg.links.contains(&link).then_some((key, link.link_id()))
    }

    /// Parses a `[bridge]` table given as TOML text (without the header) and validates it.
    pub fn from_toml_str(text: &str) -> Result<Self> {
        let value: toml::Table =
            toml::from_str(text).map_err(|e| BridgeError::ConfigParse(e.to_string()))?;
        Self::from_value(toml::Value::Table(value))
    }

    /// Checks ranges and consistency, section by section; the first error found is returned.
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        if self.instance > 99 {
            return Err(bad("instance", self.instance, "[0, 99]"));
        }
        self.validate_sim()?;
        self.validate_offboard()?;
        self.validate_offboard_for_mode()?;
        self.validate_telemetry()?;
        self.validate_signing()?;
        self.validate_actuator()?;
        self.validate_origin()?;
        self.validate_sensors()
    }

    /// Checks `[bridge.sim]`: its link (a stream, not UDP), the sensor and state rates against
    /// `sim.imu_rate_hz`, and the actuator and connect timeouts.
    fn validate_sim(&self) -> std::result::Result<(), ConfigError> {
        let s = &self.sim;
        if let Some(t) = &s.link {
            check_transport("sim.link", t)?;
            if matches!(t, Transport::Udp { .. }) {
                return Err(bad(
                    "sim.link.kind",
                    "udp",
                    "tcp-server, tcp-client or serial (PX4's simulator link is a stream)",
                ));
            }
        }
        if !(50..=1000).contains(&s.imu_rate_hz) {
            return Err(bad("sim.imu_rate_hz", s.imu_rate_hz, "[50, 1000] Hz"));
        }
        for (k, v) in [
            ("sim.mag_rate_hz", s.mag_rate_hz),
            ("sim.baro_rate_hz", s.baro_rate_hz),
        ] {
            if v == 0 || v > s.imu_rate_hz {
                return Err(bad(k, v, "(0, sim.imu_rate_hz] Hz"));
            }
        }
        if s.state_rate_hz > s.imu_rate_hz {
            return Err(bad(
                "sim.state_rate_hz",
                s.state_rate_hz,
                "[0, sim.imu_rate_hz] Hz",
            ));
        }
        if !(1..=600_000).contains(&s.actuator_timeout_ms) {
            return Err(bad(
                "sim.actuator_timeout_ms",
                s.actuator_timeout_ms,
                "[1, 600000] ms",
            ));
        }
        if s.connect_timeout_ms > 3_600_000 {
            return Err(bad(
                "sim.connect_timeout_ms",
                s.connect_timeout_ms,
                "[0, 3600000] ms",
            ));
        }
        Ok(())
    }

    /// Checks `[bridge.offboard]` on its own: its link's addresses, the setpoint, heartbeat and
    /// telemetry rates, the timeouts and the vehicle's system and component ids.
    fn validate_offboard(&self) -> std::result::Result<(), ConfigError> {
        let o = &self.offboard;
        if let Some(t) = &o.link {
            check_transport("offboard.link", t)?;
        }
        if !(2..=1000).contains(&o.setpoint_rate_hz) {
            return Err(bad(
                "offboard.setpoint_rate_hz",
                o.setpoint_rate_hz,
                "[2, 1000] Hz",
            ));
        }
        range("offboard.heartbeat_rate_hz", o.heartbeat_rate_hz, 0.2, 50.0)?;
        if !(1..=100).contains(&o.telemetry_rate_hz) {
            return Err(bad(
                "offboard.telemetry_rate_hz",
                o.telemetry_rate_hz,
                "[1, 100] Hz",
            ));
        }
        if !(50..=60_000).contains(&o.setpoint_timeout_ms) {
            return Err(bad(
                "offboard.setpoint_timeout_ms",
                o.setpoint_timeout_ms,
                "[50, 60000] ms",
            ));
        }
        if o.connect_timeout_ms > 3_600_000 {
            return Err(bad(
                "offboard.connect_timeout_ms",
                o.connect_timeout_ms,
                "[0, 3600000] ms",
            ));
        }
        if !(100..=600_000).contains(&o.link_timeout_ms) {
            return Err(bad(
                "offboard.link_timeout_ms",
                o.link_timeout_ms,
                "[100, 600000] ms",
            ));
        }
        if !(500..=60_000).contains(&o.stream_before_switch_ms) {
            return Err(bad(
                "offboard.stream_before_switch_ms",
                o.stream_before_switch_ms,
                "[500, 60000] ms",
            ));
        }
        if o.vehicle_system_id == 0 {
            return Err(bad("offboard.vehicle_system_id", 0, "[1, 255]"));
        }
        if o.vehicle_component_id == 0 {
            return Err(bad("offboard.vehicle_component_id", 0, "[1, 255]"));
        }
        Ok(())
    }

    /// Checks what `[bridge.offboard]` needs in the modes that open it to offboard clients: a
    /// datagram link (offboard, px4-inner) and, in px4-inner, a system id other than the
    /// vehicle's.
    fn validate_offboard_for_mode(&self) -> std::result::Result<(), ConfigError> {
        let o = &self.offboard;
        if matches!(self.mode, BridgeMode::Offboard | BridgeMode::Px4Inner)
            && matches!(
                o.link,
                Some(Transport::TcpServer { .. } | Transport::TcpClient { .. })
            )
        {
            return Err(bad(
                "offboard.link.kind",
                "tcp",
                "udp or serial (offboard clients talk datagrams: MAVSDK udpin/udpout, QGroundControl)",
            ));
        }
        if self.mode == BridgeMode::Px4Inner && o.system_id == o.vehicle_system_id {
            return Err(bad(
                "offboard.system_id",
                o.system_id,
                "different from offboard.vehicle_system_id (PX4 ignores commands from its own id)",
            ));
        }
        Ok(())
    }

    /// Checks `[bridge.telemetry]`: its link's addresses and its rate.
    fn validate_telemetry(&self) -> std::result::Result<(), ConfigError> {
        let t = &self.telemetry;
        if let Some(l) = &t.link {
            check_transport("telemetry.link", l)?;
        }
        if !(1..=100).contains(&t.rate_hz) {
            return Err(bad("telemetry.rate_hz", t.rate_hz, "[1, 100] Hz"));
        }
        Ok(())
    }

    /// Checks `[bridge.signing]`, if present: a key file is named, and `signing.links` names
    /// one or more links, each one this mode opens.
    fn validate_signing(&self) -> std::result::Result<(), ConfigError> {
        if let Some(sg) = &self.signing {
            if sg.key_file.as_os_str().is_empty() {
                return Err(bad("signing.key_file", "\"\"", "the path of a key file"));
            }
            let opened: Vec<&str> = self.links().iter().map(|(n, _)| *n).collect();
            if sg.links.is_empty() {
                return Err(bad(
                    "signing.links",
                    "[]",
                    &format!("one or more of the links this mode opens: {opened:?}"),
                ));
            }
            if let Some(l) = sg.links.iter().find(|l| !opened.contains(&l.name())) {
                return Err(bad(
                    "signing.links",
                    format!("[.., {:?}, ..]", l.name()),
                    &format!("links this mode ({}) opens: {opened:?}", self.mode.name()),
                ));
            }
        }
        Ok(())
    }

    /// Checks `[bridge.actuator]`: the rotor speeds given are in [0, 1e5] rad/s and, if both
    /// are given, the maximum is above the minimum (the vehicle's defaults are checked in
    /// [`BridgeConfig::validate_in`]).
    fn validate_actuator(&self) -> std::result::Result<(), ConfigError> {
        let a = &self.actuator;
        if let Some(v) = a.min_rotor_speed_rad_s {
            range("actuator.min_rotor_speed_rad_s", v, 0.0, 1e5)?;
        }
        if let Some(v) = a.max_rotor_speed_rad_s {
            range("actuator.max_rotor_speed_rad_s", v, 0.0, 1e5)?;
        }
        if let (Some(lo), Some(hi)) = (a.min_rotor_speed_rad_s, a.max_rotor_speed_rad_s)
            && hi <= lo
        {
            return Err(bad(
                "actuator.max_rotor_speed_rad_s",
                hi,
                "> actuator.min_rotor_speed_rad_s",
            ));
        }
        Ok(())
    }

    /// Checks `[bridge.origin]`: latitude, longitude and altitude in range.
    fn validate_origin(&self) -> std::result::Result<(), ConfigError> {
        let g = &self.origin;
        range("origin.lat_deg", g.lat_deg, -89.0, 89.0)?;
        range("origin.lon_deg", g.lon_deg, -180.0, 180.0)?;
        range("origin.alt_m", g.alt_m, -500.0, 9000.0)
    }

    /// Checks `[bridge.sensors]`: each sensor model, then the GPS rate, the GPS velocity noise
    /// (required) and the satellite count.
    fn validate_sensors(&self) -> std::result::Result<(), ConfigError> {
        let n = &self.sensors;
        n.imu.validate("sensors.imu")?;
        n.mag.validate("sensors.mag")?;
        n.baro.validate("sensors.baro")?;
        n.gps.validate("sensors.gps")?;
        if !(1.0..=50.0).contains(&n.gps.rate_hz) {
            return Err(bad("sensors.gps.rate_hz", n.gps.rate_hz, "[1, 50] Hz"));
        }
        if n.gps.velocity_noise_m_s.is_none() {
            return Err(bad(
                "sensors.gps.velocity_noise_m_s",
                "absent",
                "a σ in [0, 10] m/s (HIL_GPS carries the velocity PX4 fuses)",
            ));
        }
        if !(6..=40).contains(&n.gps_satellites) {
            return Err(bad("sensors.gps_satellites", n.gps_satellites, "[6, 40]"));
        }
        Ok(())
    }

    /// Checks what depends on the rest of the scenario and on the run's timing `mode` (which
    /// `rig run --mode` may override): the IMU rate against `rates.inner_hz`, the simulator
    /// answer timeout against the lockstep budget in px4-inner, the rotor speed range with the
    /// vehicle's defaults filled in, and the offboard telemetry rate against `rates.outer_hz`.
    /// The supervisor calls it before it starts any process.
    pub fn validate_in<O, I>(
        &self,
        scenario: &Scenario<O, I>,
        mode: Mode,
    ) -> std::result::Result<(), ConfigError> {
        let rates = &scenario.rates;
        match self.mode {
            BridgeMode::Offboard => {
                if self.offboard.telemetry_rate_hz > rates.outer_hz {
                    return Err(bad(
                        "offboard.telemetry_rate_hz",
                        self.offboard.telemetry_rate_hz,
                        &format!(
                            "at most rates.outer_hz = {} Hz (the bridge cycles on the outer loop's grid)",
                            rates.outer_hz
                        ),
                    ));
                }
            }
            BridgeMode::Px4Sim | BridgeMode::Px4Inner => {
                if !rates.inner_hz.is_multiple_of(self.sim.imu_rate_hz) {
                    return Err(bad(
                        "sim.imu_rate_hz",
                        self.sim.imu_rate_hz,
                        &format!(
                            "a divisor of rates.inner_hz = {} Hz (sensors go out on inner ticks)",
                            rates.inner_hz
                        ),
                    ));
                }
                // Nested lockstep timeouts: in px4-inner the bridge may wait up to
                // answer_timeout_ms for our outer loop and then up to actuator_timeout_ms for
                // PX4; the plant waits PLANT_WAIT_FACTOR × answer_timeout_ms for both.
                let budget_ms =
                    (rig::ipc::PLANT_WAIT_FACTOR - 1) * scenario.lockstep.answer_timeout_ms;
                if self.mode == BridgeMode::Px4Inner
                    && mode == Mode::Lockstep
                    && self.sim.actuator_timeout_ms > budget_ms
                {
                    return Err(bad(
                        "sim.actuator_timeout_ms",
                        self.sim.actuator_timeout_ms,
                        &format!(
                            "at most {budget_ms} ms in px4-inner lockstep (the plant waits {} x lockstep.answer_timeout_ms for the outer loop's setpoint and PX4's answer together)",
                            rig::ipc::PLANT_WAIT_FACTOR
                        ),
                    ));
                }
                let map = self.actuator_map(&scenario.vehicle);
                if map.max_rotor_speed_rad_s <= map.min_rotor_speed_rad_s {
                    return Err(bad(
                        "actuator.max_rotor_speed_rad_s",
                        map.max_rotor_speed_rad_s,
                        &format!(
                            "> the minimum rotor speed {} rad/s (actuator.min_rotor_speed_rad_s, else vehicle.min_rotor_speed_rad_s)",
                            map.min_rotor_speed_rad_s
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// PX4's normalised thrust ↔ collective thrust through [`BridgeConfig::actuator_map`]
    /// (px4-inner sends our outer loop's thrust to PX4 through it).
    pub fn thrust_map(&self, vehicle: &Vehicle) -> CollectiveThrustMap {
        CollectiveThrustMap {
            actuator: self.actuator_map(vehicle),
            thrust_coeff_n_s2: vehicle.thrust_coeff_n_s2,
        }
    }

    /// PX4's motor output → rotor speed map: `[bridge.actuator]` with the vehicle's speed
    /// limits where it leaves them out.
    pub fn actuator_map(&self, vehicle: &Vehicle) -> ActuatorMap {
        let a = &self.actuator;
        ActuatorMap {
            law: a.law,
            min_rotor_speed_rad_s: a
                .min_rotor_speed_rad_s
                .unwrap_or(vehicle.min_rotor_speed_rad_s),
            max_rotor_speed_rad_s: a
                .max_rotor_speed_rad_s
                .unwrap_or(vehicle.max_rotor_speed_rad_s),
        }
    }

    /// The simulator link's transport, with the default filled in.
    pub fn sim_transport(&self) -> Transport {
        self.sim.link.clone().unwrap_or(Transport::TcpServer {
            bind: format!("127.0.0.1:{}", 4560 + u32::from(self.instance)),
        })
    }

    /// The offboard link's transport, with the mode's default filled in.
    pub fn offboard_transport(&self) -> Transport {
        let n = u32::from(self.instance);
        self.offboard.link.clone().unwrap_or(match self.mode {
            BridgeMode::Offboard => Transport::Udp {
                bind: format!("127.0.0.1:{}", 14580 + n),
                peer: Some(format!("127.0.0.1:{}", 14540 + n)),
                senders: Senders::Pinned,
            },
            _ => Transport::Udp {
                bind: format!("127.0.0.1:{}", 14540 + n),
                peer: Some(format!("127.0.0.1:{}", 14580 + n)),
                senders: Senders::Pinned,
            },
        })
    }

    /// One line saying where a link listens or connects (`rig run` prints it).
    pub fn describe(name: &str, t: &Transport) -> String {
        match t {
            Transport::TcpServer { bind } => format!("{name}: listens on tcp {bind}"),
            Transport::TcpClient { address } => format!("{name}: connects to tcp {address}"),
            Transport::Udp { bind, peer, .. } => match peer {
                Some(p) => format!("{name}: listens on udp {bind}, sends to {p}"),
                None => format!("{name}: listens on udp {bind}, answers the last sender"),
            },
            Transport::Serial { device, baud } => format!("{name}: serial {device} at {baud} baud"),
        }
    }

    /// Every link this configuration opens, by name (`sim`, `offboard`, `telemetry`), with the
    /// defaults filled in: what the rig listens on (`rig run` prints it).
    pub fn links(&self) -> Vec<(&'static str, Transport)> {
        let mut out = Vec::new();
        if self.mode != BridgeMode::Offboard {
            out.push(("sim", self.sim_transport()));
        }
        if self.mode != BridgeMode::Px4Sim {
            out.push(("offboard", self.offboard_transport()));
        }
        if self.telemetry.enabled {
            out.push(("telemetry", self.telemetry_transport()));
        }
        out
    }

    /// The telemetry link's transport, with the default filled in.
    pub fn telemetry_transport(&self) -> Transport {
        self.telemetry.link.clone().unwrap_or(Transport::Udp {
            bind: "127.0.0.1:0".into(),
            peer: Some("127.0.0.1:14550".into()),
            senders: Senders::Pinned,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mode_and_link_names_are_their_config_spelling() {
        for (mode, name) in [
            (BridgeMode::Px4Sim, "px4-sim"),
            (BridgeMode::Px4Inner, "px4-inner"),
            (BridgeMode::Offboard, "offboard"),
        ] {
            assert_eq!(mode.name(), name);
            assert_eq!(serde_json::to_string(&mode).unwrap(), format!("\"{name}\""));
        }
        for (link, name, id) in [
            (LinkName::Sim, "sim", 0),
            (LinkName::Offboard, "offboard", 1),
            (LinkName::Telemetry, "telemetry", 2),
        ] {
            assert_eq!(link.name(), name);
            assert_eq!(serde_json::to_string(&link).unwrap(), format!("\"{name}\""));
            assert_eq!(link.link_id(), id);
        }
    }

    #[test]
    fn minimal_config_gets_defaults() {
        let c = BridgeConfig::from_toml_str("mode = \"px4-sim\"").unwrap();
        assert_eq!(c.mode, BridgeMode::Px4Sim);
        assert_eq!(
            c.sim_transport(),
            Transport::TcpServer {
                bind: "127.0.0.1:4560".into()
            }
        );
        assert_eq!(c.sim.imu_rate_hz, 250);
    }

    #[test]
    fn px4_inner_offboard_keys_are_checked() {
        let c = BridgeConfig::from_toml_str("mode = \"px4-inner\"").unwrap();
        assert_eq!(c.offboard.stream_before_switch_ms, 1000);
        for (text, key) in [
            (
                "[offboard]\nstream_before_switch_ms = 100",
                "offboard.stream_before_switch_ms",
            ),
            (
                "[offboard]\nlink_timeout_ms = 10",
                "offboard.link_timeout_ms",
            ),
            ("[offboard]\nsystem_id = 1", "offboard.system_id"),
            (
                "[offboard]\nlink = { kind = \"tcp-client\", address = \"127.0.0.1:1\" }",
                "offboard.link.kind",
            ),
        ] {
            let e = BridgeConfig::from_toml_str(&format!("mode = \"px4-inner\"\n{text}"))
                .unwrap_err()
                .to_string();
            assert!(e.contains(key), "{text}: {e}");
        }
    }

    #[test]
    fn instance_shifts_ports() {
        let c = BridgeConfig::from_toml_str("mode = \"px4-inner\"\ninstance = 2").unwrap();
        assert_eq!(
            c.sim_transport(),
            Transport::TcpServer {
                bind: "127.0.0.1:4562".into()
            }
        );
        assert_eq!(
            c.offboard_transport(),
            Transport::Udp {
                bind: "127.0.0.1:14542".into(),
                peer: Some("127.0.0.1:14582".into()),
                senders: Senders::Pinned,
            }
        );
    }

    #[test]
    fn the_default_links_listen_on_loopback_only() {
        // GIVEN every mode's defaults (instance 7: ports no other test uses), telemetry on
        for mode in ["px4-sim", "px4-inner", "offboard"] {
            let c = BridgeConfig::from_toml_str(&format!(
                "mode = \"{mode}\"\ninstance = 7\n[telemetry]\nenabled = true"
            ))
            .unwrap();
            let links = c.links();
            assert!(!links.is_empty());
            for (name, t) in links {
                // WHEN the link is opened as the bridge opens it
                let conn = crate::transport::MavConn::open(name, &t, 1, 1).unwrap();
                // THEN its socket is bound to a loopback address
                let addr = conn.local_addr().expect("a bound socket");
                assert!(addr.ip().is_loopback(), "{mode} {name}: {addr}");
            }
        }
    }

    #[test]
    fn full_config_parses() {
        let text = r#"
mode = "offboard"
instance = 0
[sim]
link = { kind = "serial", device = "/dev/ttyACM0", baud = 921600 }
lockstep = false
[offboard]
link = { kind = "udp", bind = "127.0.0.1:0" }
[telemetry]
enabled = false
[actuator]
law = "linear"
max_rotor_speed_rad_s = 800.0
[origin]
lat_deg = 10.0
lon_deg = 20.0
alt_m = 5.0
[sensors]
seed = 7
baro = { noise_pa = 0.5, bias_pa = 10.0, drift_pa_s = 0.0 }
gps = { rate_hz = 10.0, latency_ms = 50.0, white_noise_m = [0.3, 0.5], correlated_noise_m = [0.5, 0.8], correlation_time_s = 60.0, velocity_noise_m_s = 0.05 }
"#;
        let c = BridgeConfig::from_toml_str(text).unwrap();
        assert_eq!(c.actuator.law, ActuatorLaw::Linear);
        assert_eq!(c.sensors.seed, 7);
        assert_eq!(c.sensors.baro.bias_pa, 10.0);
        assert_eq!(c.sensors.gps.latency_ms, 50.0);
        assert_eq!(
            c.sensors.imu,
            sensors::ImuConfig::PX4_SITL,
            "an absent table is PX4's"
        );
    }

    #[test]
    fn unknown_keys_and_bad_values_are_refused() {
        assert!(BridgeConfig::from_toml_str("mode = \"px4-sim\"\nbogus = 1").is_err());
        assert!(BridgeConfig::from_toml_str("mode = \"fly\"").is_err());
        assert!(BridgeConfig::from_toml_str("mode = \"px4-sim\"\n[sim]\nimu_rate_hz = 5").is_err());
        assert!(
            BridgeConfig::from_toml_str(
                "mode = \"px4-sim\"\n[sensors]\nbaro = { noise_pa = -1.0, bias_pa = 0.0, drift_pa_s = 0.0 }"
            )
            .is_err()
        );
        assert!(
            BridgeConfig::from_toml_str(
                "mode = \"px4-sim\"\n[sim]\nlink = { kind = \"serial\", device = \"/dev/x\", baud = 12345 }"
            )
            .is_err()
        );
        assert!(
            BridgeConfig::from_toml_str(
                "mode = \"px4-sim\"\n[sim]\nlink = { kind = \"tcp-server\", bind = \"nope\" }"
            )
            .is_err()
        );
        assert!(
            BridgeConfig::from_toml_str(
                "mode = \"px4-inner\"\n[offboard]\nsystem_id = 1\nvehicle_system_id = 1"
            )
            .is_err()
        );
    }
}

#[cfg(test)]
mod scenario_tests {
    //! [`BridgeConfig::validate_in`] and the maps built from `[bridge.actuator]`, on the shipped
    //! calm helix with a `[bridge]` table added.
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

    use super::*;

    type AnyScenario = Scenario<toml::Value, toml::Value>;

    fn scenario(extra: &str) -> (AnyScenario, BridgeConfig) {
        let root = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"));
        let path = root.join("../configs/helix-calm.toml");
        let text = std::fs::read_to_string(&path).unwrap() + "\n" + extra;
        let s: AnyScenario = rig::config::parse(&text, &path).unwrap();
        let b = BridgeConfig::from_value(s.bridge.clone().unwrap()).unwrap();
        (s, b)
    }

    #[test]
    fn imu_rate_must_divide_the_inner_rate() {
        // GIVEN inner 500 Hz and an IMU at 200 Hz (valid on its own, not a divisor of 500)
        let (s, b) = scenario("[bridge]\nmode = \"px4-sim\"\n[bridge.sim]\nimu_rate_hz = 200\n");
        assert_eq!(s.rates.inner_hz, 500);
        // WHEN checked against the scenario THEN it is refused, naming the key
        let e = b.validate_in(&s, Mode::Lockstep).unwrap_err();
        assert_eq!(e.key, "bridge.sim.imu_rate_hz");
        // and 250 Hz is accepted
        let (s, b) = scenario("[bridge]\nmode = \"px4-sim\"\n[bridge.sim]\nimu_rate_hz = 250\n");
        b.validate_in(&s, Mode::Lockstep).unwrap();
    }

    #[test]
    fn px4_inner_answer_timeout_must_fit_the_lockstep_budget() {
        let extra = "[bridge]\nmode = \"px4-inner\"\n[bridge.sim]\nactuator_timeout_ms = 600000\n";
        let (s, b) = scenario(extra);
        let e = b.validate_in(&s, Mode::Lockstep).unwrap_err();
        assert_eq!(e.key, "bridge.sim.actuator_timeout_ms");
        // The budget binds in lockstep only.
        b.validate_in(&s, Mode::Realtime).unwrap();
    }

    #[test]
    fn rotor_speed_range_is_checked_with_the_vehicle_defaults() {
        // Only the minimum given, above the vehicle's maximum: an empty range.
        let (s, b) = scenario(&format!(
            "[bridge]\nmode = \"px4-sim\"\n[bridge.actuator]\nmin_rotor_speed_rad_s = {}\n",
            s_max() + 1.0
        ));
        let e = b.validate_in(&s, Mode::Lockstep).unwrap_err();
        assert_eq!(e.key, "bridge.actuator.max_rotor_speed_rad_s");
    }

    fn s_max() -> f64 {
        scenario("[bridge]\nmode = \"px4-sim\"\n")
            .0
            .vehicle
            .max_rotor_speed_rad_s
    }

    #[test]
    fn offboard_telemetry_may_not_outrun_the_outer_loop() {
        let extra = "[bridge]\nmode = \"offboard\"\n[bridge.offboard]\ntelemetry_rate_hz = 100\n";
        let (mut s, b) = scenario(extra);
        s.rates.outer_hz = 50;
        let e = b.validate_in(&s, Mode::Realtime).unwrap_err();
        assert_eq!(e.key, "bridge.offboard.telemetry_rate_hz");
        s.rates.outer_hz = 100;
        b.validate_in(&s, Mode::Realtime).unwrap();
    }

    #[test]
    fn px4_inner_thrust_follows_the_actuator_section() {
        // GIVEN speed-linear motors with limits of their own (not the vehicle's)
        let (s, b) = scenario(
            "[bridge]\nmode = \"px4-inner\"\n[bridge.actuator]\nlaw = \"linear\"\nmin_rotor_speed_rad_s = 150.0\nmax_rotor_speed_rad_s = 600.0\n",
        );
        let v = &s.vehicle;
        let map = b.thrust_map(v);
        assert_eq!(map.actuator.min_rotor_speed_rad_s, 150.0);
        for thrust in [2.5, 5.0, v.mass_kg * v.gravity_m_s2, 20.0, 35.0] {
            // WHEN a thrust is normalised for PX4 and PX4 drives every motor at that output
            let (t, clamped) = map.normalised(thrust);
            let omega = b.actuator_map(v).speed(t);
            // THEN the simulated rotors give that thrust back
            assert!(!clamped, "{thrust} N clamped");
            let back = 4.0 * v.thrust_coeff_n_s2 * omega * omega;
            assert!(
                (back - thrust).abs() < 1e-9 * thrust,
                "{thrust} N -> {back} N"
            );
            assert!((map.thrust_n(t) - thrust).abs() < 1e-9 * thrust);
        }
        // Out of range: clamped and flagged.
        assert_eq!(map.normalised(1e4), (1.0, true));
        assert_eq!(map.normalised(0.0), (0.0, true));
        assert_eq!(map.normalised(f64::NAN), (0.0, true));
    }
}

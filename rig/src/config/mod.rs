//! Typed scenario configuration: the sections every process shares, loading and validation.
//!
//! A scenario is one self-contained TOML file (see `configs/`). The controller sections
//! `[outer]` and `[inner]` are typed by the controller libraries; [`Scenario`] is generic over
//! them so that each process parses the whole file strictly (`deny_unknown_fields` at every
//! level) while only the supervisor needs to know every section's type. A process that does not
//! care about a section instantiates it as [`toml::Value`].

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

pub use crate::atmosphere::{AirConfig, DragConfig, Gust, Turbulence};
use crate::check::{bad, finite_in, positive};
use crate::error::{ConfigError, Result, RigError};
pub use crate::estimation::{AidingSensor, EstimatorKind, EstimatorSection, Outage};
use crate::msg::{AttitudeSetpoint, MotorCommand, ProcessKind, VehicleState};
pub use crate::reference::ReferenceConfig;
pub use crate::sensing::SensingConfig;
pub use crate::vehicle::Vehicle;

mod validate;

/// Timing mode of a run.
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
#[serde(rename_all = "lowercase")]
#[strum(serialize_all = "lowercase")]
pub enum Mode {
    /// The plant is the clock: deterministic, as fast as the processes go.
    Lockstep,
    /// Every process on its own absolute-deadline timer on CLOCK_MONOTONIC.
    Realtime,
}

impl Mode {
    /// Lower-case name, as in the config and on the command line.
    pub fn name(self) -> &'static str {
        self.into()
    }
}

/// A whole scenario file. `O` and `I` are the `[outer]` and `[inner]` section types.
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Scenario<O, I> {
    /// What to run and for how long.
    pub run: RunConfig,
    /// Loop rates.
    pub rates: Rates,
    /// Realtime-mode scheduling.
    pub realtime: RealtimeConfig,
    /// Lockstep-mode scheduling.
    pub lockstep: LockstepConfig,
    /// Airframe, motors and inertia.
    pub vehicle: Vehicle,
    /// State at t = 0.
    pub initial: InitialState,
    /// The trajectory to track.
    pub reference: ReferenceConfig,
    /// Harmonic wind forces (paper Table 3).
    pub wind: WindConfig,
    /// Model error: the plant's vehicle differs from `[vehicle]`, which is what the
    /// controllers are told; absent: the plant is `[vehicle]` exactly.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mismatch: Option<ModelMismatch>,
    /// The air around the vehicle (mean wind, gusts, turbulence), felt through `[drag]`;
    /// absent: still air.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub air: Option<AirConfig>,
    /// Aerodynamic drag of the plant; absent: none (the paper's model).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drag: Option<DragConfig>,
    /// What the loops see instead of the truth (noise, bias, delay); absent: the truth.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensing: Option<SensingConfig>,
    /// Which state the loops fly on: the truth, or the estimate of the `estimator` process
    /// from the vehicle's sensors; absent: the truth.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimator: Option<EstimatorSection>,
    /// Failsafe thresholds for stale inputs.
    pub failsafe: FailsafeConfig,
    /// Outer (position) loop, typed by `outer_loop::config::OuterConfig`.
    pub outer: O,
    /// Inner (attitude) loop, typed by `inner_loop::config::InnerConfig`.
    pub inner: I,
    /// MAVLink bridge, typed by `bridge::config::BridgeConfig`; absent: no bridge, our loops fly.
    /// (Its schema is the bridge's, put in by `rig schema`.)
    #[schemars(skip)]
    pub bridge: Option<toml::Value>,
    /// What the supervisor does when a process fails; absent: every process `never`.
    #[serde(default)]
    pub supervision: Supervision,
    /// Faults to inject at given cycles (`[[inject]]`, for tests and drills); absent: none.
    #[serde(default)]
    pub inject: Vec<Injection>,
    /// Serve the run live to Foxglove over its WebSocket protocol (`rig run --live` does the
    /// same); absent: no server, the run is still recorded to `run.mcap`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub live: Option<LiveConfig>,
    /// Where the processes run (`[hosts]`); absent: every process on the supervisor's host.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hosts: Option<HostsConfig>,
    /// How much of each plant step the run directory keeps (`[record]`); absent: every step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record: Option<RecordConfig>,
}

/// `[record]`: the rates of the recorded outputs, for long runs. The tracking metrics, the
/// timing and `estimation` are computed on every plant step whatever these say.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(deny_unknown_fields)]
pub struct RecordConfig {
    /// Rows of `trajectory.csv` per simulated second \[Hz\], a divisor of `rates.plant_hz`;
    /// absent: a row per plant step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub csv_rate_hz: Option<u32>,
    /// Messages per simulated second of `run.mcap`'s per-step channels (state, reference,
    /// command, setpoint, …) and of the live view, which is the same stream \[Hz\], a divisor of
    /// `rates.plant_hz`; absent: every plant step. The static scene and the cycle records are
    /// kept whole.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mcap_rate_hz: Option<u32>,
}

impl RecordConfig {
    /// Plant steps per recorded row for `rate_hz` (absent: 1) at `plant_hz`.
    pub fn every(rate_hz: Option<u32>, plant_hz: u32) -> u64 {
        rate_hz.map_or(1, |r| u64::from(plant_hz / r.max(1)))
    }

    /// Each rate a divisor of `plant_hz`.
    pub fn validate(&self, plant_hz: u32) -> std::result::Result<(), ConfigError> {
        for (key, rate) in [
            ("record.csv_rate_hz", self.csv_rate_hz),
            ("record.mcap_rate_hz", self.mcap_rate_hz),
        ] {
            if let Some(r) = rate
                && (r == 0 || r > plant_hz || !plant_hz.is_multiple_of(r))
            {
                return Err(bad(
                    key,
                    r,
                    &format!(
                        "a divisor of rates.plant_hz = {plant_hz} (a row every whole number of plant steps)"
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// `[hosts]`: processes placed on other computers, reached over iceoryx2's link with a Zenoh
/// carrier. A process not named under a `[[hosts.remote]]` runs on the supervisor's host.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct HostsConfig {
    /// How long a named host's `rig node` has to answer before the run is refused \[ms\].
    pub answer_timeout_ms: u64,
    /// Silence after which the link to a host counts as lost (the Zenoh lease) \[ms\].
    pub lease_ms: u64,
    /// How often each end of the link moves the samples that arrived on either side \[µs\].
    /// Each look costs CPU on the supervisor's and the node's core; a sample waits half of it
    /// on average at each end.
    pub link_poll_us: u64,
    /// The remote hosts (one per run for now).
    pub remote: Vec<RemoteHost>,
}

/// One `[[hosts.remote]]`: a computer running `rig node`, and the processes it runs.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RemoteHost {
    /// The host's name, as its `rig node --name` says it.
    pub name: String,
    /// Zenoh endpoint its `rig node` listens on, `tcp/<address>:<port>`.
    pub address: String,
    /// The processes it runs: `plant`, `inner-loop`, `outer-loop`.
    pub processes: Vec<ProcessKind>,
}

impl HostsConfig {
    /// The remote host `kind` runs on, if any.
    pub fn host_of(&self, kind: ProcessKind) -> Option<&RemoteHost> {
        self.remote.iter().find(|h| h.processes.contains(&kind))
    }

    /// Checks the section (see the field docs).
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        if !(100..=60_000).contains(&self.answer_timeout_ms) {
            return Err(bad(
                "hosts.answer_timeout_ms",
                self.answer_timeout_ms,
                "[100, 60000] ms",
            ));
        }
        if !(100..=60_000).contains(&self.lease_ms) {
            return Err(bad("hosts.lease_ms", self.lease_ms, "[100, 60000] ms"));
        }
        if !(50..=100_000).contains(&self.link_poll_us) {
            return Err(bad(
                "hosts.link_poll_us",
                self.link_poll_us,
                "[50, 100000] µs",
            ));
        }
        if self.remote.len() != 1 {
            return Err(bad(
                "hosts.remote",
                format!("{} hosts", self.remote.len()),
                "exactly one remote host (a run across three or more computers is not supported yet)",
            ));
        }
        for h in &self.remote {
            let name_ok = !h.name.is_empty()
                && h.name.len() <= 64
                && h.name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
            if !name_ok {
                return Err(bad(
                    "hosts.remote.name",
                    format!("\"{}\"", h.name),
                    "1 to 64 letters, digits, `-` or `_`",
                ));
            }
            let addr_ok = h
                .address
                .strip_prefix("tcp/")
                .and_then(|a| a.rsplit_once(':'))
                .is_some_and(|(host, port)| !host.is_empty() && port.parse::<u16>().is_ok());
            if !addr_ok {
                return Err(bad(
                    "hosts.remote.address",
                    format!("\"{}\"", h.address),
                    "a Zenoh TCP endpoint `tcp/<address>:<port>`",
                ));
            }
            let mut seen = Vec::new();
            for &k in &h.processes {
                if k == ProcessKind::Bridge || seen.contains(&k) {
                    return Err(bad(
                        "hosts.remote.processes",
                        format!(
                            "{:?}",
                            h.processes.iter().map(|k| k.name()).collect::<Vec<_>>()
                        ),
                        "distinct names of plant, inner-loop, outer-loop",
                    ));
                }
                seen.push(k);
            }
            if seen.is_empty() {
                return Err(bad(
                    "hosts.remote.processes",
                    "[]",
                    "at least one of plant, inner-loop, outer-loop",
                ));
            }
        }
        Ok(())
    }
}

/// Why a lockstep run is refused across hosts (the error's "allowed" part).
pub const LOCKSTEP_ACROSS_HOSTS: &str = "\"realtime\" with [hosts]: the link between hosts carries the \
     samples but not the publishers' backpressure (its carrier drops when its inbox is full), \
     and a lockstep run must lose none";

/// `[live]`: the Foxglove WebSocket server of a run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LiveConfig {
    /// Address the server listens on, `host:port` (port 0: any free port, printed at the
    /// start). Loopback unless the scenario names another interface.
    pub address: String,
}

impl LiveConfig {
    /// The address Foxglove's app connects to by default.
    pub const DEFAULT_ADDRESS: &'static str = "127.0.0.1:8765";

    /// The address as a socket address.
    pub fn socket_addr(&self) -> std::result::Result<std::net::SocketAddr, ConfigError> {
        self.address.parse().map_err(|_| {
            bad(
                "live.address",
                &self.address,
                "an IP address and port, `host:port`",
            )
        })
    }
}

/// `[run]`
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Scenario name, used in run directory names.
    pub name: String,
    /// Simulated duration \[s\], (0, 3600].
    pub duration_s: f64,
    /// Default timing mode; `rig run --mode` overrides it.
    pub mode: Mode,
    /// Controller parameter set whose `[outer]` and `[inner]` tables the scenario's own are
    /// laid over: `"paper"`, `"tuned"` or a file path relative to the scenario (resolved by
    /// the supervisor before anything else reads the scenario). Absent: the scenario carries
    /// every gain itself.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub params: Option<String>,
}

/// `[rates]`: every rate must divide the plant rate.
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Rates {
    /// Plant integration rate \[Hz\], [100, 10000].
    pub plant_hz: u32,
    /// Inner (attitude) loop rate \[Hz\]; divides `plant_hz`.
    pub inner_hz: u32,
    /// Outer (position) loop rate \[Hz\]; divides `plant_hz` and is at most `inner_hz`.
    pub outer_hz: u32,
}

impl Rates {
    /// Plant steps per inner-loop cycle.
    pub fn inner_ratio(&self) -> u64 {
        u64::from(self.plant_hz / self.inner_hz)
    }
    /// Plant steps per outer-loop cycle.
    pub fn outer_ratio(&self) -> u64 {
        u64::from(self.plant_hz / self.outer_hz)
    }
    /// Plant step \[ns\].
    pub fn plant_period_ns(&self) -> u64 {
        1_000_000_000 / u64::from(self.plant_hz)
    }
}

/// `[realtime]`: cores, phases and the miss tolerance for realtime runs.
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RealtimeConfig {
    /// Core the plant is pinned to (index into the cores core_affinity reports).
    pub plant_core: usize,
    /// Core the inner loop is pinned to.
    pub inner_core: usize,
    /// Core the outer loop is pinned to.
    pub outer_core: usize,
    /// Core the supervisor (recorder) is pinned to.
    pub supervisor_core: usize,
    /// Offset of the inner loop's cycle grid after the plant's \[µs\], below the inner period.
    pub inner_phase_us: u64,
    /// Offset of the outer loop's cycle grid after the plant's \[µs\], below the outer period.
    pub outer_phase_us: u64,
    /// A cycle that starts later than this after its scheduled time is a deadline miss \[µs\].
    pub start_tolerance_us: u64,
    /// After publishing a state the inner loop is due at, the plant waits up to this long for
    /// the motor command computed from it and applies it over this very step, as lockstep
    /// does \[µs\], below the plant period minus the start tolerance. 0: the plant takes the
    /// newest command at its next tick, one plant period of state-to-actuation latency.
    /// A command later than the window is applied at the next tick and counted
    /// (`timing.plant.fallbacks`). The window is counted from the step's scheduled time, not
    /// from when it started: a step that woke late waits that much less.
    pub plant_command_wait_us: u64,
    /// Delay from the start command to the first cycle of every process \[ms\], [1, 5000].
    pub start_delay_ms: u64,
    /// Base SCHED_FIFO priority, [0, 99]; 0 keeps SCHED_OTHER. Priorities are rate-monotonic
    /// (`rig::exec::rate_monotonic_priority`): outer loop = base, inner loop = base + 1, plant =
    /// base + 2. Where the system refuses it, the process log says so and the run goes on
    /// under SCHED_OTHER.
    pub fifo_priority: i32,
    /// Keep the rig's cores out of idle with a SCHED_IDLE spinner per core (the supervisor
    /// runs them). On a VM an idle vCPU halts, and waking it costs hundreds of µs; a spinner
    /// at idle priority yields to every real task at once but keeps the vCPU running.
    pub keep_cores_awake: bool,
}

/// `[lockstep]`
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LockstepConfig {
    /// Core every process is pinned to in lockstep mode: the processes take turns, and a
    /// wake-up on the same core is a context switch (~6 µs here, through the run's wake board)
    /// against ~90 µs across cores, where an idle vCPU must wake first (DESIGN.md).
    pub core: usize,
    /// Core the supervisor (recorder) is pinned to in lockstep mode. Another core than
    /// `core`: the recorder drains and writes the states every millisecond, and on the rig's
    /// core it would delay the loops' wake-ups.
    pub supervisor_core: usize,
    /// A loop that has not answered within this time aborts the run \[ms\], [10, 600000].
    pub answer_timeout_ms: u64,
}

/// `[initial]`
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct InitialState {
    /// Position \[m\]; z ≥ 0 (the ground is z = 0).
    pub position_m: [f64; 3],
    /// Velocity \[m/s\].
    pub velocity_m_s: [f64; 3],
    /// Roll, pitch, yaw (ZYX) \[deg\].
    pub attitude_rpy_deg: [f64; 3],
    /// Rotor speed of all four rotors at t = 0 \[rad/s\], within the rotor speed limits.
    pub rotor_speed_rad_s: f64,
}

/// `[failsafe]`: what the loops and the plant do when their input goes stale. Ages are in
/// simulated time (in realtime mode, simulated time is wall time), so lockstep runs stay
/// deterministic.
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FailsafeConfig {
    /// The inner loop holds a level attitude at hover thrust when the newest attitude setpoint
    /// was computed from a state older than this \[ms\], [1, 10000].
    pub setpoint_timeout_ms: u64,
    /// The plant holds the last motor command while it is younger than this \[ms\] and then
    /// cuts the motors to the minimum rotor speed, [1, 10000].
    pub command_timeout_ms: u64,
}

/// `[wind]`: `F_i(t) = A_i sin(2π f_i t + φ_i)` in the world frame (paper Table 3).
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct WindConfig {
    /// Apply the wind forces.
    pub enabled: bool,
    /// Amplitudes `A` per world axis \[N\], each ≥ 0.
    pub amplitude_n: [f64; 3],
    /// Frequencies `f` \[Hz\], each ≥ 0.
    pub frequency_hz: [f64; 3],
    /// Phases `φ` \[rad\].
    pub phase_rad: [f64; 3],
}

/// `[mismatch]`: the plant's vehicle as scale factors of `[vehicle]` (what the controllers
/// are told), each in [0.5, 2]. The plant's mass is `vehicle.mass_kg × mass_scale`, its inertia
/// `vehicle.inertia_kg_m2 × inertia_scale` (each axis), its rotors' thrust coefficient
/// `vehicle.thrust_coeff_n_s2 × thrust_coeff_scale`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ModelMismatch {
    /// Plant mass over `vehicle.mass_kg`.
    pub mass_scale: f64,
    /// Plant inertia over `vehicle.inertia_kg_m2`, every axis.
    pub inertia_scale: f64,
    /// Plant thrust coefficient over `vehicle.thrust_coeff_n_s2`.
    pub thrust_coeff_scale: f64,
}

impl ModelMismatch {
    /// The vehicle the plant flies: `told` scaled.
    pub fn apply(&self, told: &Vehicle) -> Vehicle {
        Vehicle {
            mass_kg: told.mass_kg * self.mass_scale,
            inertia_kg_m2: told.inertia_kg_m2.map(|j| j * self.inertia_scale),
            thrust_coeff_n_s2: told.thrust_coeff_n_s2 * self.thrust_coeff_scale,
            ..*told
        }
    }
}

/// `[supervision]`: a restart policy per process, and what losing the autopilot behind the
/// bridge does.
///
/// ```toml
/// [supervision]
/// outer = { restart = "on-failure", max_restarts = 3 }
/// autopilot = { on_loss = "reconnect" }
/// ```
#[derive(Debug, Clone, Default, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Supervision {
    /// The plant. It is the rig's clock: only `never` is allowed (a new plant would start
    /// from the initial state, so the run would no longer be one flight).
    #[serde(default)]
    pub plant: RestartPolicy,
    /// The inner loop.
    #[serde(default)]
    pub inner: RestartPolicy,
    /// The outer loop.
    #[serde(default)]
    pub outer: RestartPolicy,
    /// The autopilot (PX4) behind the bridge in modes `px4-sim` and `px4-inner`.
    #[serde(default)]
    pub autopilot: AutopilotPolicy,
}

/// `[supervision.autopilot]`
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(deny_unknown_fields)]
pub struct AutopilotPolicy {
    /// What a lost simulator link (the autopilot closed it, or stopped answering in lockstep)
    /// does to the run; default `fail`.
    #[serde(default)]
    pub on_loss: OnAutopilotLoss,
}

/// See [`AutopilotPolicy::on_loss`].
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum OnAutopilotLoss {
    /// Any loss fails the run.
    #[default]
    Fail,
    /// The bridge waits for the autopilot to connect again; the loss is reported, and the run
    /// fails only if the autopilot is not connected when it ends.
    Reconnect,
}

impl Supervision {
    /// The policy of `kind` (the bridge is never restarted: its peer's session would be lost;
    /// nor is the estimator: a new filter would start from nothing in flight).
    pub fn policy(&self, kind: ProcessKind) -> RestartPolicy {
        match kind {
            ProcessKind::Plant => self.plant,
            ProcessKind::Inner => self.inner,
            ProcessKind::Outer => self.outer,
            ProcessKind::Bridge | ProcessKind::Estimator => RestartPolicy::default(),
        }
    }
}

/// When the supervisor restarts a failed process.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(deny_unknown_fields)]
pub struct RestartPolicy {
    /// `never`: a failure ends the run; `on-failure`: restart the process.
    pub restart: Restart,
    /// At most this many restarts in one run, [0, 100]; the next failure ends the run.
    #[serde(default)]
    pub max_restarts: u32,
}

/// See [`RestartPolicy::restart`].
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    /// A failure ends the run.
    #[default]
    Never,
    /// The supervisor starts the process again and it rejoins the running rig (realtime
    /// mode only: in lockstep the plant cannot wait for a process that is starting).
    OnFailure,
}

/// One injected fault (`[[inject]]`): in cycle `cycle` of `process`, `fault` happens.
///
/// ```toml
/// [[inject]]
/// process = "inner-loop"   # plant | inner-loop | outer-loop
/// cycle = 200              # the process's cycle index from 0 (realtime: its grid index)
/// fault = "overrun"        # overrun | nan-output
/// busy_us = 2500           # overrun only: extra busy time in that cycle
/// ```
///
/// `overrun` busy-waits `busy_us` after the cycle's work, so the cycle ends late; `nan-output`
/// publishes the cycle's output (the plant's state, the inner loop's motor command, the outer
/// loop's setpoint) with NaN in every float, to drive the receivers' non-finite fallbacks.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Injection {
    /// Which process.
    pub process: ProcessKind,
    /// Cycle index of that process; where the realtime timer skips it, the fault happens in
    /// the first cycle run after it ([`Injector`]).
    pub cycle: u64,
    /// What happens.
    pub fault: Fault,
    /// Extra busy time for `overrun` \[µs\], [1, 1000000]; not allowed for other faults.
    #[serde(default)]
    pub busy_us: Option<u64>,
}

/// See [`Injection::fault`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Fault {
    /// The cycle's work takes `busy_us` longer.
    Overrun,
    /// The cycle's output is published with NaN fields.
    NanOutput,
}

/// A message that can carry an injected NaN fault.
pub trait Poison {
    /// The message with NaN in every float it carries to its receivers.
    fn poisoned(self) -> Self;
}

impl Poison for VehicleState {
    fn poisoned(self) -> Self {
        VehicleState::poisoned(self)
    }
}

impl Poison for AttitudeSetpoint {
    fn poisoned(self) -> Self {
        AttitudeSetpoint::poisoned(self)
    }
}

impl Poison for MotorCommand {
    fn poisoned(self) -> Self {
        MotorCommand::poisoned(self)
    }
}

/// The faults of one process, each fired once: in its cycle, or, where the realtime timer
/// skipped that cycle, in the first cycle run after it (a drill that is not flown because the
/// machine stalled over its cycle would be a fault that silently never happened). A fault
/// whose cycle is before the first cycle this process runs (a restarted process joining the
/// grid later) belongs to the process it replaced and does not fire.
#[derive(Debug, Clone, Default)]
pub struct Injector {
    /// The faults not fired yet: cycle, fault, extra busy time \[ns\].
    pending: Vec<(u64, Fault, u64)>,
    /// The first cycle run.
    first: Option<u64>,
}

impl Injector {
    /// The injections of `scenario` that concern `kind`.
    pub fn for_process(injections: &[Injection], kind: ProcessKind) -> Self {
        Self {
            pending: injections
                .iter()
                .filter(|i| i.process == kind)
                .map(|i| (i.cycle, i.fault, i.busy_us.unwrap_or(0) * 1000))
                .collect(),
            first: None,
        }
    }

    /// Fires the pending faults of kind `fault` due by cycle `cycle`; returns what they sum to
    /// (extra busy time) and whether there was one.
    fn fire(&mut self, cycle: u64, fault: Fault) -> (u64, bool) {
        let first = *self.first.get_or_insert(cycle);
        let mut busy_ns = 0;
        let mut fired = false;
        self.pending.retain(|&(c, f, ns)| {
            let due = f == fault && c <= cycle;
            if due && c >= first {
                busy_ns += ns;
                fired = true;
            }
            !due
        });
        (busy_ns, fired)
    }

    /// Extra busy time in cycle `cycle` \[ns\] (0: none).
    pub fn overrun_ns(&mut self, cycle: u64) -> u64 {
        self.fire(cycle, Fault::Overrun).0
    }

    /// True if cycle `cycle`'s output is to be published with NaN fields.
    pub fn nan_output(&mut self, cycle: u64) -> bool {
        self.fire(cycle, Fault::NanOutput).1
    }

    /// `msg` as cycle `cycle` publishes it: poisoned if a `nan-output` fault is due.
    pub fn output<T: Poison>(&mut self, cycle: u64, msg: T) -> T {
        if self.nan_output(cycle) {
            msg.poisoned()
        } else {
            msg
        }
    }
}

impl<O, I> Scenario<O, I> {
    /// The same scenario with `outer` and `inner` as its loops' sections, every other section
    /// as it is: a stage built from it flies those loops (a bench that flies each controller
    /// through the real stages).
    pub fn with_loops<O2, I2>(&self, outer: O2, inner: I2) -> Scenario<O2, I2> {
        Scenario {
            run: self.run.clone(),
            rates: self.rates.clone(),
            realtime: self.realtime.clone(),
            lockstep: self.lockstep.clone(),
            vehicle: self.vehicle,
            initial: self.initial.clone(),
            reference: self.reference.clone(),
            wind: self.wind.clone(),
            mismatch: self.mismatch,
            air: self.air.clone(),
            drag: self.drag,
            sensing: self.sensing,
            estimator: self.estimator.clone(),
            failsafe: self.failsafe.clone(),
            bridge: self.bridge.clone(),
            supervision: self.supervision.clone(),
            inject: self.inject.clone(),
            live: self.live.clone(),
            hosts: self.hosts.clone(),
            record: self.record,
            outer,
            inner,
        }
    }

    /// Number of plant steps in the run.
    pub fn plant_steps(&self) -> u64 {
        (self.run.duration_s * f64::from(self.rates.plant_hz)).round() as u64
    }
}

/// Parses a scenario from TOML text. `origin` names the file in errors.
pub fn parse<O: DeserializeOwned, I: DeserializeOwned>(
    text: &str,
    origin: &Path,
) -> Result<Scenario<O, I>> {
    toml::from_str(text).map_err(|e| RigError::ConfigParse {
        file: origin.to_path_buf(),
        message: e.to_string(),
    })
}

/// Reads, parses and validates the shared sections of a scenario file.
pub fn load<O: DeserializeOwned, I: DeserializeOwned>(path: &Path) -> Result<Scenario<O, I>> {
    let text = std::fs::read_to_string(path).map_err(|e| RigError::Io {
        what: format!("reading {}", path.display()),
        source: e,
    })?;
    let s: Scenario<O, I> = parse(&text, path)?;
    s.validate().map_err(|e| e.in_file(path))?;
    Ok(s)
}

impl ConfigError {
    /// Attaches the file name.
    pub fn in_file(self, file: &Path) -> RigError {
        RigError::ConfigInvalid {
            file: PathBuf::from(file),
            error: self,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_are_named_as_in_the_config() {
        for (mode, name) in [(Mode::Lockstep, "lockstep"), (Mode::Realtime, "realtime")] {
            assert_eq!(mode.name(), name);
            assert_eq!(serde_json::to_string(&mode).unwrap(), format!("\"{name}\""));
        }
    }

    type Any = Scenario<toml::Value, toml::Value>;

    fn shipped() -> String {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/helix-calm.toml");
        std::fs::read_to_string(path).unwrap()
    }

    fn with(extra: &str) -> std::result::Result<Any, String> {
        let text = format!("{}\n{extra}\n", shipped());
        let s: Any = parse(&text, Path::new("t.toml")).map_err(|e| e.to_string())?;
        s.validate().map_err(|e| e.key)?;
        Ok(s)
    }

    fn hosts(mode: &str, poll_us: u64, remotes: &str) -> std::result::Result<Any, String> {
        let text = shipped().replace("mode = \"lockstep\"", &format!("mode = \"{mode}\""));
        let text = format!(
            "{text}\n[hosts]\nanswer_timeout_ms = 5000\nlease_ms = 1000\nlink_poll_us = {poll_us}\n{remotes}"
        );
        let s: Any = parse(&text, Path::new("t.toml")).map_err(|e| e.to_string())?;
        s.validate().map_err(|e| e.key)?;
        Ok(s)
    }

    fn remote(name: &str, address: &str, processes: &str) -> String {
        format!(
            "[[hosts.remote]]\nname = \"{name}\"\naddress = \"{address}\"\nprocesses = {processes}\n"
        )
    }

    #[test]
    fn hosts_place_processes_and_bad_sections_name_their_key() {
        let loops = r#"["inner-loop", "outer-loop"]"#;
        let ok = hosts(
            "realtime",
            200,
            &remote("flight", "tcp/10.0.0.2:7447", loops),
        )
        .unwrap();
        let h = ok.hosts.unwrap();
        assert_eq!(
            h.host_of(ProcessKind::Inner).map(|h| h.name.as_str()),
            Some("flight")
        );
        assert_eq!(h.host_of(ProcessKind::Plant), None);
        let err = |mode, poll, remotes: String| hosts(mode, poll, &remotes).err();
        let flight = |addr: &str, procs: &str| remote("flight", addr, procs);
        assert_eq!(
            err("lockstep", 200, flight("tcp/10.0.0.2:7447", loops)).as_deref(),
            Some("run.mode")
        );
        assert_eq!(
            err("realtime", 10, flight("tcp/10.0.0.2:7447", loops)).as_deref(),
            Some("hosts.link_poll_us")
        );
        for addr in [
            "10.0.0.2:7447",
            "tcp/10.0.0.2",
            "tcp/:7447",
            "udp/10.0.0.2:7447",
        ] {
            assert_eq!(
                err("realtime", 200, flight(addr, loops)).as_deref(),
                Some("hosts.remote.address"),
                "{addr}"
            );
        }
        for procs in [r#"["inner-loop", "inner-loop"]"#, r#"["bridge"]"#, "[]"] {
            assert_eq!(
                err("realtime", 200, flight("tcp/10.0.0.2:7447", procs)).as_deref(),
                Some("hosts.remote.processes"),
                "{procs}"
            );
        }
        assert_eq!(
            err("realtime", 200, remote("a b", "tcp/10.0.0.2:7447", loops)).as_deref(),
            Some("hosts.remote.name")
        );
        let two = flight("tcp/10.0.0.2:7447", loops)
            + &remote("ground", "tcp/10.0.0.3:7447", r#"["plant"]"#);
        assert_eq!(err("realtime", 200, two).as_deref(), Some("hosts.remote"));
        assert!(
            hosts("realtime", 200, "remote = []\n")
                .err()
                .is_some_and(|k| k == "hosts.remote")
        );
    }

    #[test]
    fn injections_parse_and_are_looked_up_per_process_and_cycle() {
        let s = with(
            r#"
[[inject]]
process = "inner-loop"
cycle = 7
fault = "overrun"
busy_us = 30
[[inject]]
process = "plant"
cycle = 9
fault = "nan-output"
"#,
        )
        .unwrap();
        let mut inner = Injector::for_process(&s.inject, ProcessKind::Inner);
        assert_eq!(inner.overrun_ns(6), 0);
        assert_eq!(inner.overrun_ns(7), 30_000);
        assert_eq!(inner.overrun_ns(7), 0, "a fault fires once");
        assert!(!inner.nan_output(9));
        let mut plant = Injector::for_process(&s.inject, ProcessKind::Plant);
        assert!(!plant.nan_output(7));
        assert_eq!(plant.overrun_ns(7), 0);
        // a cycle the timer skipped: the fault fires in the first cycle run after it
        assert!(plant.nan_output(11) && !plant.nan_output(12));
        // a process that starts after a fault's cycle (a restart) does not fire it
        let mut late = Injector::for_process(&s.inject, ProcessKind::Inner);
        assert_eq!(late.overrun_ns(8), 0);
        assert_eq!(late.overrun_ns(9), 0);
    }

    #[test]
    fn a_model_mismatch_scales_the_plants_vehicle_only_and_is_range_checked() {
        // GIVEN [mismatch] with a 20 % heavier, 10 % stiffer-to-turn vehicle and 5 % weaker rotors
        let s =
            with("[mismatch]\nmass_scale = 1.2\ninertia_scale = 1.1\nthrust_coeff_scale = 0.95")
                .unwrap();
        let m = s.mismatch.unwrap();
        let plant = m.apply(&s.vehicle);
        // THEN the plant's vehicle is scaled and everything else kept
        assert_eq!(plant.mass_kg, s.vehicle.mass_kg * 1.2);
        for a in 0..3 {
            assert_eq!(plant.inertia_kg_m2[a], s.vehicle.inertia_kg_m2[a] * 1.1);
        }
        assert_eq!(plant.thrust_coeff_n_s2, s.vehicle.thrust_coeff_n_s2 * 0.95);
        assert_eq!(plant.arm_length_m, s.vehicle.arm_length_m);
        assert_eq!(plant.max_rotor_speed_rad_s, s.vehicle.max_rotor_speed_rad_s);
        // AND a scale outside [0.5, 2] (or not a number) is refused, naming its key
        for (text, key) in [
            (
                "mass_scale = 2.5\ninertia_scale = 1.0\nthrust_coeff_scale = 1.0",
                "mismatch.mass_scale",
            ),
            (
                "mass_scale = 1.0\ninertia_scale = 0.4\nthrust_coeff_scale = 1.0",
                "mismatch.inertia_scale",
            ),
            (
                "mass_scale = 1.0\ninertia_scale = 1.0\nthrust_coeff_scale = nan",
                "mismatch.thrust_coeff_scale",
            ),
        ] {
            assert_eq!(with(&format!("[mismatch]\n{text}")).unwrap_err(), key);
        }
        // AND without [mismatch] there is none
        assert!(with("").unwrap().mismatch.is_none());
    }

    #[test]
    fn bad_injections_and_policies_name_their_key() {
        let cases = [
            (
                "[[inject]]\nprocess = \"inner-loop\"\ncycle = 1\nfault = \"overrun\"",
                "inject[0].busy_us",
            ),
            (
                "[[inject]]\nprocess = \"plant\"\ncycle = 1\nfault = \"nan-output\"\nbusy_us = 5",
                "inject[0].busy_us",
            ),
            (
                "[[inject]]\nprocess = \"bridge\"\ncycle = 1\nfault = \"nan-output\"",
                "inject[0].process",
            ),
            (
                "[supervision]\nplant = { restart = \"on-failure\", max_restarts = 1 }",
                "supervision.plant.restart",
            ),
            (
                "[supervision]\nouter = { restart = \"on-failure\", max_restarts = 101 }",
                "supervision.outer.max_restarts",
            ),
        ];
        for (extra, key) in cases {
            assert_eq!(with(extra).err().as_deref(), Some(key), "{extra}");
        }
        // Unknown processes, faults and policy keys are parse errors.
        for extra in [
            "[[inject]]\nprocess = \"gcs\"\ncycle = 1\nfault = \"nan-output\"",
            "[[inject]]\nprocess = \"plant\"\ncycle = 1\nfault = \"melt\"",
            "[supervision]\ninner = { restart = \"always\" }",
            "[supervision]\ninner = { restart = \"never\", retries = 2 }",
        ] {
            assert!(with(extra).is_err(), "{extra}");
        }
    }

    #[test]
    fn an_outer_period_that_is_not_a_whole_number_of_inner_periods_is_refused() {
        // GIVEN plant 1000 Hz, inner 500 Hz, outer 200 Hz: every rate divides the plant's, but
        // an outer tick (every 5 plant steps) falls between inner ticks (every 2)
        let text = shipped().replace("outer_hz = 50", "outer_hz = 200");
        assert!(text.contains("outer_hz = 200") && text.contains("inner_hz = 500"));
        let s: Any = parse(&text, Path::new("t.toml")).unwrap();
        // THEN validation names the key and says why
        let e = s.validate().unwrap_err();
        assert_eq!(e.key, "rates.outer_hz");
        assert!(e.allowed.contains("divides rates.inner_hz"), "{e}");
        // while 100 Hz (5 inner periods) is fine
        let text = shipped().replace("outer_hz = 50", "outer_hz = 100");
        let s: Any = parse(&text, Path::new("t.toml")).unwrap();
        assert!(s.validate().is_ok());
    }

    #[test]
    fn supervision_defaults_to_never() {
        let s = with("").unwrap();
        for &k in <ProcessKind as strum::VariantArray>::VARIANTS {
            assert_eq!(s.supervision.policy(k).restart, Restart::Never);
        }
    }
}

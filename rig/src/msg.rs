//! Wire types every process shares: `#[repr(C)]`, `Copy`, `ZeroCopySend`, with explicit type names.
//!
//! Every message carries a [`Stamp`]: its own sequence number and publish time, and the sequence
//! number and publish time of the plant state it was computed from. All times are
//! `CLOCK_MONOTONIC` nanoseconds, a clock every process on the machine shares, so hop latency is
//! `receive − publish` and state-to-actuation latency is `receive − source_publish`.
//!
//! Units are in the field names. Quaternions are `[w, x, y, z]`, rotating body (FLU) to world
//! (z up).

use iceoryx2::prelude::*;

/// Sequence number used when a message has no source (for example before the first command).
pub const NO_SEQ: u64 = u64::MAX;

/// Identity and timing of one message.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("quadrig::Stamp")]
pub struct Stamp {
    /// Sequence number of this message on its topic, from 0.
    pub seq: u64,
    /// When this message was published [ns, CLOCK_MONOTONIC].
    pub publish_ns: u64,
    /// Sequence number of the plant state this message was computed from ([`NO_SEQ`] if none).
    pub source_seq: u64,
    /// Publish time of that plant state [ns, CLOCK_MONOTONIC].
    pub source_publish_ns: u64,
}

impl Stamp {
    /// The stamp of a stage's output before the executor seals it
    /// ([`crate::stage::Envelope`]).
    pub const UNSEALED: Self = Self {
        seq: NO_SEQ,
        publish_ns: 0,
        source_seq: NO_SEQ,
        source_publish_ns: 0,
    };

    /// A stamp for a message computed from nothing yet.
    pub const fn unsourced(seq: u64, publish_ns: u64) -> Self {
        Self {
            seq,
            publish_ns,
            source_seq: NO_SEQ,
            source_publish_ns: 0,
        }
    }
}

/// Flag bits of [`VehicleState::flags`].
pub mod state_flags {
    /// The last state of the run: consumers finish after seeing it.
    pub const END_OF_RUN: u32 = 1 << 0;
    /// The vehicle rests on the ground (contact constraint active).
    pub const ON_GROUND: u32 = 1 << 1;
    /// `sensed` holds what the loops see (`[sensing]`: noise, bias, delay), not the truth.
    pub const SENSED: u32 = 1 << 2;
}

/// The kinematics as the loops sense them (`[sensing]`); the rest of [`VehicleState`] is the
/// truth, which the recorder and the metrics use.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("quadrig::Sensed")]
pub struct Sensed {
    /// Position \[m\].
    pub position_m: [f64; 3],
    /// Velocity \[m/s\].
    pub velocity_m_s: [f64; 3],
    /// Attitude `[w, x, y, z]`.
    pub attitude_wxyz: [f64; 4],
    /// Body rates \[rad/s\].
    pub body_rates_rad_s: [f64; 3],
    /// How uncertain the position is: σ per axis \[m\], the estimator's covariance diagonal,
    /// or the noise `[sensing]` adds (zero on the truth).
    pub position_sigma_m: [f64; 3],
    /// How uncertain the velocity is: σ per axis \[m/s\], as `position_sigma_m`.
    pub velocity_sigma_m_s: [f64; 3],
    /// How uncertain the attitude is: σ of the small rotation about each body axis that takes
    /// `attitude_wxyz` to the true attitude \[rad\], as `position_sigma_m`.
    pub attitude_sigma_rad: [f64; 3],
}

/// The plant's truth state, published once per plant step.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quadrig::VehicleState")]
pub struct VehicleState {
    /// `seq` is the plant step `k`; the source of a state is the state itself.
    pub stamp: Stamp,
    /// Simulated time `k · dt` \[ns\].
    pub sim_time_ns: u64,
    /// Position in the world frame \[m\].
    pub position_m: [f64; 3],
    /// Velocity in the world frame \[m/s\].
    pub velocity_m_s: [f64; 3],
    /// Attitude quaternion `[w, x, y, z]`, body → world.
    pub attitude_wxyz: [f64; 4],
    /// Body angular rates `[p, q, r]` \[rad/s\].
    pub body_rates_rad_s: [f64; 3],
    /// Rotor speeds, rotors 1–4 (numbering in `plant::mixer`) \[rad/s\].
    pub rotor_speed_rad_s: [f64; 4],
    /// Rotor speed command the plant applied over the step that ended at this state \[rad/s\].
    pub applied_command_rad_s: [f64; 4],
    /// Sequence number of the motor command applied over that step ([`NO_SEQ`] if none yet).
    pub applied_command_seq: u64,
    /// External force on the vehicle at this time, world frame \[N\]: the `[wind]` force plus
    /// the `[drag]` in the `[air]`.
    pub wind_force_n: [f64; 3],
    /// What the loops sense, when [`state_flags::SENSED`] is set.
    pub sensed: Sensed,
    /// Bit set of [`state_flags`].
    pub flags: u32,
    /// Explicit padding so the layout has no implicit holes.
    pub reserved: u32,
}

impl VehicleState {
    /// The state as the loops see it: with [`state_flags::SENSED`], the sensed kinematics in
    /// place of the true ones; otherwise the state itself.
    pub fn as_sensed(&self) -> Self {
        if self.flags & state_flags::SENSED == 0 {
            return *self;
        }
        Self {
            position_m: self.sensed.position_m,
            velocity_m_s: self.sensed.velocity_m_s,
            attitude_wxyz: self.sensed.attitude_wxyz,
            body_rates_rad_s: self.sensed.body_rates_rad_s,
            ..*self
        }
    }

    /// This state with NaN in every kinematic field (fault injection, `rig::config::Fault`).
    pub fn poisoned(mut self) -> Self {
        self.position_m = [f64::NAN; 3];
        self.velocity_m_s = [f64::NAN; 3];
        self.attitude_wxyz = [f64::NAN; 4];
        self.body_rates_rad_s = [f64::NAN; 3];
        self.sensed = Sensed {
            position_m: [f64::NAN; 3],
            velocity_m_s: [f64::NAN; 3],
            attitude_wxyz: [f64::NAN; 4],
            body_rates_rad_s: [f64::NAN; 3],
            position_sigma_m: [f64::NAN; 3],
            velocity_sigma_m_s: [f64::NAN; 3],
            attitude_sigma_rad: [f64::NAN; 3],
        };
        self
    }
}

/// The outer loop's output: collective thrust and attitude for the inner loop.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quadrig::AttitudeSetpoint")]
pub struct AttitudeSetpoint {
    /// Identity and source state.
    pub stamp: Stamp,
    /// Collective thrust `U1` \[N\].
    pub thrust_n: f64,
    /// Desired attitude `[w, x, y, z]`, body → world.
    pub attitude_wxyz: [f64; 4],
    /// Feed-forward yaw rate \[rad/s\].
    pub yaw_rate_rad_s: f64,
    /// Norm of the reference velocity at this time \[m/s\] (inner-loop gain scheduling).
    pub reference_speed_m_s: f64,
    /// Which outer controller ran (`outer_loop::OuterVariant::code`).
    pub controller: u32,
    /// Outcome of this step: a [`SetpointStatus`] as u32.
    pub status: u32,
    /// Compute time of this step \[ns\].
    pub compute_ns: u64,
}

impl AttitudeSetpoint {
    /// This setpoint with NaN in every command field (fault injection).
    pub fn poisoned(mut self) -> Self {
        self.thrust_n = f64::NAN;
        self.attitude_wxyz = [f64::NAN; 4];
        self.yaw_rate_rad_s = f64::NAN;
        self.reference_speed_m_s = f64::NAN;
        self
    }
}

/// The inner loop's output: rotor speed commands for the plant.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quadrig::MotorCommand")]
pub struct MotorCommand {
    /// Identity and source state.
    pub stamp: Stamp,
    /// Commanded rotor speeds, rotors 1–4 \[rad/s\].
    pub rotor_speed_rad_s: [f64; 4],
    /// Wrench the controller asked for before allocation: `[U1 N, τx N m, τy N m, τz N m]`.
    pub wrench: [f64; 4],
    /// Sequence number of the attitude setpoint used ([`NO_SEQ`] if none).
    pub setpoint_seq: u64,
    /// Publish time of the plant state that setpoint was computed from \[ns\] (0 if none): the
    /// start of the state → outer → inner → plant path.
    pub setpoint_source_publish_ns: u64,
    /// Which inner controller ran (`inner_loop::InnerVariant::code`).
    pub controller: u32,
    /// Outcome of this step: a [`CommandStatus`] as u32.
    pub status: u32,
    /// Compute time of this step \[ns\].
    pub compute_ns: u64,
}

impl MotorCommand {
    /// This command with NaN rotor speeds and wrench (fault injection).
    pub fn poisoned(mut self) -> Self {
        self.rotor_speed_rad_s = [f64::NAN; 4];
        self.wrench = [f64::NAN; 4];
        self
    }
}

/// Outcome of one motor command ([`MotorCommand::status`]), whoever computed it: one code
/// space for the inner loop and the bridge, so a code means one thing in every run.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, strum::FromRepr, strum::VariantArray)]
pub enum CommandStatus {
    /// Computed from a setpoint in force (or, from the bridge, PX4's answer to this state).
    Ok = 0,
    /// The inner loop's solver failed and its fallback law ran.
    SolverFallback = 1,
    /// The inner loop saw a non-finite value and held a safe output.
    NonFinite = 2,
    /// No fresh setpoint: the inner loop's failsafe (level attitude, hover thrust).
    NoSetpoint = 3,
    /// The bridge: PX4 did not answer this state in time; the last outputs are repeated.
    NoAnswer = 4,
    /// The bridge: PX4 has not answered yet (start-up).
    WaitingForPx4 = 5,
}

/// Outcome of one attitude setpoint ([`AttitudeSetpoint::status`]), whoever computed it: the
/// outer loop or the bridge in mode `offboard`.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, strum::FromRepr, strum::VariantArray)]
pub enum SetpointStatus {
    /// The outer loop's controller stepped cleanly, or (offboard) the client's attitude target.
    Ok = 0,
    /// The outer loop's solver failed and its fallback law ran.
    SolverFallback = 1,
    /// The outer loop saw a non-finite value and held a safe output.
    NonFinite = 2,
    /// Offboard: disarmed or MANUAL, a level setpoint at minimum thrust.
    Idle = 4,
    /// Offboard: our outer-loop controller on the client's position target.
    Position = 5,
    /// Offboard: as [`SetpointStatus::Position`], but the controller fell back or saw a
    /// non-finite value.
    PositionFallback = 6,
}

/// `code()` and `from_code()` for `#[repr(u32)]` enums whose discriminant is their wire code
/// (the type derives strum's `FromRepr`): the statuses here, the process kinds, the loops'
/// controller variants.
#[macro_export]
macro_rules! wire_code {
    ($($t:ty),*) => {$(
        impl $t {
            /// The wire code: the discriminant.
            pub fn code(self) -> u32 {
                self as u32
            }

            /// Decodes a wire code (`None` for a code no one writes).
            pub fn from_code(code: u32) -> Option<Self> {
                Self::from_repr(code)
            }
        }
    )*};
}

wire_code!(CommandStatus, SetpointStatus, ProcessKind);

/// Which process a [`ProcessStatus`] describes (`VARIANTS` in start order).
/// In configs it is spelled as [`ProcessKind::name`].
#[repr(u32)]
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    serde::Serialize,
    serde::Deserialize,
    schemars::JsonSchema,
    strum::IntoStaticStr,
    strum::FromRepr,
    strum::VariantArray,
)]
pub enum ProcessKind {
    /// The quadrotor simulation.
    #[serde(rename = "plant")]
    #[strum(serialize = "plant")]
    Plant = 0,
    /// The attitude loop.
    #[serde(rename = "inner-loop")]
    #[strum(serialize = "inner-loop")]
    Inner = 1,
    /// The position loop.
    #[serde(rename = "outer-loop")]
    #[strum(serialize = "outer-loop")]
    Outer = 2,
    /// The MAVLink bridge (stands in for one or both loops).
    #[serde(rename = "bridge")]
    #[strum(serialize = "bridge")]
    Bridge = 3,
    /// The state estimator (`[estimator] kind = "eskf"`): the plant's sensors in, the estimate
    /// the loops fly on out.
    #[serde(rename = "estimator")]
    #[strum(serialize = "estimator")]
    Estimator = 4,
}

impl ProcessKind {
    /// Name of the process and of its binary.
    pub fn name(self) -> &'static str {
        self.into()
    }
}

/// Lifecycle phases of a process, as reported in [`ProcessStatus::phase`].
pub mod phase {
    /// All ports are open; waiting for the supervisor's start.
    pub const READY: u32 = 1;
    /// Cycling.
    pub const RUNNING: u32 = 2;
    /// Finished normally; the statistics are final.
    pub const FINISHED: u32 = 3;
    /// Stopped on an error; the statistics are final up to the error.
    pub const FAILED: u32 = 4;
}

/// Summary of a latency/duration distribution \[ns\].
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("quadrig::Percentiles")]
pub struct Percentiles {
    /// Number of recorded values.
    pub count: u64,
    /// Median \[ns\].
    pub p50_ns: u64,
    /// 90th percentile \[ns\].
    pub p90_ns: u64,
    /// 99th percentile \[ns\].
    pub p99_ns: u64,
    /// 99.9th percentile \[ns\].
    pub p999_ns: u64,
    /// Maximum \[ns\].
    pub max_ns: u64,
}

/// Periodic and final report of one process to the supervisor.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quadrig::ProcessStatus")]
pub struct ProcessStatus {
    /// [`ProcessKind`] as u32.
    pub process: u32,
    /// One of [`phase`].
    pub phase: u32,
    /// OS process id.
    pub pid: u32,
    /// Controller variant the process runs (0 for the plant).
    pub variant: u32,
    /// When this report was published [ns, CLOCK_MONOTONIC].
    pub publish_ns: u64,
    /// Cycles run so far.
    pub cycles: u64,
    /// Cycles that missed their deadline (work ended after the period, or started too late).
    pub deadline_misses: u64,
    /// Of those, cycles that started later than the start tolerance.
    pub late_starts: u64,
    /// Of those, cycles the timer skipped (the process was more than a period behind).
    pub skipped_cycles: u64,
    /// Numerical fallbacks taken (QP not solved, non-finite input, stale input).
    pub fallbacks: u64,
    /// Steps with a non-finite input or output.
    pub non_finite: u64,
    /// Cycles spent in a failsafe (inner: stale setpoint; plant: held or cut motor command).
    pub failsafe_cycles: u64,
    /// Simulated time of the newest state this process handled \[ns\].
    pub sim_time_ns: u64,
    /// Compute time per cycle.
    pub compute: Percentiles,
    /// Start lateness against the schedule (realtime mode).
    pub lateness: Percentiles,
    /// Age of the newest input at the start of the cycle.
    pub input_age: Percentiles,
    /// Hop latency of the main input topic (publish → receive): state for the loops, motor
    /// command for the plant.
    pub hop: Percentiles,
    /// Hop latency of the second input topic (the inner loop's attitude setpoints).
    pub hop_secondary: Percentiles,
    /// Plant only: state publish → motor command received, through the inner loop.
    pub e2e: Percentiles,
    /// Plant only: state publish → motor command received, through the outer and inner loops.
    pub e2e_outer: Percentiles,
}

/// Flag bits of [`CycleRecord::flags`].
pub mod cycle_flags {
    /// The cycle started later than the start tolerance after its scheduled time.
    pub const LATE_START: u32 = 1 << 0;
    /// Its work ended after its period.
    pub const OVERRUN: u32 = 1 << 1;
    /// It never ran: the timer skipped it (the process was more than a period behind).
    pub const SKIPPED: u32 = 1 << 2;
    /// The process flew a failsafe this cycle (stale input, held or cut command).
    pub const FAILSAFE: u32 = 1 << 3;
    /// The stage took a numerical fallback this cycle (solver, non-finite or late input).
    pub const FALLBACK: u32 = 1 << 4;
    /// The stage met a non-finite input or output this cycle.
    pub const NON_FINITE: u32 = 1 << 5;
}

/// A time in a [`CycleRecord`] that the cycle did not have (no input of that kind arrived).
pub const NO_TIME: u64 = u64::MAX;

/// The timing of one cycle of one process, as its executor accounted it \[ns\].
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("quadrig::CycleRecord")]
pub struct CycleRecord {
    /// Cycle index (realtime: on the timer's grid; lockstep: the process's own count).
    pub cycle: u64,
    /// Simulated time of the state the cycle worked on \[ns\].
    pub sim_time_ns: u64,
    /// Realtime: when the cycle was due [ns, CLOCK_MONOTONIC]; lockstep: when it started.
    pub scheduled_ns: u64,
    /// When it started [ns, CLOCK_MONOTONIC] (0 if skipped).
    pub started_ns: u64,
    /// Compute time, without the waits for peers \[ns\].
    pub compute_ns: u64,
    /// Start lateness against the schedule (lockstep: 0) \[ns\].
    pub late_ns: u64,
    /// Age of the newest input at the start \[ns\], or [`NO_TIME`].
    pub input_age_ns: u64,
    /// Hop latency of the main input received this cycle \[ns\], or [`NO_TIME`].
    pub hop_ns: u64,
    /// Hop latency of the second input (the inner loop's setpoints) \[ns\], or [`NO_TIME`].
    pub hop_secondary_ns: u64,
    /// Plant: state-to-actuation latency of the command taken this cycle \[ns\], or [`NO_TIME`].
    pub e2e_ns: u64,
    /// Bits of [`cycle_flags`].
    pub flags: u32,
    /// Explicit padding.
    pub reserved: u32,
}

/// Records per [`TimingBatch`]: a process publishes its cycles in batches, so that the per-cycle
/// record costs one IPC send per 64 cycles.
pub const TIMING_BATCH: usize = 64;

/// Processes → supervisor: a batch of consecutive [`CycleRecord`]s of one process.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("quadrig::TimingBatch")]
pub struct TimingBatch {
    /// [`ProcessKind`] as u32.
    pub process: u32,
    /// OS process id.
    pub pid: u32,
    /// Sequence number of this batch from this process, from 0 (gaps: batches lost).
    pub seq: u64,
    /// Records used, at most [`TIMING_BATCH`].
    pub len: u32,
    /// Explicit padding.
    pub reserved: u32,
    /// The records, oldest first; the first `len` are valid.
    pub records: [CycleRecord; TIMING_BATCH],
}

impl TimingBatch {
    /// The valid records.
    pub fn records(&self) -> &[CycleRecord] {
        &self.records[..(self.len as usize).min(TIMING_BATCH)]
    }
}

/// Commands of the supervisor to every process.
pub mod command {
    /// Start cycling; realtime timers start at `RunControl::epoch_ns`.
    pub const START: u32 = 1;
    /// Stop now and report.
    pub const STOP: u32 = 2;
}

/// Supervisor → processes: start and stop.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("quadrig::RunControl")]
pub struct RunControl {
    /// One of [`command`].
    pub command: u32,
    /// Explicit padding.
    pub reserved: u32,
    /// Realtime mode: the common epoch of every process's cycle grid [ns, CLOCK_MONOTONIC].
    pub epoch_ns: u64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;
    use strum::VariantArray;

    #[test]
    fn process_kinds_are_spelled_alike_in_configs_and_names_and_decode_from_their_code() {
        for &k in ProcessKind::VARIANTS {
            let json = serde_json::to_string(&k).unwrap();
            assert_eq!(json, format!("\"{}\"", k.name()));
            assert_eq!(ProcessKind::from_code(k.code()), Some(k));
        }
        assert_eq!(ProcessKind::Inner.name(), "inner-loop");
        assert_eq!(ProcessKind::from_code(5), None);
    }

    #[test]
    fn every_command_status_has_its_own_code() {
        // GIVEN every outcome the inner loop and the bridge report
        let codes: HashSet<u32> = CommandStatus::VARIANTS.iter().map(|s| s.code()).collect();
        // THEN no two share a code, and each code decodes to its outcome
        assert_eq!(codes.len(), CommandStatus::VARIANTS.len());
        for s in CommandStatus::VARIANTS {
            assert_eq!(CommandStatus::from_code(s.code()), Some(*s));
        }
        // The bridge's "no answer" and "waiting for PX4" are not the inner loop's solver
        // fallback and stale setpoint (they were codes 1 and 3 of both).
        assert_ne!(
            CommandStatus::NoAnswer.code(),
            CommandStatus::SolverFallback.code()
        );
        assert_ne!(
            CommandStatus::WaitingForPx4.code(),
            CommandStatus::NoSetpoint.code()
        );
        assert_eq!(CommandStatus::from_code(99), None);
    }

    #[test]
    fn every_setpoint_status_has_its_own_code() {
        let codes: HashSet<u32> = SetpointStatus::VARIANTS.iter().map(|s| s.code()).collect();
        assert_eq!(codes.len(), SetpointStatus::VARIANTS.len());
        for s in SetpointStatus::VARIANTS {
            assert_eq!(SetpointStatus::from_code(s.code()), Some(*s));
        }
    }
}

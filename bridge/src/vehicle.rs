//! The rig as a PX4-like vehicle for an offboard client (mode `offboard`), pure: arming and
//! flight-mode state machine, COMMAND_LONG / COMMAND_INT answers, SET_ATTITUDE_TARGET
//! decoding, and what the bridge must publish to the inner loop. No clock (times are passed
//! in) and no sockets.
//!
//! Behaviour, as PX4 where the rig can do the same:
//!
//! | state | published to the inner loop |
//! |---|---|
//! | disarmed, or armed in MANUAL (the initial mode) | [`Output::Idle`]: level at the current heading, minimum thrust (motors at `ω_min`; no stick input = zero throttle) |
//! | armed in OFFBOARD with an attitude target younger than `setpoint_timeout_ms` | [`Output::Target`]: the client's attitude and thrust |
//! | armed in OFFBOARD with a position target younger than `setpoint_timeout_ms` | [`Output::Position`]: the reference for our outer-loop controller, which the bridge runs |
//! | HOLD (AUTO.LOITER): commanded, or offboard loss (armed in OFFBOARD, no valid target for `setpoint_timeout_ms`, PX4's `COM_OF_LOSS_T`) | [`Output::Hold`]: nothing, so the inner loop's stale-setpoint failsafe holds level at hover thrust (the rig's outer loop is not running: no position hold) |
//!
//! Commands: ARM_DISARM (400, param1 1/0) is accepted; DO_SET_MODE (176) with
//! MAV_MODE_FLAG_CUSTOM_MODE_ENABLED accepts PX4 main modes MANUAL (1), AUTO.LOITER (4/3) and
//! OFFBOARD (6; denied until a valid target has arrived within the timeout, as PX4 requires
//! the setpoint stream first); every other command is answered MAV_RESULT_UNSUPPORTED so that
//! no client waits for an answer that never comes. Commands addressed to another system or
//! component get no answer.
//!
//! SET_ATTITUDE_TARGET (`q` FRD → NED, `thrust` in [0, 1]): the attitude is converted to the
//! rig's frames by [`crate::frames::attitude_px4_to_rig`]; thrust maps linearly onto the
//! vehicle's collective thrust range, `T = T_min + t (T_max − T_min)` with
//! `T_max = 4 b ω_max²` — PX4's normalised thrust with `THR_MDL_FAC = 0` (thrust proportional
//! to the output), the same law the `px4-sim` mode applies to PX4's motor outputs. The
//! type_mask is respected: ATTITUDE_IGNORE is rejected (the rig has no rate-only loop),
//! THROTTLE_IGNORE keeps the previous thrust, THRUST_BODY_SET takes `−thrust_body[2]`, the body
//! yaw rate (if not ignored) becomes the feed-forward yaw rate (FRD → FLU: sign flipped); body
//! roll and pitch rates are not used (the inner loop takes no rate feed-forward). A non-finite
//! field or a quaternion whose norm is not within 10 % of 1 rejects the message; a thrust
//! outside [0, 1] is clamped; each is counted.
//!
//! SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED, from the rig's world origin): position is
//! required (a type_mask that ignores any position axis is refused: velocity- and
//! acceleration-only control is not supported); velocity components not ignored are the
//! reference's velocity feed-forward; acceleration and force fields are not used; yaw, if not
//! ignored, is the reference heading (NED yaw `ψ` → rig yaw `π/2 − ψ`), otherwise the current
//! heading is kept. The newest target of either kind is the one flown.

use mavlink::dialects::common::{
    AttitudeTargetTypemask as AttMask, COMMAND_ACK_DATA, MavAutopilot, MavCmd, MavFrame,
    MavMessage, MavResult, MavState, PositionTargetTypemask as PosMask, SET_ATTITUDE_TARGET_DATA,
    SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use serde::Serialize;

use crate::frames::{attitude_px4_to_rig, ned_to_enu, quat_from_wxyz, quat_to_wxyz};
use crate::link::{LinkStats, Received};
use crate::telemetry::VehicleStatus;

/// PX4's custom flight modes (`px4_custom_mode.h`): `custom_mode = main << 16 | sub << 24`.
pub mod px4_mode {
    /// MANUAL.
    pub const MAIN_MANUAL: u8 = 1;
    /// AUTO (sub mode selects which).
    pub const MAIN_AUTO: u8 = 4;
    /// OFFBOARD.
    pub const MAIN_OFFBOARD: u8 = 6;
    /// AUTO sub mode LOITER (HOLD).
    pub const SUB_AUTO_LOITER: u8 = 3;

    /// The HEARTBEAT `custom_mode` of a main/sub mode pair.
    pub const fn custom_mode(main: u8, sub: u8) -> u32 {
        ((main as u32) << 16) | ((sub as u32) << 24)
    }
}

/// MAV_MODE_FLAG_CUSTOM_MODE_ENABLED as DO_SET_MODE's param1 carries it.
const CUSTOM_MODE_ENABLED: u32 = 1;

/// The vehicle's flight modes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum FlightMode {
    /// PX4 MANUAL without stick input: idle when armed.
    Manual,
    /// PX4 AUTO.LOITER: the inner loop's failsafe holds level at hover thrust.
    Hold,
    /// PX4 OFFBOARD: the client's attitude targets fly.
    Offboard,
}

impl FlightMode {
    /// PX4 `custom_mode` of this mode.
    pub fn custom_mode(self) -> u32 {
        match self {
            FlightMode::Manual => px4_mode::custom_mode(px4_mode::MAIN_MANUAL, 0),
            FlightMode::Hold => {
                px4_mode::custom_mode(px4_mode::MAIN_AUTO, px4_mode::SUB_AUTO_LOITER)
            }
            FlightMode::Offboard => px4_mode::custom_mode(px4_mode::MAIN_OFFBOARD, 0),
        }
    }
}

/// Normalised thrust `t ∈ [0, 1]` → collective thrust \[N\].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThrustMap {
    /// `T(0)` \[N\].
    pub min_thrust_n: f64,
    /// `T(1)` \[N\].
    pub max_thrust_n: f64,
}

impl ThrustMap {
    /// `T_min + t (T_max − T_min)` for `t` already in [0, 1].
    pub fn thrust_n(&self, t: f64) -> f64 {
        self.min_thrust_n + t * (self.max_thrust_n - self.min_thrust_n)
    }

    /// The inverse: thrust \[N\] → `t = (T − T_min) / (T_max − T_min)` clamped to [0, 1], and
    /// whether it was clamped. A non-finite thrust or an empty range gives `(0, true)`.
    pub fn normalised(&self, thrust_n: f64) -> (f64, bool) {
        let span = self.max_thrust_n - self.min_thrust_n;
        let t = (thrust_n - self.min_thrust_n) / span;
        if !t.is_finite() || span <= 0.0 {
            return (0.0, true);
        }
        let c = t.clamp(0.0, 1.0);
        (c, c != t)
    }
}

/// A decoded attitude target in the rig's frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeTarget {
    /// Attitude `[w, x, y, z]`, body FLU → world ENU.
    pub attitude_wxyz: [f64; 4],
    /// Collective thrust \[N\].
    pub thrust_n: f64,
    /// Normalised thrust as received (after clamping), in [0, 1].
    pub thrust_normalised: f64,
    /// Feed-forward yaw rate, rig frame (z up) \[rad/s\].
    pub yaw_rate_rad_s: f64,
    /// When it arrived \[ns, the caller's clock\].
    pub received_ns: u64,
}

/// Why a SET_ATTITUDE_TARGET was not used.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum TargetReject {
    /// ATTITUDE_IGNORE: a body-rate setpoint, which needs a rate loop the rig does not have.
    #[error("attitude ignored (rate-only setpoints are not supported)")]
    AttitudeIgnored,
    /// THROTTLE_IGNORE before any thrust was known.
    #[error("throttle ignored and no previous thrust")]
    NoThrust,
    /// A non-finite field.
    #[error("non-finite {0}")]
    NonFinite(&'static str),
    /// The quaternion is not close to unit length.
    #[error("quaternion norm {0:.3} not within 10 % of 1")]
    BadQuaternion(f64),
}

/// Decodes SET_ATTITUDE_TARGET into the rig's frames (see the module docs). `previous` gives
/// the thrust kept under THROTTLE_IGNORE. Returns the target and whether the thrust was
/// clamped.
pub fn decode_attitude_target(
    d: &SET_ATTITUDE_TARGET_DATA,
    map: &ThrustMap,
    previous: Option<&AttitudeTarget>,
    received_ns: u64,
) -> Result<(AttitudeTarget, bool), TargetReject> {
    let mask = d.type_mask;
    if mask.contains(AttMask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE) {
        return Err(TargetReject::AttitudeIgnored);
    }
    let q = d.q.map(f64::from);
    if q.iter().any(|c| !c.is_finite()) {
        return Err(TargetReject::NonFinite("q"));
    }
    let norm = q.iter().map(|c| c * c).sum::<f64>().sqrt();
    if !(0.9..=1.1).contains(&norm) {
        return Err(TargetReject::BadQuaternion(norm));
    }
    let q_ned_frd = quat_from_wxyz(q).ok_or(TargetReject::BadQuaternion(norm))?;
    let raw_thrust = if mask.contains(AttMask::ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET) {
        let z = f64::from(d.thrust_body[2]);
        if !z.is_finite() {
            return Err(TargetReject::NonFinite("thrust_body"));
        }
        Some(-z)
    } else if mask.contains(AttMask::ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE) {
        None
    } else {
        let t = f64::from(d.thrust);
        if !t.is_finite() {
            return Err(TargetReject::NonFinite("thrust"));
        }
        Some(t)
    };
    let (t, clamped) = match raw_thrust {
        Some(t) => {
            let c = t.clamp(0.0, 1.0);
            (c, c != t)
        }
        None => (
            previous.ok_or(TargetReject::NoThrust)?.thrust_normalised,
            false,
        ),
    };
    let yaw_rate = if !mask.contains(AttMask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE) {
        let r = f64::from(d.body_yaw_rate);
        if !r.is_finite() {
            return Err(TargetReject::NonFinite("body_yaw_rate"));
        }
        -r
    } else {
        0.0
    };
    Ok((
        AttitudeTarget {
            attitude_wxyz: quat_to_wxyz(&attitude_px4_to_rig(&q_ned_frd)),
            thrust_n: map.thrust_n(t),
            thrust_normalised: t,
            yaw_rate_rad_s: yaw_rate,
            received_ns,
        },
        clamped,
    ))
}

/// A decoded position target in the rig's world frame (ENU, z up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionTarget {
    /// Position \[m\].
    pub position_m: [f64; 3],
    /// Velocity feed-forward \[m/s\] (0 where ignored).
    pub velocity_m_s: [f64; 3],
    /// Heading \[rad\] (rig yaw about z up, 0 = east); `None`: keep the current heading.
    pub yaw_rad: Option<f64>,
    /// When it arrived \[ns, the caller's clock\].
    pub received_ns: u64,
}

/// Why a SET_POSITION_TARGET_LOCAL_NED was not used.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum PositionReject {
    /// Not MAV_FRAME_LOCAL_NED.
    #[error("coordinate frame {0:?} (only MAV_FRAME_LOCAL_NED)")]
    Frame(MavFrame),
    /// A position axis is ignored (velocity/acceleration-only control).
    #[error(
        "position ignored in type_mask {0:#x} (velocity/acceleration-only targets are not supported)"
    )]
    PositionIgnored(u16),
    /// A non-finite field that is used.
    #[error("non-finite {0}")]
    NonFinite(&'static str),
}

impl PositionReject {
    /// True for a well-formed target the rig cannot fly (as opposed to a bad value).
    pub fn unsupported(&self) -> bool {
        !matches!(self, PositionReject::NonFinite(_))
    }
}

/// Decodes SET_POSITION_TARGET_LOCAL_NED into the rig's world frame (see the module docs).
pub fn decode_position_target(
    d: &SET_POSITION_TARGET_LOCAL_NED_DATA,
    received_ns: u64,
) -> Result<PositionTarget, PositionReject> {
    if d.coordinate_frame != MavFrame::MAV_FRAME_LOCAL_NED {
        return Err(PositionReject::Frame(d.coordinate_frame));
    }
    let mask = d.type_mask;
    let position = PosMask::POSITION_TARGET_TYPEMASK_X_IGNORE
        | PosMask::POSITION_TARGET_TYPEMASK_Y_IGNORE
        | PosMask::POSITION_TARGET_TYPEMASK_Z_IGNORE;
    if mask.intersects(position) {
        return Err(PositionReject::PositionIgnored(mask.bits()));
    }
    let p = [d.x, d.y, d.z].map(f64::from);
    if p.iter().any(|v| !v.is_finite()) {
        return Err(PositionReject::NonFinite("position"));
    }
    let mut v = [0.0; 3];
    for (i, (bit, val)) in [
        (PosMask::POSITION_TARGET_TYPEMASK_VX_IGNORE, d.vx),
        (PosMask::POSITION_TARGET_TYPEMASK_VY_IGNORE, d.vy),
        (PosMask::POSITION_TARGET_TYPEMASK_VZ_IGNORE, d.vz),
    ]
    .into_iter()
    .enumerate()
    {
        if !mask.contains(bit) {
            let x = f64::from(val);
            if !x.is_finite() {
                return Err(PositionReject::NonFinite("velocity"));
            }
            v[i] = x;
        }
    }
    let yaw = if !mask.contains(PosMask::POSITION_TARGET_TYPEMASK_YAW_IGNORE) {
        let y = f64::from(d.yaw);
        if !y.is_finite() {
            return Err(PositionReject::NonFinite("yaw"));
        }
        Some(std::f64::consts::FRAC_PI_2 - y)
    } else {
        None
    };
    Ok(PositionTarget {
        position_m: ned_to_enu(p),
        velocity_m_s: ned_to_enu(v),
        yaw_rad: yaw,
        received_ns,
    })
}

/// The client's newest target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Target {
    /// SET_ATTITUDE_TARGET.
    Attitude(AttitudeTarget),
    /// SET_POSITION_TARGET_LOCAL_NED.
    Position(PositionTarget),
}

impl Target {
    fn received_ns(&self) -> u64 {
        match self {
            Target::Attitude(t) => t.received_ns,
            Target::Position(t) => t.received_ns,
        }
    }
}

/// What the bridge publishes to the inner loop now.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Output {
    /// Level at the current heading, minimum thrust.
    Idle,
    /// The client's attitude target.
    Target(AttitudeTarget),
    /// The client's position target: the bridge runs our outer-loop controller on it.
    Position(PositionTarget),
    /// Nothing: the inner loop's stale-setpoint failsafe takes over.
    Hold,
}

/// Counters of the vehicle side, written to `link-stats.json`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct VehicleCounters {
    /// COMMAND_LONG / COMMAND_INT addressed to us.
    pub commands: u64,
    /// Answered ACCEPTED.
    pub accepted: u64,
    /// Answered DENIED (e.g. OFFBOARD before the setpoint stream, bad arm parameter).
    pub denied: u64,
    /// Answered UNSUPPORTED.
    pub unsupported: u64,
    /// Messages addressed to another system or component (ignored).
    pub not_for_us: u64,
    /// Arming commands accepted.
    pub arms: u64,
    /// Disarming commands accepted.
    pub disarms: u64,
    /// Mode changes accepted.
    pub mode_changes: u64,
    /// SET_ATTITUDE_TARGET used.
    pub attitude_targets: u64,
    /// SET_ATTITUDE_TARGET rejected for a non-finite field or a bad quaternion (also counted
    /// in the link's `invalid_values`).
    pub invalid_targets: u64,
    /// SET_ATTITUDE_TARGET rejected for a type_mask the rig cannot fly.
    pub unsupported_targets: u64,
    /// SET_POSITION_TARGET_LOCAL_NED used.
    pub position_targets: u64,
    /// SET_POSITION_TARGET_LOCAL_NED rejected for a frame or type_mask the rig cannot fly.
    pub unsupported_position_targets: u64,
    /// SET_POSITION_TARGET_LOCAL_NED rejected for a non-finite field (also counted in the
    /// link's `invalid_values`).
    pub invalid_position_targets: u64,
    /// Offboard losses (armed in OFFBOARD → HOLD for want of targets).
    pub offboard_losses: u64,
    /// ARM_DISARM and DO_SET_MODE refused because the client may not arm
    /// (`offboard.client_arming = false`).
    pub locked_commands: u64,
    /// Commands answered UNSUPPORTED, by MAV_CMD id.
    pub unsupported_by_id: std::collections::BTreeMap<u32, u64>,
}

/// The vehicle state machine.
#[derive(Debug, Clone)]
pub struct Vehicle {
    system_id: u8,
    component_id: u8,
    map: ThrustMap,
    setpoint_timeout_ns: u64,
    armed: bool,
    mode: FlightMode,
    /// Arming and modes are the rig's, not the client's (`offboard.client_arming = false`).
    locked: bool,
    target: Option<AttitudeTarget>,
    newest: Option<Target>,
    /// Counters.
    pub counters: VehicleCounters,
}

impl Vehicle {
    /// A disarmed vehicle in MANUAL with our MAVLink ids, the thrust map and the offboard-loss
    /// timeout \[ns\].
    pub fn new(system_id: u8, component_id: u8, map: ThrustMap, setpoint_timeout_ns: u64) -> Self {
        Self {
            system_id,
            component_id,
            map,
            setpoint_timeout_ns,
            armed: false,
            mode: FlightMode::Manual,
            locked: false,
            target: None,
            newest: None,
            counters: VehicleCounters::default(),
        }
    }

    /// The vehicle for a client that may only stream setpoints: armed in OFFBOARD from the
    /// start, refusing ARM_DISARM and DO_SET_MODE, never leaving OFFBOARD (a stale stream is
    /// published as [`Output::Hold`] until it resumes).
    pub fn locked_in_offboard(mut self) -> Self {
        self.armed = true;
        self.mode = FlightMode::Offboard;
        self.locked = true;
        self
    }

    /// Armed?
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// The flight mode.
    pub fn mode(&self) -> FlightMode {
        self.mode
    }

    /// The newest valid attitude target.
    pub fn target(&self) -> Option<&AttitudeTarget> {
        self.target.as_ref()
    }

    /// The newest valid target of either kind.
    pub fn newest(&self) -> Option<&Target> {
        self.newest.as_ref()
    }

    /// What the HEARTBEAT says.
    pub fn status(&self) -> VehicleStatus {
        VehicleStatus {
            armed: self.armed,
            custom_mode: self.mode.custom_mode(),
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            system_status: if self.armed {
                MavState::MAV_STATE_ACTIVE
            } else {
                MavState::MAV_STATE_STANDBY
            },
        }
    }

    fn fresh(&self, now_ns: u64) -> bool {
        self.newest
            .is_some_and(|t| now_ns.saturating_sub(t.received_ns()) <= self.setpoint_timeout_ns)
    }

    fn for_us(&self, system: u8, component: u8) -> bool {
        (system == 0 || system == self.system_id)
            && (component == 0 || component == self.component_id)
    }

    /// Handles one received message at `now_ns`; returns the answer to send, if any. Bad
    /// values are counted in `stats` and in [`Vehicle::counters`].
    pub fn handle(
        &mut self,
        r: &Received,
        now_ns: u64,
        stats: &mut LinkStats,
    ) -> Option<MavMessage> {
        match &r.msg {
            MavMessage::COMMAND_LONG(c) => {
                if !self.for_us(c.target_system, c.target_component) {
                    self.counters.not_for_us += 1;
                    return None;
                }
                let result = self.command(c.command, c.param1, c.param2, c.param3, now_ns);
                Some(self.ack(c.command, result, r))
            }
            MavMessage::COMMAND_INT(c) => {
                if !self.for_us(c.target_system, c.target_component) {
                    self.counters.not_for_us += 1;
                    return None;
                }
                let result = self.command(c.command, c.param1, c.param2, c.param3, now_ns);
                Some(self.ack(c.command, result, r))
            }
            MavMessage::SET_ATTITUDE_TARGET(d) => {
                if !self.for_us(d.target_system, d.target_component) {
                    self.counters.not_for_us += 1;
                    return None;
                }
                match decode_attitude_target(d, &self.map, self.target.as_ref(), now_ns) {
                    Ok((t, clamped)) => {
                        stats.clamped_values += u64::from(clamped);
                        self.counters.attitude_targets += 1;
                        self.target = Some(t);
                        self.newest = Some(Target::Attitude(t));
                    }
                    Err(e @ (TargetReject::AttitudeIgnored | TargetReject::NoThrust)) => {
                        self.counters.unsupported_targets += 1;
                        if self.counters.unsupported_targets.is_power_of_two() {
                            eprintln!(
                                "bridge: offboard: SET_ATTITUDE_TARGET not used ({e}); {} so far",
                                self.counters.unsupported_targets
                            );
                        }
                    }
                    Err(e) => {
                        stats.invalid_values += 1;
                        self.counters.invalid_targets += 1;
                        if self.counters.invalid_targets.is_power_of_two() {
                            eprintln!(
                                "bridge: offboard: SET_ATTITUDE_TARGET rejected ({e}); {} so far",
                                self.counters.invalid_targets
                            );
                        }
                    }
                }
                None
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => {
                if !self.for_us(d.target_system, d.target_component) {
                    self.counters.not_for_us += 1;
                    return None;
                }
                match decode_position_target(d, now_ns) {
                    Ok(t) => {
                        self.counters.position_targets += 1;
                        self.newest = Some(Target::Position(t));
                    }
                    Err(e) => {
                        let n = if e.unsupported() {
                            self.counters.unsupported_position_targets += 1;
                            self.counters.unsupported_position_targets
                        } else {
                            stats.invalid_values += 1;
                            self.counters.invalid_position_targets += 1;
                            self.counters.invalid_position_targets
                        };
                        if n.is_power_of_two() {
                            eprintln!(
                                "bridge: offboard: SET_POSITION_TARGET_LOCAL_NED not used ({e}); {n} so far"
                            );
                        }
                    }
                }
                None
            }
            _ => None,
        }
    }

    fn command(&mut self, cmd: MavCmd, p1: f32, p2: f32, p3: f32, now_ns: u64) -> MavResult {
        self.counters.commands += 1;
        let result = match cmd {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM | MavCmd::MAV_CMD_DO_SET_MODE if self.locked => {
                self.counters.locked_commands += 1;
                if self.counters.locked_commands == 1 {
                    eprintln!(
                        "bridge: offboard: {cmd:?} refused: arming and modes are the rig's (offboard.client_arming = false)"
                    );
                }
                MavResult::MAV_RESULT_DENIED
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if p1 == 1.0 {
                    if !self.armed {
                        self.counters.arms += 1;
                    }
                    self.armed = true;
                    MavResult::MAV_RESULT_ACCEPTED
                } else if p1 == 0.0 {
                    if self.armed {
                        self.counters.disarms += 1;
                    }
                    self.armed = false;
                    MavResult::MAV_RESULT_ACCEPTED
                } else {
                    MavResult::MAV_RESULT_DENIED
                }
            }
            MavCmd::MAV_CMD_DO_SET_MODE => {
                let base = if p1.is_finite() && p1 >= 0.0 {
                    p1 as u32
                } else {
                    0
                };
                let (main, sub) = (p2, p3);
                let is = |v: f32, k: u8| v == f32::from(k);
                if base & CUSTOM_MODE_ENABLED == 0 {
                    MavResult::MAV_RESULT_UNSUPPORTED
                } else if is(main, px4_mode::MAIN_OFFBOARD) {
                    if self.fresh(now_ns) {
                        self.set_mode(FlightMode::Offboard)
                    } else {
                        MavResult::MAV_RESULT_DENIED
                    }
                } else if is(main, px4_mode::MAIN_AUTO) && is(sub, px4_mode::SUB_AUTO_LOITER) {
                    self.set_mode(FlightMode::Hold)
                } else if is(main, px4_mode::MAIN_MANUAL) {
                    self.set_mode(FlightMode::Manual)
                } else {
                    MavResult::MAV_RESULT_UNSUPPORTED
                }
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        };
        match result {
            MavResult::MAV_RESULT_ACCEPTED => self.counters.accepted += 1,
            MavResult::MAV_RESULT_DENIED => self.counters.denied += 1,
            _ => {
                self.counters.unsupported += 1;
                let n = self
                    .counters
                    .unsupported_by_id
                    .entry(cmd as u32)
                    .or_insert(0);
                *n += 1;
                if *n == 1 {
                    eprintln!(
                        "bridge: offboard: command {cmd:?} ({}) answered {result:?}",
                        cmd as u32
                    );
                }
            }
        }
        result
    }

    fn set_mode(&mut self, m: FlightMode) -> MavResult {
        if self.mode != m {
            self.counters.mode_changes += 1;
            eprintln!("bridge: offboard: mode {:?} -> {m:?}", self.mode);
        }
        self.mode = m;
        MavResult::MAV_RESULT_ACCEPTED
    }

    fn ack(&self, command: MavCmd, result: MavResult, r: &Received) -> MavMessage {
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command,
            result,
            progress: 0,
            result_param2: 0,
            target_system: r.header.system_id as u8,
            target_component: r.header.component_id,
        })
    }

    /// Advances the state machine to `now_ns` (offboard loss) and says what to publish.
    pub fn update(&mut self, now_ns: u64) -> Output {
        if self.locked {
            return match self.newest {
                Some(Target::Attitude(t)) if self.fresh(now_ns) => Output::Target(t),
                Some(Target::Position(t)) if self.fresh(now_ns) => Output::Position(t),
                _ => Output::Hold,
            };
        }
        if self.armed && self.mode == FlightMode::Offboard && !self.fresh(now_ns) {
            self.counters.offboard_losses += 1;
            eprintln!("bridge: offboard: no setpoint within the timeout: offboard loss, HOLD");
            self.mode = FlightMode::Hold;
        }
        match (self.armed, self.mode, self.newest) {
            (false, _, _) | (true, FlightMode::Manual, _) => Output::Idle,
            (true, FlightMode::Offboard, Some(Target::Attitude(t))) => Output::Target(t),
            (true, FlightMode::Offboard, Some(Target::Position(t))) => Output::Position(t),
            (true, FlightMode::Hold, _) | (true, FlightMode::Offboard, None) => Output::Hold,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::MavHeader;
    use mavlink::MavlinkVersion;
    use mavlink::dialects::common::{AttitudeTargetTypemask, COMMAND_LONG_DATA};
    use nalgebra::UnitQuaternion;
    use proptest::prelude::*;

    const MS: u64 = 1_000_000;

    fn map() -> ThrustMap {
        ThrustMap {
            min_thrust_n: 0.0,
            max_thrust_n: 27.2,
        }
    }

    fn vehicle() -> Vehicle {
        Vehicle::new(1, 1, map(), 1000 * MS)
    }

    fn from_gcs(msg: MavMessage) -> Received {
        Received {
            header: MavHeader {
                system_id: 245,
                component_id: 190,
                sequence: 0,
            },
            msg,
            version: MavlinkVersion::V2,
        }
    }

    fn cmd(command: MavCmd, p1: f32, p2: f32, p3: f32) -> Received {
        from_gcs(MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p1,
            param2: p2,
            param3: p3,
            command,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        }))
    }

    fn target(q: [f32; 4], thrust: f32, mask: u8) -> Received {
        from_gcs(MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            time_boot_ms: 0,
            q,
            body_roll_rate: 0.0,
            body_pitch_rate: 0.0,
            body_yaw_rate: 0.25,
            thrust,
            target_system: 1,
            target_component: 1,
            type_mask: AttitudeTargetTypemask::from_bits_truncate(mask),
            thrust_body: [0.0, 0.0, -0.5],
        }))
    }

    fn result(reply: Option<MavMessage>) -> (MavCmd, MavResult, u8, u8) {
        match reply {
            Some(MavMessage::COMMAND_ACK(a)) => {
                (a.command, a.result, a.target_system, a.target_component)
            }
            other => panic!("no ack: {other:?}"),
        }
    }

    const LEVEL_NORTH: [f32; 4] = [1.0, 0.0, 0.0, 0.0];

    #[test]
    fn a_locked_vehicle_flies_the_stream_and_refuses_arming_and_modes() {
        let (mut v, mut s) = (vehicle().locked_in_offboard(), LinkStats::default());
        // GIVEN a vehicle the client may not arm: armed in OFFBOARD from the start, holding
        // level until a setpoint arrives
        assert!(v.armed());
        assert_eq!(v.mode(), FlightMode::Offboard);
        assert_eq!(v.update(0), Output::Hold);
        // WHEN the client disarms, or switches to MANUAL: DENIED, counted, nothing changes
        for c in [
            cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 0.0, 0.0),
            cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 1.0, 0.0),
        ] {
            assert_eq!(
                result(v.handle(&c, MS, &mut s)).1,
                MavResult::MAV_RESULT_DENIED
            );
        }
        assert_eq!(v.counters.locked_commands, 2);
        assert!(v.armed());
        assert_eq!(v.mode(), FlightMode::Offboard);
        // THEN its setpoints are flown at once, a stream that stops holds level without
        // leaving OFFBOARD, and one that resumes is flown again
        v.handle(&target(LEVEL_NORTH, 0.5, 7), 10 * MS, &mut s);
        assert!(matches!(v.update(11 * MS), Output::Target(_)));
        assert_eq!(v.update(1011 * MS), Output::Hold);
        assert_eq!(v.mode(), FlightMode::Offboard);
        assert_eq!(v.counters.offboard_losses, 0);
        v.handle(&target(LEVEL_NORTH, 0.5, 7), 1500 * MS, &mut s);
        assert!(matches!(v.update(1501 * MS), Output::Target(_)));
    }

    #[test]
    fn arm_offboard_fly_then_loss_holds() {
        let (mut v, mut s) = (vehicle(), LinkStats::default());
        // GIVEN a disarmed vehicle: idle
        assert_eq!(v.update(0), Output::Idle);
        assert_eq!(v.status().base_mode().bits(), 1); // custom mode (MANUAL), not armed
        // WHEN armed: ACCEPTED, addressed back to the sender, still idle in MANUAL
        let a = result(v.handle(
            &cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0, 0.0),
            0,
            &mut s,
        ));
        assert_eq!(
            a,
            (
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                MavResult::MAV_RESULT_ACCEPTED,
                245,
                190
            )
        );
        assert!(v.armed());
        assert_eq!(v.status().base_mode().bits(), 128 | 1);
        assert_eq!(v.update(1), Output::Idle);
        // OFFBOARD before any setpoint: DENIED (PX4 needs the stream first)
        let set_offboard = cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 6.0, 0.0);
        assert_eq!(
            result(v.handle(&set_offboard, 2, &mut s)).1,
            MavResult::MAV_RESULT_DENIED
        );
        // WITH a setpoint: ACCEPTED, heartbeat says OFFBOARD, the target is published
        v.handle(&target(LEVEL_NORTH, 0.5, 7), 10 * MS, &mut s);
        assert_eq!(
            result(v.handle(&set_offboard, 20 * MS, &mut s)).1,
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert_eq!(v.status().custom_mode, 6 << 16);
        match v.update(30 * MS) {
            Output::Target(t) => assert!((t.thrust_n - 13.6).abs() < 1e-9),
            other => panic!("{other:?}"),
        }
        // THEN after the offboard-loss timeout: HOLD, nothing published
        assert_eq!(v.update(1011 * MS), Output::Hold);
        assert_eq!(v.mode(), FlightMode::Hold);
        assert_eq!(v.status().custom_mode, (4 << 16) | (3 << 24));
        assert_eq!(v.counters.offboard_losses, 1);
        // AND disarming idles
        v.handle(
            &cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 0.0, 0.0),
            0,
            &mut s,
        );
        assert_eq!(v.update(1012 * MS), Output::Idle);
        assert_eq!((v.counters.arms, v.counters.disarms), (1, 1));
        assert_eq!(s.errors(), 0);
    }

    #[test]
    fn no_offboard_loss_while_disarmed() {
        // GIVEN OFFBOARD entered before arming, and the client stops sending
        let (mut v, mut s) = (vehicle(), LinkStats::default());
        v.handle(&target(LEVEL_NORTH, 0.5, 7), 0, &mut s);
        v.handle(&cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 6.0, 0.0), 0, &mut s);
        // THEN disarmed it idles and stays in OFFBOARD (PX4 triggers offboard loss only armed)
        assert_eq!(v.update(5000 * MS), Output::Idle);
        assert_eq!(v.mode(), FlightMode::Offboard);
        assert_eq!(v.counters.offboard_losses, 0);
        // AND armed without a fresh target it is an offboard loss at once
        v.handle(
            &cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0, 0.0),
            5000 * MS,
            &mut s,
        );
        assert_eq!(v.update(5001 * MS), Output::Hold);
        assert_eq!(v.counters.offboard_losses, 1);
    }

    #[test]
    fn unknown_and_foreign_commands() {
        let (mut v, mut s) = (vehicle(), LinkStats::default());
        // A command we do not implement is answered UNSUPPORTED, not ignored.
        let r = result(v.handle(
            &cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, 148.0, 0.0, 0.0),
            0,
            &mut s,
        ));
        assert_eq!(r.1, MavResult::MAV_RESULT_UNSUPPORTED);
        // A mode without CUSTOM_MODE_ENABLED, or one we do not fly: UNSUPPORTED.
        let r = result(v.handle(&cmd(MavCmd::MAV_CMD_DO_SET_MODE, 0.0, 6.0, 0.0), 0, &mut s));
        assert_eq!(r.1, MavResult::MAV_RESULT_UNSUPPORTED);
        let r = result(v.handle(&cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 3.0, 0.0), 0, &mut s));
        assert_eq!(r.1, MavResult::MAV_RESULT_UNSUPPORTED);
        // HOLD is accepted.
        let r = result(v.handle(&cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 4.0, 3.0), 0, &mut s));
        assert_eq!(r.1, MavResult::MAV_RESULT_ACCEPTED);
        // A bad arm parameter is DENIED.
        let r = result(v.handle(
            &cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, f32::NAN, 0.0, 0.0),
            0,
            &mut s,
        ));
        assert_eq!(r.1, MavResult::MAV_RESULT_DENIED);
        assert!(!v.armed());
        // Addressed to system 2: no answer.
        let mut c = cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0, 0.0);
        if let MavMessage::COMMAND_LONG(d) = &mut c.msg {
            d.target_system = 2;
        }
        assert!(v.handle(&c, 0, &mut s).is_none());
        assert_eq!(v.counters.not_for_us, 1);
        assert_eq!(
            (
                v.counters.accepted,
                v.counters.denied,
                v.counters.unsupported
            ),
            (1, 1, 3)
        );
    }

    #[test]
    fn attitude_target_frames() {
        // GIVEN PX4 roll +0.2 (right wing down), pitch +0.1 (nose up), heading east (90°)
        let q_px4 = UnitQuaternion::from_euler_angles(0.2, 0.1, std::f64::consts::FRAC_PI_2);
        let q = quat_to_wxyz(&q_px4).map(|c| c as f32);
        let (t, clamped) = decode_attitude_target(
            match &target(q, 0.36, 0).msg {
                MavMessage::SET_ATTITUDE_TARGET(d) => d,
                _ => unreachable!(),
            },
            &map(),
            None,
            5,
        )
        .unwrap();
        assert!(!clamped);
        // THEN in the rig (FLU → ENU): heading east = yaw 0, roll +0.2 (FLU +x: left side up =
        // right wing down), pitch −0.1 (FLU +y is left: nose up is negative)
        let rig = quat_from_wxyz(t.attitude_wxyz).unwrap();
        let (r, p, y) = rig.euler_angles();
        assert!(
            (r - 0.2).abs() < 1e-6 && (p + 0.1).abs() < 1e-6 && y.abs() < 1e-6,
            "{r} {p} {y}"
        );
        // AND thrust 0.36 of 27.2 N; the FRD yaw rate 0.25 is −0.25 about the rig's z (up)
        assert!((t.thrust_n - 0.36 * 27.2).abs() < 1e-5);
        assert_eq!(t.yaw_rate_rad_s, -0.25);
        assert_eq!(t.received_ns, 5);
    }

    fn decode(
        r: &Received,
        prev: Option<&AttitudeTarget>,
    ) -> Result<(AttitudeTarget, bool), TargetReject> {
        match &r.msg {
            MavMessage::SET_ATTITUDE_TARGET(d) => decode_attitude_target(d, &map(), prev, 0),
            _ => unreachable!(),
        }
    }

    #[test]
    fn type_mask_is_respected() {
        // Rates ignored (MAVSDK's set_attitude): yaw rate feed-forward 0.
        let (t, _) = decode(&target(LEVEL_NORTH, 0.5, 7), None).unwrap();
        assert_eq!(t.yaw_rate_rad_s, 0.0);
        // Attitude ignored: rejected as unsupported.
        assert_eq!(
            decode(&target(LEVEL_NORTH, 0.5, 128), None),
            Err(TargetReject::AttitudeIgnored)
        );
        // Throttle ignored: previous thrust kept, none before: rejected.
        assert_eq!(
            decode(&target(LEVEL_NORTH, 0.9, 64), None),
            Err(TargetReject::NoThrust)
        );
        let (t2, _) = decode(&target(LEVEL_NORTH, 0.9, 64), Some(&t)).unwrap();
        assert_eq!(t2.thrust_normalised, 0.5);
        // THRUST_BODY_SET: −thrust_body[2] = 0.5.
        let (t3, _) = decode(&target(LEVEL_NORTH, 0.9, 32 | 7), None).unwrap();
        assert!((t3.thrust_normalised - 0.5).abs() < 1e-9);
    }

    #[test]
    fn bad_values_are_counted_and_rejected() {
        let (mut v, mut s) = (vehicle(), LinkStats::default());
        for bad in [
            target([f32::NAN, 0.0, 0.0, 0.0], 0.5, 7),
            target([0.0; 4], 0.5, 7),
            target([2.0, 0.0, 0.0, 0.0], 0.5, 7),
            target(LEVEL_NORTH, f32::INFINITY, 7),
            target(LEVEL_NORTH, 0.5, 0), // yaw rate used: 0.25 is fine...
        ] {
            v.handle(&bad, 0, &mut s);
        }
        // ... so four of five were rejected, and nothing was published from them
        assert_eq!(v.counters.invalid_targets, 4);
        assert_eq!(s.invalid_values, 4);
        assert_eq!(v.counters.attitude_targets, 1);
        // Out-of-range thrust is clamped and counted.
        v.handle(&target(LEVEL_NORTH, 1.7, 7), 0, &mut s);
        assert_eq!(s.clamped_values, 1);
        assert_eq!(v.target().unwrap().thrust_normalised, 1.0);
    }

    fn position(x: f32, y: f32, z: f32, yaw: f32, mask: u16) -> Received {
        use mavlink::dialects::common::PositionTargetTypemask;
        from_gcs(MavMessage::SET_POSITION_TARGET_LOCAL_NED(
            SET_POSITION_TARGET_LOCAL_NED_DATA {
                time_boot_ms: 0,
                x,
                y,
                z,
                vx: 0.5,
                vy: -0.25,
                vz: 0.1,
                yaw,
                type_mask: PositionTargetTypemask::from_bits_truncate(mask),
                target_system: 1,
                target_component: 1,
                coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
                ..Default::default()
            },
        ))
    }

    #[test]
    fn position_target_frames_and_mask() {
        let (mut v, mut s) = (vehicle(), LinkStats::default());
        // GIVEN MAVSDK's set_position_ned (0x9F8: velocity, acceleration, yaw rate ignored):
        // 1 m north, 2 m east, 1.5 m up, heading north
        v.handle(&position(1.0, 2.0, -1.5, 0.0, 0x09F8), 7, &mut s);
        let Some(Target::Position(t)) = v.newest().copied() else {
            panic!("no position target")
        };
        // THEN the rig's ENU position is (2 east, 1 north, 1.5 up), no velocity feed-forward,
        // heading north = rig yaw 90°
        assert_eq!(t.position_m, [2.0, 1.0, 1.5]);
        assert_eq!(t.velocity_m_s, [0.0; 3]);
        assert!((t.yaw_rad.unwrap() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        // Velocity used (bits clear): NED (0.5, −0.25, 0.1) → ENU (−0.25, 0.5, −0.1); yaw
        // ignored → keep the heading
        v.handle(&position(0.0, 0.0, -1.0, 0.0, 0x0DC0 | 0x400), 8, &mut s);
        let Some(Target::Position(t)) = v.newest().copied() else {
            panic!()
        };
        assert_eq!(t.velocity_m_s, [-0.25f32 as f64, 0.5, -0.1f32 as f64]);
        assert_eq!(t.yaw_rad, None);
        // Velocity-only (position ignored) is unsupported; NaN position is invalid
        v.handle(&position(0.0, 0.0, 0.0, 0.0, 0x0DC7), 9, &mut s);
        v.handle(&position(f32::NAN, 0.0, 0.0, 0.0, 0x0DF8), 9, &mut s);
        assert_eq!(v.counters.unsupported_position_targets, 1);
        assert_eq!(v.counters.invalid_position_targets, 1);
        assert_eq!(s.invalid_values, 1);
        assert_eq!(v.counters.position_targets, 2);
        // AND a position target allows OFFBOARD and is what is flown
        v.handle(
            &cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0, 0.0),
            10,
            &mut s,
        );
        let r = result(v.handle(&cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 6.0, 0.0), 10, &mut s));
        assert_eq!(r.1, MavResult::MAV_RESULT_ACCEPTED);
        assert!(matches!(v.update(11), Output::Position(_)));
        // The newest of either kind wins
        v.handle(&target(LEVEL_NORTH, 0.5, 7), 12, &mut s);
        assert!(matches!(v.update(13), Output::Target(_)));
    }

    proptest! {
        #[test]
        fn position_decode_never_panics(
            p in proptest::array::uniform3(proptest::num::f32::ANY),
            yaw in proptest::num::f32::ANY,
            mask in proptest::num::u16::ANY,
        ) {
            let (mut v, mut s) = (vehicle(), LinkStats::default());
            v.handle(&position(p[0], p[1], p[2], yaw, mask), 0, &mut s);
            if let Some(Target::Position(t)) = v.newest() {
                prop_assert!(t.position_m.iter().chain(t.velocity_m_s.iter()).all(|x| x.is_finite()));
                prop_assert!(t.yaw_rad.is_none_or(f64::is_finite));
            }
        }

        #[test]
        fn never_panics_and_output_is_finite(
            q in proptest::array::uniform4(proptest::num::f32::ANY),
            thrust in proptest::num::f32::ANY,
            yaw_rate in proptest::num::f32::ANY,
            mask in proptest::num::u8::ANY,
            body in proptest::array::uniform3(proptest::num::f32::ANY),
        ) {
            let (mut v, mut s) = (vehicle(), LinkStats::default());
            let mut r = target(q, thrust, mask);
            if let MavMessage::SET_ATTITUDE_TARGET(d) = &mut r.msg {
                d.body_yaw_rate = yaw_rate;
                d.thrust_body = body;
            }
            v.handle(&r, 0, &mut s);
            if let Some(t) = v.target() {
                prop_assert!(t.attitude_wxyz.iter().all(|c| c.is_finite()));
                prop_assert!(t.thrust_n.is_finite() && (0.0..=27.2).contains(&t.thrust_n));
                prop_assert!(t.yaw_rate_rad_s.is_finite());
            }
        }
    }
}

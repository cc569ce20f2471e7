//! Mode `px4-inner`: PX4 as the rig's inner loop. [`Px4Client`] is our side of PX4's offboard
//! link (PX4 is the vehicle, we are its offboard client); the simulator link is
//! [`crate::sim::SimLink`], as in `px4-sim`.
//!
//! What goes to PX4, in this order:
//! 1. SET_ATTITUDE_TARGET from the newest [`AttitudeSetpoint`] of our outer loop
//!    ([`attitude_target`]), whenever a new one arrives and at least every
//!    `1 / offboard.setpoint_rate_hz`, from the first setpoint on. A setpoint computed from a
//!    state older than the rig's `failsafe.setpoint_timeout_ms` is not sent (our outer loop is
//!    gone: PX4's own offboard-loss failsafe takes over).
//! 2. After `offboard.stream_before_switch_ms` of streaming: COMMAND_LONG
//!    MAV_CMD_COMPONENT_ARM_DISARM (400, param1 = 1) until PX4 is armed, then MAV_CMD_DO_SET_MODE
//!    (176, param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1, param2 = PX4 main mode OFFBOARD = 6)
//!    until PX4 is in OFFBOARD; each repeated every [`COMMAND_RETRY_NS`] until answered
//!    MAV_RESULT_ACCEPTED or the HEARTBEAT shows the state.
//! 3. A HEARTBEAT of our own (MAV_TYPE_ONBOARD_CONTROLLER) at `offboard.heartbeat_rate_hz`.
//!
//! Proof of life: PX4's HEARTBEAT (from `offboard.vehicle_system_id`). Its armed bit and
//! `custom_mode` are authoritative; a COMMAND_ACK ACCEPTED counts as the new state until the
//! next HEARTBEAT. Leaving OFFBOARD or disarming once engaged is counted and logged, and the
//! client requests arming / OFFBOARD again; no HEARTBEAT for `offboard.link_timeout_ms` is
//! counted and logged, and the client keeps streaming and requesting. Nothing here panics.
//!
//! Time: [`Px4Client::update`] takes the run's simulated time (the state's `sim_time_ns`), so a
//! lockstep PX4, whose clock is HIL_SENSOR's, sees the same schedule; in realtime simulated time
//! is wall time.

use std::time::Duration;

use mavlink::dialects::common::{
    AttitudeTargetTypemask, COMMAND_LONG_DATA, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavMessage,
    MavModeFlag, MavResult, MavState, MavType, SET_ATTITUDE_TARGET_DATA,
};
use rig::msg::AttitudeSetpoint;
use serde::Serialize;

use crate::config::{BridgeConfig, LinkName, Transport};
use crate::error::Result;
use crate::frames::{attitude_rig_to_px4, quat_from_wxyz, quat_to_wxyz};
use crate::hil::CollectiveThrustMap;
use crate::link::LinkStats;
use crate::transport::MavConn;
use crate::vehicle::px4_mode;

/// An unanswered command is sent again after this long \[ns\] (0.5 s).
pub const COMMAND_RETRY_NS: u64 = 500_000_000;

/// SET_ATTITUDE_TARGET `type_mask` we send: body roll and pitch rates ignored (bits 1, 2);
/// attitude, thrust and the yaw-rate feed-forward are used.
pub const TYPE_MASK: AttitudeTargetTypemask =
    AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
        .union(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE);

/// Why a setpoint was not encoded.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum EncodeReject {
    /// A NaN or infinite thrust or yaw rate.
    #[error("non-finite {0}")]
    NonFinite(&'static str),
    /// A zero or non-finite quaternion.
    #[error("degenerate attitude quaternion")]
    BadQuaternion,
}

/// SET_ATTITUDE_TARGET for `sp`: attitude FLU → ENU converted to FRD → NED, thrust \[N\] to
/// PX4's normalised thrust with the inverse of the simulator's thrust map
/// [`CollectiveThrustMap`] (clamped to [0, 1]; the flag says whether it was clamped), yaw rate (rig z up) negated into
/// `body_yaw_rate` (FRD z down; the same small-tilt approximation the `offboard` decoder
/// makes), [`TYPE_MASK`]. `time_boot_ms` is the run's clock.
pub fn attitude_target(
    sp: &AttitudeSetpoint,
    map: &CollectiveThrustMap,
    time_boot_ms: u32,
    target_system: u8,
    target_component: u8,
) -> std::result::Result<(MavMessage, bool), EncodeReject> {
    if !sp.thrust_n.is_finite() {
        return Err(EncodeReject::NonFinite("thrust"));
    }
    if !sp.yaw_rate_rad_s.is_finite() {
        return Err(EncodeReject::NonFinite("yaw rate"));
    }
    let q = quat_from_wxyz(sp.attitude_wxyz).ok_or(EncodeReject::BadQuaternion)?;
    let q_px4 = quat_to_wxyz(&attitude_rig_to_px4(&q));
    let (t, clamped) = map.normalised(sp.thrust_n);
    Ok((
        MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            time_boot_ms,
            q: q_px4.map(|c| c as f32),
            body_roll_rate: 0.0,
            body_pitch_rate: 0.0,
            body_yaw_rate: -sp.yaw_rate_rad_s as f32,
            thrust: t as f32,
            target_system,
            target_component,
            type_mask: TYPE_MASK,
            thrust_body: [0.0; 3],
        }),
        clamped,
    ))
}

/// COMMAND_LONG `command` to PX4 with `param1`, `param2`.
fn command(target: (u8, u8), command: MavCmd, param1: f32, param2: f32) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1,
        param2,
        param3: 0.0,
        param4: 0.0,
        param5: 0.0,
        param6: 0.0,
        param7: 0.0,
        command,
        target_system: target.0,
        target_component: target.1,
        confirmation: 0,
    })
}

/// What the client counted.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Px4Counters {
    /// SET_ATTITUDE_TARGET sent.
    pub setpoints_sent: u64,
    /// Of those, before the first arming request.
    pub setpoints_before_switch: u64,
    /// Setpoints whose thrust was clamped into [0, 1].
    pub thrust_clamped: u64,
    /// Setpoints not sent: non-finite or degenerate.
    pub setpoints_rejected: u64,
    /// Send opportunities skipped because the newest setpoint was stale.
    pub stale_setpoint_skips: u64,
    /// ARM requests sent.
    pub arm_requests: u64,
    /// DO_SET_MODE OFFBOARD requests sent.
    pub mode_requests: u64,
    /// COMMAND_ACK ACCEPTED for our ARM / DO_SET_MODE.
    pub acks_accepted: u64,
    /// COMMAND_ACK with any other result for them (logged; the request is retried).
    pub acks_rejected: u64,
    /// HEARTBEATs from PX4.
    pub heartbeats: u64,
    /// HEARTBEAT losses (none for `link_timeout_ms`).
    pub heartbeat_losses: u64,
    /// Times PX4 was armed in OFFBOARD (engaged) after not being so.
    pub engagements: u64,
    /// Once engaged: PX4 reported leaving OFFBOARD while armed.
    pub left_offboard: u64,
    /// Once engaged: PX4 reported disarmed.
    pub disarmed: u64,
    /// Messages from other systems, or of types we do not use.
    pub ignored: u64,
}

/// Our side of PX4's offboard link (see the module docs).
#[derive(Debug)]
pub struct Px4Client {
    conn: MavConn,
    map: CollectiveThrustMap,
    target: (u8, u8),
    stream_before_ns: u64,
    setpoint_period_ns: u64,
    heartbeat_period_ns: u64,
    heartbeat_timeout_ns: u64,
    stale_ns: u64,
    plant_dt_ns: u64,
    newest: Option<AttitudeSetpoint>,
    newest_sent: bool,
    first_sent_ns: Option<u64>,
    last_sent_ns: Option<u64>,
    last_own_heartbeat_ns: Option<u64>,
    last_command_ns: Option<u64>,
    last_px4_heartbeat_ns: Option<u64>,
    alive: bool,
    armed: bool,
    offboard: bool,
    engaged: bool,
    /// When PX4 first reported armed in OFFBOARD \[ns, the run's clock\].
    pub engaged_at_ns: Option<u64>,
    /// Counters.
    pub counters: Px4Counters,
}

impl Px4Client {
    /// Opens the configured offboard link to PX4. `stale_ns`: a setpoint computed from a state
    /// older than this is not sent; `plant_dt_ns`: the plant step (dates a setpoint by its
    /// source state).
    pub fn open(
        cfg: &BridgeConfig,
        map: CollectiveThrustMap,
        stale_ns: u64,
        plant_dt_ns: u64,
    ) -> Result<Self> {
        Self::with_transport(cfg, &cfg.offboard_transport(), map, stale_ns, plant_dt_ns)
    }

    /// As [`Px4Client::open`] on an explicit transport.
    pub fn with_transport(
        cfg: &BridgeConfig,
        transport: &Transport,
        map: CollectiveThrustMap,
        stale_ns: u64,
        plant_dt_ns: u64,
    ) -> Result<Self> {
        let o = &cfg.offboard;
        Ok(Self {
            conn: MavConn::open("px4-offboard", transport, o.system_id, o.component_id)?
                .with_signing(cfg.signing_for(LinkName::Offboard)),
            map,
            target: (o.vehicle_system_id, o.vehicle_component_id),
            stream_before_ns: o.stream_before_switch_ms * 1_000_000,
            setpoint_period_ns: 1_000_000_000 / u64::from(o.setpoint_rate_hz.max(1)),
            heartbeat_period_ns: (1e9 / o.heartbeat_rate_hz) as u64,
            heartbeat_timeout_ns: o.link_timeout_ms * 1_000_000,
            stale_ns,
            plant_dt_ns,
            newest: None,
            newest_sent: false,
            first_sent_ns: None,
            last_sent_ns: None,
            last_own_heartbeat_ns: None,
            last_command_ns: None,
            last_px4_heartbeat_ns: None,
            alive: false,
            armed: false,
            offboard: false,
            engaged: false,
            engaged_at_ns: None,
            counters: Px4Counters::default(),
        })
    }

    /// Link counters.
    pub fn stats(&self) -> &LinkStats {
        &self.conn.stats
    }

    /// Local address of the UDP socket.
    pub fn local_addr(&self) -> Option<std::net::SocketAddr> {
        self.conn.local_addr()
    }

    /// PX4 armed (newest HEARTBEAT or accepted command).
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// PX4 in OFFBOARD (newest HEARTBEAT or accepted command).
    pub fn offboard(&self) -> bool {
        self.offboard
    }

    /// PX4's HEARTBEAT is current.
    pub fn alive(&self) -> bool {
        self.alive
    }

    /// A new setpoint from our outer loop (the newest is what is streamed).
    pub fn set_setpoint(&mut self, sp: &AttitudeSetpoint) {
        if self.newest.is_none_or(|n| n.stamp.seq != sp.stamp.seq) {
            self.newest = Some(*sp);
            self.newest_sent = false;
        }
    }

    /// The newest setpoint's seq and source publish time, if any.
    pub fn newest(&self) -> Option<&AttitudeSetpoint> {
        self.newest.as_ref()
    }

    /// One cycle at simulated time `now_ns`: reads what PX4 sent, then sends the setpoint,
    /// commands and heartbeat that are due. Returns whether a SET_ATTITUDE_TARGET went out.
    pub fn update(&mut self, now_ns: u64) -> bool {
        self.read(now_ns);
        self.check_heartbeat(now_ns);
        let sent = self.stream(now_ns);
        self.request(now_ns);
        if self
            .last_own_heartbeat_ns
            .is_none_or(|t| now_ns.saturating_sub(t) >= self.heartbeat_period_ns)
        {
            self.last_own_heartbeat_ns = Some(now_ns);
            self.conn.send(&MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                base_mode: MavModeFlag::empty(),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }));
        }
        sent
    }

    fn stream(&mut self, now_ns: u64) -> bool {
        let sim_time_ns = now_ns;
        let Some(sp) = self.newest else {
            return false;
        };
        let due = !self.newest_sent
            || self
                .last_sent_ns
                .is_none_or(|t| now_ns.saturating_sub(t) >= self.setpoint_period_ns);
        if !due {
            return false;
        }
        let source_ns = sp.stamp.source_seq.saturating_mul(self.plant_dt_ns);
        if sim_time_ns.saturating_sub(source_ns) > self.stale_ns {
            self.counters.stale_setpoint_skips += 1;
            if self.counters.stale_setpoint_skips.is_power_of_two() {
                eprintln!(
                    "bridge: px4-inner: newest setpoint is from state {} ({} ms old): not streamed ({} skips)",
                    sp.stamp.source_seq,
                    sim_time_ns.saturating_sub(source_ns) / 1_000_000,
                    self.counters.stale_setpoint_skips
                );
            }
            self.newest_sent = true;
            return false;
        }
        let time_boot_ms = (now_ns / 1_000_000) as u32;
        match attitude_target(&sp, &self.map, time_boot_ms, self.target.0, self.target.1) {
            Ok((msg, clamped)) => {
                self.newest_sent = true;
                self.counters.thrust_clamped += u64::from(clamped);
                if !self.conn.send(&msg) {
                    return false;
                }
                self.last_sent_ns = Some(now_ns);
                self.first_sent_ns.get_or_insert(now_ns);
                self.counters.setpoints_sent += 1;
                if self.counters.arm_requests == 0 {
                    self.counters.setpoints_before_switch += 1;
                }
                true
            }
            Err(e) => {
                self.newest_sent = true;
                self.counters.setpoints_rejected += 1;
                if self.counters.setpoints_rejected.is_power_of_two() {
                    eprintln!(
                        "bridge: px4-inner: setpoint {} not sent ({e}); {} so far",
                        sp.stamp.seq, self.counters.setpoints_rejected
                    );
                }
                false
            }
        }
    }

    fn request(&mut self, now_ns: u64) {
        let Some(first) = self.first_sent_ns else {
            return;
        };
        if now_ns.saturating_sub(first) < self.stream_before_ns || (self.armed && self.offboard) {
            return;
        }
        if self
            .last_command_ns
            .is_some_and(|t| now_ns.saturating_sub(t) < COMMAND_RETRY_NS)
        {
            return;
        }
        self.last_command_ns = Some(now_ns);
        let msg = if !self.armed {
            self.counters.arm_requests += 1;
            command(self.target, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0)
        } else {
            self.counters.mode_requests += 1;
            command(
                self.target,
                MavCmd::MAV_CMD_DO_SET_MODE,
                MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as f32,
                f32::from(px4_mode::MAIN_OFFBOARD),
            )
        };
        self.conn.send(&msg);
    }

    fn check_heartbeat(&mut self, now_ns: u64) {
        if self.alive
            && self
                .last_px4_heartbeat_ns
                .is_some_and(|t| now_ns.saturating_sub(t) > self.heartbeat_timeout_ns)
        {
            self.alive = false;
            self.counters.heartbeat_losses += 1;
            eprintln!(
                "bridge: px4-inner: no HEARTBEAT from PX4 for {} ms ({} losses); streaming and requesting on",
                self.heartbeat_timeout_ns / 1_000_000,
                self.counters.heartbeat_losses
            );
        }
    }

    fn read(&mut self, now_ns: u64) {
        while let Some(r) = self.conn.recv(Duration::ZERO) {
            if r.header.system_id != u32::from(self.target.0) {
                self.counters.ignored += 1;
                continue;
            }
            match &r.msg {
                MavMessage::HEARTBEAT(h) if r.header.component_id == self.target.1 => {
                    self.counters.heartbeats += 1;
                    self.last_px4_heartbeat_ns = Some(now_ns);
                    if !self.alive {
                        self.alive = true;
                        eprintln!(
                            "bridge: px4-inner: PX4 heartbeat (custom_mode {:#x})",
                            h.custom_mode
                        );
                    }
                    self.armed = h
                        .base_mode
                        .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                    self.offboard =
                        (h.custom_mode >> 16) & 0xff == u32::from(px4_mode::MAIN_OFFBOARD);
                    self.track_engagement(now_ns, true);
                }
                MavMessage::COMMAND_ACK(a)
                    if matches!(
                        a.command,
                        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM | MavCmd::MAV_CMD_DO_SET_MODE
                    ) =>
                {
                    if a.result == MavResult::MAV_RESULT_ACCEPTED {
                        self.counters.acks_accepted += 1;
                        if a.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM {
                            self.armed = true;
                        } else {
                            self.offboard = true;
                        }
                        // The next request may follow at once.
                        self.last_command_ns = None;
                        self.track_engagement(now_ns, false);
                    } else {
                        self.counters.acks_rejected += 1;
                        eprintln!(
                            "bridge: px4-inner: PX4 answered {:?} with {:?}; retrying",
                            a.command, a.result
                        );
                    }
                }
                _ => self.counters.ignored += 1,
            }
        }
    }

    fn track_engagement(&mut self, now_ns: u64, from_heartbeat: bool) {
        let engaged = self.armed && self.offboard;
        if engaged && !self.engaged {
            self.counters.engagements += 1;
            self.engaged_at_ns.get_or_insert(now_ns);
            eprintln!(
                "bridge: px4-inner: PX4 armed in OFFBOARD at t = {:.3} s",
                now_ns as f64 * 1e-9
            );
        } else if !engaged && self.engaged && from_heartbeat {
            if self.armed {
                self.counters.left_offboard += 1;
                eprintln!("bridge: px4-inner: PX4 left OFFBOARD; requesting it again");
            } else {
                self.counters.disarmed += 1;
                eprintln!("bridge: px4-inner: PX4 disarmed; requesting arming again");
            }
        }
        self.engaged = engaged;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rig::msg::Stamp;

    fn sp(wxyz: [f64; 4], thrust_n: f64, yaw_rate: f64) -> AttitudeSetpoint {
        AttitudeSetpoint {
            stamp: Stamp {
                seq: 1,
                publish_ns: 0,
                source_seq: 0,
                source_publish_ns: 0,
            },
            thrust_n,
            attitude_wxyz: wxyz,
            yaw_rate_rad_s: yaw_rate,
            reference_speed_m_s: 0.0,
            controller: 0,
            status: 0,
            compute_ns: 0,
        }
    }

    use crate::config::ActuatorLaw;
    use crate::hil::ActuatorMap;
    use crate::vehicle::ThrustMap;

    /// Thrust-linear motors with `b = 1/4`: `T(0) = 4 b ω_min² = 2 N`, `T(1) = 22 N`.
    fn map() -> CollectiveThrustMap {
        CollectiveThrustMap {
            actuator: ActuatorMap {
                law: ActuatorLaw::ThrustLinear,
                min_rotor_speed_rad_s: 2f64.sqrt(),
                max_rotor_speed_rad_s: 22f64.sqrt(),
            },
            thrust_coeff_n_s2: 0.25,
        }
    }

    /// The offboard decoder's linear map over the same range.
    const DECODE: ThrustMap = ThrustMap {
        min_thrust_n: 2.0,
        max_thrust_n: 22.0,
    };

    fn data(m: &MavMessage) -> &SET_ATTITUDE_TARGET_DATA {
        match m {
            MavMessage::SET_ATTITUDE_TARGET(d) => d,
            other => panic!("not SET_ATTITUDE_TARGET: {other:?}"),
        }
    }

    #[test]
    fn level_facing_east_is_yaw_90_deg_in_ned() {
        // Rig level with body x along world x (east): PX4 yaw = +90° (east of north).
        let (m, clamped) =
            attitude_target(&sp([1.0, 0.0, 0.0, 0.0], 12.0, 0.5), &map(), 7, 1, 1).unwrap();
        let d = data(&m);
        assert!(!clamped);
        let q = quat_from_wxyz(d.q.map(f64::from)).unwrap();
        let (r, p, y) = q.euler_angles();
        assert!(r.abs() < 1e-6 && p.abs() < 1e-6, "{r} {p}");
        assert!((y - std::f64::consts::FRAC_PI_2).abs() < 1e-6, "{y}");
        // (12 − 2) / (22 − 2)
        assert!((f64::from(d.thrust) - 0.5).abs() < 1e-6);
        assert!((f64::from(d.body_yaw_rate) + 0.5).abs() < 1e-6);
        assert_eq!(d.type_mask.bits(), 3);
        assert_eq!(
            (d.time_boot_ms, d.target_system, d.target_component),
            (7, 1, 1)
        );
    }

    #[test]
    fn round_trips_through_the_offboard_decoder() {
        // Banked and yawed: our encoder, then the offboard mode's decoder, give the setpoint back.
        let q = nalgebra::UnitQuaternion::from_euler_angles(0.2, -0.1, 1.0);
        let wxyz = quat_to_wxyz(&q);
        let (m, _) = attitude_target(&sp(wxyz, 7.0, -0.3), &map(), 0, 1, 1).unwrap();
        let (t, clamped) =
            crate::vehicle::decode_attitude_target(data(&m), &DECODE, None, 0).unwrap();
        assert!(!clamped);
        assert!((t.thrust_n - 7.0).abs() < 1e-5);
        assert!((t.yaw_rate_rad_s + 0.3).abs() < 1e-6);
        let back = quat_from_wxyz(t.attitude_wxyz).unwrap();
        assert!(back.angle_to(&q) < 1e-6);
    }

    #[test]
    fn thrust_is_clamped_and_bad_values_refused() {
        let (m, clamped) =
            attitude_target(&sp([1.0, 0.0, 0.0, 0.0], 40.0, 0.0), &map(), 0, 1, 1).unwrap();
        assert!(clamped);
        assert_eq!(data(&m).thrust, 1.0);
        let (m, clamped) =
            attitude_target(&sp([1.0, 0.0, 0.0, 0.0], 0.0, 0.0), &map(), 0, 1, 1).unwrap();
        assert!(clamped);
        assert_eq!(data(&m).thrust, 0.0);
        assert_eq!(
            attitude_target(&sp([1.0, 0.0, 0.0, 0.0], f64::NAN, 0.0), &map(), 0, 1, 1).unwrap_err(),
            EncodeReject::NonFinite("thrust")
        );
        assert_eq!(
            attitude_target(&sp([0.0; 4], 5.0, 0.0), &map(), 0, 1, 1).unwrap_err(),
            EncodeReject::BadQuaternion
        );
    }

    /// A fake PX4 on a local UDP socket: decodes what the client sends, sends HEARTBEAT / ACK.
    struct FakePx4 {
        sock: std::net::UdpSocket,
        enc: crate::link::Encoder,
        parser: crate::link::FrameParser,
        to: std::net::SocketAddr,
    }

    impl FakePx4 {
        fn read(&mut self) -> Vec<MavMessage> {
            let mut st = LinkStats::default();
            let mut buf = [0u8; 2048];
            while let Ok(n) = self.sock.recv(&mut buf) {
                self.parser.push(&buf[..n], &mut st);
            }
            assert_eq!(st.errors(), 0);
            std::iter::from_fn(|| self.parser.next(&mut st).map(|r| r.msg)).collect()
        }

        fn send(&mut self, m: &MavMessage) {
            self.sock.send_to(&self.enc.encode(m), self.to).unwrap();
        }

        fn heartbeat(&mut self, armed: bool, custom_mode: u32) {
            let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
            if armed {
                base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
            }
            self.send(&MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode,
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                base_mode: base,
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }));
        }

        fn ack(&mut self, command: MavCmd, result: MavResult) {
            self.send(&MavMessage::COMMAND_ACK(
                mavlink::dialects::common::COMMAND_ACK_DATA {
                    command,
                    result,
                    progress: 0,
                    result_param2: 0,
                    target_system: 255,
                    target_component: 190,
                },
            ));
        }
    }

    fn commands(msgs: &[MavMessage]) -> Vec<(MavCmd, f32, f32)> {
        msgs.iter()
            .filter_map(|m| match m {
                MavMessage::COMMAND_LONG(c) => Some((c.command, c.param1, c.param2)),
                _ => None,
            })
            .collect()
    }

    /// Waits for datagrams sent on loopback to be readable.
    fn settle() {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }

    #[test]
    fn streams_then_arms_then_offboard_and_recovers_from_losses() {
        let px4 = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        px4.set_nonblocking(true).unwrap();
        let cfg = BridgeConfig::from_toml_str("mode = \"px4-inner\"").unwrap();
        let transport = Transport::Udp {
            bind: "127.0.0.1:0".into(),
            peer: Some(px4.local_addr().unwrap().to_string()),
            senders: crate::config::Senders::Pinned,
        };
        const MS: u64 = 1_000_000;
        let mut c = Px4Client::with_transport(&cfg, &transport, map(), 100 * MS, MS).unwrap();
        let mut px4 = FakePx4 {
            sock: px4,
            enc: crate::link::Encoder::new(1, 1),
            parser: crate::link::FrameParser::new(),
            to: c.local_addr().unwrap(),
        };
        let mut setpoint = sp([1.0, 0.0, 0.0, 0.0], 12.0, 0.0);
        // 1 s of 50 Hz setpoints (stream_before_switch_ms = 1000): no command yet.
        let mut t = 0;
        while t < 1000 * MS {
            setpoint.stamp.seq += 1;
            setpoint.stamp.source_seq = t / MS;
            c.set_setpoint(&setpoint);
            assert!(c.update(t));
            t += 20 * MS;
        }
        settle();
        let msgs = px4.read();
        let targets = msgs
            .iter()
            .filter(|m| matches!(m, MavMessage::SET_ATTITUDE_TARGET(_)))
            .count();
        assert_eq!(targets, 50);
        assert!(commands(&msgs).is_empty());
        assert_eq!(c.counters.setpoints_before_switch, 50);
        // Then ARM (param1 1); unanswered, it is repeated after the retry period only.
        let mut step = |c: &mut Px4Client, t: &mut u64| {
            setpoint.stamp.seq += 1;
            setpoint.stamp.source_seq = *t / MS;
            c.set_setpoint(&setpoint);
            c.update(*t);
            *t += 20 * MS;
        };
        step(&mut c, &mut t);
        settle();
        let cmds = commands(&px4.read());
        assert_eq!(cmds, vec![(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0)]);
        for _ in 0..25 {
            step(&mut c, &mut t);
        }
        settle();
        assert_eq!(commands(&px4.read()).len(), 1, "repeated after 0.5 s");
        // ARM accepted: next DO_SET_MODE (1, 6); OFFBOARD accepted and confirmed by HEARTBEAT.
        px4.ack(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            MavResult::MAV_RESULT_ACCEPTED,
        );
        settle();
        step(&mut c, &mut t);
        settle();
        let cmds = commands(&px4.read());
        assert_eq!(cmds, vec![(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 6.0)]);
        px4.ack(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED);
        px4.heartbeat(true, 6 << 16);
        settle();
        step(&mut c, &mut t);
        assert!(c.armed() && c.offboard() && c.alive());
        assert_eq!(c.counters.engagements, 1);
        assert_eq!(c.counters.acks_accepted, 2);
        // PX4 leaves OFFBOARD (HOLD): counted, OFFBOARD requested again.
        px4.heartbeat(true, (4 << 16) | (3 << 24));
        settle();
        step(&mut c, &mut t);
        assert_eq!(c.counters.left_offboard, 1);
        settle();
        assert_eq!(
            commands(&px4.read()),
            vec![(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 6.0)]
        );
        // A DENIED answer is counted; the request is retried.
        px4.ack(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_DENIED);
        settle();
        step(&mut c, &mut t);
        assert_eq!(c.counters.acks_rejected, 1);
        // Disarmed: counted once engaged again.
        px4.heartbeat(true, 6 << 16);
        settle();
        step(&mut c, &mut t);
        assert_eq!(c.counters.engagements, 2);
        px4.heartbeat(false, 6 << 16);
        settle();
        step(&mut c, &mut t);
        assert_eq!(c.counters.disarmed, 1);
        assert!(!c.armed());
        // Heartbeats stop: after link_timeout_ms (3 s) one loss is counted; streaming goes on.
        let sent = c.counters.setpoints_sent;
        for _ in 0..200 {
            step(&mut c, &mut t);
        }
        assert_eq!(c.counters.heartbeat_losses, 1);
        assert!(!c.alive());
        assert_eq!(c.counters.setpoints_sent, sent + 200);
        settle();
        let cmds = commands(&px4.read());
        assert!(
            cmds.iter()
                .all(|c| c.0 == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM)
        );
        assert!(cmds.len() >= 7, "arming re-requested every 0.5 s: {cmds:?}");
        // A stale setpoint (outer loop gone) is not streamed.
        let before = c.counters.setpoints_sent;
        c.update(t + 500 * MS);
        assert_eq!(c.counters.setpoints_sent, before);
        assert_eq!(c.counters.stale_setpoint_skips, 1);
    }
}

//! Vehicle telemetry, pure: the MAVLink messages a ground station or an offboard client reads
//! (HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE, HOME_POSITION, ATTITUDE, ATTITUDE_QUATERNION,
//! LOCAL_POSITION_NED, GLOBAL_POSITION_INT) from the rig's state, and the schedule that
//! decides which of them are due. One encoder for both the offboard link and the
//! ground-station link.
//!
//! Frames as PX4 reports them: attitude FRD → NED (roll, pitch, yaw ZYX), body rates FRD,
//! local position and velocity NED from the rig's world origin, global position from
//! `[bridge.origin]` (lat/lon \[degE7\], altitude AMSL \[mm\], velocity \[cm/s\], heading
//! \[cdeg\]). `time_boot_ms` is the rig's simulated time.

use mavlink::dialects::common::{
    ATTITUDE_DATA, ATTITUDE_QUATERNION_DATA, EXTENDED_SYS_STATE_DATA, GLOBAL_POSITION_INT_DATA,
    HEARTBEAT_DATA, HOME_POSITION_DATA, LOCAL_POSITION_NED_DATA, MavAutopilot, MavLandedState,
    MavMessage, MavModeFlag, MavState, MavSysStatusSensor, MavSysStatusSensorExtended, MavType,
    MavVtolState, SYS_STATUS_DATA,
};
use nalgebra::UnitQuaternion;
use rig::msg::{VehicleState, state_flags};

use crate::config::GeodeticOrigin;
use crate::frames::{attitude_rig_to_px4, enu_to_ned, euler_ned, flu_to_frd, quat_from_wxyz};
use crate::link::LinkStats;
use crate::sensors::ned_to_geodetic;

/// What the HEARTBEAT says about the vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleStatus {
    /// Armed (MAV_MODE_FLAG_SAFETY_ARMED).
    pub armed: bool,
    /// PX4 custom mode (`main << 16 | sub << 24`); 0 with no custom mode.
    pub custom_mode: u32,
    /// Autopilot type announced (PX4 for the offboard vehicle, GENERIC for rig truth).
    pub autopilot: MavAutopilot,
    /// MAV_STATE.
    pub system_status: MavState,
}

impl VehicleStatus {
    /// The HEARTBEAT `base_mode`: CUSTOM_MODE_ENABLED when a custom mode is set, SAFETY_ARMED
    /// when armed.
    pub fn base_mode(&self) -> MavModeFlag {
        let mut m = MavModeFlag::empty();
        if self.custom_mode != 0 {
            m |= MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        }
        if self.armed {
            m |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        m
    }
}

fn f(x: f64) -> f32 {
    x as f32
}

/// The sensors the rig simulates (SYS_STATUS present = enabled = healthy), with the pre-arm
/// check passed.
pub fn sensors() -> MavSysStatusSensor {
    MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_MAG
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_GPS
        | MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK
}

/// HEARTBEAT of a quadrotor.
pub fn heartbeat(status: &VehicleStatus) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: status.custom_mode,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: status.autopilot,
        base_mode: status.base_mode(),
        system_status: status.system_status,
        mavlink_version: 3,
    })
}

/// SYS_STATUS: the simulated sensors, `load` = the bridge's cycle load \[d%\], and the link's
/// receive errors (`errors_comm`) and CRC drop rate (`drop_rate_comm` \[c%\]). There is no
/// battery: voltage is "unknown" (UINT16_MAX), current and remaining −1, as MAVLink specifies.
pub fn sys_status(load_permille: u16, link: &LinkStats) -> MavMessage {
    let s = sensors();
    let bad = link.crc_errors + link.truncated_frames;
    let drop = (bad * 10_000)
        .checked_div(link.frames_rx + bad)
        .unwrap_or(0)
        .min(10_000) as u16;
    MavMessage::SYS_STATUS(SYS_STATUS_DATA {
        onboard_control_sensors_present: s,
        onboard_control_sensors_enabled: s,
        onboard_control_sensors_health: s,
        load: load_permille.min(1000),
        voltage_battery: u16::MAX,
        current_battery: -1,
        battery_remaining: -1,
        drop_rate_comm: drop,
        errors_comm: link.errors().min(u64::from(u16::MAX)) as u16,
        // rust-mavlink's bitflags `Default` is the first flag, not empty: say empty.
        onboard_control_sensors_present_extended: MavSysStatusSensorExtended::empty(),
        onboard_control_sensors_enabled_extended: MavSysStatusSensorExtended::empty(),
        onboard_control_sensors_health_extended: MavSysStatusSensorExtended::empty(),
        ..Default::default()
    })
}

/// EXTENDED_SYS_STATE: on the ground or in the air (the plant's ground contact flag).
pub fn extended_sys_state(state: &VehicleState) -> MavMessage {
    MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
        vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
        landed_state: if state.flags & state_flags::ON_GROUND != 0 {
            MavLandedState::MAV_LANDED_STATE_ON_GROUND
        } else {
            MavLandedState::MAV_LANDED_STATE_IN_AIR
        },
    })
}

/// HOME_POSITION: the rig's world origin (local NED (0, 0, 0)).
pub fn home_position(origin: &GeodeticOrigin, time_us: u64) -> MavMessage {
    MavMessage::HOME_POSITION(HOME_POSITION_DATA {
        latitude: (origin.lat_deg * 1e7).round() as i32,
        longitude: (origin.lon_deg * 1e7).round() as i32,
        altitude: (origin.alt_m * 1000.0).round() as i32,
        x: 0.0,
        y: 0.0,
        z: 0.0,
        q: [1.0, 0.0, 0.0, 0.0],
        approach_x: 0.0,
        approach_y: 0.0,
        approach_z: 0.0,
        time_usec: time_us,
    })
}

/// The state's attitude as PX4's (FRD → NED); identity for a degenerate quaternion.
fn px4_attitude(state: &VehicleState) -> UnitQuaternion<f64> {
    let q = quat_from_wxyz(state.attitude_wxyz).unwrap_or_else(UnitQuaternion::identity);
    attitude_rig_to_px4(&q)
}

fn boot_ms(state: &VehicleState) -> u32 {
    (state.sim_time_ns / 1_000_000).min(u64::from(u32::MAX)) as u32
}

/// ATTITUDE: roll, pitch, yaw (NED, ZYX) \[rad\] and body rates FRD \[rad/s\].
pub fn attitude(state: &VehicleState) -> MavMessage {
    let [r, p, y] = euler_ned(&px4_attitude(state));
    let w = flu_to_frd(state.body_rates_rad_s);
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: boot_ms(state),
        roll: f(r),
        pitch: f(p),
        yaw: f(y),
        rollspeed: f(w[0]),
        pitchspeed: f(w[1]),
        yawspeed: f(w[2]),
    })
}

/// ATTITUDE_QUATERNION: `q1..q4` = w, x, y, z of FRD → NED, body rates FRD.
pub fn attitude_quaternion(state: &VehicleState) -> MavMessage {
    let q = crate::frames::quat_to_wxyz(&px4_attitude(state));
    let w = flu_to_frd(state.body_rates_rad_s);
    MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
        time_boot_ms: boot_ms(state),
        q1: f(q[0]),
        q2: f(q[1]),
        q3: f(q[2]),
        q4: f(q[3]),
        rollspeed: f(w[0]),
        pitchspeed: f(w[1]),
        yawspeed: f(w[2]),
        repr_offset_q: [0.0; 4],
    })
}

/// LOCAL_POSITION_NED: position \[m\] and velocity \[m/s\] NED from the rig's origin.
pub fn local_position_ned(state: &VehicleState) -> MavMessage {
    let p = enu_to_ned(state.position_m);
    let v = enu_to_ned(state.velocity_m_s);
    MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
        time_boot_ms: boot_ms(state),
        x: f(p[0]),
        y: f(p[1]),
        z: f(p[2]),
        vx: f(v[0]),
        vy: f(v[1]),
        vz: f(v[2]),
    })
}

/// GLOBAL_POSITION_INT from `origin`: lat/lon \[degE7\], altitude AMSL and above home \[mm\],
/// velocity NED \[cm/s\], heading \[cdeg\] in [0, 35999].
pub fn global_position_int(state: &VehicleState, origin: &GeodeticOrigin) -> MavMessage {
    let ned = enu_to_ned(state.position_m);
    let (lat, lon, alt) = ned_to_geodetic(origin, ned);
    let v = enu_to_ned(state.velocity_m_s);
    let [_, _, yaw] = euler_ned(&px4_attitude(state));
    let cm = |x: f64| (x * 100.0).round().clamp(-32768.0, 32767.0) as i16;
    let hdg = (yaw.to_degrees().rem_euclid(360.0) * 100.0).round() as u32 % 36_000;
    MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        time_boot_ms: boot_ms(state),
        lat: (lat * 1e7).round() as i32,
        lon: (lon * 1e7).round() as i32,
        alt: (alt * 1000.0).round() as i32,
        relative_alt: (-ned[2] * 1000.0).round() as i32,
        vx: cm(v[0]),
        vy: cm(v[1]),
        vz: cm(v[2]),
        hdg: hdg as u16,
    })
}

/// A periodic schedule on simulated time (a fixed grid; late ticks do not shift it).
#[derive(Debug, Clone)]
pub struct Every {
    period_ns: u64,
    next_ns: u64,
}

impl Every {
    /// Every `1 / rate_hz` seconds from time 0 (`rate_hz > 0`).
    pub fn new(rate_hz: f64) -> Self {
        Self {
            period_ns: (1e9 / rate_hz.max(1e-3)).round().max(1.0) as u64,
            next_ns: 0,
        }
    }

    /// True if a tick is due at `t_ns` (then the next one is the next grid point after it).
    pub fn due(&mut self, t_ns: u64) -> bool {
        if t_ns < self.next_ns {
            return false;
        }
        self.next_ns = (t_ns / self.period_ns + 1) * self.period_ns;
        true
    }
}

/// Which telemetry is due when: the fast group (attitude and position) at `rate_hz`, the slow
/// group (HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE, HOME_POSITION) at `slow_rate_hz`.
#[derive(Debug, Clone)]
pub struct TelemetryStream {
    fast: Every,
    slow: Every,
    origin: GeodeticOrigin,
}

impl TelemetryStream {
    /// A stream from `origin` with the two rates \[Hz\].
    pub fn new(rate_hz: f64, slow_rate_hz: f64, origin: GeodeticOrigin) -> Self {
        Self {
            fast: Every::new(rate_hz),
            slow: Every::new(slow_rate_hz),
            origin,
        }
    }

    /// The messages due at `state.sim_time_ns`, slow group first.
    pub fn due(
        &mut self,
        state: &VehicleState,
        status: &VehicleStatus,
        load_permille: u16,
        link: &LinkStats,
    ) -> Vec<MavMessage> {
        let t = state.sim_time_ns;
        let mut out = Vec::new();
        if self.slow.due(t) {
            out.push(heartbeat(status));
            out.push(sys_status(load_permille, link));
            out.push(extended_sys_state(state));
            out.push(home_position(&self.origin, t / 1000));
        }
        if self.fast.due(t) {
            out.push(attitude(state));
            out.push(attitude_quaternion(state));
            out.push(local_position_ned(state));
            out.push(global_position_int(state, &self.origin));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rig::msg::{NO_SEQ, Stamp};

    /// A rig state at `p` (ENU), velocity `v`, attitude roll/pitch/yaw in the rig's frame.
    pub(crate) fn state(p: [f64; 3], v: [f64; 3], rpy: [f64; 3], t_ns: u64) -> VehicleState {
        let q = UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]);
        VehicleState {
            stamp: Stamp::unsourced(0, 0),
            sim_time_ns: t_ns,
            position_m: p,
            velocity_m_s: v,
            attitude_wxyz: crate::frames::quat_to_wxyz(&q),
            body_rates_rad_s: [0.1, 0.2, 0.3],
            rotor_speed_rad_s: [300.0; 4],
            applied_command_rad_s: [300.0; 4],
            applied_command_seq: NO_SEQ,
            wind_force_n: [0.0; 3],
            sensed: rig::msg::Sensed::default(),
            flags: 0,
            reserved: 0,
        }
    }

    #[test]
    fn heartbeat_says_quadrotor_px4_armed_offboard() {
        let s = VehicleStatus {
            armed: true,
            custom_mode: 6 << 16,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            system_status: MavState::MAV_STATE_ACTIVE,
        };
        let MavMessage::HEARTBEAT(h) = heartbeat(&s) else {
            panic!("not a heartbeat")
        };
        assert_eq!(h.mavtype, MavType::MAV_TYPE_QUADROTOR);
        assert_eq!(h.autopilot, MavAutopilot::MAV_AUTOPILOT_PX4);
        assert_eq!(h.base_mode.bits(), 128 | 1);
        assert_eq!(h.custom_mode, 0x0006_0000);
        let idle = VehicleStatus {
            armed: false,
            custom_mode: 0,
            ..s
        };
        assert_eq!(idle.base_mode().bits(), 0);
    }

    #[test]
    fn position_and_attitude_in_ned() {
        // GIVEN the rig 1 m east, 2 m north, 3 m up, moving up, nose north (rig yaw 90°),
        // rolled 0.1 rad
        let st = state(
            [1.0, 2.0, 3.0],
            [0.0, 0.0, 0.5],
            [0.1, 0.0, std::f64::consts::FRAC_PI_2],
            1_500_000_000,
        );
        // THEN LOCAL_POSITION_NED is (2, 1, −3), vz −0.5
        let MavMessage::LOCAL_POSITION_NED(l) = local_position_ned(&st) else {
            panic!()
        };
        assert_eq!(
            (l.x, l.y, l.z, l.vz, l.time_boot_ms),
            (2.0, 1.0, -3.0, -0.5, 1500)
        );
        // AND ATTITUDE has heading 0 (north), roll +0.1 (right wing down), rates FRD
        let MavMessage::ATTITUDE(a) = attitude(&st) else {
            panic!()
        };
        assert!(a.yaw.abs() < 1e-6 && (a.roll - 0.1).abs() < 1e-6 && a.pitch.abs() < 1e-6);
        assert_eq!((a.rollspeed, a.pitchspeed, a.yawspeed), (0.1, -0.2, -0.3));
        // AND GLOBAL_POSITION_INT is 3 m above home, north of the origin
        let o = GeodeticOrigin::default();
        let MavMessage::GLOBAL_POSITION_INT(g) = global_position_int(&st, &o) else {
            panic!()
        };
        assert_eq!(g.relative_alt, 3000);
        assert_eq!(g.alt, ((o.alt_m + 3.0) * 1000.0).round() as i32);
        assert!(g.lat > (o.lat_deg * 1e7) as i32 && g.lon > (o.lon_deg * 1e7) as i32);
        assert_eq!(g.vz, -50);
        assert!(g.hdg == 0 || g.hdg == 35_999, "hdg {}", g.hdg);
        // AND ATTITUDE_QUATERNION is the same rotation
        let MavMessage::ATTITUDE_QUATERNION(q) = attitude_quaternion(&st) else {
            panic!()
        };
        let qq = quat_from_wxyz([q.q1.into(), q.q2.into(), q.q3.into(), q.q4.into()]).unwrap();
        let [r, p, y] = euler_ned(&qq);
        assert!((r - 0.1).abs() < 1e-6 && p.abs() < 1e-6 && y.abs() < 1e-6);
    }

    #[test]
    fn degenerate_attitude_does_not_panic() {
        let mut st = state([0.0; 3], [0.0; 3], [0.0; 3], 0);
        st.attitude_wxyz = [f64::NAN; 4];
        st.velocity_m_s = [1e9, -1e9, f64::NAN];
        let _ = attitude(&st);
        let _ = global_position_int(&st, &GeodeticOrigin::default());
    }

    #[test]
    fn sys_status_reports_link_errors() {
        let link = LinkStats {
            frames_rx: 90,
            crc_errors: 10,
            garbage_bytes: 5,
            ..Default::default()
        };
        let MavMessage::SYS_STATUS(s) = sys_status(123, &link) else {
            panic!()
        };
        assert_eq!(s.drop_rate_comm, 1000); // 10 of 100 frames = 10 % = 1000 c%
        assert_eq!(s.errors_comm, 15);
        assert_eq!(s.load, 123);
        assert_eq!(s.voltage_battery, u16::MAX);
    }

    #[test]
    fn schedule_sends_each_group_at_its_rate() {
        let mut t = TelemetryStream::new(10.0, 1.0, GeodeticOrigin::default());
        let s = VehicleStatus {
            armed: false,
            custom_mode: 0,
            autopilot: MavAutopilot::MAV_AUTOPILOT_GENERIC,
            system_status: MavState::MAV_STATE_STANDBY,
        };
        let (mut hb, mut att) = (0, 0);
        for k in 0..2000u64 {
            // 2 s at 1 kHz
            let st = state([0.0; 3], [0.0; 3], [0.0; 3], k * 1_000_000);
            for m in t.due(&st, &s, 0, &LinkStats::default()) {
                match m {
                    MavMessage::HEARTBEAT(_) => hb += 1,
                    MavMessage::ATTITUDE(_) => att += 1,
                    _ => {}
                }
            }
        }
        assert_eq!((hb, att), (2, 20));
    }
}

//! Tests against pymavlink, an independent MAVLink implementation: byte-for-byte codec
//! agreement for every message the bridge sends or reads, and a loopback run where a
//! pymavlink script plays PX4's simulator side (lockstep, frames, units, bitmasks, bad input,
//! reconnect), and one where a pymavlink offboard client feeds the rig-as-vehicle link bad input
//! between its commands.
//!
//! The interpreter is [`e2e::python_peer`]'s (`QUADRIG_PYTHON`, else the test command's
//! `.ci/venv`); without pymavlink each test fails, saying how to get it.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::needless_range_loop
)]

use std::io::Write as _;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use bridge::config::{ActuatorLaw, BridgeConfig, Transport};
use bridge::hil::{ActuatorMap, hil_gps, hil_sensor, hil_state_quaternion};
use bridge::link::{Encoder, FrameParser, LinkStats};
use bridge::mavlink::dialects::common::*;
use bridge::sensors::{BaroSample, GpsSample, ImuSample, MagSample, Truth};
use bridge::signing::SecretKey;
use bridge::sim::SimLink;
use nalgebra::UnitQuaternion;
use serde_json::{Value, json};

fn python() -> String {
    e2e::python_peer("pymavlink")
}

fn script(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/py")
        .join(name)
}

/// Kills the child if the test fails before waiting for it.
struct Reap(Option<Child>);
impl Drop for Reap {
    fn drop(&mut self) {
        if let Some(c) = self.0.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

// ---------------------------------------------------------------- (a) codec agreement

fn f(x: f32) -> Value {
    json!(f64::from(x))
}

/// Every message the bridge sends or reads, with the fields pymavlink needs to build it.
fn corpus() -> Vec<(MavMessage, Value)> {
    let imu = ImuSample {
        accel_frd_m_s2: [0.5, -0.25, -9.75],
        gyro_frd_rad_s: [0.01, -0.02, 0.03],
    };
    let mag = MagSample {
        field_frd_gauss: [0.21, 0.015, 0.43],
    };
    let baro = BaroSample {
        pressure_hpa: 955.5,
        pressure_alt_m: 488.25,
        temperature_c: 11.75,
    };
    let mut v = Vec::new();
    let m = hil_sensor(123_456, &imu, &mag, &baro, 0x1FFF);
    if let MavMessage::HIL_SENSOR(d) = &m {
        v.push((m.clone(), json!({"time_usec": d.time_usec, "xacc": f(d.xacc), "yacc": f(d.yacc), "zacc": f(d.zacc),
            "xgyro": f(d.xgyro), "ygyro": f(d.ygyro), "zgyro": f(d.zgyro), "xmag": f(d.xmag), "ymag": f(d.ymag), "zmag": f(d.zmag),
            "abs_pressure": f(d.abs_pressure), "diff_pressure": f(d.diff_pressure), "pressure_alt": f(d.pressure_alt),
            "temperature": f(d.temperature), "fields_updated": d.fields_updated.bits(), "id": d.id})));
    }
    let g = GpsSample {
        lat_deg: 47.3977,
        lon_deg: 8.5456,
        alt_m: 490.5,
        vel_ned_m_s: [1.0, -2.0, 0.5],
        measured_us: 200_000,
        eph_m: 0.3,
        epv_m: 0.4,
    };
    let m = hil_gps(&g, 10);
    if let MavMessage::HIL_GPS(d) = &m {
        v.push((m.clone(), json!({"time_usec": d.time_usec, "fix_type": d.fix_type, "lat": d.lat, "lon": d.lon, "alt": d.alt,
            "eph": d.eph, "epv": d.epv, "vel": d.vel, "vn": d.vn, "ve": d.ve, "vd": d.vd, "cog": d.cog,
            "satellites_visible": d.satellites_visible, "id": d.id, "yaw": d.yaw})));
    }
    let t = Truth {
        time_us: 300_000,
        position_m: [1.0, 2.0, 3.0],
        velocity_m_s: [0.5, 0.25, -0.1],
        accel_m_s2: [0.1, 0.0, 0.2],
        attitude_wxyz: bridge::frames::quat_to_wxyz(&UnitQuaternion::from_euler_angles(
            0.1, 0.2, 0.3,
        )),
        body_rates_rad_s: [0.1, 0.2, 0.3],
    };
    let m = hil_state_quaternion(300_000, &t, &Default::default(), 9.8);
    if let MavMessage::HIL_STATE_QUATERNION(d) = &m {
        v.push((m.clone(), json!({"time_usec": d.time_usec, "attitude_quaternion": d.attitude_quaternion.iter().map(|x| f(*x)).collect::<Vec<_>>(),
            "rollspeed": f(d.rollspeed), "pitchspeed": f(d.pitchspeed), "yawspeed": f(d.yawspeed), "lat": d.lat, "lon": d.lon, "alt": d.alt,
            "vx": d.vx, "vy": d.vy, "vz": d.vz, "ind_airspeed": d.ind_airspeed, "true_airspeed": d.true_airspeed,
            "xacc": d.xacc, "yacc": d.yacc, "zacc": d.zacc})));
    }
    let mut controls = [0.0f32; 16];
    controls[..4].copy_from_slice(&[0.25, 0.5, 0.75, 1.0]);
    let d = HIL_ACTUATOR_CONTROLS_DATA {
        time_usec: 400_000,
        flags: HilActuatorControlsFlags::from_bits_truncate(1),
        controls,
        mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
            | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    };
    v.push((MavMessage::HIL_ACTUATOR_CONTROLS(d.clone()), json!({"time_usec": d.time_usec, "controls": controls.iter().map(|x| f(*x)).collect::<Vec<_>>(),
        "mode": d.mode.bits(), "flags": d.flags.bits()})));
    let d = HEARTBEAT_DATA {
        custom_mode: 6 << 16,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_GENERIC,
        base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
            | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    };
    v.push((MavMessage::HEARTBEAT(d.clone()), json!({"type": 2, "autopilot": 0, "base_mode": d.base_mode.bits(), "custom_mode": d.custom_mode,
        "system_status": 4, "mavlink_version": 3})));
    let sensors = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL;
    let d = SYS_STATUS_DATA {
        onboard_control_sensors_present: sensors,
        onboard_control_sensors_enabled: sensors,
        onboard_control_sensors_health: sensors,
        load: 100,
        voltage_battery: 16_000,
        current_battery: -1,
        battery_remaining: -1,
        drop_rate_comm: 0,
        errors_comm: 3,
        // rust-mavlink's bitflags `Default` is the first flag, not empty: say empty.
        onboard_control_sensors_present_extended: MavSysStatusSensorExtended::empty(),
        onboard_control_sensors_enabled_extended: MavSysStatusSensorExtended::empty(),
        onboard_control_sensors_health_extended: MavSysStatusSensorExtended::empty(),
        ..Default::default()
    };
    v.push((MavMessage::SYS_STATUS(d.clone()), json!({"onboard_control_sensors_present": 3, "onboard_control_sensors_enabled": 3,
        "onboard_control_sensors_health": 3, "load": 100, "voltage_battery": 16000, "current_battery": -1, "drop_rate_comm": 0,
        "errors_comm": 3, "errors_count1": 0, "errors_count2": 0, "errors_count3": 0, "errors_count4": 0, "battery_remaining": -1,
        "onboard_control_sensors_present_extended": 0, "onboard_control_sensors_enabled_extended": 0, "onboard_control_sensors_health_extended": 0})));
    let d = ATTITUDE_DATA {
        time_boot_ms: 1234,
        roll: 0.1,
        pitch: -0.2,
        yaw: 1.5,
        rollspeed: 0.01,
        pitchspeed: 0.02,
        yawspeed: -0.03,
    };
    v.push((
        MavMessage::ATTITUDE(d.clone()),
        json!({"time_boot_ms": 1234, "roll": f(0.1), "pitch": f(-0.2), "yaw": f(1.5),
        "rollspeed": f(0.01), "pitchspeed": f(0.02), "yawspeed": f(-0.03)}),
    ));
    let d = LOCAL_POSITION_NED_DATA {
        time_boot_ms: 99,
        x: 1.0,
        y: 2.0,
        z: -3.0,
        vx: 0.1,
        vy: 0.2,
        vz: -0.3,
    };
    v.push((MavMessage::LOCAL_POSITION_NED(d.clone()), json!({"time_boot_ms": 99, "x": 1.0, "y": 2.0, "z": -3.0, "vx": f(0.1), "vy": f(0.2), "vz": f(-0.3)})));
    let d = GLOBAL_POSITION_INT_DATA {
        time_boot_ms: 5,
        lat: 473_977_420,
        lon: 85_455_940,
        alt: 491_000,
        relative_alt: 3000,
        vx: 10,
        vy: -20,
        vz: 5,
        hdg: 9000,
    };
    v.push((
        MavMessage::GLOBAL_POSITION_INT(d.clone()),
        json!({"time_boot_ms": 5, "lat": d.lat, "lon": d.lon, "alt": d.alt,
        "relative_alt": 3000, "vx": 10, "vy": -20, "vz": 5, "hdg": 9000}),
    ));
    let d = COMMAND_LONG_DATA {
        param1: 1.0,
        param2: 6.0,
        command: MavCmd::MAV_CMD_DO_SET_MODE,
        target_system: 1,
        target_component: 1,
        confirmation: 0,
        ..Default::default()
    };
    v.push((MavMessage::COMMAND_LONG(d.clone()), json!({"target_system": 1, "target_component": 1, "command": 176, "confirmation": 0,
        "param1": 1.0, "param2": 6.0, "param3": 0.0, "param4": 0.0, "param5": 0.0, "param6": 0.0, "param7": 0.0})));
    let d = COMMAND_ACK_DATA {
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        result: MavResult::MAV_RESULT_ACCEPTED,
        progress: 0,
        result_param2: 0,
        target_system: 255,
        target_component: 190,
    };
    v.push((MavMessage::COMMAND_ACK(d.clone()), json!({"command": 400, "result": 0, "progress": 0, "result_param2": 0, "target_system": 255, "target_component": 190})));
    let d = SET_ATTITUDE_TARGET_DATA {
        time_boot_ms: 77,
        q: [0.9, 0.1, 0.2, 0.3],
        body_roll_rate: 0.0,
        body_pitch_rate: 0.0,
        body_yaw_rate: 0.5,
        thrust: 0.6,
        target_system: 1,
        target_component: 1,
        type_mask: AttitudeTargetTypemask::from_bits_truncate(3),
        thrust_body: [0.0; 3],
    };
    v.push((MavMessage::SET_ATTITUDE_TARGET(d.clone()), json!({"time_boot_ms": 77, "target_system": 1, "target_component": 1, "type_mask": 3,
        "q": d.q.iter().map(|x| f(*x)).collect::<Vec<_>>(), "body_roll_rate": 0.0, "body_pitch_rate": 0.0, "body_yaw_rate": 0.5, "thrust": f(0.6)})));
    let d = SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms: 8,
        x: 1.0,
        y: 2.0,
        z: -3.0,
        yaw: 0.5,
        type_mask: PositionTargetTypemask::from_bits_truncate(0x0DF8),
        target_system: 1,
        target_component: 1,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
        ..Default::default()
    };
    v.push((MavMessage::SET_POSITION_TARGET_LOCAL_NED(d.clone()), json!({"time_boot_ms": 8, "target_system": 1, "target_component": 1, "coordinate_frame": 1,
        "type_mask": 0x0DF8, "x": 1.0, "y": 2.0, "z": -3.0, "vx": 0.0, "vy": 0.0, "vz": 0.0, "afx": 0.0, "afy": 0.0, "afz": 0.0, "yaw": 0.5, "yaw_rate": 0.0})));
    // The offboard vehicle's and the ground station's telemetry, as the bridge encodes it.
    let st = rig_state();
    let status = bridge::vehicle::Vehicle::new(
        1,
        1,
        bridge::vehicle::ThrustMap {
            min_thrust_n: 0.0,
            max_thrust_n: 27.2,
        },
        1_000_000_000,
    )
    .status();
    let armed = bridge::telemetry::VehicleStatus {
        armed: true,
        custom_mode: bridge::vehicle::FlightMode::Offboard.custom_mode(),
        system_status: MavState::MAV_STATE_ACTIVE,
        ..status
    };
    for s in [status, armed] {
        let m = bridge::telemetry::heartbeat(&s);
        if let MavMessage::HEARTBEAT(d) = &m {
            v.push((m.clone(), json!({"type": 2, "autopilot": 12, "base_mode": d.base_mode.bits(), "custom_mode": d.custom_mode,
                "system_status": d.system_status as u8, "mavlink_version": 3})));
        }
    }
    let link = LinkStats {
        frames_rx: 97,
        crc_errors: 3,
        ..Default::default()
    };
    let m = bridge::telemetry::sys_status(250, &link);
    if let MavMessage::SYS_STATUS(d) = &m {
        let bits = d.onboard_control_sensors_present.bits();
        v.push((m.clone(), json!({"onboard_control_sensors_present": bits, "onboard_control_sensors_enabled": bits,
            "onboard_control_sensors_health": bits, "load": 250, "voltage_battery": 65535, "current_battery": -1, "drop_rate_comm": 300,
            "errors_comm": 3, "errors_count1": 0, "errors_count2": 0, "errors_count3": 0, "errors_count4": 0, "battery_remaining": -1,
            "onboard_control_sensors_present_extended": 0, "onboard_control_sensors_enabled_extended": 0, "onboard_control_sensors_health_extended": 0})));
    }
    let m = bridge::telemetry::extended_sys_state(&st);
    v.push((m, json!({"vtol_state": 0, "landed_state": 2})));
    let o = bridge::config::GeodeticOrigin::default();
    let m = bridge::telemetry::home_position(&o, 1_234_567);
    if let MavMessage::HOME_POSITION(d) = &m {
        v.push((m.clone(), json!({"latitude": d.latitude, "longitude": d.longitude, "altitude": d.altitude, "x": 0.0, "y": 0.0, "z": 0.0,
            "q": [1.0, 0.0, 0.0, 0.0], "approach_x": 0.0, "approach_y": 0.0, "approach_z": 0.0, "time_usec": 1_234_567})));
    }
    let m = bridge::telemetry::attitude(&st);
    if let MavMessage::ATTITUDE(d) = &m {
        v.push((m.clone(), json!({"time_boot_ms": d.time_boot_ms, "roll": f(d.roll), "pitch": f(d.pitch), "yaw": f(d.yaw),
            "rollspeed": f(d.rollspeed), "pitchspeed": f(d.pitchspeed), "yawspeed": f(d.yawspeed)})));
    }
    let m = bridge::telemetry::attitude_quaternion(&st);
    if let MavMessage::ATTITUDE_QUATERNION(d) = &m {
        v.push((m.clone(), json!({"time_boot_ms": d.time_boot_ms, "q1": f(d.q1), "q2": f(d.q2), "q3": f(d.q3), "q4": f(d.q4),
            "rollspeed": f(d.rollspeed), "pitchspeed": f(d.pitchspeed), "yawspeed": f(d.yawspeed), "repr_offset_q": [0.0, 0.0, 0.0, 0.0]})));
    }
    let m = bridge::telemetry::local_position_ned(&st);
    if let MavMessage::LOCAL_POSITION_NED(d) = &m {
        v.push((
            m.clone(),
            json!({"time_boot_ms": d.time_boot_ms, "x": f(d.x), "y": f(d.y), "z": f(d.z),
            "vx": f(d.vx), "vy": f(d.vy), "vz": f(d.vz)}),
        ));
    }
    let m = bridge::telemetry::global_position_int(&st, &o);
    if let MavMessage::GLOBAL_POSITION_INT(d) = &m {
        v.push((
            m.clone(),
            json!({"time_boot_ms": d.time_boot_ms, "lat": d.lat, "lon": d.lon, "alt": d.alt,
            "relative_alt": d.relative_alt, "vx": d.vx, "vy": d.vy, "vz": d.vz, "hdg": d.hdg}),
        ));
    }
    // What an offboard client sends: COMMAND_INT, arming, MAVSDK's set_attitude type_mask (7).
    let d = COMMAND_INT_DATA {
        param1: 1.0,
        param2: 4.0,
        param3: 3.0,
        command: MavCmd::MAV_CMD_DO_SET_MODE,
        target_system: 1,
        target_component: 1,
        frame: MavFrame::MAV_FRAME_GLOBAL,
        ..Default::default()
    };
    v.push((MavMessage::COMMAND_INT(d.clone()), json!({"target_system": 1, "target_component": 1, "frame": 0, "command": 176,
        "current": 0, "autocontinue": 0, "param1": 1.0, "param2": 4.0, "param3": 3.0, "param4": 0.0, "x": 0, "y": 0, "z": 0.0})));
    let d = COMMAND_LONG_DATA {
        param1: 1.0,
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        target_system: 1,
        target_component: 1,
        ..Default::default()
    };
    v.push((MavMessage::COMMAND_LONG(d.clone()), json!({"target_system": 1, "target_component": 1, "command": 400, "confirmation": 0,
        "param1": 1.0, "param2": 0.0, "param3": 0.0, "param4": 0.0, "param5": 0.0, "param6": 0.0, "param7": 0.0})));
    let d = COMMAND_ACK_DATA {
        command: MavCmd::MAV_CMD_DO_SET_MODE,
        result: MavResult::MAV_RESULT_DENIED,
        progress: 0,
        result_param2: 0,
        target_system: 245,
        target_component: 190,
    };
    v.push((MavMessage::COMMAND_ACK(d.clone()), json!({"command": 176, "result": 2, "progress": 0, "result_param2": 0, "target_system": 245, "target_component": 190})));
    let d = SET_ATTITUDE_TARGET_DATA {
        time_boot_ms: 1000,
        q: [0.7, 0.1, -0.1, 0.7],
        body_roll_rate: 0.0,
        body_pitch_rate: 0.0,
        body_yaw_rate: 0.0,
        thrust: 0.36,
        target_system: 1,
        target_component: 1,
        type_mask: AttitudeTargetTypemask::from_bits_truncate(7),
        thrust_body: [0.0; 3],
    };
    v.push((MavMessage::SET_ATTITUDE_TARGET(d.clone()), json!({"time_boot_ms": 1000, "target_system": 1, "target_component": 1, "type_mask": 7,
        "q": d.q.iter().map(|x| f(*x)).collect::<Vec<_>>(), "body_roll_rate": 0.0, "body_pitch_rate": 0.0, "body_yaw_rate": 0.0, "thrust": f(0.36)})));
    // Mode px4-inner: our outer loop's setpoint as the bridge streams it to PX4 (rig level,
    // facing world x = east: PX4 yaw 90°; 12 N of [2, 22] N: thrust 0.5; yaw rate 0.5 rad/s
    // up: body_yaw_rate −0.5; type_mask 3, body roll/pitch rates ignored).
    let sp = rig::msg::AttitudeSetpoint {
        stamp: rig::msg::Stamp {
            seq: 3,
            publish_ns: 0,
            source_seq: 0,
            source_publish_ns: 0,
        },
        thrust_n: 12.0,
        attitude_wxyz: [1.0, 0.0, 0.0, 0.0],
        yaw_rate_rad_s: 0.5,
        reference_speed_m_s: 0.0,
        controller: 0,
        status: 0,
        compute_ns: 0,
    };
    // Thrust-linear motors with b = 1/4: T(0) = 2 N, T(1) = 22 N.
    let map = bridge::hil::CollectiveThrustMap {
        actuator: bridge::hil::ActuatorMap {
            law: bridge::config::ActuatorLaw::ThrustLinear,
            min_rotor_speed_rad_s: 2f64.sqrt(),
            max_rotor_speed_rad_s: 22f64.sqrt(),
        },
        thrust_coeff_n_s2: 0.25,
    };
    let (m, _) = bridge::px4_inner::attitude_target(&sp, &map, 1234, 1, 1).unwrap();
    let MavMessage::SET_ATTITUDE_TARGET(d) = &m else {
        panic!("not SET_ATTITUDE_TARGET")
    };
    let h = std::f32::consts::FRAC_1_SQRT_2;
    assert!(
        d.q.iter()
            .zip([h, 0.0, 0.0, h])
            .all(|(a, b)| (a - b).abs() < 1e-6),
        "{:?}",
        d.q
    );
    v.push((m.clone(), json!({"time_boot_ms": 1234, "target_system": 1, "target_component": 1, "type_mask": 3,
        "q": d.q.iter().map(|x| f(*x)).collect::<Vec<_>>(), "body_roll_rate": 0.0, "body_pitch_rate": 0.0, "body_yaw_rate": -0.5, "thrust": 0.5})));
    v
}

/// A rig state in flight (1 m east, 2 m north, 3 m up, climbing, banked and yawed).
fn rig_state() -> rig::msg::VehicleState {
    rig::msg::VehicleState {
        stamp: rig::msg::Stamp::unsourced(0, 0),
        sim_time_ns: 12_345_000_000,
        position_m: [1.0, 2.0, 3.0],
        velocity_m_s: [0.5, -0.25, 0.75],
        attitude_wxyz: bridge::frames::quat_to_wxyz(&UnitQuaternion::from_euler_angles(
            0.1, -0.2, 0.3,
        )),
        body_rates_rad_s: [0.1, -0.2, 0.3],
        rotor_speed_rad_s: [300.0; 4],
        applied_command_rad_s: [300.0; 4],
        applied_command_seq: 0,
        wind_force_n: [0.0; 3],
        sensed: rig::msg::Sensed::default(),
        flags: 0,
        reserved: 0,
    }
}

/// Signing for the codec check: key, link id, first timestamp.
type Signing = (SecretKey, u8, u64);

/// Every message of the corpus encoded here and by pymavlink (signed with `signing` if given):
/// same bytes, and each side decodes (and, signed, verifies) the other's frame.
fn codec_agrees_with_pymavlink(py: &str, signing: Option<Signing>) {
    let msgs = corpus();
    let mut enc = match &signing {
        Some((key, link_id, t0)) => {
            let mut e = Encoder::signed(1, 51, key.clone(), *link_id);
            e.set_clock(*t0); // a fixed clock: timestamps t0, t0 + 1, ...
            e
        }
        None => Encoder::new(1, 51),
    };
    let mut spec = Vec::new();
    for (seq, (m, fields)) in msgs.iter().enumerate() {
        let bytes = enc.encode(m);
        let mut entry = json!({"name": bridge::mavlink::Message::message_name(m), "fields": fields,
            "sysid": 1, "compid": 51, "seq": seq, "hex": hex(&bytes)});
        if let Some((key, link_id, t0)) = &signing {
            entry["sign"] =
                json!({"key": hex(key.bytes()), "link_id": link_id, "timestamp": t0 + seq as u64});
        }
        spec.push(entry);
    }
    let dir = e2e::scratch(&format!("bridge-codec-{}", signing.is_some()));
    let path = dir.join("spec.json");
    std::fs::File::create(&path)
        .unwrap()
        .write_all(serde_json::to_string(&spec).unwrap().as_bytes())
        .unwrap();
    let out = Command::new(py)
        .arg(script("codec.py"))
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "codec.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let back: Vec<Value> = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(back.len(), msgs.len());
    for ((m, _), (s, b)) in msgs.iter().zip(spec.iter().zip(back.iter())) {
        let name = s["name"].as_str().unwrap();
        // Rust → pymavlink: pymavlink decodes (signed: and verifies) our frame to the same
        // field values.
        assert_eq!(
            b["fields_ok"],
            json!(true),
            "{name}: pymavlink decoded different fields: {}",
            b["wrong"]
        );
        // Same bytes from both encoders (signed: the same signature).
        assert_eq!(b["hex"], s["hex"], "{name}: bytes differ");
        // pymavlink → Rust: our parser reads (signed: and verifies) pymavlink's frame back to
        // the same message.
        let bytes = unhex(b["hex"].as_str().unwrap());
        let (mut p, mut st) = match &signing {
            Some((key, _, t0)) => {
                let mut p = FrameParser::signed(key.clone());
                p.set_clock(*t0);
                (p, LinkStats::default())
            }
            None => (FrameParser::new(), LinkStats::default()),
        };
        p.push(&bytes, &mut st);
        let r = p
            .next(&mut st)
            .unwrap_or_else(|| panic!("{name}: not parsed: {st:?}"));
        assert_eq!(&r.msg, m, "{name}");
        assert_eq!(st.errors(), 0);
        assert_eq!(st.signed_frames, u64::from(signing.is_some()));
    }
}

#[test]
fn bytes_agree_with_pymavlink_both_ways() {
    let py = python();
    codec_agrees_with_pymavlink(&py, None);
}

#[test]
fn signed_bytes_agree_with_pymavlink_both_ways() {
    let py = python();
    let key = SecretKey::new(std::array::from_fn(|i| (i as u8).wrapping_mul(37) ^ 0xA5));
    // 2026-12-18 in 10 µs units since 2015, as pymavlink's setup_signing would start
    codec_agrees_with_pymavlink(&py, Some((key, 7, 37_899_936_000_000)));
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

// ---------------------------------------------------------------- (b), (c) PX4 peer

/// Must match `truth()` in tests/py/px4_peer.py.
fn truth_at(t_us: u64) -> Truth {
    let t = t_us as f64 * 1e-6;
    let q = UnitQuaternion::from_euler_angles(0.2, -0.1, 0.3 + 0.5 * t);
    Truth {
        time_us: t_us,
        position_m: [1.0 + 0.5 * t, -2.0 + 0.25 * t, 3.0 + 0.1 * t],
        velocity_m_s: [0.5, 0.25, 0.1],
        accel_m_s2: [0.0; 3],
        attitude_wxyz: bridge::frames::quat_to_wxyz(&q),
        body_rates_rad_s: [0.1, 0.2, 0.3],
    }
}

/// Must match `controls_for()` in tests/py/px4_peer.py.
fn controls_at(t_us: u64) -> [f32; 4] {
    let k = t_us / 4000;
    [(0.1 + 0.001 * (k % 100) as f64) as f32, 0.2, 0.3, 0.4]
}

const QUIET: &str = r#"
mode = "px4-sim"
[sim]
actuator_timeout_ms = 1000
"#;

fn map() -> ActuatorMap {
    ActuatorMap {
        law: ActuatorLaw::ThrustLinear,
        min_rotor_speed_rad_s: 0.0,
        max_rotor_speed_rad_s: 500.0,
    }
}

fn start_peer(py: &str, steps: usize, bad: bool) -> (SimLink, Reap) {
    let mut cfg = BridgeConfig::from_toml_str(QUIET).unwrap();
    // noise-free, so the peer can check each value against the truth it was sent
    cfg.sensors = bridge::config::SensorConfig::noise_free();
    let mut sim = SimLink::with_transport(
        &cfg,
        &Transport::TcpServer {
            bind: "127.0.0.1:0".into(),
        },
        9.8,
        map(),
    )
    .unwrap();
    let port = sim.local_addr().unwrap().port();
    let mut cmd = Command::new(py);
    cmd.arg(script("px4_peer.py"))
        .arg(port.to_string())
        .arg(steps.to_string());
    if bad {
        cmd.arg("--bad");
    }
    let child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    assert!(
        sim.wait_connected(Duration::from_secs(20)),
        "peer did not connect"
    );
    (sim, Reap(Some(child)))
}

fn finish(mut reap: Reap) -> (bool, Value, String) {
    let child = reap.0.take().unwrap();
    let out = child.wait_with_output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let v: Value = serde_json::from_str(text.lines().last().unwrap_or("{}")).unwrap_or(json!({}));
    (
        out.status.success(),
        v,
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

#[test]
fn px4_peer_lockstep_frames_units_and_order() {
    let py = python();
    let steps = 2000;
    let (mut sim, reap) = start_peer(&py, steps, false);
    let m = map();
    let mut aligned = 0;
    let started = Instant::now();
    for k in 0..steps as u64 {
        let t_us = k * 4000;
        let was_answering = sim.px4_answering();
        let out = sim.step(&truth_at(t_us));
        assert!(out.sensor_sent, "step {k}");
        if was_answering {
            // Strict ping-pong: this step's answer is the one for this step's sensor.
            assert!(out.fresh && !out.timed_out, "step {k}: {out:?}");
            let a = *sim.last_actuators().unwrap();
            assert_eq!(a.time_us, t_us);
            let u = controls_at(t_us);
            let want = [
                m.speed(u[2].into()),
                m.speed(u[1].into()),
                m.speed(u[3].into()),
                m.speed(u[0].into()),
            ];
            for i in 0..4 {
                assert!(
                    (a.rotor_speed_rad_s[i] - want[i]).abs() < 1e-9,
                    "rotor {}",
                    i + 1
                );
            }
            aligned += 1;
        }
    }
    let secs = started.elapsed().as_secs_f64();
    let (ok, summary, err) = finish(reap);
    assert!(ok, "peer checks failed: {summary} {err}");
    assert!(aligned >= steps - 5, "only {aligned} lockstep steps");
    assert_eq!(summary["counts"]["HIL_SENSOR"], json!(steps));
    // 250 Hz IMU, 125 Hz mag, 50 Hz baro, 5 Hz GPS, 50 Hz truth over 8 s.
    assert_eq!(summary["groups"]["mag"], json!(steps / 2));
    assert_eq!(summary["groups"]["baro"], json!(steps / 5));
    assert_eq!(summary["counts"]["HIL_GPS"], json!(steps / 50));
    assert_eq!(summary["counts"]["HIL_STATE_QUATERNION"], json!(steps / 5));
    assert_eq!(sim.stats().errors(), 0, "{:?}", sim.stats());
    eprintln!(
        "lockstep with pymavlink peer: {steps} steps in {secs:.3} s = {:.0} steps/s (stale answers skipped: {})",
        steps as f64 / secs,
        sim.stale_answers
    );
}

#[test]
fn px4_peer_bad_input_is_counted_and_link_recovers() {
    let py = python();
    let steps = 60;
    let (mut sim, reap) = start_peer(&py, steps, true);
    let mut k = 0u64;
    let deadline = Instant::now() + Duration::from_secs(30);
    // Run until the peer has answered everything it will (it exits after `steps` answers).
    while sim.actuator_msgs < steps as u64 && Instant::now() < deadline {
        sim.step(&truth_at(k * 4000));
        k += 1;
    }
    let (ok, summary, err) = finish(reap);
    assert!(ok, "peer failed: {summary} {err}");
    let s = sim.stats().clone();
    eprintln!("bad-input link stats: {s:?}");
    assert!(s.garbage_bytes > 0, "garbage not counted");
    assert!(
        s.crc_errors >= 2,
        "bad CRC + truncated frame: {}",
        s.crc_errors
    );
    assert_eq!(s.unknown_ids, 1);
    assert_eq!(s.invalid_values, 1, "NaN controls");
    assert!(s.disconnects >= 1 && s.connects >= 2, "reconnect: {s:?}");
    assert!(s.timeouts >= 1, "the dropped step timed out");
    assert_eq!(sim.actuator_msgs, steps as u64, "every good answer used");
}

// ---------------------------------------------------------------- (d) offboard client, bad input

#[test]
fn offboard_client_bad_input_is_counted_and_answered() {
    let py = python();
    let listen = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let cfg =
        BridgeConfig::from_toml_str("mode = \"offboard\"\n[offboard]\nheartbeat_rate_hz = 10.0")
            .unwrap();
    let mut link = bridge::offboard::OffboardLink::with_transport(
        &cfg,
        &Transport::Udp {
            bind: "127.0.0.1:0".into(),
            peer: Some(format!("127.0.0.1:{listen}")),
            senders: bridge::config::Senders::Pinned,
        },
        bridge::vehicle::ThrustMap {
            min_thrust_n: 0.0,
            max_thrust_n: 27.2,
        },
    )
    .unwrap();
    let port = link.local_addr().unwrap().port();
    let child = Command::new(&py)
        .arg(script("offboard_bad_peer.py"))
        .arg(listen.to_string())
        .arg(port.to_string())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut reap = Reap(Some(child));
    let deadline = Instant::now() + Duration::from_secs(40);
    let mut st = rig_state();
    st.sim_time_ns = 0;
    // Cycle the vehicle as the bridge does (telemetry on simulated time, 20 ms per cycle).
    while reap.0.as_mut().unwrap().try_wait().unwrap().is_none() {
        assert!(Instant::now() < deadline, "peer did not finish");
        st.sim_time_ns += 20_000_000;
        let _ = link.cycle(&st, 0, 0);
        link.poll(Duration::from_millis(20));
    }
    let (ok, v, err) = finish(reap);
    assert!(ok, "peer failed: {v} {err}");
    // Answers: DENIED (OFFBOARD before a valid setpoint), ACCEPTED (arm), ACCEPTED (OFFBOARD),
    // UNSUPPORTED (REQUEST_MESSAGE), ACCEPTED (HOLD over MAVLink 1); none for system 9.
    assert_eq!(
        v["acks"],
        json!([[176, 2], [400, 0], [176, 0], [512, 3], [176, 0]]),
        "{v}"
    );
    // The last HEARTBEAT: armed with a custom mode (129), AUTO.LOITER, quadrotor, PX4.
    let hb = v["heartbeats"].as_array().unwrap();
    assert_eq!(
        hb.last().unwrap(),
        &json!([129, (4 << 16) | (3 << 24), 2, 12]),
        "{v}"
    );
    assert_eq!(
        hb[0],
        json!([1, 1 << 16, 2, 12]),
        "first: disarmed, MANUAL: {v}"
    );
    let s = link.stats();
    eprintln!(
        "offboard bad-input link stats: {s:?}\nvehicle: {:?}",
        link.vehicle.counters
    );
    assert!(s.garbage_bytes > 0, "garbage not counted");
    assert!(s.crc_errors >= 1, "bad CRC");
    assert_eq!(s.unknown_ids, 1);
    assert!(s.truncated_frames >= 1, "truncated frame");
    assert_eq!(s.invalid_values, 3, "NaN q, zero q, infinite thrust");
    assert_eq!(s.clamped_values, 1, "thrust 1.5");
    assert_eq!(s.v1_frames, 1);
    let c = &link.vehicle.counters;
    assert_eq!((c.invalid_targets, c.unsupported_targets), (3, 1));
    assert_eq!((c.not_for_us, c.arms, c.attitude_targets), (1, 1, 1));
    assert_eq!(link.vehicle.target().unwrap().thrust_normalised, 1.0);
}

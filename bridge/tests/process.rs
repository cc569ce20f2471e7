//! End to end: the `bridge` binary in mode `px4-sim`, lockstep, on a real iceoryx2 run (this
//! test creates the services like the supervisor and plays the plant), with the pymavlink PX4
//! peer on the simulator link. Without pymavlink ([`e2e::python_peer`]) the
//! test fails, saying how to get it.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use nalgebra::UnitQuaternion;
use rig::config::Mode;
use rig::exec::now_ns;
use rig::ipc::{Inbox, Outbox, create_services, names, node, unique_prefix};
use rig::msg::{
    MotorCommand, NO_SEQ, ProcessKind, ProcessStatus, RunControl, Stamp, VehicleState, command,
    phase, state_flags,
};

fn state(k: u64, flags: u32) -> VehicleState {
    // Same truth as tests/py/px4_peer.py.
    let t = k as f64 * 1e-3;
    let q = UnitQuaternion::from_euler_angles(0.2, -0.1, 0.3 + 0.5 * t);
    let c = q.quaternion().coords;
    VehicleState {
        stamp: Stamp {
            seq: k,
            publish_ns: now_ns(),
            source_seq: k,
            source_publish_ns: 0,
        },
        sim_time_ns: k * 1_000_000,
        position_m: [1.0 + 0.5 * t, -2.0 + 0.25 * t, 3.0 + 0.1 * t],
        velocity_m_s: [0.5, 0.25, 0.1],
        attitude_wxyz: [c[3], c[0], c[1], c[2]],
        body_rates_rad_s: [0.1, 0.2, 0.3],
        rotor_speed_rad_s: [0.0; 4],
        applied_command_rad_s: [0.0; 4],
        applied_command_seq: NO_SEQ,
        wind_force_n: [0.0; 3],
        sensed: rig::msg::Sensed::default(),
        flags,
        reserved: 0,
    }
}

/// `[bridge.sensors]` without noise, so the peer can check each value against the truth it
/// was sent.
fn quiet_sensors() -> String {
    let mut sensors = toml::Table::new();
    sensors.insert(
        "sensors".into(),
        toml::Value::try_from(bridge::config::SensorConfig::noise_free()).unwrap(),
    );
    let mut doc = toml::Table::new();
    doc.insert("bridge".into(), toml::Value::Table(sensors));
    toml::to_string(&doc).unwrap()
}

#[test]
fn bridge_process_px4_sim_lockstep() {
    let py = e2e::python_peer("pymavlink");
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let run_dir = e2e::scratch("bridge-px4-sim");
    let mut text = std::fs::read_to_string(root.join("../configs/helix-calm.toml")).unwrap();
    text.push_str(&format!(
        "\n[bridge]\nmode = \"px4-sim\"\n[bridge.sim]\nlink = {{ kind = \"tcp-server\", bind = \"127.0.0.1:{port}\" }}\nactuator_timeout_ms = 2000\n{}",
        quiet_sensors()
    ));
    let scenario = run_dir.join("scenario.toml");
    std::fs::write(&scenario, text).unwrap();

    let prefix = unique_prefix();
    let n = node(&prefix, "test-supervisor").unwrap();
    let _services = create_services(&n, Mode::Lockstep).unwrap();
    let states =
        Outbox::<VehicleState>::open(&n, names::STATE, Some(names::WAKE_INNER_STATE), true)
            .unwrap();
    let commands =
        Inbox::<MotorCommand>::open(&n, names::MOTOR, Some(names::WAKE_PLANT_COMMAND), 256)
            .unwrap();
    let control = Outbox::<RunControl>::open(&n, names::CONTROL, None, false).unwrap();
    let status = Inbox::<ProcessStatus>::open(&n, names::STATUS, None, 256).unwrap();

    let mut bridge = Command::new(env!("CARGO_BIN_EXE_bridge"))
        .args([
            "--config",
            scenario.to_str().unwrap(),
            "--run-dir",
            run_dir.to_str().unwrap(),
        ])
        .args(["--iox-prefix", &prefix, "--mode", "lockstep"])
        .spawn()
        .unwrap();
    let steps = 250; // PX4 answers (one per 4 ms of sim time)
    let peer = Command::new(&py)
        .arg(root.join("tests/py/px4_peer.py"))
        .args([port.to_string(), steps.to_string()])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();

    // READY, then START.
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut ready = false;
    while !ready && Instant::now() < deadline {
        status
            .drain(|s, _| {
                ready |= s.process == ProcessKind::Bridge as u32 && s.phase == phase::READY
            })
            .unwrap();
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(ready, "bridge never became ready");
    control
        .publish(RunControl {
            command: command::START,
            reserved: 0,
            epoch_ns: now_ns(),
        })
        .unwrap();

    // Play the plant: states on inner ticks (every 2nd 1 kHz step), wait for each answer.
    let started = Instant::now();
    let ticks = steps as u64 * 4; // 1 ms steps covering `steps` sensor periods
    for k in (0..ticks).step_by(2) {
        states.publish(state(k, 0)).unwrap();
        states.wake().unwrap();
        let until = Instant::now() + Duration::from_secs(5);
        let mut got = None;
        while got.is_none() && Instant::now() < until {
            commands.wait(Duration::from_millis(20)).unwrap();
            commands
                .drain(|c, _| {
                    if c.stamp.source_seq == k {
                        got = Some(*c)
                    }
                })
                .unwrap();
        }
        let c = got.unwrap_or_else(|| panic!("no motor command for state {k}"));
        assert!(c.rotor_speed_rad_s.iter().all(|w| w.is_finite()));
    }
    let secs = started.elapsed().as_secs_f64();
    states
        .publish(state(ticks, state_flags::END_OF_RUN))
        .unwrap();
    states.wake().unwrap();
    std::thread::sleep(Duration::from_millis(200));
    control
        .publish(RunControl {
            command: command::STOP,
            reserved: 0,
            epoch_ns: 0,
        })
        .unwrap();
    let rc = bridge.wait().unwrap();
    let out = peer.wait_with_output().unwrap();
    assert!(rc.success(), "bridge exit {rc:?}");
    assert!(
        out.status.success(),
        "peer: {}",
        String::from_utf8_lossy(&out.stdout)
    );
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("link-stats.json")).unwrap())
            .unwrap();
    eprintln!(
        "e2e: {} inner ticks in {secs:.2} s; link-stats {stats}",
        ticks / 2
    );
    assert!(stats["sim"]["lockstep_steps"].as_u64().unwrap() >= steps as u64 - 3);
    assert_eq!(stats["sim"]["errors"], serde_json::json!(0));
}

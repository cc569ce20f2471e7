//! End to end through the MAVLink bridge in mode `offboard`: a real MAVSDK client
//! (`tests/py/offboard_peer.py`, MAVSDK's gRPC API with the `mavsdk_server` the `mavsdk-grpc`
//! wheel ships) connects to the rig as to a PX4 vehicle, arms, starts OFFBOARD and flies
//! attitude setpoints that our inner loop executes on the real plant in realtime: climb to
//! 1.5 m, a roll step, a pitch step, a position target flown by our outer-loop controller,
//! HOLD (offboard stopped: the inner loop's failsafe), OFFBOARD again, descend, land, disarm. Checked here from the run's own
//! records (trajectory.csv, link-stats.json) and from a ground-station socket of the test.
//!
//! Needs `mavsdk-grpc` ([`e2e::python_peer`], from `.ci/requirements.txt`): without it the test
//! fails, saying how to get it.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::net::{TcpListener, UdpSocket};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use e2e::{
    f, free_udp_port, i, python_peer, repo_root, rig, run_scenario, s, scenario, scratch, summary,
};

fn udp_link(bind: &str, peer: &str) -> Option<toml::Value> {
    let mut t = toml::Table::new();
    t.insert("kind".into(), toml::Value::String("udp".into()));
    t.insert("bind".into(), toml::Value::String(bind.into()));
    t.insert("peer".into(), toml::Value::String(peer.into()));
    Some(toml::Value::Table(t))
}

/// trajectory.csv as (header, rows).
fn trajectory(run: &std::path::Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let csv = std::fs::read_to_string(run.join("trajectory.csv")).unwrap();
    let mut lines = csv.lines();
    let header = lines
        .next()
        .unwrap()
        .split(',')
        .map(str::to_owned)
        .collect();
    let rows = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    (header, rows)
}

/// Rows where the setpoint column `sp` holds `value` (± 0.01 rad), as (first, last) indices of
/// the longest such run.
fn segment(rows: &[Vec<f64>], sp: usize, value: f64) -> Option<(usize, usize)> {
    let mut best: Option<(usize, usize)> = None;
    let mut start = None;
    for (k, r) in rows.iter().enumerate() {
        let on = (r[sp] - value).abs() < 0.01;
        match (on, start) {
            (true, None) => start = Some(k),
            (false, Some(s0)) => {
                if best.is_none_or(|(a, b)| k - 1 - s0 > b - a) {
                    best = Some((s0, k - 1));
                }
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s0) = start
        && best.is_none_or(|(a, b)| rows.len() - 1 - s0 > b - a)
    {
        best = Some((s0, rows.len() - 1));
    }
    best
}

#[test]
fn mavsdk_flies_attitude_setpoints_through_the_bridge() {
    let py = python_peer("mavsdk_grpc");
    // Distinct ports per test: the vehicle's socket, MAVSDK's, the ground station's, gRPC.
    let (vehicle_port, client_port) = (free_udp_port(), free_udp_port());
    let gcs = UdpSocket::bind("127.0.0.1:0").unwrap();
    gcs.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let gcs_port = gcs.local_addr().unwrap().port();
    let grpc_port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let text = scenario(
        "offboard-mavsdk.toml",
        &[
            ("run.duration_s", f(40.0)),
            (
                "bridge.offboard.link",
                udp_link(
                    &format!("127.0.0.1:{vehicle_port}"),
                    &format!("127.0.0.1:{client_port}"),
                ),
            ),
            (
                "bridge.telemetry.link",
                udp_link("127.0.0.1:0", &format!("127.0.0.1:{gcs_port}")),
            ),
            ("bridge.offboard.connect_timeout_ms", i(60_000)),
        ],
    );
    // The ground station: count HEARTBEAT (id 0) and ATTITUDE (id 30) MAVLink 2 frames.
    let stop = Arc::new(AtomicBool::new(false));
    let gcs_thread = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let (mut heartbeats, mut attitudes) = (0u64, 0u64);
            let mut buf = [0u8; 2048];
            while !stop.load(Ordering::Relaxed) {
                if let Ok(n) = gcs.recv(&mut buf)
                    && n >= 12
                    && buf[0] == 0xFD
                {
                    let id =
                        u32::from(buf[7]) | (u32::from(buf[8]) << 8) | (u32::from(buf[9]) << 16);
                    heartbeats += u64::from(id == 0);
                    attitudes += u64::from(id == 30);
                }
            }
            (heartbeats, attitudes)
        })
    };
    let dir = scratch("bridge-offboard");
    let peer = Command::new(&py)
        .arg(repo_root().join("tests/py/offboard_peer.py"))
        .arg(client_port.to_string())
        .arg(grpc_port.to_string())
        // `mavsdk_server` keeps its component metadata in a folder of the temporary
        // directory and leaves it there: in the test's folder, it goes with it
        .env("TMPDIR", &*dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (r, run) = run_scenario(&dir, "offboard", &text, &[], Duration::from_secs(240));
    let peer_out = peer.wait_with_output().unwrap();
    stop.store(true, Ordering::Relaxed);
    let (heartbeats, attitudes) = gcs_thread.join().unwrap();
    let peer_stdout = String::from_utf8_lossy(&peer_out.stdout).to_string();
    let peer_stderr = String::from_utf8_lossy(&peer_out.stderr).to_string();
    assert!(
        r.output.status.success(),
        "rig failed:\n{}\npeer:\n{peer_stderr}",
        r.stderr()
    );
    // MAVSDK: every step succeeded (arm ACCEPTED, offboard start ACCEPTED, OFFBOARD and armed
    // seen in the HEARTBEAT, attitude seen in ATTITUDE, landed seen in EXTENDED_SYS_STATE,
    // disarm ACCEPTED).
    let result: serde_json::Value =
        serde_json::from_str(peer_stdout.lines().last().unwrap_or("{}")).unwrap_or_default();
    assert!(
        peer_out.status.success() && result["ok"] == true,
        "MAVSDK peer failed: {result}\n{peer_stderr}"
    );
    let steps: Vec<&str> = result["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    for want in [
        "connected",
        "arm",
        "offboard_start",
        "offboard_active",
        "climbed",
        "roll_step",
        "pitch_step",
        "position_hold",
        "offboard_stop",
        "hold",
        "offboard_restart",
        "landed",
        "disarm",
        "disarmed_reported",
    ] {
        assert!(steps.contains(&want), "step {want} missing: {result}");
    }

    let sum = summary(&run);
    assert_eq!(sum["mode"], "realtime");
    assert_eq!(
        sum["controllers"]["outer"],
        "mavlink offboard client (bridge)"
    );
    assert_ne!(sum["controllers"]["inner"], "px4 (bridge)");

    // The plant flew what MAVSDK commanded, through our inner loop.
    let (h, rows) = trajectory(&run);
    let col = |n: &str| h.iter().position(|c| c == n).unwrap();
    let (z, roll, pitch) = (col("z_m"), col("roll_rad"), col("pitch_rad"));
    let (sp_roll, sp_pitch, sp_thrust) =
        (col("sp_roll_rad"), col("sp_pitch_rad"), col("sp_thrust_n"));
    assert!(rows[0][z].abs() < 0.02, "starts on the ground");
    let z_max = rows.iter().map(|r| r[z]).fold(f64::MIN, f64::max);
    assert!((1.3..2.5).contains(&z_max), "climbed to {z_max} m");
    // MAVSDK roll +10° (NED/FRD) is +10° about the rig's forward axis; pitch +8° (nose up) is
    // −8° about the rig's left axis.
    for (name, sp, actual, value) in [
        ("roll", sp_roll, roll, 10f64.to_radians()),
        ("pitch", sp_pitch, pitch, -8f64.to_radians()),
    ] {
        let (a, b) = segment(&rows, sp, value)
            .unwrap_or_else(|| panic!("no {name} setpoint of {value} rad recorded"));
        assert!(b - a > 2000, "{name} step held only {} plant steps", b - a);
        // After 0.5 s of settling the attitude is within 1.5° of the command, on average within
        // 0.5°.
        let settled = &rows[a + 500..=b];
        let worst = settled
            .iter()
            .map(|r| (r[actual] - r[sp]).abs())
            .fold(0.0, f64::max);
        let mean = settled.iter().map(|r| r[actual] - r[sp]).sum::<f64>() / settled.len() as f64;
        assert!(
            worst < 1.5f64.to_radians() && mean.abs() < 0.5f64.to_radians(),
            "{name}: worst error {worst} rad, mean {mean} rad"
        );
        // It held its altitude meanwhile (the client's own altitude loop, through our thrust).
        assert!(
            settled.iter().all(|r| (r[z] - 1.5).abs() < 0.3),
            "{name}: altitude left 1.5 ± 0.3 m"
        );
    }
    // The position target (NED from MAVSDK) was held: 2 s within 0.15 m of it, in ENU.
    let step = result["steps"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "position_hold")
        .unwrap();
    let g = &step["goal_ned_m"];
    let goal_enu = [
        g[1].as_f64().unwrap(),
        g[0].as_f64().unwrap(),
        -g[2].as_f64().unwrap(),
    ];
    let (x, y) = (col("x_m"), col("y_m"));
    let near: Vec<bool> = rows
        .iter()
        .map(|r| {
            ((r[x] - goal_enu[0]).powi(2)
                + (r[y] - goal_enu[1]).powi(2)
                + (r[z] - goal_enu[2]).powi(2))
            .sqrt()
                < 0.15
        })
        .collect();
    let longest = near.split(|n| !n).map(<[bool]>::len).max().unwrap_or(0);
    assert!(
        longest >= 2000,
        "held the position target for only {longest} plant steps: {step}"
    );
    // Landed and disarmed: back on the ground, idle setpoint (minimum thrust) at the end.
    let last = rows.last().unwrap();
    assert!(last[z].abs() < 0.05, "ended at z = {} m", last[z]);
    assert!(
        last[sp_thrust].abs() < 1e-9,
        "idle thrust {}",
        last[sp_thrust]
    );

    // The bridge's own account.
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("link-stats.json")).unwrap())
            .unwrap();
    let o = &stats["offboard"];
    assert_eq!(o["errors"], 0, "{stats}");
    assert_eq!(o["vehicle"]["arms"], 1, "{stats}");
    assert_eq!(o["vehicle"]["disarms"], 1, "{stats}");
    assert_eq!(o["vehicle"]["invalid_targets"], 0, "{stats}");
    assert!(
        o["vehicle"]["attitude_targets"].as_u64().unwrap() > 200,
        "{stats}"
    );
    assert!(o["target_cycles"].as_u64().unwrap() > 500, "{stats}");
    assert!(o["position_cycles"].as_u64().unwrap() > 200, "{stats}");
    // HOLD after offboard.stop(): the bridge published nothing for 1.5 s and the inner loop's
    // stale-setpoint failsafe flew (500 Hz, after its 100 ms timeout).
    assert!(o["hold_cycles"].as_u64().unwrap() >= 60, "{stats}");
    assert!(
        sum["timing"]["inner-loop"]["failsafe_cycles"]
            .as_u64()
            .unwrap()
            >= 500,
        "{}",
        sum["timing"]["inner-loop"]
    );
    assert_eq!(
        o["vehicle"]["mode_changes"], 3,
        "OFFBOARD, HOLD, OFFBOARD: {stats}"
    );
    assert!(
        o["vehicle"]["position_targets"].as_u64().unwrap() > 100,
        "{stats}"
    );
    assert!(o["latency"]["state_to_send_us"]["count"].as_u64().unwrap() > 1000);
    let t = &stats["telemetry"];
    assert_eq!(t["errors"], 0, "{stats}");
    assert!(t["link"]["frames_tx"].as_u64().unwrap() > 100, "{stats}");
    // The ground station heard the vehicle.
    assert!(
        heartbeats >= 10 && attitudes >= 100,
        "GCS got {heartbeats} heartbeats, {attitudes} attitudes"
    );
    eprintln!(
        "offboard: MAVSDK steps {steps:?}; bridge output latency (state published -> datagram sent) p50 {} us, p99 {} us; telemetry link p50 {} us, p99 {} us",
        o["latency"]["state_to_send_us"]["p50"],
        o["latency"]["state_to_send_us"]["p99"],
        t["latency"]["state_to_send_us"]["p50"],
        t["latency"]["state_to_send_us"]["p99"],
    );
}

#[test]
fn offboard_mode_refuses_lockstep_naming_the_key() {
    let dir = scratch("bridge-offboard-lockstep");
    // In the file: `rig check` names run.mode.
    let text = scenario("offboard-mavsdk.toml", &[("run.mode", s("lockstep"))]);
    let file = dir.join("lockstep.toml");
    std::fs::write(&file, &text).unwrap();
    let r = rig(&["check", file.to_str().unwrap()], Duration::from_secs(30));
    assert!(!r.output.status.success());
    let err = r.stderr();
    assert!(
        err.contains("run.mode") && err.contains("realtime") && err.contains("offboard"),
        "{err}"
    );
    // On the command line: `--mode lockstep` is refused before anything starts.
    let ok = scenario("offboard-mavsdk.toml", &[]);
    let (r, run) = run_scenario(
        &dir,
        "cli",
        &ok,
        &["--mode", "lockstep"],
        Duration::from_secs(30),
    );
    assert!(!r.output.status.success());
    assert!(r.stderr().contains("--mode lockstep"), "{}", r.stderr());
    assert!(!run.join("trajectory.csv").exists(), "nothing ran");
}

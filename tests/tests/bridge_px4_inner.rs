//! End to end through the MAVLink bridge in mode `px4-inner`: a pymavlink stand-in for PX4
//! (`tests/py/px4_inner_peer.py`) answers the simulator link in lockstep and plays the vehicle on
//! the offboard link; the bridge streams our outer loop's attitude setpoints to it, arms it and
//! switches it to OFFBOARD; the stand-in's attitude controller flies the plant so that our PD
//! outer loop takes the vehicle from the ground to a 1.5 m hover and holds it, over TCP and over
//! USB serial (a pseudo-terminal). Needs
//! pymavlink ([`e2e::python_peer`]): without it the test fails, saying how to get it.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::net::TcpListener;
use std::process::{Command, Stdio};
use std::time::Duration;

use e2e::{
    f, free_udp_port, num, python_peer, repo_root, run_scenario, s, scenario, scratch, summary,
};

fn hover_point() -> Option<toml::Value> {
    Some(toml::Value::Array(
        [0.0, 0.0, 1.5].map(toml::Value::Float).to_vec(),
    ))
}

/// How the stand-in's simulator link is carried.
#[derive(Clone, Copy)]
enum SimLink {
    /// TCP on the loopback, as PX4 SITL's simulator_mavlink.
    Tcp,
    /// USB serial: the stand-in behind a pseudo-terminal at 921 600 baud (PX4's
    /// `SER_TEL*_BAUD` for a companion; a CDC ACM port ignores it).
    Serial,
}

/// One lockstep px4-inner run of `duration_s` with the stand-in (told to leave OFFBOARD at
/// `kick_s`, if given) on `sim_link`. Returns the stand-in's summary, the link statistics
/// and the worst vertical and horizontal hover errors over the last 3 s.
fn fly(
    python: &str,
    name: &str,
    duration_s: f64,
    kick_s: Option<f64>,
    sim_link: SimLink,
) -> (serde_json::Value, serde_json::Value, (f64, f64)) {
    let dir = scratch(&format!("bridge-{name}"));
    let (link, peer_end) = match sim_link {
        SimLink::Tcp => {
            let port = TcpListener::bind("127.0.0.1:0")
                .unwrap()
                .local_addr()
                .unwrap()
                .port();
            (
                format!("{{ kind = \"tcp-server\", bind = \"127.0.0.1:{port}\" }}"),
                port.to_string(),
            )
        }
        SimLink::Serial => {
            let device = dir.join("ttyPX4").display().to_string();
            (
                format!("{{ kind = \"serial\", device = {device:?}, baud = 921600 }}"),
                format!("pty:{device}"),
            )
        }
    };
    let (bridge_port, px4_port) = (free_udp_port(), free_udp_port());
    let mut text = scenario(
        "helix-calm.toml",
        &[
            ("run.duration_s", f(duration_s)),
            ("run.mode", s("lockstep")),
            ("bridge.mode", s("px4-inner")),
            ("outer.controller", s("pd")),
            ("reference.kind", s("hover")),
            ("reference.position_m", hover_point()),
            ("reference.yaw_rad", f(0.0)),
            ("reference.radius_m", None),
            ("reference.angular_rate_rad_s", None),
            ("reference.climb_rate_m_s", None),
            ("reference.start_height_m", None),
        ],
    );
    text.push_str(&format!(
        "\n[bridge.sim]\nlockstep = true\nlink = {link}\n\
         [bridge.offboard]\nlink = {{ kind = \"udp\", bind = \"127.0.0.1:{bridge_port}\", peer = \"127.0.0.1:{px4_port}\" }}\n"
    ));
    let peer = Command::new(python)
        .arg(repo_root().join("tests/py/px4_inner_peer.py"))
        .arg(peer_end)
        .args([px4_port, bridge_port].map(|p| p.to_string()))
        .args(kick_s.map(|k| k.to_string()))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (r, run) = run_scenario(&dir, name, &text, &[], Duration::from_secs(240));
    let peer_out = peer.wait_with_output().unwrap();
    assert!(r.output.status.success(), "rig failed:\n{}", r.stderr());
    assert!(
        peer_out.status.success(),
        "peer failed:\n{}",
        String::from_utf8_lossy(&peer_out.stderr)
    );
    let sum = summary(&run);
    assert_eq!(
        sum["controllers"]["inner"], "px4 (bridge)",
        "{}",
        sum["controllers"]
    );
    assert_eq!(sum["controllers"]["outer"], "pd", "{}", sum["controllers"]);
    assert_eq!(num(&sum, "/duration_s"), duration_s);

    let p: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&peer_out.stdout).trim()).unwrap();
    println!("stand-in: {p}");
    let csv = std::fs::read_to_string(run.join("trajectory.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = |n: &str| header.iter().position(|h| *h == n).unwrap();
    let (t, x, y, z) = (col("t_s"), col("x_m"), col("y_m"), col("z_m"));
    let mut worst = (0.0f64, 0.0f64);
    let mut rows = 0;
    for line in csv.lines().skip(1) {
        let v: Vec<f64> = line.split(',').map(|c| c.parse().unwrap()).collect();
        if v[t] < duration_s - 3.0 {
            continue;
        }
        rows += 1;
        worst.0 = worst.0.max((v[z] - 1.5).abs());
        worst.1 = worst.1.max(v[x].hypot(v[y]));
    }
    println!(
        "hover over the last 3 s: max |z - 1.5| = {:.2e} m, max horizontal = {:.2e} m",
        worst.0, worst.1
    );
    assert!(rows > 1000, "{rows} rows in the last 3 s");
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("link-stats.json")).unwrap())
            .unwrap();
    println!("link-stats: {stats}");
    (p, stats, worst)
}

#[test]
fn px4_as_the_inner_loop_flies_our_outer_loops_setpoints() {
    let python = python_peer("pymavlink");
    let duration_s = 10.0;
    let (p, stats, worst) = fly(&python, "px4inner", duration_s, None, SimLink::Tcp);
    // Lockstep: every IMU sample (250 Hz) answered.
    assert!(p["answered"].as_u64().unwrap() >= 2450, "{p}");
    // A setpoint stream (50 Hz for the configured 1 s) before it was asked to arm.
    assert!(
        p["setpoints_before_arm_request"].as_u64().unwrap() >= 45,
        "{p}"
    );
    assert_eq!(p["bad_setpoints"], 0, "{p}");
    // Arm (400) and OFFBOARD (176) accepted (result 0), nothing denied; armed in OFFBOARD.
    assert!(p["acks"]["400:0"].as_u64().unwrap() >= 1, "{p}");
    assert!(p["acks"]["176:0"].as_u64().unwrap() >= 1, "{p}");
    assert_eq!(p["acks"].as_object().unwrap().len(), 2, "{p}");
    assert_eq!(p["final_armed"], true, "{p}");
    assert_eq!(p["final_offboard"], true, "{p}");
    assert_eq!(p["offboard_losses"], 0, "{p}");
    let engaged_s = p["engaged_s"].as_f64().unwrap();
    assert!((1.0..2.0).contains(&engaged_s), "{p}");
    // Setpoints streamed at the outer rate while flying (50 Hz over the run).
    assert!(p["setpoints"].as_u64().unwrap() >= 490, "{p}");
    // Ordering: at every outer tick the setpoint computed from that state was already there.
    assert_eq!(p["outer_ticks"], p["fresh_at_outer_tick"], "{p}");

    // Reached and held the hover point over the last 3 s.
    assert!(worst.0 < 0.15, "max |z - 1.5| = {} m", worst.0);
    assert!(worst.1 < 0.3, "max horizontal error = {} m", worst.1);

    // Link statistics of both links, no errors.
    assert_eq!(stats["mode"], "px4-inner");
    assert_eq!(stats["sim"]["errors"], 0, "{stats}");
    assert_eq!(stats["px4_offboard"]["errors"], 0, "{stats}");
    assert!(
        stats["sim"]["lockstep_steps"].as_u64().unwrap() >= 2450,
        "{stats}"
    );
    let c = &stats["px4_offboard"]["client"];
    assert_eq!(c["heartbeat_losses"], 0, "{stats}");
    assert_eq!(c["engagements"], 1, "{stats}");
    assert_eq!(c["setpoints_rejected"], 0, "{stats}");
    assert!(c["heartbeats"].as_u64().unwrap() >= 9, "{stats}");
    assert_eq!(stats["px4_offboard"]["final_offboard"], true, "{stats}");
}

#[test]
fn the_bridge_puts_px4_back_into_offboard_when_it_leaves() {
    let python = python_peer("pymavlink");
    // The stand-in drops to HOLD at 4 s (it hovers level at m g there); the bridge sees it in the
    // next HEARTBEAT (1 Hz), counts it and asks for OFFBOARD again.
    let (p, stats, worst) = fly(&python, "px4kick", 10.0, Some(4.0), SimLink::Tcp);
    assert!(
        (4.0..4.01).contains(&p["kicked_s"].as_f64().unwrap()),
        "{p}"
    );
    assert_eq!(p["acks"]["176:0"], 2, "{p}");
    let changes = p["mode_changes"].as_array().unwrap();
    let modes: Vec<&str> = changes
        .iter()
        .map(|c| c["mode"].as_str().unwrap())
        .collect();
    assert_eq!(modes, ["HOLD", "OFFBOARD", "HOLD", "OFFBOARD"], "{p}");
    let back_s = changes[3]["t_s"].as_f64().unwrap();
    assert!(
        back_s - 4.0 <= 1.6,
        "back in OFFBOARD only at {back_s} s: {p}"
    );
    assert_eq!(p["final_offboard"], true, "{p}");
    let c = &stats["px4_offboard"]["client"];
    assert_eq!(c["left_offboard"], 1, "{stats}");
    assert_eq!(c["engagements"], 2, "{stats}");
    assert_eq!(c["disarmed"], 0, "{stats}");
    assert_eq!(stats["px4_offboard"]["errors"], 0, "{stats}");
    assert_eq!(stats["sim"]["errors"], 0, "{stats}");
    // Flown back to the hover point.
    assert!(worst.0 < 0.15, "max |z - 1.5| = {} m", worst.0);
    assert!(worst.1 < 0.3, "max horizontal error = {} m", worst.1);
}

/// GIVEN PX4 as the inner loop on a flight controller whose simulator link is USB serial
/// (the stand-in behind a pseudo-terminal), its offboard link on UDP
/// THEN it flies our outer loop's setpoints to the hover as over TCP, both links without an
/// error and every IMU sample answered.
#[test]
fn px4_as_the_inner_loop_on_usb_serial() {
    let python = python_peer("pymavlink");
    let (p, stats, worst) = fly(&python, "px4inner-serial", 6.0, None, SimLink::Serial);
    assert!(p["answered"].as_u64().unwrap() >= 1450, "{p}");
    assert_eq!(p["final_offboard"], true, "{p}");
    assert_eq!(stats["sim"]["errors"], 0, "{stats}");
    assert_eq!(stats["px4_offboard"]["errors"], 0, "{stats}");
    assert!(
        stats["sim"]["lockstep_steps"].as_u64().unwrap() >= 1450,
        "{stats}"
    );
    assert!(worst.0 < 0.15, "max |z - 1.5| = {} m", worst.0);
    assert!(worst.1 < 0.3, "max horizontal error = {} m", worst.1);
}

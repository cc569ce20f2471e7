//! End to end through the MAVLink bridge: a pymavlink stand-in for PX4 (its own attitude and
//! altitude controller, `tests/py/hover_peer.py`) connects to the bridge's simulator endpoint
//! and flies the rig's plant in lockstep, replacing both of our loops; the vehicle climbs to
//! and holds 1 m. Needs `QUADRIG_PYTHON` with pymavlink (CI sets it); without it the test says
//! so and passes.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::net::TcpListener;
use std::process::{Command, Stdio};
use std::time::Duration;

use e2e::{f, num, repo_root, run_scenario, s, scenario, scratch, summary};

#[test]
fn a_mavlink_autopilot_flies_the_plant_through_the_bridge() {
    let Ok(python) = std::env::var("QUADRIG_PYTHON") else {
        println!("QUADRIG_PYTHON not set: the pymavlink peer test did not run");
        return;
    };
    // A free port for the simulator link.
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut text = scenario(
        "helix-calm.toml",
        &[("run.duration_s", f(6.0)), ("bridge.mode", s("px4-sim"))],
    );
    text.push_str(&format!(
        "\n[bridge.sim]\nlockstep = true\nlink = {{ kind = \"tcp-server\", bind = \"127.0.0.1:{port}\" }}\n"
    ));
    let dir = scratch("bridge-px4-sim");
    let peer = Command::new(python)
        .arg(repo_root().join("tests/py/hover_peer.py"))
        .arg(port.to_string())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (r, run) = run_scenario(&dir, "px4sim", &text, &[], Duration::from_secs(180));
    let peer_out = peer.wait_with_output().unwrap();
    assert!(r.output.status.success(), "rig failed:\n{}", r.stderr());
    assert!(
        peer_out.status.success(),
        "peer failed:\n{}",
        String::from_utf8_lossy(&peer_out.stderr)
    );
    let sum = summary(&run);
    assert_eq!(sum["controllers"]["inner"], "px4 (bridge)");
    assert_eq!(num(&sum, "/duration_s"), 6.0);
    // The peer answered every IMU sample (250 Hz over 6 s, strict lockstep).
    let peer_summary: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&peer_out.stdout).trim()).unwrap();
    assert!(
        peer_summary["answered"].as_u64().unwrap() >= 1400,
        "{peer_summary}"
    );
    // Final state: level at 1 m above the start, not drifted away.
    let csv = std::fs::read_to_string(run.join("trajectory.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let last: Vec<f64> = csv
        .lines()
        .last()
        .unwrap()
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    let col = |n: &str| last[header.iter().position(|h| *h == n).unwrap()];
    assert!((col("z_m") - 1.0).abs() < 0.15, "z = {} m", col("z_m"));
    assert!(
        col("x_m").abs() < 0.5 && col("y_m").abs() < 0.5,
        "drifted to ({}, {})",
        col("x_m"),
        col("y_m")
    );
    assert!(col("roll_rad").abs() < 0.1 && col("pitch_rad").abs() < 0.1);
    // The bridge's link statistics are in the run directory, with no link errors.
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("link-stats.json")).unwrap())
            .unwrap();
    assert_eq!(stats["sim"]["errors"], 0, "{stats}");
    assert!(
        stats["sim"]["lockstep_steps"].as_u64().unwrap() >= 1400,
        "{stats}"
    );
}

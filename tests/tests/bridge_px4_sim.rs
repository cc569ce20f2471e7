//! End to end through the MAVLink bridge: a pymavlink stand-in for PX4 (its own attitude and
//! altitude controller, `tests/py/hover_peer.py`) connects to the bridge's simulator endpoint
//! and flies the rig's plant in lockstep, replacing both of our loops; the vehicle climbs to
//! and holds 1 m; the bridge killed mid-flight fails the run cleanly; and an autopilot that
//! closes its link mid-run fails the run (summary, report, exit status) unless the scenario's
//! `supervision.autopilot.on_loss = "reconnect"` lets it come back; and the same over USB
//! serial, the stand-in behind a pseudo-terminal, unplugged and plugged back in. Needs
//! pymavlink ([`e2e::python_peer`]): without it the tests fail, saying how to get it.
#![allow(clippy::unwrap_used, clippy::panic)] // test helpers; a failed unwrap is a failed test

use std::net::TcpListener;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use e2e::{
    f, num, pid_of, python_peer, recorded_rows, repo_root, rig, run_scenario,
    run_scenario_printing, s, scenario, scratch, signal, start, summary, wait_exit, wait_until,
};

/// A px4-sim scenario of `duration_s` on a free port, and the hover peer started on it (with
/// `peer_args` after the port).
fn px4_sim(python: &str, duration_s: f64, peer_args: &[&str]) -> (String, std::process::Child) {
    px4_sim_keyed(python, duration_s, peer_args, None)
}

/// As [`px4_sim`]; with `key = Some((hex, file))` the simulator link is MAVLink 2 signed with
/// the key in `file` and the peer signs with `hex`.
fn px4_sim_keyed(
    python: &str,
    duration_s: f64,
    peer_args: &[&str],
    key: Option<(&str, &Path)>,
) -> (String, std::process::Child) {
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut text = scenario(
        "helix-calm.toml",
        &[
            ("run.duration_s", f(duration_s)),
            ("bridge.mode", s("px4-sim")),
        ],
    );
    text.push_str(&format!(
        "\n[bridge.sim]\nlockstep = true\nlink = {{ kind = \"tcp-server\", bind = \"127.0.0.1:{port}\" }}\n"
    ));
    let mut peer = Command::new(python);
    if let Some((hex, file)) = key {
        text.push_str(&format!(
            "\n[bridge.signing]\nkey_file = {:?}\nlinks = [\"sim\"]\n",
            file.display().to_string()
        ));
        peer.env("HOVER_PEER_KEY", hex);
    }
    let peer = peer
        .arg(repo_root().join("tests/py/hover_peer.py"))
        .arg(port.to_string())
        .args(peer_args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    (text, peer)
}

#[test]
fn a_killed_bridge_fails_the_run_cleanly() {
    let python = python_peer("pymavlink");
    let (text, mut peer) = px4_sim(&python, 600.0, &[]);
    let dir = scratch("bridge-kill");
    let (mut child, run) = start(&dir, "bk", &text);
    wait_until("processes.json", Duration::from_secs(30), || {
        run.join("processes.json").is_file()
    });
    wait_until("recorded rows", Duration::from_secs(120), || {
        recorded_rows(&run) > 1000
    });
    signal(pid_of(&run, "bridge"), "-KILL");
    let code = wait_exit(&mut child, Duration::from_secs(30));
    let _ = peer.kill();
    let _ = peer.wait();
    assert_ne!(code, Some(0));
    let sum = summary(&run);
    assert_eq!(sum["failure"]["process"], "bridge", "{}", sum["failure"]);
    assert!(
        sum["failure"]["cause"]
            .as_str()
            .unwrap()
            .contains("SIGKILL"),
        "{}",
        sum["failure"]
    );
    assert!(recorded_rows(&run) > 1000, "trajectory lost");
    assert!(run.join("logs").join("bridge.log").is_file());
}

#[test]
fn a_mavlink_autopilot_flies_the_plant_through_the_bridge() {
    let python = python_peer("pymavlink");
    let (text, peer) = px4_sim(&python, 6.0, &[]);
    let dir = scratch("bridge-px4-sim");
    // not `--quiet`: the printed summary is checked below
    let (r, run) = run_scenario_printing(&dir, "px4sim", &text, &[], Duration::from_secs(180));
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
    // The printed summary times the processes that ran, and only those (the bridge stands in
    // for our loops): no line for the loops, no NaN.
    let printed = String::from_utf8_lossy(&r.output.stdout);
    let starts = |p: &str| printed.lines().any(|l| l.starts_with(p));
    assert!(starts("plant ") && starts("bridge "), "{printed}");
    assert!(!starts("inner-loop") && !starts("outer-loop"), "{printed}");
    assert!(!printed.contains("NaN"), "{printed}");
    // The peer answered every IMU sample (250 Hz over 6 s, strict lockstep).
    let peer_summary: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&peer_out.stdout).trim()).unwrap();
    assert!(
        peer_summary["answered"].as_u64().unwrap() >= 1400,
        "{peer_summary}"
    );
    // Final state: level at 1 m above the start, not drifted away.
    let col = final_row(&run);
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

/// The last row of a run's `trajectory.csv`, by column name.
fn final_row(run: &Path) -> impl Fn(&str) -> f64 {
    let csv = std::fs::read_to_string(run.join("trajectory.csv")).unwrap();
    let header: Vec<String> = csv
        .lines()
        .next()
        .unwrap()
        .split(',')
        .map(str::to_owned)
        .collect();
    let last: Vec<f64> = csv
        .lines()
        .last()
        .unwrap()
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    move |name| last[header.iter().position(|h| h == name).unwrap()]
}

/// `rig report` of a run directory.
fn report(run: &Path) -> String {
    let r = rig(&["report", run.to_str().unwrap()], Duration::from_secs(30));
    assert!(r.output.status.success(), "{}", r.stderr());
    String::from_utf8_lossy(&r.output.stdout).into_owned()
}

#[test]
fn an_autopilot_that_goes_away_fails_the_run() {
    let python = python_peer("pymavlink");
    // GIVEN an autopilot that closes its simulator link at 2 s of a 4 s run
    let (text, peer) = px4_sim(&python, 4.0, &["2.0"]);
    let text = text + "actuator_timeout_ms = 500\n";
    let dir = scratch("bridge-px4-lost");
    // WHEN the run goes on to its end
    let (r, run) = run_scenario(&dir, "lost", &text, &[], Duration::from_secs(180));
    let peer_out = peer.wait_with_output().unwrap();
    assert!(peer_out.status.success(), "peer failed");
    // THEN the exit status, the summary and the report all say it was lost
    assert!(!r.output.status.success(), "rig exited 0:\n{}", r.stderr());
    let sum = summary(&run);
    assert_eq!(sum["ok"], false);
    assert_eq!(sum["autopilot"]["lost"], true, "{}", sum["autopilot"]);
    assert_eq!(sum["failure"]["process"], "bridge", "{}", sum["failure"]);
    let cause = sum["failure"]["cause"].as_str().unwrap();
    assert!(cause.contains("autopilot was lost"), "{cause}");
    let text = report(&run);
    assert!(text.contains("autopilot  LOST"), "{text}");
    assert!(text.contains("FAILED     in bridge"), "{text}");
}

#[test]
fn an_autopilot_that_comes_back_is_allowed_by_a_reconnect_policy() {
    let python = python_peer("pymavlink");
    // GIVEN a reconnect policy and an autopilot that drops its link at 2 s and connects again
    let (text, peer) = px4_sim(&python, 4.0, &["2.0", "reconnect"]);
    let text =
        text + "actuator_timeout_ms = 500\n[supervision.autopilot]\non_loss = \"reconnect\"\n";
    let dir = scratch("bridge-px4-back");
    let (r, run) = run_scenario(&dir, "back", &text, &[], Duration::from_secs(180));
    let peer_out = peer.wait_with_output().unwrap();
    assert!(peer_out.status.success(), "peer failed");
    // THEN the run is ok, and the loss is still on record
    assert!(r.output.status.success(), "rig failed:\n{}", r.stderr());
    let sum = summary(&run);
    assert_eq!(sum["ok"], true, "{}", sum["failure"]);
    assert_eq!(sum["autopilot"]["lost"], true, "{}", sum["autopilot"]);
    assert_eq!(
        sum["autopilot"]["connected_at_end"], true,
        "{}",
        sum["autopilot"]
    );
    assert_eq!(num(&sum, "/duration_s"), 4.0);
    assert!(report(&run).contains("autopilot  LOST"));
}

#[test]
fn a_signing_autopilot_flies_over_a_signed_simulator_link() {
    use std::os::unix::fs::PermissionsExt;
    let python = python_peer("pymavlink");
    let dir = scratch("bridge-px4-sim-signed");
    let hex = "a5".repeat(32);
    let key_file = dir.join("sim.key");
    std::fs::write(&key_file, &hex).unwrap();
    std::fs::set_permissions(&key_file, std::fs::Permissions::from_mode(0o600)).unwrap();
    // The same flight unsigned and signed, back to back: the signing cost on the bridge's
    // output (plant state published -> HIL_SENSOR sent) is printed, not asserted.
    let mut latency = Vec::new();
    for (name, key) in [
        ("plain", None),
        ("signed", Some((hex.as_str(), key_file.as_path()))),
    ] {
        let (text, peer) = px4_sim_keyed(&python, 6.0, &[], key);
        let (r, run) = run_scenario(&dir, name, &text, &[], Duration::from_secs(180));
        let out = peer.wait_with_output().unwrap();
        assert!(
            r.output.status.success(),
            "{name}: rig failed:\n{}",
            r.stderr()
        );
        let peer_summary: serde_json::Value =
            serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
        // every IMU sample answered; every frame of ours passed pymavlink's signature check
        assert!(
            peer_summary["answered"].as_u64().unwrap() >= 1400,
            "{name}: {peer_summary}"
        );
        assert!(
            peer_summary["counts"].get("BAD_DATA").is_none(),
            "{name}: {peer_summary}"
        );
        let stats: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("link-stats.json")).unwrap())
                .unwrap();
        let sim = &stats["sim"];
        assert_eq!(sim["errors"], 0, "{name}: {stats}");
        let signed = sim["link"]["signed_frames"].as_u64().unwrap();
        if key.is_some() {
            assert!(
                signed >= 1400,
                "{name}: the peer's answers were signed: {stats}"
            );
        } else {
            assert_eq!(signed, 0, "{stats}");
        }
        latency.push((
            name,
            sim["latency"]["state_to_send_us"]["p50"].clone(),
            sim["latency"]["state_to_send_us"]["p99"].clone(),
        ));
    }
    for (name, p50, p99) in latency {
        eprintln!(
            "simulator link {name}: state published -> HIL_SENSOR sent p50 {p50} us, p99 {p99} us"
        );
    }
}

/// Baud rate of the serial tests: PX4's `SER_TEL*_BAUD` for a companion link (a USB CDC ACM
/// port ignores it; a pseudo-terminal accepts it as a board does).
const SERIAL_BAUD: u32 = 921_600;

/// A px4-sim scenario of `duration_s` whose simulator link is the serial port `device`, and
/// the hover peer started as the board behind it (`pty:device`, with `peer_args` after it).
fn px4_sim_serial(
    python: &str,
    device: &Path,
    duration_s: f64,
    peer_args: &[&str],
) -> (String, std::process::Child) {
    let mut text = scenario(
        "helix-calm.toml",
        &[
            ("run.duration_s", f(duration_s)),
            ("bridge.mode", s("px4-sim")),
        ],
    );
    text.push_str(&format!(
        "\n[bridge.sim]\nlockstep = true\nlink = {{ kind = \"serial\", device = {:?}, baud = {SERIAL_BAUD} }}\n",
        device.display().to_string()
    ));
    let peer = Command::new(python)
        .arg(repo_root().join("tests/py/hover_peer.py"))
        .arg(format!("pty:{}", device.display()))
        .args(peer_args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    (text, peer)
}

/// The peer's JSON summary line.
fn peer_summary(out: &std::process::Output) -> serde_json::Value {
    serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap_or_else(|e| {
        panic!(
            "peer summary ({e}): {}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    })
}

/// GIVEN a flight controller on USB serial (the hover peer behind a pseudo-terminal, its
/// device linked where the scenario's `link = { kind = "serial" }` names it, at 921 600 baud)
/// THEN it flies the plant in lockstep as over TCP: every IMU sample answered, the vehicle at
/// 1 m, and the bridge's `link-stats.json` shows no error and no frame or byte lost on the way
/// from the board (its counts against the peer's own).
#[test]
fn a_flight_controller_on_usb_serial_flies_the_plant() {
    let python = python_peer("pymavlink");
    let dir = scratch("bridge-px4-serial");
    let device = dir.join("ttyPX4");
    let (text, peer) = px4_sim_serial(&python, &device, 6.0, &[]);
    let (r, run) = run_scenario(&dir, "serial", &text, &[], Duration::from_secs(180));
    let out = peer.wait_with_output().unwrap();
    assert!(r.output.status.success(), "rig failed:\n{}", r.stderr());
    assert!(
        out.status.success(),
        "peer failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let peer = peer_summary(&out);
    assert!(peer["answered"].as_u64().unwrap() >= 1400, "{peer}");
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("link-stats.json")).unwrap())
            .unwrap();
    let sim = &stats["sim"];
    assert_eq!(sim["errors"], 0, "{stats}");
    assert!(sim["lockstep_steps"].as_u64().unwrap() >= 1400, "{stats}");
    let link = &sim["link"];
    let (frames_lost, bytes_lost) = (
        peer["frames_tx"].as_i64().unwrap() - link["frames_rx"].as_i64().unwrap(),
        peer["bytes_tx"].as_i64().unwrap() - link["bytes_rx"].as_i64().unwrap(),
    );
    eprintln!(
        "serial at {SERIAL_BAUD} baud: board -> bridge {} frames, {} bytes, lost {frames_lost} \
         frames / {bytes_lost} bytes; bridge -> board {} bytes sent, {} read",
        link["frames_rx"], link["bytes_rx"], link["bytes_tx"], peer["bytes_rx"]
    );
    // the board's last answer may cross the bridge's end of run; nothing else goes missing
    assert!((0..=1).contains(&frames_lost), "{peer} against {stats}");
    assert!(
        bytes_lost >= 0 && bytes_lost <= 64 * frames_lost,
        "{peer} against {stats}"
    );
    assert_eq!(link["garbage_bytes"], 0, "{stats}");
    assert_eq!(link["crc_errors"], 0, "{stats}");
    let sum = summary(&run);
    assert_eq!(sum["ok"], true, "{}", sum["failure"]);
    let z = final_row(&run)("z_m");
    assert!((z - 1.0).abs() < 0.15, "z = {z} m");
}

/// GIVEN the board on USB serial unplugged at 2 s of a 4 s run (its device gone)
/// THEN the run fails in the bridge, the summary and the bridge's log naming the simulator
/// link; plugged back in 0.2 s later (a new device behind the same path) under
/// `on_loss = "reconnect"`, the bridge reopens the port, the board flies on, and the run is ok
/// with the loss on record. The bridge always reopens a lost port, as QGroundControl
/// reconnects to a board plugged in again; the scenario's policy decides whether a run with a
/// loss passes.
#[test]
fn a_usb_flight_controller_unplugged_fails_the_run_unless_it_comes_back_under_reconnect() {
    let python = python_peer("pymavlink");
    let dir = scratch("bridge-px4-serial-unplug");
    // unplugged for good
    let device = dir.join("ttyPX4-gone");
    let (text, peer) = px4_sim_serial(&python, &device, 4.0, &["2.0"]);
    let text = text + "actuator_timeout_ms = 500\n";
    let (r, run) = run_scenario(&dir, "gone", &text, &[], Duration::from_secs(180));
    let out = peer.wait_with_output().unwrap();
    assert!(out.status.success(), "peer failed");
    assert!(!r.output.status.success(), "rig exited 0:\n{}", r.stderr());
    let sum = summary(&run);
    assert_eq!(sum["failure"]["process"], "bridge", "{}", sum["failure"]);
    let cause = sum["failure"]["cause"].as_str().unwrap();
    assert!(
        cause.contains("autopilot was lost") && cause.contains("simulator link"),
        "{cause}"
    );
    let log = std::fs::read_to_string(run.join("logs").join("bridge.log")).unwrap();
    assert!(log.contains("sim: peer lost"), "{log}");
    // unplugged and plugged back in
    let device = dir.join("ttyPX4-back");
    let (text, peer) = px4_sim_serial(&python, &device, 4.0, &["2.0", "reconnect"]);
    let text =
        text + "actuator_timeout_ms = 500\n[supervision.autopilot]\non_loss = \"reconnect\"\n";
    let (r, run) = run_scenario(&dir, "back", &text, &[], Duration::from_secs(180));
    let out = peer.wait_with_output().unwrap();
    assert!(out.status.success(), "peer failed");
    assert!(r.output.status.success(), "rig failed:\n{}", r.stderr());
    let sum = summary(&run);
    assert_eq!(sum["autopilot"]["lost"], true, "{}", sum["autopilot"]);
    assert_eq!(
        sum["autopilot"]["connected_at_end"], true,
        "{}",
        sum["autopilot"]
    );
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("link-stats.json")).unwrap())
            .unwrap();
    assert!(
        stats["sim"]["link"]["connects"].as_u64().unwrap() >= 2,
        "{stats}"
    );
    let peer = peer_summary(&out);
    assert_eq!(peer["closed"], 1, "{peer}");
    assert!(peer["answered"].as_u64().unwrap() > 500, "{peer}");
}

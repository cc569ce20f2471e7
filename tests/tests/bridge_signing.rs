//! End to end: who may fly the rig in mode `offboard` with MAVLink 2 signing on the offboard
//! link. A pymavlink pilot with the key (`tests/py/signed_offboard_peer.py`, pymavlink's own
//! signing, which also checks every frame the rig sends) flies the offboard scenario: arm,
//! OFFBOARD, climb to 1.5 m, hold, land, disarm. Before it an unsigned client and one with a
//! wrong key each send ARM, OFFBOARD and setpoints for 1.5 s; during the hold an intruder with
//! the right key on another port sends a 20° roll target; after the landing the pilot's own
//! signed ARM frame is replayed. Checked from the rig's records (trajectory.csv,
//! link-stats.json, the bridge's log): only the pilot was ever read, every other frame was
//! dropped and counted by kind. And `rig check` refuses a missing, short or world-readable key
//! file, naming the key.
//!
//! Needs pymavlink ([`e2e::python_peer`]): without it the test fails, saying how to get it.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::os::unix::fs::PermissionsExt;
use std::process::{Command, Stdio};
use std::time::Duration;

use e2e::{f, free_udp_port, i, python_peer, repo_root, rig, run_scenario, scenario, scratch};

const KEY_HEX: &str = "6c6f6f706261636b2d6f6e6c792d62792d64656661756c742d7369676e656421";

fn signing(key_file: &str) -> Option<toml::Value> {
    let mut t = toml::Table::new();
    t.insert("key_file".into(), toml::Value::String(key_file.into()));
    t.insert(
        "links".into(),
        toml::Value::Array(vec![toml::Value::String("offboard".into())]),
    );
    Some(toml::Value::Table(t))
}

fn write_key(path: &std::path::Path, bytes: &[u8], mode: u32) {
    std::fs::write(path, bytes).unwrap();
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).unwrap();
}

#[test]
fn only_the_signed_pilot_flies_and_every_other_frame_is_dropped_and_counted() {
    let py = python_peer("pymavlink");
    let dir = scratch("bridge-signing");
    write_key(
        &dir.join("bench.key"),
        format!("{KEY_HEX}\n").as_bytes(),
        0o600,
    );
    let port = free_udp_port();
    let mut link = toml::Table::new();
    link.insert("kind".into(), toml::Value::String("udp".into()));
    link.insert(
        "bind".into(),
        toml::Value::String(format!("127.0.0.1:{port}")),
    );
    let text = scenario(
        "offboard-mavsdk.toml",
        &[
            ("run.duration_s", f(30.0)),
            ("bridge.offboard.link", Some(toml::Value::Table(link))),
            ("bridge.offboard.heartbeat_rate_hz", f(5.0)),
            ("bridge.offboard.connect_timeout_ms", i(60_000)),
            (
                "bridge.telemetry.enabled",
                Some(toml::Value::Boolean(false)),
            ),
            // relative: next to the scenario file, which run_scenario writes into `dir`
            ("bridge.signing", signing("bench.key")),
        ],
    );
    let peer = Command::new(&py)
        .arg(repo_root().join("tests/py/signed_offboard_peer.py"))
        .arg(port.to_string())
        .arg(KEY_HEX)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (r, run) = run_scenario(&dir, "signed", &text, &[], Duration::from_secs(180));
    let out = peer.wait_with_output().unwrap();
    let peer_stderr = String::from_utf8_lossy(&out.stderr).to_string();
    let v: serde_json::Value = serde_json::from_str(
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .last()
            .unwrap_or("{}"),
    )
    .unwrap_or_default();
    assert!(
        r.output.status.success(),
        "rig failed:\n{}\npeer:\n{peer_stderr}",
        r.stderr()
    );
    assert!(
        out.status.success() && v["ok"] == true,
        "pilot failed: {v}\n{peer_stderr}"
    );
    // The pilot read only frames signed with the key (pymavlink checks each one).
    assert!(v["pilot_good_signatures"].as_u64().unwrap() > 100, "{v}");
    assert_eq!(v["pilot_bad_signatures"], 0, "{v}");
    assert_eq!(v["pilot"]["bad_from_vehicle"], 0, "{v}");
    // Nobody else got an answer: the vehicle never took them as its client.
    for other in ["unsigned", "wrong-key", "intruder"] {
        assert_eq!(v[other]["received"], 0, "{other}: {v}");
    }
    // The replayed ARM: no answer, and the vehicle stayed disarmed.
    assert_eq!(v["replay_acks"], serde_json::json!([]), "{v}");
    let after = v["heartbeats_after_replay"].as_array().unwrap();
    assert!(
        !after.is_empty() && after.iter().all(|b| b.as_u64().unwrap() & 128 == 0),
        "armed after the replay: {v}"
    );

    // The bridge's account: one client accepted, every other frame dropped by kind.
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("link-stats.json")).unwrap())
            .unwrap();
    let o = &stats["offboard"];
    let l = &o["link"];
    let n = |k: &str| l[k].as_u64().unwrap();
    // 15 rounds of 4 frames each over 1.5 s from each attacker (the scheduler may drop a round)
    assert!(n("unsigned_dropped") >= 40, "{stats}");
    assert!(n("bad_signatures") >= 40, "{stats}");
    assert!(n("replayed_frames") >= 1, "{stats}");
    assert!(n("foreign_datagrams") >= 10, "the intruder: {stats}");
    assert_eq!(n("connects"), 1, "only the pilot: {stats}");
    assert!(
        n("signed_frames") > 150,
        "the pilot streams at 20 Hz: {stats}"
    );
    assert_eq!(o["vehicle"]["arms"], 1, "{stats}");
    assert_eq!(o["vehicle"]["disarms"], 1, "{stats}");
    assert_eq!(o["final_armed"], false, "{stats}");
    let log = std::fs::read_to_string(run.join("logs/bridge.log")).unwrap();
    for why in ["unsigned", "signature does not match", "a replay"] {
        assert!(
            log.contains(why) && log.contains("dropped"),
            "the first {why} frame is logged with its source:\n{log}"
        );
    }

    // The plant flew the pilot's climb, never the attackers' (thrust 0.6 from the start) nor
    // the intruder's 20° roll.
    let csv = std::fs::read_to_string(run.join("trajectory.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|c| *c == name).unwrap();
    let (z, sp_roll, roll) = (col("z_m"), col("sp_roll_rad"), col("roll_rad"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
        .collect();
    let z_max = rows.iter().map(|r| r[z]).fold(f64::MIN, f64::max);
    assert!((1.3..2.0).contains(&z_max), "climbed to {z_max} m");
    let worst_roll_sp = rows.iter().map(|r| r[sp_roll].abs()).fold(0.0, f64::max);
    let worst_roll = rows.iter().map(|r| r[roll].abs()).fold(0.0, f64::max);
    assert!(
        worst_roll_sp < 1e-6 && worst_roll < 3f64.to_radians(),
        "rolled: setpoint {worst_roll_sp} rad, attitude {worst_roll} rad"
    );
    assert!(rows.last().unwrap()[z].abs() < 0.05, "landed");
    eprintln!(
        "signed offboard: offboard link {l}; state -> sent p50 {} us, p99 {} us",
        o["latency"]["state_to_send_us"]["p50"], o["latency"]["state_to_send_us"]["p99"]
    );
}

#[test]
fn rig_check_refuses_a_missing_short_or_readable_key_file_naming_the_key() {
    let dir = scratch("bridge-signing-check");
    let hex = format!("{KEY_HEX}\n");
    for (name, bytes, mode, why) in [
        ("missing.key", None, 0o600, "readable key file"),
        ("short.key", Some(b"00112233".as_slice()), 0o600, "8 bytes"),
        ("open.key", Some(hex.as_bytes()), 0o644, "0644"),
    ] {
        if let Some(b) = bytes {
            write_key(&dir.join(name), b, mode);
        }
        let text = scenario("offboard-mavsdk.toml", &[("bridge.signing", signing(name))]);
        let file = dir.join(format!("{name}.toml"));
        std::fs::write(&file, &text).unwrap();
        let r = rig(&["check", file.to_str().unwrap()], Duration::from_secs(30));
        let err = r.stderr();
        assert!(!r.output.status.success(), "{name}: accepted");
        assert!(
            err.contains("bridge.signing.key_file") && err.contains(name) && err.contains(why),
            "{name}: {err}"
        );
        assert!(!err.contains(KEY_HEX), "the key is never printed");
    }
    // The same scenario with a good key file passes, and a link the mode does not open is named.
    write_key(&dir.join("good.key"), hex.as_bytes(), 0o600);
    let good = scenario(
        "offboard-mavsdk.toml",
        &[("bridge.signing", signing("good.key"))],
    );
    let file = dir.join("good.toml");
    std::fs::write(&file, &good).unwrap();
    let r = rig(&["check", file.to_str().unwrap()], Duration::from_secs(30));
    assert!(r.output.status.success(), "{}", r.stderr());
    let mut sim = signing("good.key").unwrap();
    sim.as_table_mut().unwrap().insert(
        "links".into(),
        toml::Value::Array(vec![toml::Value::String("sim".into())]),
    );
    let text = scenario("offboard-mavsdk.toml", &[("bridge.signing", Some(sim))]);
    std::fs::write(&file, &text).unwrap();
    let r = rig(&["check", file.to_str().unwrap()], Duration::from_secs(30));
    assert!(!r.output.status.success());
    assert!(
        r.stderr().contains("bridge.signing.links"),
        "{}",
        r.stderr()
    );
}

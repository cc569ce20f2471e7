//! Ground-station telemetry in mode `px4-sim`: while the pymavlink stand-in for PX4
//! (`tests/py/hover_peer.py`) flies the plant through the bridge in lockstep, the bridge streams
//! the rig's truth to a ground-station socket of this test (`[bridge.telemetry]`), scheduled on
//! simulated time; the socket decodes HEARTBEAT, ATTITUDE and LOCAL_POSITION_NED frames and the
//! last altitude must be the hover height. Also reports the bridge's HIL_SENSOR output latency
//! (state published → datagram sent) in lockstep from `link-stats.json`.
//!
//! Needs pymavlink ([`e2e::python_peer`]): without it the test fails, saying how to get it.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::net::{TcpListener, UdpSocket};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use e2e::{f, repo_root, run_scenario, s, scenario, scratch};

#[derive(Debug, Default)]
struct Heard {
    heartbeats: u64,
    attitudes: u64,
    positions: u64,
    /// The last LOCAL_POSITION_NED z (down) \[m\].
    last_z_down_m: Option<f32>,
}

#[test]
fn ground_station_gets_telemetry_in_px4_sim_mode() {
    let python = e2e::python_peer("pymavlink");
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let gcs = UdpSocket::bind("127.0.0.1:0").unwrap();
    gcs.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let gcs_port = gcs.local_addr().unwrap().port();
    let mut text = scenario(
        "helix-calm.toml",
        &[("run.duration_s", f(6.0)), ("bridge.mode", s("px4-sim"))],
    );
    text.push_str(&format!(
        "\n[bridge.sim]\nlockstep = true\nlink = {{ kind = \"tcp-server\", bind = \"127.0.0.1:{port}\" }}\n\
         [bridge.telemetry]\nenabled = true\nrate_hz = 20\nsystem_id = 2\n\
         link = {{ kind = \"udp\", bind = \"127.0.0.1:0\", peer = \"127.0.0.1:{gcs_port}\" }}\n"
    ));
    let stop = Arc::new(AtomicBool::new(false));
    let listener = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut h = Heard::default();
            let mut buf = [0u8; 2048];
            while !stop.load(Ordering::Relaxed) {
                let Ok(n) = gcs.recv(&mut buf) else { continue };
                // One MAVLink 2 frame per datagram: 0xFD, len, flags, flags, seq, sys, comp, id.
                if n < 12 || buf[0] != 0xFD || buf[5] != 2 {
                    continue;
                }
                let id = u32::from(buf[7]) | (u32::from(buf[8]) << 8) | (u32::from(buf[9]) << 16);
                match id {
                    0 => h.heartbeats += 1,
                    30 => h.attitudes += 1,
                    32 => {
                        h.positions += 1;
                        // LOCAL_POSITION_NED payload: time_boot_ms u32, x, y, z f32, ...;
                        // MAVLink 2 truncates trailing zeros, so pad.
                        let len = usize::from(buf[1]);
                        let mut p = [0u8; 28];
                        p[..len.min(28)].copy_from_slice(&buf[10..10 + len.min(28)]);
                        h.last_z_down_m = Some(f32::from_le_bytes([p[12], p[13], p[14], p[15]]));
                    }
                    _ => {}
                }
            }
            h
        })
    };
    let dir = scratch("bridge-telemetry");
    let peer = Command::new(python)
        .arg(repo_root().join("tests/py/hover_peer.py"))
        .arg(port.to_string())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (r, run) = run_scenario(&dir, "telemetry", &text, &[], Duration::from_secs(180));
    let peer_out = peer.wait_with_output().unwrap();
    // The datagrams are on loopback already; give the thread a moment to read them.
    std::thread::sleep(Duration::from_millis(300));
    stop.store(true, Ordering::Relaxed);
    let heard = listener.join().unwrap();
    assert!(r.output.status.success(), "rig failed:\n{}", r.stderr());
    assert!(
        peer_out.status.success(),
        "peer failed:\n{}",
        String::from_utf8_lossy(&peer_out.stderr)
    );
    // 6 s of simulated time: heartbeats at 1 Hz, attitude and position at 20 Hz.
    assert!((6..=7).contains(&heard.heartbeats), "{heard:?}");
    assert!((119..=121).contains(&heard.attitudes), "{heard:?}");
    assert!((119..=121).contains(&heard.positions), "{heard:?}");
    // The peer holds 1 m: NED z = −1 m.
    let z = heard.last_z_down_m.unwrap();
    assert!((z + 1.0).abs() < 0.15, "last LOCAL_POSITION_NED z = {z} m");
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("link-stats.json")).unwrap())
            .unwrap();
    assert_eq!(stats["telemetry"]["errors"], 0, "{stats}");
    assert_eq!(stats["sim"]["errors"], 0, "{stats}");
    let lat = &stats["sim"]["latency"]["state_to_send_us"];
    assert!(lat["count"].as_u64().unwrap() >= 1400, "{stats}");
    eprintln!(
        "px4-sim lockstep: HIL_SENSOR state published -> sent p50 {} us, p99 {} us; receive -> sent p50 {} us, p99 {} us; telemetry p50 {} us, p99 {} us",
        lat["p50"],
        lat["p99"],
        stats["sim"]["latency"]["receive_to_send_us"]["p50"],
        stats["sim"]["latency"]["receive_to_send_us"]["p99"],
        stats["telemetry"]["latency"]["state_to_send_us"]["p50"],
        stats["telemetry"]["latency"]["state_to_send_us"]["p99"],
    );
}

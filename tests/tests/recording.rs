//! `run.mcap` and the live view, checked from outside: every run's MCAP file read back by the
//! reference MCAP reader (Python `mcap` + `mcap-protobuf-support`) and compared with
//! `trajectory.csv`; a Foxglove WebSocket client written from the protocol's specification
//! subscribing to a realtime run; a killed run's file still readable; a port in use refused
//! before the run starts; a client that stalls never stops the run.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // a failure is a failed test

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use e2e::{
    f, pid_of, python_peer, recorded_rows, repo_root, rig, run_scenario, s, scenario, scratch,
    signal, start, summary, wait_exit, wait_until,
};

/// Topics with one message per `trajectory.csv` row.
const ROW_TOPICS: [&str; 8] = [
    "/state",
    "/reference",
    "/error",
    "/attitude_setpoint",
    "/motors",
    "/wind",
    "/tf",
    "/reference/pose",
];

/// `tests/py/mcap_check.py` on a run directory.
fn mcap_check(python: &str, run: &Path) -> serde_json::Value {
    mcap_check_with(python, run, &[])
}

/// `tests/py/mcap_check.py` on a run directory, with further arguments.
fn mcap_check_with(python: &str, run: &Path, args: &[String]) -> serde_json::Value {
    let out = Command::new(python)
        .arg(repo_root().join("tests/py/mcap_check.py"))
        .arg(run)
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "mcap_check.py failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// `tests/py/foxglove_client.py <args>` under `python`.
fn foxglove_client(python: &str, args: &[&str]) -> Command {
    let mut c = Command::new(python);
    c.arg(repo_root().join("tests/py/foxglove_client.py"))
        .args(args);
    c
}

/// A TCP port free on 127.0.0.1 right now.
fn free_tcp_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The checks every recorded run passes: each row channel holds the CSV's rows exactly, each
/// process's timing channel one message per cycle it accounted, every channel's log times
/// monotonic, the scenario in the metadata.
fn assert_matches_the_run(m: &serde_json::Value, run: &Path) {
    let rows = recorded_rows(run) as u64;
    assert!(rows > 0);
    assert_eq!(m["rows"].as_u64(), Some(rows));
    assert_eq!(m["has_summary"], true, "no summary section: {m}");
    assert_eq!(
        m["mismatches"],
        serde_json::json!({}),
        "values differ from the CSV"
    );
    let ch = &m["channels"];
    for topic in ROW_TOPICS {
        assert_eq!(
            ch[topic]["count"].as_u64(),
            Some(rows),
            "{topic}: {}",
            ch[topic]
        );
    }
    for (topic, schema) in [
        ("/tf", "foxglove.FrameTransform"),
        ("/reference/pose", "foxglove.PoseInFrame"),
        ("/scene/vehicle", "foxglove.SceneUpdate"),
        ("/scene/reference", "foxglove.SceneUpdate"),
        ("/log", "foxglove.Log"),
        ("/state", "vehiclestate.VehicleState"),
        ("/timing/plant", "cycletiming.CycleTiming"),
    ] {
        assert_eq!(ch[topic]["schema"], schema, "{topic}");
        assert_eq!(ch[topic]["encoding"], "protobuf", "{topic}");
    }
    for (topic, c) in ch.as_object().unwrap() {
        assert_eq!(c["monotonic"], true, "{topic}: log times go back");
    }
    let sum = summary(run);
    for process in ["plant", "inner-loop", "outer-loop"] {
        let cycles = sum["timing"][process]["cycles"].as_u64().unwrap();
        let topic = format!("/timing/{process}");
        assert_eq!(ch[&topic]["count"].as_u64(), Some(cycles), "{topic}");
        assert_eq!(
            m["distinct_timing_cycles"][&topic].as_u64(),
            Some(cycles),
            "{topic}: a cycle recorded twice"
        );
    }
    let meta = &m["metadata"]["scenario"];
    assert!(meta["config"].as_str().unwrap().contains("[reference]"));
    assert_eq!(meta["mode"], sum["mode"]);
}

#[test]
fn a_lockstep_run_mcap_holds_every_row_and_cycle() {
    let py = python_peer("mcap_protobuf");
    let dir = scratch("mcap-lockstep");
    let text = scenario("helix-wind.toml", &[("run.duration_s", f(3.0))]);
    let (r, run) = run_scenario(&dir, "run", &text, &[], Duration::from_secs(120));
    assert!(r.output.status.success(), "{}", r.stderr());
    // A run directory run again is replaced, run.mcap included.
    let (r, again) = run_scenario(&dir, "run", &text, &[], Duration::from_secs(120));
    assert!(r.output.status.success(), "{}", r.stderr());
    assert_eq!(again, run);
    let m = mcap_check(&py, &run);
    assert_matches_the_run(&m, &run);
    // Lockstep logs at simulated time: the last row at 3 s.
    assert_eq!(
        m["channels"]["/state"]["last_log_time"].as_u64(),
        Some(3_000_000_000)
    );
    assert_eq!(m["compression"], serde_json::json!(["lz4"]));
    // The shipped Foxglove layout shows only what a run records.
    let layout: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(repo_root().join("configs/foxglove-layout.json")).unwrap(),
    )
    .unwrap();
    let mut shown = Vec::new();
    for panel in layout["configById"].as_object().unwrap().values() {
        for path in panel["paths"].as_array().into_iter().flatten() {
            let (topic, field) = path["value"].as_str().unwrap().split_once('.').unwrap();
            shown.push((topic.to_owned(), Some(field.to_owned())));
        }
        for topic in panel["topics"]
            .as_object()
            .into_iter()
            .flatten()
            .map(|(k, _)| k)
        {
            shown.push((topic.clone(), None));
        }
        if let Some(t) = panel["topicToRender"].as_str() {
            shown.push((t.to_owned(), None));
        }
    }
    assert!(shown.len() > 10);
    for (topic, field) in shown {
        let ch = &m["channels"][&topic];
        assert!(
            ch.is_object(),
            "the layout shows {topic}, which no run records"
        );
        if let Some(field) = field {
            let fields = ch["fields"].as_array().unwrap();
            assert!(
                fields.iter().any(|f| f == &field),
                "the layout plots {topic}.{field}; the channel has {fields:?}"
            );
        }
    }
    e2e::clean(&dir);
}

/// A 6 s realtime run of the calm helix served live on a free port, with `client(url)` run
/// against it to its end: the scratch directory, the run directory and what the client
/// printed. Both the client and the run must succeed.
fn live_run(
    name: &str,
    client: impl FnOnce(&str) -> Command,
) -> (e2e::Scratch, PathBuf, serde_json::Value) {
    let dir = scratch(name);
    let port = free_tcp_port();
    let text = scenario("helix-calm.toml", &[("run.duration_s", f(6.0))]);
    let file = dir.join("live.toml");
    std::fs::write(&file, &text).unwrap();
    let run = dir.join("live");
    let addr = format!("127.0.0.1:{port}");
    let mut child = Command::new(e2e::binary("rig"))
        .args([
            "run",
            file.to_str().unwrap(),
            "--mode",
            "realtime",
            "--quiet",
        ])
        .args(["--out", run.to_str().unwrap(), "--live", &addr])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let client = client(&format!("ws://{addr}")).output().unwrap();
    let code = wait_exit(&mut child, Duration::from_secs(120));
    assert!(
        client.status.success(),
        "client: {}",
        String::from_utf8_lossy(&client.stderr)
    );
    assert_eq!(code, Some(0));
    let got: serde_json::Value = serde_json::from_slice(&client.stdout).unwrap();
    (dir, run, got)
}

/// What a live client of `run` printed (`got`): the server's name, the state's schema, and
/// the states of the span it saw: as many as `run.mcap` holds with log times in that span (read
/// under `python`), or at most 2 % fewer if the client fell a backlog behind, whatever the
/// machine's stalls did to the plant's rate; the run counted the client.
fn assert_every_state_arrived(python: &str, got: &serde_json::Value, run: &Path) {
    assert_eq!(got["server"], "quadrig", "{got}");
    assert_eq!(got["schemas"]["/state"], "vehiclestate.VehicleState");
    let n = got["counts"]["/state"].as_u64().unwrap();
    assert!(n > 100, "{got}");
    // A JavaScript client's log times are doubles (to 256 ns at today's epoch); the states
    // are 1 ms apart, so widening the span by 1 µs a side counts exactly the span's states.
    let edge = |k: &str| got[k]["/state"].as_f64().unwrap() as i64;
    let span = [edge("first_log_time") - 1000, edge("last_log_time") + 1000];
    let m = mcap_check_with(
        python,
        run,
        &[
            "--between".into(),
            "/state".into(),
            span[0].to_string(),
            span[1].to_string(),
        ],
    );
    let recorded = m["between"].as_u64().unwrap();
    assert!(
        n <= recorded && n as f64 >= 0.98 * recorded as f64,
        "{n} states received of the {recorded} recorded over their span: {got}"
    );
    assert!(got["counts"]["/timing/plant"].as_u64().unwrap() > 100);
    let sum = summary(run);
    assert_eq!(sum["recorder"]["live"]["clients_connected"], 1, "{sum}");
}

#[test]
fn a_live_client_receives_a_realtime_run_at_the_plant_rate() {
    let py = python_peer("websockets");
    let (dir, run, got) = live_run("mcap-live", |url| {
        foxglove_client(&py, &["listen", url, "3", "/state", "/timing/plant"])
    });
    let py = python_peer("mcap_protobuf");
    assert_every_state_arrived(&py, &got, &run);
    // The realtime file: wall-clock log times (after 2020), everything else as in lockstep.
    let m = mcap_check(&py, &run);
    assert_matches_the_run(&m, &run);
    assert!(m["channels"]["/state"]["last_log_time"].as_u64().unwrap() > 1_577_836_800_000_000_000);
    e2e::clean(&dir);
}

#[test]
fn a_killed_run_still_leaves_a_readable_mcap() {
    let py = python_peer("mcap_protobuf");
    let dir = scratch("mcap-kill");
    let text = scenario("helix-calm.toml", &[("run.duration_s", f(600.0))]);
    let (mut child, run) = start(&dir, "kill", &text);
    wait_until("processes.json", Duration::from_secs(30), || {
        run.join("processes.json").is_file()
    });
    wait_until("recorded rows", Duration::from_secs(60), || {
        recorded_rows(&run) > 3000
    });
    signal(pid_of(&run, "plant"), "-KILL");
    assert_ne!(wait_exit(&mut child, Duration::from_secs(60)), Some(0));
    // The supervisor closes the file on the failure path: summary and index written, every
    // row that reached the CSV in it, and the failure on /log.
    let m = mcap_check(&py, &run);
    assert_eq!(m["has_summary"], true);
    let rows = recorded_rows(&run) as u64;
    assert_eq!(m["channels"]["/state"]["count"].as_u64(), Some(rows));
    assert_eq!(m["mismatches"], serde_json::json!({}));
    assert!(m["channels"]["/log"]["count"].as_u64().unwrap() >= 1);
    e2e::clean(&dir);
}

/// GIVEN a realtime run served live
/// WHEN the Foxglove protocol's own reference client (`@foxglove/ws-protocol`, as Lichtblick and
/// older Foxglove Studio releases use it) connects with the legacy subprotocol
/// `foxglove.websocket.v1`
/// THEN it is accepted under that name (it got HTTP 400 before), and it receives the server's
/// name, the channels' schemas and every state the run recorded over the span it saw, as a
/// current client does.
#[test]
fn a_legacy_live_client_is_served_as_a_current_one() {
    let node = e2e::node_peer();
    let (dir, run, got) = live_run("mcap-live-legacy", |url| {
        let mut c = Command::new(&node);
        c.arg(repo_root().join("tests/js/foxglove_legacy_client.mjs"))
            .args([url, "3", "/state", "/timing/plant"]);
        c
    });
    assert_eq!(got["subprotocol"], "foxglove.websocket.v1", "{got}");
    assert_every_state_arrived(&python_peer("mcap_protobuf"), &got, &run);
    e2e::clean(&dir);
}

#[test]
fn a_live_port_in_use_is_refused_before_the_run_starts() {
    let dir = scratch("mcap-port");
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let text = scenario("helix-calm.toml", &[("run.duration_s", f(1.0))]);
    let addr = format!("127.0.0.1:{port}");
    let (r, run) = run_scenario(
        &dir,
        "run",
        &text,
        &["--live", &addr],
        Duration::from_secs(60),
    );
    assert!(!r.output.status.success());
    let err = r.stderr();
    assert!(err.contains(&addr) && err.contains("Foxglove"), "{err}");
    assert!(
        !run.join("processes.json").exists(),
        "processes were started"
    );
    // The same from the scenario's `[live]`, and a malformed address is a config error.
    let text = scenario(
        "helix-calm.toml",
        &[("run.duration_s", f(1.0)), ("live.address", s(&addr))],
    );
    let (r, _) = run_scenario(&dir, "scenario", &text, &[], Duration::from_secs(60));
    assert!(!r.output.status.success());
    assert!(r.stderr().contains(&addr), "{}", r.stderr());
    let bad = scenario("helix-calm.toml", &[("live.address", s("localhost"))]);
    std::fs::write(dir.join("bad.toml"), bad).unwrap();
    let r = rig(
        &["check", dir.join("bad.toml").to_str().unwrap()],
        Duration::from_secs(30),
    );
    assert!(!r.output.status.success());
    assert!(r.stderr().contains("live.address"), "{}", r.stderr());
    drop(taken);
}

#[test]
fn a_stalled_live_client_never_stops_the_run() {
    let py = python_peer("websockets");
    let dir = scratch("mcap-stall");
    let port = free_tcp_port();
    let addr = format!("127.0.0.1:{port}");
    // Lockstep: the recorder sees every state as fast as the rig makes them, so a client that
    // reads nothing is far behind at once (its TCP window closes within a second).
    let text = scenario("helix-wind.toml", &[("run.duration_s", f(20.0))]);
    let file = dir.join("stall.toml");
    std::fs::write(&file, &text).unwrap();
    let run = dir.join("stall");
    let url = format!("ws://{addr}");
    let mut stalled = foxglove_client(&py, &["stall", &url, "600"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let r = rig(
        &[
            "run",
            file.to_str().unwrap(),
            "--quiet",
            "--out",
            run.to_str().unwrap(),
            "--live",
            &addr,
        ],
        Duration::from_secs(300),
    );
    let _ = stalled.kill();
    let _ = stalled.wait();
    assert!(r.output.status.success(), "{}", r.stderr());
    let sum = summary(&run);
    assert_eq!(sum["ok"], true);
    assert_eq!(sum["recorder"]["rows"], 20_001);
    assert_eq!(sum["recorder"]["dropped_states"], 0);
    assert_eq!(sum["recorder"]["live"]["clients_connected"], 1, "{sum}");
    e2e::clean(&dir);
}

/// `tests/py/mcap_prefix.py` on a file: what the reference reader reads of it.
fn mcap_prefix(python: &str, file: &Path) -> serde_json::Value {
    let out = Command::new(python)
        .arg(repo_root().join("tests/py/mcap_prefix.py"))
        .arg(file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "mcap_prefix.py failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// GIVEN the same lockstep run whole and with `[record] csv_rate_hz = 100, mcap_rate_hz = 50`
/// (the plant at 1 kHz)
/// THEN the decimated CSV is every tenth row of the whole one, byte for byte, starting with
/// the first; `run.mcap`'s per-step channels hold every twentieth step and its cycle records
/// all of them; and the tracking metrics, computed on every step, are the same.
#[test]
fn record_rates_decimate_the_files_and_not_the_metrics() {
    let python = python_peer("mcap");
    let dir = scratch("record-rates");
    let base = [("run.duration_s", f(3.0))];
    let whole = scenario("helix-calm.toml", &base);
    let (r, full) = run_scenario(&dir, "whole", &whole, &[], Duration::from_secs(300));
    assert!(r.output.status.success(), "{}", r.stderr());
    let mut edits = base.to_vec();
    edits.push(("record.csv_rate_hz", Some(toml::Value::Integer(100))));
    edits.push(("record.mcap_rate_hz", Some(toml::Value::Integer(50))));
    let text = scenario("helix-calm.toml", &edits);
    let (r, thin) = run_scenario(&dir, "thin", &text, &[], Duration::from_secs(300));
    assert!(r.output.status.success(), "{}", r.stderr());

    let csv = |run: &Path| std::fs::read_to_string(run.join("trajectory.csv")).unwrap();
    let (a, b) = (csv(&full), csv(&thin));
    let mut whole_lines = a.lines();
    let mut thin_lines = b.lines();
    assert_eq!(whole_lines.next(), thin_lines.next(), "headers differ");
    let every_tenth: Vec<&str> = whole_lines.step_by(10).collect();
    let thin_rows: Vec<&str> = thin_lines.collect();
    assert_eq!(thin_rows.len(), 301, "3 s at 100 Hz and the start");
    assert!(
        thin_rows == every_tenth,
        "the decimated rows are not the whole run's"
    );

    let m = mcap_prefix(&python, &thin.join("run.mcap"));
    assert!(m["error"].is_null(), "{m}");
    for topic in ROW_TOPICS {
        assert_eq!(m["topics"][topic], 151, "{topic}: {m}");
    }
    assert_eq!(m["topics"]["/timing/plant"], 3000, "{m}");
    let w = mcap_prefix(&python, &full.join("run.mcap"));
    assert_eq!(w["topics"]["/state"], 3001, "{w}");

    let (sa, sb) = (summary(&full), summary(&thin));
    assert_eq!(
        sa["tracking"], sb["tracking"],
        "the metrics follow the record rates"
    );
}

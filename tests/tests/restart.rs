//! Restart policy (realtime): a killed controller with `restart = "on-failure"` is started
//! again, rejoins the running rig on the run's grid and the flight goes on; once its restarts
//! are used up, the next failure ends the run and is reported.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::time::Duration;

use e2e::{
    f, num, pid_of, plant_steps, recorded_rows, s, scenario, scratch, signal, start, summary,
    wait_exit, wait_until,
};

/// The two realtime rigs of this file fly one after the other: started in the same second on
/// this machine's two cores, one run's outer loop once took 30 s from its realtime setup to its
/// first READY (cause not found), and its supervisor gave up on it.
static ONE_RIG_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn policies(duration_s: f64) -> String {
    let sup: toml::Table = r#"
        outer = { restart = "on-failure", max_restarts = 2 }
        inner = { restart = "on-failure", max_restarts = 1 }
    "#
    .parse()
    .unwrap();
    scenario(
        "helix-calm.toml",
        &[
            ("run.duration_s", f(duration_s)),
            ("run.mode", s("realtime")),
            ("supervision", Some(toml::Value::Table(sup))),
        ],
    )
}

/// Kills `process` (its current instance) once `rows` rows are on disk; returns its pid.
fn kill_at(run: &std::path::Path, process: &str, rows: usize) -> u32 {
    wait_until(&format!("{rows} rows"), Duration::from_secs(60), || {
        recorded_rows(run) > rows
    });
    let pid = pid_of(run, process);
    signal(pid, "-KILL");
    pid
}

/// Waits until `processes.json` names a new instance of `process`.
fn wait_replaced(run: &std::path::Path, process: &str, old: u32) {
    wait_until(
        &format!("{process} restarted"),
        Duration::from_secs(30),
        || pid_of(run, process) != old,
    );
}

#[test]
fn a_killed_controller_is_restarted_and_the_flight_goes_on() {
    let _one = ONE_RIG_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("restart");
    let (mut child, run) = start(&dir, "rs", &policies(8.0));
    wait_until("processes.json", Duration::from_secs(30), || {
        run.join("processes.json").is_file()
    });
    let outer = kill_at(&run, "outer-loop", 2000);
    wait_replaced(&run, "outer-loop", outer);
    let inner = kill_at(&run, "inner-loop", 3500);
    wait_replaced(&run, "inner-loop", inner);
    let code = wait_exit(&mut child, Duration::from_secs(120));
    let sum = summary(&run);
    assert_eq!(code, Some(0), "{sum}");
    assert_eq!(sum["ok"], true);
    assert_eq!(num(&sum, "/restarts"), 2.0);
    for p in ["outer-loop", "inner-loop"] {
        let r = &sum["timing"][p]["restarts"];
        assert_eq!(r.as_array().unwrap().len(), 1, "{p}: {r}");
        assert!(r[0]["cause"].as_str().unwrap().contains("SIGKILL"), "{r}");
        assert!(r[0]["ready_after_ms"].as_f64().unwrap() > 0.0, "{r}");
    }
    // Both new instances ran to the end of the run: their last reports are FINISHED.
    assert_eq!(sum["timing"]["inner-loop"]["phase"], "finished");
    assert_eq!(sum["timing"]["outer-loop"]["phase"], "finished");
    // The plant ran every step through both restarts (rows the recorder could not keep up with
    // in realtime are counted as dropped, not lost silently), and the helix was tracked again
    // after the restarts: the error after 5 s (the last restart was at ~3.5 s) is that of an
    // undisturbed flight.
    assert_eq!(plant_steps(&sum), 8000.0, "{}", sum["timing"]["plant"]);
    assert_eq!(
        num(&sum, "/recorder/rows") + num(&sum, "/recorder/dropped_states"),
        8001.0
    );
    for axis in ["x", "y", "z"] {
        let mae = num(&sum, &format!("/tracking/mae_after_5s_m/{axis}"));
        assert!(mae < 0.05, "MAE {axis} after 5 s {mae} m");
    }
}

#[test]
fn a_failure_past_max_restarts_ends_the_run() {
    let _one = ONE_RIG_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("restart-exhausted");
    let (mut child, run) = start(&dir, "rx", &policies(8.0));
    wait_until("processes.json", Duration::from_secs(30), || {
        run.join("processes.json").is_file()
    });
    let first = kill_at(&run, "inner-loop", 1500);
    wait_replaced(&run, "inner-loop", first);
    kill_at(&run, "inner-loop", 3000);
    let code = wait_exit(&mut child, Duration::from_secs(120));
    assert_ne!(code, Some(0));
    let sum = summary(&run);
    assert_eq!(sum["ok"], false);
    assert_eq!(
        sum["failure"]["process"], "inner-loop",
        "{}",
        sum["failure"]
    );
    assert_eq!(num(&sum, "/restarts"), 1.0);
    // The run directory still holds the flight up to the failure.
    assert!(num(&sum, "/recorder/rows") > 3000.0);
}

//! Faults: a process killed mid-run is detected, the rest are stopped, the run directory keeps
//! what was recorded plus a `failure` section, the exit code is non-zero, and the next run
//! starts cleanly; a loop that hangs in lockstep aborts the run with a message naming it.
#![allow(clippy::unwrap_used, clippy::panic)] // test helpers; a failure is a failed test

use std::time::Duration;

use e2e::{
    f, i, pid_of, recorded_rows, run_scenario, scenario, scratch, signal, start, summary,
    wait_exit, wait_until,
};

#[test]
fn killing_any_process_fails_the_run_cleanly_and_the_next_run_starts() {
    let dir = scratch("kill");
    // A long run so that the kill lands mid-flight; the kill comes once rows are on disk.
    let text = scenario("helix-calm.toml", &[("run.duration_s", f(600.0))]);
    for victim in ["plant", "inner-loop", "outer-loop"] {
        let (mut child, run) = start(&dir, victim, &text);
        wait_until("processes.json", Duration::from_secs(30), || {
            run.join("processes.json").is_file()
        });
        wait_until("recorded rows", Duration::from_secs(60), || {
            recorded_rows(&run) > 2000
        });
        signal(pid_of(&run, victim), "-KILL");
        let code = wait_exit(&mut child, Duration::from_secs(30));
        assert_ne!(code, Some(0), "{victim}: rig exited 0 after a kill");
        let sum = summary(&run);
        assert_eq!(sum["ok"], false);
        assert_eq!(sum["failure"]["process"], victim, "{sum}");
        let cause = sum["failure"]["cause"].as_str().unwrap();
        assert!(
            cause.contains("signal: 9") || cause.contains("SIGKILL"),
            "{victim}: {cause}"
        );
        // Everything up to the failure is kept: the trajectory, the timing, the logs.
        assert!(recorded_rows(&run) > 2000, "{victim}: trajectory lost");
        assert!(run.join("timing.json").is_file());
        assert!(run.join("logs").join(format!("{victim}.log")).is_file());
    }
    // The next run starts cleanly at once.
    let ok = scenario("helix-calm.toml", &[("run.duration_s", f(1.0))]);
    let (r, _) = run_scenario(&dir, "after", &ok, &[], Duration::from_secs(60));
    assert!(
        r.output.status.success(),
        "run after the kills failed:\n{}",
        r.stderr()
    );
}

#[test]
fn a_hung_loop_in_lockstep_aborts_the_run_naming_it() {
    let dir = scratch("hang");
    let text = scenario(
        "helix-calm.toml",
        &[
            ("run.duration_s", f(600.0)),
            ("lockstep.answer_timeout_ms", i(300)),
        ],
    );
    let (mut child, run) = start(&dir, "hang", &text);
    wait_until("processes.json", Duration::from_secs(30), || {
        run.join("processes.json").is_file()
    });
    wait_until("recorded rows", Duration::from_secs(60), || {
        recorded_rows(&run) > 1000
    });
    let inner = pid_of(&run, "inner-loop");
    signal(inner, "-STOP");
    let code = wait_exit(&mut child, Duration::from_secs(60));
    assert_ne!(code, Some(0));
    let sum = summary(&run);
    assert_eq!(sum["ok"], false);
    let cause = sum["failure"]["cause"].as_str().unwrap();
    // The plant waits 2 × answer_timeout_ms for the inner loop (rig::ipc::PLANT_WAIT_FACTOR).
    assert!(
        cause.contains("no answer from inner-loop within 600 ms"),
        "{cause}"
    );
    // The stopped process was killed and reaped by the supervisor, not left behind.
    assert!(
        sum["notes"]
            .as_array()
            .unwrap()
            .iter()
            .any(|n| n.as_str().unwrap().contains("inner-loop")),
        "{sum}"
    );
}

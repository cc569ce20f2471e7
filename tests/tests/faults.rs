//! Faults: a process killed mid-run is detected, the rest are stopped, the run directory keeps
//! what was recorded plus a `failure` section, the exit code is non-zero, and the next run
//! starts cleanly; a loop that hangs in lockstep aborts the run with a message naming it.
#![allow(clippy::unwrap_used, clippy::panic)] // test helpers; a failure is a failed test

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use e2e::{binary, f, i, run_scenario, scenario, scratch, summary};

/// Starts `rig run` on `text` without waiting for it.
fn start(dir: &Path, name: &str, text: &str) -> (Child, std::path::PathBuf) {
    let file = dir.join(format!("{name}.toml"));
    std::fs::write(&file, text).unwrap();
    let out = dir.join(name);
    let prefix = format!("e2e_fault_{name}_{}_", std::process::id());
    let child = Command::new(binary("rig"))
        .args([
            "run",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--iox-prefix",
            &prefix,
            "--quiet",
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    (child, out)
}

/// Waits (bounded) until `cond` holds.
fn wait_until(what: &str, timeout: Duration, mut cond: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        assert!(t0.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Waits for the child with a watchdog; returns its exit code.
fn wait_exit(child: &mut Child, timeout: Duration) -> Option<i32> {
    let t0 = Instant::now();
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st.code();
        }
        if t0.elapsed() > timeout {
            let _ = child.kill();
            panic!("rig did not exit within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn pid_of(run: &Path, process: &str) -> u32 {
    let text = std::fs::read_to_string(run.join("processes.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v[process].as_u64().unwrap() as u32
}

fn signal(pid: u32, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {sig} {pid}");
}

fn recorded_rows(run: &Path) -> usize {
    std::fs::read_to_string(run.join("trajectory.csv"))
        .map_or(0, |t| t.lines().count().saturating_sub(1))
}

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
    assert!(
        cause.contains("no answer from inner-loop within 300 ms"),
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

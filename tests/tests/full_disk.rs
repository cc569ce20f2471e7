//! A full disk ends the run cleanly: the first failed write of `trajectory.csv` fails the run
//! naming it ("No space left on device"), every process is stopped, nothing hangs, and what was
//! written before stays readable (the CSV cut after its last whole row, `run.mcap` up to its
//! last whole chunk, read by the reference MCAP reader). Two ways to fill it:
//! `trajectory.csv` on `/dev/full` (no privilege needed), and the whole run directory on a
//! 1 MiB tmpfs in a mount namespace (`unshare`; where the machine does not permit one the test
//! says so, and under `QUADRIG_REQUIRE_NETNS`, which the test command sets, fails).
#![allow(clippy::unwrap_used, clippy::panic)] // test code: a failed unwrap is a failed test

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use e2e::{binary, f, iox_prefix, pid_of, python_peer, repo_root, rig, scenario, scratch, summary};

const WATCHDOG: Duration = Duration::from_secs(120);

/// Every process named in `processes.json` of `run` has ended.
fn all_stopped(run: &Path) -> bool {
    ["plant", "inner-loop", "outer-loop"]
        .iter()
        .all(|p| e2e::ended(pid_of(run, p)))
}

#[test]
fn a_csv_on_a_full_device_fails_the_run_naming_it_and_stops_everything() {
    let dir = scratch("full-device");
    let text = scenario("helix-calm.toml", &[("run.duration_s", f(20.0))]);
    let file = dir.join("full.toml");
    std::fs::write(&file, text).unwrap();
    let run = dir.join("run");
    std::fs::create_dir_all(&run).unwrap();
    std::os::unix::fs::symlink("/dev/full", run.join("trajectory.csv")).unwrap();
    let prefix = iox_prefix("full");
    let r = rig(
        &[
            "run",
            file.to_str().unwrap(),
            "--out",
            run.to_str().unwrap(),
            "--iox-prefix",
            &prefix,
            "--quiet",
        ],
        WATCHDOG,
    );
    assert!(!r.output.status.success());
    let err = r.stderr();
    assert!(
        err.contains("recording failed") && err.contains("No space left on device"),
        "{err}"
    );
    // the summary (on a disk with room) says the same, and the run ended early
    let s = summary(&run);
    let cause = s["failure"]["cause"].as_str().unwrap_or_default();
    assert!(cause.contains("No space left on device"), "{s}");
    assert!(s["duration_s"].as_f64().unwrap() < 20.0, "{s}");
    assert!(all_stopped(&run));
    // and how long stopping every process took after the failed write was seen (printed, not
    // bounded: a shared machine's timing is not the test's)
    let stopped = s["failure"]["stopped_after_s"].as_f64().unwrap();
    eprintln!(
        "every process stopped {:.1} ms after the failed write",
        stopped * 1e3
    );
    assert!(stopped >= 0.0, "{s}");
    e2e::clean(&dir);
}

#[test]
fn a_run_directory_that_fills_up_keeps_what_it_wrote() {
    let dir = scratch("full-tmpfs");
    let run = dir.join("run");
    std::fs::create_dir_all(&run).unwrap();
    let text = scenario("helix-calm.toml", &[("run.duration_s", f(20.0))]);
    let file = dir.join("tmpfs.toml");
    std::fs::write(&file, text).unwrap();
    if !e2e::mount_namespace_permitted() {
        return;
    }
    // the run directory on a 1 MiB tmpfs, seen only by this run's supervisor and processes;
    // what the run left there is copied out before the namespace (and the tmpfs) goes
    let copy = dir.join("copy");
    std::fs::create_dir_all(&copy).unwrap();
    let script = format!(
        "mount -t tmpfs -o size=1m tmpfs {run} || exit 99; {rig} run {file} --out {run} \
         --iox-prefix {prefix} --quiet; s=$?; cp -a {run}/. {copy}/; exit $s",
        run = run.display(),
        rig = binary("rig").display(),
        file = file.display(),
        prefix = iox_prefix("tmpfs"),
        copy = copy.display(),
    );
    let out = e2e::in_mount_namespace(&script, WATCHDOG, "a full run directory");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("No space left on device"), "{err}");
    assert!(err.contains("recording failed"), "{err}");
    // what was written stays readable: the CSV whole rows only, up to where the disk filled
    let csv = std::fs::read_to_string(copy.join("trajectory.csv")).unwrap();
    assert!(csv.ends_with('\n'), "trajectory.csv ends inside a row");
    let mut lines = csv.lines();
    let width = lines.next().unwrap().split(',').count();
    let rows: Vec<&str> = lines.collect();
    assert!(rows.len() > 100, "only {} rows", rows.len());
    for r in &rows {
        assert_eq!(r.split(',').count(), width, "a cut row: {r}");
    }
    let last_t: f64 = rows
        .last()
        .unwrap()
        .split(',')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert!(
        last_t < 20.0,
        "the run did not stop when the disk filled ({last_t} s)"
    );
    // and the recording up to its last whole chunk: messages the reference reader reads from
    // the start, the vehicle's state within half a second (two chunks) of the CSV's last row
    // (either file may be ahead: each loses what it had buffered), then the chunk the disk cut
    let python = python_peer("mcap");
    let read = Command::new(&python)
        .arg(repo_root().join("tests/py/mcap_prefix.py"))
        .arg(copy.join("run.mcap"))
        .output()
        .unwrap();
    assert!(
        read.status.success(),
        "{}",
        String::from_utf8_lossy(&read.stderr)
    );
    let m: serde_json::Value = serde_json::from_slice(&read.stdout).unwrap();
    assert!(m["messages"].as_u64().unwrap() > 1000, "{m}");
    assert!(m["topics"]["/state"].as_u64().unwrap() > 100, "{m}");
    let state_s = m["topic_last_ns"]["/state"].as_f64().unwrap() * 1e-9;
    assert!(
        (state_s - last_t).abs() < 0.5,
        "{m}: /state to {state_s} s against the CSV's {last_t} s"
    );
    assert!(!m["error"].is_null(), "a cut file read as whole: {m}");
    // and every process was stopped
    assert!(all_stopped(&copy));
    e2e::clean(&dir);
}

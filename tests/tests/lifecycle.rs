//! Nothing outlives its run: when the supervisor is killed outright (SIGKILL, as the OOM
//! killer does), every process of the run stops on its own, in lockstep and in realtime,
//! writes its run files and says in its log that the supervisor was lost; what it left in
//! shared memory is given back by `rig clean`, and a run that ends leaves nothing there.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::path::Path;
use std::time::Duration;

use e2e::{
    ended, f, pid_of, recorded_rows, s, scenario, scratch, signal, start, wait_exit, wait_until,
};

const PROCESSES: [&str; 3] = ["plant", "inner-loop", "outer-loop"];

/// The iceoryx2 prefix of this test process's runs named `name` that has a node counter in
/// `/dev/shm` (the e2e helpers make `e2e_<name>_<pid>_<n>_`).
fn shm_prefix_of_this_test(name: &str) -> Option<String> {
    let start = format!("e2e_{name}_{}_", std::process::id());
    std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.unwrap().file_name().into_string().ok())
        .filter(|n| n.starts_with(&start) && n.ends_with(".global_mgmt"))
        .find_map(|n| {
            let head = n.rsplit_once("_node.")?.0;
            Some(head[..head.len() - 40].to_owned())
        })
}

/// Every file of iceoryx2 (in `/dev/shm`, which holds its folder, and its default folder in the
/// temporary directory) whose name carries `prefix`.
fn iceoryx2_files(prefix: &str) -> Vec<String> {
    fn walk(dir: &Path, prefix: &str, out: &mut Vec<String>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let path = e.path();
            if e.file_name().to_string_lossy().contains(prefix) {
                out.push(path.display().to_string());
            }
            if path.is_dir() {
                walk(&path, prefix, out);
            }
        }
    }
    let mut out = Vec::new();
    walk(Path::new("/dev/shm"), prefix, &mut out);
    walk(&std::env::temp_dir().join("iceoryx2"), prefix, &mut out);
    out
}

#[test]
fn a_run_leaves_nothing_in_shared_memory() {
    let dir = scratch("lifecycle-clean-end");
    // GIVEN a run that ends, in lockstep and in realtime
    for mode in ["lockstep", "realtime"] {
        let text = scenario(
            "helix-calm.toml",
            &[("run.duration_s", f(1.0)), ("run.mode", s(mode))],
        );
        let (r, _) = e2e::run_scenario(&dir, "shm-ends", &text, &[], Duration::from_secs(120));
        assert!(r.output.status.success(), "{mode}: {}", r.stderr());
    }
    // THEN nothing of its prefix is left
    assert_eq!(shm_prefix_of_this_test("shm-ends"), None);
    let start = format!("e2e_shm-ends_{}_", std::process::id());
    assert_eq!(iceoryx2_files(&start), Vec::<String>::new());
}

fn kill_the_supervisor_of(mode: &str, dir: &Path) {
    let text = scenario(
        "helix-calm.toml",
        &[("run.duration_s", f(120.0)), ("run.mode", s(mode))],
    );
    let (mut child, run) = start(dir, mode, &text);
    wait_until("processes.json", Duration::from_secs(60), || {
        run.join("processes.json").is_file()
    });
    wait_until("recorded rows", Duration::from_secs(60), || {
        recorded_rows(&run) > 500
    });
    let pids = PROCESSES.map(|p| pid_of(&run, p));
    signal(child.id(), "-KILL");
    let _ = wait_exit(&mut child, Duration::from_secs(10));
    // No bound on how fast: the watchdog only stops a test whose processes fly on.
    wait_until(
        "every process of the run to stop",
        Duration::from_secs(30),
        || pids.iter().all(|&p| ended(p)),
    );
    for p in PROCESSES {
        let log = std::fs::read_to_string(run.join("logs").join(format!("{p}.log"))).unwrap();
        assert!(
            log.contains("the supervisor was lost"),
            "{mode}: {p} did not say why it stopped:\n{log}"
        );
        // what a process writes when it stops is there
        assert!(
            run.join(format!("histograms-{p}.json")).is_file(),
            "{mode}: {p} wrote no histograms"
        );
    }
    // what the dead run left in shared memory is given back by `rig clean`, through iceoryx2
    let prefix = shm_prefix_of_this_test(mode).unwrap(); // the killed run left it behind
    let r = e2e::rig(&["clean", &prefix], Duration::from_secs(60));
    assert!(r.output.status.success(), "{}", r.stderr());
    assert_eq!(iceoryx2_files(&prefix), Vec::<String>::new(), "{mode}");
    // `rig report` on the run says what happened
    let r = e2e::rig(&["report", run.to_str().unwrap()], Duration::from_secs(60));
    assert!(r.output.status.success(), "{}", r.stderr());
    let text = String::from_utf8_lossy(&r.output.stdout);
    assert!(
        text.contains("the supervisor was lost") && text.contains("rows, up to t ="),
        "{mode}: {text}"
    );
}

#[test]
fn the_run_stops_when_its_supervisor_is_killed() {
    let dir = scratch("lifecycle-supervisor-killed");
    for mode in ["lockstep", "realtime"] {
        kill_the_supervisor_of(mode, &dir);
    }
}

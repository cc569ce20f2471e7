//! End to end, lockstep in one process: `rig bench lockstep` flies a shortened helix through
//! the real processes and through the same stages in one process, for PSMC–LQR and PD–PD, and
//! the two `trajectory.csv` files are byte-identical (the test compares them itself). A change
//! of the order in which the executor steps plant, outer and inner loop on one side only fails
//! here. Walls and ratios are printed by the bench, never asserted.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::path::Path;
use std::time::Duration;

use e2e::{f, i, rig, s, scenario, scratch};

const WATCHDOG: Duration = Duration::from_secs(180);

/// The tests of this file run one at a time: each starts a rig of its own.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Runs `rig bench lockstep` on `text` (one round) in `dir` and checks both pairs.
fn bench_and_compare(dir: &Path, text: &str) {
    let file = dir.join("scenario.toml");
    std::fs::write(&file, text).unwrap();
    let (out, json) = (dir.join("bench"), dir.join("bench-lockstep.json"));
    let run = rig(
        &[
            "bench",
            "lockstep",
            file.to_str().unwrap(),
            "--rounds",
            "1",
            "--out",
            out.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
        ],
        WATCHDOG,
    );
    println!("{}", String::from_utf8_lossy(&run.output.stdout));
    assert!(
        run.output.status.success(),
        "bench failed:\n{}",
        run.stderr()
    );
    let table: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for pair in ["psmc-lqr", "pd-pd"] {
        let round = out.join(pair).join("round-1");
        let rig_csv = std::fs::read(round.join("rig").join("trajectory.csv")).unwrap();
        let in_csv = std::fs::read(round.join("in-process").join("trajectory.csv")).unwrap();
        // 2 s at 1 kHz, both ends included, plus the header.
        assert_eq!(rig_csv.iter().filter(|&&b| b == b'\n').count(), 2002);
        assert!(
            rig_csv == in_csv,
            "{pair}: the in-process trajectory differs from the rig's ({})",
            table["pairs"][pair]["rounds"][0]["trajectory"]
        );
        assert_eq!(table["pairs"][pair]["identical"], true, "{pair}");
        assert!(table["pairs"][pair]["ratio"].as_f64().unwrap() > 0.0);
    }
    assert!(table["load_average"].get("before").is_some());
}

#[test]
fn the_in_process_run_flies_the_rigs_trajectory_for_both_pairs() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("inproc-helix");
    let text = scenario("helix-calm.toml", &[("run.duration_s", f(2.0))]);
    bench_and_compare(&dir, &text);
}

#[test]
fn injected_faults_reach_the_same_cycles_in_one_process() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("inproc-faults");
    let mut text = scenario("helix-calm.toml", &[("run.duration_s", f(2.0))]);
    // A poisoned setpoint (outer cycle 30), a poisoned command (inner cycle 301) and a poisoned
    // state (plant step 1200): each rejected where it arrives, each changing the trajectory
    // from that cycle on — in both runs alike.
    let inject = |process: &str, cycle: i64| {
        let mut t = toml::Table::new();
        t.insert("process".into(), s(process).unwrap());
        t.insert("cycle".into(), i(cycle).unwrap());
        t.insert("fault".into(), s("nan-output").unwrap());
        toml::Value::Table(t)
    };
    let mut doc: toml::Table = text.parse().unwrap();
    doc.insert(
        "inject".into(),
        toml::Value::Array(vec![
            inject("outer-loop", 30),
            inject("inner-loop", 301),
            inject("plant", 1200),
        ]),
    );
    text = toml::to_string(&doc).unwrap();
    bench_and_compare(&dir, &text);
}

/// GIVEN a noisy, late state (the MPC's observer then measures every state it is shown between
/// its steps, not only the one it steps on)
/// THEN the processes show it the same states as the one-process run: the trajectories are
/// byte-identical.
#[test]
fn the_states_between_the_outer_loops_steps_reach_it_alike_in_one_process() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("inproc-sensing");
    let sensing: toml::Value = toml::from_str(
        "seed = 3\ndelay_ms = 4.0\nposition_noise_m = 0.02\nvelocity_noise_m_s = 0.05\n\
         attitude_noise_rad = 0.005\nrate_noise_rad_s = 0.02\n",
    )
    .unwrap();
    let text = scenario(
        "helix-calm.toml",
        &[("run.duration_s", f(2.0)), ("sensing", Some(sensing))],
    );
    bench_and_compare(&dir, &text);
}

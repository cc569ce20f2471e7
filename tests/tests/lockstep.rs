//! End to end, lockstep: the three real processes fly a shortened helix over iceoryx2; the
//! tracking error stays under a stated bound and two runs are byte-identical.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::time::Duration;

use e2e::{f, num, rig, run_scenario, s, scenario, scratch, summary};

const WATCHDOG: Duration = Duration::from_secs(120);

#[test]
fn pd_flies_the_helix_and_two_runs_are_byte_identical() {
    let dir = scratch("pd-helix");
    let text = scenario(
        "helix-calm.toml",
        &[
            ("run.duration_s", f(8.0)),
            ("outer.controller", s("pd")),
            ("inner.controller", s("pd")),
        ],
    );
    let (a, run_a) = run_scenario(&dir, "a", &text, &[], WATCHDOG);
    assert!(a.output.status.success(), "run a failed:\n{}", a.stderr());
    let (b, run_b) = run_scenario(&dir, "b", &text, &[], WATCHDOG);
    assert!(b.output.status.success(), "run b failed:\n{}", b.stderr());

    let csv_a = std::fs::read(run_a.join("trajectory.csv")).unwrap();
    let csv_b = std::fs::read(run_b.join("trajectory.csv")).unwrap();
    assert!(csv_a == csv_b, "lockstep runs differ");

    // One row per plant step (8 s at 1 kHz, both ends included), every value a number.
    let text = String::from_utf8(csv_a).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse::<f64>().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 8001);
    assert!(rows.iter().all(|r| r.len() == header.len()));
    assert_eq!(rows[8000][0], 8.0);

    // Stamps survive the trip: the setpoint in force at every row was computed by the outer
    // loop from the newest outer-tick state (every 20th plant step) — the state's sequence
    // number went plant → outer → inner → supervisor unchanged. (The last state ends the run
    // and is answered by nobody.)
    let seq = header.iter().position(|h| *h == "state_seq").unwrap();
    let src = header
        .iter()
        .position(|h| *h == "setpoint_source_seq")
        .unwrap();
    for r in &rows[..rows.len() - 1] {
        let k = r[seq] as u64;
        assert_eq!(r[src] as u64, k - k % 20, "row {k}");
    }

    let sum = summary(&run_a);
    assert_eq!(sum["ok"], true);
    assert_eq!(sum["mode"], "lockstep");
    assert_eq!(num(&sum, "/duration_s"), 8.0);
    assert_eq!(sum["controllers"]["outer"], "pd");
    assert_eq!(sum["controllers"]["inner"], "pd");
    // The 5 m start dominates the whole-run error; after 5 s the PD pair tracks to a few cm
    // (20 s run on this rig: 0.015 m in x and y). Bounds leave margin for the shorter run.
    for axis in ["x", "y"] {
        let e = num(&sum, &format!("/tracking/mae_after_5s_m/{axis}"));
        assert!(e < 0.08, "MAE after 5 s on {axis}: {e} m");
    }
    assert!(num(&sum, "/tracking/mae_after_5s_m/z") < 0.02);
    // The initial 5 m y offset is the largest error; the vehicle never strays beyond it.
    let max = num(&sum, "/tracking/max_err_m");
    assert!((5.0..5.2).contains(&max), "max error {max} m");
    // Every loop ran every cycle: 8000 plant steps, 4000 inner and 400 outer cycles.
    assert_eq!(num(&sum, "/timing/plant/cycles"), 8000.0);
    assert_eq!(num(&sum, "/timing/inner-loop/cycles"), 4000.0);
    assert_eq!(num(&sum, "/timing/outer-loop/cycles"), 400.0);
    assert_eq!(num(&sum, "/recorder/dropped_states"), 0.0);
    // `rig report` reads the summary the run wrote, both end-to-end paths included.
    let report = rig(&["report", run_a.to_str().unwrap()], WATCHDOG);
    assert!(report.output.status.success(), "{}", report.stderr());
    let text = String::from_utf8_lossy(&report.output.stdout);
    for path in ["state → inner → plant", "state → outer → inner → plant"] {
        assert!(
            text.lines().any(|l| l.trim_start().starts_with(path)),
            "no `{path}` line in the report:\n{text}"
        );
    }
    // One outer → inner → plant path per outer cycle (400 in 8 s).
    let paths = num(&sum, "/timing/e2e_outer_latency_us/count");
    assert!((390.0..=400.0).contains(&paths), "{paths} outer paths");
    for file in [
        "config.toml",
        "timing.json",
        "misses.csv",
        "histograms.json",
    ] {
        assert!(run_a.join(file).is_file(), "{file} missing");
    }
}

/// A short PD–PD lockstep run with `inject` (a TOML array, may be empty); the run directory,
/// and the scratch directory that holds it (removed when the test passes and drops it).
fn short_pd_run(name: &str, inject: &str) -> (std::path::PathBuf, e2e::Scratch) {
    let dir = scratch(name);
    let inject: toml::Table = format!("inject = [{inject}]").parse().unwrap();
    let text = scenario(
        "helix-calm.toml",
        &[
            ("run.duration_s", f(2.0)),
            ("outer.controller", s("pd")),
            ("inner.controller", s("pd")),
            ("inject", Some(inject["inject"].clone())),
        ],
    );
    let (r, run) = run_scenario(&dir, "a", &text, &[], WATCHDOG);
    assert!(r.output.status.success(), "run failed:\n{}", r.stderr());
    (run, dir)
}

#[test]
fn runs_started_at_once_from_one_test_process_keep_their_services_apart() {
    // GIVEN two lockstep runs started together from this process, both named "a" in their
    // own scratch directories (as the tests of a file are when cargo runs them in parallel)
    let runs =
        ["together-1", "together-2"].map(|name| std::thread::spawn(move || short_pd_run(name, "")));
    // THEN both fly to the end: each has its own iceoryx2 services (the prefix was the run's
    // name and the test process's id, so the second run found the first one's services)
    for r in runs {
        let (run, _dir) = r.join().unwrap();
        assert_eq!(num(&summary(&run), "/timing/plant/cycles"), 2000.0);
    }
}

/// The count of values in histogram `name` of `process` in `histograms.json`.
fn histogram_count(run: &std::path::Path, process: &str, name: &str) -> u64 {
    let text = std::fs::read_to_string(run.join("histograms.json")).unwrap();
    let h: serde_json::Value = serde_json::from_str(&text).unwrap();
    h[process][name]
        .as_array()
        .map_or(0, |b| b.iter().map(|b| b[1].as_u64().unwrap()).sum())
}

#[test]
fn lockstep_setpoint_hops_are_recorded() {
    // GIVEN a 2 s lockstep run: the outer loop publishes 100 setpoints (50 Hz), the inner
    // loop receives every one of them
    let (run, _dir) = short_pd_run("setpoint-hop", "");
    // THEN the inner loop's setpoint hop histogram holds one sample per setpoint received
    // (it used to be swapped out and back around every step, so it stayed empty)
    let n = histogram_count(&run, "inner-loop", "setpoint_hop");
    assert!((100..=101).contains(&n), "{n} setpoint hops");
}

#[test]
fn the_plant_compute_time_excludes_its_wait_for_the_inner_loop() {
    // GIVEN three inner-loop cycles made 40 ms long while the plant waits for their commands
    let (run, _dir) = short_pd_run(
        "plant-compute",
        r#"{ process = "inner-loop", cycle = 100, fault = "overrun", busy_us = 40000 },
           { process = "inner-loop", cycle = 300, fault = "overrun", busy_us = 40000 },
           { process = "inner-loop", cycle = 500, fault = "overrun", busy_us = 40000 }"#,
    );
    // THEN the inner loop's compute shows them ...
    let long = |process: &str| {
        let text = std::fs::read_to_string(run.join("histograms.json")).unwrap();
        let h: serde_json::Value = serde_json::from_str(&text).unwrap();
        h[process]["compute"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|b| b[0].as_u64().unwrap() >= 30_000_000)
            .map(|b| b[1].as_u64().unwrap())
            .sum::<u64>()
    };
    let inner = long("inner-loop");
    assert!(inner >= 3, "{inner} inner-loop cycles of 30 ms or more");
    // ... and the plant's do not: its compute is its own step, not the wait (a stray
    // preemption of the machine may make one step long, not the three)
    let plant = long("plant");
    assert!(plant < 3, "{plant} plant steps of 30 ms or more");
}

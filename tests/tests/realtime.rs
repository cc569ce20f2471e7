//! End to end, realtime: a short run on absolute-deadline timers completes and reports its
//! duration and cycles. No timing bound is asserted (CI machines are shared and noisy).
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::path::Path;
use std::time::Duration;

use e2e::{f, num, plant_steps, run_scenario, s, scenario, scratch, summary};

/// The two realtime rigs of this file fly one after the other: two SCHED_FIFO rigs on this
/// machine's two cores disturb each other's timing, which the bench's exact cycle counts do not
/// allow for (its inner loop once counted 499 of 500 cycles beside the other run).
static ONE_RIG_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn a_short_realtime_run_completes_and_reports_its_duration() {
    let _one = ONE_RIG_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("realtime");
    let text = scenario(
        "helix-calm.toml",
        &[("run.duration_s", f(1.0)), ("run.mode", s("realtime"))],
    );
    let (r, run) = run_scenario(&dir, "rt", &text, &[], Duration::from_secs(60));
    assert!(
        r.output.status.success(),
        "realtime run failed:\n{}",
        r.stderr()
    );
    let sum = summary(&run);
    assert_eq!(sum["mode"], "realtime");
    assert_eq!(num(&sum, "/duration_s"), 1.0);
    // Wall time can only be longer than the simulated second on a real clock.
    assert!(num(&sum, "/wall_s") >= 1.0);
    // Every step of the second was flown, however far a stall of the machine slipped the grid
    // (CI: a stall gave the plant 1 020 cycles due, 20 of them skipped, for its 1 000 steps).
    assert_eq!(plant_steps(&sum), 1000.0, "{}", sum["timing"]["plant"]);
    assert!(num(&sum, "/timing/inner-loop/cycles") > 0.0);
    assert!(num(&sum, "/timing/outer-loop/cycles") > 0.0);
    assert!(sum["timing"]["plant"]["deadline_misses"].is_u64());
    // The plant received motor commands: state-to-actuation latency was measured.
    assert!(num(&sum, "/timing/e2e_latency_us/count") > 0.0);
}

#[test]
fn the_realtime_bench_counts_the_rig_and_a_bare_timer_over_the_same_window() {
    let _one = ONE_RIG_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("bench-realtime");
    let json = dir.join("bench-realtime.json");
    let r = e2e::rig(
        &[
            "bench",
            "realtime",
            "--seconds",
            "1",
            "--json",
            json.to_str().unwrap(),
        ],
        Duration::from_secs(90),
    );
    assert!(r.output.status.success(), "bench failed:\n{}", r.stderr());
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for key in ["rig_late_starts_per_10k", "baseline_late_starts_per_10k"] {
        let v = doc[key].as_f64().unwrap_or(f64::NAN);
        assert!(v.is_finite() && v >= 0.0, "{key} = {}", doc[key]);
    }
    // one bare timer per rig process, over the rig's own second and the plant periods a stall
    // slipped it by: as many cycles as it ran, the plant every planned step
    let slip = num(&doc, "/processes/plant/rig_skipped_cycles");
    for (p, cycles) in [
        ("plant", 1000.0),
        ("inner-loop", 500.0),
        ("outer-loop", 50.0),
    ] {
        let rig = num(&doc, &format!("/processes/{p}/rig_cycles"));
        let bare = num(&doc, &format!("/processes/{p}/baseline_cycles"));
        // Counted over the rig's window, whose ends a process sees a cycle early or late now
        // and then (seen for the inner loop: 499 and 501 of 500).
        let extra = slip * cycles / 1000.0;
        assert!(
            (rig - cycles - extra).abs() <= 1.0 + extra.fract(),
            "{p}: {rig} cycles, {cycles} planned and {extra} the plant's slip adds"
        );
        assert!(
            (bare - rig).abs() <= 1.0,
            "{p}: bare timer {bare} cycles, rig {rig}"
        );
    }
    assert!(doc["steal_percent"].is_number(), "{}", doc["steal_percent"]);
    // the bench keeps its run for the user to read (it prints where); the test does not
    if let Some(bench_dir) = doc["run_dir"].as_str().and_then(|d| Path::new(d).parent()) {
        e2e::clean(bench_dir);
    }
}

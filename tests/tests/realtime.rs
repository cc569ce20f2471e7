//! End to end, realtime: a short run on absolute-deadline timers completes and reports its
//! duration and cycles. No timing bound is asserted (CI machines are shared and noisy).
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::time::Duration;

use e2e::{f, num, run_scenario, s, scenario, scratch, summary};

#[test]
fn a_short_realtime_run_completes_and_reports_its_duration() {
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
    assert_eq!(num(&sum, "/timing/plant/cycles"), 1000.0);
    assert!(num(&sum, "/timing/inner-loop/cycles") > 0.0);
    assert!(num(&sum, "/timing/outer-loop/cycles") > 0.0);
    assert!(sum["timing"]["plant"]["deadline_misses"].is_u64());
    // The plant received motor commands: state-to-actuation latency was measured.
    assert!(num(&sum, "/timing/e2e_latency_us/count") > 0.0);
}

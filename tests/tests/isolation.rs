//! Two rigs at once on one machine do not see each other's data: two lockstep runs of
//! different scenarios in parallel each produce exactly the trajectory they produce alone.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::time::Duration;

use e2e::{f, run_scenario, s, scenario, scratch};

#[test]
fn two_rigs_in_parallel_do_not_see_each_others_data() {
    let dir = scratch("isolation");
    let calm = scenario("helix-calm.toml", &[("run.duration_s", f(4.0))]);
    let wind = scenario(
        "helix-wind.toml",
        &[("run.duration_s", f(4.0)), ("inner.controller", s("lqr"))],
    );
    let watchdog = Duration::from_secs(120);
    // Alone, one after the other.
    let (a, calm_alone) = run_scenario(&dir, "calm-alone", &calm, &[], watchdog);
    assert!(a.output.status.success(), "{}", a.stderr());
    let (b, wind_alone) = run_scenario(&dir, "wind-alone", &wind, &[], watchdog);
    assert!(b.output.status.success(), "{}", b.stderr());
    // Together, on the same cores at the same time.
    let (d1, d2) = (dir.to_path_buf(), dir.to_path_buf());
    let (c1, w1) = (calm.clone(), wind.clone());
    let t1 = std::thread::spawn(move || run_scenario(&d1, "calm-together", &c1, &[], watchdog));
    let t2 = std::thread::spawn(move || run_scenario(&d2, "wind-together", &w1, &[], watchdog));
    let (r1, calm_together) = t1.join().unwrap();
    let (r2, wind_together) = t2.join().unwrap();
    assert!(r1.output.status.success(), "{}", r1.stderr());
    assert!(r2.output.status.success(), "{}", r2.stderr());
    let read = |p: &std::path::Path| std::fs::read(p.join("trajectory.csv")).unwrap();
    assert!(
        read(&calm_alone) == read(&calm_together),
        "the calm run changed when run beside another rig"
    );
    assert!(
        read(&wind_alone) == read(&wind_together),
        "the wind run changed when run beside another rig"
    );
    assert!(read(&calm_alone) != read(&wind_alone));
}

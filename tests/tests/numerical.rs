//! NaN injection end to end (lockstep, so every count is exact): a NaN state from the plant, a
//! NaN motor command from the inner loop and a NaN setpoint from the outer loop each meet their
//! defined fallback, are counted once, and the flight goes on as if they had not happened.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::time::Duration;

use e2e::{f, num, run_scenario, scenario, scratch, summary};

/// `(x, y, z)` of every row of `trajectory.csv`.
fn positions(run: &std::path::Path) -> Vec<[f64; 3]> {
    let csv = std::fs::read_to_string(run.join("trajectory.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = |n: &str| header.iter().position(|h| *h == n).unwrap();
    let (x, y, z) = (col("x_m"), col("y_m"), col("z_m"));
    csv.lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|t| t.parse().unwrap()).collect();
            [v[x], v[y], v[z]]
        })
        .collect()
}

#[test]
fn nan_injection_meets_defined_fallbacks() {
    let dir = scratch("nan-injection");
    // Plant step 3000 (t = 3 s) publishes a NaN state; inner cycle 2000 (state 4000) a NaN
    // command; outer cycle 300 (state 6000) a NaN setpoint.
    let inject: toml::Table = r#"
        inject = [
            { process = "plant", cycle = 3000, fault = "nan-output" },
            { process = "inner-loop", cycle = 2000, fault = "nan-output" },
            { process = "outer-loop", cycle = 300, fault = "nan-output" },
        ]
    "#
    .parse()
    .unwrap();
    let base = [("run.duration_s", f(8.0))];
    let clean_text = scenario("helix-calm.toml", &base);
    let mut edits = base.to_vec();
    edits.push(("inject", Some(inject["inject"].clone())));
    let faulty_text = scenario("helix-calm.toml", &edits);
    let watchdog = Duration::from_secs(120);
    let (clean, clean_run) = run_scenario(&dir, "clean", &clean_text, &[], watchdog);
    assert!(clean.output.status.success(), "{}", clean.stderr());
    let (faulty, run) = run_scenario(&dir, "faulty", &faulty_text, &[], watchdog);
    assert!(faulty.output.status.success(), "{}", faulty.stderr());

    let sum = summary(&run);
    let clean_sum = summary(&clean_run);
    for p in ["plant", "inner-loop", "outer-loop"] {
        assert_eq!(
            num(&clean_sum, &format!("/timing/{p}/non_finite")),
            0.0,
            "{p}"
        );
    }
    // The NaN state: the outer loop (due at step 3000) and the inner loop each fall back once.
    assert_eq!(num(&sum, "/timing/outer-loop/non_finite"), 1.0);
    // The inner loop: the NaN state once, the NaN setpoint rejected once.
    assert_eq!(num(&sum, "/timing/inner-loop/non_finite"), 2.0);
    // The plant rejected the NaN command once and kept the one in force.
    assert_eq!(num(&sum, "/timing/plant/non_finite"), 1.0);
    // The NaN state is in the trajectory as it went over the wire, and only there; the
    // metrics leave it out.
    assert_eq!(num(&sum, "/recorder/non_finite_rows"), 1.0);
    let (a, b) = (positions(&clean_run), positions(&run));
    assert_eq!(a.len(), b.len());
    let bad: Vec<usize> = (0..b.len())
        .filter(|&i| b[i].iter().any(|v| !v.is_finite()))
        .collect();
    assert_eq!(bad, vec![3000]);
    assert!(num(&sum, "/tracking/rmse_m").is_finite());
    // Each fallback held the vehicle on course: the faulty flight stays within 5 cm of the
    // clean one at every step.
    let worst = (0..a.len())
        .filter(|&i| i != 3000)
        .map(|i| {
            (0..3)
                .map(|j| (a[i][j] - b[i][j]).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .fold(0.0, f64::max);
    assert!(
        worst < 0.05,
        "largest deviation from the clean run {worst} m"
    );
}

//! End to end, lockstep, the paper's controllers in the real processes: the LQR inner loop
//! with the PD outer loop, PSMC with the PD inner loop, and the full PSMC–LQR pair fly the calm
//! helix within stated bounds, with every setpoint inside the thrust and tilt limits.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::path::Path;
use std::time::Duration;

use e2e::{Scratch, f, num, run_scenario, s, scenario, scratch, summary};

const WATCHDOG: Duration = Duration::from_secs(180);

/// Column index of `name` in trajectory.csv.
fn col(header: &[&str], name: &str) -> usize {
    header.iter().position(|h| *h == name).unwrap()
}

/// Checks every recorded setpoint against the thrust range and the tilt limit.
fn assert_setpoints_within_limits(run: &Path, max_thrust_n: f64, tilt_limit_deg: f64) {
    let text = std::fs::read_to_string(run.join("trajectory.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let (thrust, roll, pitch) = (
        col(&header, "sp_thrust_n"),
        col(&header, "sp_roll_rad"),
        col(&header, "sp_pitch_rad"),
    );
    let mut checked = 0;
    for line in lines {
        let v: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
        let t = v[thrust];
        assert!(
            (0.0..=max_thrust_n + 1e-9).contains(&t),
            "thrust {t} N out of range at t = {}",
            v[0]
        );
        // Tilt of the body z axis for a ZYX attitude: cos(tilt) = cos(roll) cos(pitch).
        let tilt = (v[roll].cos() * v[pitch].cos()).acos().to_degrees();
        assert!(
            tilt <= tilt_limit_deg + 1e-6,
            "tilt {tilt}° over the limit at t = {}",
            v[0]
        );
        checked += 1;
    }
    assert!(checked > 1000);
}

/// Flies the paper set's calm helix with the pair; its summary, its run directory, and the
/// scratch directory that holds it (removed when the test passes and drops it).
fn fly(name: &str, outer: &str, inner: &str) -> (serde_json::Value, std::path::PathBuf, Scratch) {
    let dir = scratch(name);
    let text = scenario(
        "helix-calm.toml",
        &[
            ("run.duration_s", f(10.0)),
            // the paper's parameter set: these bounds are the reproduction's
            ("run.params", s("paper")),
            ("outer.controller", s(outer)),
            ("inner.controller", s(inner)),
        ],
    );
    let (r, run) = run_scenario(&dir, name, &text, &[], WATCHDOG);
    assert!(r.output.status.success(), "{name} failed:\n{}", r.stderr());
    (summary(&run), run, dir)
}

#[test]
fn lqr_inner_with_pd_outer_flies_the_calm_helix() {
    let (sum, run, _dir) = fly("lqr-pd", "pd", "lqr");
    assert_eq!(sum["controllers"]["inner"], "lqr_full");
    // 20 s run on this rig: 0.023 m in x and y after 5 s.
    for axis in ["x", "y"] {
        let e = num(&sum, &format!("/tracking/mae_after_5s_m/{axis}"));
        assert!(e < 0.08, "MAE after 5 s on {axis}: {e} m");
    }
    assert!(num(&sum, "/tracking/mae_after_5s_m/z") < 0.02);
    assert_eq!(num(&sum, "/timing/inner-loop/fallbacks"), 0.0);
    assert_setpoints_within_limits(&run, 27.2, 40.0);
}

#[test]
fn psmc_outer_with_pd_inner_flies_the_calm_helix() {
    let (sum, run, _dir) = fly("psmc-pd", "psmc", "pd");
    assert_eq!(sum["controllers"]["outer"], "psmc");
    // 20 s run on this rig: x 0.025, y 0.036 m after 5 s.
    for axis in ["x", "y"] {
        let e = num(&sum, &format!("/tracking/mae_after_5s_m/{axis}"));
        assert!(e < 0.1, "MAE after 5 s on {axis}: {e} m");
    }
    assert!(num(&sum, "/tracking/mae_after_5s_m/z") < 0.02);
    // Every QP of the run was solved: no fallback plan was needed in calm air.
    assert_eq!(num(&sum, "/timing/outer-loop/fallbacks"), 0.0);
    assert_setpoints_within_limits(&run, 27.2, 40.0);
}

#[test]
fn psmc_lqr_flies_the_calm_helix_deterministically() {
    let (sum, run, _dir) = fly("psmc-lqr", "psmc", "lqr");
    assert_eq!(sum["controllers"]["outer"], "psmc");
    assert_eq!(sum["controllers"]["inner"], "lqr_full");
    for axis in ["x", "y"] {
        let e = num(&sum, &format!("/tracking/mae_after_5s_m/{axis}"));
        assert!(e < 0.1, "MAE after 5 s on {axis}: {e} m");
    }
    assert!(num(&sum, "/tracking/mae_after_5s_m/z") < 0.02);
    assert_setpoints_within_limits(&run, 27.2, 40.0);
    // The seeded swarm makes the whole pair reproducible across processes.
    let (_, again, _again_dir) = fly("psmc-lqr-2", "psmc", "lqr");
    let a = std::fs::read(run.join("trajectory.csv")).unwrap();
    let b = std::fs::read(again.join("trajectory.csv")).unwrap();
    assert!(a == b, "two PSMC–LQR lockstep runs differ");
}

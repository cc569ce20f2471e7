//! End to end, the `tuned` parameter set through the real processes: tuned MPC–LQR keeps the
//! helix in the Table 3 wind at every Monte Carlo phase of the paper's Table 5 experiment (the
//! same seeded draws), and tuned PSMC–LQR flies a second trajectory, the figure-eight in the
//! same wind, with the same parameters. (Tuned PSMC–LQR is not asserted at every phase: at one
//! of the ten it loses the helix, 12.4 m after 5 s, measured: `docs/measurements.md`, "Tracking".)
#![allow(clippy::unwrap_used, clippy::panic)] // test code: a failed unwrap is a failed test

use std::time::Duration;

use e2e::{num, repo_root, run_experiment, run_scenario, s, scenario, scratch, summary};

const WATCHDOG: Duration = Duration::from_secs(1200);

/// Column `name` of every data row of a `results.csv` (no field here holds a comma).
fn column(text: &str, name: &str) -> Vec<String> {
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let i = header.iter().position(|h| *h == name).unwrap();
    lines
        .map(|l| l.split(',').nth(i).unwrap().to_owned())
        .collect()
}

#[test]
fn tuned_mpc_lqr_and_psmc_lqr_keep_the_helix_at_every_table5_wind_phase() {
    // GIVEN the helix in the Table 3 wind with the ten wind phase triples of Table 5 (seed 2025)
    let dir = scratch("tracking-mc");
    let base = repo_root().join("configs").join("helix-wind.toml");
    let file = dir.join("mc.toml");
    std::fs::write(
        &file,
        format!(
            r#"name = "tuned-mc"
duration_s = 20.0
params = ["tuned"]

[[scenarios]]
name = "wind"
base = {base:?}

[monte_carlo]
runs = 10
rng = "pcg64"
seed = 2025
draw = "wind-phases"

[[pairs]]
label = "MPC–LQR"
outer = "mpc"
inner = "lqr"

[[pairs]]
label = "PSMC–LQR"
outer = "psmc"
inner = "lqr"
"#,
            base = base.display().to_string()
        ),
    )
    .unwrap();
    // WHEN the tuned MPC–LQR and PSMC–LQR fly all ten
    let out = dir.join("out");
    let r = run_experiment(&file, &out, WATCHDOG);
    assert!(
        r.output.status.success(),
        "rig experiment failed:\n{}",
        r.stderr()
    );
    // THEN no run loses the helix: after the 5 s transient the error never reaches 1 m, nor
    // its RMSE 0.5 m
    let text = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let cases = column(&text, "case");
    assert_eq!(cases.len(), 20, "{text}");
    for ((case, max), rmse) in cases
        .iter()
        .zip(column(&text, "max_err_after_5s_m"))
        .zip(column(&text, "rmse_after_5s_m"))
    {
        let (max, rmse): (f64, f64) = (max.parse().unwrap(), rmse.parse().unwrap());
        println!("{case}: max error after 5 s {max:.4} m, RMSE {rmse:.4} m");
        assert!(max < 1.0, "{case}: max error after 5 s {max} m");
        assert!(rmse < 0.5, "{case}: RMSE after 5 s {rmse} m");
    }
    assert!(column(&text, "params").iter().all(|p| p == "tuned"));
    e2e::clean(&dir);
}

#[test]
fn tuned_psmc_lqr_flies_the_figure_eight_in_wind() {
    // GIVEN the second shipped trajectory, flown with the same tuned set as the helix
    let dir = scratch("tracking-eight");
    let text = scenario("lemniscate-wind.toml", &[]);
    let (r, run) = run_scenario(&dir, "eight", &text, &[], WATCHDOG);
    assert!(r.output.status.success(), "{}", r.stderr());
    let s = summary(&run);
    // THEN it tracks within 2 cm per axis after the climb to the figure (measured 2.6 / 2.5 /
    // 8.3 mm)
    for axis in ["x", "y", "z"] {
        let e = num(&s, &format!("/tracking/mae_after_5s_m/{axis}"));
        assert!(e < 0.02, "MAE after 5 s on {axis}: {e} m");
    }
    e2e::clean(&dir);
}

#[test]
fn the_offset_free_mpc_flies_a_vehicle_heavier_than_it_is_told() {
    // GIVEN the helix in wind flown by a plant 20 % heavier than the controllers' model
    let dir = scratch("tracking-heavy");
    let after_5s = |edits: &[(&str, Option<toml::Value>)], run_name: &str| {
        let text = scenario("helix-wind-heavy.toml", edits);
        let (r, run) = run_scenario(&dir, run_name, &text, &[], WATCHDOG);
        assert!(r.output.status.success(), "{}", r.stderr());
        let s = summary(&run);
        ["x", "y", "z"].map(|a| num(&s, &format!("/tracking/mae_after_5s_m/{a}")))
    };
    // WHEN tuned PSMC–LQR flies it, and the PD baseline for contrast
    let psmc = after_5s(&[], "heavy-psmc");
    let pd = after_5s(
        &[("outer.controller", s("pd")), ("inner.controller", s("pd"))],
        "heavy-pd",
    );
    println!("after 5 s: PSMC-LQR {psmc:?} m, PD {pd:?} m");
    // THEN the disturbance observer takes the missing weight as a force and the MPC tracks
    // within 1 cm per axis after the transient (measured 2.9 / 2.1 / 3.3 mm), while PD sags
    // by the weight it does not know of (measured 0.33 m in z)
    for (a, e) in psmc.iter().enumerate() {
        assert!(*e < 0.01, "PSMC-LQR MAE after 5 s, axis {a}: {e} m");
    }
    assert!(
        pd[2] > 0.1,
        "PD's z error {} m: is the mismatch applied?",
        pd[2]
    );
    e2e::clean(&dir);
}

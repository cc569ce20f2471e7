//! The scenarios beyond the paper's helix, through the real processes: the minimum-snap
//! waypoint flight in gusts and the helix in Dryden turbulence are flown by the tuned set
//! (the same parameters as every scenario) within stated bounds; turbulence runs are
//! byte-identical in lockstep with the same seed and differ with another; what the loops see
//! under `[sensing]` is not what is recorded (a biased position shows as the same offset of
//! the true track); and each bad input of the new sections is refused by `rig check` before
//! anything starts, naming its key.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::time::Duration;

use e2e::{f, i, num, rig, run_scenario, s, scenario, scratch, summary};

/// Scenario edits: dotted key, value (`None` removes it).
type Edits = Vec<(&'static str, Option<toml::Value>)>;

fn run(dir: &std::path::Path, name: &str, text: &str) -> std::path::PathBuf {
    let (r, run) = run_scenario(dir, name, text, &[], Duration::from_secs(300));
    assert!(r.output.status.success(), "{name}: {}", r.stderr());
    run
}

#[test]
fn the_tuned_set_flies_the_waypoints_in_gusts_and_the_helix_in_turbulence() {
    let dir = scratch("scenarios-fly");
    for (base, bound_m) in [
        // the waypoint flight starts on its first waypoint: no transient to forgive
        ("waypoints-gusts.toml", 0.02),
        // the helix starts 5 m off: judged after 5 s, as every helix
        ("helix-dryden.toml", 0.02),
    ] {
        for (outer, inner) in [("psmc", "lqr"), ("mpc", "lqr")] {
            let name = format!("{}-{outer}", base.trim_end_matches(".toml"));
            let text = scenario(
                base,
                &[
                    ("outer.controller", s(outer)),
                    ("inner.controller", s(inner)),
                ],
            );
            let sum = summary(&run(&dir, &name, &text));
            let max_after = num(&sum, "/tracking/max_err_after_5s_m");
            let rmse_after = num(&sum, "/tracking/rmse_after_5s_m");
            eprintln!(
                "{name}: max error after 5 s {max_after:.4} m, RMSE after 5 s {rmse_after:.4} m"
            );
            assert!(
                max_after < bound_m,
                "{name}: max error after 5 s {max_after} m (bound {bound_m} m)"
            );
        }
    }
}

#[test]
fn turbulence_is_byte_identical_with_its_seed_and_differs_with_another() {
    let dir = scratch("scenarios-seed");
    let short = |seed: i64| {
        scenario(
            "helix-dryden.toml",
            &[("run.duration_s", f(3.0)), ("air.turbulence.seed", i(seed))],
        )
    };
    let csv = |name: &str, text: &str| {
        std::fs::read(run(&dir, name, text).join("trajectory.csv")).unwrap()
    };
    let a = csv("a", &short(11));
    let b = csv("b", &short(11));
    let c = csv("c", &short(12));
    assert!(a == b, "same seed, different trajectories");
    assert!(a != c, "another seed, the same trajectory");
}

/// `[sensing]` with position noise `noise_m`, an x bias `bias_m` and a 4 ms delay, as edits.
fn sensing(seed: i64, noise_m: f64, bias_m: f64) -> Option<toml::Value> {
    let mut t = toml::Table::new();
    let v3 = |x: f64| toml::Value::try_from([x, 0.0, 0.0]).unwrap();
    t.insert("seed".into(), toml::Value::Integer(seed));
    t.insert("delay_ms".into(), toml::Value::Float(4.0));
    t.insert("position_noise_m".into(), toml::Value::Float(noise_m));
    t.insert("position_bias_m".into(), v3(bias_m));
    t.insert("velocity_noise_m_s".into(), toml::Value::Float(noise_m));
    t.insert("velocity_bias_m_s".into(), v3(0.0));
    t.insert("attitude_noise_rad".into(), toml::Value::Float(0.001));
    t.insert("attitude_bias_rad".into(), v3(0.0));
    t.insert("rate_noise_rad_s".into(), toml::Value::Float(0.002));
    t.insert("rate_bias_rad_s".into(), v3(0.0));
    Some(toml::Value::Table(t))
}

#[test]
fn the_loops_fly_what_they_sense_and_the_record_keeps_the_truth() {
    let dir = scratch("scenarios-sensing");
    // GIVEN the calm helix, the loops seeing x 0.3 m too large (plus noise and a delay)
    let text = scenario("helix-calm.toml", &[("sensing", sensing(5, 0.005, 0.3))]);
    let sum = summary(&run(&dir, "biased", &text));
    // THEN the true track sits 0.3 m short in x (the loops hold the sensed x on the
    // reference), and y and z are flown as without the bias
    let x = num(&sum, "/tracking/mae_after_5s_m/x");
    let y = num(&sum, "/tracking/mae_after_5s_m/y");
    let mean_x = num(&sum, "/tracking/mean_m/x");
    eprintln!("biased sensing: MAE after 5 s x {x:.4} m, y {y:.4} m, mean x error {mean_x:.4} m");
    assert!((x - 0.3).abs() < 0.02, "x {x}");
    assert!(y < 0.02, "y {y}");
    // AND noise runs are byte-identical with their seed and differ with another
    let short = |seed| {
        scenario(
            "helix-calm.toml",
            &[
                ("run.duration_s", f(2.0)),
                ("sensing", sensing(seed, 0.01, 0.0)),
            ],
        )
    };
    let csv = |name: &str, text: &str| {
        std::fs::read(run(&dir, name, text).join("trajectory.csv")).unwrap()
    };
    let (a, b, c) = (
        csv("n1", &short(1)),
        csv("n1b", &short(1)),
        csv("n2", &short(2)),
    );
    assert!(a == b, "same seed, different trajectories");
    assert!(a != c, "another seed, the same trajectory");
}

/// `[sensing]` at the levels a vehicle's sensors give (σ 2 cm, 5 cm/s, 5 mrad, 0.02 rad/s,
/// 4 ms late), as edits.
fn vehicle_sensing(seed: i64) -> Option<toml::Value> {
    let mut t = toml::Table::new();
    let zero = toml::Value::try_from([0.0, 0.0, 0.0]).unwrap();
    t.insert("seed".into(), toml::Value::Integer(seed));
    t.insert("delay_ms".into(), toml::Value::Float(4.0));
    for (key, sigma, bias) in [
        ("position_noise_m", 0.02, "position_bias_m"),
        ("velocity_noise_m_s", 0.05, "velocity_bias_m_s"),
        ("attitude_noise_rad", 0.005, "attitude_bias_rad"),
        ("rate_noise_rad_s", 0.02, "rate_bias_rad_s"),
    ] {
        t.insert(key.into(), toml::Value::Float(sigma));
        t.insert(bias.into(), zero.clone());
    }
    Some(toml::Value::Table(t))
}

/// GIVEN the tuned MPC–LQR on the calm figure-eight, its loops seeing a vehicle's noisy and
/// late state (before the outer loop's observer was told the noise and the delay, this run
/// erred 64 / 59 / 33 mm after 5 s, with one excursion of 1.15 m)
/// THEN after 5 s it tracks within 1 cm per axis and never strays 5 cm, and PD–PD on the
/// same sensing is no better on any axis (z was, 3.6–4.8 mm against 5–6, until the observer
/// measured every state it is given and not one in twenty).
#[test]
fn the_tuned_mpc_holds_centimetres_on_a_noisy_late_state() {
    let dir = scratch("scenarios-noisy");
    let fly = |outer: &str, inner: &str| {
        let text = scenario(
            "lemniscate-calm.toml",
            &[
                ("outer.controller", s(outer)),
                ("inner.controller", s(inner)),
                ("sensing", vehicle_sensing(1)),
            ],
        );
        summary(&run(&dir, &format!("{outer}-{inner}"), &text))
    };
    let mpc = fly("mpc", "lqr");
    let pd = fly("pd", "pd");
    let max = num(&mpc, "/tracking/max_err_after_5s_m");
    for axis in ["x", "y", "z"] {
        let m = num(&mpc, &format!("/tracking/mae_after_5s_m/{axis}"));
        let p = num(&pd, &format!("/tracking/mae_after_5s_m/{axis}"));
        eprintln!("noisy sensing, MAE after 5 s {axis}: MPC-LQR {m:.4} m, PD-PD {p:.4} m");
        assert!(m < 0.01, "{axis}: {m}");
        assert!(m < p, "{axis}: MPC-LQR {m} against PD-PD {p}");
    }
    eprintln!("noisy sensing, MPC-LQR largest error after 5 s {max:.4} m");
    assert!(max < 0.05, "max {max}");
}

#[test]
fn a_csv_track_next_to_the_scenario_is_flown_and_a_bad_one_is_refused_naming_line_and_column() {
    let dir = scratch("scenarios-csv");
    // a circle of radius 2 m at 2 m height, sampled every 0.5 s with its velocities
    let mut csv = String::from("# a sampled circle\nt_s,x_m,y_m,z_m,vx_m_s,vy_m_s,vz_m_s\n");
    let w = 0.5;
    for k in 0..=40 {
        let t = f64::from(k) * 0.5;
        let (s_, c) = (w * t).sin_cos();
        let ramp = (t / 2.0).min(1.0); // climb to 2 m over the first 2 s
        csv.push_str(&format!(
            "{t},{},{},{},{},{},{}\n",
            2.0 * c - 2.0,
            2.0 * s_,
            2.0 * ramp,
            -2.0 * w * s_,
            2.0 * w * c,
            if t < 2.0 { 1.0 } else { 0.0 }
        ));
    }
    std::fs::write(dir.join("circle.csv"), &csv).unwrap();
    let mut reference = toml::Table::new();
    reference.insert("kind".into(), toml::Value::String("csv".into()));
    reference.insert("file".into(), toml::Value::String("circle.csv".into()));
    reference.insert("yaw_rad".into(), toml::Value::Float(0.0));
    let text = scenario(
        "helix-calm.toml",
        &[("reference", Some(toml::Value::Table(reference.clone())))],
    );
    let sum = summary(&run(&dir, "csv", &text));
    let max_after = num(&sum, "/tracking/max_err_after_5s_m");
    eprintln!("csv circle: max error after 5 s {max_after:.4} m");
    assert!(max_after < 0.08, "max error after 5 s {max_after} m");
    // an experiment on that scenario finds the track beside the scenario, not beside the
    // case's copy of it in the report directory
    std::fs::create_dir_all(dir.join("experiments")).unwrap();
    std::fs::write(dir.join("circle.toml"), &text).unwrap();
    let exp = dir.join("experiments").join("circle.toml");
    std::fs::write(
        &exp,
        "name = \"circle\"\nduration_s = 6.0\nparams = [\"tuned\"]\n\
         [[scenarios]]\nname = \"csv\"\nbase = \"../circle.toml\"\n\
         [[pairs]]\nlabel = \"PD\"\nouter = \"pd\"\ninner = \"pd\"\n",
    )
    .unwrap();
    let r = e2e::run_experiment(
        &exp,
        &dir.join("circle-experiment"),
        Duration::from_secs(120),
    );
    assert!(r.output.status.success(), "{}", r.stderr());
    // a row out of order: refused before anything starts, naming the line and the column
    let bad = csv.replacen("\n1.5,", "\n0.2,", 1);
    std::fs::write(dir.join("bad.csv"), bad).unwrap();
    reference.insert("file".into(), toml::Value::String("bad.csv".into()));
    let file = dir.join("bad.toml");
    std::fs::write(
        &file,
        scenario(
            "helix-calm.toml",
            &[("reference", Some(toml::Value::Table(reference)))],
        ),
    )
    .unwrap();
    let r = rig(&["check", file.to_str().unwrap()], Duration::from_secs(30));
    assert!(!r.output.status.success());
    let err = r.stderr();
    assert!(
        err.contains("reference.file") && err.contains("line 6, column t_s"),
        "{err}"
    );
}

#[test]
fn bad_references_and_air_are_refused_naming_the_key() {
    let dir = scratch("scenarios-bad");
    let cases: Vec<(&str, Edits, &str)> = vec![
        (
            "unknown-kind",
            vec![("reference.kind", s("spiral"))],
            "spiral",
        ),
        (
            "one-waypoint",
            vec![(
                "reference.waypoints_m",
                Some(toml::Value::Array(vec![
                    toml::Value::try_from([0.0, 0.0, 1.0]).unwrap(),
                ])),
            )],
            "reference.waypoints_m",
        ),
        (
            "nan-waypoint",
            vec![(
                "reference.waypoints_m",
                Some(toml::Value::Array(vec![
                    toml::Value::try_from([0.0, 0.0, 1.0]).unwrap(),
                    toml::Value::try_from([f64::NAN, 0.0, 1.0]).unwrap(),
                ])),
            )],
            "reference.waypoints_m[1]",
        ),
        (
            "negative-intensity",
            vec![(
                "air.turbulence.intensity_m_s",
                Some(toml::Value::try_from([1.0, -1.0, 0.5]).unwrap()),
            )],
            "air.turbulence.intensity_m_s[1]",
        ),
        (
            "dryden-without-wind",
            vec![(
                "air.mean_m_s",
                Some(toml::Value::try_from([0.0, 0.0, 0.0]).unwrap()),
            )],
            "air.mean_m_s",
        ),
        (
            "half-period-delay",
            vec![("sensing", {
                let mut v = sensing(1, 0.0, 0.0).unwrap();
                v.as_table_mut()
                    .unwrap()
                    .insert("delay_ms".into(), toml::Value::Float(0.5));
                Some(v)
            })],
            "sensing.delay_ms",
        ),
        (
            "negative-drag",
            vec![("drag.body_n_s2_m2", f(-0.1))],
            "drag.body_n_s2_m2",
        ),
        (
            "gust-without-duration",
            vec![(
                "air.gusts",
                Some(toml::Value::Array(vec![toml::Value::Table({
                    let mut t = toml::Table::new();
                    t.insert("start_s".into(), toml::Value::Float(1.0));
                    t.insert("duration_s".into(), toml::Value::Float(0.0));
                    t.insert(
                        "peak_m_s".into(),
                        toml::Value::try_from([1.0, 0.0, 0.0]).unwrap(),
                    );
                    t
                })])),
            )],
            "air.gusts[0].duration_s",
        ),
    ];
    for (name, edits, key) in cases {
        let base = if name.contains("waypoint") {
            "waypoints-gusts.toml"
        } else {
            "helix-dryden.toml"
        };
        let file = dir.join(format!("{name}.toml"));
        std::fs::write(&file, scenario(base, &edits)).unwrap();
        let r = rig(&["check", file.to_str().unwrap()], Duration::from_secs(30));
        assert!(!r.output.status.success(), "{name}: accepted");
        let err = r.stderr();
        assert!(err.contains(key), "{name}: {err}");
        assert!(!dir.join(name).exists(), "{name}: nothing ran");
    }
}

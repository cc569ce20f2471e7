//! The estimator stage end to end: with `[estimator] kind = "eskf"` the loops fly on the
//! estimate of the `estimator` process (IMU and motion-capture fixes sampled from the plant's
//! truth), lockstep stays byte-identical on repeat, the tuned pair tracks within a millimetre
//! of its truth run, the estimate beats the fix (mocap and gnss) and knows its error, the
//! barometer pins its height and the magnetometer's samples are fused, and a killed estimator
//! fails the run naming it.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::time::Duration;

use e2e::{
    f, num, pid_of, recorded_rows, run_scenario, s, scenario, scratch, signal, start, summary,
    wait_exit, wait_until,
};

const WATCHDOG: Duration = Duration::from_secs(600);

fn with_estimator(extra: &[(&str, Option<toml::Value>)]) -> String {
    let mut edits = vec![
        ("run.duration_s", f(10.0)),
        ("estimator.kind", s("eskf")),
        ("estimator.seed", Some(toml::Value::Integer(3))),
        ("estimator.fix", s("mocap")),
    ];
    edits.extend_from_slice(extra);
    scenario("helix-calm.toml", &edits)
}

#[test]
fn the_loops_fly_on_the_estimate_as_on_the_truth_and_repeat_bit_for_bit() {
    let dir = scratch("estimator-lockstep");
    let truth = scenario("helix-calm.toml", &[("run.duration_s", f(10.0))]);
    let (r, truth_run) = run_scenario(&dir, "truth", &truth, &[], WATCHDOG);
    assert!(r.output.status.success(), "{}", r.stderr());
    let text = with_estimator(&[]);
    let mut runs = Vec::new();
    for name in ["eskf-a", "eskf-b"] {
        let (r, run) = run_scenario(&dir, name, &text, &[], WATCHDOG);
        assert!(r.output.status.success(), "{name}: {}", r.stderr());
        runs.push(run);
    }
    let csv = |run: &std::path::Path| std::fs::read(run.join("trajectory.csv")).unwrap();
    assert!(csv(&runs[0]) == csv(&runs[1]), "two lockstep runs differ");

    let (t, e) = (summary(&truth_run), summary(&runs[0]));
    assert!(
        e["timing"]["estimator"].is_object(),
        "no estimator timing: {e}"
    );
    for axis in ["x", "y", "z"] {
        let key = format!("/tracking/mae_after_5s_m/{axis}");
        let (on_truth, on_estimate) = (num(&t, &key), num(&e, &key));
        assert!(
            on_estimate <= on_truth + 1e-3,
            "{axis}: {on_estimate} m on the estimate against {on_truth} m on the truth"
        );
    }
    // the estimate is better than a single fix (mocap: 0.5 mm per axis)
    let fix_sigma = sensors::FixConfig::profile(sensors::FixProfile::Mocap)
        .position_sigma_m()
        .x;
    let rmse = num(&e, "/estimation/position_rmse_m");
    assert!(
        rmse < fix_sigma,
        "position RMSE {rmse} m against the fix's {fix_sigma} m"
    );
    assert!(
        num(&e, "/estimation/fixes/0") > 1000.0,
        "{}",
        e["estimation"]
    );
    // the estimate is recorded beside the truth
    let text = String::from_utf8(csv(&runs[0])).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).expect(name);
    let (x, sx, t) = (col("x_m"), col("sensed_x_m"), col("t_s"));
    let mut worst: f64 = 0.0;
    for line in lines {
        let v: Vec<f64> = line.split(',').map(|f| f.parse().unwrap()).collect();
        if v[t] >= 1.0 {
            worst = worst.max((v[sx] - v[x]).abs());
        }
    }
    assert!(
        worst > 0.0 && worst < 5e-3,
        "estimate off the truth by {worst} m"
    );
    // and with its covariance: the error within 3 σ nearly always (a Gaussian's 99.7 %)
    for axis in ["x", "y", "z"] {
        let (x, sx, sig) = (
            col(&format!("{axis}_m")),
            col(&format!("sensed_{axis}_m")),
            col(&format!("sensed_sigma_{axis}_m")),
        );
        let (mut within, mut rows) = (0usize, 0usize);
        for line in text.lines().skip(1) {
            let v: Vec<f64> = line.split(',').map(|f| f.parse().unwrap()).collect();
            if v[t] < 1.0 {
                continue;
            }
            assert!(v[sig] > 0.0 && v[sig] < 0.01, "{axis}: σ {} m", v[sig]);
            rows += 1;
            within += usize::from((v[sx] - v[x]).abs() <= 3.0 * v[sig]);
        }
        let share = within as f64 / rows as f64;
        assert!(share > 0.95, "{axis}: {share} of the errors within 3 σ");
    }
}

/// GIVEN the calm helix flown on the gnss profile (a 1.0 m horizontal / 1.5 m vertical
/// error correlated over 60 s, 5 Hz, 100 ms late), the vehicle on its pad at the start
/// THEN every fix is fused, the estimate's position RMSE is below the fix's σ on its
/// smallest axis, and its mean NEES of position and velocity is that of a consistent filter
/// (under 6 for 3 degrees of freedom; taking the correlated error for white gave 78–149).
#[test]
fn on_gnss_the_estimate_beats_the_fix_and_knows_its_error() {
    let dir = scratch("estimator-gnss");
    let text = with_estimator(&[("run.duration_s", f(20.0)), ("estimator.fix", s("gnss"))]);
    let (r, run) = run_scenario(&dir, "gnss", &text, &[], WATCHDOG);
    assert!(r.output.status.success(), "{}", r.stderr());
    let e = summary(&run);
    let est = &e["estimation"];
    assert!(num(&e, "/estimation/fixes/0") >= 99.0, "{est}");
    for i in 1..5 {
        assert_eq!(num(&e, &format!("/estimation/fixes/{i}")), 0.0, "{est}");
    }
    let fix_sigma = sensors::FixConfig::profile(sensors::FixProfile::Gnss)
        .position_sigma_m()
        .min();
    let rmse = num(&e, "/estimation/position_rmse_m");
    assert!(
        rmse < fix_sigma,
        "position RMSE {rmse} m against the fix's {fix_sigma} m"
    );
    for (i, name) in ["position", "velocity"].iter().enumerate() {
        let nees = num(&e, &format!("/estimation/mean_nees/{i}"));
        assert!(nees > 0.5 && nees < 6.0, "{name} NEES {nees}: {est}");
    }
    // the barometer (fused by default) at 50 Hz: every sample but the last horizon's fused,
    // and the height it pins, against the same flight on the IMU and the fix alone
    assert!(num(&e, "/estimation/baro_samples/0") >= 990.0, "{est}");
    assert_eq!(num(&e, "/estimation/baro_samples/1"), 0.0, "{est}");
    assert_eq!(
        num(&e, "/estimation/baro_samples/3"),
        0.0,
        "no restart: {est}"
    );
    // and the magnetometer at the barometer's instants
    assert!(num(&e, "/estimation/mag_samples/0") >= 990.0, "{est}");
    assert_eq!(num(&e, "/estimation/mag_samples/1"), 0.0, "{est}");
    let text = with_estimator(&[
        ("run.duration_s", f(20.0)),
        ("estimator.fix", s("gnss")),
        ("estimator.baro", Some(toml::Value::Boolean(false))),
    ]);
    let (r, alone) = run_scenario(&dir, "gnss-alone", &text, &[], WATCHDOG);
    assert!(r.output.status.success(), "{}", r.stderr());
    assert_eq!(num(&summary(&alone), "/estimation/baro_samples/0"), 0.0);
    let (with, without) = (height_rmse_after_5s(&run), height_rmse_after_5s(&alone));
    assert!(
        with < 0.6 * without,
        "height estimate RMSE {with} m with the barometer, {without} m without"
    );
}

/// GIVEN the calm helix on gnss with the magnetometer's calibration off by 10 mG per axis (σ;
/// `estimator.mag_calibration_error_gauss`), against the same flight calibrated exactly
/// THEN the sensor reads the error (the estimate differs), and the filter, told the
/// calibration's σ, estimates it: every sample fused, the attitude's RMSE under 20 mrad and
/// its mean NEES under 20. Seeds 1–5 over 20 s gave 4.7–12 mrad and NEES 1.2–7.7 (calibrated
/// exactly: 3.4–11 mrad, 1.3–7.6); a build whose filter took the calibration for exact,
/// 38–73 mrad and NEES 417–5 666.
#[test]
fn a_magnetometer_calibration_error_is_estimated() {
    let dir = scratch("estimator-mag-calibration");
    let edits = |error: f64| {
        with_estimator(&[
            ("run.duration_s", f(20.0)),
            ("estimator.fix", s("gnss")),
            ("estimator.mag_calibration_error_gauss", f(error)),
        ])
    };
    let (r, exact) = run_scenario(&dir, "exact", &edits(0.0), &[], WATCHDOG);
    assert!(r.output.status.success(), "{}", r.stderr());
    let (r, off) = run_scenario(&dir, "off", &edits(0.01), &[], WATCHDOG);
    assert!(r.output.status.success(), "{}", r.stderr());
    let e = summary(&off);
    let est = &e["estimation"];
    assert!(num(&e, "/estimation/mag_samples/0") >= 990.0, "{est}");
    assert_eq!(num(&e, "/estimation/mag_samples/1"), 0.0, "{est}");
    let nees = num(&e, "/estimation/mean_nees/2");
    assert!(nees < 20.0, "attitude NEES {nees}: {est}");
    let rmse = num(&e, "/estimation/attitude_rmse_rad");
    assert!(rmse < 0.020, "attitude RMSE {rmse} rad: {est}");
    let exact_rmse = num(&summary(&exact), "/estimation/attitude_rmse_rad");
    assert_ne!(rmse, exact_rmse, "the calibration error changed nothing");
}

/// GIVEN the calm helix on gnss with the receiver's fixes lost from 8 s to 14 s
/// (`[[estimator.outages]]`: under a bridge), against the same flight without the outage
/// THEN the 30 fixes measured then are lost and counted, the others fused with no reset,
/// the two runs are the same row for row until the first lost fix would have arrived, the
/// horizontal σ the estimate reports grows through the outage (more than threefold) and
/// shrinks once the fixes are back, and the filter stays consistent (position NEES under 6).
#[test]
fn a_gnss_outage_is_flown_through_on_the_imu_and_the_aiding_sensors() {
    let dir = scratch("estimator-gnss-outage");
    let text = |outages: Option<toml::Value>| {
        with_estimator(&[
            ("run.duration_s", f(20.0)),
            ("estimator.fix", s("gnss")),
            ("estimator.outages", outages),
        ])
    };
    let outage: toml::Value = toml::from_str::<toml::Table>(
        "outages = [{ sensor = \"fix\", from_s = 8.0, to_s = 14.0 }]",
    )
    .unwrap()["outages"]
        .clone();
    let (r, clear) = run_scenario(&dir, "clear", &text(None), &[], WATCHDOG);
    assert!(r.output.status.success(), "{}", r.stderr());
    let (r, out) = run_scenario(&dir, "outage", &text(Some(outage)), &[], WATCHDOG);
    assert!(r.output.status.success(), "{}", r.stderr());
    let e = summary(&out);
    let est = &e["estimation"];
    assert_eq!(num(&e, "/estimation/lost_samples/0"), 30.0, "{est}");
    assert_eq!(num(&e, "/estimation/lost_samples/1"), 0.0, "{est}");
    assert_eq!(num(&e, "/estimation/lost_samples/2"), 0.0, "{est}");
    assert!(num(&e, "/estimation/fixes/0") >= 69.0, "{est}");
    for i in 1..5 {
        assert_eq!(num(&e, &format!("/estimation/fixes/{i}")), 0.0, "{est}");
    }
    let nees = num(&e, "/estimation/mean_nees/0");
    assert!(nees < 6.0, "position NEES {nees}: {est}");
    let rows = |run: &std::path::Path| std::fs::read_to_string(run.join("trajectory.csv")).unwrap();
    let (a, b) = (rows(&clear), rows(&out));
    // the fix measured at 8 s arrives 100 ms later: rows up to 8.1 s (header, then t = 0, 1 ms …)
    let until = 8_100;
    assert_eq!(
        a.lines().take(until).collect::<Vec<_>>(),
        b.lines().take(until).collect::<Vec<_>>()
    );
    assert_ne!(a.lines().nth(until + 100), b.lines().nth(until + 100));
    let header: Vec<&str> = b.lines().next().unwrap().split(',').collect();
    let col = header
        .iter()
        .position(|h| *h == "sensed_sigma_x_m")
        .unwrap();
    let sigma_at = |t_ms: usize| -> f64 {
        b.lines()
            .nth(t_ms + 1)
            .unwrap()
            .split(',')
            .nth(col)
            .unwrap()
            .parse()
            .unwrap()
    };
    let (before, end, after) = (sigma_at(8_000), sigma_at(14_000), sigma_at(19_000));
    assert!(end > 3.0 * before, "σ_x {before} m at 8 s, {end} m at 14 s");
    assert!(after < 0.6 * end, "σ_x {end} m at 14 s, {after} m at 19 s");
}

/// RMSE of the height the loops were given (`sensed_z_m`) against the truth after 5 s, m.
fn height_rmse_after_5s(run: &std::path::Path) -> f64 {
    let text = std::fs::read_to_string(run.join("trajectory.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (t, z, sz) = (col("t_s"), col("z_m"), col("sensed_z_m"));
    let (mut sum, mut n) = (0.0, 0.0);
    for line in lines {
        let v: Vec<&str> = line.split(',').collect();
        let num = |i: usize| v[i].parse::<f64>().unwrap();
        if num(t) >= 5.0 {
            sum += (num(sz) - num(z)).powi(2);
            n += 1.0;
        }
    }
    (sum / n).sqrt()
}

#[test]
fn a_killed_estimator_fails_the_run_naming_it() {
    let dir = scratch("estimator-kill");
    let text = with_estimator(&[("run.duration_s", f(600.0)), ("run.mode", s("realtime"))]);
    let (mut child, run) = start(&dir, "kill", &text);
    wait_until("processes.json", Duration::from_secs(60), || {
        run.join("processes.json").is_file()
    });
    wait_until("recorded rows", Duration::from_secs(60), || {
        recorded_rows(&run) > 1000
    });
    signal(pid_of(&run, "estimator"), "-KILL");
    let code = wait_exit(&mut child, Duration::from_secs(60));
    assert_ne!(code, Some(0), "rig exited 0 after the estimator was killed");
    let sum = summary(&run);
    assert_eq!(sum["failure"]["process"], "estimator", "{sum}");
    assert!(recorded_rows(&run) > 1000, "trajectory lost");
}

#[test]
fn the_estimator_refuses_to_fly_beside_sensing() {
    let dir = scratch("estimator-refusals");
    let text = with_estimator(&[
        ("sensing.seed", Some(toml::Value::Integer(1))),
        ("sensing.delay_ms", f(0.0)),
        ("sensing.position_noise_m", f(0.01)),
        (
            "sensing.position_bias_m",
            Some(toml::Value::try_from([0.0; 3]).unwrap()),
        ),
        ("sensing.velocity_noise_m_s", f(0.0)),
        (
            "sensing.velocity_bias_m_s",
            Some(toml::Value::try_from([0.0; 3]).unwrap()),
        ),
        ("sensing.attitude_noise_rad", f(0.0)),
        (
            "sensing.attitude_bias_rad",
            Some(toml::Value::try_from([0.0; 3]).unwrap()),
        ),
        ("sensing.rate_noise_rad_s", f(0.0)),
        (
            "sensing.rate_bias_rad_s",
            Some(toml::Value::try_from([0.0; 3]).unwrap()),
        ),
    ]);
    let (r, _) = run_scenario(&dir, "both", &text, &[], Duration::from_secs(60));
    assert!(!r.output.status.success());
    assert!(r.stderr().contains("estimator.kind"), "{}", r.stderr());
}

#[test]
fn the_estimator_bench_flies_both_profiles_and_writes_its_table() {
    let dir = scratch("estimator-bench");
    let json = dir.join("bench-estimator.json");
    let r = e2e::rig(
        &[
            "bench",
            "estimator",
            "--seconds",
            "2",
            "--json",
            json.to_str().unwrap(),
        ],
        WATCHDOG,
    );
    assert!(r.output.status.success(), "{}", r.stderr());
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for fix in ["mocap", "gnss"] {
        assert_eq!(num(&v, &format!("/{fix}/samples")), 2001.0, "{v}");
        assert!(num(&v, &format!("/{fix}/with_fix/samples")) > 0.0, "{v}");
    }
    // the bench's flight is estimated, not just timed: mocap to better than its 0.5 mm fix
    assert!(num(&v, "/mocap/position_rmse_m") < 5e-4, "{v}");
}

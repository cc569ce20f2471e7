//! The filter flown on the rig's sensor models (as PX4's EKF2 tests fly theirs on a sensor
//! simulator): at rest, at constant velocity, with a gyro bias to learn, consistency (NEES
//! inside the χ² bounds over ten seeds), delayed fixes fused at their time, a barometer that
//! pins the height and has its offset learned, a magnetometer that holds the yaw at rest,
//! and bad input.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use estimator::config::{BaroFilter, MagFilter};
use estimator::eskf::AidCounts;
use estimator::{Eskf, EstimatorConfig, FuseStatus, Nominal};
use nalgebra::{UnitQuaternion, Vector3};
use sensors::baro::{PX4_SITL_HOME_ALTITUDE_M, isa_altitude_m, isa_pressure_pa};
use sensors::noise::Gaussian;
use sensors::{
    BaroConfig, BaroSample, Barometer, FixConfig, FixProfile, Imu, ImuConfig, MagConfig, MagSample,
    Magnetometer, PositionFix, Truth,
};

const G: f64 = 9.8;
const IMU_PERIOD_NS: u64 = 1_000_000; // 1 kHz, the plant's rate
const BARO_EVERY: u64 = 20; // IMU samples per barometer sample: 50 Hz, PX4 SITL's
const MAG_EVERY: u64 = 20; // IMU samples per magnetometer sample: 50 Hz, the stage's

/// A trajectory: the truth at `t` seconds.
type Path = fn(f64) -> Truth;

fn truth_at(t: f64, p: Vector3<f64>, v: Vector3<f64>, a: Vector3<f64>, w: Vector3<f64>) -> Truth {
    Truth {
        time_ns: (t * 1e9).round() as u64,
        position_m: p,
        velocity_m_s: v,
        accel_m_s2: a,
        // a constant body rate about a fixed axis: q(t) = Exp(w t)
        attitude: UnitQuaternion::from_scaled_axis(w * t),
        body_rates_rad_s: w,
    }
}

fn at_rest(t: f64) -> Truth {
    let z = Vector3::zeros();
    truth_at(t, Vector3::new(1.0, 2.0, 3.0), z, z, z)
}

fn constant_velocity(t: f64) -> Truth {
    let v = Vector3::new(2.0, -1.0, 0.5);
    truth_at(t, v * t, v, Vector3::zeros(), Vector3::zeros())
}

/// A circle of 3 m at 0.5 rad/s with a bobbing height, the body turning slowly about a
/// tilted axis: every state is excited.
fn circling(t: f64) -> Truth {
    let (r, w) = (3.0, 0.5);
    let (s, c) = (w * t).sin_cos();
    let (sz, cz) = (0.8 * t).sin_cos();
    truth_at(
        t,
        Vector3::new(r * c, r * s, 2.0 + 0.5 * sz),
        Vector3::new(-r * w * s, r * w * c, 0.4 * cz),
        Vector3::new(-r * w * w * c, -r * w * w * s, -0.32 * sz),
        Vector3::new(0.05, -0.08, 0.2),
    )
}

/// The filter these tests fly: the sensors' own noise, a start known to 0.5 m, 0.5 m/s and
/// 20 mrad, no gate.
fn filter_config(imu: &ImuConfig, fix: &FixConfig) -> EstimatorConfig {
    EstimatorConfig {
        imu: *imu,
        initial_position_sigma_m: 0.5,
        initial_velocity_sigma_m_s: 0.5,
        initial_attitude_sigma_rad: 0.02,
        horizon_ms: 500.0,
        innovation_gate_sigma: 1000.0,
        fix_correlated_sigma_m: fix.correlated_noise_m,
        fix_correlation_time_s: fix.correlation_time_s,
        baro: None,
        mag: None,
    }
}

/// What one flight recorded, one row per second of flight time.
struct Flight {
    /// NEES of position, velocity, attitude.
    nees: Vec<[f64; 3]>,
    /// Position error, m, and velocity error, m/s, per axis (absolute).
    errors: Vec<(Vector3<f64>, Vector3<f64>)>,
    filter: Eskf,
    imu: Imu,
    statuses: Vec<FuseStatus>,
}

/// Flies `path` for `seconds` with the IMU of `imu_cfg` and the fixes of `fix_cfg`, the
/// filter started at the truth perturbed by its own initial σ (so that its covariance is
/// right from the start). `edit` may change the IMU before the flight.
fn fly(
    path: Path,
    seconds: f64,
    imu_cfg: &ImuConfig,
    fix_cfg: &FixConfig,
    seed: u64,
    edit: impl FnOnce(&mut Imu, &mut EstimatorConfig),
) -> Flight {
    fly_with_aids(path, seconds, imu_cfg, fix_cfg, Aids::default(), seed, edit)
}

/// The aiding sensors of a flight.
#[derive(Clone, Copy, Default)]
struct Aids<'a> {
    baro: Option<&'a BaroConfig>,
    mag: Option<&'a MagConfig>,
    /// What the magnetometer's calibration leaves of its bias, σ per axis, gauss.
    mag_calibration_error_gauss: f64,
    /// What happens to each barometer sample at `t` seconds before the filter has it.
    baro_edit: Option<fn(f64, &mut BaroSample)>,
}

/// [`fly`], and with `aids` a barometer at PX4 SITL's home at 50 Hz and a magnetometer at 50
/// Hz, calibrated to `aids.mag_calibration_error_gauss` (the error drawn from the seed), which
/// the filter fuses as [`BaroFilter::for_sensor`] and [`MagFilter::for_sensor`] see them.
fn fly_with_aids(
    path: Path,
    seconds: f64,
    imu_cfg: &ImuConfig,
    fix_cfg: &FixConfig,
    aids: Aids,
    seed: u64,
    edit: impl FnOnce(&mut Imu, &mut EstimatorConfig),
) -> Flight {
    let mut imu = Imu::new(imu_cfg, G, seed);
    let mut fix = PositionFix::new(fix_cfg, seed + 1000);
    let mut barometer = aids
        .baro
        .map(|b| Barometer::new(b, PX4_SITL_HOME_ALTITUDE_M, seed + 3000));
    let mut magnetometer = aids.mag.map(|m| {
        let error = aids.mag_calibration_error_gauss;
        let calibration = sensors::mag::calibration(m, error, seed + 5000);
        (Magnetometer::new(m, seed + 4000), calibration)
    });
    let mut cfg = filter_config(imu_cfg, fix_cfg);
    cfg.baro = aids
        .baro
        .map(|b| BaroFilter::for_sensor(b, PX4_SITL_HOME_ALTITUDE_M));
    cfg.mag = aids.mag.map(|m| {
        let rate_hz = 1e9 / (MAG_EVERY * IMU_PERIOD_NS) as f64;
        MagFilter::for_sensor(m, rate_hz, aids.mag_calibration_error_gauss)
    });
    edit(&mut imu, &mut cfg);
    cfg.validate("estimator").unwrap();
    let mut rng = Gaussian::new(seed + 2000);
    let t0 = path(0.0);
    let initial = Nominal {
        position_m: t0.position_m + rng.vector(Vector3::repeat(cfg.initial_position_sigma_m)),
        velocity_m_s: t0.velocity_m_s + rng.vector(Vector3::repeat(cfg.initial_velocity_sigma_m_s)),
        attitude: t0.attitude
            * UnitQuaternion::from_scaled_axis(
                rng.vector(Vector3::repeat(cfg.initial_attitude_sigma_rad)),
            ),
        accel_bias_m_s2: Vector3::zeros(),
        gyro_bias_rad_s: Vector3::zeros(),
        fix_error_m: Vector3::zeros(),
        baro_offset_m: 0.0,
        mag_bias_gauss: Vector3::zeros(),
    };
    let mut filter = Eskf::new(&cfg, G, initial);
    let steps = (seconds * 1e9 / IMU_PERIOD_NS as f64) as u64;
    let mut out = Flight {
        nees: Vec::new(),
        errors: Vec::new(),
        filter: filter.clone(),
        imu: imu.clone(),
        statuses: Vec::new(),
    };
    for k in 0..=steps {
        let t = (k * IMU_PERIOD_NS) as f64 * 1e-9;
        let truth = path(t);
        let sample = imu.sample(&truth, IMU_PERIOD_NS as f64 * 1e-9);
        assert!(filter.predict(&sample) || k == 0);
        if let Some(f) = fix.step(&truth) {
            out.statuses.push(filter.fuse(&f));
        }
        if let Some(b) = barometer.as_mut().filter(|_| k % BARO_EVERY == 0) {
            let mut sample = b.sample(&truth);
            if let Some(edit) = aids.baro_edit {
                edit(t, &mut sample);
            }
            filter.push_baro(&sample);
        }
        if let Some((m, calibration)) = magnetometer.as_mut().filter(|_| k % MAG_EVERY == 0) {
            let mut sample = m.sample(&truth, (MAG_EVERY * IMU_PERIOD_NS) as f64 * 1e-9);
            sample.field_gauss -= *calibration;
            filter.push_mag(&sample);
        }
        if k > 0 && k % 1000 == 0 {
            // the filter's consistency at its delayed horizon, against the truth then
            let d = filter.delayed();
            let then = path(d.time_ns as f64 * 1e-9);
            out.nees.push(
                d.nees(&then.position_m, &then.velocity_m_s, &then.attitude)
                    .unwrap(),
            );
            let e = filter.estimate();
            out.errors.push((
                (e.nominal.position_m - truth.position_m).abs(),
                (e.nominal.velocity_m_s - truth.velocity_m_s).abs(),
            ));
        }
    }
    out.filter = filter;
    out.imu = imu;
    out
}

/// Two-sided 95 % bounds of the mean of `samples` χ²(`dof`) variables (Wilson–Hilferty).
fn chi2_mean_bounds(dof: f64, samples: usize) -> (f64, f64) {
    let k = dof * samples as f64;
    let q = |z: f64| k * (1.0 - 2.0 / (9.0 * k) + z * (2.0 / (9.0 * k)).sqrt()).powi(3);
    (q(-1.96) / samples as f64, q(1.96) / samples as f64)
}

/// Ten seeds (300 …) of 30 s circling on the gnss profile with `aids`, the filter started on
/// its pad, known to 1 cm (as `EstimatorConfig::for_sensors` starts it).
fn circling_on_gnss(aids: Aids) -> Vec<Flight> {
    circling_on_gnss_with(aids, |_| {})
}

/// [`circling_on_gnss`], the filter's configuration then edited by `edit`.
fn circling_on_gnss_with(aids: Aids, edit: impl Fn(&mut EstimatorConfig)) -> Vec<Flight> {
    let gnss = FixConfig::profile(FixProfile::Gnss);
    (0..10)
        .map(|seed| {
            fly_with_aids(
                circling,
                30.0,
                &ImuConfig::PX4_SITL,
                &gnss,
                aids,
                300 + seed,
                |_, cfg| {
                    cfg.initial_position_sigma_m = 0.01;
                    edit(cfg);
                },
            )
        })
        .collect()
}

/// Asserts that the NEES of position, velocity and attitude, averaged over `flights` and the
/// seconds `times` (`nees[k]` is second k + 1), is inside the two-sided 95 % χ² bounds of an
/// ensemble of that many runs: successive seconds of one run are correlated, so the bounds
/// are those of the ensemble (χ²(3 n) / n), as in `consistent_over_ten_seeds`.
fn assert_mean_nees_consistent(flights: &[Flight], times: std::ops::Range<usize>, what: &str) {
    let (lo, hi) = chi2_mean_bounds(3.0, flights.len());
    for (i, name) in ["position", "velocity", "attitude"].iter().enumerate() {
        let all: Vec<f64> = flights
            .iter()
            .flat_map(|f| f.nees[times.clone()].iter().map(move |n| n[i]))
            .collect();
        let mean = all.iter().sum::<f64>() / all.len() as f64;
        println!("{what} NEES {name}: mean {mean:.3}, 95 % bounds {lo:.3} .. {hi:.3}");
        assert!((lo..=hi).contains(&mean), "{what}, {name}: {mean}");
    }
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0.0), |(s, n), x| (s + x * x, n + 1.0));
    (s / n).sqrt()
}

/// GIVEN the filter at rest on the PX4 SITL IMU and the mocap profile
/// THEN after 2 s its position is better than one fix (0.5 mm), every fix is fused, and
/// its attitude is within a milliradian.
#[test]
fn at_rest_it_holds_better_than_a_fix() {
    let mocap = FixConfig::profile(FixProfile::Mocap);
    let f = fly(at_rest, 10.0, &ImuConfig::PX4_SITL, &mocap, 1, |_, _| {});
    assert!(f.statuses.iter().all(|s| *s == FuseStatus::Fused));
    let after: Vec<_> = f.errors[2..].iter().collect();
    let pos = rms(after.iter().flat_map(|(p, _)| p.iter().copied()));
    println!("at rest: position RMSE {pos:.2e} m against the fix's 5e-4");
    assert!(pos < 5e-4, "{pos}");
    let e = f.filter.estimate();
    let att = (e.nominal.attitude.inverse() * at_rest(10.0).attitude).angle();
    assert!(att < 1e-3, "attitude {att}");
}

/// GIVEN a constant velocity and the gnss profile (5 Hz, 100 ms late, velocity measured),
/// the start known to 0.5 m only
/// THEN the velocity is known to a few cm/s and the position better than the fix's σ per
/// axis: the filter cannot tell its start's error from the fix's correlated error at first,
/// and separates them as the IMU carries the position between fixes.
#[test]
fn at_constant_velocity_on_gnss() {
    let gnss = FixConfig::profile(FixProfile::Gnss);
    let sigma = gnss.position_sigma_m();
    let mut pos = Vec::new();
    let mut vel = Vec::new();
    for seed in 0..5 {
        let f = fly(
            constant_velocity,
            30.0,
            &ImuConfig::PX4_SITL,
            &gnss,
            seed,
            |_, _| {},
        );
        for (p, v) in &f.errors[5..] {
            pos.push(p.component_div(&sigma));
            vel.push(*v);
        }
    }
    let pos_rel = rms(pos.iter().flat_map(|p| p.iter().copied()));
    let vel_rms = rms(vel.iter().flat_map(|v| v.iter().copied()));
    println!("constant velocity, gnss: position RMSE {pos_rel:.2} σ, velocity {vel_rms:.3} m/s");
    assert!(pos_rel < 1.0, "position {pos_rel} of σ");
    assert!(vel_rms < 0.05, "velocity {vel_rms}");
}

/// GIVEN a gyro bias of 0.02 / −0.015 / 0.01 rad/s the filter starts without
/// THEN it has learned it to 1 mrad/s within 5 s (mocap pose), and the attitude it holds
/// stays within 2 mrad.
#[test]
fn a_gyro_bias_is_learned_within_5_s() {
    let bias = Vector3::new(0.02, -0.015, 0.01);
    let mocap = FixConfig::profile(FixProfile::Mocap);
    let imu_cfg = ImuConfig {
        gyro_turn_on_bias_rad_s: 0.02,
        ..ImuConfig::PX4_SITL
    };
    let f = fly(circling, 5.0, &imu_cfg, &mocap, 7, |imu, _| {
        imu.set_biases(bias, imu.accel_bias_m_s2());
    });
    let e = f.filter.estimate();
    let err = (e.nominal.gyro_bias_rad_s - f.imu.gyro_bias_rad_s()).norm();
    println!("gyro bias error after 5 s: {err:.2e} rad/s");
    assert!(err < 1e-3, "{err}");
    let att = (e.nominal.attitude.inverse() * circling(5.0).attitude).angle();
    assert!(att < 2e-3, "attitude {att}");
}

/// GIVEN ten seeds of the circling flight, fixes of 1 cm at 50 Hz arriving 20 ms late
/// (position only: attitude and biases come from the motion)
/// THEN the NEES of position, velocity and attitude averaged over the ten runs, at each
/// second from 10 s to 30 s, is inside the two-sided 95 % χ² bounds of that average
/// (Bar-Shalom's ensemble NEES, χ²(30) / 10) at 17 of the 21 times or more (80 %; those
/// outside were all below, the conservative side), and so is its mean over those times.
/// With `NEES_RUNS=40` the means were 2.83 / 2.90 / 2.84 (a filter 3–6 % conservative),
/// with 19–21 of 21 times inside the bounds of 40 runs.
#[test]
fn consistent_over_ten_seeds() {
    let fix = FixConfig {
        rate_hz: 50.0,
        latency_ms: 20.0,
        white_noise_m: [0.01, 0.01],
        correlated_noise_m: [0.0, 0.0],
        correlation_time_s: 1.0,
        velocity_noise_m_s: None,
        attitude_noise_rad: None,
    };
    let runs: u64 = std::env::var("NEES_RUNS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10);
    let flights: Vec<_> = (0..runs)
        .map(|seed| {
            fly(
                circling,
                30.0,
                &ImuConfig::PX4_SITL,
                &fix,
                100 + seed,
                |_, _| {},
            )
        })
        .collect();
    for f in &flights {
        assert!(f.statuses.iter().all(|s| *s == FuseStatus::Fused));
    }
    let (lo, hi) = chi2_mean_bounds(3.0, runs as usize);
    for (i, name) in ["position", "velocity", "attitude"].iter().enumerate() {
        // f.nees[k] is second k + 1
        let ensemble: Vec<f64> = (9..30)
            .map(|k| flights.iter().map(|f| f.nees[k][i]).sum::<f64>() / runs as f64)
            .collect();
        let inside = ensemble.iter().filter(|e| (lo..=hi).contains(*e)).count();
        let mean = ensemble.iter().sum::<f64>() / ensemble.len() as f64;
        println!(
            "ensemble NEES {name}: mean {mean:.3}, {inside} of {} times inside {lo:.3} .. {hi:.3}",
            ensemble.len()
        );
        assert!(inside >= 17, "{name}: {ensemble:?}");
        assert!((lo..=hi).contains(&mean), "{name}: {mean}");
    }
}

/// GIVEN ten seeds of the circling flight on the gnss profile (1.0 m horizontal / 1.5 m
/// vertical of error correlated over 60 s, 0.1 m white, 5 Hz, 100 ms late), the filter
/// started on its pad, known to 1 cm (as `EstimatorConfig::for_sensors` starts it)
/// THEN the ensemble NEES of position, velocity and attitude averaged over 5–30 s is inside
/// the 95 % χ² bounds of that average (the correlated error is a state: the filter knows
/// what it cannot see, where one that took it for white was 26–50 times over), and the
/// position RMSE is below the fix's σ on every axis.
#[test]
fn consistent_on_gnss_with_its_correlated_error() {
    let gnss = FixConfig::profile(FixProfile::Gnss);
    let flights = circling_on_gnss(Aids::default());
    for f in &flights {
        assert!(f.statuses.iter().all(|s| *s == FuseStatus::Fused));
    }
    let times = 4..30; // seconds 5 … 30
    assert_mean_nees_consistent(&flights, times.clone(), "gnss");
    let sigma = gnss.position_sigma_m();
    let rmse = Vector3::from_fn(|axis, _| {
        rms(flights
            .iter()
            .flat_map(|f| f.errors[times.clone()].iter().map(move |(p, _)| p[axis])))
    });
    let ratio = rmse.component_div(&sigma);
    println!(
        "gnss position RMSE {:.3} / {:.3} / {:.3} m, {:.2} / {:.2} / {:.2} of the fix's σ",
        rmse.x, rmse.y, rmse.z, ratio.x, ratio.y, ratio.z
    );
    assert!(ratio.max() < 1.0, "{ratio}");
}

/// GIVEN the ten gnss flights of `consistent_on_gnss_with_its_correlated_error`, flown again
/// with PX4 SITL's barometer (1 Pa, about 8 cm of altitude per sample, at 50 Hz)
/// THEN every barometer sample but the last horizon's is fused, the filter stays consistent
/// (ensemble NEES inside the 95 % χ² bounds), and the height's RMSE is under half of what the
/// fix alone gives (the barometer pins the height between fixes and tells the receiver's
/// vertical correlated error apart), the horizontal unchanged within 10 %.
#[test]
fn a_barometer_pins_the_height_on_gnss() {
    let times = 4..30; // seconds 5 … 30
    let flights = |baro: Option<&BaroConfig>| {
        circling_on_gnss(Aids {
            baro,
            ..Aids::default()
        })
    };
    let rmse = |flights: &[Flight]| {
        Vector3::from_fn(|axis, _| {
            rms(flights
                .iter()
                .flat_map(|f| f.errors[times.clone()].iter().map(move |(p, _)| p[axis])))
        })
    };
    let (alone, with) = (flights(None), flights(Some(&BaroConfig::PX4_SITL)));
    for f in &with {
        let c = f.filter.baro_counts();
        // 1 501 samples at 50 Hz over 30 s, the first included; those within the last
        // horizon (500 ms: 25) wait in the queue
        assert_eq!(c.rejected + c.not_fused, 0, "{c:?}");
        assert!(c.fused >= 1501 - 25, "{c:?}");
        assert!(f.statuses.iter().all(|s| *s == FuseStatus::Fused));
    }
    assert_mean_nees_consistent(&with, times.clone(), "gnss + baro");
    let (a, w) = (rmse(&alone), rmse(&with));
    println!(
        "gnss position RMSE x / y / z: alone {:.3} / {:.3} / {:.3} m, with the barometer {:.3} / {:.3} / {:.3} m",
        a.x, a.y, a.z, w.x, w.y, w.z
    );
    assert!(w.z < 0.5 * a.z, "height: {} m against {} m", w.z, a.z);
    for axis in 0..2 {
        assert!((w[axis] / a[axis] - 1.0).abs() < 0.1, "{w} against {a}");
    }
}

/// GIVEN a barometer biased by 50 Pa (about 4 m of pressure altitude), on the mocap profile
/// THEN the offset the filter learns is the origin's pressure altitude through that bias, to
/// within 3 σ of its own covariance and a centimetre.
#[test]
fn a_barometer_s_offset_is_learned() {
    let mocap = FixConfig::profile(FixProfile::Mocap);
    let biased = BaroConfig {
        bias_pa: 50.0,
        ..BaroConfig::PX4_SITL
    };
    let f = fly_with_aids(
        circling,
        10.0,
        &ImuConfig::PX4_SITL,
        &mocap,
        Aids {
            baro: Some(&biased),
            ..Aids::default()
        },
        11,
        |_, _| {},
    );
    let e = f.filter.delayed();
    let z = circling(e.time_ns as f64 * 1e-9).position_m.z;
    let truth = isa_altitude_m(isa_pressure_pa(PX4_SITL_HOME_ALTITUDE_M + z) + 50.0) - z;
    let sigma = e.covariance[(18, 18)].sqrt();
    let err = (e.nominal.baro_offset_m - truth).abs();
    println!(
        "baro offset {:.4} m against {truth:.4} m, σ {sigma:.4} m",
        e.nominal.baro_offset_m
    );
    assert!(
        (truth - PX4_SITL_HOME_ALTITUDE_M + 4.2).abs() < 0.2,
        "{truth}"
    );
    assert!(err < 3.0 * sigma + 0.01, "{err} m off, σ {sigma} m");
}

/// GIVEN the vehicle at rest on the gnss profile, with a yaw-rate gyro bias of 0.01 rad/s the
/// filter starts without (its turn-on σ)
/// THEN on the fix alone the yaw drifts away (at rest neither the fix nor the IMU tells the
/// heading, nor so the yaw rate's bias); with PX4 SITL's magnetometer the bias is learned to
/// 1 mrad/s and the attitude held within 50 mrad and 3 σ of the filter's own, every sample
/// fused. Not finer: at rest the accelerometer's turn-on bias (σ 0.2 m/s²) leaves the tilt
/// known to about 10 mrad, and through the field's 63° dip a tilt error reads as twice that
/// of heading.
#[test]
fn a_magnetometer_holds_the_yaw_at_rest() {
    let gnss = FixConfig::profile(FixProfile::Gnss);
    let imu_cfg = ImuConfig {
        gyro_turn_on_bias_rad_s: 0.01,
        ..ImuConfig::PX4_SITL
    };
    let bias = Vector3::new(0.0, 0.0, 0.01);
    let fly = |mag: Option<&MagConfig>| {
        fly_with_aids(
            at_rest,
            30.0,
            &imu_cfg,
            &gnss,
            Aids {
                mag,
                ..Aids::default()
            },
            5,
            |imu, cfg| {
                imu.set_biases(bias, imu.accel_bias_m_s2());
                cfg.initial_position_sigma_m = 0.01;
            },
        )
    };
    let attitude_error = |f: &Flight| {
        (f.filter.estimate().nominal.attitude.inverse() * at_rest(30.0).attitude).angle()
    };
    let (alone, with) = (fly(None), fly(Some(&MagConfig::PX4_SITL)));
    let (a, w) = (attitude_error(&alone), attitude_error(&with));
    let e = with.filter.estimate();
    let sigma = (6..9).map(|i| e.covariance[(i, i)]).sum::<f64>().sqrt();
    let bias_error =
        (with.filter.estimate().nominal.gyro_bias_rad_s - with.imu.gyro_bias_rad_s()).norm();
    let c = with.filter.mag_counts();
    println!(
        "at rest on gnss: attitude error after 30 s {a:.3} rad on the fix alone, {w:.4} rad \
         (σ {sigma:.4}) with the magnetometer; gyro bias error {bias_error:.1e} rad/s; {c:?}"
    );
    assert!(a > 0.1, "the yaw held without a heading: {a} rad");
    assert!(w < 0.05 && w < 3.0 * sigma, "{w} rad, σ {sigma} rad");
    assert!(bias_error < 1e-3, "{bias_error}");
    assert_eq!(c.rejected + c.not_fused, 0, "{c:?}");
}

/// GIVEN the ten gnss flights of `consistent_on_gnss_with_its_correlated_error` with the
/// barometer and the magnetometer
/// THEN the filter stays consistent (ensemble NEES inside the 95 % χ² bounds) and refuses no
/// sample.
#[test]
fn consistent_on_gnss_with_the_barometer_and_the_magnetometer() {
    let flights = circling_on_gnss(Aids {
        baro: Some(&BaroConfig::PX4_SITL),
        mag: Some(&MagConfig::PX4_SITL),
        ..Aids::default()
    });
    for f in &flights {
        let (b, m) = (f.filter.baro_counts(), f.filter.mag_counts());
        assert_eq!(b.rejected + b.not_fused + m.rejected + m.not_fused, 0);
        assert!(m.fused >= 1501 - 25, "{m:?}");
        assert!(f.statuses.iter().all(|s| *s == FuseStatus::Fused));
    }
    assert_mean_nees_consistent(&flights, 4..30, "gnss + baro + mag");
}

/// GIVEN the ten gnss flights with the magnetometer calibrated to 10 mG (σ per axis: what
/// a strict sphere fit leaves; the error is 5 % of the horizontal field, 47 mrad of heading)
/// THEN a filter told the calibration's σ learns the error within 3 σ of its own, its σ a
/// third of the calibration's or less after 30 s of turning, stays consistent (ensemble NEES
/// inside the 95 % χ² bounds), and ends with its attitude better than half the error of a
/// filter that takes the calibration for exact, whose attitude NEES is past the bounds.
#[test]
fn a_magnetometer_s_calibration_error_is_learned_in_flight() {
    const ERROR_GAUSS: f64 = 0.01;
    let aids = Aids {
        mag: Some(&MagConfig::PX4_SITL),
        mag_calibration_error_gauss: ERROR_GAUSS,
        ..Aids::default()
    };
    let told = circling_on_gnss(aids);
    let exact = circling_on_gnss_with(aids, |cfg| {
        if let Some(m) = &mut cfg.mag {
            m.bias_sigma_gauss = 0.0;
        }
    });
    let attitude_error = |f: &Flight| {
        let d = f.filter.delayed();
        (d.nominal.attitude.inverse() * circling(d.time_ns as f64 * 1e-9).attitude).angle()
    };
    let mean = |fs: &[Flight]| fs.iter().map(attitude_error).sum::<f64>() / fs.len() as f64;
    for (seed, f) in (300..).zip(&told) {
        // the samples read the field less the error: the filter's bias is its negative
        let error = sensors::mag::calibration(&MagConfig::PX4_SITL, ERROR_GAUSS, seed + 5000);
        let e = f.filter.delayed();
        for i in 0..3 {
            let sigma = e.covariance[(19 + i, 19 + i)].sqrt(); // δb_m's rows
            let off = e.nominal.mag_bias_gauss[i] + error[i];
            assert!(
                off.abs() < 3.0 * sigma,
                "seed {seed}, axis {i}: {off:e} G, σ {sigma:e}"
            );
            assert!(
                sigma < ERROR_GAUSS / 3.0,
                "seed {seed}, axis {i}: σ {sigma:e} G"
            );
        }
        assert_eq!(f.filter.mag_counts().rejected, 0);
    }
    let (a_told, a_exact) = (mean(&told), mean(&exact));
    println!(
        "gnss, the magnetometer calibrated to {ERROR_GAUSS} G: attitude error after 30 s \
         {a_told:.4} rad told, {a_exact:.4} rad taken for exact"
    );
    assert_mean_nees_consistent(&told, 4..30, "gnss + mag, calibration error estimated");
    assert!(a_told < 0.5 * a_exact, "{a_told} against {a_exact}");
    let (_, hi) = chi2_mean_bounds(3.0, exact.len());
    let attitude_nees = exact
        .iter()
        .flat_map(|f| f.nees[4..30].iter().map(|n| n[2]));
    let n_exact = attitude_nees.sum::<f64>() / (26 * exact.len()) as f64;
    println!("taken for exact: attitude NEES {n_exact:.2} (upper bound {hi:.2})");
    assert!(n_exact > hi, "{n_exact}");
}

/// GIVEN the ten gnss flights with the barometer, whose reading jumps up by 20 m at 10 s (a
/// pressure step of about 240 Pa: a door, a gust on the port, a bias that changed)
/// THEN behind EKF2's 5 σ gate its samples are refused for 5 s (EKF2's
/// `hgt_fusion_timeout_max`), then its offset is
/// set again from the next one, once, 20 m higher to within 0.1 m, and every later sample is
/// fused: the height's RMSE over the last ten seconds is under 0.6× that on the fix alone. Not
/// that of a barometer that never jumped: the offset starts again from the height the fix
/// gave after 5 s without the barometer, and keeps its error.
#[test]
fn a_barometer_that_jumped_is_fused_again_after_5_s() {
    const JUMP_M: f64 = 20.0;
    fn jump(t: f64, b: &mut BaroSample) {
        if t >= 10.0 {
            b.pressure_altitude_m += JUMP_M;
            b.pressure_pa = isa_pressure_pa(b.pressure_altitude_m);
        }
    }
    let baro = Aids {
        baro: Some(&BaroConfig::PX4_SITL),
        ..Aids::default()
    };
    // EKF2's 5 σ gate (`EstimatorConfig::for_sensors`'), where these tests fly without one
    let gate = |cfg: &mut EstimatorConfig| cfg.innovation_gate_sigma = 5.0;
    let steady = circling_on_gnss_with(baro, gate);
    let jumped = circling_on_gnss_with(
        Aids {
            baro_edit: Some(jump),
            ..baro
        },
        gate,
    );
    let height_rmse =
        |fs: &[Flight]| rms(fs.iter().flat_map(|f| f.errors[20..].iter().map(|e| e.0.z)));
    for (seed, (j, s)) in (300..).zip(jumped.iter().zip(&steady)) {
        let c = j.filter.baro_counts();
        let samples_in_5_s = (5e9 / (BARO_EVERY * IMU_PERIOD_NS) as f64) as u64;
        assert_eq!(c.restarts, 1, "seed {seed}: {c:?}");
        assert_eq!(c.rejected, samples_in_5_s, "seed {seed}: {c:?}");
        assert_eq!(
            c.fused + c.rejected,
            s.filter.baro_counts().fused,
            "seed {seed}: {c:?}"
        );
        let offsets = [j, s].map(|f| f.filter.delayed().nominal.baro_offset_m);
        let moved = offsets[0] - offsets[1];
        assert!(
            (moved - JUMP_M).abs() < 0.1,
            "seed {seed}: the offset moved {moved} m"
        );
    }
    let alone = circling_on_gnss_with(Aids::default(), gate);
    let (j, s, a) = (
        height_rmse(&jumped),
        height_rmse(&steady),
        height_rmse(&alone),
    );
    println!(
        "barometer jumped by {JUMP_M} m at 10 s: height RMSE over 21–30 s {j:.4} m, {s:.4} m \
         without the jump, {a:.4} m on the fix alone"
    );
    assert!(j < 0.6 * a, "{j} m against {a} m on the fix alone");
}

/// GIVEN barometer samples the filter cannot fuse: not a number, measured before its start
/// or after its newest IMU sample, or to a filter without a barometer; and magnetometer
/// samples to a filter without one, or not a number
/// THEN each is counted, none changes the estimate, and a good barometer sample after them
/// is fused.
#[test]
fn bad_barometer_samples_are_refused() {
    let mocap = FixConfig::profile(FixProfile::Mocap);
    let mut cfg = filter_config(&ImuConfig::PX4_SITL, &mocap);
    cfg.baro = Some(BaroFilter::for_sensor(
        &BaroConfig::PX4_SITL,
        PX4_SITL_HOME_ALTITUDE_M,
    ));
    let start = Nominal {
        position_m: Vector3::new(1.0, 2.0, 3.0),
        velocity_m_s: Vector3::zeros(),
        attitude: UnitQuaternion::identity(),
        accel_bias_m_s2: Vector3::zeros(),
        gyro_bias_rad_s: Vector3::zeros(),
        fix_error_m: Vector3::zeros(),
        baro_offset_m: 0.0,
        mag_bias_gauss: Vector3::zeros(),
    };
    let sample = |time_ns: u64, h: f64| BaroSample {
        time_ns,
        pressure_pa: isa_pressure_pa(h),
        pressure_altitude_m: h,
        temperature_k: 288.0,
    };
    let mut filter = Eskf::new(&cfg, G, start);
    filter.push_baro(&sample(0, 491.0)); // before the first IMU sample: no start yet
    let mut imu = Imu::new(&ImuConfig::PX4_SITL, G, 1);
    for k in 0..=600u64 {
        let t = (k * IMU_PERIOD_NS) as f64 * 1e-9;
        assert!(filter.predict(&imu.sample(&at_rest(t), 1e-3)) || k == 0);
        if k == 100 {
            filter.push_baro(&sample(100 * IMU_PERIOD_NS, f64::NAN));
            filter.push_baro(&sample(101 * IMU_PERIOD_NS, 491.0)); // from the future
            filter.push_baro(&sample(0, 491.0)); // before the horizon
        }
    }
    let before = filter.estimate();
    assert_eq!(
        filter.baro_counts(),
        AidCounts {
            fused: 0,
            rejected: 1,
            not_fused: 3,
            restarts: 0,
        }
    );
    assert_eq!(before.nominal.baro_offset_m, 0.0);
    filter.push_baro(&sample(600 * IMU_PERIOD_NS, 491.0));
    for k in 601..=1200u64 {
        let t = (k * IMU_PERIOD_NS) as f64 * 1e-9;
        filter.predict(&imu.sample(&at_rest(t), 1e-3));
    }
    assert_eq!(filter.baro_counts().fused, 1);
    // the first sample sets the offset against the height then (3 m): 488 m
    let offset = filter.estimate().nominal.baro_offset_m;
    assert!((offset - 488.0).abs() < 0.05, "{offset}");

    let mut without = Eskf::new(&filter_config(&ImuConfig::PX4_SITL, &mocap), G, start);
    without.predict(&imu.sample(&at_rest(0.0), 1e-3));
    without.push_baro(&sample(0, 491.0));
    assert_eq!(without.baro_counts().not_fused, 1);
    let field = Vector3::new(0.0, 0.2, -0.4);
    without.push_mag(&MagSample {
        time_ns: 0,
        field_gauss: field,
    });
    assert_eq!(without.mag_counts().not_fused, 1);

    // a magnetometer's sample that is not a number is refused, the filter unchanged
    cfg.mag = Some(MagFilter {
        field_world_gauss: field.into(),
        noise_gauss: 4e-3,
        bias_sigma_gauss: 0.0,
        bias_random_walk_gauss_s_sqrt_hz: 0.0,
    });
    let mut filter = Eskf::new(&cfg, G, start);
    filter.predict(&imu.sample(&at_rest(0.0), 1e-3));
    let mut twin = filter.clone();
    filter.push_mag(&MagSample {
        time_ns: 0,
        field_gauss: Vector3::new(f64::NAN, 0.2, -0.4),
    });
    for k in 1..=600u64 {
        let t = (k * IMU_PERIOD_NS) as f64 * 1e-9;
        let s = imu.sample(&at_rest(t), 1e-3);
        filter.predict(&s);
        twin.predict(&s);
    }
    assert_eq!(filter.mag_counts().rejected, 1);
    assert_eq!(filter.estimate(), twin.estimate());
}

/// GIVEN fixes 50 ms late in motion
/// THEN fused at their measurement time they give a smaller error than the same fixes
/// taken as if measured on arrival, and a fix older than the horizon is refused as too old.
#[test]
fn late_fixes_are_fused_at_their_time() {
    let fix_cfg = FixConfig {
        rate_hz: 50.0,
        latency_ms: 50.0,
        white_noise_m: [0.002, 0.002],
        correlated_noise_m: [0.0, 0.0],
        correlation_time_s: 1.0,
        velocity_noise_m_s: None,
        attitude_noise_rad: None,
    };
    let run = |at_measurement: bool| {
        let mut imu = Imu::new(&ImuConfig::PX4_SITL, G, 5);
        let mut fix = PositionFix::new(&fix_cfg, 6);
        let t0 = circling(0.0);
        let mut filter = Eskf::new(
            &filter_config(&ImuConfig::PX4_SITL, &fix_cfg),
            G,
            Nominal {
                position_m: t0.position_m,
                velocity_m_s: t0.velocity_m_s,
                attitude: t0.attitude,
                accel_bias_m_s2: Vector3::zeros(),
                gyro_bias_rad_s: Vector3::zeros(),
                fix_error_m: Vector3::zeros(),
                baro_offset_m: 0.0,
                mag_bias_gauss: Vector3::zeros(),
            },
        );
        let mut err = Vec::new();
        for k in 0..10_000u64 {
            let truth = circling(k as f64 * 1e-3);
            filter.predict(&imu.sample(&truth, 1e-3));
            if let Some(mut f) = fix.step(&truth) {
                if !at_measurement {
                    f.measured_ns = f.arrival_ns;
                }
                assert_eq!(filter.fuse(&f), FuseStatus::Fused);
            }
            if k > 2000 {
                err.push((filter.estimate().nominal.position_m - truth.position_m).norm());
            }
        }
        (rms(err.into_iter()), filter)
    };
    let (at_time, mut filter) = run(true);
    let (on_arrival, _) = run(false);
    println!("position RMSE: fused at measurement {at_time:.4} m, on arrival {on_arrival:.4} m");
    assert!(
        at_time < 0.25 * on_arrival,
        "{at_time} against {on_arrival}"
    );
    // a fix from before the 500 ms horizon
    let old = sensors::FixSample {
        measured_ns: 9_000_000_000,
        arrival_ns: 9_999_000_000,
        position_m: Vector3::zeros(),
        position_sigma_m: Vector3::repeat(0.01),
        velocity: None,
        attitude: None,
    };
    assert_eq!(filter.fuse(&old), FuseStatus::TooOld);
    let future = sensors::FixSample {
        measured_ns: 20_000_000_000,
        ..old
    };
    assert_eq!(filter.fuse(&future), FuseStatus::FromTheFuture);
}

/// An outlier past the gate and a NaN are refused and leave the estimate as it was; a NaN
/// IMU sample is skipped.
#[test]
fn bad_input_is_refused() {
    let mocap = FixConfig::profile(FixProfile::Mocap);
    let mut f = fly(at_rest, 1.0, &ImuConfig::PX4_SITL, &mocap, 3, |_, cfg| {
        cfg.innovation_gate_sigma = 5.0;
    });
    let before = f.filter.estimate();
    let mut outlier = sensors::FixSample {
        measured_ns: before.time_ns,
        arrival_ns: before.time_ns,
        position_m: at_rest(1.0).position_m + Vector3::new(0.5, 0.0, 0.0),
        position_sigma_m: Vector3::repeat(5e-4),
        velocity: None,
        attitude: None,
    };
    assert_eq!(f.filter.fuse(&outlier), FuseStatus::Rejected);
    outlier.position_m.x = f64::NAN;
    assert_eq!(f.filter.fuse(&outlier), FuseStatus::Rejected);
    assert_eq!(f.filter.estimate(), before);
    let nan = sensors::ImuSample {
        time_ns: before.time_ns + 1_000_000,
        accel_m_s2: Vector3::new(f64::NAN, 0.0, 0.0),
        gyro_rad_s: Vector3::zeros(),
    };
    assert!(!f.filter.predict(&nan));
    assert_eq!(f.filter.estimate(), before);
}

/// GIVEN a filter at rest on motion capture, and then the vehicle 2 m away (the fixes jump,
/// as after a divergence the filter cannot see)
/// WHEN the fixes keep coming
/// THEN the first are refused by the gate, the fifth in a row resets the filter to the fix,
/// and it fuses again from there, within the fix's accuracy.
#[test]
fn a_filter_that_refuses_every_fix_resets_to_them() {
    let imu_cfg = ImuConfig::PX4_SITL;
    let fix_cfg = FixConfig::profile(FixProfile::Mocap);
    let mut cfg = filter_config(&imu_cfg, &fix_cfg);
    cfg.innovation_gate_sigma = 5.0;
    let mut filter = Eskf::new(&cfg, G, {
        let t = at_rest(0.0);
        Nominal {
            position_m: t.position_m,
            velocity_m_s: t.velocity_m_s,
            attitude: t.attitude,
            accel_bias_m_s2: Vector3::zeros(),
            gyro_bias_rad_s: Vector3::zeros(),
            fix_error_m: Vector3::zeros(),
            baro_offset_m: 0.0,
            mag_bias_gauss: Vector3::zeros(),
        }
    });
    let mut imu = Imu::new(&imu_cfg, G, 5);
    let mut fix = PositionFix::new(&fix_cfg, 6);
    let jump = Vector3::new(2.0, 0.0, 0.0);
    let mut statuses = Vec::new();
    for k in 0..=2000u64 {
        let t = (k * IMU_PERIOD_NS) as f64 * 1e-9;
        let truth = at_rest(t);
        filter.predict(&imu.sample(&truth, IMU_PERIOD_NS as f64 * 1e-9));
        if let Some(mut f) = fix.step(&truth) {
            if t >= 1.0 {
                f.position_m += jump;
            }
            statuses.push(filter.fuse(&f));
        }
    }
    let first_refused = statuses
        .iter()
        .position(|s| *s == FuseStatus::Rejected)
        .expect("the jump is refused");
    assert_eq!(
        &statuses[first_refused..first_refused + 5],
        &[
            FuseStatus::Rejected,
            FuseStatus::Rejected,
            FuseStatus::Rejected,
            FuseStatus::Rejected,
            FuseStatus::Reset
        ]
    );
    assert!(
        statuses[first_refused + 5..]
            .iter()
            .all(|s| *s == FuseStatus::Fused)
    );
    let err = filter.estimate().nominal.position_m - (at_rest(2.0).position_m + jump);
    assert!(err.norm() < 3e-3, "{err}");
}

//! Closed-loop helix flights of every variant on the internal point-mass model
//! (section 5.1 / 5.2 scenarios: helix from rest at the origin, 5 m initial y error,
//! optional Table 3 harmonic wind), asserting the limits at every step and tracking-error
//! bounds after the 5 s transient.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::{DT, MODEL, config, fly};
use outer_loop::kinematics::tilt_of;
use outer_loop::{OuterController, OuterStatus};

/// Bounds on the max position-error norm after 5 s for the geometric variant
/// (kx = [4, 4, 6] /s², kv = [3.2, 3.2, 4] /s; measured 0.018 m calm, 1.86 m in wind,
/// the same as PD with equal gains: with the 40° tilt limit nearly reached in wind, the
/// result is sensitive to kv — kv = 3.0 gave 4.0 m).
const GEOMETRIC_CALM_MAX_M: f64 = 0.03;
const GEOMETRIC_WIND_MAX_M: f64 = 2.5;

fn run(variant: &str, wind: bool, max_speed: Option<f64>) -> (common::RunLog, OuterController) {
    let mut c = OuterController::new(&config(variant, max_speed), &MODEL, DT).unwrap();
    let log = fly(&mut c, 20.0, wind);
    let (max, rms) = log.error_after(5.0);
    println!(
        "{variant} wind={wind}: after 5 s max |e| {max:.4} m, rms {rms:.4} m, fallbacks {}",
        c.fallback_count()
    );
    (log, c)
}

fn assert_limits(log: &common::RunLog) {
    let tilt_lim = 40f64.to_radians();
    for o in &log.out {
        assert_eq!(o.status, OuterStatus::Ok);
        assert!(o.target.thrust_n >= MODEL.min_thrust_n && o.target.thrust_n <= MODEL.max_thrust_n);
        assert!(tilt_of(&o.target.attitude) <= tilt_lim + 1e-6);
        assert!((o.target.attitude.norm() - 1.0).abs() < 1e-9);
    }
}

#[test]
fn pd_tracks_helix_calm_and_wind() {
    let (log, _) = run("pd", false, None);
    assert_limits(&log);
    assert!(log.error_after(5.0).0 < 0.05);
    let (log, _) = run("pd", true, None);
    assert_limits(&log);
    assert!(log.error_after(5.0).0 < 2.5);
}

#[test]
fn geometric_tracks_helix_calm_and_wind() {
    // Lee et al.'s translational law with kx = [4, 4, 6] /s², kv = [3.2, 3.2, 4] /s.
    let (log, c) = run("geometric", false, None);
    assert_eq!(c.variant(), outer_loop::OuterVariant::Geometric);
    assert_eq!(c.preview_len(), 1);
    assert_limits(&log);
    assert!(log.error_after(5.0).0 < GEOMETRIC_CALM_MAX_M);
    let (log, _) = run("geometric", true, None);
    assert_limits(&log);
    assert!(log.error_after(5.0).0 < GEOMETRIC_WIND_MAX_M);
}

#[test]
fn mpc_tracks_helix_calm() {
    let (log, c) = run("mpc", false, None);
    assert_limits(&log);
    assert_eq!(c.fallback_count(), 0);
    assert!(log.error_after(5.0).0 < 0.1);
}

#[test]
fn psmc_tracks_helix_calm_and_wind() {
    let (log, _) = run("psmc", false, None);
    assert_limits(&log);
    assert!(log.error_after(5.0).0 < 0.1);
    let (log, _) = run("psmc", true, None);
    assert_limits(&log);
    // PSO compensates the measured wind mismatch; MPC alone loses the helix here.
    assert!(log.error_after(5.0).0 < 0.5);
    let du_max = log
        .out
        .iter()
        .map(|o| o.stats.delta_u[0].abs())
        .fold(0.0, f64::max);
    assert!(du_max <= 0.6 + 1e-12);
}

#[test]
fn speed_limit_holds_in_closed_loop() {
    // GIVEN a 4.5 m/s per-axis limit (the helix needs π m/s, the transient overshoots
    // to ~6.5 m/s without it), THEN every step keeps |v_axis| within the limit plus the
    // mismatch between the Euler model and the lagged plant.
    let (log, _) = run("mpc", false, Some(4.5));
    assert_limits(&log);
    let vmax = log
        .vel
        .iter()
        .map(|v| v.iter().fold(0.0f64, |m, x| m.max(x.abs())))
        .fold(0.0, f64::max);
    println!("max axis speed {vmax:.3}");
    assert!(vmax < 4.5 + 0.3);
}

#[test]
fn psmc_runs_are_bit_identical() {
    let (a, _) = run("psmc", true, None);
    let (b, _) = run("psmc", true, None);
    for (x, y) in a.out.iter().zip(&b.out) {
        assert_eq!(x.target.thrust_n.to_bits(), y.target.thrust_n.to_bits());
        assert_eq!(
            x.stats.delta_u.map(f64::to_bits),
            y.stats.delta_u.map(f64::to_bits)
        );
    }
}

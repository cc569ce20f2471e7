//! The MPC's documented fallback (`OuterStatus::SolverFallback`): when the QP is not
//! `Solved`, the previous plan shifted one step per failed solve is applied, within the
//! thrust and tilt limits. The failure is forced with a one-iteration budget
//! (`Mpc::set_max_iterations(1)`: Clarabel stops with `MaxIterations`) and Clarabel called at
//! every step (`QpMethod::Kept`: no step is settled by the unconstrained optimum).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::{DT, MODEL, PointMass, config, helix};
use nalgebra::Vector3;
use outer_loop::kinematics::{ThrustLimits, clamp_tilt_inputs, tilt_of};
use outer_loop::mpc::QpMethod;
use outer_loop::psmc::PsmcController;
use outer_loop::{
    AttitudeTarget, OuterController, OuterInput, OuterStatus, ReferenceSample, StateSensing,
};

fn limits() -> ThrustLimits {
    ThrustLimits {
        min_thrust_n: MODEL.min_thrust_n,
        max_thrust_n: MODEL.max_thrust_n,
        tilt_limit_rad: 40f64.to_radians(),
    }
}

fn preview(t: f64, n: usize) -> Vec<ReferenceSample> {
    (0..n).map(|i| helix(t + i as f64 * DT)).collect()
}

fn assert_within_limits(t: &AttitudeTarget) {
    let l = limits();
    assert!(t.thrust_n >= l.min_thrust_n && t.thrust_n <= l.max_thrust_n);
    assert!(tilt_of(&t.attitude) <= l.tilt_limit_rad + 1e-9);
    assert!((t.attitude.norm() - 1.0).abs() < 1e-12);
}

/// The target `PsmcController` makes of an input `u = [ux, uy, U1]` (module docs of
/// `psmc`): radial tilt clamp, vertical-thrust preserving rescale, thrust clamp.
fn expected_target(u: [f64; 3], body_z: &Vector3<f64>) -> ([f64; 2], f64) {
    let l = limits();
    let (ux, uy) = clamp_tilt_inputs(u[0], u[1], l.tilt_limit_rad);
    let cos_new = (1.0 - ux * ux - uy * uy).max(0.0).sqrt().max(0.2);
    let u1 = (u[2] * body_z.z.max(0.2) / cos_new).clamp(l.min_thrust_n, l.max_thrust_n);
    ([ux, uy], u1)
}

#[test]
fn failed_solves_apply_the_previous_plan_shifted() {
    // GIVEN the MPC flying the helix from rest for 1 s with every solve successful
    let cfg = config("mpc", None);
    let mut ctl = PsmcController::new(
        cfg.mpc.as_ref().unwrap(),
        None,
        None,
        StateSensing::EXACT,
        &MODEL,
        limits(),
        DT,
    );
    let n = ctl.preview_len();
    let mut plant = PointMass::at_rest();
    let mut t = 0.0;
    for _ in 0..50 {
        let refs = preview(t, n);
        let bz = plant.q * Vector3::z();
        let (target, status, _) = ctl.step(&plant.p, &plant.v, &bz, &refs, DT);
        assert_eq!(status, OuterStatus::Ok);
        plant.advance(t, DT, &target.attitude, target.thrust_n, false);
        t += DT;
    }
    let (plan, age) = ctl.plan();
    assert_eq!(age, 0);
    let plan: Vec<[f64; 3]> = plan.to_vec();
    assert_eq!(plan.len(), ctl.mpc().prediction_horizon());

    // WHEN the solver gets a one-iteration budget for 5 steps
    ctl.mpc_mut().set_qp_method(QpMethod::Kept);
    ctl.mpc_mut().set_max_iterations(1);
    for (k, planned) in plan.iter().enumerate().take(6).skip(1) {
        let refs = preview(t, n);
        let bz = plant.q * Vector3::z();
        let (target, status, stats) = ctl.step(&plant.p, &plant.v, &bz, &refs, DT);
        // THEN each step reports the fallback and applies plan[k] of the last solved plan
        assert_eq!(status, OuterStatus::SolverFallback, "step {k}");
        assert!(stats.qp_iterations <= 1);
        assert_eq!(ctl.plan().1, k);
        let (uxy, u1) = expected_target(*planned, &bz);
        let z = target.attitude * Vector3::z();
        assert!(
            (z.x - uxy[0]).abs() < 1e-9 && (z.y - uxy[1]).abs() < 1e-9,
            "step {k}: body z {z} vs plan {uxy:?}"
        );
        assert!((target.thrust_n - u1).abs() < 1e-9, "step {k}");
        // AND the target stays within the limits
        assert_within_limits(&target);
        plant.advance(t, DT, &target.attitude, target.thrust_n, false);
        t += DT;
    }

    // WHEN the budget is restored THEN the next solve succeeds and the plan is fresh
    ctl.mpc_mut().set_max_iterations(200);
    let refs = preview(t, n);
    let bz = plant.q * Vector3::z();
    let (target, status, _) = ctl.step(&plant.p, &plant.v, &bz, &refs, DT);
    assert_eq!(status, OuterStatus::Ok);
    assert_eq!(ctl.plan().1, 0);
    assert_within_limits(&target);
}

#[test]
fn failure_before_any_plan_uses_the_reference_input_within_limits() {
    // GIVEN an MPC controller that never solved, and a one-iteration budget,
    // at the helix start (5 m error: the plan would saturate the tilt)
    let mut c = OuterController::new(&config("mpc", None), &MODEL, DT).unwrap();
    c.mpc_mut().unwrap().set_qp_method(QpMethod::Kept);
    c.mpc_mut().unwrap().set_max_iterations(1);
    assert_eq!(c.mpc_mut().unwrap().max_iterations(), 1);
    let refs = preview(0.0, c.preview_len());
    let input = OuterInput {
        position_m: Vector3::zeros(),
        velocity_m_s: Vector3::zeros(),
        attitude: nalgebra::UnitQuaternion::identity(),
        reference: &refs,
    };
    // WHEN it steps twice
    for k in 1..=2 {
        let out = c.step(&input, DT);
        // THEN the status is the fallback, the count goes up, and the target is the eq. (21)
        // reference input of the helix at t = 0 (feed-forward only) within the limits
        assert_eq!(out.status, OuterStatus::SolverFallback);
        assert_eq!(c.fallback_count(), k);
        assert_within_limits(&out.target);
        if k > 1 {
            continue; // the operating point (last thrust) has moved
        }
        let ff = helix(0.0).acceleration_m_s2;
        let z = out.target.attitude * Vector3::z();
        let ux_ref = MODEL.mass_kg * ff.x / MODEL.hover_thrust_n();
        let uy_ref = MODEL.mass_kg * ff.y / MODEL.hover_thrust_n();
        assert!((z.x - ux_ref).abs() < 1e-9 && (z.y - uy_ref).abs() < 1e-9);
    }
    // PD has no MPC stage to configure
    let mut pd = OuterController::new(&config("pd", None), &MODEL, DT).unwrap();
    assert!(pd.mpc_mut().is_none());
}

//! The offset-free MPC of the `tuned` parameter set on the internal point mass (attitude lag
//! 50 ms, thrust lag 20 ms: not the controller's own model): a constant external force
//! leaves no steady-state position error with the MPC alone (no PSO, no integral state),
//! the observer's estimate converges to the applied force, and a sideways step at the tilt
//! limit keeps the altitude.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::{DT, MODEL, PointMass, tuned_mpc};
use nalgebra::Vector3;
use outer_loop::{OuterConfig, OuterController, ReferenceSample};

#[test]
fn constant_force_leaves_no_steady_state_error_and_is_estimated() {
    // GIVEN a hover point and a constant force of (3, -2, 1.5) N on the 1 kg vehicle
    let force = Vector3::new(3.0, -2.0, 1.5);
    let mut c = OuterController::new(&tuned_mpc(), &MODEL, DT).unwrap();
    let target = Vector3::new(0.0, 0.0, 2.0);
    let mut plant = PointMass::at_rest();
    plant.p = target;
    let refs = vec![ReferenceSample::hold(target, 0.0); c.preview_len()];
    let mut settled_at = None;
    let mut errors = Vec::new();
    for k in 0..(10.0 / DT) as usize {
        let t = k as f64 * DT;
        let out = c.step(&plant.input(&refs), DT);
        let d = c.disturbance_estimate().unwrap();
        if settled_at.is_none() && (d * MODEL.mass_kg - force).norm() < 0.02 * force.norm() {
            settled_at = Some(t);
        }
        plant.advance_with(t, DT, &out.target.attitude, out.target.thrust_n, &|_| force);
        errors.push((t, (plant.p - target).norm()));
    }
    // THEN the estimate is within 2 % of the force within 0.5 s (10 time constants of 0.05 s)
    let settled = settled_at.expect("the estimate never came within 2 % of the force");
    println!("estimate within 2 % after {settled:.2} s");
    assert!(settled < 0.5, "estimate settled after {settled} s");
    let d = c.disturbance_estimate().unwrap() * MODEL.mass_kg;
    assert!(
        (d - force).norm() < 1e-6 * force.norm(),
        "final estimate {d:?}"
    );
    // AND the position error vanishes: below 1 mm after 3 s, below 1 µm at the end
    let worst_after_3 = errors
        .iter()
        .filter(|(t, _)| *t >= 3.0)
        .map(|e| e.1)
        .fold(0.0, f64::max);
    let last = errors.last().unwrap().1;
    println!("max error after 3 s {worst_after_3:.2e} m, final {last:.2e} m");
    assert!(worst_after_3 < 1e-3, "{worst_after_3}");
    assert!(last < 1e-6, "{last}");
}

#[test]
fn without_the_observer_the_same_force_leaves_an_offset() {
    // The paper's structure with the integral weights at zero: the force shows as an offset,
    // which is what the observer removes (so the test above cannot pass by accident).
    let mut cfg = tuned_mpc();
    cfg.observer = None;
    let force = Vector3::new(3.0, -2.0, 1.5);
    let mut c = OuterController::new(&cfg, &MODEL, DT).unwrap();
    assert!(c.disturbance_estimate().is_none());
    let target = Vector3::new(0.0, 0.0, 2.0);
    let mut plant = PointMass::at_rest();
    plant.p = target;
    let refs = vec![ReferenceSample::hold(target, 0.0); c.preview_len()];
    for k in 0..(10.0 / DT) as usize {
        let out = c.step(&plant.input(&refs), DT);
        plant.advance_with(
            k as f64 * DT,
            DT,
            &out.target.attitude,
            out.target.thrust_n,
            &|_| force,
        );
    }
    let offset = (plant.p - target).norm();
    println!("offset without observer {offset:.3} m");
    assert!(offset > 0.01, "{offset}");
}

/// Flies a 5 m sideways step from hover at 2 m with `cfg` on the lagged point mass; returns
/// the largest altitude error over 4 s and the position error at the end, m.
fn sideways_step(cfg: &OuterConfig) -> (f64, f64) {
    let mut c = OuterController::new(cfg, &MODEL, DT).unwrap();
    let mut plant = PointMass::at_rest();
    plant.p = Vector3::new(0.0, 0.0, 2.0);
    let target = Vector3::new(0.0, 5.0, 2.0);
    let refs = vec![ReferenceSample::hold(target, 0.0); c.preview_len()];
    let mut worst_z: f64 = 0.0;
    for k in 0..(4.0 / DT) as usize {
        let out = c.step(&plant.input(&refs), DT);
        plant.advance(
            k as f64 * DT,
            DT,
            &out.target.attitude,
            out.target.thrust_n,
            false,
        );
        worst_z = worst_z.max((plant.p.z - target.z).abs());
    }
    (worst_z, (plant.p - target).norm())
}

#[test]
fn a_sideways_step_at_the_tilt_limit_keeps_the_altitude_with_specific_thrust_inputs() {
    // GIVEN hover at 2 m and the reference 5 m to the side (the tilt limit binds)
    // WHEN the tuned MPC flies it, planning the specific thrust and delivering the vertical
    // thrust at the tilt its lag model predicts
    let tuned = tuned_mpc();
    assert_eq!(
        tuned.mpc.as_ref().unwrap().inputs,
        Some(outer_loop::config::MpcInputs::SpecificThrust)
    );
    let (z_err, end_err) = sideways_step(&tuned);
    // AND, for contrast, the same weights on the paper's inputs (R = 1 on ux is 1/g² on the
    // specific thrust)
    let mut paper_inputs = tuned.clone();
    let mpc = paper_inputs.mpc.as_mut().unwrap();
    mpc.inputs = Some(outer_loop::config::MpcInputs::ThrustDirection);
    mpc.r_xy_diag = [1.0, 1.0];
    let (z_err_paper, end_err_paper) = sideways_step(&paper_inputs);
    println!(
        "largest altitude error: specific thrust {z_err:.4} m, paper inputs {z_err_paper:.4} m; \
         at 4 s {end_err:.2e} / {end_err_paper:.2e} m"
    );
    // THEN the altitude stays within 5 cm (measured 3.0 cm; the point mass's 20 ms thrust lag
    // is not in the model), less than half of what the paper's inputs lose (measured
    // 10.2 cm), and the step is complete (1 mm) after 4 s
    assert!(z_err < 0.05, "{z_err}");
    assert!(z_err < 0.5 * z_err_paper, "{z_err} vs {z_err_paper}");
    assert!(end_err < 1e-3, "{end_err}");
}

//! The MPC's kept solver (Clarabel's data updated in place each step) against a new solver
//! every step: over a closed-loop helix flight in wind, fed the same measurements, both
//! controllers command the same thrust and attitude, with the paper's inputs and with the
//! tuned set's specific-thrust inputs. (The kept solver against the independent ECOS
//! reference, case after case, is in `mpc_reference.rs`.)
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::{DT, MODEL, PointMass, config, helix, tuned_mpc};
use outer_loop::{OuterConfig, OuterController, ReferenceSample};

/// Flies the helix in wind with the kept solver and steps a cold twin on the same inputs;
/// returns the largest differences in thrust (N) and attitude (rad) over the flight.
fn kept_against_cold(cfg: &OuterConfig) -> (f64, f64) {
    let mut kept = OuterController::new(cfg, &MODEL, DT).unwrap();
    let mut cold = OuterController::new(cfg, &MODEL, DT).unwrap();
    cold.mpc_mut().unwrap().set_solver_reuse(false);
    let mut plant = PointMass::at_rest();
    let n = kept.preview_len();
    let (mut d_thrust, mut d_att): (f64, f64) = (0.0, 0.0);
    for k in 0..(12.0 / DT) as usize {
        let t = k as f64 * DT;
        let refs: Vec<ReferenceSample> = (0..n).map(|i| helix(t + i as f64 * DT)).collect();
        let input = plant.input(&refs);
        let a = kept.step(&input, DT);
        let b = cold.step(&input, DT);
        assert_eq!(a.status, b.status, "step {k}");
        d_thrust = d_thrust.max((a.target.thrust_n - b.target.thrust_n).abs());
        d_att = d_att.max(a.target.attitude.angle_to(&b.target.attitude));
        plant.advance(t, DT, &a.target.attitude, a.target.thrust_n, true);
    }
    (d_thrust, d_att)
}

#[test]
fn the_kept_solver_commands_what_a_new_solver_would() {
    // GIVEN the same measurements every step, through the 5 m start (constraints active)
    // and the Table 3 wind
    for (name, cfg) in [
        ("paper inputs", config("mpc", None)),
        ("specific thrust", tuned_mpc()),
    ] {
        // WHEN one MPC keeps its solver and the other builds a new one every step
        let (d_thrust, d_att) = kept_against_cold(&cfg);
        println!("{name}: largest difference thrust {d_thrust:.2e} N, attitude {d_att:.2e} rad");
        // THEN every step has the same status and the same commands to 1e-9 (measured: equal
        // to the last bit in thrust, 6e-17 rad in attitude; without equilibration, which the
        // MPC leaves off, a kept solver's data are exactly a new one's)
        assert!(d_thrust <= 1e-9, "{name}: thrust differs by {d_thrust} N");
        assert!(d_att <= 1e-9, "{name}: attitude differs by {d_att} rad");
    }
}

//! The MPC's ways of solving its QP against a new Clarabel solver every step (the cold
//! path): over a closed-loop helix flight in wind, fed the same measurements, the kept solver
//! (data updated in place) and the default (the unconstrained optimum where it is feasible,
//! else the active-set method hot-started from the step before, else the kept solver) command
//! the same thrust and attitude as the cold path, with the
//! paper's inputs and with the tuned set's specific-thrust inputs. (The kept solver against
//! the independent ECOS reference, case after case, is in `mpc_reference.rs`.)
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::{DT, MODEL, PointMass, config, helix, tuned_mpc};
use outer_loop::mpc::{QpMethod, QpPath};
use outer_loop::{OuterConfig, OuterController, ReferenceSample};

/// What a flight with `method` differed from its cold twin by.
#[derive(Debug)]
struct Difference {
    thrust_n: f64,
    attitude_rad: f64,
    /// Steps the unconstrained optimum settled, steps the active-set method settled, and
    /// steps Clarabel solved.
    unconstrained: usize,
    active_set: usize,
    clarabel: usize,
}

impl Difference {
    /// The thrust within `thrust_n` and the attitude within `attitude_rad` of the cold twin's.
    fn assert_within(&self, name: &str, thrust_n: f64, attitude_rad: f64) {
        assert!(
            self.thrust_n <= thrust_n,
            "{name}: thrust differs by {} N",
            self.thrust_n
        );
        assert!(
            self.attitude_rad <= attitude_rad,
            "{name}: attitude differs by {} rad",
            self.attitude_rad
        );
    }
}

/// Flies the helix in wind with `method` and steps a cold twin on the same inputs.
fn against_cold(cfg: &OuterConfig, method: QpMethod) -> Difference {
    let mut ctl = OuterController::new(cfg, &MODEL, DT).unwrap();
    ctl.mpc_mut().unwrap().set_qp_method(method);
    let mut cold = OuterController::new(cfg, &MODEL, DT).unwrap();
    cold.mpc_mut().unwrap().set_qp_method(QpMethod::Cold);
    let mut plant = PointMass::at_rest();
    let n = ctl.preview_len();
    let mut d = Difference {
        thrust_n: 0.0,
        attitude_rad: 0.0,
        unconstrained: 0,
        active_set: 0,
        clarabel: 0,
    };
    for k in 0..(12.0 / DT) as usize {
        let t = k as f64 * DT;
        let refs: Vec<ReferenceSample> = (0..n).map(|i| helix(t + i as f64 * DT)).collect();
        let input = plant.input(&refs);
        let a = ctl.step(&input, DT);
        let b = cold.step(&input, DT);
        assert_eq!(a.status, b.status, "step {k}");
        assert_eq!(b.stats.qp_path, Some(QpPath::Cold), "step {k}");
        match a.stats.qp_path {
            Some(QpPath::Unconstrained) => d.unconstrained += 1,
            Some(QpPath::ActiveSet) => d.active_set += 1,
            Some(QpPath::Kept) => d.clarabel += 1,
            other => panic!("step {k}: solved by {other:?} under {method:?}"),
        }
        d.thrust_n = d
            .thrust_n
            .max((a.target.thrust_n - b.target.thrust_n).abs());
        d.attitude_rad = d
            .attitude_rad
            .max(a.target.attitude.angle_to(&b.target.attitude));
        plant.advance(t, DT, &a.target.attitude, a.target.thrust_n, true);
    }
    d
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
        let d = against_cold(&cfg, QpMethod::Kept);
        println!(
            "{name}: largest difference thrust {:.2e} N, attitude {:.2e} rad",
            d.thrust_n, d.attitude_rad
        );
        // THEN every step has the same status and the same commands to 1e-9 (measured: equal
        // to the last bit in thrust, 6e-17 rad in attitude; without equilibration, which the
        // MPC leaves off, a kept solver's data are exactly a new one's)
        assert_eq!((d.unconstrained, d.active_set), (0, 0), "{name}");
        d.assert_within(name, 1e-9, 1e-9);
    }
}

#[test]
fn the_rigs_way_commands_what_clarabel_would() {
    // GIVEN the same flight: with the tuned set's inputs and weights, constraints active in
    // the 5 m start and inactive once on the helix; with the paper's (R = 1 on a
    // dimensionless tilt input) the unconstrained plan asks for 28 to 60 times the tilt limit
    // at every step, so a constraint binds at every one
    for (name, cfg, free_steps) in [
        ("paper inputs", config("mpc", None), false),
        ("specific thrust", tuned_mpc(), true),
    ] {
        // WHEN one MPC solves the rig's way (the unconstrained optimum where it is feasible,
        // else the active set from the step before, else Clarabel) and the other builds a
        // new Clarabel solver every step
        let d = against_cold(&cfg, QpMethod::ActiveSet);
        println!(
            "{name}: {} steps settled unconstrained, {} by the active set, {} by clarabel; largest difference thrust {:.2e} N, attitude {:.2e} rad",
            d.unconstrained, d.active_set, d.clarabel, d.thrust_n, d.attitude_rad
        );
        // THEN the ways expected were taken: Clarabel only where no step before gives an
        // active set to start from (the first constrained step of a transient), or where
        // the active-set method does not settle; and the commands agree to the accuracy of
        // Clarabel's default tolerances, carried on by the controllers' disturbance
        // observers: measured 3.0e-3 N (0.03 % of hover) and 2.6e-4 rad, which grow from a
        // step where the cold solve is 1.2e-3 N off. The cold twin is the less exact one:
        // problem by problem the active-set optimum is within 6e-7 of Clarabel's at tight
        // tolerances and its objective no higher (`mpc.rs`,
        // `the_active_set_optimum_from_a_hot_start_is_clarabels_at_tight_tolerances`), and a
        // feasible unconstrained optimum is exact (`mpc.rs`,
        // `a_feasible_unconstrained_optimum_is_the_qps_optimum_and_clarabels`)
        if free_steps {
            assert!(d.unconstrained > d.active_set, "{name}: {d:?}");
        } else {
            assert_eq!(d.unconstrained, 0, "{name}");
        }
        assert!(
            d.active_set > 0,
            "{name}: the start never reached a constraint"
        );
        // (measured: paper inputs 12 of 600 constrained steps by Clarabel, specific thrust
        // 5 of 52)
        assert!(
            d.clarabel * 5 <= d.active_set,
            "{name}: clarabel at {} of {} constrained steps",
            d.clarabel,
            d.clarabel + d.active_set
        );
        d.assert_within(name, 1e-2, 1e-3);
    }
}

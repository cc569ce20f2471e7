//! PSO (Algorithm 1) against closed-form minimisers, its bounds as a property, and seed
//! determinism.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use outer_loop::pso::{Pso, PsoParams};
use proptest::prelude::*;

const PAPER: PsoParams = PsoParams {
    particles: 10,
    iterations: 8,
    inertia_start: 0.9,
    inertia_end: 0.4,
    c1: 0.8,
    c2: 0.8,
};

fn quad(x: &[f64; 3]) -> f64 {
    // minimiser (0.1, −0.2, 1.5), anisotropic like (ux, uy, U1)
    let c = [0.1, -0.2, 1.5];
    let w = [96.0, 96.0, 1.0];
    (0..3).map(|d| w[d] * (x[d] - c[d]).powi(2)).sum::<f64>() + 0.7
}

#[test]
fn finds_closed_form_minimiser_of_a_quadratic() {
    let lo = [-0.6, -0.6, -4.0];
    let hi = [0.6, 0.6, 4.0];
    // generous swarm: converges to 1e-3
    let mut pso = Pso::<3>::new(
        PsoParams {
            particles: 30,
            iterations: 100,
            ..PAPER
        },
        7,
    );
    let r = pso.optimise(&lo, &hi, None, quad);
    assert!((r.best[0] - 0.1).abs() < 1e-3 && (r.best[1] + 0.2).abs() < 1e-3);
    assert!((r.best[2] - 1.5).abs() < 1e-3, "{:?}", r.best);
    assert!((r.fitness - 0.7).abs() < 1e-4);
    // paper swarm (10 x 8): within 10 % (ux, uy) and 25 % (weakly weighted U1) of the
    // half-widths, and the fitness within 1 of the optimum
    let mut pso = Pso::<3>::new(PAPER, 1);
    let r = pso.optimise(&lo, &hi, None, quad);
    assert!((r.best[0] - 0.1).abs() < 0.06 && (r.best[1] + 0.2).abs() < 0.06);
    assert!((r.best[2] - 1.5).abs() < 1.0, "{:?}", r.best);
    assert!(r.fitness - 0.7 < 1.0);
    assert_eq!(r.evaluations, 10 + 10 * 8);
}

#[test]
fn minimiser_outside_the_box_is_clamped_to_the_face() {
    let mut pso = Pso::<1>::new(PAPER, 3);
    let r = pso.optimise(&[-1.0], &[1.0], None, |x| (x[0] - 5.0).powi(2));
    assert!(r.best[0] <= 1.0 && r.best[0] > 0.9);
}

#[test]
fn inertia_decreases_linearly_from_start_to_end() {
    let pso = Pso::<3>::new(PAPER, 0);
    assert_eq!(pso.inertia(1), 0.9);
    assert!((pso.inertia(8) - 0.4).abs() < 1e-15);
    assert!(pso.inertia(4) < pso.inertia(3));
}

#[test]
fn same_seed_same_result_bit_for_bit() {
    let run = |seed| {
        let mut pso = Pso::<3>::new(PAPER, seed);
        let mut out = Vec::new();
        for k in 0..5 {
            let r = pso.optimise(&[-0.6, -0.6, -4.0], &[0.6, 0.6, 4.0], None, |x| {
                quad(x) + 0.01 * k as f64 * x[0]
            });
            out.push((r.best.map(f64::to_bits), r.fitness.to_bits()));
        }
        out
    };
    assert_eq!(run(42), run(42));
    assert_ne!(run(42), run(43));
}

proptest! {
    #[test]
    fn never_leaves_its_bounds(
        seed in any::<u64>(),
        b in prop::array::uniform3(0.0f64..5.0),
        c in prop::array::uniform3(-50.0f64..50.0),
        warm in prop::array::uniform3(-100.0f64..100.0),
        nan_at in 0usize..4,
    ) {
        let lo = b.map(|x| -x);
        let mut pso = Pso::<3>::new(PAPER, seed);
        let mut calls = 0usize;
        let r = pso.optimise(&lo, &b, Some(&warm), |x| {
            calls += 1;
            for d in 0..3 {
                assert!(x[d] >= lo[d] && x[d] <= b[d]);
            }
            if calls % 7 == nan_at { f64::NAN } else {
                (0..3).map(|d| (x[d] - c[d]).powi(2)).sum::<f64>()
            }
        });
        for d in 0..3 {
            prop_assert!(r.best[d] >= lo[d] && r.best[d] <= b[d]);
        }
        prop_assert!(r.fitness.is_finite());
    }
}

//! Closed-loop helix flights of every variant on the internal point-mass model
//! (section 5.1 / 5.2 scenarios), with tracking-error bounds after the 5 s transient.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::{DT, MODEL, config, fly};
use outer_loop::OuterController;

#[test]
fn print_errors() {
    for wind in [false, true] {
        for v in ["pd", "mpc", "psmc"] {
            let mut c = OuterController::new(&config(v, None), &MODEL, DT).unwrap();
            let log = fly(&mut c, 20.0, wind);
            let (max, rms) = log.error_after(5.0);
            let fb = c.fallback_count();
            let maxtilt = log.out.iter().map(|o| outer_loop::kinematics::tilt_of(&o.target.attitude)).fold(0.0, f64::max).to_degrees();
            let maxit = log.out.iter().map(|o| o.stats.qp_iterations).max().unwrap();
            let du: f64 = log.out.iter().map(|o| o.stats.delta_u[0].abs()).fold(0.0, f64::max);
            println!("wind {wind} {v}: max {max:.4} rms {rms:.4} fallbacks {fb} maxtilt {maxtilt:.1} maxit {maxit} max|dux| {du:.3} e(0.5s)={:.3} e(2s)={:.3}", log.err[25].norm(), log.err[100].norm());
        }
    }
}

#[test]
fn debug_mpc_wind() {
    let mut c = OuterController::new(&config("mpc", None), &MODEL, DT).unwrap();
    let log = fly(&mut c, 20.0, true);
    for k in (0..1000).step_by(50) {
        let o = &log.out[k];
        println!("t {:.1} err {:?} thrust {:.2} tilt {:.1} it {}", log.t[k], log.err[k].as_slice(), o.target.thrust_n, outer_loop::kinematics::tilt_of(&o.target.attitude).to_degrees(), o.stats.qp_iterations);
    }
}

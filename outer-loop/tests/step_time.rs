//! Wall-clock step time of each variant on the calm helix (informational; `--ignored`).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::{DT, MODEL, config, helix};
use outer_loop::{OuterController, OuterInput, ReferenceSample};

#[test]
#[ignore = "timing, run with --release -- --ignored --nocapture"]
fn step_times() {
    for v in ["pd", "mpc", "psmc"] {
        let mut c = OuterController::new(&config(v, None), &MODEL, DT).unwrap();
        let mut plant = common::PointMass::at_rest();
        let mut ns = Vec::new();
        for k in 0..1000 {
            let t = k as f64 * DT;
            let refs: Vec<ReferenceSample> = (0..c.preview_len())
                .map(|i| helix(t + i as f64 * DT))
                .collect();
            let input = OuterInput {
                position_m: plant.p,
                velocity_m_s: plant.v,
                attitude: plant.q,
                reference: &refs,
            };
            let t0 = std::time::Instant::now();
            let out = c.step(&input, DT);
            ns.push(t0.elapsed().as_nanos() as u64);
            plant.advance(t, DT, &out.target.attitude, out.target.thrust_n, false);
        }
        ns.sort_unstable();
        println!(
            "{v}: p50 {} us, p99 {} us, max {} us",
            ns[500] / 1000,
            ns[990] / 1000,
            ns[999] / 1000
        );
    }
}

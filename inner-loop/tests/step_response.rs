//! 20° roll step responses of every inner-loop variant (the geometric one's larger steps are
//! in `geometric_step.rs`) on the linear and nonlinear
//! single-axis models, with stated settling-time (2 % band) and overshoot bounds.
//!
//! Linear: `θ'' = τ / Ixx`, exact ZOH, angle error `θ_sp − θ`, law called directly.
//! Nonlinear: rigid-body rotation `I ω̇ = τ − ω × I ω` (eq. 41) with quaternion kinematics,
//! RK4 with 8 substeps per control period, driven through `InnerController::step`.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use inner_loop::attitude::AxisErrors;
use inner_loop::config::InnerConfig;
use inner_loop::lqr::LqrLaw;
use inner_loop::{AttitudeModel, InnerController, InnerInput, InnerStatus, InnerVariant};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

const DT: f64 = 0.002;
const STEP_RAD: f64 = 20.0 * std::f64::consts::PI / 180.0;
const T_END: f64 = 3.0;

fn config(variant: &str) -> InnerConfig {
    let lqr = |sched: &str, relax: &str| {
        format!(
            r#"
            controller = "lqr"
            [lqr]
            design = "discrete"
            q_diag = [200.0, 200.0, 2.0, 2.0]
            q_yaw_diag = [20.0, 2.0]
            r_diag = [1.0, 1.0, 1.0]
            scheduling = "{sched}"
            relaxation = "{relax}"
            relaxation_epsilon = 1e-4
            speed_low_m_s = 1.0
            speed_high_m_s = 3.0
            speed_q_factor = 1.4
            energy_rho = 5.0
            energy_q_factor_max = 3.0
            schedule_grid_points = 9
            "#
        )
    };
    let text = match variant {
        "pd" => r#"
            controller = "pd"
            [pd]
            kp_nm_per_rad = [1.6, 1.6, 1.0]
            kd_nm_s_per_rad = [0.11, 0.11, 0.1]
            "#
        .to_string(),
        "lqr" => lqr("none", "off"),
        "lqr_speed" => lqr("speed", "off"),
        "lqr_energy" => lqr("energy", "off"),
        "lqr_relaxed" => lqr("none", "paper"),
        "lqr_full" => lqr("speed", "paper"),
        "mpc" => r#"
            controller = "mpc"
            [mpc]
            horizon_steps = 10
            q_diag = [200.0, 200.0, 2.0, 2.0]
            q_yaw_diag = [20.0, 2.0]
            r_diag = [1.0, 1.0, 1.0]
            torque_limit_nm = [0.5, 0.5, 0.1]
            max_iter = 50
            time_limit_ms = 100.0
            "#
        .to_string(),
        "geometric" => r#"
            controller = "geometric"
            [geometric]
            kr_nm_per_rad = [1.6, 1.6, 0.8]
            kw_nm_s_per_rad = [0.12, 0.12, 0.12]
            "#
        .to_string(),
        v => panic!("unknown {v}"),
    };
    toml::from_str(&text).unwrap()
}

#[derive(Debug)]
struct Metrics {
    settling_s: f64,
    overshoot_pct: f64,
}

fn metrics(trace: &[(f64, f64)]) -> Metrics {
    let band = 0.02 * STEP_RAD;
    let peak = trace.iter().map(|(_, th)| *th).fold(f64::MIN, f64::max);
    let last_out = trace
        .iter()
        .rposition(|(_, th)| (th - STEP_RAD).abs() > band);
    let settling_s = match last_out {
        Some(i) if i + 1 < trace.len() => trace[i + 1].0,
        Some(_) => f64::INFINITY,
        None => 0.0,
    };
    Metrics {
        settling_s,
        overshoot_pct: ((peak - STEP_RAD) / STEP_RAD * 100.0).max(0.0),
    }
}

fn linear_response(variant: &str, speed_m_s: f64) -> Metrics {
    let cfg = config(variant);
    let law = LqrLaw::new(cfg.lqr.as_ref().unwrap(), &AttitudeModel::paper(), DT).unwrap();
    let ixx = 4e-3;
    let (mut th, mut w) = (0.0, 0.0);
    let mut trace = Vec::new();
    let mut t = 0.0;
    while t < T_END {
        let err = AxisErrors {
            angle_rad: Vector3::new(STEP_RAD - th, 0.0, 0.0),
            rate_rad_s: Vector3::new(w, 0.0, 0.0),
        };
        let tau = law.torque(&err, speed_m_s).x;
        th += w * DT + tau / ixx * DT * DT / 2.0;
        w += tau / ixx * DT;
        t += DT;
        trace.push((t, th));
    }
    metrics(&trace)
}

fn rigid_body_rhs(
    q: &Quaternion<f64>,
    w: &Vector3<f64>,
    tau: &Vector3<f64>,
    inertia: &Vector3<f64>,
) -> (Quaternion<f64>, Vector3<f64>) {
    let iw = inertia.component_mul(w);
    let dw = (tau - w.cross(&iw)).component_div(inertia);
    let dq = q * Quaternion::from_imag(*w) * 0.5;
    (dq, dw)
}

fn nonlinear_response(variant: &str, speed_m_s: f64) -> (Metrics, InnerVariant, f64) {
    let model = AttitudeModel::paper();
    let mut ctl = InnerController::new(&config(variant), &model, DT).unwrap();
    let sp = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), STEP_RAD);
    let mut q = *UnitQuaternion::identity().quaternion();
    let mut w = Vector3::zeros();
    let mut trace = Vec::new();
    let mut t = 0.0;
    let mut worst_step_s: f64 = 0.0;
    while t < T_END {
        let input = InnerInput {
            attitude: UnitQuaternion::from_quaternion(q),
            body_rates_rad_s: w,
            attitude_sp: sp,
            thrust_sp_n: 9.8,
            yaw_rate_sp_rad_s: 0.0,
            reference_speed_m_s: speed_m_s,
        };
        let t0 = std::time::Instant::now();
        let out = ctl.step(&input, DT);
        worst_step_s = worst_step_s.max(t0.elapsed().as_secs_f64());
        assert_ne!(out.status, InnerStatus::NonFinite);
        let tau = out.wrench.torque_nm;
        let h = DT / 8.0;
        for _ in 0..8 {
            let (k1q, k1w) = rigid_body_rhs(&q, &w, &tau, &model.inertia_kg_m2);
            let (k2q, k2w) = rigid_body_rhs(
                &(q + k1q * (h / 2.0)),
                &(w + k1w * (h / 2.0)),
                &tau,
                &model.inertia_kg_m2,
            );
            let (k3q, k3w) = rigid_body_rhs(
                &(q + k2q * (h / 2.0)),
                &(w + k2w * (h / 2.0)),
                &tau,
                &model.inertia_kg_m2,
            );
            let (k4q, k4w) =
                rigid_body_rhs(&(q + k3q * h), &(w + k3w * h), &tau, &model.inertia_kg_m2);
            q += (k1q + k2q * 2.0 + k3q * 2.0 + k4q) * (h / 6.0);
            w += (k1w + k2w * 2.0 + k3w * 2.0 + k4w) * (h / 6.0);
            q = q.normalize();
        }
        t += DT;
        let (roll, _, _) = UnitQuaternion::from_quaternion(q).euler_angles();
        trace.push((t, roll));
    }
    (metrics(&trace), ctl.variant(), worst_step_s)
}

/// (config, reference speed, expected variant, max settling time \[s\], max overshoot [%]).
const CASES: &[(&str, f64, InnerVariant, f64, f64)] = &[
    // The paper's weights (Q = diag(200, 200, 2, 2), R = 1) give an overdamped loop whose slow
    // pole is near −10 rad/s: about 0.40 s to the 2 % band, no overshoot (measured 0.394–0.400 s).
    ("lqr", 0.0, InnerVariant::Lqr, 0.45, 0.5),
    ("lqr_speed", 4.0, InnerVariant::LqrScheduled, 0.45, 0.5),
    ("lqr_energy", 0.0, InnerVariant::LqrScheduled, 0.45, 0.5),
    ("lqr_relaxed", 0.0, InnerVariant::LqrRelaxed, 0.45, 0.5),
    ("lqr_full", 4.0, InnerVariant::LqrFull, 0.45, 0.5),
];

#[test]
fn lqr_variants_settle_on_the_linear_model() {
    for &(name, speed, _, ts_max, os_max) in CASES {
        let m = linear_response(name, speed);
        println!(
            "linear    {name:12} v={speed} m/s: settling {:.3} s, overshoot {:.2} %",
            m.settling_s, m.overshoot_pct
        );
        assert!(m.settling_s <= ts_max, "{name}: {m:?}");
        assert!(m.overshoot_pct <= os_max, "{name}: {m:?}");
    }
}

#[test]
fn all_variants_settle_on_the_nonlinear_model() {
    let mut cases: Vec<(&str, f64, InnerVariant, f64, f64)> = CASES.to_vec();
    // PD baseline gains of the config example: measured 0.30 s, 5.1 % overshoot.
    cases.push(("pd", 0.0, InnerVariant::Pd, 0.35, 7.0));
    // Inner MPC (N = 10, same weights, |τx| ≤ 0.5 N m, active at the start): measured 0.41 s, 0 %.
    cases.push(("mpc", 0.0, InnerVariant::Mpc, 0.45, 0.5));
    // Geometric SO(3) law (Lee et al. 2010), k_R = 1.6, k_Ω = 0.12: measured 0.284 s, 2.7 %.
    cases.push(("geometric", 0.0, InnerVariant::Geometric, 0.32, 4.0));
    for (name, speed, variant, ts_max, os_max) in cases {
        let (m, v, worst) = nonlinear_response(name, speed);
        println!(
            "nonlinear {name:12} v={speed} m/s: settling {:.3} s, overshoot {:.2} %, worst step {:.1} us",
            m.settling_s,
            m.overshoot_pct,
            worst * 1e6
        );
        assert_eq!(v, variant);
        assert!(m.settling_s <= ts_max, "{name}: {m:?}");
        assert!(m.overshoot_pct <= os_max, "{name}: {m:?}");
    }
}

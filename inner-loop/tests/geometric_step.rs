//! Attitude steps of the geometric SO(3) law (Lee, Leok, McClamroch 2010) on the nonlinear
//! rigid-body model `J Ω̇ = M − Ω × J Ω` (eq. 41 of the paper) with quaternion kinematics,
//! RK4 with 8 substeps per 2 ms control period, driven through `InnerController::step`.
//!
//! Settling is measured on the geodesic attitude error `∠(R, R_d)`: the first time after
//! which it stays within 2 % of the step size.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use inner_loop::config::InnerConfig;
use inner_loop::{AttitudeModel, InnerController, InnerInput, InnerStatus, InnerVariant};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

const DT: f64 = 0.002;

/// The recommended `[inner.geometric]` gains for the paper's vehicle (Ixx = Iyy = 4e-3,
/// Izz = 8.4e-3 kg m²): roll/pitch ω_n = √(1.6/4e-3) = 20 rad/s, ζ = 0.12/(2√(1.6·4e-3)) =
/// 0.75; yaw ω_n = 9.8 rad/s, ζ = 0.73 (for small errors, where e_R ≈ θ).
fn config() -> InnerConfig {
    toml::from_str(
        r#"
        controller = "geometric"
        [geometric]
        kr_nm_per_rad = [1.6, 1.6, 0.8]
        kw_nm_s_per_rad = [0.12, 0.12, 0.12]
        "#,
    )
    .unwrap()
}

fn rhs(
    q: &Quaternion<f64>,
    w: &Vector3<f64>,
    tau: &Vector3<f64>,
    j: &Vector3<f64>,
) -> (Quaternion<f64>, Vector3<f64>) {
    let dw = (tau - w.cross(&j.component_mul(w))).component_div(j);
    (q * Quaternion::from_imag(*w) * 0.5, dw)
}

#[derive(Debug)]
struct Response {
    settling_s: f64,
    max_error_rad: f64,
    final_error_rad: f64,
    max_torque_nm: f64,
}

/// Starts at rest at `start`, commands `sp` for `t_end` s.
fn respond(start: UnitQuaternion<f64>, sp: UnitQuaternion<f64>, t_end: f64) -> Response {
    let model = AttitudeModel::paper();
    let j = model.inertia_kg_m2;
    let mut ctl = InnerController::new(&config(), &model, DT).unwrap();
    assert_eq!(ctl.variant(), InnerVariant::Geometric);
    let step = start.angle_to(&sp);
    let mut q = *start.quaternion();
    let mut w = Vector3::zeros();
    let mut trace = Vec::new();
    let mut max_torque: f64 = 0.0;
    let mut t = 0.0;
    while t < t_end {
        let out = ctl.step(
            &InnerInput {
                attitude: UnitQuaternion::from_quaternion(q),
                body_rates_rad_s: w,
                attitude_sp: sp,
                thrust_sp_n: 9.8,
                yaw_rate_sp_rad_s: 0.0,
                reference_speed_m_s: 0.0,
            },
            DT,
        );
        assert_eq!(out.status, InnerStatus::Ok);
        let tau = out.wrench.torque_nm;
        max_torque = max_torque.max(tau.amax());
        let h = DT / 8.0;
        for _ in 0..8 {
            let (k1q, k1w) = rhs(&q, &w, &tau, &j);
            let (k2q, k2w) = rhs(&(q + k1q * (h / 2.0)), &(w + k1w * (h / 2.0)), &tau, &j);
            let (k3q, k3w) = rhs(&(q + k2q * (h / 2.0)), &(w + k2w * (h / 2.0)), &tau, &j);
            let (k4q, k4w) = rhs(&(q + k3q * h), &(w + k3w * h), &tau, &j);
            q += (k1q + k2q * 2.0 + k3q * 2.0 + k4q) * (h / 6.0);
            w += (k1w + k2w * 2.0 + k3w * 2.0 + k4w) * (h / 6.0);
            q = q.normalize();
        }
        t += DT;
        trace.push((t, UnitQuaternion::from_quaternion(q).angle_to(&sp)));
    }
    let band = 0.02 * step;
    let settling_s = match trace.iter().rposition(|(_, e)| *e > band) {
        Some(i) if i + 1 < trace.len() => trace[i + 1].0,
        Some(_) => f64::INFINITY,
        None => 0.0,
    };
    Response {
        settling_s,
        max_error_rad: trace.iter().map(|(_, e)| *e).fold(0.0, f64::max),
        final_error_rad: trace.last().map(|(_, e)| *e).unwrap_or(f64::NAN),
        max_torque_nm: max_torque,
    }
}

#[test]
fn twenty_degree_steps_settle_on_every_axis() {
    // GIVEN the vehicle at rest and level at heading 0.5 rad
    let start = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.5);
    let deg20 = 20f64.to_radians();
    // (axis, settling bound s): measured roll/pitch 0.284 s, yaw 0.600 s, mixed 0.312 s
    let cases = [
        ("roll", Vector3::x(), 0.32),
        ("pitch", Vector3::y(), 0.32),
        ("yaw", Vector3::z(), 0.65),
        ("mixed", Vector3::new(1.0, -1.0, 0.5), 0.35),
    ];
    for (name, axis, ts_max) in cases {
        // WHEN the setpoint is the start rotated 20° about a body axis
        let sp = start * UnitQuaternion::from_scaled_axis(axis.normalize() * deg20);
        let r = respond(start, sp, 2.0);
        println!(
            "geometric 20° {name:5}: settling {:.3} s, max error {:.2}°, final {:.4}°, max |τ| {:.3} N m",
            r.settling_s,
            r.max_error_rad.to_degrees(),
            r.final_error_rad.to_degrees(),
            r.max_torque_nm
        );
        // THEN it settles within the bound without moving further away than the step
        assert!(r.settling_s <= ts_max, "{name}: {r:?}");
        assert!(r.max_error_rad <= deg20 + 1e-9, "{name}: {r:?}");
        assert!(r.final_error_rad < 1e-3, "{name}: {r:?}");
    }
}

#[test]
fn hundred_fifty_degree_steps_settle() {
    // GIVEN a 150° attitude step (far outside any linearisation; |e_R| = sin 150° = 0.5 at
    // the start, so the restoring torque is half its 90° peak)
    let start = UnitQuaternion::from_euler_angles(0.0, 0.0, -0.3);
    let deg150 = 150f64.to_radians();
    // (axis, settling bound s): measured roll/pitch 0.312 s, mixed 0.410 s (the 2 % band is
    // 3° here, 0.4° for the 20° steps, hence the similar times)
    let cases = [
        ("roll", Vector3::x(), 0.35),
        ("pitch", Vector3::y(), 0.35),
        ("mixed", Vector3::new(0.6, 0.8, 0.3), 0.45),
    ];
    for (name, axis, ts_max) in cases {
        let sp = start * UnitQuaternion::from_scaled_axis(axis.normalize() * deg150);
        let r = respond(start, sp, 3.0);
        println!(
            "geometric 150° {name:5}: settling {:.3} s, max error {:.2}°, final {:.4}°, max |τ| {:.3} N m",
            r.settling_s,
            r.max_error_rad.to_degrees(),
            r.final_error_rad.to_degrees(),
            r.max_torque_nm
        );
        // THEN it turns the short way (never beyond the initial error) and settles
        assert!(r.max_error_rad <= deg150 + 1e-9, "{name}: {r:?}");
        assert!(r.settling_s <= ts_max, "{name}: {r:?}");
        assert!(r.final_error_rad < 1e-3, "{name}: {r:?}");
    }
}

//! Geometric attitude law on SO(3): the rotational half of Lee, Leok and McClamroch,
//! "Geometric tracking control of a quadrotor UAV on SE(3)", IEEE CDC 2010 (eq. 10, 16–17
//! there). The translational half is `outer_loop`'s geometric variant.
//!
//! ```text
//!   e_R = ½ vee(R_dᵀ R − Rᵀ R_d)                   (Lee eq. 10)
//!   e_Ω = Ω − Rᵀ R_d Ω_d                            (Lee eq. 11)
//!   M   = −k_R∘e_R − k_Ω∘e_Ω + Ω × J Ω              (Lee eq. 16, Ω_d-derivative terms dropped)
//! ```
//! `R`, `R_d` rotate body → world (measured and desired), `Ω` is the measured body rate,
//! `J = diag(Ixx, Iyy, Izz)`, `vee` maps a skew matrix to its vector, and `∘` is the
//! element-wise product (Lee et al. use scalar gains; per-axis gains keep the same form for
//! a diagonal `J`).
//!
//! `Ω_d` is the desired body rate in the desired frame. The outer loop only supplies a
//! yaw-rate feed-forward `r` about world z, so `Ω_d = R_dᵀ (0, 0, r)` and
//! `Rᵀ R_d Ω_d = Rᵀ (0, 0, r)`; without feed-forward `Ω_d = 0`. The feed-forward terms of Lee
//! eq. 16, `−J (Ω̂ Rᵀ R_d Ω_d − Rᵀ R_d Ω̇_d)`, are dropped: `Ω̇_d` is not available from the
//! outer loop (it would be a second difference of the 50 Hz yaw preview), and with the
//! paper's constant yaw `Ω_d = 0` they vanish.
//!
//! # Sign convention
//!
//! For `R = R_d Exp(θ n̂)` (body rotated by θ about body axis `n` away from the setpoint),
//! `e_R = sin θ n`: it points *from* the setpoint *to* the body, the opposite of the
//! quaternion error of [`crate::attitude`] used by the PD and LQR laws (`≈ −θ n`). The
//! torque `−k_R e_R` therefore points the same way as the PD's `k_p e`, toward the setpoint.
//! `|e_R| = sin θ` is not monotonic: the restoring torque peaks at 90° and vanishes at 180°
//! (Lee et al. prove exponential stability for attitude errors with `Ψ < 2`, i.e. below 180°).

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use serde::Deserialize;

use crate::InnerStatus;
use crate::config::{ConfigError, InnerConfig, all_in_range};
use crate::law::{
    AttitudeLaw, AttitudeProblem, ControllerKind, InnerVariant, LawTable, Selected, table,
};

/// `[inner.geometric]`: gains of the geometric SO(3) law,
/// `M = −k_R∘e_R − k_Ω∘e_Ω + Ω × JΩ` (see [`crate::geometric`]).
#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GeometricConfig {
    /// Attitude gains k_R \[N m / rad\], body x, y, z. Range (0, 1e3].
    pub kr_nm_per_rad: [f64; 3],
    /// Rate gains k_Ω \[N m s / rad\], body x, y, z. Range (0, 1e3].
    pub kw_nm_s_per_rad: [f64; 3],
}

impl LawTable for GeometricConfig {
    /// Checks the geometric gains (Lee et al. require them positive).
    fn validate(&self) -> std::result::Result<(), ConfigError> {
        all_in_range(
            "geometric.kr_nm_per_rad",
            &self.kr_nm_per_rad,
            0.0,
            1e3,
            true,
        )?;
        all_in_range(
            "geometric.kw_nm_s_per_rad",
            &self.kw_nm_s_per_rad,
            0.0,
            1e3,
            true,
        )
    }
}

/// The registration of `"geometric"` ([`crate::law`]): reads `[inner.geometric]`.
pub fn select(
    cfg: &InnerConfig,
    k: ControllerKind,
) -> std::result::Result<Selected<'_>, ConfigError> {
    let g = table(&cfg.geometric, "geometric", k)?;
    Ok(Selected::new(InnerVariant::Geometric, move |model, _| {
        Ok(Box::new(GeometricLaw::new(g, &model.inertia_kg_m2)))
    }))
}

/// The geometric SO(3) law with its gains and the inertia of the gyroscopic term.
#[derive(Debug, Clone, PartialEq)]
pub struct GeometricLaw {
    /// Attitude gains k_R \[N m / rad\], body x, y, z.
    pub kr_nm_per_rad: Vector3<f64>,
    /// Rate gains k_Ω \[N m s / rad\], body x, y, z.
    pub kw_nm_s_per_rad: Vector3<f64>,
    /// Principal moments of inertia `J` \[kg m²\].
    pub inertia_kg_m2: Vector3<f64>,
}

/// `vee`: for a skew-symmetric `S = ŝ` (`ŝ x = s × x`), returns `s`.
fn vee(m: &Matrix3<f64>) -> Vector3<f64> {
    Vector3::new(m[(2, 1)], m[(0, 2)], m[(1, 0)])
}

/// Attitude error `e_R = ½ vee(R_dᵀ R − Rᵀ R_d)` of Lee eq. (10), body frame.
pub fn attitude_error_so3(
    attitude: &UnitQuaternion<f64>,
    attitude_sp: &UnitQuaternion<f64>,
) -> Vector3<f64> {
    let r = attitude.to_rotation_matrix().into_inner();
    let rd = attitude_sp.to_rotation_matrix().into_inner();
    let d = rd.transpose() * r;
    0.5 * vee(&(d - d.transpose()))
}

impl GeometricLaw {
    /// Builds the law from a validated `[inner.geometric]` and the vehicle's inertia.
    pub fn new(cfg: &GeometricConfig, inertia_kg_m2: &Vector3<f64>) -> Self {
        Self {
            kr_nm_per_rad: Vector3::from(cfg.kr_nm_per_rad),
            kw_nm_s_per_rad: Vector3::from(cfg.kw_nm_s_per_rad),
            inertia_kg_m2: *inertia_kg_m2,
        }
    }

    /// Body torque `M` \[N m\] (module docs) for measured attitude `R`, desired attitude
    /// `R_d`, measured body rates `Ω` \[rad/s\] and yaw-rate feed-forward about world z
    /// \[rad/s\].
    pub fn torque(
        &self,
        attitude: &UnitQuaternion<f64>,
        attitude_sp: &UnitQuaternion<f64>,
        body_rates_rad_s: &Vector3<f64>,
        yaw_rate_sp_rad_s: f64,
    ) -> Vector3<f64> {
        let e_r = attitude_error_so3(attitude, attitude_sp);
        // Rᵀ R_d Ω_d with Ω_d = R_dᵀ (0, 0, r): the world yaw rate seen in the body frame.
        let w_d = attitude.inverse_transform_vector(&Vector3::new(0.0, 0.0, yaw_rate_sp_rad_s));
        let e_w = body_rates_rad_s - w_d;
        let jw = self.inertia_kg_m2.component_mul(body_rates_rad_s);
        -self.kr_nm_per_rad.component_mul(&e_r) - self.kw_nm_s_per_rad.component_mul(&e_w)
            + body_rates_rad_s.cross(&jw)
    }
}

impl AttitudeLaw for GeometricLaw {
    /// The SO(3) law on the attitude and setpoint themselves (the axis errors are not used).
    fn torque(&mut self, p: &AttitudeProblem) -> (Vector3<f64>, InnerStatus) {
        let torque = GeometricLaw::torque(
            self,
            &p.attitude,
            &p.setpoint,
            &p.body_rates_rad_s,
            p.yaw_rate_sp_rad_s,
        );
        (torque, InnerStatus::Ok)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use crate::attitude::attitude_error;
    use proptest::prelude::*;

    fn law() -> GeometricLaw {
        GeometricLaw::new(
            &GeometricConfig {
                kr_nm_per_rad: [1.6, 1.6, 0.8],
                kw_nm_s_per_rad: [0.12, 0.12, 0.12],
            },
            &Vector3::new(4e-3, 4e-3, 8.4e-3),
        )
    }

    #[test]
    fn error_is_sin_theta_from_setpoint_to_body() {
        // GIVEN the body rotated by θ about body x away from the setpoint
        let sp = UnitQuaternion::from_euler_angles(0.2, -0.1, 0.7);
        for &th in &[0.1f64, 1.0, 2.5] {
            let q = sp * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), th);
            let e = attitude_error_so3(&q, &sp);
            // THEN e_R = sin θ e_x, opposite in sign to the quaternion error toward the setpoint
            assert!((e - Vector3::new(th.sin(), 0.0, 0.0)).norm() < 1e-12, "{e}");
            assert!(attitude_error(&q, &sp).x < 0.0);
        }
    }

    #[test]
    fn restores_toward_the_setpoint_on_every_axis() {
        // GIVEN a body at rest displaced from the setpoint by ±θ about each body axis, from
        // several headings, THEN the torque about that axis points back (sign −θ), the other
        // axes get none, and its sign agrees with the PD law's k_p e.
        let l = law();
        for &yaw in &[0.0, 1.3, -2.8] {
            let sp = UnitQuaternion::from_euler_angles(0.1, -0.2, yaw);
            for axis in 0..3 {
                for &th in &[-2.6f64, -1.0, -0.2, 0.05, 0.35, 1.5, 2.6] {
                    let mut n = Vector3::zeros();
                    n[axis] = 1.0;
                    let q = sp * UnitQuaternion::from_scaled_axis(n * th);
                    let m = l.torque(&q, &sp, &Vector3::zeros(), 0.0);
                    assert!(m[axis] * th < 0.0, "axis {axis} θ {th}: {m}");
                    assert!((m[axis] + l.kr_nm_per_rad[axis] * th.sin()).abs() < 1e-12);
                    for other in (0..3).filter(|&o| o != axis) {
                        assert!(m[other].abs() < 1e-12);
                    }
                    let e_pd = attitude_error(&q, &sp);
                    assert!(m[axis] * e_pd[axis] > 0.0);
                }
            }
        }
    }

    #[test]
    fn damps_rate_and_cancels_gyroscopic_term() {
        let l = law();
        let q = UnitQuaternion::identity();
        let w = Vector3::new(0.5, -1.0, 2.0);
        let m = l.torque(&q, &q, &w, 0.0);
        let jw = l.inertia_kg_m2.component_mul(&w);
        assert!((m - (-l.kw_nm_s_per_rad.component_mul(&w) + w.cross(&jw))).norm() < 1e-15);
        // a yaw rate that matches the feed-forward is not damped (level body)
        let m = l.torque(&q, &q, &Vector3::new(0.0, 0.0, 0.4), 0.4);
        assert!(m.norm() < 1e-15);
    }

    proptest! {
        #[test]
        fn error_equals_sin_of_the_rotation_angle(ax in -1.0f64..1.0, ay in -1.0f64..1.0,
                                                  az in -1.0f64..1.0, angle in 0.0f64..3.1,
                                                  r in -3.0f64..3.0) {
            let axis = Vector3::new(ax, ay, az);
            prop_assume!(axis.norm() > 1e-3);
            let sp = UnitQuaternion::from_euler_angles(r, 0.3 * r, -r);
            let q = sp * UnitQuaternion::from_scaled_axis(axis.normalize() * angle);
            let e = attitude_error_so3(&q, &sp);
            prop_assert!((e - axis.normalize() * angle.sin()).norm() < 1e-9);
        }
    }
}

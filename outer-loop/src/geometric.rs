//! Geometric position controller on SE(3): the translational half of Lee, Leok and
//! McClamroch, "Geometric tracking control of a quadrotor UAV on SE(3)", IEEE CDC 2010
//! (eq. 11–16 there), written in our z-up world frame (Lee et al. use z down, so their
//! `−kx e_x − kv e_v − m g e3 + m ẍ_d` becomes `… + m g e3 …` here).
//!
//! ```text
//!   e_x = x − x_d,  e_v = v − v_d                                   (Lee eq. 11–12)
//!   F   = m (−kx∘e_x − kv∘e_v + g e3 + ẍ_d)                          (world, N)
//!   F   ← tilt clamp: the horizontal part of F scaled to F_z tan(tilt_limit)
//!   b3_d = F / |F|                                                  (Lee eq. 14)
//!   b1_c = [cos ψ_r, sin ψ_r, 0]
//!   b2_d = (b3_d × b1_c) / |b3_d × b1_c|,   b1_d = b2_d × b3_d,   R_d = [b1_d b2_d b3_d]
//!   U1  = F · R e3   (projected on the measured body z, Lee eq. 15), clamped to limits
//! ```
//! `kx`, `kv` are per-axis gains in acceleration units (the paper's `kx/m`, `kv/m`), so the
//! error dynamics do not depend on the mass. The tilt clamp and the vertical floor on `F_z`
//! are the ones the PD variant uses ([`crate::kinematics::clamp_thrust_vector_tilt`]).
//! The desired attitude is returned as a quaternion; its yaw is Lee's projection of `b1_c`,
//! which equals ψ_r when level and differs from the ZYX yaw by a few degrees when tilted.
//! The attitude half of the paper is `inner_loop`'s geometric variant.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::Deserialize;

use crate::config::{ConfigError, OuterConfig, all_in_range};
use crate::kinematics::{ThrustLimits, clamp_thrust_vector_tilt, hover_target};
use crate::law::{Build, LawTable, OuterVariant, PositionLaw, table};
use crate::types::{AttitudeTarget, OuterInput, OuterOutput, ReferenceSample, VehicleModel};

/// `[outer.geometric]`: the translational law of Lee, Leok and McClamroch (2010),
/// `F = m (−kx∘e_x − kv∘e_v + g e3 + ẍ_d)` with `e_x = p − p_ref`, `e_v = v − v_ref`, per
/// world axis x, y, z (see [`crate::geometric`]). Gains are in acceleration units (Lee's
/// `kx / m`, `kv / m`), so they do not change with the mass.
#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GeometricConfig {
    /// Position gains kx, 1/s², per axis [x, y, z], each in (0, 1000].
    pub kx_per_s2: [f64; 3],
    /// Velocity gains kv, 1/s, per axis [x, y, z], each in (0, 1000].
    pub kv_per_s: [f64; 3],
}

impl LawTable for GeometricConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        // Lee et al. require positive gains (their Proposition 1).
        all_in_range("geometric.kx_per_s2", &self.kx_per_s2, 0.0, 1000.0, true)?;
        all_in_range("geometric.kv_per_s", &self.kv_per_s, 0.0, 1000.0, true)
    }
}

/// The registration of `"geometric"` ([`crate::law`]): reads `[outer.geometric]`.
pub fn select(cfg: &OuterConfig, v: OuterVariant) -> Result<Build<'_>, ConfigError> {
    let g = table(&cfg.geometric, "geometric", v)?;
    Ok(Box::new(move |c| {
        Box::new(GeometricController::new(g, c.model, c.limits))
    }))
}

/// Stateless geometric position controller (Lee et al. 2010, translational part).
#[derive(Debug, Clone)]
pub struct GeometricController {
    kx: Vector3<f64>,
    kv: Vector3<f64>,
    model: VehicleModel,
    limits: ThrustLimits,
}

impl GeometricController {
    /// Builds the controller from validated gains.
    pub fn new(cfg: &GeometricConfig, model: &VehicleModel, limits: ThrustLimits) -> Self {
        Self {
            kx: Vector3::from(cfg.kx_per_s2),
            kv: Vector3::from(cfg.kv_per_s),
            model: *model,
            limits,
        }
    }

    /// Desired force `F = m (−kx∘e_x − kv∘e_v + g e3 + ẍ_d)` in N (world frame), before
    /// the tilt clamp.
    pub fn force(
        &self,
        reference: &ReferenceSample,
        position_m: &Vector3<f64>,
        velocity_m_s: &Vector3<f64>,
    ) -> Vector3<f64> {
        let e_x = position_m - reference.position_m;
        let e_v = velocity_m_s - reference.velocity_m_s;
        self.model.mass_kg
            * (-self.kx.component_mul(&e_x) - self.kv.component_mul(&e_v)
                + Vector3::new(0.0, 0.0, self.model.gravity_m_s2)
                + reference.acceleration_m_s2)
    }

    /// One step (inputs already checked finite): force, tilt clamp, `R_d` from `b3_d` and
    /// the reference yaw, thrust projected on the measured body z axis and clamped.
    pub fn step(
        &self,
        reference: &ReferenceSample,
        position_m: &Vector3<f64>,
        velocity_m_s: &Vector3<f64>,
        attitude: &UnitQuaternion<f64>,
    ) -> AttitudeTarget {
        let f_raw = self.force(reference, position_m, velocity_m_s);
        let ((fx, fy), fz) = clamp_thrust_vector_tilt(&f_raw, self.limits.tilt_limit_rad);
        let f = Vector3::new(fx, fy, fz);
        let yaw = reference.yaw_rad;
        let norm = f.norm();
        if !(norm.is_finite() && norm > 0.0) {
            return hover_target(self.model.hover_thrust_n(), yaw, &self.limits);
        }
        let b3 = f / norm;
        let b1c = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
        let b2 = b3.cross(&b1c);
        let n2 = b2.norm();
        // b3.z >= cos(tilt_limit) > 0 and b1c is horizontal, so |b3 × b1c| >= cos(tilt_limit).
        if n2.is_nan() || n2 <= 1e-9 {
            return hover_target(self.model.hover_thrust_n(), yaw, &self.limits);
        }
        let b2 = b2 / n2;
        let b1 = b2.cross(&b3);
        let r_d = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[b1, b2, b3]));
        // a measured quaternion slightly off unit norm must not scale the projection
        let body_z = (attitude * Vector3::z())
            .try_normalize(1e-9)
            .unwrap_or_else(Vector3::z);
        let u1 = f.dot(&body_z);
        AttitudeTarget {
            thrust_n: u1.clamp(self.limits.min_thrust_n, self.limits.max_thrust_n),
            attitude: UnitQuaternion::from_rotation_matrix(&r_d),
            yaw_rate_rad_s: 0.0,
        }
    }
}

impl PositionLaw for GeometricController {
    fn step(&mut self, input: &OuterInput, _dt_s: f64) -> OuterOutput {
        OuterOutput::ok(GeometricController::step(
            self,
            &input.reference[0],
            &input.position_m,
            &input.velocity_m_s,
            &input.attitude,
        ))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use crate::kinematics::tilt_of;

    fn ctl() -> GeometricController {
        let model = VehicleModel {
            mass_kg: 1.0,
            gravity_m_s2: 9.8,
            min_thrust_n: 0.5,
            max_thrust_n: 27.0,
        };
        let limits = ThrustLimits {
            min_thrust_n: 0.5,
            max_thrust_n: 27.0,
            tilt_limit_rad: 40f64.to_radians(),
        };
        let cfg = GeometricConfig {
            kx_per_s2: [4.0, 4.0, 6.0],
            kv_per_s: [3.2, 3.2, 4.0],
        };
        GeometricController::new(&cfg, &model, limits)
    }

    #[test]
    fn hover_equilibrium_is_level_at_mg_with_reference_yaw() {
        // GIVEN the vehicle level at the reference at rest, yaw 0.7 rad
        let r = ReferenceSample::hold(Vector3::new(1.0, -2.0, 3.0), 0.7);
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.7);
        let t = ctl().step(&r, &r.position_m, &Vector3::zeros(), &q);
        // THEN thrust m g, level, heading 0.7 rad
        assert!((t.thrust_n - 9.8).abs() < 1e-12);
        assert!(tilt_of(&t.attitude) < 1e-12);
        assert!((t.attitude.euler_angles().2 - 0.7).abs() < 1e-12);
        assert!(t.attitude.angle_to(&q) < 1e-12);
    }

    #[test]
    fn pure_x_acceleration_tilts_towards_plus_x() {
        // GIVEN a +2 m/s² world-x reference acceleration, yaw 0, vehicle level
        let mut r = ReferenceSample::hold(Vector3::zeros(), 0.0);
        r.acceleration_m_s2 = Vector3::new(2.0, 0.0, 0.0);
        let level = UnitQuaternion::identity();
        let t = ctl().step(&r, &Vector3::zeros(), &Vector3::zeros(), &level);
        // THEN b3_d leans to +x by atan(2/g): positive pitch (FLU, ZYX), no roll, yaw 0,
        let (roll, pitch, yaw) = t.attitude.euler_angles();
        assert!(roll.abs() < 1e-12 && yaw.abs() < 1e-12);
        assert!((pitch - (2.0f64 / 9.8).atan()).abs() < 1e-12);
        let z = t.attitude * Vector3::z();
        assert!(z.x > 0.0 && z.y.abs() < 1e-12);
        // AND the thrust is F projected on the (still level) body z: m g, not m |a + g e3|
        assert!((t.thrust_n - 9.8).abs() < 1e-12);
        // once the body has tilted to b3_d the projection is the full |F|
        let t2 = ctl().step(&r, &Vector3::zeros(), &Vector3::zeros(), &t.attitude);
        assert!((t2.thrust_n - (4.0f64 + 9.8 * 9.8).sqrt()).abs() < 1e-12);
        // and +y acceleration gives negative roll (body z leans to +y)
        r.acceleration_m_s2 = Vector3::new(0.0, 2.0, 0.0);
        let t = ctl().step(&r, &Vector3::zeros(), &Vector3::zeros(), &level);
        let (roll, pitch, _) = t.attitude.euler_angles();
        assert!(roll < 0.0 && pitch.abs() < 1e-12 && (t.attitude * Vector3::z()).y > 0.0);
    }

    #[test]
    fn position_error_pulls_towards_the_reference() {
        // GIVEN the vehicle 1 m behind (−x) and 1 m below the reference
        let r = ReferenceSample::hold(Vector3::new(1.0, 0.0, 1.0), 0.0);
        let t = ctl().step(
            &r,
            &Vector3::zeros(),
            &Vector3::zeros(),
            &UnitQuaternion::identity(),
        );
        // THEN it leans to +x and pushes more than m g (F = m (kx e + g e3))
        let z = t.attitude * Vector3::z();
        assert!(z.x > 0.0 && z.y.abs() < 1e-12);
        assert!((t.thrust_n - (9.8 + 6.0)).abs() < 1e-12);
    }

    #[test]
    fn tilt_and_thrust_limits_hold_for_large_errors() {
        let r = ReferenceSample::hold(Vector3::new(0.0, 50.0, 20.0), 1.0);
        let tilted = UnitQuaternion::from_euler_angles(0.3, -0.2, 0.4);
        let t = ctl().step(
            &r,
            &Vector3::zeros(),
            &Vector3::new(-10.0, 0.0, 0.0),
            &tilted,
        );
        assert!(tilt_of(&t.attitude) <= 40f64.to_radians() + 1e-9);
        assert!(t.thrust_n <= 27.0 && t.thrust_n >= 0.5);
        // a vehicle upside down gets the minimum thrust (F · R e3 < 0), not a negative one
        let flipped = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let r = ReferenceSample::hold(Vector3::zeros(), 0.0);
        let t = ctl().step(&r, &Vector3::zeros(), &Vector3::zeros(), &flipped);
        assert_eq!(t.thrust_n, 0.5);
        assert!(tilt_of(&t.attitude) < 1e-12);
    }

    #[test]
    fn desired_rotation_is_orthonormal_and_b1_follows_yaw() {
        for &yaw in &[-3.0, -1.0, 0.0, 0.5, 2.5] {
            let mut r = ReferenceSample::hold(Vector3::zeros(), yaw);
            r.acceleration_m_s2 = Vector3::new(1.5, -2.5, 0.7);
            let t = ctl().step(
                &r,
                &Vector3::new(0.2, 0.1, 0.0),
                &Vector3::zeros(),
                &UnitQuaternion::identity(),
            );
            let rd = t.attitude.to_rotation_matrix();
            let m = rd.matrix();
            assert!((m.transpose() * m - Matrix3::identity()).norm() < 1e-12);
            assert!((m.determinant() - 1.0).abs() < 1e-12);
            // b1_d lies in the plane spanned by b1_c and b3_d (b2_d ⟂ b1_c)
            let b1c = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
            assert!(m.column(1).dot(&b1c).abs() < 1e-12);
            assert!(m.column(0).dot(&b1c) > 0.0);
        }
    }
}

//! Attitude error shared by every inner-loop law: quaternion error and rate error per axis.
//!
//! The linear design model of eq. (42)–(45) has, per body axis, the state
//! `x_r = [η − η_ref, ω − ω_ref]` (eq. 44). On the vehicle the angle part comes from the
//! quaternion error `q_e = q⁻¹ ⊗ q_sp` (desired attitude seen from the body frame) as
//! `e = 2 sign(q_e.w) vec(q_e)`: for a rotation by `θ` about body axis `n`, `e = 2 sin(θ/2) n`,
//! which equals `θ n` for small angles, points the short way round (sign of `w`), and stays
//! monotonic in `θ` up to 180°, so large tilts (the wind case needs ~37°) are corrected about
//! the right axis instead of through Euler-angle singularities.
//!
//! # Tilt before heading ([`tilt_prioritised_setpoint`], `[inner] yaw_weight`)
//! The full quaternion error turns the vehicle about one axis that mixes the tilt and the
//! heading correction. Roll and pitch torque are cheap (rotor thrust differences on the arm),
//! yaw torque is not (rotor drag, ~30× weaker here): with a large heading error the mixed axis
//! is corrected at the pace of the yaw authority, and when the rotors saturate the tilt goes
//! wrong with it (measured: in the Table 3 wind at one Monte Carlo phase, a 42° heading error
//! built up during the 65° transient and the vehicle rolled past 90°). The tilt-prioritised
//! error of Brescianini & D'Andrea (2018), as in PX4's `AttitudeControl` (`MC_YAW_WEIGHT`),
//! splits the setpoint: the shortest rotation taking the body z axis to the desired one
//! (`q_red`), then the heading about that axis scaled by the yaw weight `w ∈ (0, 1]`:
//! `q_d = q_red ⊗ (cos(w acos q_mix.w), 0, 0, sin(w asin q_mix.z))`, `q_mix = q_red⁻¹ ⊗ q_sp`.
//! `w = 1` gives back `q_sp` (the full error above).

use nalgebra::{UnitQuaternion, Vector3};

/// Per-axis error state handed to a law: the eq. (44) state with the sign convention
/// `angle_rad = η_ref − η` (so a positive error asks for a positive torque).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisErrors {
    /// Attitude error `e` \[rad\] about body x, y, z (see module docs).
    pub angle_rad: Vector3<f64>,
    /// Rate error `ω − ω_sp` \[rad/s\], body frame.
    pub rate_rad_s: Vector3<f64>,
}

impl AxisErrors {
    /// `‖x_r‖²` of eq. (51): squared angle error plus squared rate error (rad², (rad/s)²).
    pub fn energy(&self) -> f64 {
        self.angle_rad.norm_squared() + self.rate_rad_s.norm_squared()
    }
}

/// Attitude error `e = 2 sign(q_e.w) vec(q_e)` with `q_e = q⁻¹ ⊗ q_sp`, body frame \[rad\].
pub fn attitude_error(
    attitude: &UnitQuaternion<f64>,
    attitude_sp: &UnitQuaternion<f64>,
) -> Vector3<f64> {
    let qe = attitude.inverse() * attitude_sp;
    let s = if qe.w < 0.0 { -2.0 } else { 2.0 };
    qe.imag() * s
}

/// The tilt-prioritised setpoint of the module docs for yaw weight `yaw_weight` in (0, 1]:
/// the tilt of `attitude_sp` in full, its heading change scaled by `yaw_weight`. With the
/// body z axis exactly opposite to the desired one (no unique shortest rotation) the
/// setpoint is returned unchanged.
pub fn tilt_prioritised_setpoint(
    attitude: &UnitQuaternion<f64>,
    attitude_sp: &UnitQuaternion<f64>,
    yaw_weight: f64,
) -> UnitQuaternion<f64> {
    let e_z = attitude * Vector3::z();
    let e_z_sp = attitude_sp * Vector3::z();
    let Some(tilt) = UnitQuaternion::rotation_between(&e_z, &e_z_sp) else {
        return *attitude_sp;
    };
    let q_red = tilt * attitude;
    // q_red and q_sp share their body z axis: q_mix is a rotation about it
    let mut q_mix = (q_red.inverse() * attitude_sp).into_inner();
    if q_mix.w < 0.0 {
        q_mix = -q_mix;
    }
    let half = yaw_weight * q_mix.w.clamp(-1.0, 1.0).acos();
    let half_signed = yaw_weight * q_mix.k.clamp(-1.0, 1.0).asin();
    q_red
        * UnitQuaternion::new_normalize(nalgebra::Quaternion::new(
            half.cos(),
            0.0,
            0.0,
            half_signed.sin(),
        ))
}

/// Body-frame rate setpoint for a world-z yaw-rate feed-forward: `ω_sp = q⁻¹ (0, 0, r)`.
pub fn yaw_rate_feedforward(
    attitude: &UnitQuaternion<f64>,
    yaw_rate_sp_rad_s: f64,
) -> Vector3<f64> {
    attitude.inverse_transform_vector(&Vector3::new(0.0, 0.0, yaw_rate_sp_rad_s))
}

/// The level attitude (zero roll and pitch) with the heading of `attitude`: the safe setpoint.
pub fn level_with_heading(attitude: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let x_world = attitude.transform_vector(&Vector3::x());
    let yaw = if x_world.x.hypot(x_world.y) > 1e-9 {
        x_world.y.atan2(x_world.x)
    } else {
        // Nose straight up or down: take the heading of body y instead.
        let y_world = attitude.transform_vector(&Vector3::y());
        y_world.y.atan2(y_world.x) - std::f64::consts::FRAC_PI_2
    };
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
}

/// Whether a quaternion is usable: finite and of norm near 1 (it is renormalised by callers).
pub(crate) fn usable_quaternion(q: &UnitQuaternion<f64>) -> Option<UnitQuaternion<f64>> {
    let c = q.coords;
    let n = c.norm();
    if c.iter().all(|v| v.is_finite()) && n > 0.5 && n < 2.0 {
        Some(UnitQuaternion::new_normalize(q.into_inner()))
    } else {
        None
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn small_roll_error_is_the_angle() {
        let q = UnitQuaternion::identity();
        let sp = UnitQuaternion::from_euler_angles(0.05, 0.0, 0.0);
        let e = attitude_error(&q, &sp);
        assert!((e.x - 0.05).abs() < 1e-4 && e.y.abs() < 1e-12 && e.z.abs() < 1e-12);
    }

    #[test]
    fn error_is_in_body_frame() {
        // GIVEN a vehicle yawed by 90° and a setpoint tilted about world x from that heading
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let sp = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.3) * q;
        // THEN the error is about body −y (world x is body −y after a 90° yaw)
        let e = attitude_error(&q, &sp);
        assert!(e.x.abs() < 1e-12 && e.y < -0.29 && e.z.abs() < 1e-12);
    }

    #[test]
    fn takes_the_short_way_round() {
        let q = UnitQuaternion::identity();
        let sp =
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 3.0 * std::f64::consts::FRAC_PI_2);
        // 270° about +x is 90° about −x
        let e = attitude_error(&q, &sp);
        assert!(e.x < 0.0);
        // same for the double cover: −q_sp gives the same error
        let sp_neg = UnitQuaternion::new_unchecked(-sp.into_inner());
        assert!((attitude_error(&q, &sp_neg) - e).norm() < 1e-12);
    }

    #[test]
    fn level_keeps_heading() {
        let q = UnitQuaternion::from_euler_angles(0.4, -0.3, 1.2);
        let l = level_with_heading(&q);
        let (r, p, y) = l.euler_angles();
        assert!(r.abs() < 1e-12 && p.abs() < 1e-12);
        let fwd = q.transform_vector(&Vector3::x());
        assert!((y - fwd.y.atan2(fwd.x)).abs() < 1e-12);
    }

    #[test]
    fn yaw_weight_one_is_the_full_error() {
        let q = UnitQuaternion::from_euler_angles(0.4, -0.3, 1.2);
        let sp = UnitQuaternion::from_euler_angles(-0.7, 0.5, -0.4);
        let d = tilt_prioritised_setpoint(&q, &sp, 1.0);
        assert!((attitude_error(&q, &d) - attitude_error(&q, &sp)).norm() < 1e-9);
    }

    #[test]
    fn heading_error_is_scaled_by_the_weight() {
        // GIVEN a level vehicle and a level setpoint 1 rad away in heading
        let q = UnitQuaternion::identity();
        let sp = UnitQuaternion::from_euler_angles(0.0, 0.0, 1.0);
        // THEN the error is about body z only, the angle scaled by the weight
        let e = attitude_error(&q, &tilt_prioritised_setpoint(&q, &sp, 0.4));
        assert!(e.x.abs() < 1e-12 && e.y.abs() < 1e-12);
        assert!((e.z - 2.0 * (0.2f64).sin()).abs() < 1e-9, "{e}");
    }

    #[test]
    fn tilt_comes_first_with_a_large_heading_error() {
        // GIVEN the vehicle at 60° tilt, 45° off in heading from a setpoint at 60° tilt in
        // another direction
        let q = UnitQuaternion::from_euler_angles(0.0, 1.05, 0.0);
        let sp = UnitQuaternion::from_euler_angles(-1.05, 0.0, 0.8);
        for w in [0.1, 0.4, 0.7] {
            let d = tilt_prioritised_setpoint(&q, &sp, w);
            // THEN the setpoint's thrust axis is the desired one, whatever the weight
            assert!(((d * Vector3::z()) - (sp * Vector3::z())).norm() < 1e-9);
        }
        // AND with no weight on heading the error is the pure tilt rotation
        let d = tilt_prioritised_setpoint(&q, &sp, 1e-9);
        let e = attitude_error(&q, &d);
        let tilt =
            UnitQuaternion::rotation_between(&(q * Vector3::z()), &(sp * Vector3::z())).unwrap();
        let axis_body = q.inverse_transform_vector(&tilt.axis().unwrap());
        assert!(
            e.z.abs() < 1e-6 && (e.normalize() - axis_body).norm() < 1e-6,
            "{e}"
        );
    }

    #[test]
    fn upside_down_keeps_the_setpoint() {
        let q = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let sp = UnitQuaternion::identity();
        assert_eq!(tilt_prioritised_setpoint(&q, &sp, 0.4), sp);
    }

    proptest! {
        #[test]
        fn error_magnitude_is_2_sin_half_angle(ax in -1.0f64..1.0, ay in -1.0f64..1.0, az in -1.0f64..1.0,
                                              angle in 0.0f64..3.1, r in -3.0f64..3.0) {
            let axis = Vector3::new(ax, ay, az);
            prop_assume!(axis.norm() > 1e-3);
            let q = UnitQuaternion::from_euler_angles(r, 0.2 * r, -r);
            let d = UnitQuaternion::from_scaled_axis(axis.normalize() * angle);
            let e = attitude_error(&q, &(q * d));
            prop_assert!((e.norm() - 2.0 * (angle / 2.0).sin()).abs() < 1e-9);
            if angle > 1e-6 {
                prop_assert!((e.normalize() - axis.normalize()).norm() < 1e-6);
            }
        }
    }
}

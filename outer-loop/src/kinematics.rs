//! Thrust-vector ↔ attitude kinematics: eq. (18)–(19) forward, eq. (39) inverse, with the
//! tilt and thrust clamps shared by every outer-loop variant.
//!
//! Reading of the paper (its text extraction lost signs): with `R = Rz(ψ) Ry(θ) Rx(φ)` the
//! body z axis in the world frame is `(ux, uy, cosφ cosθ)` where
//! `ux = cosψ sinθ cosφ + sinψ sinφ` (18) and `uy = sinψ sinθ cosφ − cosψ sinφ` (19).
//! Hence `ux sinψ − uy cosψ = sinφ` and `ux cosψ + uy sinψ = sinθ cosφ`, so eq. (39) is
//! `φ = asin(ux sinψ − uy cosψ)`, `θ = asin((ux cosψ + uy sinψ) / cosφ)` (the extracted
//! text shows `uy cosψ` in the second numerator, which is a typo: it must be `uy sinψ`).

use nalgebra::{UnitQuaternion, Vector3};

use crate::types::AttitudeTarget;

/// Limits applied to every attitude/thrust target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThrustLimits {
    /// Smallest collective thrust, N.
    pub min_thrust_n: f64,
    /// Largest collective thrust, N.
    pub max_thrust_n: f64,
    /// Largest angle between body z and world z, rad, in (0, π/2).
    pub tilt_limit_rad: f64,
}

/// Eq. (18)–(19): horizontal components (ux, uy) of the body z axis for ZYX Euler angles.
pub fn inputs_from_euler(roll_rad: f64, pitch_rad: f64, yaw_rad: f64) -> (f64, f64) {
    let (sf, cf) = roll_rad.sin_cos();
    let st = pitch_rad.sin();
    let (sp, cp) = yaw_rad.sin_cos();
    (cp * st * cf + sp * sf, sp * st * cf - cp * sf)
}

/// Eq. (39): roll φ and pitch θ (rad) that put the body z axis's horizontal components at
/// (ux, uy) for yaw ψ. Arguments of `asin` are clamped to [−1, 1]; requires
/// `ux² + uy² < 1` for a unique answer (the tilt clamp guarantees it).
pub fn euler_from_inputs(ux: f64, uy: f64, yaw_rad: f64) -> (f64, f64) {
    let (sp, cp) = yaw_rad.sin_cos();
    let roll = (ux * sp - uy * cp).clamp(-1.0, 1.0).asin();
    let cf = roll.cos();
    let pitch = if cf > 1e-9 {
        ((ux * cp + uy * sp) / cf).clamp(-1.0, 1.0).asin()
    } else {
        0.0
    };
    (roll, pitch)
}

/// Clamps (ux, uy) radially to the disc of radius `sin(tilt_limit)`.
pub fn clamp_tilt_inputs(ux: f64, uy: f64, tilt_limit_rad: f64) -> (f64, f64) {
    let s = tilt_limit_rad.sin();
    let n = ux.hypot(uy);
    if n > s && n > 0.0 {
        (ux * s / n, uy * s / n)
    } else {
        (ux, uy)
    }
}

/// Attitude target from the paper's inputs (ux, uy, U1) and the reference yaw: tilt clamp
/// (radial, to `sin(tilt_limit)`), thrust clamp to `[min, max]`, eq. (39), then the ZYX
/// quaternion `Rz(ψ) Ry(θ) Rx(φ)`. The yaw-rate feed-forward is set to 0.
pub fn attitude_from_inputs(
    ux: f64,
    uy: f64,
    u1_n: f64,
    yaw_rad: f64,
    limits: &ThrustLimits,
) -> AttitudeTarget {
    let (ux, uy) = clamp_tilt_inputs(ux, uy, limits.tilt_limit_rad);
    let (roll, pitch) = euler_from_inputs(ux, uy, yaw_rad);
    AttitudeTarget {
        thrust_n: u1_n.clamp(limits.min_thrust_n, limits.max_thrust_n),
        attitude: UnitQuaternion::from_euler_angles(roll, pitch, yaw_rad),
        yaw_rate_rad_s: 0.0,
    }
}

/// Attitude target from a desired thrust vector `F` (world frame, N) and the reference
/// yaw ψ_r. Steps:
/// 1. `F_z` is floored at 1e-3 of |F| (never command a downward-pointing body z);
/// 2. tilt clamp: if `atan(|F_h| / F_z)` exceeds the limit, the horizontal part `F_h` is
///    scaled down to `F_z tan(limit)` (vertical thrust is kept);
/// 3. `U1 = |F|` clamped to `[min_thrust_n, max_thrust_n]`, direction kept;
/// 4. (ux, uy) = horizontal part of `F / |F|`, then eq. (39) and the ZYX quaternion.
pub fn attitude_from_thrust_vector(
    force_n: &Vector3<f64>,
    yaw_rad: f64,
    limits: &ThrustLimits,
) -> AttitudeTarget {
    let (f_h, fz) = clamp_thrust_vector_tilt(force_n, limits.tilt_limit_rad);
    let norm = (f_h.0 * f_h.0 + f_h.1 * f_h.1 + fz * fz).sqrt();
    if norm <= 0.0 || !norm.is_finite() {
        return attitude_from_inputs(0.0, 0.0, limits.min_thrust_n, yaw_rad, limits);
    }
    attitude_from_inputs(f_h.0 / norm, f_h.1 / norm, norm, yaw_rad, limits)
}

/// Steps 1–2 of [`attitude_from_thrust_vector`]: returns ((F_x, F_y), F_z) after the
/// vertical floor and the tilt clamp.
pub fn clamp_thrust_vector_tilt(force_n: &Vector3<f64>, tilt_limit_rad: f64) -> ((f64, f64), f64) {
    let (fx, fy) = (force_n.x, force_n.y);
    let h = fx.hypot(fy);
    let fz = force_n.z.max(1e-3 * force_n.norm()).max(1e-9);
    let h_max = fz * tilt_limit_rad.tan();
    if h > h_max && h > 0.0 {
        ((fx * h_max / h, fy * h_max / h), fz)
    } else {
        ((fx, fy), fz)
    }
}

/// Tilt of an attitude: angle between body z and world z, rad.
pub fn tilt_of(attitude: &UnitQuaternion<f64>) -> f64 {
    let z = attitude * Vector3::z();
    z.z.clamp(-1.0, 1.0).acos()
}

/// A level (zero roll and pitch) target at hover thrust `m g` (clamped) with yaw ψ.
pub fn hover_target(hover_thrust_n: f64, yaw_rad: f64, limits: &ThrustLimits) -> AttitudeTarget {
    AttitudeTarget {
        thrust_n: hover_thrust_n.clamp(limits.min_thrust_n, limits.max_thrust_n),
        attitude: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad),
        yaw_rate_rad_s: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIM: ThrustLimits = ThrustLimits {
        min_thrust_n: 0.5,
        max_thrust_n: 27.0,
        tilt_limit_rad: 0.6981317007977318, // 40°
    };

    #[test]
    fn ik_round_trip_eq_18_19_39() {
        // GIVEN roll/pitch/yaw within ±35°, WHEN forward (18–19) then inverse (39),
        // THEN the angles come back and the quaternion's body z matches (ux, uy).
        for &yaw in &[0.0, 0.7, -2.5, 3.0] {
            for &roll in &[-0.6, -0.1, 0.0, 0.3] {
                for &pitch in &[-0.5, 0.0, 0.2, 0.6] {
                    let (ux, uy) = inputs_from_euler(roll, pitch, yaw);
                    let (r2, p2) = euler_from_inputs(ux, uy, yaw);
                    assert!((r2 - roll).abs() < 1e-12, "roll {roll} -> {r2}");
                    assert!((p2 - pitch).abs() < 1e-12, "pitch {pitch} -> {p2}");
                    let q = UnitQuaternion::from_euler_angles(roll, pitch, yaw);
                    let z = q * Vector3::z();
                    assert!((z.x - ux).abs() < 1e-12 && (z.y - uy).abs() < 1e-12);
                    assert!((z.z - roll.cos() * pitch.cos()).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn hover_force_is_level_at_mg() {
        let t = attitude_from_thrust_vector(&Vector3::new(0.0, 0.0, 9.8), 0.3, &LIM);
        assert!((t.thrust_n - 9.8).abs() < 1e-12);
        assert!(tilt_of(&t.attitude) < 1e-12);
        let (_, _, yaw) = t.attitude.euler_angles();
        assert!((yaw - 0.3).abs() < 1e-12);
    }

    #[test]
    fn tilt_clamp_keeps_vertical_thrust() {
        let t = attitude_from_thrust_vector(&Vector3::new(30.0, -10.0, 9.8), 0.0, &LIM);
        assert!((tilt_of(&t.attitude) - LIM.tilt_limit_rad).abs() < 1e-9);
        let f = t.attitude * Vector3::z() * t.thrust_n;
        assert!((f.z - 9.8).abs() < 1e-9, "vertical thrust kept: {f}");
        // direction of the horizontal part is kept
        assert!((f.y / f.x + 1.0 / 3.0).abs() < 1e-9);
    }

    #[test]
    fn downward_force_gives_bounded_level_target() {
        let t = attitude_from_thrust_vector(&Vector3::new(0.0, 0.0, -5.0), 0.0, &LIM);
        assert!(t.thrust_n >= LIM.min_thrust_n && t.thrust_n <= LIM.max_thrust_n);
        assert!(tilt_of(&t.attitude) <= LIM.tilt_limit_rad + 1e-12);
        assert!(t.attitude.coords.iter().all(|c| c.is_finite()));
    }
}

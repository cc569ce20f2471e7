//! The one place where rig frames meet MAVLink/PX4 frames.
//!
//! | quantity | rig                         | MAVLink / PX4                 |
//! |----------|-----------------------------|-------------------------------|
//! | world    | ENU-like, z up (x, y, z)    | NED (north, east, down)       |
//! | body     | FLU (forward, left, up)     | FRD (forward, right, down)    |
//! | attitude | `[w,x,y,z]`, body → world   | `[w,x,y,z]`, FRD body → NED   |
//!
//! The rig's world x axis is taken as east and y as north (ENU), so
//! `ned = (y, x, −z)` and `frd = (x, −y, −z)`. Both maps are proper rotations (180° about
//! `(1,1,0)/√2` and about x), each its own inverse, so an attitude converts as
//! `q_ned_frd = q_ned_enu ⊗ q_enu_flu ⊗ q_flu_frd`. Every quaternion here rotates a body-frame
//! vector into the world frame: `v_world = q · v_body · q⁻¹`.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

/// World vector ENU (rig) → NED.
pub fn enu_to_ned(v: [f64; 3]) -> [f64; 3] {
    [v[1], v[0], -v[2]]
}

/// World vector NED → ENU (rig).
pub fn ned_to_enu(v: [f64; 3]) -> [f64; 3] {
    [v[1], v[0], -v[2]]
}

/// Body vector FLU (rig) → FRD.
pub fn flu_to_frd(v: [f64; 3]) -> [f64; 3] {
    [v[0], -v[1], -v[2]]
}

/// Body vector FRD → FLU (rig).
pub fn frd_to_flu(v: [f64; 3]) -> [f64; 3] {
    [v[0], -v[1], -v[2]]
}

/// Rotation taking ENU coordinates to NED coordinates (180° about `(1,1,0)/√2`).
fn q_ned_enu() -> UnitQuaternion<f64> {
    let s = std::f64::consts::FRAC_1_SQRT_2;
    UnitQuaternion::new_unchecked(Quaternion::new(0.0, s, s, 0.0))
}

/// Rotation taking FRD coordinates to FLU coordinates (180° about x).
fn q_flu_frd() -> UnitQuaternion<f64> {
    UnitQuaternion::new_unchecked(Quaternion::new(0.0, 1.0, 0.0, 0.0))
}

/// `[w,x,y,z]` → nalgebra, normalised. A zero or non-finite quaternion gives `None`.
pub fn quat_from_wxyz(q: [f64; 4]) -> Option<UnitQuaternion<f64>> {
    let raw = Quaternion::new(q[0], q[1], q[2], q[3]);
    let n = raw.norm();
    if n.is_finite() && n > 1e-9 {
        Some(UnitQuaternion::new_unchecked(raw / n))
    } else {
        None
    }
}

/// nalgebra → `[w,x,y,z]` with `w ≥ 0` (the two signs are the same rotation).
pub fn quat_to_wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    let c = q.quaternion().coords; // (x, y, z, w)
    let s = if c[3] < 0.0 { -1.0 } else { 1.0 };
    [s * c[3], s * c[0], s * c[1], s * c[2]]
}

/// Rig attitude (FLU → ENU) → PX4 attitude (FRD → NED).
pub fn attitude_rig_to_px4(q_enu_flu: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    q_ned_enu() * q_enu_flu * q_flu_frd()
}

/// PX4 attitude (FRD → NED) → rig attitude (FLU → ENU).
pub fn attitude_px4_to_rig(q_ned_frd: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    q_ned_enu().inverse() * q_ned_frd * q_flu_frd().inverse()
}

/// `[w,x,y,z]` form of [`attitude_rig_to_px4`]; `None` for a degenerate input.
pub fn wxyz_rig_to_px4(q: [f64; 4]) -> Option<[f64; 4]> {
    quat_from_wxyz(q).map(|q| quat_to_wxyz(&attitude_rig_to_px4(&q)))
}

/// `[w,x,y,z]` form of [`attitude_px4_to_rig`]; `None` for a degenerate input.
pub fn wxyz_px4_to_rig(q: [f64; 4]) -> Option<[f64; 4]> {
    quat_from_wxyz(q).map(|q| quat_to_wxyz(&attitude_px4_to_rig(&q)))
}

/// Roll, pitch, yaw (ZYX Tait–Bryan) \[rad\] of a PX4 (FRD → NED) attitude, as MAVLink ATTITUDE
/// reports them.
pub fn euler_ned(q_ned_frd: &UnitQuaternion<f64>) -> [f64; 3] {
    let (r, p, y) = q_ned_frd.euler_angles();
    [r, p, y]
}

/// Rotates a body vector into the world frame with `q` (body → world).
pub fn body_to_world(q: &UnitQuaternion<f64>, v: [f64; 3]) -> [f64; 3] {
    (q * Vector3::from(v)).into()
}

/// Rotates a world vector into the body frame with `q` (body → world).
pub fn world_to_body(q: &UnitQuaternion<f64>, v: [f64; 3]) -> [f64; 3] {
    (q.inverse() * Vector3::from(v)).into()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
        a.iter().zip(b.iter()).all(|(x, y)| (x - y).abs() < tol)
    }

    fn same_rotation(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> bool {
        a.angle_to(b) < 1e-9
    }

    #[test]
    fn level_facing_east_is_yaw_90_in_ned() {
        // GIVEN the rig level with its nose along world x (= east)
        let q_rig = UnitQuaternion::identity();
        // WHEN converted
        let q = attitude_rig_to_px4(&q_rig);
        // THEN PX4 sees heading 90° (east), level
        let [r, p, y] = euler_ned(&q);
        assert!(r.abs() < 1e-12 && p.abs() < 1e-12);
        assert!((y - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn nose_north_is_yaw_zero() {
        // Rig yaw +90° (CCW from east, seen from above) points the nose north.
        let q_rig = UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let q = attitude_rig_to_px4(&q_rig);
        let [r, p, y] = euler_ned(&q);
        assert!(
            r.abs() < 1e-12 && p.abs() < 1e-12 && y.abs() < 1e-12,
            "{r} {p} {y}"
        );
        assert!(same_rotation(&q, &UnitQuaternion::identity()));
    }

    #[test]
    fn roll_keeps_sign_pitch_flips() {
        // FLU roll +x lifts the left side (right side down) = FRD positive roll; FLU pitch about
        // +y (left) puts the nose down = FRD negative pitch. Nose north so yaw is zero.
        let q_rig = UnitQuaternion::from_euler_angles(0.3, 0.2, std::f64::consts::FRAC_PI_2);
        // from_euler_angles composes yaw last, so roll/pitch here are about the body axes.
        let [r, p, _] = euler_ned(&attitude_rig_to_px4(&q_rig));
        assert!((r - 0.3).abs() < 1e-12, "roll {r}");
        assert!((p + 0.2).abs() < 1e-12, "pitch {p}");
    }

    #[test]
    fn attitude_map_agrees_with_vector_maps() {
        let q_rig = UnitQuaternion::from_euler_angles(0.2, -0.4, 1.1);
        let q_px4 = attitude_rig_to_px4(&q_rig);
        for v in [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.3, -0.7, 2.0]] {
            let world_rig = body_to_world(&q_rig, v);
            let world_px4 = body_to_world(&q_px4, flu_to_frd(v));
            assert!(close(enu_to_ned(world_rig), world_px4, 1e-12));
        }
    }

    #[test]
    fn known_vectors() {
        assert_eq!(enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0]);
        assert_eq!(flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0]);
        // Gravity (down) in ENU is −z; in NED it is +z.
        assert_eq!(enu_to_ned([0.0, 0.0, -9.8]), [0.0, 0.0, 9.8]);
    }

    #[test]
    fn degenerate_quaternion_is_none() {
        assert!(wxyz_rig_to_px4([0.0; 4]).is_none());
        assert!(wxyz_rig_to_px4([f64::NAN, 0.0, 0.0, 0.0]).is_none());
    }

    proptest! {
        #[test]
        fn vector_round_trips(x in -1e3..1e3f64, y in -1e3..1e3f64, z in -1e3..1e3f64) {
            prop_assert_eq!(ned_to_enu(enu_to_ned([x, y, z])), [x, y, z]);
            prop_assert_eq!(frd_to_flu(flu_to_frd([x, y, z])), [x, y, z]);
        }

        #[test]
        fn attitude_round_trips(r in -3.1..3.1f64, p in -1.5..1.5f64, y in -3.1..3.1f64) {
            let q = UnitQuaternion::from_euler_angles(r, p, y);
            let back = attitude_px4_to_rig(&attitude_rig_to_px4(&q));
            prop_assert!(same_rotation(&q, &back));
            let w = wxyz_px4_to_rig(wxyz_rig_to_px4(quat_to_wxyz(&q)).unwrap_or([0.0; 4]));
            let w = w.and_then(quat_from_wxyz).unwrap_or_else(UnitQuaternion::identity);
            prop_assert!(same_rotation(&q, &w));
            let n: f64 = wxyz_rig_to_px4(quat_to_wxyz(&q)).unwrap_or([0.0; 4]).iter().map(|c| c * c).sum();
            prop_assert!((n - 1.0).abs() < 1e-12);
        }
    }
}

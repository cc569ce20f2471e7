//! Rotor geometry and the forward mixer of eq. (2): rotor speeds to thrust and body torques.
//!
//! # Frames and rotor numbering
//!
//! The body frame is FLU (x forward, y left, z up) and the world frame is ENU-like with z up,
//! as in the paper's eq. (1) where hover thrust points along +z. The airframe is a quad-X with
//! arm length `l`; rotor `i` sits at `(x_i, y_i) = (s_x l/√2, s_y l/√2)`:
//!
//! | rotor (ours) | position    | spin seen from above | PX4 quad-X index |
//! |--------------|-------------|----------------------|------------------|
//! | 1            | front-left  | CW                   | 3                |
//! | 2            | rear-left   | CCW                  | 2                |
//! | 3            | rear-right  | CW                   | 4                |
//! | 4            | front-right | CCW                  | 1                |
//!
//! Rotors (1, 3) turn clockwise and (2, 4) counter-clockwise, as the paper states, and the spin
//! directions agree with PX4's quad-X airframe (PX4: 1 front-right CCW, 2 rear-left CCW,
//! 3 front-left CW, 4 rear-right CW), so a PX4 motor vector maps onto ours by
//! [`PX4_TO_RIG`] without changing the physics.
//!
//! Each rotor produces thrust `b ω²` along body +z and a reaction torque `±d ω²` about body z:
//! a clockwise rotor (angular velocity along −z) pushes the body counter-clockwise (+z).

use nalgebra::{Matrix4, Vector3, Vector4};

/// Rotor position signs `(s_x, s_y)` in the FLU body frame, rotors 1–4 (see module docs).
pub const ROTOR_SIGNS: [(f64, f64); 4] = [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)];

/// Yaw reaction sign of each rotor: +1 for a clockwise rotor (1, 3), −1 for counter-clockwise.
pub const ROTOR_YAW_SIGN: [f64; 4] = [1.0, -1.0, 1.0, -1.0];

/// For PX4 motor index `j` (0-based, quad-X order), `PX4_TO_RIG\[j\]` is our 0-based rotor index.
pub const PX4_TO_RIG: [usize; 4] = [3, 1, 0, 2];

/// The geometric and aerodynamic constants of eq. (2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RotorGeometry {
    /// Distance from a rotor axis to the centre of mass, `l` \[m\].
    pub arm_length_m: f64,
    /// Thrust coefficient `b` [N s²]: thrust of one rotor is `b ω²`.
    pub thrust_coeff_n_s2: f64,
    /// Drag (yaw reaction) coefficient `d` [N m s²]: reaction torque of one rotor is `d ω²`.
    pub drag_coeff_nm_s2: f64,
}

impl RotorGeometry {
    /// The mixer matrix `M` of eq. (2): `[U1, U2, U3, U4]ᵀ = M · [ω1², ω2², ω3², ω4²]ᵀ`,
    /// with `U1` the collective thrust \[N\] and `U2..U4` the body torques about x, y, z \[N m\].
    pub fn mixer_matrix(&self) -> Matrix4<f64> {
        let b = self.thrust_coeff_n_s2;
        let a = self.arm_length_m * std::f64::consts::FRAC_1_SQRT_2;
        let d = self.drag_coeff_nm_s2;
        let mut m = Matrix4::zeros();
        for (i, (&(sx, sy), &sz)) in ROTOR_SIGNS.iter().zip(ROTOR_YAW_SIGN.iter()).enumerate() {
            m[(0, i)] = b;
            // τ = r × F with F = (0, 0, bω²): τx = y·F, τy = −x·F.
            m[(1, i)] = sy * a * b;
            m[(2, i)] = -sx * a * b;
            m[(3, i)] = sz * d;
        }
        m
    }

    /// Collective thrust \[N\] and body torque \[N m\] produced by the given rotor speeds \[rad/s\].
    pub fn wrench_from_speeds(&self, speeds_rad_s: &[f64; 4]) -> (f64, Vector3<f64>) {
        let sq = Vector4::from_iterator(speeds_rad_s.iter().map(|w| w * w));
        let u = self.mixer_matrix() * sq;
        (u[0], Vector3::new(u[1], u[2], u[3]))
    }

    /// Sum of signed rotor speeds `ω_sum = ω1 − ω2 + ω3 − ω4` \[rad/s\] of eq. (1), which sets the
    /// rotor gyroscopic torque. With our spin directions the rotors' total angular momentum about
    /// body z is `−I_r ω_sum`.
    pub fn omega_sum(speeds_rad_s: &[f64; 4]) -> f64 {
        speeds_rad_s
            .iter()
            .zip(ROTOR_YAW_SIGN.iter())
            .map(|(w, s)| w * s)
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geom() -> RotorGeometry {
        RotorGeometry {
            arm_length_m: 0.2,
            thrust_coeff_n_s2: 2.72e-5,
            drag_coeff_nm_s2: 1.0e-6,
        }
    }

    #[test]
    fn equal_speeds_give_pure_thrust() {
        let (t, tau) = geom().wrench_from_speeds(&[300.0; 4]);
        assert!((t - 4.0 * 2.72e-5 * 9.0e4).abs() < 1e-12);
        assert!(tau.norm() < 1e-12);
    }

    #[test]
    fn left_rotors_faster_roll_right_side_down() {
        // Rotors 1 and 2 are on the left (+y): more thrust there gives a positive roll torque.
        let (_, tau) = geom().wrench_from_speeds(&[310.0, 310.0, 300.0, 300.0]);
        assert!(tau.x > 0.0 && tau.y.abs() < 1e-12 && tau.z.abs() < 1e-12);
    }

    #[test]
    fn front_rotors_faster_pitch_nose_up_is_negative_y() {
        // Front rotors (1, 4) faster lift the nose: rotation about −y in FLU.
        let (_, tau) = geom().wrench_from_speeds(&[310.0, 300.0, 300.0, 310.0]);
        assert!(tau.y < 0.0 && tau.x.abs() < 1e-12);
    }

    #[test]
    fn mixer_is_invertible() {
        assert!(geom().mixer_matrix().try_inverse().is_some());
    }

    #[test]
    fn px4_mapping_preserves_spin_direction() {
        // PX4 quad-X: motors 1, 2 spin CCW, 3, 4 CW.
        let px4_ccw = [true, true, false, false];
        for (j, &ccw) in px4_ccw.iter().enumerate() {
            let ours = PX4_TO_RIG[j];
            assert_eq!(ROTOR_YAW_SIGN[ours] < 0.0, ccw, "PX4 motor {}", j + 1);
        }
    }
}

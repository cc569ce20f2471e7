//! The vehicle, described once: mass, inertia, rotor geometry and limits (`[vehicle]` of a
//! scenario). The plant integrates it; the controllers read their model from it
//! (`outer_loop::VehicleModel::of`, `inner_loop::AttitudeModel::of`); the inner loop's
//! allocation and the plant's mixer share its [`RotorGeometry`].

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

pub use crate::mixer::RotorGeometry;

/// `[vehicle]`: paper Table 1 plus the parameters the paper leaves open (see `docs/scenarios.md`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Vehicle {
    /// Mass \[kg\], (0, 100].
    pub mass_kg: f64,
    /// Gravitational acceleration \[m/s²\], (0, 20].
    pub gravity_m_s2: f64,
    /// Principal moments of inertia `[Ixx, Iyy, Izz]` \[kg m²\], each > 0.
    pub inertia_kg_m2: [f64; 3],
    /// Rotor axis to centre of mass, `l` of eq. (2) \[m\], (0, 5].
    pub arm_length_m: f64,
    /// Thrust coefficient `b` of eq. (2) \[N s²\], > 0.
    pub thrust_coeff_n_s2: f64,
    /// Yaw drag coefficient `d` of eq. (2) \[N m s²\], > 0.
    pub drag_coeff_nm_s2: f64,
    /// Rotor inertia `I_r` of eq. (1) \[kg m²\], ≥ 0.
    pub rotor_inertia_kg_m2: f64,
    /// First-order motor time constant \[s\], [0, 1]; 0 means an ideal motor.
    pub motor_time_constant_s: f64,
    /// Lowest rotor speed \[rad/s\], ≥ 0.
    pub min_rotor_speed_rad_s: f64,
    /// Highest rotor speed \[rad/s\], above the hover speed.
    pub max_rotor_speed_rad_s: f64,
}

impl Vehicle {
    /// The rotor geometry and coefficients of eq. (2): the plant's mixer and the inner loop's
    /// allocation.
    pub fn rotor_geometry(&self) -> RotorGeometry {
        RotorGeometry {
            arm_length_m: self.arm_length_m,
            thrust_coeff_n_s2: self.thrust_coeff_n_s2,
            drag_coeff_nm_s2: self.drag_coeff_nm_s2,
        }
    }
    /// Principal moments of inertia as a vector \[kg m²\].
    pub fn inertia(&self) -> Vector3<f64> {
        Vector3::from(self.inertia_kg_m2)
    }
    /// Weight `m g` \[N\]: the hover thrust.
    pub fn hover_thrust_n(&self) -> f64 {
        self.mass_kg * self.gravity_m_s2
    }
    /// Rotor speed at which the four rotors carry the weight \[rad/s\].
    pub fn hover_rotor_speed_rad_s(&self) -> f64 {
        (self.mass_kg * self.gravity_m_s2 / (4.0 * self.thrust_coeff_n_s2)).sqrt()
    }
    /// Largest collective thrust \[N\].
    pub fn max_thrust_n(&self) -> f64 {
        4.0 * self.thrust_coeff_n_s2 * self.max_rotor_speed_rad_s.powi(2)
    }
    /// Smallest collective thrust \[N\].
    pub fn min_thrust_n(&self) -> f64 {
        4.0 * self.thrust_coeff_n_s2 * self.min_rotor_speed_rad_s.powi(2)
    }
}

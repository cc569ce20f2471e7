//! PD attitude law: the paper's "PD Control" baseline (section 5, Figures 3–9).
//!
//! `τ = kp ∘ e − kd ∘ (ω − ω_sp)` per body axis, with `e` the quaternion attitude error of
//! [`crate::attitude`] and `∘` the element-wise product.

use nalgebra::Vector3;

use crate::InnerStatus;
use crate::attitude::AxisErrors;
use crate::config::PdConfig;
use crate::law::{AttitudeLaw, AttitudeProblem};

/// The PD law with its gains.
#[derive(Debug, Clone, PartialEq)]
pub struct PdLaw {
    /// Proportional gains \[N m / rad\], roll, pitch, yaw.
    pub kp_nm_per_rad: Vector3<f64>,
    /// Derivative gains \[N m s / rad\], roll, pitch, yaw.
    pub kd_nm_s_per_rad: Vector3<f64>,
}

impl PdLaw {
    /// Builds the law from a validated `[inner.pd]`.
    pub fn new(cfg: &PdConfig) -> Self {
        Self {
            kp_nm_per_rad: Vector3::from(cfg.kp_nm_per_rad),
            kd_nm_s_per_rad: Vector3::from(cfg.kd_nm_s_per_rad),
        }
    }

    /// Body torque \[N m\] for the given errors.
    pub fn torque(&self, err: &AxisErrors) -> Vector3<f64> {
        self.kp_nm_per_rad.component_mul(&err.angle_rad)
            - self.kd_nm_s_per_rad.component_mul(&err.rate_rad_s)
    }
}

impl AttitudeLaw for PdLaw {
    fn torque(&mut self, p: &AttitudeProblem) -> (Vector3<f64>, InnerStatus) {
        (PdLaw::torque(self, &p.errors), InnerStatus::Ok)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn signs() {
        let law = PdLaw::new(&PdConfig {
            kp_nm_per_rad: [2.0, 2.0, 1.0],
            kd_nm_s_per_rad: [0.1, 0.1, 0.1],
        });
        let t = law.torque(&AxisErrors {
            angle_rad: Vector3::new(0.1, 0.0, 0.0),
            rate_rad_s: Vector3::new(0.0, 1.0, 0.0),
        });
        assert!((t - Vector3::new(0.2, -0.1, 0.0)).norm() < 1e-15);
    }
}

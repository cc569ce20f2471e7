//! PD attitude law: the paper's "PD Control" baseline (section 5, Figures 3–9).
//!
//! `τ = kp ∘ e − kd ∘ (ω − ω_sp)` per body axis, with `e` the quaternion attitude error of
//! [`crate::attitude`] and `∘` the element-wise product.

use nalgebra::Vector3;
use serde::Deserialize;

use crate::InnerStatus;
use crate::attitude::AxisErrors;
use crate::config::{ConfigError, InnerConfig, all_in_range};
use crate::law::{
    AttitudeLaw, AttitudeProblem, ControllerKind, InnerVariant, LawTable, Selected, table,
};

/// `[inner.pd]`: gains of the PD baseline, `τ = kp ∘ e − kd ∘ (ω − ω_sp)`.
#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PdConfig {
    /// Proportional gains \[N m / rad\], roll, pitch, yaw. Range [0, 1e3].
    pub kp_nm_per_rad: [f64; 3],
    /// Derivative gains \[N m s / rad\], roll, pitch, yaw. Range [0, 1e3].
    pub kd_nm_s_per_rad: [f64; 3],
}

impl LawTable for PdConfig {
    /// Checks the PD gains.
    fn validate(&self) -> std::result::Result<(), ConfigError> {
        all_in_range("pd.kp_nm_per_rad", &self.kp_nm_per_rad, 0.0, 1e3, false)?;
        all_in_range("pd.kd_nm_s_per_rad", &self.kd_nm_s_per_rad, 0.0, 1e3, false)
    }
}

/// The registration of `"pd"` ([`crate::law`]): reads `[inner.pd]`.
pub fn select(
    cfg: &InnerConfig,
    k: ControllerKind,
) -> std::result::Result<Selected<'_>, ConfigError> {
    let pd = table(&cfg.pd, "pd", k)?;
    Ok(Selected::new(InnerVariant::Pd, move |_, _| {
        Ok(Box::new(PdLaw::new(pd)))
    }))
}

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

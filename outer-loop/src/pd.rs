//! PD position controller with acceleration feed-forward (the baseline variant):
//! `a_cmd = a_ref + kp∘(p_ref − p) + kd∘(v_ref − v)`, `F = m (a_cmd + g e3)`, then the
//! shared tilt/thrust clamps and eq. (39) via [`crate::attitude_from_thrust_vector`].

use nalgebra::Vector3;
use serde::Deserialize;

use crate::config::{ConfigError, OuterConfig, all_in_range};
use crate::kinematics::{ThrustLimits, attitude_from_thrust_vector};
use crate::law::{Build, LawTable, OuterVariant, PositionLaw, table};
use crate::types::{AttitudeTarget, OuterInput, OuterOutput, ReferenceSample, VehicleModel};

/// `[outer.pd]`: `a_cmd = a_ref + kp∘(p_ref − p) + kd∘(v_ref − v)` per world axis x, y, z.
#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PdConfig {
    /// Position gains, 1/s², per axis [x, y, z], each in [0, 1000].
    pub kp_per_s2: [f64; 3],
    /// Velocity gains, 1/s, per axis [x, y, z], each in [0, 1000].
    pub kd_per_s: [f64; 3],
}

impl LawTable for PdConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        all_in_range("pd.kp_per_s2", &self.kp_per_s2, 0.0, 1000.0, false)?;
        all_in_range("pd.kd_per_s", &self.kd_per_s, 0.0, 1000.0, false)
    }
}

/// The registration of `"pd"` ([`crate::law`]): reads `[outer.pd]`.
pub fn select(cfg: &OuterConfig, v: OuterVariant) -> Result<Build<'_>, ConfigError> {
    let pd = table(&cfg.pd, "pd", v)?;
    Ok(Box::new(move |c| {
        Box::new(PdController::new(pd, c.model, c.limits))
    }))
}

/// Stateless PD position controller.
#[derive(Debug, Clone)]
pub struct PdController {
    kp: Vector3<f64>,
    kd: Vector3<f64>,
    model: VehicleModel,
    limits: ThrustLimits,
}

impl PdController {
    /// Builds the controller from validated gains.
    pub fn new(cfg: &PdConfig, model: &VehicleModel, limits: ThrustLimits) -> Self {
        Self {
            kp: Vector3::from(cfg.kp_per_s2),
            kd: Vector3::from(cfg.kd_per_s),
            model: *model,
            limits,
        }
    }

    /// Desired thrust vector `F = m (a_cmd + g e3)` in N (world frame), before clamps.
    pub fn thrust_vector(
        &self,
        reference: &ReferenceSample,
        position_m: &Vector3<f64>,
        velocity_m_s: &Vector3<f64>,
    ) -> Vector3<f64> {
        let a_cmd = reference.acceleration_m_s2
            + self.kp.component_mul(&(reference.position_m - position_m))
            + self
                .kd
                .component_mul(&(reference.velocity_m_s - velocity_m_s));
        self.model.mass_kg * (a_cmd + Vector3::new(0.0, 0.0, self.model.gravity_m_s2))
    }

    /// One step: thrust vector, tilt clamp, thrust clamp, eq. (39).
    pub fn step(
        &self,
        reference: &ReferenceSample,
        position_m: &Vector3<f64>,
        velocity_m_s: &Vector3<f64>,
    ) -> AttitudeTarget {
        let f = self.thrust_vector(reference, position_m, velocity_m_s);
        attitude_from_thrust_vector(&f, reference.yaw_rad, &self.limits)
    }
}

impl PositionLaw for PdController {
    fn step(&mut self, input: &OuterInput, _dt_s: f64) -> OuterOutput {
        OuterOutput::ok(PdController::step(
            self,
            &input.reference[0],
            &input.position_m,
            &input.velocity_m_s,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::tilt_of;

    fn pd() -> PdController {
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
        let cfg = PdConfig {
            kp_per_s2: [4.0, 4.0, 6.0],
            kd_per_s: [3.0, 3.0, 4.0],
        };
        PdController::new(&cfg, &model, limits)
    }

    #[test]
    fn hover_gives_level_attitude_at_mg() {
        // GIVEN the vehicle at the reference at rest, THEN level attitude at m g.
        let r = ReferenceSample::hold(Vector3::new(1.0, 2.0, 3.0), 0.0);
        let t = pd().step(&r, &r.position_m, &Vector3::zeros());
        assert!((t.thrust_n - 9.8).abs() < 1e-12);
        assert!(tilt_of(&t.attitude) < 1e-12);
    }

    #[test]
    fn pure_x_acceleration_tilts_towards_plus_x() {
        // GIVEN a reference acceleration of +2 m/s² along world x, yaw 0,
        // THEN body z leans to +x: positive pitch (FLU, ZYX), no roll, thrust = m|a + g e3|.
        let mut r = ReferenceSample::hold(Vector3::zeros(), 0.0);
        r.acceleration_m_s2 = Vector3::new(2.0, 0.0, 0.0);
        let t = pd().step(&r, &Vector3::zeros(), &Vector3::zeros());
        let (roll, pitch, _) = t.attitude.euler_angles();
        assert!(pitch > 0.0 && roll.abs() < 1e-12);
        assert!((pitch - (2.0f64 / 9.8).atan()).abs() < 1e-12);
        let z = t.attitude * Vector3::z();
        assert!(z.x > 0.0 && z.y.abs() < 1e-12);
        assert!((t.thrust_n - (4.0f64 + 9.8 * 9.8).sqrt()).abs() < 1e-12);
        // and +y acceleration gives negative roll
        r.acceleration_m_s2 = Vector3::new(0.0, 2.0, 0.0);
        let t = pd().step(&r, &Vector3::zeros(), &Vector3::zeros());
        let (roll, _, _) = t.attitude.euler_angles();
        assert!(roll < 0.0 && (t.attitude * Vector3::z()).y > 0.0);
    }

    #[test]
    fn tilt_clamp_holds_for_large_errors() {
        let r = ReferenceSample::hold(Vector3::new(0.0, 50.0, 0.0), 0.0);
        let t = pd().step(&r, &Vector3::zeros(), &Vector3::new(-10.0, 0.0, 0.0));
        assert!(tilt_of(&t.attitude) <= 40f64.to_radians() + 1e-9);
        assert!(t.thrust_n <= 27.0 && t.thrust_n >= 0.5);
    }
}

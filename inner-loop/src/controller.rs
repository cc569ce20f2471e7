//! [`InnerController`]: the configured attitude law behind one `step`, with the NaN/Inf guard.

use nalgebra::{UnitQuaternion, Vector3};

use crate::attitude::{
    AxisErrors, attitude_error, level_with_heading, tilt_prioritised_setpoint, usable_quaternion,
    yaw_rate_feedforward,
};
use crate::config::InnerConfig;
use crate::law::{AttitudeLaw, AttitudeProblem};
use crate::{
    AttitudeModel, Error, InnerInput, InnerOutput, InnerStatus, InnerVariant, Result, Wrench,
};

/// The inner loop: attitude error → body torque, thrust passed through.
///
/// Gains are designed at construction for the `dt_s` given to [`InnerController::new`]; `step`
/// does no Riccati solve and no allocation of the heap beyond the MPC solver's own work.
///
/// # NaN/Inf guard
///
/// If any input is non-finite (or an attitude quaternion is far from unit norm, or `dt_s` is
/// not positive), the step returns [`InnerStatus::NonFinite`] and a safe output instead:
/// thrust is the commanded thrust if that is finite, else `hover_thrust_n`; the attitude
/// setpoint is level at the measured heading with zero rate setpoint; an unusable measured
/// attitude contributes zero angle error and unusable rates zero rate error (so with both bad
/// the torque is zero). The MPC variant uses its fallback law on this path.
#[derive(Debug)]
pub struct InnerController {
    variant: InnerVariant,
    law: Box<dyn AttitudeLaw>,
    hover_thrust_n: f64,
    design_dt_s: f64,
    yaw_weight: Option<f64>,
}

impl InnerController {
    /// Builds the controller from a configuration (validated here), the vehicle model and the
    /// inner-loop period `dt_s` \[s\] the gains are designed for.
    pub fn new(cfg: &InnerConfig, model: &AttitudeModel, dt_s: f64) -> Result<Self> {
        cfg.validate().map_err(|e| e.under("inner"))?;
        model.validate()?;
        if !(dt_s.is_finite() && dt_s > 0.0 && dt_s <= 1.0) {
            return Err(Error::InvalidArgument {
                what: "dt_s",
                value: format!("{dt_s}"),
                allowed: "finite, in (0, 1] s",
            });
        }
        let selected = cfg.controller.select(cfg)?;
        let law = (selected.build)(model, dt_s)?;
        Ok(Self {
            variant: selected.variant,
            law,
            hover_thrust_n: model.hover_thrust_n,
            design_dt_s: dt_s,
            yaw_weight: cfg.yaw_weight,
        })
    }

    /// The variant this controller runs.
    pub fn variant(&self) -> InnerVariant {
        self.variant
    }

    /// The period \[s\] the gains were designed for.
    pub fn design_dt_s(&self) -> f64 {
        self.design_dt_s
    }

    /// One control step. `dt_s` is the time since the previous step \[s\]; the gains are those
    /// designed for the construction `dt_s` (a non-positive or non-finite `dt_s` trips the guard).
    pub fn step(&mut self, input: &InnerInput, dt_s: f64) -> InnerOutput {
        let q = usable_quaternion(&input.attitude);
        let q_sp = usable_quaternion(&input.attitude_sp);
        let rates_ok = input.body_rates_rad_s.iter().all(|v| v.is_finite());
        let thrust_ok = input.thrust_sp_n.is_finite();
        let all_ok = q.is_some()
            && q_sp.is_some()
            && rates_ok
            && thrust_ok
            && input.yaw_rate_sp_rad_s.is_finite()
            && input.reference_speed_m_s.is_finite()
            && dt_s.is_finite()
            && dt_s > 0.0;
        let thrust_n = if thrust_ok {
            input.thrust_sp_n
        } else {
            self.hover_thrust_n
        };

        let problem = match (all_ok, q, q_sp) {
            (true, Some(q), Some(q_sp)) => {
                let q_err_sp = match self.yaw_weight {
                    Some(w) => tilt_prioritised_setpoint(&q, &q_sp, w),
                    None => q_sp,
                };
                AttitudeProblem {
                    attitude: q,
                    setpoint: q_sp,
                    body_rates_rad_s: input.body_rates_rad_s,
                    yaw_rate_sp_rad_s: input.yaw_rate_sp_rad_s,
                    errors: AxisErrors {
                        angle_rad: attitude_error(&q, &q_err_sp),
                        rate_rad_s: input.body_rates_rad_s
                            - yaw_rate_feedforward(&q, input.yaw_rate_sp_rad_s),
                    },
                    reference_speed_m_s: input.reference_speed_m_s,
                    safe: false,
                }
            }
            _ => {
                let rates = if rates_ok {
                    input.body_rates_rad_s
                } else {
                    Vector3::zeros()
                };
                let attitude = q.unwrap_or_else(UnitQuaternion::identity);
                AttitudeProblem {
                    attitude,
                    setpoint: level_with_heading(&attitude),
                    body_rates_rad_s: rates,
                    yaw_rate_sp_rad_s: 0.0,
                    errors: AxisErrors {
                        angle_rad: q
                            .map(|q| attitude_error(&q, &level_with_heading(&q)))
                            .unwrap_or_else(Vector3::zeros),
                        rate_rad_s: rates,
                    },
                    reference_speed_m_s: 0.0,
                    safe: true,
                }
            }
        };
        let (torque, status) = self.law.torque(&problem);
        let status = if problem.safe {
            InnerStatus::NonFinite
        } else {
            status
        };
        let (torque, status) = if torque.iter().all(|v| v.is_finite()) {
            (torque, status)
        } else {
            (Vector3::zeros(), InnerStatus::NonFinite)
        };
        InnerOutput {
            wrench: Wrench {
                thrust_n,
                torque_nm: torque,
            },
            status,
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use nalgebra::{Quaternion, UnitQuaternion};
    use proptest::prelude::*;

    /// A controller (whatever law it holds) can be moved to another thread, as a process
    /// embedding the library may want.
    #[test]
    fn controllers_are_send() {
        fn send<T: Send>() {}
        send::<InnerController>();
    }

    fn pd_cfg() -> InnerConfig {
        toml::from_str(
            r#"
            controller = "pd"
            [pd]
            kp_nm_per_rad = [1.6, 1.6, 1.0]
            kd_nm_s_per_rad = [0.11, 0.11, 0.1]
            "#,
        )
        .unwrap()
    }

    fn input() -> InnerInput {
        InnerInput {
            attitude: UnitQuaternion::identity(),
            body_rates_rad_s: Vector3::zeros(),
            attitude_sp: UnitQuaternion::from_euler_angles(0.1, 0.0, 0.0),
            thrust_sp_n: 9.0,
            yaw_rate_sp_rad_s: 0.0,
            reference_speed_m_s: 0.0,
        }
    }

    #[test]
    fn pd_variant_and_torque() {
        let mut c = InnerController::new(&pd_cfg(), &AttitudeModel::paper(), 0.002).unwrap();
        assert_eq!(c.variant(), InnerVariant::Pd);
        let out = c.step(&input(), 0.002);
        assert_eq!(out.status, InnerStatus::Ok);
        assert_eq!(out.wrench.thrust_n, 9.0);
        assert!(out.wrench.torque_nm.x > 0.15 && out.wrench.torque_nm.y.abs() < 1e-12);
    }

    #[test]
    fn rejects_bad_dt_and_model() {
        assert!(InnerController::new(&pd_cfg(), &AttitudeModel::paper(), 0.0).is_err());
        let m = AttitudeModel {
            inertia_kg_m2: Vector3::new(1e-3, -1.0, 1e-3),
            hover_thrust_n: 9.8,
        };
        assert!(InnerController::new(&pd_cfg(), &m, 0.002).is_err());
    }

    #[test]
    fn nan_thrust_gives_hover_and_level() {
        // GIVEN a tilted vehicle and a NaN thrust and setpoint
        let mut c = InnerController::new(&pd_cfg(), &AttitudeModel::paper(), 0.002).unwrap();
        let mut i = input();
        i.attitude = UnitQuaternion::from_euler_angles(0.2, 0.0, 0.7);
        i.thrust_sp_n = f64::NAN;
        let out = c.step(&i, 0.002);
        // THEN hover thrust and a torque that levels the vehicle (negative roll torque)
        assert_eq!(out.status, InnerStatus::NonFinite);
        assert_eq!(out.wrench.thrust_n, 9.8);
        assert!(out.wrench.torque_nm.x < -0.1 && out.wrench.torque_nm.z.abs() < 1e-9);
    }

    #[test]
    fn nan_setpoint_keeps_commanded_thrust() {
        let mut c = InnerController::new(&pd_cfg(), &AttitudeModel::paper(), 0.002).unwrap();
        let mut i = input();
        i.attitude_sp = UnitQuaternion::new_unchecked(Quaternion::new(f64::NAN, 0.0, 0.0, 0.0));
        let out = c.step(&i, 0.002);
        assert_eq!(out.status, InnerStatus::NonFinite);
        assert_eq!(out.wrench.thrust_n, 9.0);
        assert!(out.wrench.torque_nm.norm() < 1e-12);
        assert_eq!(c.step(&input(), f64::NAN).status, InnerStatus::NonFinite);
    }

    fn geometric_cfg() -> InnerConfig {
        toml::from_str(
            r#"
            controller = "geometric"
            [geometric]
            kr_nm_per_rad = [1.6, 1.6, 0.8]
            kw_nm_s_per_rad = [0.12, 0.12, 0.12]
            "#,
        )
        .unwrap()
    }

    #[test]
    fn geometric_variant_torque_and_nan_guard() {
        let mut c = InnerController::new(&geometric_cfg(), &AttitudeModel::paper(), 0.002).unwrap();
        assert_eq!(c.variant(), InnerVariant::Geometric);
        // GIVEN a setpoint rolled +0.1 rad THEN a positive roll torque k_R sin(0.1)
        let out = c.step(&input(), 0.002);
        assert_eq!(out.status, InnerStatus::Ok);
        assert_eq!(out.wrench.thrust_n, 9.0);
        assert!((out.wrench.torque_nm.x - 1.6 * 0.1f64.sin()).abs() < 1e-12);
        assert!(out.wrench.torque_nm.y.abs() < 1e-12 && out.wrench.torque_nm.z.abs() < 1e-12);
        // GIVEN a tilted vehicle and a NaN thrust THEN hover thrust and a levelling torque
        let mut i = input();
        i.attitude = UnitQuaternion::from_euler_angles(0.2, 0.0, 0.7);
        i.thrust_sp_n = f64::NAN;
        let out = c.step(&i, 0.002);
        assert_eq!(out.status, InnerStatus::NonFinite);
        assert_eq!(out.wrench.thrust_n, 9.8);
        assert!(out.wrench.torque_nm.x < -0.1 && out.wrench.torque_nm.z.abs() < 1e-9);
        // GIVEN a NaN measured attitude and NaN rates THEN zero torque
        let mut i = input();
        i.attitude = UnitQuaternion::new_unchecked(Quaternion::new(f64::NAN, 0.0, 0.0, 0.0));
        i.body_rates_rad_s = Vector3::new(f64::NAN, 0.0, 0.0);
        let out = c.step(&i, 0.002);
        assert_eq!(out.status, InnerStatus::NonFinite);
        assert!(out.wrench.torque_nm.norm() < 1e-15);
        assert_eq!(c.step(&input(), -1.0).status, InnerStatus::NonFinite);
    }

    proptest! {
        #[test]
        fn geometric_output_is_finite_for_any_input(w in prop_oneof![Just(f64::NAN), Just(f64::INFINITY), -1e3f64..1e3],
                                                    x in prop_oneof![Just(f64::NAN), -1e3f64..1e3],
                                                    r in prop_oneof![Just(f64::NEG_INFINITY), -1e3f64..1e3],
                                                    t in prop_oneof![Just(f64::NAN), -1e3f64..1e3]) {
            let mut c = InnerController::new(&geometric_cfg(), &AttitudeModel::paper(), 0.002).unwrap();
            let i = InnerInput {
                attitude: UnitQuaternion::new_unchecked(Quaternion::new(w, x, 0.1, 0.0)),
                body_rates_rad_s: Vector3::new(r, 0.0, 1.0),
                attitude_sp: UnitQuaternion::from_euler_angles(0.3, -0.2, 0.1),
                thrust_sp_n: t,
                yaw_rate_sp_rad_s: 0.0,
                reference_speed_m_s: 1.0,
            };
            let out = c.step(&i, 0.002);
            prop_assert!(out.wrench.thrust_n.is_finite());
            prop_assert!(out.wrench.torque_nm.iter().all(|v| v.is_finite()));
        }

        #[test]
        fn output_is_finite_for_any_input(w in prop_oneof![Just(f64::NAN), Just(f64::INFINITY), -1e3f64..1e3],
                                          x in prop_oneof![Just(f64::NAN), -1e3f64..1e3],
                                          r in prop_oneof![Just(f64::NEG_INFINITY), -1e3f64..1e3],
                                          t in prop_oneof![Just(f64::NAN), -1e3f64..1e3]) {
            let mut c = InnerController::new(&pd_cfg(), &AttitudeModel::paper(), 0.002).unwrap();
            let i = InnerInput {
                attitude: UnitQuaternion::new_unchecked(Quaternion::new(w, x, 0.1, 0.0)),
                body_rates_rad_s: Vector3::new(r, 0.0, 1.0),
                attitude_sp: UnitQuaternion::from_euler_angles(0.3, -0.2, 0.1),
                thrust_sp_n: t,
                yaw_rate_sp_rad_s: 0.0,
                reference_speed_m_s: 1.0,
            };
            let out = c.step(&i, 0.002);
            prop_assert!(out.wrench.thrust_n.is_finite());
            prop_assert!(out.wrench.torque_nm.iter().all(|v| v.is_finite()));
        }
    }
}

//! Inner (attitude) loop of the quadrig rig: attitude controllers and control allocation.
//!
//! This is a pure library: no clock, no IPC. The process that owns I/O builds an
//! [`InnerController`] from the `[inner]` table of a scenario ([`config::InnerConfig`]) and an
//! [`AttitudeModel`], calls [`InnerController::step`] once per cycle with the measured state and
//! the outer loop's setpoint, then turns the returned [`Wrench`] into rotor speeds with
//! [`allocation::Allocator`].
//!
//! Controllers (the variants of [`InnerVariant`]):
//!
//! * [`InnerVariant::Pd`]: the paper's "PD Control" baseline ([`pd`]).
//! * [`InnerVariant::Lqr`], [`InnerVariant::LqrScheduled`], [`InnerVariant::LqrRelaxed`],
//!   [`InnerVariant::LqrFull`]: the paper's LQR inner loop, section 3.3, eq. (42)–(51)
//!   ([`lqr`]), with the Riccati solvers in [`riccati`].
//! * [`InnerVariant::Mpc`]: the inner MPC of the paper's MPC–MPC baseline ([`mpc`]).
//! * [`InnerVariant::Geometric`]: the SO(3) attitude law of Lee, Leok and McClamroch (2010),
//!   a reference baseline ([`geometric`]).
//!
//! Conventions: body frame FLU, world frame z up, attitude a unit quaternion rotating
//! body → world, body rates in rad/s in the body frame, torques in N m about body axes.
#![warn(missing_docs)]

pub mod allocation;
pub mod attitude;
pub mod config;
mod controller;
pub mod geometric;
pub mod law;
pub mod lqr;
pub mod mpc;
pub mod pd;
pub mod riccati;
pub mod stage;

pub use controller::InnerController;
pub use law::{AttitudeLaw, AttitudeProblem, ControllerKind, InnerVariant};

use nalgebra::{UnitQuaternion, Vector3};

/// Errors of this crate: bad configuration or a model the designs cannot handle.
///
/// Numerical outcomes of a control step (a QP not solved, a non-finite input) are not errors:
/// they are reported as an [`InnerStatus`] in [`InnerOutput`].
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value is missing or out of range (its key relative to `[inner]`).
    #[error("invalid inner-loop config: {0}")]
    Config(#[from] config::ConfigError),
    /// A constructor argument outside the configuration (model, dt, geometry) is invalid.
    #[error("invalid {what}: {value} (allowed: {allowed})")]
    InvalidArgument {
        /// Which argument.
        what: &'static str,
        /// The offending value.
        value: String,
        /// The allowed range.
        allowed: &'static str,
    },
    /// A Riccati equation could not be solved to the required accuracy.
    #[error("Riccati solver ({solver}) did not converge: {reason}")]
    Riccati {
        /// "care" or "dare".
        solver: &'static str,
        /// What went wrong (iterations, residual, singular matrix, ...).
        reason: String,
    },
    /// The inner MPC could not be set up (bad problem data rejected by Clarabel).
    #[error("inner MPC setup failed: {0}")]
    MpcSetup(String),
}

/// Result alias for this crate.
pub type Result<T> = std::result::Result<T, Error>;

/// The rigid-body model the attitude designs use: diagonal inertia.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeModel {
    /// Principal moments of inertia `[Ixx, Iyy, Izz]` \[kg m²\] (paper Table 1: 4e-3, 4e-3, 8.4e-3).
    pub inertia_kg_m2: Vector3<f64>,
    /// The vehicle's weight `m g` \[N\]: the collective thrust commanded when the outer
    /// loop's thrust setpoint is unusable (NaN/Inf).
    pub hover_thrust_n: f64,
}

impl AttitudeModel {
    /// The attitude model of the rig's vehicle (`[vehicle]`).
    pub fn of(v: &rig::vehicle::Vehicle) -> Self {
        Self {
            inertia_kg_m2: v.inertia(),
            hover_thrust_n: v.hover_thrust_n(),
        }
    }

    /// The paper's vehicle (Table 1): `Ixx = Iyy = 4e-3`, `Izz = 8.4e-3` kg m², 1 kg at
    /// g = 9.8 m/s².
    pub fn paper() -> Self {
        Self {
            inertia_kg_m2: Vector3::new(4.0e-3, 4.0e-3, 8.4e-3),
            hover_thrust_n: 9.8,
        }
    }

    pub(crate) fn validate(&self) -> Result<()> {
        if !self.inertia_kg_m2.iter().all(|i| i.is_finite() && *i > 0.0) {
            return Err(Error::InvalidArgument {
                what: "AttitudeModel.inertia_kg_m2",
                value: format!("{:?}", self.inertia_kg_m2.as_slice()),
                allowed: "finite and > 0 on every axis",
            });
        }
        if !(self.hover_thrust_n.is_finite() && self.hover_thrust_n > 0.0) {
            return Err(Error::InvalidArgument {
                what: "AttitudeModel.hover_thrust_n",
                value: format!("{}", self.hover_thrust_n),
                allowed: "finite and > 0",
            });
        }
        Ok(())
    }
}

/// One cycle's input to the inner loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InnerInput {
    /// Measured attitude, body → world.
    pub attitude: UnitQuaternion<f64>,
    /// Measured body rates \[rad/s\], body frame.
    pub body_rates_rad_s: Vector3<f64>,
    /// Desired attitude, body → world.
    pub attitude_sp: UnitQuaternion<f64>,
    /// Collective thrust `U1` \[N\] from the outer loop; passed through to the output.
    pub thrust_sp_n: f64,
    /// Feed-forward yaw rate about world z \[rad/s\] (0 in the paper).
    pub yaw_rate_sp_rad_s: f64,
    /// Reference speed `|v_ref|` \[m/s\], used by speed gain scheduling (section 3.3).
    pub reference_speed_m_s: f64,
}

/// Collective thrust and body torque: `[U1, τx, τy, τz]` of eq. (2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wrench {
    /// Collective thrust `U1` \[N\] along body +z.
    pub thrust_n: f64,
    /// Body torque `[τx, τy, τz]` \[N m\] (roll, pitch, yaw), FLU body frame.
    pub torque_nm: Vector3<f64>,
}

/// How a step's output was produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum InnerStatus {
    /// The configured law produced the output.
    Ok,
    /// The inner MPC QP was not solved; the fallback law (unconstrained LQR gain of the MPC's
    /// own weights, clipped to the torque limits) produced the output.
    SolverFallback,
    /// An input was NaN/Inf (or `dt_s` was not positive): the safe output was used
    /// (level attitude at the commanded thrust, or at hover thrust if that too was bad).
    NonFinite,
}

/// One cycle's output of the inner loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InnerOutput {
    /// The commanded wrench (always finite).
    pub wrench: Wrench,
    /// How it was produced.
    pub status: InnerStatus,
}

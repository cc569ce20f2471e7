//! `outer_loop`: the position (outer-loop) controllers of quadrig — PD baseline, MPC and
//! PSMC (MPC + PSO compensation) after section 3.2 of the paper
//! (Chen et al., Sensors 25(22), 2025), and the geometric SE(3) tracking
//! law of Lee, Leok and McClamroch (2010) as a reference baseline ([`geometric`]).
//!
//! Pure library: no clock, no I/O. A process calls [`OuterController::step`] once per
//! outer-loop period with the measured state, a reference preview and the elapsed `dt`,
//! and receives an [`AttitudeTarget`] (collective thrust + attitude) for the inner loop.
//!
//! Conventions: world frame z up (gravity along −z), body FLU, attitudes are
//! `UnitQuaternion<f64>` body→world, roll/pitch/yaw are ZYX Euler angles
//! (`R = Rz(ψ) Ry(θ) Rx(φ)`), as in eq. (1), (18), (19) of the paper.
//!
//! Stages that a benchmark may time apart: [`mpc::Mpc::solve`] and [`pso::Pso::optimise`].
#![warn(missing_docs)]

pub mod active_set;
pub mod config;
mod controller;
mod error;
pub mod geometric;
pub mod kinematics;
pub mod law;
pub mod mpc;
pub mod observer;
pub mod pd;
pub mod psmc;
pub mod pso;
pub mod stage;
mod types;

pub use config::{ConfigError, OuterConfig};
pub use controller::OuterController;
pub use error::{Error, Result};
pub use kinematics::{
    ThrustLimits, attitude_from_inputs, attitude_from_thrust_vector, euler_from_inputs,
    inputs_from_euler,
};
pub use law::{LawContext, OuterVariant, PositionLaw};
pub use types::{
    AttitudeTarget, OuterInput, OuterOutput, OuterStatus, ReferenceSample, StateSensing, StepStats,
    VehicleModel,
};

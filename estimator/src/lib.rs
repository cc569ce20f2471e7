//! The estimator stage's library: an error-state Kalman filter (Solà, *Quaternion
//! kinematics for the error-state Kalman filter*, 2017, §5 and §6) over position, velocity,
//! attitude, the accelerometer and gyro biases, the fix's correlated error and the
//! barometer's offset. It predicts on every IMU sample and fuses position fixes (and, where
//! the source gives them, velocity and attitude), barometer and magnetometer samples at the
//! time they were measured, not when they arrived. Pure: no clock, no I/O.
#![warn(missing_docs)]

pub mod config;
pub mod eskf;
pub mod stage;

pub use config::EstimatorConfig;
pub use eskf::{Eskf, Estimate, FuseStatus, Nominal};

/// The library's error: a configuration value out of range, named by its key.
pub type ConfigError = sensors::ConfigError;

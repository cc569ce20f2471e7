//! Sensor models fed from the plant's truth, seeded and pure (no clock, no I/O): an IMU
//! with the Kalibr noise model and position fixes in profiles (`mocap`, `gnss`), each with
//! its rate, latency and error process. Frames are the rig's: world ENU (z up), body FLU.
//!
//! The estimator's tests fly the filter on these models (as PX4's EKF2 tests fly theirs on
//! `sensor_simulator/`).
#![warn(missing_docs)]

pub mod error;
pub mod fix;
pub mod imu;
pub mod noise;

pub use error::{ConfigError, Result, check};
pub use fix::{FixConfig, FixProfile, FixSample, PositionFix};
pub use imu::{Imu, ImuConfig, ImuSample};

use nalgebra::{UnitQuaternion, Vector3};

/// The plant's truth at one instant, what every sensor samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    /// Simulated time, ns.
    pub time_ns: u64,
    /// Position, world ENU, m.
    pub position_m: Vector3<f64>,
    /// Velocity, world ENU, m/s.
    pub velocity_m_s: Vector3<f64>,
    /// Kinematic acceleration `dv/dt`, world ENU, m/s² (gravity not included).
    pub accel_m_s2: Vector3<f64>,
    /// Attitude, body FLU → world ENU.
    pub attitude: UnitQuaternion<f64>,
    /// Body rates, FLU, rad/s.
    pub body_rates_rad_s: Vector3<f64>,
}

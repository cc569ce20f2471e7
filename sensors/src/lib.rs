//! Sensor models fed from the plant's truth, seeded and pure (no clock, no I/O): an IMU
//! with the Kalibr noise model, a magnetometer, a barometer and position fixes in profiles
//! (`mocap`, `gnss`), each with its rate, latency and error process. Frames are the rig's:
//! world ENU (z up), body FLU.
//!
//! One model serves every consumer: the estimator process samples the IMU and the fix, and
//! the MAVLink bridge's HIL_SENSOR and HIL_GPS carry the IMU, magnetometer, barometer and a
//! fix, converted to PX4's frames. The estimator's tests fly the filter on these models (as
//! PX4's EKF2 tests fly theirs on `sensor_simulator/`).
#![warn(missing_docs)]

pub mod baro;
pub mod error;
pub mod fix;
pub mod imu;
pub mod mag;
pub mod noise;

pub use baro::{BaroConfig, BaroSample, Barometer};
pub use error::{ConfigError, Result, check};
pub use fix::{FixConfig, FixProfile, FixSample, PositionFix};
pub use imu::{Imu, ImuConfig, ImuSample};
pub use mag::{MagConfig, MagSample, Magnetometer};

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

/// The sensors of one vehicle, each drawing its noise from its own stream of one seed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// The IMU: the seed itself.
    Imu,
    /// The position fix.
    Fix,
    /// The magnetometer.
    Mag,
    /// The barometer.
    Baro,
    /// The magnetometer's calibration (what it leaves of the hard-iron bias).
    MagCalibration,
}

impl Stream {
    /// The seed of this sensor's noise in a vehicle seeded with `seed` (the same seed, the
    /// same measurements; different sensors, independent noise).
    pub fn seed(self, seed: u64) -> u64 {
        seed ^ match self {
            Self::Imu => 0,
            Self::Fix => 0x5EED_F1C5,
            Self::Mag => 0x5EED_3A60,
            Self::Baro => 0x5EED_BA50,
            Self::MagCalibration => 0x5EED_CA1B,
        }
    }
}

//! `[estimator]`'s filter table: the IMU noise the filter assumes (its datasheet), the
//! initial uncertainty, how far back a fix may be fused, and the innovation gate.

use sensors::ImuConfig;
use serde::{Deserialize, Serialize};

use crate::ConfigError;

/// The filter's parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimatorConfig {
    /// The IMU noise the filter's process model assumes (Kalibr parameters; the turn-on
    /// bias σ are the biases' initial uncertainty).
    pub imu: ImuConfig,
    /// Initial position σ per axis, m, (0, 1000].
    pub initial_position_sigma_m: f64,
    /// Initial velocity σ per axis, m/s, (0, 100].
    pub initial_velocity_sigma_m_s: f64,
    /// Initial attitude σ per axis, rad, (0, 3.2].
    pub initial_attitude_sigma_rad: f64,
    /// How old a fix may be when it arrives and still be fused at its measurement time, ms,
    /// [1, 2000]: the filter keeps this much IMU history.
    pub horizon_ms: f64,
    /// A fix whose innovation on any axis exceeds this many σ of its prediction is refused
    /// (PX4 EKF2's `EKF2_GPS_P_GATE` is 5), (0, 1000].
    pub innovation_gate_sigma: f64,
}

impl EstimatorConfig {
    /// Checks ranges; errors name the key under `prefix` (e.g. `"estimator"`).
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        self.imu.validate(&format!("{prefix}.imu"))?;
        let c = |key: &str, v: f64, lo: f64, hi: f64, lo_open: bool| {
            sensors::check(&format!("{prefix}.{key}"), v, lo, hi, lo_open)
        };
        c(
            "initial_position_sigma_m",
            self.initial_position_sigma_m,
            0.0,
            1000.0,
            true,
        )?;
        c(
            "initial_velocity_sigma_m_s",
            self.initial_velocity_sigma_m_s,
            0.0,
            100.0,
            true,
        )?;
        c(
            "initial_attitude_sigma_rad",
            self.initial_attitude_sigma_rad,
            0.0,
            3.2,
            true,
        )?;
        c("horizon_ms", self.horizon_ms, 1.0, 2000.0, false)?;
        c(
            "innovation_gate_sigma",
            self.innovation_gate_sigma,
            0.0,
            1000.0,
            true,
        )
    }
}

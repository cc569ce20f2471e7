//! `[estimator]`'s filter table: the IMU noise the filter assumes (its datasheet), the
//! initial uncertainty, how far back a fix may be fused, and the innovation gate.

use sensors::{FixConfig, ImuConfig};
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
    /// The filter for an IMU `imu` and a fix `fix`: the IMU's own noise (its datasheet, the
    /// Kalman filter's optimal process noise for it); the start known to the fix's σ (at least
    /// 1 cm), at rest to 0.1 m/s and level to 0.05 rad (a vehicle on its pad); a history of the
    /// fix's latency plus 100 ms; PX4 EKF2's 5 σ innovation gate (`EKF2_GPS_P_GATE`).
    pub fn for_sensors(imu: &ImuConfig, fix: &FixConfig) -> Self {
        Self {
            imu: *imu,
            initial_position_sigma_m: fix.position_sigma_m().max().max(0.01),
            initial_velocity_sigma_m_s: 0.1,
            initial_attitude_sigma_rad: 0.05,
            horizon_ms: (fix.latency_ms + 100.0).min(2000.0),
            innovation_gate_sigma: 5.0,
        }
    }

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

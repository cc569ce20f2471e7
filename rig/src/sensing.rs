//! `[sensing]` of a scenario: what the loops see instead of the truth. Each kinematic
//! quantity the plant publishes reaches the loops with a constant bias, seeded white noise
//! and a common delay; the recorder and the metrics keep the truth.
//!
//! ```toml
//! [sensing]
//! seed = 7
//! delay_ms = 4                           # a whole number of plant periods
//! position_noise_m = 0.01                # σ per axis
//! position_bias_m = [0.0, 0.0, 0.0]
//! velocity_noise_m_s = 0.02
//! velocity_bias_m_s = [0.0, 0.0, 0.0]
//! attitude_noise_rad = 0.002             # σ of a small rotation about each body axis
//! attitude_bias_rad = [0.0, 0.0, 0.0]    # a fixed small rotation (roll, pitch, yaw)
//! rate_noise_rad_s = 0.005
//! rate_bias_rad_s = [0.0, 0.0, 0.0]
//! ```

use serde::{Deserialize, Serialize};

use crate::check::{bad, finite_in};
use crate::error::ConfigError;

/// `[sensing]`
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SensingConfig {
    /// Seed of the noise (the same seed, the same noise).
    pub seed: u64,
    /// Delay of everything the loops see \[ms\], [0, 1000]; a whole number of plant periods.
    pub delay_ms: f64,
    /// Position noise σ per axis \[m\], [0, 10].
    pub position_noise_m: f64,
    /// Position bias \[m\], each in [-10, 10]; absent: none.
    #[serde(default)]
    pub position_bias_m: [f64; 3],
    /// Velocity noise σ per axis \[m/s\], [0, 10].
    pub velocity_noise_m_s: f64,
    /// Velocity bias \[m/s\], each in [-10, 10]; absent: none.
    #[serde(default)]
    pub velocity_bias_m_s: [f64; 3],
    /// Attitude noise: σ of a small rotation about each body axis \[rad\], [0, 0.5].
    pub attitude_noise_rad: f64,
    /// Attitude bias: a fixed small rotation (roll, pitch, yaw) \[rad\], each in [-0.5, 0.5]; absent: none.
    #[serde(default)]
    pub attitude_bias_rad: [f64; 3],
    /// Body-rate noise σ per axis \[rad/s\], [0, 10].
    pub rate_noise_rad_s: f64,
    /// Body-rate bias \[rad/s\], each in [-10, 10]; absent: none.
    #[serde(default)]
    pub rate_bias_rad_s: [f64; 3],
}

impl SensingConfig {
    /// Checks ranges; `plant_period_ns` for the delay's whole number of periods.
    pub fn validate(&self, plant_period_ns: u64) -> Result<(), ConfigError> {
        finite_in(
            "sensing.delay_ms",
            self.delay_ms,
            0.0,
            1000.0,
            "[0, 1000] ms",
        )?;
        let periods = self.delay_ms * 1e6 / plant_period_ns as f64;
        if (periods - periods.round()).abs() > 1e-6 {
            return Err(bad(
                "sensing.delay_ms",
                self.delay_ms,
                &format!(
                    "a whole number of plant periods ({} ms)",
                    plant_period_ns as f64 * 1e-6
                ),
            ));
        }
        for (key, v, hi) in [
            ("sensing.position_noise_m", self.position_noise_m, 10.0),
            ("sensing.velocity_noise_m_s", self.velocity_noise_m_s, 10.0),
            ("sensing.attitude_noise_rad", self.attitude_noise_rad, 0.5),
            ("sensing.rate_noise_rad_s", self.rate_noise_rad_s, 10.0),
        ] {
            finite_in(key, v, 0.0, hi, &format!("[0, {hi}]"))?;
        }
        for (key, b, hi) in [
            ("sensing.position_bias_m", self.position_bias_m, 10.0),
            ("sensing.velocity_bias_m_s", self.velocity_bias_m_s, 10.0),
            ("sensing.attitude_bias_rad", self.attitude_bias_rad, 0.5),
            ("sensing.rate_bias_rad_s", self.rate_bias_rad_s, 10.0),
        ] {
            for (i, v) in b.iter().enumerate() {
                finite_in(
                    &format!("{key}[{i}]"),
                    *v,
                    -hi,
                    hi,
                    &format!("[-{hi}, {hi}]"),
                )?;
            }
        }
        Ok(())
    }

    /// The delay in plant steps.
    pub fn delay_steps(&self, plant_period_ns: u64) -> usize {
        (self.delay_ms * 1e6 / plant_period_ns as f64).round() as usize
    }
}

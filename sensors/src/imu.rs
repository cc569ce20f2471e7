//! The IMU: accelerometer and gyro with the Kalibr noise model (the `imu.yaml` of Kalibr's
//! "IMU Noise Model" page): white noise of density σ_c and a bias that is a random walk of
//! density σ_bc, both given as continuous-time densities and discretised at the sample step
//! Δt, plus a constant turn-on bias drawn once:
//! ```text
//!   ω̃ = ω + b_g + σ_g / √Δt · n        b_g⁺ = b_g + σ_bg √Δt · n
//!   f̃ = Rᵀ (a − g) + b_a + σ_a / √Δt · n   b_a⁺ = b_a + σ_ba √Δt · n
//! ```
//! `f` is the specific force in the body frame (at rest, level: `(0, 0, +g)` in FLU).

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::Truth;
use crate::error::{Result, check};
use crate::noise::Gaussian;

/// `[sensors.imu]`: the Kalibr noise parameters of an IMU.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ImuConfig {
    /// Gyro white-noise density σ_g, rad/s/√Hz, [0, 1].
    pub gyro_noise_density_rad_s_sqrt_hz: f64,
    /// Gyro bias random walk σ_bg, rad/s²/√Hz, [0, 1].
    pub gyro_bias_random_walk_rad_s2_sqrt_hz: f64,
    /// σ of the gyro's turn-on bias per axis, rad/s, [0, 1].
    pub gyro_turn_on_bias_rad_s: f64,
    /// Accelerometer white-noise density σ_a, m/s²/√Hz, [0, 10].
    pub accel_noise_density_m_s2_sqrt_hz: f64,
    /// Accelerometer bias random walk σ_ba, m/s³/√Hz, [0, 10].
    pub accel_bias_random_walk_m_s3_sqrt_hz: f64,
    /// σ of the accelerometer's turn-on bias per axis, m/s², [0, 10].
    pub accel_turn_on_bias_m_s2: f64,
}

impl ImuConfig {
    /// PX4's simulated IMU (gazebo-classic `iris.sdf`, the RotorS IMU plugin's values;
    /// turn-on biases are that plugin's bias σ): gyro 1.8665e-4 rad/s/√Hz and 3.8785e-5
    /// rad/s²/√Hz, accelerometer 1.86e-3 m/s²/√Hz and 6.0e-3 m/s³/√Hz.
    pub const PX4_SITL: Self = Self {
        gyro_noise_density_rad_s_sqrt_hz: 1.8665e-4,
        gyro_bias_random_walk_rad_s2_sqrt_hz: 3.8785e-5,
        gyro_turn_on_bias_rad_s: 0.0087,
        accel_noise_density_m_s2_sqrt_hz: 1.86e-3,
        accel_bias_random_walk_m_s3_sqrt_hz: 6.0e-3,
        accel_turn_on_bias_m_s2: 0.196,
    };

    /// Checks ranges; errors name the key under `prefix` (e.g. `"sensors.imu"`).
    pub fn validate(&self, prefix: &str) -> Result<()> {
        for (key, v, hi) in [
            (
                "gyro_noise_density_rad_s_sqrt_hz",
                self.gyro_noise_density_rad_s_sqrt_hz,
                1.0,
            ),
            (
                "gyro_bias_random_walk_rad_s2_sqrt_hz",
                self.gyro_bias_random_walk_rad_s2_sqrt_hz,
                1.0,
            ),
            ("gyro_turn_on_bias_rad_s", self.gyro_turn_on_bias_rad_s, 1.0),
            (
                "accel_noise_density_m_s2_sqrt_hz",
                self.accel_noise_density_m_s2_sqrt_hz,
                10.0,
            ),
            (
                "accel_bias_random_walk_m_s3_sqrt_hz",
                self.accel_bias_random_walk_m_s3_sqrt_hz,
                10.0,
            ),
            (
                "accel_turn_on_bias_m_s2",
                self.accel_turn_on_bias_m_s2,
                10.0,
            ),
        ] {
            check(&format!("{prefix}.{key}"), v, 0.0, hi, false)?;
        }
        Ok(())
    }
}

/// One IMU sample, body FLU.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSample {
    /// Time of the sample, ns.
    pub time_ns: u64,
    /// Specific force `Rᵀ (a − g)`, m/s².
    pub accel_m_s2: Vector3<f64>,
    /// Angular rate, rad/s.
    pub gyro_rad_s: Vector3<f64>,
}

/// An IMU: its configuration, its biases now and its noise source.
#[derive(Debug, Clone)]
pub struct Imu {
    cfg: ImuConfig,
    gravity_m_s2: f64,
    gyro_bias_rad_s: Vector3<f64>,
    accel_bias_m_s2: Vector3<f64>,
    rng: Gaussian,
}

impl Imu {
    /// The IMU of `cfg` under gravity `gravity_m_s2`, its noise and turn-on biases drawn
    /// from `seed`.
    pub fn new(cfg: &ImuConfig, gravity_m_s2: f64, seed: u64) -> Self {
        let mut rng = Gaussian::new(seed);
        let gyro_bias_rad_s = rng.vector(Vector3::repeat(cfg.gyro_turn_on_bias_rad_s));
        let accel_bias_m_s2 = rng.vector(Vector3::repeat(cfg.accel_turn_on_bias_m_s2));
        Self {
            cfg: *cfg,
            gravity_m_s2,
            gyro_bias_rad_s,
            accel_bias_m_s2,
            rng,
        }
    }

    /// The gyro's bias now, rad/s (what an estimator should learn).
    pub fn gyro_bias_rad_s(&self) -> Vector3<f64> {
        self.gyro_bias_rad_s
    }

    /// The accelerometer's bias now, m/s².
    pub fn accel_bias_m_s2(&self) -> Vector3<f64> {
        self.accel_bias_m_s2
    }

    /// Sets both biases (a test's known bias, or a calibrated start).
    pub fn set_biases(&mut self, gyro_rad_s: Vector3<f64>, accel_m_s2: Vector3<f64>) {
        self.gyro_bias_rad_s = gyro_rad_s;
        self.accel_bias_m_s2 = accel_m_s2;
    }

    /// The sample of `truth`, `dt_s` (> 0) after the previous one: the biases walk over
    /// `dt_s` first, then the white noise of that step is added.
    pub fn sample(&mut self, truth: &Truth, dt_s: f64) -> ImuSample {
        let c = self.cfg;
        let sqrt_dt = dt_s.sqrt();
        self.gyro_bias_rad_s += self.rng.vector(Vector3::repeat(
            c.gyro_bias_random_walk_rad_s2_sqrt_hz * sqrt_dt,
        ));
        self.accel_bias_m_s2 += self.rng.vector(Vector3::repeat(
            c.accel_bias_random_walk_m_s3_sqrt_hz * sqrt_dt,
        ));
        let gyro_white = self.rng.vector(Vector3::repeat(
            c.gyro_noise_density_rad_s_sqrt_hz / sqrt_dt,
        ));
        let accel_white = self.rng.vector(Vector3::repeat(
            c.accel_noise_density_m_s2_sqrt_hz / sqrt_dt,
        ));
        let g = Vector3::new(0.0, 0.0, -self.gravity_m_s2);
        let specific = truth.attitude.inverse() * (truth.accel_m_s2 - g);
        ImuSample {
            time_ns: truth.time_ns,
            accel_m_s2: specific + self.accel_bias_m_s2 + accel_white,
            gyro_rad_s: truth.body_rates_rad_s + self.gyro_bias_rad_s + gyro_white,
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn at_rest(time_ns: u64) -> Truth {
        Truth {
            time_ns,
            position_m: Vector3::zeros(),
            velocity_m_s: Vector3::zeros(),
            accel_m_s2: Vector3::zeros(),
            attitude: UnitQuaternion::identity(),
            body_rates_rad_s: Vector3::zeros(),
        }
    }

    /// GIVEN the PX4 SITL IMU sampled at 1 kHz, at rest and level
    /// THEN the accelerometer reads +g up, the white noise has σ_c / √Δt, and after T the
    /// bias has walked by σ_b √T (over many axes and seeds).
    #[test]
    fn kalibr_discretisation() {
        let dt = 1e-3;
        let cfg = ImuConfig {
            gyro_turn_on_bias_rad_s: 0.0,
            accel_turn_on_bias_m_s2: 0.0,
            ..ImuConfig::PX4_SITL
        };
        let mut imu = Imu::new(&cfg, 9.8, 1);
        let n = 20_000;
        let (mut mean, mut sq) = (Vector3::zeros(), 0.0);
        for k in 0..n {
            let s = imu.sample(&at_rest(k * 1_000_000), dt);
            mean += s.accel_m_s2;
            let w = s.gyro_rad_s - imu.gyro_bias_rad_s();
            sq += w.norm_squared();
        }
        mean /= n as f64;
        assert!(
            (mean - Vector3::new(0.0, 0.0, 9.8)).norm() < 0.05,
            "{mean:?}"
        );
        let sd = (sq / (3 * n) as f64).sqrt();
        let want = cfg.gyro_noise_density_rad_s_sqrt_hz / dt.sqrt();
        assert!(
            (sd / want - 1.0).abs() < 0.02,
            "gyro white σ {sd} against {want}"
        );
        // the bias walk over T = 10 s, across 300 seeds × 3 axes
        let t_s: f64 = 10.0;
        let mut walk2 = 0.0;
        for seed in 0..300 {
            let mut imu = Imu::new(&cfg, 9.8, seed);
            for k in 0..(t_s / 0.01) as u64 {
                imu.sample(&at_rest(k * 10_000_000), 0.01);
            }
            walk2 += imu.gyro_bias_rad_s().norm_squared();
        }
        let walk = (walk2 / 900.0).sqrt();
        let want = cfg.gyro_bias_random_walk_rad_s2_sqrt_hz * t_s.sqrt();
        assert!(
            (walk / want - 1.0).abs() < 0.1,
            "walk {walk} against {want}"
        );
    }

    #[test]
    fn the_shipped_preset_validates_and_a_negative_density_is_named() {
        ImuConfig::PX4_SITL.validate("sensors.imu").unwrap();
        let bad = ImuConfig {
            accel_noise_density_m_s2_sqrt_hz: -1.0,
            ..ImuConfig::PX4_SITL
        };
        let e = bad.validate("sensors.imu").unwrap_err();
        assert_eq!(e.key, "sensors.imu.accel_noise_density_m_s2_sqrt_hz");
    }
}

//! The magnetometer: the Earth's field, fixed in the world by its strength, declination and
//! inclination, seen in the body frame with a constant (hard-iron) bias, a bias that walks
//! and white noise, the two last as continuous-time densities discretised at the sample step
//! Δt as the IMU's (`imu`):
//! ```text
//!   m̃ = Rᵀ m_w + b_0 + b + σ_m / √Δt · n        b⁺ = b + σ_bm √Δt · n
//! ```
//! PX4's SITL magnetometer (the gazebo plugin's defaults, "for use with ADIS16448 IMU"):
//! 0.4 mG/√Hz white and 6.4 µG/s/√Hz bias walk; its 600 s bias correlation time is left out
//! (the walk's stationary σ over it, 0.1 mG, is below the white noise of one sample). The
//! field is Zürich's, PX4's SITL home (WMM: 0.4796 G, declination 3.1°, inclination 63.4°).

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::Truth;
use crate::error::{Result, check};
use crate::noise::Gaussian;

/// `[…sensors.mag]`: the Earth's field and the magnetometer's noise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct MagConfig {
    /// Field strength, gauss, (0, 1].
    pub strength_gauss: f64,
    /// Declination, degrees east of north, [-180, 180].
    pub declination_deg: f64,
    /// Inclination, degrees below the horizon, [-90, 90].
    pub inclination_deg: f64,
    /// White-noise density σ_m, gauss/√Hz, [0, 1].
    pub noise_density_gauss_sqrt_hz: f64,
    /// Bias random walk σ_bm, gauss/s/√Hz, [0, 1].
    pub bias_random_walk_gauss_s_sqrt_hz: f64,
    /// Constant (hard-iron) bias, body FLU, gauss, each in [-5, 5].
    pub bias_gauss: [f64; 3],
}

impl MagConfig {
    /// PX4's SITL magnetometer at PX4's SITL home (module docs).
    pub const PX4_SITL: Self = Self {
        strength_gauss: 0.4796,
        declination_deg: 3.1,
        inclination_deg: 63.4,
        noise_density_gauss_sqrt_hz: 0.4e-3,
        bias_random_walk_gauss_s_sqrt_hz: 6.4e-6,
        bias_gauss: [0.0; 3],
    };

    /// Checks ranges; errors name the key under `prefix` (e.g. `"bridge.sensors.mag"`).
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let k = |s: &str| format!("{prefix}.{s}");
        check(&k("strength_gauss"), self.strength_gauss, 0.0, 1.0, true)?;
        let d = self.declination_deg;
        check(&k("declination_deg"), d, -180.0, 180.0, false)?;
        let i = self.inclination_deg;
        check(&k("inclination_deg"), i, -90.0, 90.0, false)?;
        let n = self.noise_density_gauss_sqrt_hz;
        check(&k("noise_density_gauss_sqrt_hz"), n, 0.0, 1.0, false)?;
        let w = self.bias_random_walk_gauss_s_sqrt_hz;
        check(&k("bias_random_walk_gauss_s_sqrt_hz"), w, 0.0, 1.0, false)?;
        for b in self.bias_gauss {
            check(&k("bias_gauss"), b, -5.0, 5.0, false)?;
        }
        Ok(())
    }

    /// The field in the world frame (ENU), gauss: horizontal part `F cos i` towards
    /// declination `d` east of north, vertical part `F sin i` down.
    pub fn field_world_gauss(&self) -> Vector3<f64> {
        let (d, i) = (
            self.declination_deg.to_radians(),
            self.inclination_deg.to_radians(),
        );
        let h = self.strength_gauss * i.cos();
        Vector3::new(h * d.sin(), h * d.cos(), -self.strength_gauss * i.sin())
    }
}

/// A calibration of the magnetometer `cfg`: the hard-iron bias it takes off the samples,
/// gauss, body FLU. `error_sigma_gauss` is what the calibration leaves, σ per axis (a sphere
/// fit's residual: ArduPilot accepts a fit whose RMS residual is below 16 mG, its
/// `COMPASS_CAL_FIT` default); the error is drawn from `seed`, once. Zero σ: the bias itself.
pub fn calibration(cfg: &MagConfig, error_sigma_gauss: f64, seed: u64) -> Vector3<f64> {
    Vector3::from(cfg.bias_gauss) + Gaussian::new(seed).vector(Vector3::repeat(error_sigma_gauss))
}

/// One magnetometer sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagSample {
    /// Time of the sample, ns.
    pub time_ns: u64,
    /// The field, body FLU, gauss.
    pub field_gauss: Vector3<f64>,
}

/// A magnetometer: the field, its walking bias and its noise source.
#[derive(Debug, Clone)]
pub struct Magnetometer {
    cfg: MagConfig,
    field_world_gauss: Vector3<f64>,
    bias_walk_gauss: Vector3<f64>,
    rng: Gaussian,
}

impl Magnetometer {
    /// The magnetometer of `cfg`, its noise drawn from `seed`.
    pub fn new(cfg: &MagConfig, seed: u64) -> Self {
        Self {
            cfg: *cfg,
            field_world_gauss: cfg.field_world_gauss(),
            bias_walk_gauss: Vector3::zeros(),
            rng: Gaussian::new(seed),
        }
    }

    /// The sample of `truth`, `dt_s` (> 0) after the previous one: the bias walks over
    /// `dt_s` first, then the white noise of that step is added.
    pub fn sample(&mut self, truth: &Truth, dt_s: f64) -> MagSample {
        let c = self.cfg;
        let sqrt_dt = dt_s.sqrt();
        self.bias_walk_gauss += self.rng.vector(Vector3::repeat(
            c.bias_random_walk_gauss_s_sqrt_hz * sqrt_dt,
        ));
        let white = self
            .rng
            .vector(Vector3::repeat(c.noise_density_gauss_sqrt_hz / sqrt_dt));
        MagSample {
            time_ns: truth.time_ns,
            field_gauss: truth.attitude.inverse() * self.field_world_gauss
                + Vector3::from(c.bias_gauss)
                + self.bias_walk_gauss
                + white,
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn yawed(yaw_rad: f64) -> Truth {
        Truth {
            time_ns: 0,
            position_m: Vector3::zeros(),
            velocity_m_s: Vector3::zeros(),
            accel_m_s2: Vector3::zeros(),
            attitude: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad),
            body_rates_rad_s: Vector3::zeros(),
        }
    }

    fn quiet() -> MagConfig {
        MagConfig {
            noise_density_gauss_sqrt_hz: 0.0,
            bias_random_walk_gauss_s_sqrt_hz: 0.0,
            ..MagConfig::PX4_SITL
        }
    }

    /// GIVEN the vehicle level with its nose (FLU x) to the north (yaw +90° from east)
    /// THEN it reads the field's north part ahead, its east part to the right (FLU −y) and
    /// its down part down, with the field's strength.
    #[test]
    fn nose_north_reads_north_east_down() {
        let c = quiet();
        let m = Magnetometer::new(&c, 1)
            .sample(&yawed(std::f64::consts::FRAC_PI_2), 0.01)
            .field_gauss;
        let (d, i) = (
            c.declination_deg.to_radians(),
            c.inclination_deg.to_radians(),
        );
        let h = c.strength_gauss * i.cos();
        let want = Vector3::new(h * d.cos(), -h * d.sin(), -c.strength_gauss * i.sin());
        assert!((m - want).norm() < 1e-12, "{m:?} against {want:?}");
        assert!((m.norm() - c.strength_gauss).abs() < 1e-12);
    }

    /// The white noise has σ_m / √Δt, the hard-iron bias adds, and the seed repeats.
    #[test]
    fn noise_bias_and_seed() {
        let c = MagConfig {
            bias_random_walk_gauss_s_sqrt_hz: 0.0,
            bias_gauss: [0.05, 0.0, 0.0],
            ..MagConfig::PX4_SITL
        };
        let dt = 0.01;
        let run = |seed| {
            let mut m = Magnetometer::new(&c, seed);
            (0..20_000)
                .map(|_| m.sample(&yawed(0.0), dt).field_gauss)
                .collect::<Vec<_>>()
        };
        let a = run(3);
        assert_eq!(a, run(3));
        assert_ne!(a, run(4));
        let clean = quiet().field_world_gauss() + Vector3::new(0.05, 0.0, 0.0);
        let n = a.len() as f64;
        let mean = a.iter().sum::<Vector3<f64>>() / n;
        assert!((mean - clean).norm() < 1e-4, "{mean:?}");
        let sd = (a.iter().map(|v| (v - mean).norm_squared()).sum::<f64>() / (3.0 * n)).sqrt();
        let want = c.noise_density_gauss_sqrt_hz / dt.sqrt();
        assert!((sd / want - 1.0).abs() < 0.03, "σ {sd} against {want}");
    }

    #[test]
    fn the_preset_validates_and_a_bad_inclination_is_named() {
        MagConfig::PX4_SITL.validate("sensors.mag").unwrap();
        let bad = MagConfig {
            inclination_deg: 91.0,
            ..MagConfig::PX4_SITL
        };
        assert_eq!(
            bad.validate("sensors.mag").unwrap_err().key,
            "sensors.mag.inclination_deg"
        );
    }
}

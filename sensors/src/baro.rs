//! The barometer: the static pressure of the ISA troposphere at the vehicle's altitude above
//! mean sea level, with a constant bias, a linear drift and white noise per sample, and the
//! pressure altitude and temperature that pressure implies. PX4's SITL barometer (the gazebo
//! plugin) draws 1 Pa RMS per sample and drifts 0 Pa/s by default.

use serde::{Deserialize, Serialize};

use crate::Truth;
use crate::error::{Result, check};
use crate::noise::Gaussian;

/// PX4's SITL home (Zürich) above mean sea level, m: the site of the estimator's barometer
/// and the bridge's default origin.
pub const PX4_SITL_HOME_ALTITUDE_M: f64 = 488.0;

/// ISA sea-level pressure, Pa.
pub const ISA_P0_PA: f64 = 101_325.0;
/// ISA sea-level temperature, K.
pub const ISA_T0_K: f64 = 288.15;
/// ISA troposphere lapse rate, K/m.
pub const ISA_LAPSE_K_M: f64 = 0.0065;
/// `g₀ M / (R L)` of the ISA troposphere.
const ISA_EXPONENT: f64 = 5.255_877;

/// ISA troposphere pressure at altitude `h_m` above mean sea level, Pa.
pub fn isa_pressure_pa(h_m: f64) -> f64 {
    ISA_P0_PA * (1.0 - ISA_LAPSE_K_M * h_m / ISA_T0_K).powf(ISA_EXPONENT)
}

/// The ISA altitude of pressure `p_pa` (the inverse of [`isa_pressure_pa`]), m.
pub fn isa_altitude_m(p_pa: f64) -> f64 {
    ISA_T0_K / ISA_LAPSE_K_M * (1.0 - (p_pa / ISA_P0_PA).powf(1.0 / ISA_EXPONENT))
}

/// ISA temperature at altitude `h_m`, K.
pub fn isa_temperature_k(h_m: f64) -> f64 {
    ISA_T0_K - ISA_LAPSE_K_M * h_m
}

/// `[…sensors.baro]`: the barometer's errors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BaroConfig {
    /// White noise σ per sample, Pa, [0, 1000].
    pub noise_pa: f64,
    /// Constant bias, Pa, [-10000, 10000].
    pub bias_pa: f64,
    /// Drift of the bias from the first sample on, Pa/s, [-100, 100].
    pub drift_pa_s: f64,
}

impl BaroConfig {
    /// PX4's SITL barometer (module docs).
    pub const PX4_SITL: Self = Self {
        noise_pa: 1.0,
        bias_pa: 0.0,
        drift_pa_s: 0.0,
    };

    /// Checks ranges; errors name the key under `prefix` (e.g. `"bridge.sensors.baro"`).
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let k = |s: &str| format!("{prefix}.{s}");
        check(&k("noise_pa"), self.noise_pa, 0.0, 1000.0, false)?;
        check(&k("bias_pa"), self.bias_pa, -1e4, 1e4, false)?;
        check(&k("drift_pa_s"), self.drift_pa_s, -100.0, 100.0, false)
    }
}

/// One barometer sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaroSample {
    /// Time of the sample, ns.
    pub time_ns: u64,
    /// Static pressure, Pa.
    pub pressure_pa: f64,
    /// The ISA altitude of that pressure, m above mean sea level.
    pub pressure_altitude_m: f64,
    /// Air temperature (ISA, at the true altitude), K.
    pub temperature_k: f64,
}

/// A barometer at a site: the altitude of the world origin, its errors and its noise source.
#[derive(Debug, Clone)]
pub struct Barometer {
    cfg: BaroConfig,
    origin_altitude_m: f64,
    first_ns: Option<u64>,
    rng: Gaussian,
}

impl Barometer {
    /// The barometer of `cfg` over a world whose origin is `origin_altitude_m` above mean sea
    /// level, its noise drawn from `seed`.
    pub fn new(cfg: &BaroConfig, origin_altitude_m: f64, seed: u64) -> Self {
        Self {
            cfg: *cfg,
            origin_altitude_m,
            first_ns: None,
            rng: Gaussian::new(seed),
        }
    }

    /// The sample of `truth` (times increasing).
    pub fn sample(&mut self, truth: &Truth) -> BaroSample {
        let c = self.cfg;
        let first = *self.first_ns.get_or_insert(truth.time_ns);
        let drift = c.drift_pa_s * truth.time_ns.saturating_sub(first) as f64 * 1e-9;
        let white = if c.noise_pa > 0.0 {
            c.noise_pa * self.rng.sample()
        } else {
            0.0
        };
        let h = self.origin_altitude_m + truth.position_m.z;
        let p = isa_pressure_pa(h) + c.bias_pa + drift + white;
        BaroSample {
            time_ns: truth.time_ns,
            pressure_pa: p,
            pressure_altitude_m: isa_altitude_m(p),
            temperature_k: isa_temperature_k(h),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    fn at(time_ns: u64, z_m: f64) -> Truth {
        Truth {
            time_ns,
            position_m: Vector3::new(0.0, 0.0, z_m),
            velocity_m_s: Vector3::zeros(),
            accel_m_s2: Vector3::zeros(),
            attitude: UnitQuaternion::identity(),
            body_rates_rad_s: Vector3::zeros(),
        }
    }

    #[test]
    fn isa_known_values() {
        assert!((isa_pressure_pa(0.0) - 101_325.0).abs() < 1e-9);
        // ISA table: 1000 m → 89 874.6 Pa.
        assert!((isa_pressure_pa(1000.0) - 89_874.6).abs() < 1.0);
        assert!((isa_altitude_m(isa_pressure_pa(488.0)) - 488.0).abs() < 1e-6);
        assert!((isa_temperature_k(1000.0) - 281.65).abs() < 1e-9);
    }

    /// Noiseless, the pressure altitude is the site's plus the height; the bias shifts the
    /// pressure and the drift grows with time from the first sample.
    #[test]
    fn altitude_bias_and_drift() {
        let quiet = BaroConfig {
            noise_pa: 0.0,
            ..BaroConfig::PX4_SITL
        };
        let b = Barometer::new(&quiet, 488.0, 1).sample(&at(5, 10.0));
        assert!((b.pressure_altitude_m - 498.0).abs() < 1e-6);
        assert!((b.temperature_k - isa_temperature_k(498.0)).abs() < 1e-12);
        let drifting = BaroConfig {
            bias_pa: 3.0,
            drift_pa_s: 0.5,
            ..quiet
        };
        let mut m = Barometer::new(&drifting, 488.0, 1);
        let p0 = isa_pressure_pa(488.0);
        assert!((m.sample(&at(1_000_000_000, 0.0)).pressure_pa - (p0 + 3.0)).abs() < 1e-9);
        let later = m.sample(&at(5_000_000_000, 0.0)).pressure_pa;
        assert!((later - (p0 + 3.0 + 2.0)).abs() < 1e-9, "{later}");
    }

    /// The white noise has the configured σ and the seed repeats it.
    #[test]
    fn noise_and_seed() {
        let run = |seed| {
            let mut m = Barometer::new(&BaroConfig::PX4_SITL, 488.0, seed);
            (0..20_000u64)
                .map(|k| m.sample(&at(k, 0.0)).pressure_pa)
                .collect::<Vec<_>>()
        };
        let a = run(5);
        assert_eq!(a, run(5));
        assert_ne!(a, run(6));
        let mean = a.iter().sum::<f64>() / a.len() as f64;
        let sd = (a.iter().map(|p| (p - mean).powi(2)).sum::<f64>() / a.len() as f64).sqrt();
        assert!((sd - 1.0).abs() < 0.03, "σ {sd}");
        BaroConfig::PX4_SITL.validate("sensors.baro").unwrap();
        let bad = BaroConfig {
            noise_pa: f64::NAN,
            ..BaroConfig::PX4_SITL
        };
        assert_eq!(
            bad.validate("sensors.baro").unwrap_err().key,
            "sensors.baro.noise_pa"
        );
    }
}

//! `[estimator]` of a scenario: whether the loops fly on the truth or on the estimate of an
//! error-state Kalman filter fed by the vehicle's sensors (the `estimator` process).
//!
//! ```toml
//! [estimator]
//! kind = "eskf"          # "truth" (as without the table) or "eskf"
//! seed = 7               # of the sensors' noise
//! fix = "mocap"          # the position fix's profile: "mocap" or "gnss"
//! baro = true            # the filter fuses the barometer (absent: true)
//! mag = true             # and the magnetometer (absent: true)
//! mag_calibration_error_gauss = 0.005  # what its calibration leaves of its bias, σ (absent: 0)
//!
//! [[estimator.outages]]  # a sensor's samples lost over a span of the run (absent: none)
//! sensor = "fix"         # "fix", "baro" or "mag"
//! from_s = 8.0           # simulated time, s
//! to_s = 14.0
//! ```
//!
//! The sensors are the `sensors` library's: the PX4 SITL IMU sampled on every plant step, the
//! position fix of the profile (`sensors::FixConfig::profile`, each number cited there), and
//! PX4 SITL's barometer at its 50 Hz, at PX4 SITL's home altitude, and its magnetometer in
//! Zürich's field at the barometer's instants; `[estimator.fix_override]` replaces the profile's numbers,
//! `[estimator.imu_override]` the IMU's, `[estimator.baro_override]` the barometer's and
//! `[estimator.mag_override]` the magnetometer's. The filter assumes the sensors' own
//! datasheet: its process noise is the IMU's, each fix and barometer sample is weighed by its
//! own σ, which is the Kalman filter's optimal tuning for those sensors, not a free gain. What
//! is left is stated by `estimator::EstimatorConfig::for_sensors`.

use sensors::{BaroConfig, FixConfig, FixProfile, ImuConfig, MagConfig};
use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// Which state the loops fly on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum EstimatorKind {
    /// The plant's truth (or `[sensing]`'s view of it): no estimator process.
    Truth,
    /// The error-state Kalman filter of the `estimator` crate, in its own process.
    Eskf,
}

/// `[estimator]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct EstimatorSection {
    /// Truth or the filter.
    pub kind: EstimatorKind,
    /// Seed of the sensors' noise (the same seed, the same measurements).
    pub seed: u64,
    /// The position fix's profile.
    pub fix: FixProfile,
    /// The fix's numbers in place of the profile's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fix_override: Option<FixConfig>,
    /// The IMU's numbers in place of PX4 SITL's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imu_override: Option<ImuConfig>,
    /// Whether the filter fuses the barometer, as PX4's EKF2 does by default
    /// (`EKF2_BARO_CTRL` = 1); absent: true. False: the IMU and the fix alone.
    #[serde(default = "fused")]
    pub baro: bool,
    /// The barometer's numbers in place of PX4 SITL's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub baro_override: Option<BaroConfig>,
    /// Whether the filter fuses the magnetometer (calibrated: its hard-iron bias removed, as
    /// PX4 applies its `CAL_MAG*` offsets), as PX4's EKF2 does by default (`EKF2_MAG_TYPE` =
    /// 0, automatic); absent: true.
    #[serde(default = "fused")]
    pub mag: bool,
    /// The magnetometer's numbers in place of PX4 SITL's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mag_override: Option<MagConfig>,
    /// What the magnetometer's calibration leaves of its hard-iron bias, σ per axis, gauss,
    /// [0, 1]; absent: 0 (the bias taken off exactly; PX4 SITL's magnetometer has none). The
    /// stage calibrates with an error of this σ drawn from the seed, and the filter starts its
    /// estimate of that error with it (as EKF2 estimates a body field bias; its
    /// `initial_mag_uncertainty` is 0.05 G). ArduPilot accepts a calibration whose fit
    /// leaves an RMS residual below 0.016 G (`COMPASS_CAL_FIT`).
    #[serde(default)]
    pub mag_calibration_error_gauss: f64,
    /// Spans of the run over which a sensor's samples are lost (`[[estimator.outages]]`: a
    /// GNSS receiver under a bridge, a barometer or magnetometer that stops reporting);
    /// absent: none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub outages: Vec<Outage>,
}

/// A sensor the estimator stage samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum AidingSensor {
    /// The position fix.
    Fix,
    /// The barometer.
    Baro,
    /// The magnetometer.
    Mag,
}

/// `[[estimator.outages]]`: the samples of `sensor` measured in `[from_s, to_s)` of simulated
/// time are lost. The sensor goes on measuring (its noise is the same as without the outage);
/// what it measured then never reaches the filter, which flies on the others meanwhile.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Outage {
    /// Whose samples are lost.
    pub sensor: AidingSensor,
    /// Start of the outage, simulated time \[s\], [0, 10⁶].
    pub from_s: f64,
    /// End of the outage (not included), simulated time \[s\], (`from_s`, 10⁶].
    pub to_s: f64,
}

impl Outage {
    /// Whether a sample of `sensor` measured at `t_ns` is lost to an outage of `outages`.
    pub fn loses(outages: &[Self], sensor: AidingSensor, t_ns: u64) -> bool {
        let t_s = t_ns as f64 * 1e-9;
        outages
            .iter()
            .any(|o| o.sensor == sensor && (o.from_s..o.to_s).contains(&t_s))
    }
}

/// The magnetometer's samples per second the filter fuses \[Hz\]: the barometer's, at its
/// instants. The sensor gives more (125 Hz on the bridge's `sim.mag_rate_hz`), but each sample
/// fused carries the output predictor over the delayed horizon's buffer again, and fused with
/// the barometer's one carry serves both: at 125 Hz the estimator's p99 per gnss sample was
/// 14.7–16.5 µs, at 50 Hz 8.2–8.6 µs (`rig bench estimator`, rounds at the same speed).
pub const MAG_RATE_HZ: u32 = BARO_RATE_HZ;

/// The barometer's samples per second \[Hz\]: PX4 SITL's (its simulator's barometer, and the
/// bridge's `sim.baro_rate_hz`).
pub const BARO_RATE_HZ: u32 = 50;

fn fused() -> bool {
    true
}

impl EstimatorSection {
    /// The filter runs (not the truth).
    pub fn runs(section: Option<&Self>) -> bool {
        section.is_some_and(|e| e.kind == EstimatorKind::Eskf)
    }

    /// The position fix flown.
    pub fn fix_config(&self) -> FixConfig {
        self.fix_override
            .unwrap_or_else(|| FixConfig::profile(self.fix))
    }

    /// The IMU flown.
    pub fn imu_config(&self) -> ImuConfig {
        self.imu_override.unwrap_or(ImuConfig::PX4_SITL)
    }

    /// The barometer the filter fuses, if it does.
    pub fn baro_config(&self) -> Option<BaroConfig> {
        self.baro
            .then(|| self.baro_override.unwrap_or(BaroConfig::PX4_SITL))
    }

    /// The magnetometer the filter fuses, if it does.
    pub fn mag_config(&self) -> Option<MagConfig> {
        self.mag
            .then(|| self.mag_override.unwrap_or(MagConfig::PX4_SITL))
    }

    /// Checks the sensors' numbers.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.fix_config().validate("estimator.fix_override")?;
        if let Some(b) = &self.baro_override {
            b.validate("estimator.baro_override")?;
        }
        if let Some(m) = &self.mag_override {
            m.validate("estimator.mag_override")?;
        }
        sensors::check(
            "estimator.mag_calibration_error_gauss",
            self.mag_calibration_error_gauss,
            0.0,
            1.0,
            false,
        )?;
        for (i, o) in self.outages.iter().enumerate() {
            let key = |k: &str| format!("estimator.outages[{i}].{k}");
            sensors::check(&key("from_s"), o.from_s, 0.0, 1e6, false)?;
            sensors::check(&key("to_s"), o.to_s, 0.0, 1e6, false)?;
            if o.to_s <= o.from_s {
                return Err(ConfigError::new(
                    &key("to_s"),
                    o.to_s,
                    &format!("after from_s ({})", o.from_s),
                ));
            }
        }
        Ok(self.imu_config().validate("estimator.imu_override")?)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn section(extra: &str) -> EstimatorSection {
        toml::from_str(&format!(
            "kind = \"eskf\"\nseed = 1\nfix = \"gnss\"\n{extra}"
        ))
        .unwrap()
    }

    /// The magnetometer's calibration is exact unless stated; a stated error is checked, and
    /// a negative or non-finite one is refused naming its key.
    #[test]
    fn the_magnetometer_calibration_error_is_exact_by_default_and_checked() {
        let exact = section("");
        assert_eq!(exact.mag_calibration_error_gauss, 0.0);
        exact.validate().unwrap();
        section("mag_calibration_error_gauss = 0.01")
            .validate()
            .unwrap();
        for bad in ["-0.01", "nan", "2.0"] {
            let e = section(&format!("mag_calibration_error_gauss = {bad}"))
                .validate()
                .unwrap_err();
            assert_eq!(e.key, "estimator.mag_calibration_error_gauss", "{bad}");
        }
    }

    /// An outage loses the samples of its sensor measured in `[from_s, to_s)`, and one that
    /// ends before it starts, or at a time that is not a number, is refused naming its key.
    #[test]
    fn an_outage_loses_its_sensor_s_samples_in_its_span_and_is_checked() {
        let s = section(
            "[[outages]]\nsensor = \"fix\"\nfrom_s = 8.0\nto_s = 14.0\n\
             [[outages]]\nsensor = \"baro\"\nfrom_s = 1.0\nto_s = 2.0\n",
        );
        s.validate().unwrap();
        let lost = |sensor, t_s: f64| Outage::loses(&s.outages, sensor, (t_s * 1e9) as u64);
        assert!(!lost(AidingSensor::Fix, 7.999));
        assert!(lost(AidingSensor::Fix, 8.0));
        assert!(lost(AidingSensor::Fix, 13.999));
        assert!(!lost(AidingSensor::Fix, 14.0));
        assert!(!lost(AidingSensor::Mag, 10.0));
        assert!(lost(AidingSensor::Baro, 1.5) && !lost(AidingSensor::Fix, 1.5));
        for (span, key) in [
            ("from_s = 8.0\nto_s = 8.0", "to_s"),
            ("from_s = 8.0\nto_s = 7.0", "to_s"),
            ("from_s = nan\nto_s = 7.0", "from_s"),
            ("from_s = -1.0\nto_s = 7.0", "from_s"),
        ] {
            let e = section(&format!("[[outages]]\nsensor = \"mag\"\n{span}\n"))
                .validate()
                .unwrap_err();
            assert_eq!(e.key, format!("estimator.outages[0].{key}"), "{span}");
        }
    }
}

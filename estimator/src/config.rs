//! `[estimator]`'s filter table: the IMU noise the filter assumes (its datasheet), the
//! initial uncertainty, how far back a fix may be fused (the delayed horizon), the innovation
//! gate, and the barometer and magnetometer it fuses, if any.

use nalgebra::Vector3;
use sensors::baro::{isa_altitude_m, isa_pressure_pa};
use sensors::{BaroConfig, FixConfig, ImuConfig, MagConfig};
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
    /// [0, 2000]: the filter's delayed horizon runs this far behind the newest IMU sample
    /// (each fix predicts the covariance from the horizon to its measurement time: the
    /// smaller the margin over the fix's latency, the less a fix costs).
    pub horizon_ms: f64,
    /// A fix whose innovation on any axis exceeds this many σ of its prediction is refused
    /// (PX4 EKF2's `EKF2_GPS_P_GATE` is 5), (0, 1000].
    pub innovation_gate_sigma: f64,
    /// Stationary σ of the fix's correlated error, m, `[horizontal, vertical]`, each in
    /// [0, 100]: the filter carries that error as a state, and weighs a fix by the rest of
    /// the σ it reports. Zero: the fix's error is taken as white.
    pub fix_correlated_sigma_m: [f64; 2],
    /// Correlation time of that error, s, (0, 100000].
    pub fix_correlation_time_s: f64,
    /// The barometer the filter fuses; absent: none.
    pub baro: Option<BaroFilter>,
    /// The magnetometer the filter fuses; absent: none.
    pub mag: Option<MagFilter>,
}

/// What the filter assumes of its magnetometer: the Earth's field at the site, known (as
/// EKF2 takes it from the World Magnetic Model at its position), and the sensor calibrated
/// (its hard-iron bias taken off, as PX4 applies its `CAL_MAG*` offsets before EKF2) up to
/// what the calibration leaves, a body bias the filter estimates (as EKF2's `mag_B`), so that
/// it measures `m̃ = Rᵀ m_w + b_m + n`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MagFilter {
    /// The field, world ENU, gauss.
    pub field_world_gauss: [f64; 3],
    /// σ of one sample per axis, gauss, (0, 1].
    pub noise_gauss: f64,
    /// Initial σ per axis of the bias the calibration left, gauss, [0, 1].
    pub bias_sigma_gauss: f64,
    /// Random walk of that bias, gauss/s/√Hz, [0, 1].
    pub bias_random_walk_gauss_s_sqrt_hz: f64,
}

impl MagFilter {
    /// The filter's view of the magnetometer `mag` sampled at `rate_hz` and calibrated to
    /// `calibration_error_gauss` (σ per axis): its field, its white noise per sample
    /// (`σ_m √f`), and its bias, the calibration's error to start with, walking as the
    /// sensor's does.
    pub fn for_sensor(mag: &MagConfig, rate_hz: f64, calibration_error_gauss: f64) -> Self {
        Self {
            field_world_gauss: mag.field_world_gauss().into(),
            noise_gauss: (mag.noise_density_gauss_sqrt_hz * rate_hz.sqrt()).max(1e-6),
            bias_sigma_gauss: calibration_error_gauss,
            bias_random_walk_gauss_s_sqrt_hz: mag.bias_random_walk_gauss_s_sqrt_hz,
        }
    }
}

/// What the filter assumes of its barometer. It measures the pressure altitude, which is the
/// height above the world's origin plus an offset: the origin's pressure altitude and the
/// sensor's bias, a state the filter learns from the first sample on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaroFilter {
    /// σ of one sample's pressure altitude, m, (0, 100].
    pub noise_m: f64,
    /// Random walk of the offset, m/√s, (0, 10].
    pub offset_random_walk_m_sqrt_s: f64,
}

/// The horizon over which the barometer's drift is allowed for, s: its offset walks at a
/// density `d √T` that reaches, at 1 σ, the drift `d` has moved it after `T`.
pub const BARO_DRIFT_HORIZON_S: f64 = 60.0;

/// The offset's least random walk, m/√s: 4.5 mm at 1 σ over a 20 s flight, so that a filter
/// fed a barometer that does not drift still takes a sample's news of its offset.
pub const BARO_MIN_WALK_M_SQRT_S: f64 = 1e-3;

impl BaroFilter {
    /// The filter's view of the barometer `baro` at a site `site_altitude_m` above mean sea
    /// level: its pressure noise as altitude there, and an offset walk that allows for its
    /// drift over [`BARO_DRIFT_HORIZON_S`] (at least [`BARO_MIN_WALK_M_SQRT_S`]).
    pub fn for_sensor(baro: &BaroConfig, site_altitude_m: f64) -> Self {
        let p0 = isa_pressure_pa(site_altitude_m);
        // metres per pascal at the site (the ISA's dh/dp, by a one-pascal difference)
        let m_per_pa = isa_altitude_m(p0 - 1.0) - site_altitude_m;
        Self {
            noise_m: (baro.noise_pa * m_per_pa).max(1e-4),
            offset_random_walk_m_sqrt_s: (baro.drift_pa_s.abs()
                * m_per_pa
                * BARO_DRIFT_HORIZON_S.sqrt())
            .max(BARO_MIN_WALK_M_SQRT_S),
        }
    }
}

impl EstimatorConfig {
    /// The filter for an IMU `imu` and a fix `fix`: the IMU's own noise (its datasheet, the
    /// Kalman filter's optimal process noise for it); the start known to 1 cm, at rest to
    /// 0.1 m/s and level to 0.05 rad (a vehicle on its pad); a delayed horizon of the fix's
    /// latency plus 1 ms (a fix released one 1 kHz sample late, as after a realtime cycle the
    /// timer skipped, is still fused at its time, for one more covariance prediction per
    /// fix); PX4 EKF2's 5 σ innovation gate (`EKF2_GPS_P_GATE`); the
    /// fix's correlated error as its datasheet gives it; the barometer and magnetometer,
    /// where they are fused, as [`BaroFilter::for_sensor`] and [`MagFilter::for_sensor`] see
    /// them.
    ///
    /// The start is the pad the scenario's `[initial]` puts the vehicle on, known to 1 cm:
    /// the frame the reference is flown in is laid out from it, as PX4 lays out its local
    /// frame where its estimator starts. A receiver's error at the start is then the filter's
    /// to learn (its correlated-error state), not an offset of the whole flight.
    pub fn for_sensors(
        imu: &ImuConfig,
        fix: &FixConfig,
        baro: Option<BaroFilter>,
        mag: Option<MagFilter>,
    ) -> Self {
        Self {
            imu: *imu,
            initial_position_sigma_m: 0.01,
            initial_velocity_sigma_m_s: 0.1,
            initial_attitude_sigma_rad: 0.05,
            horizon_ms: (fix.latency_ms + 1.0).min(2000.0),
            innovation_gate_sigma: 5.0,
            fix_correlated_sigma_m: fix.correlated_noise_m,
            fix_correlation_time_s: fix.correlation_time_s,
            baro,
            mag,
        }
    }

    /// [`Self::fix_correlated_sigma_m`] per world axis.
    pub fn fix_correlated_sigma_m(&self) -> Vector3<f64> {
        let [h, v] = self.fix_correlated_sigma_m;
        Vector3::new(h, h, v)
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
        c("horizon_ms", self.horizon_ms, 0.0, 2000.0, false)?;
        c(
            "innovation_gate_sigma",
            self.innovation_gate_sigma,
            0.0,
            1000.0,
            true,
        )?;
        for v in self.fix_correlated_sigma_m {
            c("fix_correlated_sigma_m", v, 0.0, 100.0, false)?;
        }
        c(
            "fix_correlation_time_s",
            self.fix_correlation_time_s,
            0.0,
            1e5,
            true,
        )?;
        if let Some(b) = &self.baro {
            c("baro.noise_m", b.noise_m, 0.0, 100.0, true)?;
            c(
                "baro.offset_random_walk_m_sqrt_s",
                b.offset_random_walk_m_sqrt_s,
                0.0,
                10.0,
                true,
            )?;
        }
        if let Some(m) = &self.mag {
            c("mag.noise_gauss", m.noise_gauss, 0.0, 1.0, true)?;
            c("mag.bias_sigma_gauss", m.bias_sigma_gauss, 0.0, 1.0, false)?;
            c(
                "mag.bias_random_walk_gauss_s_sqrt_hz",
                m.bias_random_walk_gauss_s_sqrt_hz,
                0.0,
                1.0,
                false,
            )?;
            for v in m.field_world_gauss {
                c("mag.field_world_gauss", v, -1.0, 1.0, false)?;
            }
        }
        Ok(())
    }
}

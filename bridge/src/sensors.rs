//! Sensor models fed from the plant's truth: IMU (specific force incl. gravity, rates), a
//! fixed-field magnetometer, an ISA barometer and a GPS about a geodetic origin, each with a
//! constant bias and white Gaussian noise from one seeded Pcg64 (same seed, same samples).
//!
//! Pure: no clock, no I/O. Inputs are rig frames (world ENU z-up, body FLU); outputs are what
//! PX4 expects (body FRD, world NED, geodetic WGS84).

use nalgebra::{UnitQuaternion, Vector3};
use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;

use crate::config::{GeodeticOrigin, SensorConfig};
use crate::frames::{enu_to_ned, flu_to_frd, quat_from_wxyz, world_to_body};

/// Truth the sensors sample, in rig frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    /// Simulated time \[µs\].
    pub time_us: u64,
    /// Position, world ENU \[m\].
    pub position_m: [f64; 3],
    /// Velocity, world ENU \[m/s\].
    pub velocity_m_s: [f64; 3],
    /// Kinematic acceleration `dv/dt`, world ENU \[m/s²\] (gravity not included).
    pub accel_m_s2: [f64; 3],
    /// Attitude `[w,x,y,z]`, FLU → ENU.
    pub attitude_wxyz: [f64; 4],
    /// Body rates, FLU \[rad/s\].
    pub body_rates_rad_s: [f64; 3],
}

/// Accelerometer and gyro, body FRD.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSample {
    /// Specific force `R⊤ (a − g)` \[m/s²\] (at rest, level: `(0, 0, −g)`).
    pub accel_frd_m_s2: [f64; 3],
    /// Angular rate \[rad/s\].
    pub gyro_frd_rad_s: [f64; 3],
}

/// Magnetometer, body FRD \[gauss\].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagSample {
    /// Field in the body frame \[gauss\].
    pub field_frd_gauss: [f64; 3],
}

/// Barometer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaroSample {
    /// Static pressure \[hPa\].
    pub pressure_hpa: f64,
    /// Pressure altitude (ISA) of that pressure \[m\].
    pub pressure_alt_m: f64,
    /// Air temperature (ISA) \[°C\].
    pub temperature_c: f64,
}

/// GPS fix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GpsSample {
    /// Latitude \[deg\].
    pub lat_deg: f64,
    /// Longitude \[deg\].
    pub lon_deg: f64,
    /// Altitude above mean sea level \[m\].
    pub alt_m: f64,
    /// Velocity, NED \[m/s\].
    pub vel_ned_m_s: [f64; 3],
}

/// ISA sea-level pressure \[Pa\].
pub const ISA_P0_PA: f64 = 101_325.0;
/// ISA sea-level temperature \[K\].
pub const ISA_T0_K: f64 = 288.15;
/// ISA troposphere lapse rate \[K/m\].
pub const ISA_LAPSE_K_M: f64 = 0.0065;
const ISA_EXPONENT: f64 = 5.255_877; // g0 M / (R L)

/// ISA troposphere pressure at altitude `h` AMSL \[Pa\].
pub fn isa_pressure_pa(h_m: f64) -> f64 {
    ISA_P0_PA * (1.0 - ISA_LAPSE_K_M * h_m / ISA_T0_K).powf(ISA_EXPONENT)
}

/// Inverse of [`isa_pressure_pa`] \[m\].
pub fn isa_altitude_m(p_pa: f64) -> f64 {
    ISA_T0_K / ISA_LAPSE_K_M * (1.0 - (p_pa / ISA_P0_PA).powf(1.0 / ISA_EXPONENT))
}

/// ISA temperature at altitude `h` \[K\].
pub fn isa_temperature_k(h_m: f64) -> f64 {
    ISA_T0_K - ISA_LAPSE_K_M * h_m
}

const WGS84_A: f64 = 6_378_137.0;
const WGS84_E2: f64 = 6.694_379_990_14e-3;

/// Local NED offset from `origin` \[m\] → latitude, longitude \[deg\], altitude AMSL \[m\]
/// (tangent-plane approximation with the WGS84 radii of curvature at the origin; error below
/// 1 cm within 1 km).
pub fn ned_to_geodetic(origin: &GeodeticOrigin, ned_m: [f64; 3]) -> (f64, f64, f64) {
    let (rn, re) = radii(origin);
    let lat0 = origin.lat_deg.to_radians();
    let lat = lat0 + ned_m[0] / rn;
    let lon = origin.lon_deg.to_radians() + ned_m[1] / (re * lat0.cos());
    (lat.to_degrees(), lon.to_degrees(), origin.alt_m - ned_m[2])
}

/// Inverse of [`ned_to_geodetic`].
pub fn geodetic_to_ned(
    origin: &GeodeticOrigin,
    lat_deg: f64,
    lon_deg: f64,
    alt_m: f64,
) -> [f64; 3] {
    let (rn, re) = radii(origin);
    let lat0 = origin.lat_deg.to_radians();
    [
        (lat_deg - origin.lat_deg).to_radians() * rn,
        (lon_deg - origin.lon_deg).to_radians() * re * lat0.cos(),
        origin.alt_m - alt_m,
    ]
}

/// Meridian and prime-vertical radii at the origin, plus its altitude \[m\].
fn radii(origin: &GeodeticOrigin) -> (f64, f64) {
    let s = origin.lat_deg.to_radians().sin();
    let w = 1.0 - WGS84_E2 * s * s;
    let rn = WGS84_A * (1.0 - WGS84_E2) / w.powf(1.5);
    let re = WGS84_A / w.sqrt();
    (rn + origin.alt_m, re + origin.alt_m)
}

/// The Earth's field in NED \[gauss\] from strength, declination and inclination.
pub fn field_ned(strength_gauss: f64, declination_deg: f64, inclination_deg: f64) -> [f64; 3] {
    let (d, i) = (declination_deg.to_radians(), inclination_deg.to_radians());
    let h = strength_gauss * i.cos();
    [h * d.cos(), h * d.sin(), strength_gauss * i.sin()]
}

/// All four sensors of the vehicle, sharing one seeded generator.
#[derive(Debug, Clone)]
pub struct SensorModel {
    cfg: SensorConfig,
    origin: GeodeticOrigin,
    gravity_m_s2: f64,
    mag_ned: [f64; 3],
    rng: Pcg64,
}

impl SensorModel {
    /// Models with the given noise/bias, origin and local gravity \[m/s²\].
    pub fn new(cfg: &SensorConfig, origin: &GeodeticOrigin, gravity_m_s2: f64) -> Self {
        Self {
            mag_ned: field_ned(
                cfg.mag_strength_gauss,
                cfg.mag_declination_deg,
                cfg.mag_inclination_deg,
            ),
            rng: Pcg64::seed_from_u64(cfg.seed),
            cfg: cfg.clone(),
            origin: origin.clone(),
            gravity_m_s2,
        }
    }

    /// The origin.
    pub fn origin(&self) -> &GeodeticOrigin {
        &self.origin
    }

    /// One standard normal sample.
    fn normal(&mut self) -> f64 {
        self.rng.sample(StandardNormal)
    }

    fn noisy3(&mut self, v: [f64; 3], sigma: f64, bias: [f64; 3]) -> [f64; 3] {
        let mut out = v;
        for (o, b) in out.iter_mut().zip(bias) {
            *o += b + if sigma > 0.0 {
                sigma * self.normal()
            } else {
                0.0
            };
        }
        out
    }

    fn attitude(t: &Truth) -> UnitQuaternion<f64> {
        quat_from_wxyz(t.attitude_wxyz).unwrap_or_else(UnitQuaternion::identity)
    }

    /// IMU: specific force `R⊤ (a − g)` and rates, in FRD, with bias and noise.
    pub fn imu(&mut self, t: &Truth) -> ImuSample {
        let q = Self::attitude(t);
        let f_world = [
            t.accel_m_s2[0],
            t.accel_m_s2[1],
            t.accel_m_s2[2] + self.gravity_m_s2,
        ];
        let f_frd = flu_to_frd(world_to_body(&q, f_world));
        let w_frd = flu_to_frd(t.body_rates_rad_s);
        let (c, a_bias, g_bias) = (
            self.cfg.clone(),
            self.cfg.accel_bias_m_s2,
            self.cfg.gyro_bias_rad_s,
        );
        ImuSample {
            accel_frd_m_s2: self.noisy3(f_frd, c.accel_noise_m_s2, a_bias),
            gyro_frd_rad_s: self.noisy3(w_frd, c.gyro_noise_rad_s, g_bias),
        }
    }

    /// Magnetometer: the fixed NED field rotated into FRD, with bias and noise.
    pub fn mag(&mut self, t: &Truth) -> MagSample {
        let q_px4 = crate::frames::attitude_rig_to_px4(&Self::attitude(t));
        let b = (q_px4.inverse() * Vector3::from(self.mag_ned)).into();
        let (s, bias) = (self.cfg.mag_noise_gauss, self.cfg.mag_bias_gauss);
        MagSample {
            field_frd_gauss: self.noisy3(b, s, bias),
        }
    }

    /// Barometer: ISA pressure at the altitude AMSL, with bias and noise; its pressure
    /// altitude and the ISA temperature.
    pub fn baro(&mut self, t: &Truth) -> BaroSample {
        let h = self.origin.alt_m + t.position_m[2];
        let mut p = isa_pressure_pa(h) + self.cfg.baro_bias_pa;
        if self.cfg.baro_noise_pa > 0.0 {
            p += self.cfg.baro_noise_pa * self.normal();
        }
        BaroSample {
            pressure_hpa: p / 100.0,
            pressure_alt_m: isa_altitude_m(p),
            temperature_c: isa_temperature_k(h) - 273.15,
        }
    }

    /// GPS: geodetic position and NED velocity, with noise.
    pub fn gps(&mut self, t: &Truth) -> GpsSample {
        let mut ned = enu_to_ned(t.position_m);
        let (h, v) = (
            self.cfg.gps_horizontal_noise_m,
            self.cfg.gps_vertical_noise_m,
        );
        for (i, sigma) in [h, h, v].into_iter().enumerate() {
            if sigma > 0.0 {
                ned[i] += sigma * self.normal();
            }
        }
        let vel = enu_to_ned(t.velocity_m_s);
        let vel = self.noisy3(vel, self.cfg.gps_velocity_noise_m_s, [0.0; 3]);
        let (lat_deg, lon_deg, alt_m) = ned_to_geodetic(&self.origin, ned);
        GpsSample {
            lat_deg,
            lon_deg,
            alt_m,
            vel_ned_m_s: vel,
        }
    }

    /// The sensor configuration.
    pub fn config(&self) -> &SensorConfig {
        &self.cfg
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quiet() -> SensorConfig {
        SensorConfig {
            accel_noise_m_s2: 0.0,
            gyro_noise_rad_s: 0.0,
            mag_noise_gauss: 0.0,
            baro_noise_pa: 0.0,
            gps_horizontal_noise_m: 0.0,
            gps_vertical_noise_m: 0.0,
            gps_velocity_noise_m_s: 0.0,
            ..SensorConfig::default()
        }
    }

    fn at_rest() -> Truth {
        Truth {
            time_us: 0,
            position_m: [0.0; 3],
            velocity_m_s: [0.0; 3],
            accel_m_s2: [0.0; 3],
            attitude_wxyz: [1.0, 0.0, 0.0, 0.0],
            body_rates_rad_s: [0.0; 3],
        }
    }

    #[test]
    fn level_at_rest_reads_minus_g_on_frd_z() {
        let mut m = SensorModel::new(&quiet(), &GeodeticOrigin::default(), 9.8);
        let s = m.imu(&at_rest());
        assert!(s.accel_frd_m_s2[0].abs() < 1e-12 && s.accel_frd_m_s2[1].abs() < 1e-12);
        assert!((s.accel_frd_m_s2[2] + 9.8).abs() < 1e-12);
    }

    #[test]
    fn free_fall_reads_zero() {
        let mut m = SensorModel::new(&quiet(), &GeodeticOrigin::default(), 9.8);
        let t = Truth {
            accel_m_s2: [0.0, 0.0, -9.8],
            ..at_rest()
        };
        let s = m.imu(&t);
        assert!(s.accel_frd_m_s2.iter().all(|a| a.abs() < 1e-12));
    }

    #[test]
    fn rolled_90_deg_gravity_on_frd_y() {
        // Rolled +90° about FLU x: the left axis (FLU +y) now points world up.
        let q = UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        let mut m = SensorModel::new(&quiet(), &GeodeticOrigin::default(), 9.8);
        let s = m.imu(&Truth {
            attitude_wxyz: crate::frames::quat_to_wxyz(&q),
            ..at_rest()
        });
        // Body FLU +y points world up: the specific force (0,0,g) is body FLU +y = FRD −y.
        assert!(
            (s.accel_frd_m_s2[1] + 9.8).abs() < 1e-9,
            "{:?}",
            s.accel_frd_m_s2
        );
    }

    #[test]
    fn gyro_maps_flu_to_frd() {
        let mut m = SensorModel::new(&quiet(), &GeodeticOrigin::default(), 9.8);
        let s = m.imu(&Truth {
            body_rates_rad_s: [0.1, 0.2, 0.3],
            ..at_rest()
        });
        assert_eq!(s.gyro_frd_rad_s, [0.1, -0.2, -0.3]);
    }

    #[test]
    fn mag_nose_north_level_reads_the_ned_field() {
        let c = quiet();
        let mut m = SensorModel::new(&c, &GeodeticOrigin::default(), 9.8);
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let s = m.mag(&Truth {
            attitude_wxyz: crate::frames::quat_to_wxyz(&q),
            ..at_rest()
        });
        let f = field_ned(
            c.mag_strength_gauss,
            c.mag_declination_deg,
            c.mag_inclination_deg,
        );
        for (got, want) in s.field_frd_gauss.iter().zip(f) {
            assert!((got - want).abs() < 1e-12);
        }
        let n: f64 = s.field_frd_gauss.iter().map(|x| x * x).sum::<f64>().sqrt();
        assert!((n - c.mag_strength_gauss).abs() < 1e-12);
    }

    #[test]
    fn isa_known_values() {
        assert!((isa_pressure_pa(0.0) - 101_325.0).abs() < 1e-9);
        // ISA table: 1000 m → 89 874.6 Pa, 488 m → ~95 508 Pa.
        assert!((isa_pressure_pa(1000.0) - 89_874.6).abs() < 1.0);
        assert!((isa_altitude_m(isa_pressure_pa(488.0)) - 488.0).abs() < 1e-6);
        assert!((isa_temperature_k(1000.0) - 281.65).abs() < 1e-9);
    }

    #[test]
    fn baro_altitude_follows_height() {
        let mut m = SensorModel::new(&quiet(), &GeodeticOrigin::default(), 9.8);
        let b = m.baro(&Truth {
            position_m: [0.0, 0.0, 10.0],
            ..at_rest()
        });
        assert!((b.pressure_alt_m - 498.0).abs() < 1e-6);
        assert!(b.pressure_hpa > 900.0 && b.pressure_hpa < 1000.0);
    }

    #[test]
    fn gps_east_is_longitude_north_is_latitude() {
        let o = GeodeticOrigin::default();
        let mut m = SensorModel::new(&quiet(), &o, 9.8);
        // Rig x = east 100 m, y = north 50 m, z = up 3 m.
        let g = m.gps(&Truth {
            position_m: [100.0, 50.0, 3.0],
            velocity_m_s: [1.0, 2.0, 3.0],
            ..at_rest()
        });
        assert!(g.lon_deg > o.lon_deg && g.lat_deg > o.lat_deg);
        assert!((g.alt_m - (o.alt_m + 3.0)).abs() < 1e-9);
        assert_eq!(g.vel_ned_m_s, [2.0, 1.0, -3.0]);
        let ned = geodetic_to_ned(&o, g.lat_deg, g.lon_deg, g.alt_m);
        assert!(
            (ned[0] - 50.0).abs() < 1e-6
                && (ned[1] - 100.0).abs() < 1e-6
                && (ned[2] + 3.0).abs() < 1e-9
        );
        // 1 deg of latitude is about 111.2 km here.
        let (lat1, _, _) = ned_to_geodetic(&o, [111_200.0, 0.0, 0.0]);
        assert!((lat1 - o.lat_deg - 1.0).abs() < 2e-3);
    }

    #[test]
    fn noise_is_seeded_and_has_the_configured_sigma_and_bias() {
        let c = SensorConfig {
            seed: 42,
            accel_noise_m_s2: 0.5,
            accel_bias_m_s2: [0.2, 0.0, 0.0],
            ..SensorConfig::default()
        };
        let run = |c: &SensorConfig| {
            let mut m = SensorModel::new(c, &GeodeticOrigin::default(), 9.8);
            (0..20_000)
                .map(|_| m.imu(&at_rest()).accel_frd_m_s2[0])
                .collect::<Vec<_>>()
        };
        let a = run(&c);
        assert_eq!(a, run(&c), "same seed, same samples");
        let other = run(&SensorConfig {
            seed: 43,
            ..c.clone()
        });
        assert_ne!(a, other);
        let mean = a.iter().sum::<f64>() / a.len() as f64;
        let var = a.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / a.len() as f64;
        assert!((mean - 0.2).abs() < 0.02, "mean {mean}");
        assert!((var.sqrt() - 0.5).abs() < 0.02, "sigma {}", var.sqrt());
    }
}

//! The vehicle's sensors as PX4 reads them: the `sensors` library's IMU, magnetometer,
//! barometer and GNSS fix, sampled from the rig's truth and turned into PX4's frames and
//! units (body FRD, world NED, geodetic WGS84, hPa, °C). The models are the ones the
//! estimator process samples (`[bridge.sensors]` holds the same tables as `[estimator]`'s
//! overrides): this file only converts.
//!
//! Pure: no clock, no I/O.

use nalgebra::{UnitQuaternion, Vector3};
use sensors::{Barometer, Imu, Magnetometer, PositionFix, Stream};

use crate::config::{GeodeticOrigin, SensorConfig};
use crate::frames::{enu_to_ned, flu_to_frd, quat_from_wxyz};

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
    /// When the fix was measured \[µs\] (it arrives the fix's latency later).
    pub measured_us: u64,
    /// Latitude \[deg\].
    pub lat_deg: f64,
    /// Longitude \[deg\].
    pub lon_deg: f64,
    /// Altitude above mean sea level \[m\].
    pub alt_m: f64,
    /// Velocity, NED \[m/s\].
    pub vel_ned_m_s: [f64; 3],
    /// Horizontal accuracy (1σ) the receiver reports \[m\].
    pub eph_m: f64,
    /// Vertical accuracy (1σ) the receiver reports \[m\].
    pub epv_m: f64,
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

impl Truth {
    /// The same instant as the sensor library takes it (an invalid quaternion reads as level).
    pub fn to_library(&self) -> sensors::Truth {
        sensors::Truth {
            time_ns: self.time_us.saturating_mul(1000),
            position_m: Vector3::from(self.position_m),
            velocity_m_s: Vector3::from(self.velocity_m_s),
            accel_m_s2: Vector3::from(self.accel_m_s2),
            attitude: quat_from_wxyz(self.attitude_wxyz).unwrap_or_else(UnitQuaternion::identity),
            body_rates_rad_s: Vector3::from(self.body_rates_rad_s),
        }
    }
}

/// The four sensors of the vehicle, each on its own noise stream of `[bridge.sensors] seed`.
#[derive(Debug, Clone)]
pub struct SensorModel {
    cfg: SensorConfig,
    origin: GeodeticOrigin,
    imu: Imu,
    mag: Magnetometer,
    baro: Barometer,
    gps: PositionFix,
}

impl SensorModel {
    /// The sensors of `cfg` at `origin`, under local gravity `gravity_m_s2`.
    pub fn new(cfg: &SensorConfig, origin: &GeodeticOrigin, gravity_m_s2: f64) -> Self {
        Self {
            imu: Imu::new(&cfg.imu, gravity_m_s2, Stream::Imu.seed(cfg.seed)),
            mag: Magnetometer::new(&cfg.mag, Stream::Mag.seed(cfg.seed)),
            baro: Barometer::new(&cfg.baro, origin.alt_m, Stream::Baro.seed(cfg.seed)),
            gps: PositionFix::new(&cfg.gps, Stream::Fix.seed(cfg.seed)),
            cfg: cfg.clone(),
            origin: origin.clone(),
        }
    }

    /// The origin.
    pub fn origin(&self) -> &GeodeticOrigin {
        &self.origin
    }

    /// The sensor configuration.
    pub fn config(&self) -> &SensorConfig {
        &self.cfg
    }

    /// IMU sample of `t`, `dt_s` after the previous one: specific force and rates in FRD.
    pub fn imu(&mut self, t: &Truth, dt_s: f64) -> ImuSample {
        let s = self.imu.sample(&t.to_library(), dt_s);
        ImuSample {
            accel_frd_m_s2: flu_to_frd(s.accel_m_s2.into()),
            gyro_frd_rad_s: flu_to_frd(s.gyro_rad_s.into()),
        }
    }

    /// Magnetometer sample of `t`, `dt_s` after the previous one, in FRD.
    pub fn mag(&mut self, t: &Truth, dt_s: f64) -> MagSample {
        let s = self.mag.sample(&t.to_library(), dt_s);
        MagSample {
            field_frd_gauss: flu_to_frd(s.field_gauss.into()),
        }
    }

    /// Barometer sample of `t`: pressure in hPa, its ISA altitude and the ISA temperature.
    pub fn baro(&mut self, t: &Truth) -> BaroSample {
        let s = self.baro.sample(&t.to_library());
        BaroSample {
            pressure_hpa: s.pressure_pa / 100.0,
            pressure_alt_m: s.pressure_altitude_m,
            temperature_c: s.temperature_k - 273.15,
        }
    }

    /// Feeds `t` to the GNSS receiver (call it at every rig step) and returns the fix that
    /// arrives now, if one does: geodetic position, NED velocity and the accuracy the fix
    /// reports. A fix without velocity reads as still (the configuration refuses one).
    pub fn gps(&mut self, t: &Truth) -> Option<GpsSample> {
        let f = self.gps.step(&t.to_library())?;
        let (lat_deg, lon_deg, alt_m) =
            ned_to_geodetic(&self.origin, enu_to_ned(f.position_m.into()));
        let vel = f.velocity.map_or(Vector3::zeros(), |(v, _)| v);
        Some(GpsSample {
            measured_us: f.measured_ns / 1000,
            lat_deg,
            lon_deg,
            alt_m,
            vel_ned_m_s: enu_to_ned(vel.into()),
            eph_m: f.position_sigma_m.x,
            epv_m: f.position_sigma_m.z,
        })
    }
}
#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use sensors::{BaroConfig, FixConfig, ImuConfig, MagConfig};

    fn quiet() -> SensorConfig {
        SensorConfig {
            imu: ImuConfig {
                gyro_noise_density_rad_s_sqrt_hz: 0.0,
                gyro_bias_random_walk_rad_s2_sqrt_hz: 0.0,
                gyro_turn_on_bias_rad_s: 0.0,
                accel_noise_density_m_s2_sqrt_hz: 0.0,
                accel_bias_random_walk_m_s3_sqrt_hz: 0.0,
                accel_turn_on_bias_m_s2: 0.0,
            },
            mag: MagConfig {
                noise_density_gauss_sqrt_hz: 0.0,
                bias_random_walk_gauss_s_sqrt_hz: 0.0,
                ..MagConfig::PX4_SITL
            },
            baro: BaroConfig {
                noise_pa: 0.0,
                ..BaroConfig::PX4_SITL
            },
            gps: FixConfig {
                rate_hz: 10.0,
                latency_ms: 0.0,
                white_noise_m: [0.0; 2],
                correlated_noise_m: [0.0; 2],
                correlation_time_s: 1.0,
                velocity_noise_m_s: Some(0.0),
                attitude_noise_rad: None,
            },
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

    fn model(c: &SensorConfig) -> SensorModel {
        SensorModel::new(c, &GeodeticOrigin::default(), 9.8)
    }

    #[test]
    fn level_at_rest_reads_minus_g_on_frd_z() {
        let s = model(&quiet()).imu(&at_rest(), 0.004);
        assert!(s.accel_frd_m_s2[0].abs() < 1e-12 && s.accel_frd_m_s2[1].abs() < 1e-12);
        assert!((s.accel_frd_m_s2[2] + 9.8).abs() < 1e-12);
    }

    #[test]
    fn free_fall_reads_zero() {
        let t = Truth {
            accel_m_s2: [0.0, 0.0, -9.8],
            ..at_rest()
        };
        let s = model(&quiet()).imu(&t, 0.004);
        assert!(s.accel_frd_m_s2.iter().all(|a| a.abs() < 1e-12));
    }

    #[test]
    fn rolled_90_deg_gravity_on_frd_y() {
        // Rolled +90° about FLU x: the left axis (FLU +y) now points world up.
        let q = UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        let s = model(&quiet()).imu(
            &Truth {
                attitude_wxyz: crate::frames::quat_to_wxyz(&q),
                ..at_rest()
            },
            0.004,
        );
        // Body FLU +y points world up: the specific force (0,0,g) is body FLU +y = FRD −y.
        assert!(
            (s.accel_frd_m_s2[1] + 9.8).abs() < 1e-9,
            "{:?}",
            s.accel_frd_m_s2
        );
    }

    #[test]
    fn gyro_maps_flu_to_frd() {
        let s = model(&quiet()).imu(
            &Truth {
                body_rates_rad_s: [0.1, 0.2, 0.3],
                ..at_rest()
            },
            0.004,
        );
        assert_eq!(s.gyro_frd_rad_s, [0.1, -0.2, -0.3]);
    }

    /// Nose north and level, the FRD magnetometer reads the NED field: north part ahead,
    /// east part to the right, down part down.
    #[test]
    fn mag_nose_north_level_reads_the_ned_field() {
        let c = quiet();
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let s = model(&c).mag(
            &Truth {
                attitude_wxyz: crate::frames::quat_to_wxyz(&q),
                ..at_rest()
            },
            0.01,
        );
        let f = enu_to_ned(c.mag.field_world_gauss().into());
        for (got, want) in s.field_frd_gauss.iter().zip(f) {
            assert!((got - want).abs() < 1e-12, "{s:?} against {f:?}");
        }
        assert!(
            f[0] > 0.0 && f[1] > 0.0 && f[2] > 0.0,
            "Zürich: north, east, down"
        );
    }

    #[test]
    fn baro_altitude_follows_height() {
        let b = model(&quiet()).baro(&Truth {
            position_m: [0.0, 0.0, 10.0],
            ..at_rest()
        });
        assert!((b.pressure_alt_m - 498.0).abs() < 1e-6);
        assert!(b.pressure_hpa > 900.0 && b.pressure_hpa < 1000.0);
    }

    #[test]
    fn gps_east_is_longitude_north_is_latitude() {
        let o = GeodeticOrigin::default();
        let mut m = model(&quiet());
        // Rig x = east 100 m, y = north 50 m, z = up 3 m.
        let g = m
            .gps(&Truth {
                position_m: [100.0, 50.0, 3.0],
                velocity_m_s: [1.0, 2.0, 3.0],
                ..at_rest()
            })
            .unwrap();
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

    /// The default receiver is the `gnss` profile: a fix every 200 ms, each arriving 100 ms
    /// after it was measured, reporting the profile's σ as its accuracy.
    #[test]
    fn the_default_gps_is_the_gnss_profile() {
        let mut m = model(&SensorConfig::default());
        let fixes: Vec<_> = (0..1000u64)
            .filter_map(|k| {
                m.gps(&Truth {
                    time_us: k * 1000,
                    ..at_rest()
                })
                .map(|g| (k * 1000, g))
            })
            .collect();
        assert_eq!(fixes.len(), 5, "measured at 0, 0.2, …, 0.8 s");
        for (arrived_us, g) in &fixes {
            assert_eq!(arrived_us - g.measured_us, 100_000);
        }
        let sigma = FixConfig::profile(sensors::FixProfile::Gnss).position_sigma_m();
        assert_eq!((fixes[0].1.eph_m, fixes[0].1.epv_m), (sigma.x, sigma.z));
    }

    /// The same seed gives the same samples; the IMU's white noise has its density's σ.
    #[test]
    fn noise_is_seeded_and_has_the_configured_sigma() {
        let c = SensorConfig {
            seed: 42,
            imu: ImuConfig {
                accel_turn_on_bias_m_s2: 0.0,
                accel_bias_random_walk_m_s3_sqrt_hz: 0.0,
                ..ImuConfig::PX4_SITL
            },
            ..SensorConfig::default()
        };
        let dt = 0.004;
        let run = |c: &SensorConfig| {
            let mut m = model(c);
            (0..20_000)
                .map(|_| m.imu(&at_rest(), dt).accel_frd_m_s2[0])
                .collect::<Vec<_>>()
        };
        let a = run(&c);
        assert_eq!(a, run(&c), "same seed, same samples");
        assert_ne!(
            a,
            run(&SensorConfig {
                seed: 43,
                ..c.clone()
            })
        );
        let mean = a.iter().sum::<f64>() / a.len() as f64;
        let sd = (a.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / a.len() as f64).sqrt();
        let want = c.imu.accel_noise_density_m_s2_sqrt_hz / dt.sqrt();
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((sd / want - 1.0).abs() < 0.03, "σ {sd} against {want}");
    }
}

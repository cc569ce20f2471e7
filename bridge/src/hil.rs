//! PX4's simulator messages, pure: HIL_SENSOR / HIL_GPS / HIL_STATE_QUATERNION from rig
//! truth and sensor samples, and HIL_ACTUATOR_CONTROLS into rig rotor speeds.
//!
//! Units and frames as PX4's `simulator_mavlink` reads them: HIL_SENSOR body FRD, accel =
//! specific force \[m/s²\], gyro \[rad/s\], mag \[gauss\], pressure \[hPa\], temperature \[°C\];
//! `fields_updated` groups are set whole (IMU 0x3F, mag 0x1C0, baro 0x1E00; all 0x1FFF).
//! HIL_GPS lat/lon \[degE7\], alt \[mm\] AMSL, eph/epv \[cm\], velocities \[cm/s\] NED, cog \[cdeg\],
//! fix_type 3. HIL_ACTUATOR_CONTROLS `controls[0..4]` are PX4 quad-X motors 1–4 in [0, 1],
//! mapped onto rig rotors by [`plant::mixer::PX4_TO_RIG`].

use mavlink::dialects::common::{
    HIL_ACTUATOR_CONTROLS_DATA, HIL_GPS_DATA, HIL_SENSOR_DATA, HIL_STATE_QUATERNION_DATA,
    HilSensorUpdatedFlags, MavMessage, MavModeFlag,
};
use plant::mixer::PX4_TO_RIG;

use crate::config::{ActuatorLaw, GeodeticOrigin};
use crate::frames::{enu_to_ned, flu_to_frd, quat_from_wxyz, quat_to_wxyz, world_to_body};
use crate::sensors::{BaroSample, GpsSample, ImuSample, MagSample, Truth, ned_to_geodetic};

/// `fields_updated` groups of HIL_SENSOR.
pub mod fields {
    /// xacc, yacc, zacc.
    pub const ACCEL: u32 = 0x007;
    /// xgyro, ygyro, zgyro.
    pub const GYRO: u32 = 0x038;
    /// xmag, ymag, zmag.
    pub const MAG: u32 = 0x1C0;
    /// abs_pressure, diff_pressure, pressure_alt, temperature.
    pub const BARO: u32 = 0x1E00;
    /// Every field.
    pub const ALL: u32 = 0x1FFF;
}

fn f(x: f64) -> f32 {
    x as f32
}

/// HIL_SENSOR at `time_us`. Fields not in `fields_updated` still carry the last sample.
pub fn hil_sensor(
    time_us: u64,
    imu: &ImuSample,
    mag: &MagSample,
    baro: &BaroSample,
    fields_updated: u32,
) -> MavMessage {
    let [ax, ay, az] = imu.accel_frd_m_s2;
    let [gx, gy, gz] = imu.gyro_frd_rad_s;
    let [mx, my, mz] = mag.field_frd_gauss;
    MavMessage::HIL_SENSOR(HIL_SENSOR_DATA {
        time_usec: time_us,
        xacc: f(ax),
        yacc: f(ay),
        zacc: f(az),
        xgyro: f(gx),
        ygyro: f(gy),
        zgyro: f(gz),
        xmag: f(mx),
        ymag: f(my),
        zmag: f(mz),
        abs_pressure: f(baro.pressure_hpa),
        diff_pressure: 0.0,
        pressure_alt: f(baro.pressure_alt_m),
        temperature: f(baro.temperature_c),
        fields_updated: HilSensorUpdatedFlags::from_bits_truncate(fields_updated),
        id: 0,
    })
}

/// HIL_GPS of a fix, stamped with the time it was measured: a 3D fix with `satellites` and the
/// fix's own accuracies.
pub fn hil_gps(gps: &GpsSample, satellites: u8) -> MavMessage {
    let [vn, ve, vd] = gps.vel_ned_m_s;
    let ground = vn.hypot(ve);
    let cog = if ground > 0.05 {
        (ve.atan2(vn).to_degrees().rem_euclid(360.0) * 100.0).round() as u16 % 36000
    } else {
        u16::MAX
    };
    let cm = |v: f64| (v * 100.0).round() as i16;
    MavMessage::HIL_GPS(HIL_GPS_DATA {
        time_usec: gps.measured_us,
        lat: (gps.lat_deg * 1e7).round() as i32,
        lon: (gps.lon_deg * 1e7).round() as i32,
        alt: (gps.alt_m * 1000.0).round() as i32,
        eph: (gps.eph_m * 100.0).round() as u16,
        epv: (gps.epv_m * 100.0).round() as u16,
        vel: (ground * 100.0).round() as u16,
        vn: cm(vn),
        ve: cm(ve),
        vd: cm(vd),
        cog,
        fix_type: 3,
        satellites_visible: satellites,
        id: 0,
        yaw: 0,
    })
}

/// HIL_STATE_QUATERNION (truth) at `time_us`: attitude FRD → NED, rates FRD, position
/// geodetic, velocity NED \[cm/s\], specific force FRD \[mG\].
pub fn hil_state_quaternion(
    time_us: u64,
    t: &Truth,
    origin: &GeodeticOrigin,
    gravity_m_s2: f64,
) -> MavMessage {
    let q_rig = quat_from_wxyz(t.attitude_wxyz).unwrap_or_else(nalgebra::UnitQuaternion::identity);
    let q = quat_to_wxyz(&crate::frames::attitude_rig_to_px4(&q_rig));
    let w = flu_to_frd(t.body_rates_rad_s);
    let (lat, lon, alt) = ned_to_geodetic(origin, enu_to_ned(t.position_m));
    let v = enu_to_ned(t.velocity_m_s);
    let fw = [
        t.accel_m_s2[0],
        t.accel_m_s2[1],
        t.accel_m_s2[2] + gravity_m_s2,
    ];
    let fb = flu_to_frd(world_to_body(&q_rig, fw));
    let mg = |a: f64| (a / 9.806_65 * 1000.0).round() as i16;
    let cm = |v: f64| (v * 100.0).round() as i16;
    let speed = (t.velocity_m_s.iter().map(|x| x * x).sum::<f64>()).sqrt();
    MavMessage::HIL_STATE_QUATERNION(HIL_STATE_QUATERNION_DATA {
        time_usec: time_us,
        attitude_quaternion: [f(q[0]), f(q[1]), f(q[2]), f(q[3])],
        rollspeed: f(w[0]),
        pitchspeed: f(w[1]),
        yawspeed: f(w[2]),
        lat: (lat * 1e7).round() as i32,
        lon: (lon * 1e7).round() as i32,
        alt: (alt * 1000.0).round() as i32,
        vx: cm(v[0]),
        vy: cm(v[1]),
        vz: cm(v[2]),
        ind_airspeed: (speed * 100.0).round() as u16,
        true_airspeed: (speed * 100.0).round() as u16,
        xacc: mg(fb[0]),
        yacc: mg(fb[1]),
        zacc: mg(fb[2]),
    })
}

/// Motor output `u ∈ [0, 1]` → rotor speed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActuatorMap {
    /// The law.
    pub law: ActuatorLaw,
    /// `ω(0)` \[rad/s\].
    pub min_rotor_speed_rad_s: f64,
    /// `ω(1)` \[rad/s\].
    pub max_rotor_speed_rad_s: f64,
}

impl ActuatorMap {
    /// `ω(u)` for `u` already in [0, 1].
    pub fn speed(&self, u: f64) -> f64 {
        let (lo, hi) = (self.min_rotor_speed_rad_s, self.max_rotor_speed_rad_s);
        match self.law {
            ActuatorLaw::Linear => lo + u * (hi - lo),
            ActuatorLaw::ThrustLinear => (lo * lo + u * (hi * hi - lo * lo)).sqrt(),
        }
    }

    /// Inverse of [`ActuatorMap::speed`], clamped to [0, 1] (tests and the offboard vehicle).
    pub fn output(&self, omega: f64) -> f64 {
        let (lo, hi) = (self.min_rotor_speed_rad_s, self.max_rotor_speed_rad_s);
        let u = match self.law {
            ActuatorLaw::Linear => (omega - lo) / (hi - lo),
            ActuatorLaw::ThrustLinear => (omega * omega - lo * lo) / (hi * hi - lo * lo),
        };
        u.clamp(0.0, 1.0)
    }
}

/// PX4's normalised collective thrust `t ∈ [0, 1]` ↔ collective thrust \[N\] through the
/// simulator's motor law: with every motor at output `u = t` (hover, no attitude demand) the
/// rotors turn at [`ActuatorMap::speed`]`(t)`, so `T(t) = 4 b ω(t)²`. The px4-inner mode sends
/// our outer loop's thrust to PX4 through its inverse.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CollectiveThrustMap {
    /// The simulator's motor output → rotor speed map.
    pub actuator: ActuatorMap,
    /// Rotor thrust coefficient `b` \[N s²\], thrust per rotor `b ω²`.
    pub thrust_coeff_n_s2: f64,
}

impl CollectiveThrustMap {
    /// `T(t) = 4 b ω(t)²` for `t` already in [0, 1].
    pub fn thrust_n(&self, t: f64) -> f64 {
        4.0 * self.thrust_coeff_n_s2 * self.actuator.speed(t).powi(2)
    }

    /// The inverse: thrust \[N\] → `t` clamped to [0, 1], and whether it was clamped. A
    /// non-finite thrust, a non-positive coefficient or an empty speed range gives `(0, true)`.
    pub fn normalised(&self, thrust_n: f64) -> (f64, bool) {
        let a = &self.actuator;
        let (lo, hi) = (a.min_rotor_speed_rad_s, a.max_rotor_speed_rad_s);
        if !thrust_n.is_finite() || self.thrust_coeff_n_s2 <= 0.0 || hi <= lo {
            return (0.0, true);
        }
        // ω² per rotor; below zero no speed gives it (clamped to t = 0 below).
        let omega_sq = thrust_n / (4.0 * self.thrust_coeff_n_s2);
        let t = match a.law {
            ActuatorLaw::Linear => (omega_sq.max(0.0).sqrt() - lo) / (hi - lo),
            ActuatorLaw::ThrustLinear => (omega_sq - lo * lo) / (hi * hi - lo * lo),
        };
        if !t.is_finite() {
            return (0.0, true);
        }
        let c = t.clamp(0.0, 1.0);
        (c, c != t)
    }
}

/// A decoded HIL_ACTUATOR_CONTROLS.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Actuators {
    /// PX4's time of the outputs \[µs\].
    pub time_us: u64,
    /// Rotor speeds, rig rotors 1–4 \[rad/s\].
    pub rotor_speed_rad_s: [f64; 4],
    /// PX4 reports itself armed (`mode` has MAV_MODE_FLAG_SAFETY_ARMED); disarmed outputs
    /// give `ω_min` on every rotor whatever the values.
    pub armed: bool,
    /// How many of the four motor values were outside [0, 1] and clamped.
    pub clamped: u32,
}

/// Why a HIL_ACTUATOR_CONTROLS was not used.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ActuatorReject {
    /// A motor value is NaN or infinite while armed.
    #[error("motor {motor} output is not finite")]
    NonFinite {
        /// PX4 motor number, 1–4.
        motor: usize,
    },
}

/// Decodes PX4's motor outputs into rig rotor speeds (values outside [0, 1] are clamped
/// and counted in [`Actuators::clamped`]; a non-finite value rejects the message).
pub fn decode_actuators(
    m: &HIL_ACTUATOR_CONTROLS_DATA,
    map: &ActuatorMap,
) -> Result<Actuators, ActuatorReject> {
    let armed = m.mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
    let mut out = [map.min_rotor_speed_rad_s; 4];
    let mut clamped = 0;
    if armed {
        for (j, &rig) in PX4_TO_RIG.iter().enumerate() {
            let u = f64::from(m.controls[j]);
            if !u.is_finite() {
                return Err(ActuatorReject::NonFinite { motor: j + 1 });
            }
            if !(0.0..=1.0).contains(&u) {
                clamped += 1;
            }
            out[rig] = map.speed(u.clamp(0.0, 1.0));
        }
    }
    Ok(Actuators {
        time_us: m.time_usec,
        rotor_speed_rad_s: out,
        armed,
        clamped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(law: ActuatorLaw) -> ActuatorMap {
        ActuatorMap {
            law,
            min_rotor_speed_rad_s: 100.0,
            max_rotor_speed_rad_s: 500.0,
        }
    }

    fn controls(u: [f32; 4], armed: bool) -> HIL_ACTUATOR_CONTROLS_DATA {
        let mut c = [0.0f32; 16];
        c[..4].copy_from_slice(&u);
        HIL_ACTUATOR_CONTROLS_DATA {
            time_usec: 7,
            flags: Default::default(),
            controls: c,
            mode: if armed {
                MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
            } else {
                MavModeFlag::empty()
            },
        }
    }

    #[test]
    fn laws_hit_their_end_points() {
        for law in [ActuatorLaw::Linear, ActuatorLaw::ThrustLinear] {
            let m = map(law);
            assert!((m.speed(0.0) - 100.0).abs() < 1e-12);
            assert!((m.speed(1.0) - 500.0).abs() < 1e-12);
            assert!((m.output(m.speed(0.37)) - 0.37).abs() < 1e-12);
        }
        // Thrust-linear: thrust ∝ ω² is affine in u.
        let m = map(ActuatorLaw::ThrustLinear);
        let t = |u: f64| m.speed(u).powi(2);
        assert!(((t(0.5) - t(0.0)) - (t(1.0) - t(0.5))).abs() < 1e-6);
    }

    #[test]
    fn px4_motor_order_maps_to_rig_rotors() {
        // PX4 motor 1 = front-right = rig rotor 4; 2 = rear-left = rig 2; 3 = front-left = rig 1;
        // 4 = rear-right = rig 3.
        let m = map(ActuatorLaw::Linear);
        let a = decode_actuators(&controls([0.25, 0.5, 0.75, 1.0], true), &m).unwrap();
        assert_eq!(
            a.rotor_speed_rad_s,
            [m.speed(0.75), m.speed(0.5), m.speed(1.0), m.speed(0.25)]
        );
        assert!(a.armed && a.clamped == 0 && a.time_us == 7);
    }

    #[test]
    fn bad_values_are_rejected_or_clamped() {
        let m = map(ActuatorLaw::Linear);
        assert_eq!(
            decode_actuators(&controls([0.5, f32::NAN, 0.5, 0.5], true), &m),
            Err(ActuatorReject::NonFinite { motor: 2 })
        );
        assert!(decode_actuators(&controls([f32::INFINITY, 0.5, 0.5, 0.5], true), &m).is_err());
        let a = decode_actuators(&controls([-0.5, 1.5, 0.5, 0.5], true), &m).unwrap();
        assert_eq!(a.clamped, 2);
        assert!(
            a.rotor_speed_rad_s
                .iter()
                .all(|w| (100.0..=500.0).contains(w))
        );
    }

    #[test]
    fn disarmed_is_idle_even_with_nan() {
        let m = map(ActuatorLaw::Linear);
        let a = decode_actuators(&controls([f32::NAN, 1.0, 1.0, 1.0], false), &m).unwrap();
        assert_eq!(a.rotor_speed_rad_s, [100.0; 4]);
        assert!(!a.armed);
    }

    #[test]
    fn gps_units() {
        let g = GpsSample {
            measured_us: 9,
            lat_deg: 47.0,
            lon_deg: 8.5,
            alt_m: 500.25,
            vel_ned_m_s: [0.0, 1.0, -0.5],
            eph_m: 0.3,
            epv_m: 0.4,
        };
        let MavMessage::HIL_GPS(d) = hil_gps(&g, 10) else {
            unreachable!()
        };
        assert_eq!(d.time_usec, 9);
        assert_eq!((d.lat, d.lon, d.alt), (470_000_000, 85_000_000, 500_250));
        assert_eq!((d.vn, d.ve, d.vd, d.vel), (0, 100, -50, 100));
        assert_eq!(d.cog, 9000);
        assert_eq!(d.fix_type, 3);
        assert_eq!(d.satellites_visible, 10);
        assert_eq!((d.eph, d.epv), (30, 40));
    }

    #[test]
    fn sensor_fields_are_set_as_given() {
        let imu = ImuSample {
            accel_frd_m_s2: [0.0, 0.0, -9.8],
            gyro_frd_rad_s: [0.0; 3],
        };
        let mag = MagSample {
            field_frd_gauss: [0.2, 0.0, 0.4],
        };
        let baro = BaroSample {
            pressure_hpa: 955.0,
            pressure_alt_m: 488.0,
            temperature_c: 12.0,
        };
        let MavMessage::HIL_SENSOR(d) = hil_sensor(1, &imu, &mag, &baro, fields::ALL) else {
            unreachable!()
        };
        assert_eq!(d.fields_updated.bits(), 0x1FFF);
        assert_eq!(
            fields::ACCEL | fields::GYRO | fields::MAG | fields::BARO,
            fields::ALL
        );
        assert_eq!(d.zacc, -9.8f32);
    }
}

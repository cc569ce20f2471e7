//! The simulator endpoint PX4 connects to: sends sensors and truth on schedule, reads motor
//! outputs, and follows PX4's lockstep protocol.
//!
//! Lockstep (PX4 `simulator_mavlink`): PX4's clock is HIL_SENSOR `time_usec`. Until the first
//! HIL_ACTUATOR_CONTROLS arrives the bridge paces sensors at most at real time (PX4 is
//! booting); from then on every HIL_SENSOR waits for one HIL_ACTUATOR_CONTROLS (strict
//! ping-pong), so PX4 runs exactly as fast as the rig. Between HIL_SENSOR ticks the last motor
//! outputs hold. Realtime: sensors go out on schedule and the newest outputs are used.

use std::time::{Duration, Instant};

use mavlink::dialects::common::MavMessage;

use crate::config::{BridgeConfig, LinkName, Transport};
use crate::error::Result;
use crate::hil::{self, ActuatorMap, Actuators, fields};
use crate::link::LinkStats;
use crate::sensors::{BaroSample, MagSample, SensorModel, Truth};
use crate::transport::MavConn;

/// Kinematic acceleration from successive velocities (the plant publishes no acceleration).
#[derive(Debug, Clone, Default)]
pub struct AccelEstimator {
    prev: Option<(u64, [f64; 3])>,
    last: [f64; 3],
}

impl AccelEstimator {
    /// Acceleration \[m/s²\] at time `t_ns` with velocity `v` (world frame): backward difference;
    /// the first call and repeated times give the previous value (0 at first).
    pub fn update(&mut self, t_ns: u64, v: [f64; 3]) -> [f64; 3] {
        if let Some((t0, v0)) = self.prev
            && t_ns > t0
        {
            let dt = (t_ns - t0) as f64 * 1e-9;
            self.last = [
                (v[0] - v0[0]) / dt,
                (v[1] - v0[1]) / dt,
                (v[2] - v0[2]) / dt,
            ];
        }
        self.prev = Some((t_ns, v));
        self.last
    }
}

/// What one [`SimLink::step`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// A HIL_SENSOR was sent at this step.
    pub sensor_sent: bool,
    /// Fresh motor outputs arrived at this step.
    pub fresh: bool,
    /// Lockstep: the answer did not arrive within the timeout.
    pub timed_out: bool,
}

/// Sensor schedule: a group is due when simulated time reaches its next tick.
#[derive(Debug, Clone)]
struct Schedule {
    period_us: u64,
    next_us: u64,
}

impl Schedule {
    fn new(rate_hz: u32) -> Self {
        Self {
            period_us: if rate_hz == 0 {
                u64::MAX
            } else {
                1_000_000 / u64::from(rate_hz)
            },
            next_us: 0,
        }
    }

    /// The step between two ticks \[s\] (what a sensor sampled on this grid integrates over).
    fn period_s(&self) -> f64 {
        self.period_us as f64 * 1e-6
    }

    fn due(&mut self, t_us: u64) -> bool {
        if self.period_us == u64::MAX || t_us < self.next_us {
            return false;
        }
        // Stay on the grid k·period even if a tick was skipped.
        self.next_us = (t_us / self.period_us + 1) * self.period_us;
        true
    }
}

/// The simulator link.
#[derive(Debug)]
pub struct SimLink {
    conn: MavConn,
    sensors: SensorModel,
    map: ActuatorMap,
    gravity_m_s2: f64,
    lockstep: bool,
    match_time: bool,
    timeout: Duration,
    imu: Schedule,
    mag: Schedule,
    baro: Schedule,
    state: Schedule,
    last_mag: MagSample,
    last_baro: BaroSample,
    first_actuator: bool,
    last: Option<Actuators>,
    pacing_start: Option<(Instant, u64)>,
    /// Lockstep round trips completed (HIL_SENSOR answered by HIL_ACTUATOR_CONTROLS).
    pub lockstep_steps: u64,
    /// Lockstep answers stamped before the sensor they follow (skipped, kept as latest).
    pub stale_answers: u64,
    /// HIL_ACTUATOR_CONTROLS received and used.
    pub actuator_msgs: u64,
    /// Of those, with PX4 armed.
    pub armed_msgs: u64,
    /// When the newest HIL_SENSOR was handed to the OS \[ns, CLOCK_MONOTONIC\] (0 before any).
    pub last_sensor_sent_ns: u64,
}

impl SimLink {
    /// Opens the configured simulator link (a TCP server: binds now, PX4 connects later).
    pub fn open(cfg: &BridgeConfig, gravity_m_s2: f64, map: ActuatorMap) -> Result<Self> {
        Self::with_transport(cfg, &cfg.sim_transport(), gravity_m_s2, map)
    }

    /// As [`SimLink::open`] on an explicit transport (tests bind port 0).
    pub fn with_transport(
        cfg: &BridgeConfig,
        transport: &Transport,
        gravity_m_s2: f64,
        map: ActuatorMap,
    ) -> Result<Self> {
        let conn = MavConn::open("sim", transport, cfg.sim.system_id, cfg.sim.component_id)?
            .with_signing(cfg.signing_for(LinkName::Sim));
        let s = &cfg.sim;
        Ok(Self {
            conn,
            sensors: SensorModel::new(&cfg.sensors, &cfg.origin, gravity_m_s2),
            map,
            gravity_m_s2,
            lockstep: s.lockstep,
            match_time: s.match_time,
            timeout: Duration::from_millis(s.actuator_timeout_ms),
            imu: Schedule::new(s.imu_rate_hz),
            mag: Schedule::new(s.mag_rate_hz),
            baro: Schedule::new(s.baro_rate_hz),
            state: Schedule::new(s.state_rate_hz),
            last_mag: MagSample {
                field_frd_gauss: [0.0; 3],
            },
            last_baro: BaroSample {
                pressure_hpa: 0.0,
                pressure_alt_m: 0.0,
                temperature_c: 0.0,
            },
            first_actuator: false,
            last: None,
            pacing_start: None,
            lockstep_steps: 0,
            stale_answers: 0,
            actuator_msgs: 0,
            armed_msgs: 0,
            last_sensor_sent_ns: 0,
        })
    }

    /// Local address of the TCP server.
    pub fn local_addr(&self) -> Option<std::net::SocketAddr> {
        self.conn.local_addr()
    }

    /// Waits for PX4 to connect.
    pub fn wait_connected(&mut self, timeout: Duration) -> bool {
        self.conn.wait_connected(timeout)
    }

    /// Link counters.
    pub fn stats(&self) -> &LinkStats {
        &self.conn.stats
    }

    /// The newest motor outputs.
    pub fn last_actuators(&self) -> Option<&Actuators> {
        self.last.as_ref()
    }

    /// The actuator map.
    pub fn actuator_map(&self) -> &ActuatorMap {
        &self.map
    }

    /// Sends what is due at `truth.time_us` (call it at every rig step): HIL_GPS when a fix
    /// arrives; on the IMU's ticks HIL_SENSOR (IMU always, mag/baro groups when due) and
    /// HIL_STATE_QUATERNION when due. Returns whether a HIL_SENSOR went out.
    pub fn send_sensors(&mut self, truth: &Truth) -> bool {
        let t = truth.time_us;
        if let Some(g) = self.sensors.gps(truth) {
            let satellites = self.sensors.config().gps_satellites;
            self.conn.send(&hil::hil_gps(&g, satellites));
        }
        if !self.imu.due(t) {
            return false;
        }
        let imu = self.sensors.imu(truth, self.imu.period_s());
        let mut flags = fields::ACCEL | fields::GYRO;
        if self.mag.due(t) {
            self.last_mag = self.sensors.mag(truth, self.mag.period_s());
            flags |= fields::MAG;
        }
        if self.baro.due(t) {
            self.last_baro = self.sensors.baro(truth);
            flags |= fields::BARO;
        }
        let sent = self.conn.send(&hil::hil_sensor(
            t,
            &imu,
            &self.last_mag,
            &self.last_baro,
            flags,
        ));
        if sent {
            self.last_sensor_sent_ns = rig::exec::now_ns();
        }
        if self.state.due(t) {
            let origin = self.sensors.origin().clone();
            self.conn.send(&hil::hil_state_quaternion(
                t,
                truth,
                &origin,
                self.gravity_m_s2,
            ));
        }
        sent
    }

    /// The next HIL_ACTUATOR_CONTROLS within `timeout` (other messages are skipped; invalid
    /// outputs are counted and skipped).
    pub fn recv_actuators(&mut self, timeout: Duration) -> Option<Actuators> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let r = self.conn.recv(left)?;
            if let MavMessage::HIL_ACTUATOR_CONTROLS(d) = &r.msg {
                match hil::decode_actuators(d, &self.map) {
                    Ok(a) => {
                        self.conn.stats.clamped_values += u64::from(a.clamped);
                        self.actuator_msgs += 1;
                        self.armed_msgs += u64::from(a.armed);
                        self.first_actuator = true;
                        self.last = Some(a);
                        return Some(a);
                    }
                    Err(e) => {
                        self.conn.stats.invalid_values += 1;
                        if self.conn.stats.invalid_values.is_power_of_two() {
                            eprintln!(
                                "bridge: sim: HIL_ACTUATOR_CONTROLS rejected ({e}); {} so far",
                                self.conn.stats.invalid_values
                            );
                        }
                    }
                }
            }
        }
    }

    /// One rig step at `truth.time_us`: sends what is due and collects motor outputs as the
    /// timing mode requires. The rotor speeds to apply are [`SimLink::rotor_speeds`].
    pub fn step(&mut self, truth: &Truth) -> StepOutcome {
        let sensor_sent = self.send_sensors(truth);
        let mut out = StepOutcome {
            sensor_sent,
            fresh: false,
            timed_out: false,
        };
        if sensor_sent && self.lockstep && self.first_actuator {
            // PX4 stamps its outputs with its lockstep clock, i.e. the newest HIL_SENSOR time:
            // an older stamp answers an earlier sensor (the boot transition) and is skipped.
            let deadline = Instant::now() + self.timeout;
            let mut answered = None;
            while answered.is_none() {
                let left = deadline.saturating_duration_since(Instant::now());
                match self.recv_actuators(left) {
                    Some(a) if !self.match_time || a.time_us >= truth.time_us => answered = Some(a),
                    Some(_) => self.stale_answers += 1,
                    None => break,
                }
            }
            match answered {
                Some(_) => {
                    self.lockstep_steps += 1;
                    out.fresh = true;
                    // a later loss of the link paces from its own start
                    self.pacing_start = None;
                }
                None => {
                    self.conn.stats.timeouts += 1;
                    out.timed_out = true;
                    if self.conn.stats.timeouts.is_power_of_two() {
                        eprintln!(
                            "bridge: sim: no HIL_ACTUATOR_CONTROLS within {} ms at t = {} us ({} timeouts)",
                            self.timeout.as_millis(),
                            truth.time_us,
                            self.conn.stats.timeouts
                        );
                    }
                }
            }
        } else if self.lockstep && (sensor_sent || !self.conn.connected()) {
            // PX4 not answering yet, or its link down (a board unplugged, waiting to be
            // reopened): pace sensor time at most at wall-clock speed, so that a board gone
            // for half a second is half a second of flight without it, as on a vehicle.
            let (t0, s0) = *self
                .pacing_start
                .get_or_insert((Instant::now(), truth.time_us));
            let due = t0 + Duration::from_micros(truth.time_us.saturating_sub(s0));
            let wait = due.saturating_duration_since(Instant::now());
            if self.recv_actuators(wait).is_some() {
                out.fresh = true;
            }
        } else {
            while self.recv_actuators(Duration::ZERO).is_some() {
                out.fresh = true;
            }
        }
        out
    }

    /// Rotor speeds to apply now (rig rotors 1–4): the newest outputs, or `ω_min` before any.
    pub fn rotor_speeds(&self) -> [f64; 4] {
        self.last
            .map(|a| a.rotor_speed_rad_s)
            .unwrap_or([self.map.min_rotor_speed_rad_s; 4])
    }

    /// Switches the lockstep protocol on or off (realtime runs never block on PX4).
    pub fn set_lockstep(&mut self, on: bool) {
        self.lockstep = on;
    }

    /// True once PX4 has answered at least once.
    pub fn px4_answering(&self) -> bool {
        self.first_actuator
    }

    /// True while PX4 is connected.
    pub fn connected(&self) -> bool {
        self.conn.connected()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_keeps_its_grid() {
        let mut s = Schedule::new(250);
        assert!(s.due(0));
        assert!(!s.due(2000));
        assert!(s.due(4000));
        assert!(s.due(13_000)); // late: next on the grid is 16 000
        assert!(!s.due(15_999));
        assert!(s.due(16_000));
    }

    #[test]
    fn accel_from_velocity() {
        let mut a = AccelEstimator::default();
        assert_eq!(a.update(0, [0.0; 3]), [0.0; 3]);
        let g = a.update(1_000_000, [0.0, 0.0, -0.0098]);
        assert!((g[2] + 9.8).abs() < 1e-9);
    }
}

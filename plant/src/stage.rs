//! The plant as the rig's clock ([`rig::stage::Source`]): builds the state message (the truth,
//! and what the loops sense under `[sensing]`), holds the motor command in force (with the
//! command-timeout failsafe) and integrates one step. The
//! executor in `rig` owns the timing, the waits and the ports.

use rig::config::Scenario;
use rig::msg::{MotorCommand, NO_SEQ, Sensed, VehicleState};
use rig::stage::{Counts, Source};
use rig::stats::CycleStats;

use crate::Plant;
use crate::sensing::Sensing;

/// The plant and the motor command in force.
#[derive(Debug)]
pub struct PlantStage {
    plant: Plant,
    /// Plant step \[ns\].
    dt_ns: u64,
    /// A command computed from a state older than this is stale \[ns of simulated time\].
    command_timeout_ns: u64,
    /// The rotor speed the failsafe cuts to \[rad/s\].
    min_rotor_speed_rad_s: f64,
    held: Held,
    applied: [f64; 4],
    applied_seq: u64,
    /// Steps clamped for a non-finite value.
    clamped: u64,
    /// What the loops see (`[sensing]`), if not the truth.
    sensing: Option<Sensing>,
}

/// The motor command in force.
#[derive(Debug)]
struct Held {
    command: [f64; 4],
    seq: u64,
    source_seq: u64,
    setpoint_seq: u64,
    /// Commands rejected for a non-finite rotor speed.
    rejected: u64,
}

impl PlantStage {
    /// The plant of `s`, holding the initial rotor speed until the first command arrives.
    pub fn new<O, I>(s: &Scenario<O, I>) -> crate::Result<Self> {
        let command = [s.initial.rotor_speed_rad_s; 4];
        Ok(Self {
            plant: crate::scenario::plant(s)?,
            dt_ns: s.rates.plant_period_ns(),
            command_timeout_ns: s.failsafe.command_timeout_ms * 1_000_000,
            min_rotor_speed_rad_s: s.vehicle.min_rotor_speed_rad_s,
            held: Held {
                command,
                seq: NO_SEQ,
                source_seq: 0,
                setpoint_seq: NO_SEQ,
                rejected: 0,
            },
            applied: command,
            applied_seq: NO_SEQ,
            clamped: 0,
            sensing: s
                .sensing
                .as_ref()
                .map(|c| Sensing::new(c, s.rates.plant_period_ns())),
        })
    }
}

impl Source for PlantStage {
    fn state(&mut self, sim_ns: u64) -> VehicleState {
        let st = self.plant.state();
        let q = st.attitude.quaternion();
        let mut flags = if self.plant.on_ground() {
            rig::msg::state_flags::ON_GROUND
        } else {
            0
        };
        let truth = Sensed {
            position_m: st.position_m.into(),
            velocity_m_s: st.velocity_m_s.into(),
            attitude_wxyz: [q.w, q.i, q.j, q.k],
            body_rates_rad_s: st.body_rates_rad_s.into(),
            ..Sensed::default()
        };
        let sensed = match &mut self.sensing {
            Some(model) => {
                flags |= rig::msg::state_flags::SENSED;
                model.sense(truth)
            }
            None => truth,
        };
        VehicleState {
            stamp: rig::msg::Stamp::unsourced(0, 0),
            sim_time_ns: sim_ns,
            position_m: st.position_m.into(),
            velocity_m_s: st.velocity_m_s.into(),
            attitude_wxyz: [q.w, q.i, q.j, q.k],
            body_rates_rad_s: st.body_rates_rad_s.into(),
            rotor_speed_rad_s: st.rotor_speed_rad_s,
            applied_command_rad_s: self.applied,
            applied_command_seq: self.applied_seq,
            wind_force_n: self.plant.wind_force_n(sim_ns as f64 * 1e-9).into(),
            sensed,
            flags,
            reserved: 0,
        }
    }

    /// Takes a received command and records its hop and state-to-actuation latency.
    fn take_command(&mut self, c: &MotorCommand, received_ns: u64, stats: &mut CycleStats) {
        let held = &mut self.held;
        stats
            .hop
            .record(received_ns.saturating_sub(c.stamp.publish_ns));
        stats
            .e2e
            .record(received_ns.saturating_sub(c.stamp.source_publish_ns));
        // The first command computed from a new setpoint closes the state → outer → inner →
        // plant path of that setpoint's source state.
        if c.setpoint_seq != NO_SEQ && c.setpoint_seq != held.setpoint_seq {
            stats
                .e2e_outer
                .record(received_ns.saturating_sub(c.setpoint_source_publish_ns));
            held.setpoint_seq = c.setpoint_seq;
        }
        // A command with a NaN or infinite speed is rejected: the one in force stays (and the
        // command-timeout failsafe takes over if no good one follows).
        if !c.rotor_speed_rad_s.iter().all(|w| w.is_finite()) {
            held.rejected += 1;
            return;
        }
        held.command = c.rotor_speed_rad_s;
        held.seq = c.stamp.seq;
        held.source_seq = c.stamp.source_seq;
    }

    fn step(&mut self, _k: u64, sim_ns: u64, stats: &mut CycleStats) {
        let held = &self.held;
        // Failsafe: hold the last command while it is fresh, then cut the motors.
        let source_ns = if held.seq == NO_SEQ {
            0
        } else {
            held.source_seq * self.dt_ns
        };
        let command = if sim_ns.saturating_sub(source_ns) > self.command_timeout_ns {
            stats.failsafe_cycles += 1;
            [self.min_rotor_speed_rad_s; 4]
        } else {
            held.command
        };
        let dt_s = self.dt_ns as f64 * 1e-9;
        let info = self.plant.step(&command, sim_ns as f64 * 1e-9, dt_s);
        self.clamped += u64::from(info.non_finite_entries > 0);
        self.applied = info.applied_command_rad_s;
        self.applied_seq = held.seq;
    }

    fn counts(&self) -> Counts {
        Counts {
            fallbacks: 0,
            non_finite: self.held.rejected + self.clamped,
        }
    }
}

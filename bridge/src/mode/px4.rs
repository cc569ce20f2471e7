//! Modes `px4-sim` and `px4-inner`: the bridge in the inner loop's place, PX4 computing the
//! motor commands through the simulator link. In `px4-inner` the bridge also streams our
//! outer loop's setpoints to PX4 as SET_ATTITUDE_TARGET (see the module doc of `main.rs` for
//! the order within one lockstep step). A [`Stage`]: the executor in `rig` owns the cycle.

use std::path::Path;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, bail};

use bridge::config::{BridgeConfig, BridgeMode};
use bridge::controller_id;
use bridge::offboard::{GcsLink, OutLatency, px4_sim_status};
use bridge::px4_inner::Px4Client;
use bridge::sensors::Truth;
use bridge::sim::{AccelEstimator, SimLink};
use rig::config::Mode;
use rig::ipc::names;
use rig::msg::{AttitudeSetpoint, CommandStatus, MotorCommand, NO_SEQ, ProcessKind, Stamp};
use rig::process::{Process, ProcessArgs};
use rig::stage::{Counts, Cycle, Executor, LoopPorts, Schedule, Stage};
use rig::stats::{CycleStats, NsHistogram};

use crate::{BridgeScenario, gcs_json, write_json};

/// The bridge in the inner loop's place.
struct Px4Stage {
    sim: SimLink,
    gcs: Option<GcsLink>,
    accel: AccelEstimator,
    fallbacks: u64,
    /// HIL_SENSOR output latency.
    latency: OutLatency,
    /// `controller` of the commands and the status (`PX4` or `PX4_INNER`).
    controller: u32,
    /// Mode `px4-inner`: where our outer loop's setpoints go.
    sink: Option<SetpointSink>,
    mode: BridgeMode,
}

/// Mode `px4-inner`: the offboard link to PX4 that our outer loop's setpoints go to.
struct SetpointSink {
    client: Px4Client,
    /// Setpoints that carried a NaN or infinite value (not streamed).
    non_finite: u64,
    /// Receive hop of the setpoints (outer loop → bridge).
    hop: NsHistogram,
}

impl Stage for Px4Stage {
    type Output = MotorCommand;

    fn variant(&self) -> u32 {
        self.controller
    }

    fn take_setpoint(&mut self, sp: &AttitudeSetpoint, received_ns: u64) {
        let Some(sink) = &mut self.sink else {
            return;
        };
        sink.hop
            .record(received_ns.saturating_sub(sp.stamp.publish_ns));
        let finite = [sp.thrust_n, sp.yaw_rate_rad_s]
            .iter()
            .chain(&sp.attitude_wxyz)
            .all(|v| v.is_finite());
        if finite {
            sink.client.set_setpoint(sp);
        } else {
            sink.non_finite += 1;
        }
    }

    fn step(&mut self, cycle: &Cycle, _stats: &mut CycleStats) -> Option<MotorCommand> {
        let (state, received_ns) = (&cycle.state, cycle.received_ns);
        let truth = Truth {
            time_us: state.sim_time_ns / 1000,
            position_m: state.position_m,
            velocity_m_s: state.velocity_m_s,
            accel_m_s2: self.accel.update(state.sim_time_ns, state.velocity_m_s),
            attitude_wxyz: state.attitude_wxyz,
            body_rates_rad_s: state.body_rates_rad_s,
        };
        // px4-inner: the attitude target goes out before this state's HIL_SENSOR.
        let mut setpoint_meta = (NO_SEQ, 0);
        if let Some(sink) = &mut self.sink {
            sink.client.update(state.sim_time_ns);
            if let Some(sp) = sink.client.newest() {
                setpoint_meta = (sp.stamp.seq, sp.stamp.source_publish_ns);
            }
        }
        let out = self.sim.step(&truth);
        if out.sensor_sent {
            let sent = self.sim.last_sensor_sent_ns;
            self.latency
                .state_to_send
                .record(sent.saturating_sub(state.stamp.publish_ns));
            self.latency
                .receive_to_send
                .record(sent.saturating_sub(received_ns));
        }
        if let Some(g) = &mut self.gcs {
            let armed = self.sim.last_actuators().is_some_and(|a| a.armed);
            g.update(state, received_ns, &px4_sim_status(armed));
        }
        self.fallbacks += u64::from(out.timed_out);
        let status = if out.timed_out {
            CommandStatus::NoAnswer
        } else if self.sim.px4_answering() {
            CommandStatus::Ok
        } else {
            CommandStatus::WaitingForPx4
        };

        Some(MotorCommand {
            stamp: Stamp::UNSEALED,
            rotor_speed_rad_s: self.sim.rotor_speeds(),
            wrench: [f64::NAN; 4],
            setpoint_seq: setpoint_meta.0,
            setpoint_source_publish_ns: setpoint_meta.1,
            controller: self.controller,
            status: status.code(),
            compute_ns: 0,
        })
    }

    fn counts(&self) -> Counts {
        let sink = self.sink.as_ref().map_or(0, |k| {
            k.non_finite + k.client.stats().invalid_values + k.client.counters.setpoints_rejected
        });
        Counts {
            fallbacks: self.fallbacks,
            non_finite: self.sim.stats().invalid_values + sink,
        }
    }

    /// Writes `link-stats.json`.
    fn stop(&mut self, run_dir: &Path) -> std::io::Result<()> {
        let s = &self.sim;
        let doc = serde_json::json!({
            "mode": self.mode.name(),
            "sim": {
                "link": s.stats(),
                "lockstep_steps": s.lockstep_steps,
                "stale_answers": s.stale_answers,
                "actuator_msgs": s.actuator_msgs,
                "armed_msgs": s.armed_msgs,
                "latency": self.latency.to_json(),
                "errors": s.stats().errors(),
            },
            "telemetry": gcs_json(self.gcs.as_ref()),
            "px4_offboard": self.sink.as_ref().map_or(serde_json::Value::Null, |i| {
                let c = &i.client;
                let hop = i.hop.percentiles();
                serde_json::json!({
                    "link": c.stats(),
                    "client": c.counters,
                    "non_finite_setpoints": i.non_finite,
                    "final_armed": c.armed(),
                    "final_offboard": c.offboard(),
                    "px4_alive": c.alive(),
                    "engaged_at_s": c.engaged_at_ns.map(|t| t as f64 * 1e-9),
                    "setpoint_hop_us": {"count": hop.count, "p50": hop.p50_ns as f64 / 1000.0, "p99": hop.p99_ns as f64 / 1000.0},
                    "errors": c.stats().errors(),
                })
            }),
        });
        write_json(run_dir, &doc)
    }
}

/// Modes `px4-sim` and `px4-inner`: checks, links, then the executor.
pub fn run(args: ProcessArgs, scenario: &BridgeScenario, cfg: &BridgeConfig) -> Result<ExitCode> {
    let px4_inner = cfg.mode == BridgeMode::Px4Inner;
    let controller = if px4_inner {
        controller_id::PX4_INNER
    } else {
        controller_id::PX4
    };
    let mode = args.mode;
    // In the inner loop's place (px4-sim, px4-inner): its core and priority.
    rig::process::place("bridge", ProcessKind::Bridge, scenario, mode)
        .context("placing the bridge")?;
    let v = &scenario.vehicle;
    // checked by `BridgeConfig::validate_in` before dispatch
    let map = cfg.actuator_map(v);
    let mut sim = SimLink::open(cfg, v.gravity_m_s2, map).context("opening the simulator link")?;
    sim.set_lockstep(mode == Mode::Lockstep && cfg.sim.lockstep);
    let proc = Process::connect(ProcessKind::Bridge, args).context("connecting to the rig")?;
    let ports = LoopPorts::inner(&proc, mode, names::STATE, px4_inner)?;
    eprintln!(
        "bridge: waiting for PX4 on {:?} (up to {} s)",
        cfg.sim_transport(),
        cfg.sim.connect_timeout_ms / 1000
    );
    if !sim.wait_connected(Duration::from_millis(cfg.sim.connect_timeout_ms)) {
        bail!(
            "PX4 did not connect to the simulator link within {} ms",
            cfg.sim.connect_timeout_ms
        );
    }
    let gcs = GcsLink::open(cfg).context("opening the telemetry link")?;
    let sink = if px4_inner {
        let client = Px4Client::open(
            cfg,
            cfg.thrust_map(v),
            scenario.failsafe.setpoint_timeout_ms * 1_000_000,
            scenario.rates.plant_period_ns(),
        )
        .context("opening the offboard link to PX4")?;
        eprintln!(
            "bridge: px4-inner: offboard link to PX4 {}/{} on {:?}",
            cfg.offboard.vehicle_system_id,
            cfg.offboard.vehicle_component_id,
            cfg.offboard_transport()
        );
        Some(SetpointSink {
            client,
            non_finite: 0,
            hop: NsHistogram::new(),
        })
    } else {
        None
    };
    let mut stage = Px4Stage {
        sim,
        gcs,
        accel: AccelEstimator::default(),
        fallbacks: 0,
        latency: OutLatency::default(),
        controller,
        sink,
        mode: cfg.mode,
    };
    let schedule = Schedule::inner(scenario, mode, ProcessKind::Bridge);
    Ok(Executor::new(&proc, schedule).serve(&mut stage, &ports)?)
}

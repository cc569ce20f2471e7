//! The `bridge` process: parses `[bridge]`, opens the MAVLink links and plays the role of the
//! loops it replaces on iceoryx2. All protocol logic is in the `bridge` library; this file owns
//! the I/O, the timing and the run files.
//!
//! Mode `px4-sim`: the bridge takes the inner loop's place (state in on `names::STATE` woken by
//! `names::WAKE_INNER_STATE`, motor commands out on `names::MOTOR` waking
//! `names::WAKE_PLANT_COMMAND`, `stamp.source_seq` = the state's seq) and PX4 computes the
//! commands through the simulator link.
//!
//! Mode `offboard` (realtime only): the bridge takes the outer loop's place. It presents the
//! rig as a PX4-like vehicle on the offboard link (`bridge::offboard::OffboardLink`), and on
//! the outer loop's grid (`rates.outer_hz`, `realtime.outer_core` / `outer_phase_us`) it
//! publishes on `names::SETPOINT` what the vehicle state machine says: the client's attitude
//! target; for a position target, the output of our outer-loop controller (the scenario's
//! `[outer]`, run in this process on the outer loop's grid) on that reference; a level idle
//! setpoint at minimum thrust (disarmed / MANUAL); or nothing (HOLD: the inner loop's
//! stale-setpoint failsafe). Setpoints are stamped with the newest plant state at the cycle
//! that published them.
//!
//! Mode `px4-inner`: PX4 is the inner loop. As in `px4-sim` the bridge takes the inner loop's
//! place on iceoryx2 and runs the simulator link (PX4's motor outputs drive the plant); it also
//! reads our outer loop's setpoints (`names::SETPOINT`, woken by `names::WAKE_INNER_SETPOINT`)
//! and streams them to PX4 as SET_ATTITUDE_TARGET over PX4's offboard link
//! (`bridge::px4_inner::Px4Client`: setpoint stream, then ARM and OFFBOARD, PX4's HEARTBEAT
//! watched). Order within one inner-due state `k` in lockstep: (1) when the outer loop is due
//! at `k`, wait for its setpoint computed from `k` (as the inner loop does); (2) offboard link:
//! read PX4's messages, send SET_ATTITUDE_TARGET for that setpoint and any due command;
//! (3) simulator link: HIL_SENSOR for `k`, wait for its HIL_ACTUATOR_CONTROLS; (4) publish the
//! motor command with `source_seq = k`. So the attitude target computed from state `k` is in
//! PX4's offboard socket before the HIL_SENSOR of `k` is sent: a lockstep PX4 that reads its
//! offboard link before answering a HIL_SENSOR flies it in the same step (both links are local
//! sockets; a datagram sent is queued at the receiver when `send` returns). Commands use the
//! run's simulated clock (in realtime simulated time is wall time).
//!
//! Every mode can stream ground-station telemetry (`[bridge.telemetry]`). At the end the bridge
//! writes `<run-dir>/link-stats.json`: every link's counters and the latency of its MAVLink
//! output (plant state published → datagram sent).

use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Parser;
use nalgebra::{UnitQuaternion, Vector3};

use bridge::config::{BridgeConfig, BridgeMode};
use bridge::controller_id;
use bridge::hil::ActuatorMap;
use bridge::offboard::{GcsLink, OffboardLink, OutLatency, px4_sim_status};
use bridge::px4_inner::Px4Client;
use bridge::sensors::Truth;
use bridge::sim::{AccelEstimator, SimLink};
use bridge::vehicle::{Output, PositionTarget, ThrustMap};
use outer_loop::{
    OuterConfig, OuterController, OuterInput, OuterStatus, ReferenceSample, VehicleModel,
};
use rig::config::{Mode, Scenario};
use rig::exec::{CycleTimer, now_ns};
use rig::ipc::{Inbox, LOOP_BUFFER, Outbox, names, next_due_state, wait_for};
use rig::msg::{
    AttitudeSetpoint, MotorCommand, NO_SEQ, ProcessKind, Stamp, VehicleState, state_flags,
};
use rig::process::{Process, ProcessArgs};
use rig::stats::{CycleStats, NsHistogram};

type BridgeScenario = Scenario<toml::Value, toml::Value>;

/// Status codes of [`MotorCommand::status`] (as the inner loop's).
mod status {
    pub const OK: u32 = 0;
    pub const NO_ANSWER: u32 = 1;
    pub const WAITING_FOR_PX4: u32 = 3;
}

/// Status codes of [`AttitudeSetpoint::status`] in mode `offboard`.
mod sp_status {
    /// The client's attitude target.
    pub const TARGET: u32 = 0;
    /// Disarmed or MANUAL: level, minimum thrust.
    pub const IDLE: u32 = 4;
    /// Our outer-loop controller on the client's position target.
    pub const POSITION: u32 = 5;
    /// As [`POSITION`], but the controller fell back (solver) or saw a non-finite value.
    pub const POSITION_FALLBACK: u32 = 6;
}

/// `MotorCommand::controller` value for "PX4 through the bridge".
const CONTROLLER_PX4: u32 = controller_id::PX4;

fn main() -> ExitCode {
    let args = ProcessArgs::parse();
    match run(args) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("bridge: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn truth(state: &VehicleState, accel: &mut AccelEstimator) -> Truth {
    Truth {
        time_us: state.sim_time_ns / 1000,
        position_m: state.position_m,
        velocity_m_s: state.velocity_m_s,
        accel_m_s2: accel.update(state.sim_time_ns, state.velocity_m_s),
        attitude_wxyz: state.attitude_wxyz,
        body_rates_rad_s: state.body_rates_rad_s,
    }
}

struct Loop {
    sim: SimLink,
    gcs: Option<GcsLink>,
    accel: AccelEstimator,
    stats: CycleStats,
    fallbacks: u64,
    seq: u64,
    last_sim_ns: Option<u64>,
    /// HIL_SENSOR output latency.
    latency: OutLatency,
    /// `controller` of the commands and the status (`PX4` or `PX4_INNER`).
    controller: u32,
    /// Mode `px4-inner`: the offboard link to PX4 and our outer loop's setpoints.
    inner: Option<InnerSide>,
}

/// Mode `px4-inner`: what the bridge adds to the px4-sim loop.
struct InnerSide {
    setpoints: Inbox<AttitudeSetpoint>,
    sink: SetpointSink,
}

/// Mode `px4-inner`: where our outer loop's setpoints go.
struct SetpointSink {
    client: Px4Client,
    /// Setpoints that carried a NaN or infinite value (not streamed).
    non_finite: u64,
    /// Receive hop of the setpoints (outer loop → bridge).
    hop: NsHistogram,
}

impl SetpointSink {
    /// Takes every setpoint received so far; true if one was computed from state `k`.
    fn drain(
        &mut self,
        inbox: &Inbox<AttitudeSetpoint>,
        k: Option<u64>,
    ) -> std::result::Result<bool, rig::RigError> {
        let mut answered = false;
        let (client, hop, non_finite) = (&mut self.client, &mut self.hop, &mut self.non_finite);
        inbox.drain(|sp, t| {
            hop.record(t.saturating_sub(sp.stamp.publish_ns));
            answered |= Some(sp.stamp.source_seq) == k;
            let finite = [sp.thrust_n, sp.yaw_rate_rad_s]
                .iter()
                .chain(&sp.attitude_wxyz)
                .all(|v| v.is_finite());
            if finite {
                client.set_setpoint(sp);
            } else {
                *non_finite += 1;
            }
        })?;
        Ok(answered)
    }
}

impl Loop {
    fn compute(&mut self, state: &VehicleState, received_ns: u64) -> MotorCommand {
        let started = now_ns();
        self.stats
            .hop
            .record(received_ns.saturating_sub(state.stamp.publish_ns));
        self.stats
            .input_age
            .record(started.saturating_sub(state.stamp.publish_ns));
        self.last_sim_ns = Some(state.sim_time_ns);
        let t = truth(state, &mut self.accel);
        // px4-inner: the attitude target goes out before this state's HIL_SENSOR.
        let mut setpoint_meta = (NO_SEQ, 0);
        if let Some(side) = &mut self.inner {
            let client = &mut side.sink.client;
            client.update(state.sim_time_ns);
            if let Some(sp) = client.newest() {
                setpoint_meta = (sp.stamp.seq, sp.stamp.source_publish_ns);
            }
        }
        let out = self.sim.step(&t);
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
        let code = if out.timed_out {
            status::NO_ANSWER
        } else if self.sim.px4_answering() {
            status::OK
        } else {
            status::WAITING_FOR_PX4
        };
        let seq = self.seq;
        self.seq += 1;
        let publish_ns = now_ns();
        MotorCommand {
            stamp: Stamp {
                seq,
                publish_ns,
                source_seq: state.stamp.seq,
                source_publish_ns: state.stamp.publish_ns,
            },
            rotor_speed_rad_s: self.sim.rotor_speeds(),
            wrench: [f64::NAN; 4],
            setpoint_seq: setpoint_meta.0,
            setpoint_source_publish_ns: setpoint_meta.1,
            controller: self.controller,
            status: code,
            compute_ns: publish_ns - started,
        }
    }
}

/// Sets up and runs the process; `Err` for errors the process has not reported itself.
fn run(args: ProcessArgs) -> Result<ExitCode> {
    let scenario: BridgeScenario = rig::config::load(&args.config)
        .with_context(|| format!("loading {}", args.config.display()))?;
    let value = scenario
        .bridge
        .clone()
        .with_context(|| format!("{}: no [bridge] table", args.config.display()))?;
    let cfg =
        BridgeConfig::from_value(value).with_context(|| format!("{}", args.config.display()))?;
    match cfg.mode {
        BridgeMode::Px4Sim | BridgeMode::Px4Inner => {}
        BridgeMode::Offboard => return run_offboard(args, &scenario, &cfg),
    }
    let px4_inner = cfg.mode == BridgeMode::Px4Inner;
    let controller = if px4_inner {
        controller_id::PX4_INNER
    } else {
        CONTROLLER_PX4
    };
    if !scenario.rates.inner_hz.is_multiple_of(cfg.sim.imu_rate_hz) {
        bail!(
            "bridge.sim.imu_rate_hz = {} must divide rates.inner_hz = {} (sensors go out on inner ticks)",
            cfg.sim.imu_rate_hz,
            scenario.rates.inner_hz
        );
    }
    // Nested lockstep timeouts: in px4-inner the bridge may wait up to answer_timeout_ms for
    // our outer loop and then up to actuator_timeout_ms for PX4; the plant waits
    // PLANT_WAIT_FACTOR × answer_timeout_ms for the bridge in all.
    let budget_ms = (rig::ipc::PLANT_WAIT_FACTOR - 1) * scenario.lockstep.answer_timeout_ms;
    if px4_inner && args.mode == Mode::Lockstep && cfg.sim.actuator_timeout_ms > budget_ms {
        bail!(
            "bridge.sim.actuator_timeout_ms = {} must not exceed {} ms in px4-inner lockstep (the plant waits {} x lockstep.answer_timeout_ms for the outer loop's setpoint and PX4's answer together)",
            cfg.sim.actuator_timeout_ms,
            budget_ms,
            rig::ipc::PLANT_WAIT_FACTOR
        );
    }
    let mode = args.mode;
    // In the inner loop's place (px4-sim, px4-inner): its core and priority.
    rig::process::place("bridge", ProcessKind::Bridge, &scenario, mode)
        .context("placing the bridge")?;
    let v = &scenario.vehicle;
    let map = ActuatorMap {
        law: cfg.actuator.law,
        min_rotor_speed_rad_s: cfg
            .actuator
            .min_rotor_speed_rad_s
            .unwrap_or(v.min_rotor_speed_rad_s),
        max_rotor_speed_rad_s: cfg
            .actuator
            .max_rotor_speed_rad_s
            .unwrap_or(v.max_rotor_speed_rad_s),
    };
    if map.max_rotor_speed_rad_s <= map.min_rotor_speed_rad_s {
        bail!("bridge.actuator: maximum rotor speed must exceed the minimum");
    }
    let mut sim = SimLink::open(&cfg, v.gravity_m_s2, map).context("opening the simulator link")?;
    sim.set_lockstep(mode == Mode::Lockstep && cfg.sim.lockstep);
    let proc = Process::connect(ProcessKind::Bridge, args).context("connecting to the rig")?;
    let lockstep = mode == Mode::Lockstep;
    let states = Inbox::<VehicleState>::open(
        &proc.node,
        names::STATE,
        Some(names::WAKE_INNER_STATE),
        LOOP_BUFFER,
    )?;
    let commands = Outbox::<MotorCommand>::open(
        &proc.node,
        names::MOTOR,
        Some(names::WAKE_PLANT_COMMAND),
        lockstep,
    )?;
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
    let gcs = GcsLink::open(&cfg).context("opening the telemetry link")?;
    let inner = if px4_inner {
        let client = Px4Client::open(
            &cfg,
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
        Some(InnerSide {
            setpoints: Inbox::<AttitudeSetpoint>::open(
                &proc.node,
                names::SETPOINT,
                Some(names::WAKE_INNER_SETPOINT),
                LOOP_BUFFER,
            )?,
            sink: SetpointSink {
                client,
                non_finite: 0,
                hop: NsHistogram::new(),
            },
        })
    } else {
        None
    };
    let mut lp = Loop {
        controller,
        inner,
        sim,
        gcs,
        latency: OutLatency::default(),
        accel: AccelEstimator::default(),
        stats: CycleStats::default(),
        fallbacks: 0,
        seq: 0,
        last_sim_ns: None,
    };
    let start = proc
        .ready_and_wait_start(controller, Duration::from_secs(60))
        .context("waiting for the start command")?;
    // Everyone is up: connect the ports now rather than in the first cycles.
    states.connect()?;
    commands.connect()?;
    if let Some(side) = &lp.inner {
        side.setpoints.connect()?;
    }
    let result = if lockstep {
        run_lockstep(&proc, &scenario, &mut lp, &states, &commands)
    } else {
        run_realtime(
            &proc,
            &scenario,
            &mut lp,
            &states,
            &commands,
            start.epoch_ns,
        )
    };
    write_link_stats(&proc, &cfg, &lp)?;
    let sim_ns = lp.last_sim_ns.unwrap_or(0);
    let non_finite = lp.sim.stats().invalid_values
        + lp.inner.as_ref().map_or(0, |i| {
            let k = &i.sink;
            k.non_finite + k.client.stats().invalid_values + k.client.counters.setpoints_rejected
        });
    Ok(proc.finish(
        result.as_ref().err(),
        controller,
        &lp.stats,
        (lp.fallbacks, non_finite),
        sim_ns,
    )?)
}

fn gcs_json(gcs: Option<&GcsLink>) -> serde_json::Value {
    match gcs {
        Some(g) => serde_json::json!({
            "link": g.stats(),
            "commands_refused": g.commands_refused,
            "latency": g.latency.to_json(),
            "errors": g.stats().errors(),
        }),
        None => serde_json::Value::Null,
    }
}

fn write_json(proc: &Process, doc: &serde_json::Value) -> Result<()> {
    let path = proc.args.run_dir.join("link-stats.json");
    std::fs::write(&path, serde_json::to_string_pretty(doc)?)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn write_link_stats(proc: &Process, cfg: &BridgeConfig, lp: &Loop) -> Result<()> {
    let s = &lp.sim;
    let doc = serde_json::json!({
        "mode": cfg.mode.name(),
        "sim": {
            "link": s.stats(),
            "lockstep_steps": s.lockstep_steps,
            "stale_answers": s.stale_answers,
            "actuator_msgs": s.actuator_msgs,
            "armed_msgs": s.armed_msgs,
            "latency": lp.latency.to_json(),
            "errors": s.stats().errors(),
        },
        "telemetry": gcs_json(lp.gcs.as_ref()),
        "px4_offboard": lp.inner.as_ref().map_or(serde_json::Value::Null, |side| {
            let i = &side.sink;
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
    write_json(proc, &doc)
}

fn run_lockstep(
    proc: &Process,
    s: &BridgeScenario,
    lp: &mut Loop,
    states: &Inbox<VehicleState>,
    commands: &Outbox<MotorCommand>,
) -> Result<()> {
    let (inner_ratio, outer_ratio) = (s.rates.inner_ratio(), s.rates.outer_ratio());
    // PX4 may take up to its own timeout to answer; the plant must not give up first.
    let timeout_ms = s.lockstep.answer_timeout_ms;
    let mut next_due = 0u64;
    loop {
        let Some((state, received)) =
            next_due_state(states, inner_ratio, next_due, timeout_ms, || {
                proc.stop_requested()
            })?
        else {
            return Ok(());
        };
        let k = state.stamp.seq;
        next_due = k + 1;
        if let Some(side) = &mut lp.inner {
            if k.is_multiple_of(outer_ratio) {
                // The outer loop is due at this state too: wait for its setpoint from it.
                let sink = &mut side.sink;
                wait_for(
                    &side.setpoints,
                    timeout_ms,
                    "outer-loop",
                    &format!("the setpoint for state {k}"),
                    || proc.stop_requested(),
                    |inbox| Ok(sink.drain(inbox, Some(k))?.then_some(())),
                )?;
            } else {
                side.sink.drain(&side.setpoints, None)?;
            }
        }
        let started = now_ns();
        let cmd = lp.compute(&state, received);
        commands.publish(cmd)?;
        commands.wake()?;
        lp.stats.record_lockstep(now_ns() - started);
        proc.maybe_report(
            lp.controller,
            &lp.stats,
            lp.fallbacks,
            lp.sim.stats().invalid_values,
            state.sim_time_ns,
        )?;
    }
}

fn run_realtime(
    proc: &Process,
    s: &BridgeScenario,
    lp: &mut Loop,
    states: &Inbox<VehicleState>,
    commands: &Outbox<MotorCommand>,
    epoch_ns: u64,
) -> Result<()> {
    let period_ns = 1_000_000_000 / u64::from(s.rates.inner_hz);
    let tolerance_ns = s.realtime.start_tolerance_us * 1000;
    let mut timer = CycleTimer::new(epoch_ns + s.realtime.inner_phase_us * 1000, period_ns);
    let mut state: Option<(VehicleState, u64)> = None;
    loop {
        let tick = timer.wait();
        if proc.stop_requested()? {
            return Ok(());
        }
        if let Some(latest) = states.latest()? {
            state = Some(latest);
        }
        let Some((st, received)) = state else {
            continue;
        };
        if st.flags & state_flags::END_OF_RUN != 0 {
            return Ok(());
        }
        if let Some(side) = &mut lp.inner {
            side.sink.drain(&side.setpoints, None)?;
        }
        let cmd = lp.compute(&st, received);
        commands.publish(cmd)?;
        let ended = now_ns();
        lp.stats.record_realtime(
            tick.index,
            tick.scheduled_ns,
            tick.woke_ns,
            ended,
            period_ns,
            tolerance_ns,
        );
        proc.maybe_report(
            lp.controller,
            &lp.stats,
            lp.fallbacks,
            lp.sim.stats().invalid_values,
            st.sim_time_ns,
        )?;
    }
}

/// Mode `offboard`: the bridge's state while it stands in for the outer loop.
struct OffboardLoop {
    link: OffboardLink,
    gcs: Option<GcsLink>,
    map: ThrustMap,
    stats: CycleStats,
    seq: u64,
    last_sim_ns: Option<u64>,
    /// Cycles in HOLD (nothing published: the inner loop's failsafe flies).
    hold_cycles: u64,
    /// Cycles that published the idle setpoint.
    idle_cycles: u64,
    /// Cycles that published the client's target.
    target_cycles: u64,
    /// Cycles that flew the client's position target with our outer-loop controller.
    position_cycles: u64,
    /// Of those, with a solver fallback or a non-finite value.
    position_fallbacks: u64,
    /// Our outer-loop controller, for position targets.
    outer: OuterController,
    /// Its design period \[s\].
    outer_dt_s: f64,
    preview: Vec<ReferenceSample>,
    /// Heading held while flying a position target without yaw \[rad\].
    held_yaw: Option<f64>,
    /// Age of the client's target when it was published \[ns\].
    target_age: NsHistogram,
    /// Load of the last cycle \[‰ of the period\].
    load_permille: u16,
}

impl OffboardLoop {
    /// One cycle at `state`: link in, state machine, telemetry out; the setpoint to publish.
    fn cycle(&mut self, state: &VehicleState, received_ns: u64) -> Option<AttitudeSetpoint> {
        let started = now_ns();
        self.stats
            .hop
            .record(received_ns.saturating_sub(state.stamp.publish_ns));
        self.stats
            .input_age
            .record(started.saturating_sub(state.stamp.publish_ns));
        self.link.poll(Duration::ZERO);
        let out = self.link.cycle(state, received_ns, self.load_permille);
        if let Some(g) = &mut self.gcs {
            g.update(state, received_ns, &self.link.vehicle.status());
        }
        let prev_sim_ns = self.last_sim_ns;
        self.last_sim_ns = Some(state.sim_time_ns);
        if !matches!(out, Output::Position(_)) {
            self.held_yaw = None;
        }
        let (attitude_wxyz, thrust_n, yaw_rate_rad_s, code) = match out {
            Output::Position(t) => {
                self.position_cycles += 1;
                self.target_age
                    .record(started.saturating_sub(t.received_ns));
                let dt_s = match prev_sim_ns {
                    Some(last) if state.sim_time_ns > last => ((state.sim_time_ns - last) as f64
                        * 1e-9)
                        .clamp(0.5 * self.outer_dt_s, 2.0 * self.outer_dt_s),
                    _ => self.outer_dt_s,
                };
                let (q, thrust, yaw_rate, ok) = self.fly_position(state, &t, dt_s);
                self.position_fallbacks += u64::from(!ok);
                let code = if ok {
                    sp_status::POSITION
                } else {
                    sp_status::POSITION_FALLBACK
                };
                (q, thrust, yaw_rate, code)
            }
            Output::Hold => {
                self.hold_cycles += 1;
                return None;
            }
            Output::Idle => {
                self.idle_cycles += 1;
                let q = bridge::frames::quat_from_wxyz(state.attitude_wxyz)
                    .unwrap_or_else(UnitQuaternion::identity);
                let (_, _, yaw) = q.euler_angles();
                let level = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
                (
                    bridge::frames::quat_to_wxyz(&level),
                    self.map.min_thrust_n,
                    0.0,
                    sp_status::IDLE,
                )
            }
            Output::Target(t) => {
                self.target_cycles += 1;
                self.target_age
                    .record(started.saturating_sub(t.received_ns));
                (
                    t.attitude_wxyz,
                    t.thrust_n,
                    t.yaw_rate_rad_s,
                    sp_status::TARGET,
                )
            }
        };
        let reference_speed_m_s = match out {
            Output::Position(t) => Vector3::from(t.velocity_m_s).norm(),
            _ => 0.0,
        };
        let seq = self.seq;
        self.seq += 1;
        let publish_ns = now_ns();
        Some(AttitudeSetpoint {
            stamp: Stamp {
                seq,
                publish_ns,
                source_seq: state.stamp.seq,
                source_publish_ns: state.stamp.publish_ns,
            },
            thrust_n,
            attitude_wxyz,
            yaw_rate_rad_s,
            reference_speed_m_s,
            controller: controller_id::OFFBOARD,
            status: code,
            compute_ns: publish_ns - started,
        })
    }
}

impl OffboardLoop {
    /// Our outer-loop controller on the client's position target: the reference over the
    /// controller's preview is the target moving with its velocity feed-forward. Returns the
    /// attitude `[w,x,y,z]`, thrust \[N\], yaw rate \[rad/s\] and whether the step was clean.
    fn fly_position(
        &mut self,
        state: &VehicleState,
        t: &PositionTarget,
        dt_s: f64,
    ) -> ([f64; 4], f64, f64, bool) {
        let attitude = bridge::frames::quat_from_wxyz(state.attitude_wxyz)
            .unwrap_or_else(UnitQuaternion::identity);
        let yaw = match t.yaw_rad {
            Some(y) => y,
            None => *self.held_yaw.get_or_insert(attitude.euler_angles().2),
        };
        let (p, v) = (Vector3::from(t.position_m), Vector3::from(t.velocity_m_s));
        self.preview.clear();
        for i in 0..self.outer.preview_len().max(1) {
            self.preview.push(ReferenceSample {
                position_m: p + v * (i as f64 * self.outer_dt_s),
                velocity_m_s: v,
                acceleration_m_s2: Vector3::zeros(),
                yaw_rad: yaw,
            });
        }
        let out = self.outer.step(
            &OuterInput {
                position_m: Vector3::from(state.position_m),
                velocity_m_s: Vector3::from(state.velocity_m_s),
                attitude,
                reference: &self.preview,
            },
            dt_s,
        );
        let q = out.target.attitude.quaternion();
        (
            [q.w, q.i, q.j, q.k],
            out.target.thrust_n,
            out.target.yaw_rate_rad_s,
            out.status == OuterStatus::Ok,
        )
    }
}

/// Mode `offboard`: realtime only (an offboard client cannot follow a lockstep clock).
/// Errors while cycling are reported by `Process::finish` (log line, FAILED status) and give
/// `ExitCode::FAILURE`; setup errors are returned.
fn run_offboard(
    args: ProcessArgs,
    scenario: &BridgeScenario,
    cfg: &BridgeConfig,
) -> Result<ExitCode> {
    if args.mode != Mode::Realtime {
        bail!(
            "bridge.mode = \"offboard\" runs in realtime only (an offboard client cannot follow the rig's lockstep clock): set run.mode = \"realtime\" or pass --mode realtime"
        );
    }
    if cfg.offboard.telemetry_rate_hz > scenario.rates.outer_hz {
        bail!(
            "bridge.offboard.telemetry_rate_hz = {} must not exceed rates.outer_hz = {} (the bridge cycles on the outer loop's grid)",
            cfg.offboard.telemetry_rate_hz,
            scenario.rates.outer_hz
        );
    }
    // In the outer loop's place (offboard): its core and priority.
    rig::process::place("bridge", ProcessKind::Outer, scenario, args.mode)
        .context("placing the bridge")?;
    let v = &scenario.vehicle;
    let map = ThrustMap {
        min_thrust_n: v.min_thrust_n(),
        max_thrust_n: v.max_thrust_n(),
    };
    // Position targets are flown by our outer-loop controller (the scenario's `[outer]`),
    // run here on the outer loop's grid.
    let typed: Scenario<OuterConfig, toml::Value> = rig::config::load(&args.config)
        .with_context(|| format!("loading [outer] of {}", args.config.display()))?;
    let outer_dt_s = 1.0 / f64::from(scenario.rates.outer_hz);
    let outer = OuterController::new(
        &typed.outer,
        &VehicleModel {
            mass_kg: v.mass_kg,
            gravity_m_s2: v.gravity_m_s2,
            min_thrust_n: v.min_thrust_n(),
            max_thrust_n: v.max_thrust_n(),
        },
        outer_dt_s,
    )
    .context("building the outer controller for position targets")?;
    let link = OffboardLink::open(cfg, map).context("opening the offboard link")?;
    let gcs = GcsLink::open(cfg).context("opening the telemetry link")?;
    let proc = Process::connect(ProcessKind::Bridge, args).context("connecting to the rig")?;
    let states = Inbox::<VehicleState>::open(&proc.node, names::STATE, None, LOOP_BUFFER)?;
    let setpoints = Outbox::<AttitudeSetpoint>::open(
        &proc.node,
        names::SETPOINT,
        Some(names::WAKE_INNER_SETPOINT),
        false,
    )?;
    let mut lp = OffboardLoop {
        link,
        gcs,
        map,
        stats: CycleStats::default(),
        seq: 0,
        last_sim_ns: None,
        hold_cycles: 0,
        idle_cycles: 0,
        target_cycles: 0,
        position_cycles: 0,
        position_fallbacks: 0,
        outer,
        outer_dt_s,
        preview: Vec::new(),
        held_yaw: None,
        target_age: NsHistogram::new(),
        load_permille: 0,
    };
    eprintln!(
        "bridge: offboard: vehicle {}/{} on {:?}; waiting for the client (up to {} s)",
        cfg.offboard.vehicle_system_id,
        cfg.offboard.vehicle_component_id,
        cfg.offboard_transport(),
        cfg.offboard.connect_timeout_ms / 1000
    );
    let deadline = now_ns() + cfg.offboard.connect_timeout_ms * 1_000_000;
    while !lp.link.wait_for_client(Duration::from_millis(50)) {
        if proc.stop_requested()? {
            bail!("stopped while waiting for the offboard client");
        }
        if now_ns() > deadline {
            bail!(
                "no offboard client was heard on {:?} within {} ms",
                cfg.offboard_transport(),
                cfg.offboard.connect_timeout_ms
            );
        }
    }
    eprintln!("bridge: offboard: client heard");
    let start = proc
        .ready_and_wait_start(controller_id::OFFBOARD, Duration::from_secs(60))
        .context("waiting for the start command")?;
    // Everyone is up: connect the ports now rather than in the first cycles.
    states.connect()?;
    setpoints.connect()?;
    let result = offboard_realtime(
        &proc,
        scenario,
        &mut lp,
        &states,
        &setpoints,
        start.epoch_ns,
    );
    let l = &lp.link;
    let doc = serde_json::json!({
        "mode": cfg.mode.name(),
        "offboard": {
            "link": l.stats(),
            "vehicle": l.vehicle.counters,
            "final_mode": l.vehicle.mode(),
            "final_armed": l.vehicle.armed(),
            "target_cycles": lp.target_cycles,
            "position_cycles": lp.position_cycles,
            "position_fallbacks": lp.position_fallbacks,
            "outer_controller": lp.outer.variant().name(),
            "idle_cycles": lp.idle_cycles,
            "hold_cycles": lp.hold_cycles,
            "target_age_us": {
                "count": lp.target_age.percentiles().count,
                "p50": lp.target_age.percentiles().p50_ns as f64 / 1000.0,
                "p99": lp.target_age.percentiles().p99_ns as f64 / 1000.0,
                "max": lp.target_age.percentiles().max_ns as f64 / 1000.0,
            },
            "latency": l.latency.to_json(),
            "errors": l.stats().errors(),
        },
        "telemetry": gcs_json(lp.gcs.as_ref()),
    });
    write_json(&proc, &doc)?;
    let sim_ns = lp.last_sim_ns.unwrap_or(0);
    let invalid = lp.link.stats().invalid_values;
    Ok(proc.finish(
        result.as_ref().err(),
        controller_id::OFFBOARD,
        &lp.stats,
        (lp.position_fallbacks, invalid),
        sim_ns,
    )?)
}

fn offboard_realtime(
    proc: &Process,
    s: &BridgeScenario,
    lp: &mut OffboardLoop,
    states: &Inbox<VehicleState>,
    setpoints: &Outbox<AttitudeSetpoint>,
    epoch_ns: u64,
) -> Result<()> {
    let period_ns = 1_000_000_000 / u64::from(s.rates.outer_hz);
    let tolerance_ns = s.realtime.start_tolerance_us * 1000;
    let mut timer = CycleTimer::new(epoch_ns + s.realtime.outer_phase_us * 1000, period_ns);
    let mut state: Option<(VehicleState, u64)> = None;
    loop {
        let tick = timer.wait();
        if proc.stop_requested()? {
            return Ok(());
        }
        if let Some(latest) = states.latest()? {
            state = Some(latest);
        }
        let Some((st, received)) = state else {
            // No state yet: still answer the client.
            lp.link.poll(Duration::ZERO);
            continue;
        };
        if st.flags & state_flags::END_OF_RUN != 0 {
            return Ok(());
        }
        if let Some(sp) = lp.cycle(&st, received) {
            setpoints.publish(sp)?;
        }
        let ended = now_ns();
        lp.load_permille =
            ((ended.saturating_sub(tick.woke_ns)) * 1000 / period_ns).min(1000) as u16;
        lp.stats.record_realtime(
            tick.index,
            tick.scheduled_ns,
            tick.woke_ns,
            ended,
            period_ns,
            tolerance_ns,
        );
        proc.maybe_report(
            controller_id::OFFBOARD,
            &lp.stats,
            0,
            lp.link.stats().invalid_values,
            st.sim_time_ns,
        )?;
    }
}

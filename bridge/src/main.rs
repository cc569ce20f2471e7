//! The `bridge` process: parses `[bridge]`, opens the MAVLink links and plays the role of the
//! loops it replaces on iceoryx2. All protocol logic is in the `bridge` library; this file owns
//! the I/O, the timing and the run files.
//!
//! Mode `px4-sim`: the bridge takes the inner loop's place (state in on `names::STATE` woken by
//! `names::WAKE_INNER_STATE`, motor commands out on `names::MOTOR` waking
//! `names::WAKE_PLANT_COMMAND`, `stamp.source_seq` = the state's seq) and PX4 computes the
//! commands through the simulator link. At the end it writes `<run-dir>/link-stats.json`.

use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Parser;

use bridge::config::{BridgeConfig, BridgeMode};
use bridge::hil::ActuatorMap;
use bridge::sensors::Truth;
use bridge::sim::{AccelEstimator, SimLink};
use rig::config::{Mode, Scenario};
use rig::exec::{CycleTimer, now_ns, pin_to_core};
use rig::ipc::{Inbox, LOOP_BUFFER, Outbox, names, next_due_state};
use rig::msg::{MotorCommand, NO_SEQ, ProcessKind, Stamp, VehicleState, phase, state_flags};
use rig::process::{Process, ProcessArgs};
use rig::stats::CycleStats;

type BridgeScenario = Scenario<toml::Value, toml::Value>;

/// Status codes of [`MotorCommand::status`] (as the inner loop's).
mod status {
    pub const OK: u32 = 0;
    pub const NO_ANSWER: u32 = 1;
    pub const WAITING_FOR_PX4: u32 = 3;
}

/// `MotorCommand::controller` value for "PX4 through the bridge".
const CONTROLLER_PX4: u32 = 100;

fn main() -> ExitCode {
    let args = ProcessArgs::parse();
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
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
    accel: AccelEstimator,
    stats: CycleStats,
    fallbacks: u64,
    seq: u64,
    last_sim_ns: Option<u64>,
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
        let out = self.sim.step(&t);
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
            setpoint_seq: NO_SEQ,
            setpoint_source_publish_ns: 0,
            controller: CONTROLLER_PX4,
            status: code,
            compute_ns: publish_ns - started,
        }
    }
}

fn run(args: ProcessArgs) -> Result<()> {
    let scenario: BridgeScenario = rig::config::load(&args.config)
        .with_context(|| format!("loading {}", args.config.display()))?;
    let value = scenario
        .bridge
        .clone()
        .with_context(|| format!("{}: no [bridge] table", args.config.display()))?;
    let cfg =
        BridgeConfig::from_value(value).with_context(|| format!("{}", args.config.display()))?;
    if cfg.mode != BridgeMode::Px4Sim {
        bail!(
            "bridge.mode = \"{}\" is not implemented by this build (only \"px4-sim\")",
            cfg.mode.name()
        );
    }
    if !scenario.rates.inner_hz.is_multiple_of(cfg.sim.imu_rate_hz) {
        bail!(
            "bridge.sim.imu_rate_hz = {} must divide rates.inner_hz = {} (sensors go out on inner ticks)",
            cfg.sim.imu_rate_hz,
            scenario.rates.inner_hz
        );
    }
    let mode = args.mode;
    pin_to_core(match mode {
        Mode::Lockstep => scenario.lockstep.core,
        Mode::Realtime => scenario.realtime.inner_core,
    })
    .context("pinning the bridge")?;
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
    let mut lp = Loop {
        sim,
        accel: AccelEstimator::default(),
        stats: CycleStats::default(),
        fallbacks: 0,
        seq: 0,
        last_sim_ns: None,
    };
    let start = proc
        .ready_and_wait_start(CONTROLLER_PX4, Duration::from_secs(60))
        .context("waiting for the start command")?;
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
    let ph = if result.is_ok() {
        phase::FINISHED
    } else {
        phase::FAILED
    };
    let sim_ns = lp.last_sim_ns.unwrap_or(0);
    let non_finite = lp.sim.stats().invalid_values;
    proc.publish_status(
        ph,
        CONTROLLER_PX4,
        &lp.stats,
        lp.fallbacks,
        non_finite,
        sim_ns,
    )?;
    proc.write_misses(&lp.stats)?;
    write_link_stats(&proc, &cfg, &lp)?;
    proc.linger(Duration::from_secs(10))?;
    result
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
            "errors": s.stats().errors(),
        },
    });
    let path = proc.args.run_dir.join("link-stats.json");
    std::fs::write(&path, serde_json::to_string_pretty(&doc)?)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn run_lockstep(
    proc: &Process,
    s: &BridgeScenario,
    lp: &mut Loop,
    states: &Inbox<VehicleState>,
    commands: &Outbox<MotorCommand>,
) -> Result<()> {
    let inner_ratio = s.rates.inner_ratio();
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
        next_due = state.stamp.seq + 1;
        let started = now_ns();
        let cmd = lp.compute(&state, received);
        commands.publish(cmd)?;
        commands.wake()?;
        lp.stats.record_lockstep(now_ns() - started);
        proc.maybe_report(
            CONTROLLER_PX4,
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
            CONTROLLER_PX4,
            &lp.stats,
            lp.fallbacks,
            lp.sim.stats().invalid_values,
            st.sim_time_ns,
        )?;
    }
}

//! The `outer-loop` process: reads the vehicle state, samples the scenario's reference over
//! the controller's preview, runs the configured position controller and publishes the
//! attitude setpoint. All control is in the `outer_loop` library; this file owns the I/O.

use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use outer_loop::{
    OuterConfig, OuterController, OuterInput, OuterStatus, ReferenceSample, VehicleModel,
};
use rig::config::{Injector, Mode, Scenario};
use rig::exec::{CycleTimer, now_ns, spin_for_ns};
use rig::ipc::{Inbox, LOOP_BUFFER, Outbox, names, next_due_state};
use rig::msg::{AttitudeSetpoint, ProcessKind, Stamp, VehicleState, state_flags};
use rig::process::{Process, ProcessArgs};
use rig::stats::CycleStats;

type OuterScenario = Scenario<OuterConfig, toml::Value>;

fn main() -> ExitCode {
    let args = ProcessArgs::parse();
    match run(args) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("outer-loop: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

struct Loop {
    ctrl: OuterController,
    reference: rig::config::ReferenceConfig,
    preview: Vec<ReferenceSample>,
    stats: CycleStats,
    fallbacks: u64,
    non_finite: u64,
    seq: u64,
    last_sim_ns: Option<u64>,
    dt_s: f64,
    /// Faults to inject (`[[inject]]`).
    inject: Injector,
}

impl Loop {
    fn compute(&mut self, state: &VehicleState, received_ns: u64) -> AttitudeSetpoint {
        let started = now_ns();
        self.stats
            .hop
            .record(received_ns.saturating_sub(state.stamp.publish_ns));
        self.stats
            .input_age
            .record(started.saturating_sub(state.stamp.publish_ns));
        let dt_s = match self.last_sim_ns {
            Some(last) if state.sim_time_ns > last => {
                ((state.sim_time_ns - last) as f64 * 1e-9).clamp(0.5 * self.dt_s, 2.0 * self.dt_s)
            }
            _ => self.dt_s,
        };
        self.last_sim_ns = Some(state.sim_time_ns);
        let t0 = state.sim_time_ns as f64 * 1e-9;
        let n = self.ctrl.preview_len().max(1);
        self.preview.clear();
        for i in 0..n {
            let r = self.reference.at(t0 + i as f64 * self.dt_s);
            self.preview.push(ReferenceSample {
                position_m: Vector3::from(r.position_m),
                velocity_m_s: Vector3::from(r.velocity_m_s),
                acceleration_m_s2: Vector3::from(r.acceleration_m_s2),
                yaw_rad: r.yaw_rad,
            });
        }
        let q = state.attitude_wxyz;
        let attitude =
            UnitQuaternion::new_unchecked(Quaternion::new(q[0], q[1], q[2], q[3]).normalize());
        let out = self.ctrl.step(
            &OuterInput {
                position_m: Vector3::from(state.position_m),
                velocity_m_s: Vector3::from(state.velocity_m_s),
                attitude,
                reference: &self.preview,
            },
            dt_s,
        );
        let code = match out.status {
            OuterStatus::Ok => 0,
            OuterStatus::SolverFallback => 1,
            OuterStatus::NonFinite => 2,
        };
        self.fallbacks += u64::from(out.status == OuterStatus::SolverFallback);
        self.non_finite += u64::from(out.status == OuterStatus::NonFinite);
        let tq = out.target.attitude.quaternion();
        let seq = self.seq;
        self.seq += 1;
        let publish_ns = now_ns();
        AttitudeSetpoint {
            stamp: Stamp {
                seq,
                publish_ns,
                source_seq: state.stamp.seq,
                source_publish_ns: state.stamp.publish_ns,
            },
            thrust_n: out.target.thrust_n,
            attitude_wxyz: [tq.w, tq.i, tq.j, tq.k],
            yaw_rate_rad_s: out.target.yaw_rate_rad_s,
            reference_speed_m_s: self.reference.at(t0).speed_m_s(),
            controller: self.ctrl.variant().as_u32(),
            status: code,
            compute_ns: publish_ns - started,
        }
    }
}

/// Sets up and runs the process. Errors while cycling are reported (log line, FAILED status)
/// here and give `ExitCode::FAILURE`; setup errors are returned.
fn run(args: ProcessArgs) -> Result<ExitCode> {
    let scenario: OuterScenario = rig::config::load(&args.config)
        .with_context(|| format!("loading {}", args.config.display()))?;
    let mode = args.mode;
    rig::process::place("outer-loop", ProcessKind::Outer, &scenario, mode)
        .context("placing the outer loop")?;
    let v = &scenario.vehicle;
    let dt_s = 1.0 / f64::from(scenario.rates.outer_hz);
    let model = VehicleModel {
        mass_kg: v.mass_kg,
        gravity_m_s2: v.gravity_m_s2,
        min_thrust_n: scenario.vehicle.min_thrust_n(),
        max_thrust_n: scenario.vehicle.max_thrust_n(),
    };
    let ctrl = OuterController::new(&scenario.outer, &model, dt_s)
        .context("building the outer controller")?;
    let proc = Process::connect(ProcessKind::Outer, args).context("connecting to the rig")?;
    let lockstep = mode == Mode::Lockstep;
    let states = Inbox::<VehicleState>::open(
        &proc.node,
        names::STATE,
        Some(names::WAKE_OUTER_STATE),
        LOOP_BUFFER,
    )?;
    let setpoints = Outbox::<AttitudeSetpoint>::open(
        &proc.node,
        names::SETPOINT,
        Some(names::WAKE_INNER_SETPOINT),
        lockstep,
    )?;
    let variant = ctrl.variant().as_u32();
    let mut lp = Loop {
        ctrl,
        reference: scenario.reference.clone(),
        preview: Vec::new(),
        stats: CycleStats::default(),
        fallbacks: 0,
        non_finite: 0,
        seq: 0,
        last_sim_ns: None,
        dt_s,
        inject: Injector::for_process(&scenario.inject, ProcessKind::Outer),
    };
    let start = proc
        .ready_and_wait_start(variant, Duration::from_secs(60))
        .context("waiting for the start command")?;
    // Everyone is up: connect the ports now rather than in the first cycles.
    states.connect()?;
    setpoints.connect()?;
    let result = if lockstep {
        run_lockstep(&proc, &scenario, &mut lp, &states, &setpoints)
    } else {
        run_realtime(
            &proc,
            &scenario,
            &mut lp,
            &states,
            &setpoints,
            start.epoch_ns,
        )
    };
    let sim = lp.last_sim_ns.unwrap_or(0);
    let counts = (lp.fallbacks, lp.non_finite);
    Ok(proc.finish(result.as_ref().err(), variant, &lp.stats, counts, sim)?)
}

fn run_lockstep(
    proc: &Process,
    s: &OuterScenario,
    lp: &mut Loop,
    states: &Inbox<VehicleState>,
    setpoints: &Outbox<AttitudeSetpoint>,
) -> Result<()> {
    let outer_ratio = s.rates.outer_ratio();
    let timeout_ms = s.lockstep.answer_timeout_ms;
    let mut next_due = 0u64;
    loop {
        let Some((state, received)) =
            next_due_state(states, outer_ratio, next_due, timeout_ms, || {
                proc.stop_requested()
            })?
        else {
            return Ok(());
        };
        next_due = state.stamp.seq + 1;
        let started = now_ns();
        let sp = lp.compute(&state, received);
        let cycle = state.stamp.seq / outer_ratio;
        setpoints.publish(lp.inject.output(cycle, sp))?;
        setpoints.wake()?;
        spin_for_ns(lp.inject.overrun_ns(cycle));
        lp.stats.record_lockstep(now_ns() - started);
        proc.maybe_report(
            sp.controller,
            &lp.stats,
            lp.fallbacks,
            lp.non_finite,
            state.sim_time_ns,
        )?;
    }
}

fn run_realtime(
    proc: &Process,
    s: &OuterScenario,
    lp: &mut Loop,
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
            continue;
        };
        if st.flags & state_flags::END_OF_RUN != 0 {
            return Ok(());
        }
        let sp = lp.compute(&st, received);
        setpoints.publish(lp.inject.output(tick.index, sp))?;
        spin_for_ns(lp.inject.overrun_ns(tick.index));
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
            sp.controller,
            &lp.stats,
            lp.fallbacks,
            lp.non_finite,
            st.sim_time_ns,
        )?;
    }
}

//! The `inner-loop` process: reads the vehicle state and the attitude setpoint, runs the
//! configured attitude controller and allocation, and publishes rotor speed commands.
//! All control is in the `inner_loop` library; this file owns the I/O and the timing.

use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use inner_loop::allocation::Allocator;
use inner_loop::config::InnerConfig;
use inner_loop::{AttitudeModel, InnerController, InnerInput, InnerStatus};
use rig::config::{Injector, Mode, Scenario};
use rig::exec::{CycleTimer, now_ns, spin_for_ns};
use rig::ipc::{Inbox, LOOP_BUFFER, Outbox, names, next_due_state, wait_for};
use rig::msg::{
    AttitudeSetpoint, MotorCommand, NO_SEQ, ProcessKind, Stamp, VehicleState, state_flags,
};
use rig::process::{Process, ProcessArgs};
use rig::stats::CycleStats;

type InnerScenario = Scenario<toml::Value, InnerConfig>;

/// Status codes of [`MotorCommand::status`].
mod status {
    pub const OK: u32 = 0;
    pub const SOLVER_FALLBACK: u32 = 1;
    pub const NON_FINITE: u32 = 2;
    pub const NO_SETPOINT: u32 = 3;
}

fn main() -> ExitCode {
    let args = ProcessArgs::parse();
    match run(args) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("inner-loop: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Wire quaternion `[w, x, y, z]` to nalgebra (normalised; a zero quaternion stays NaN and is
/// caught by the controller's guard).
fn quat(wxyz: &[f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::new_unchecked(Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]).normalize())
}

struct Loop {
    ctrl: InnerController,
    alloc: Allocator,
    hover_thrust_n: f64,
    stats: CycleStats,
    fallbacks: u64,
    non_finite: u64,
    seq: u64,
    last_sim_ns: Option<u64>,
    dt_s: f64,
    /// Plant step \[ns\], to date a setpoint by the state it was computed from.
    plant_dt_ns: u64,
    /// A setpoint computed from a state older than this is stale \[ns of simulated time\].
    setpoint_timeout_ns: u64,
    /// Faults to inject (`[[inject]]`).
    inject: Injector,
}

impl Loop {
    /// Puts a received setpoint in force, unless it carries a NaN or infinite value: then it is
    /// rejected and counted (`non_finite`), and the one in force stays (the stale-setpoint
    /// failsafe takes over if no good one follows).
    fn take_setpoint(&mut self, sp: &AttitudeSetpoint, in_force: &mut Option<AttitudeSetpoint>) {
        let finite = [sp.thrust_n, sp.yaw_rate_rad_s, sp.reference_speed_m_s]
            .iter()
            .chain(&sp.attitude_wxyz)
            .all(|v| v.is_finite());
        if finite {
            *in_force = Some(*sp);
        } else {
            self.non_finite += 1;
        }
    }

    /// One control step from `state` (received at `received_ns`) and the setpoint in force.
    fn compute(
        &mut self,
        state: &VehicleState,
        received_ns: u64,
        sp: Option<&AttitudeSetpoint>,
    ) -> MotorCommand {
        let started = now_ns();
        self.stats
            .hop
            .record(received_ns.saturating_sub(state.stamp.publish_ns));
        self.stats
            .input_age
            .record(started.saturating_sub(state.stamp.publish_ns));
        // dt from the state stamps, clamped around the design period (PX4 style).
        let dt_s = match self.last_sim_ns {
            Some(last) if state.sim_time_ns > last => {
                ((state.sim_time_ns - last) as f64 * 1e-9).clamp(0.5 * self.dt_s, 2.0 * self.dt_s)
            }
            _ => self.dt_s,
        };
        self.last_sim_ns = Some(state.sim_time_ns);
        let attitude = quat(&state.attitude_wxyz);
        // Failsafe: before the first setpoint, or when the newest one was computed from a state
        // older than the timeout, hold a level attitude at hover thrust.
        let sp = sp.filter(|sp| {
            let source_ns = sp.stamp.source_seq.saturating_mul(self.plant_dt_ns);
            state.sim_time_ns.saturating_sub(source_ns) <= self.setpoint_timeout_ns
        });
        self.stats.failsafe_cycles += u64::from(sp.is_none());
        let (attitude_sp, thrust, yaw_rate, speed, sp_seq) = match sp {
            Some(sp) => (
                quat(&sp.attitude_wxyz),
                sp.thrust_n,
                sp.yaw_rate_rad_s,
                sp.reference_speed_m_s,
                sp.stamp.seq,
            ),
            None => {
                let (_, _, yaw) = attitude.euler_angles();
                (
                    UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
                    self.hover_thrust_n,
                    0.0,
                    0.0,
                    NO_SEQ,
                )
            }
        };
        let out = self.ctrl.step(
            &InnerInput {
                attitude,
                body_rates_rad_s: Vector3::from(state.body_rates_rad_s),
                attitude_sp,
                thrust_sp_n: thrust,
                yaw_rate_sp_rad_s: yaw_rate,
                reference_speed_m_s: speed,
            },
            dt_s,
        );
        let code = match (out.status, sp.is_some()) {
            (InnerStatus::Ok, true) => status::OK,
            (InnerStatus::Ok, false) => status::NO_SETPOINT,
            (InnerStatus::SolverFallback, _) => status::SOLVER_FALLBACK,
            (InnerStatus::NonFinite, _) => status::NON_FINITE,
        };
        self.fallbacks += u64::from(out.status == InnerStatus::SolverFallback);
        self.non_finite += u64::from(out.status == InnerStatus::NonFinite);
        let alloc = self.alloc.allocate(&out.wrench);
        let w = out.wrench;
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
            rotor_speed_rad_s: alloc.rotor_speed_rad_s,
            wrench: [w.thrust_n, w.torque_nm.x, w.torque_nm.y, w.torque_nm.z],
            setpoint_seq: sp_seq,
            setpoint_source_publish_ns: sp.map_or(0, |sp| sp.stamp.source_publish_ns),
            controller: self.ctrl.variant().as_u32(),
            status: code,
            compute_ns: publish_ns - started,
        }
    }
}

/// Sets up and runs the process. Errors while cycling are reported (log line, FAILED status)
/// here and give `ExitCode::FAILURE`; setup errors are returned.
fn run(args: ProcessArgs) -> Result<ExitCode> {
    let scenario: InnerScenario = rig::config::load(&args.config)
        .with_context(|| format!("loading {}", args.config.display()))?;
    let mode = args.mode;
    rig::process::place("inner-loop", ProcessKind::Inner, &scenario, mode)
        .context("placing the inner loop")?;
    let v = &scenario.vehicle;
    let dt_s = 1.0 / f64::from(scenario.rates.inner_hz);
    let ctrl = InnerController::new(
        &scenario.inner,
        &AttitudeModel {
            inertia_kg_m2: Vector3::from(v.inertia_kg_m2),
        },
        dt_s,
    )
    .context("building the inner controller")?;
    let geometry = plant::scenario::geometry(&scenario);
    let alloc = Allocator::new(&geometry, v.min_rotor_speed_rad_s, v.max_rotor_speed_rad_s)
        .context("building the allocator")?
        .with_priority(scenario.inner.allocation.unwrap_or_default());
    let proc = Process::connect(ProcessKind::Inner, args).context("connecting to the rig")?;
    let lockstep = mode == Mode::Lockstep;
    let states = Inbox::<VehicleState>::open(
        &proc.node,
        names::STATE,
        Some(names::WAKE_INNER_STATE),
        LOOP_BUFFER,
    )?;
    let setpoints = Inbox::<AttitudeSetpoint>::open(
        &proc.node,
        names::SETPOINT,
        Some(names::WAKE_INNER_SETPOINT),
        LOOP_BUFFER,
    )?;
    let commands = Outbox::<MotorCommand>::open(
        &proc.node,
        names::MOTOR,
        Some(names::WAKE_PLANT_COMMAND),
        lockstep,
    )?;
    let variant = ctrl.variant().as_u32();
    let mut lp = Loop {
        ctrl,
        alloc,
        hover_thrust_n: v.mass_kg * v.gravity_m_s2,
        stats: CycleStats::default(),
        fallbacks: 0,
        non_finite: 0,
        seq: 0,
        last_sim_ns: None,
        dt_s,
        plant_dt_ns: scenario.rates.plant_period_ns(),
        setpoint_timeout_ns: scenario.failsafe.setpoint_timeout_ms * 1_000_000,
        inject: Injector::for_process(&scenario.inject, ProcessKind::Inner),
    };
    let start = proc
        .ready_and_wait_start(variant, Duration::from_secs(60))
        .context("waiting for the start command")?;
    // Everyone is up: connect the ports now rather than in the first cycles.
    states.connect()?;
    setpoints.connect()?;
    commands.connect()?;
    let result = if lockstep {
        run_lockstep(&proc, &scenario, &mut lp, &states, &setpoints, &commands)
    } else {
        run_realtime(
            &proc,
            &scenario,
            &mut lp,
            &states,
            &setpoints,
            &commands,
            start.epoch_ns,
        )
    };
    let sim = lp.last_sim_ns.unwrap_or(0);
    let counts = (lp.fallbacks, lp.non_finite);
    Ok(proc.finish(result.as_ref().err(), variant, &lp.stats, counts, sim)?)
}

fn run_lockstep(
    proc: &Process,
    s: &InnerScenario,
    lp: &mut Loop,
    states: &Inbox<VehicleState>,
    setpoints: &Inbox<AttitudeSetpoint>,
    commands: &Outbox<MotorCommand>,
) -> Result<()> {
    let (inner_ratio, outer_ratio) = (s.rates.inner_ratio(), s.rates.outer_ratio());
    let timeout_ms = s.lockstep.answer_timeout_ms;
    let mut setpoint: Option<AttitudeSetpoint> = None;
    let mut next_due = 0u64;
    let hop = &mut rig::stats::NsHistogram::new();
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
        if k % outer_ratio == 0 {
            // The outer loop is due at this state too: use the setpoint it computes from it.
            wait_for(
                setpoints,
                timeout_ms,
                "outer-loop",
                &format!("the setpoint for state {k}"),
                || proc.stop_requested(),
                |inbox| {
                    let mut answered = false;
                    inbox.drain(|sp, t| {
                        hop.record(t.saturating_sub(sp.stamp.publish_ns));
                        answered |= sp.stamp.source_seq == k;
                        lp.take_setpoint(sp, &mut setpoint);
                    })?;
                    Ok(answered.then_some(()))
                },
            )?;
        } else {
            setpoints.drain(|sp, t| {
                hop.record(t.saturating_sub(sp.stamp.publish_ns));
                lp.take_setpoint(sp, &mut setpoint);
            })?;
        }
        let started = now_ns();
        std::mem::swap(&mut lp.stats.hop_secondary, hop);
        let cmd = lp.compute(&state, received, setpoint.as_ref());
        std::mem::swap(&mut lp.stats.hop_secondary, hop);
        let cycle = k / inner_ratio;
        commands.publish(lp.inject.output(cycle, cmd))?;
        commands.wake()?;
        spin_for_ns(lp.inject.overrun_ns(cycle));
        lp.stats.record_lockstep(now_ns() - started);
        proc.maybe_report(
            cmd.controller,
            &lp.stats,
            lp.fallbacks,
            lp.non_finite,
            state.sim_time_ns,
        )?;
    }
}

fn run_realtime(
    proc: &Process,
    s: &InnerScenario,
    lp: &mut Loop,
    states: &Inbox<VehicleState>,
    setpoints: &Inbox<AttitudeSetpoint>,
    commands: &Outbox<MotorCommand>,
    epoch_ns: u64,
) -> Result<()> {
    let period_ns = 1_000_000_000 / u64::from(s.rates.inner_hz);
    let tolerance_ns = s.realtime.start_tolerance_us * 1000;
    let mut timer = CycleTimer::new(epoch_ns + s.realtime.inner_phase_us * 1000, period_ns);
    let mut state: Option<(VehicleState, u64)> = None;
    let mut setpoint: Option<AttitudeSetpoint> = None;
    loop {
        let tick = timer.wait();
        if proc.stop_requested()? {
            return Ok(());
        }
        if let Some(latest) = states.latest()? {
            state = Some(latest);
        }
        setpoints.drain(|sp, t| {
            lp.stats
                .hop_secondary
                .record(t.saturating_sub(sp.stamp.publish_ns));
            lp.take_setpoint(sp, &mut setpoint);
        })?;
        let Some((st, received)) = state else {
            continue;
        };
        if st.flags & state_flags::END_OF_RUN != 0 {
            return Ok(());
        }
        let cmd = lp.compute(&st, received, setpoint.as_ref());
        commands.publish(lp.inject.output(tick.index, cmd))?;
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
            cmd.controller,
            &lp.stats,
            lp.fallbacks,
            lp.non_finite,
            st.sim_time_ns,
        )?;
    }
}

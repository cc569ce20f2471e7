//! The rig's lockstep run in one process, without IPC: the plant, the outer loop and the inner
//! loop stepped in the order the processes' lockstep waits impose, each cycle through the same
//! per-cycle code as the executor ([`crate::stage`]'s `Cycles`: `dt` and its clamp, the
//! [`Cycle`](crate::stage::Cycle) handed to a stage, fault injection, the state stamps, the
//! accounting). What is left to write here is only the order, which in the processes is
//! implied by who waits for whom:
//!
//! 1. the plant builds and publishes state `k` (the last one, `k = steps`, ends the run and is
//!    answered by nobody);
//! 2. where the outer loop is due at `k` it answers first: the inner loop, due there too,
//!    waits for the setpoint computed from state `k` before it steps;
//! 3. where the inner loop is due at `k` it takes every setpoint published since its last
//!    cycle, then steps;
//! 4. the plant takes every command published since its last step (where the inner loop is
//!    due, it waits for the one computed from state `k`) and integrates step `k`.
//!
//! Where a process would wait for an answer that never comes (a stage that published nothing),
//! the run fails at once with the error the waiting process would report after its timeout.
//! Stamps and the compute statistics read the monotonic clock as the executor's do; nothing
//! waits on it, and no clock value reaches `trajectory.csv`. Every published message is handed
//! to the caller's `publish` in publication order, so a recorder sees what the supervisor's
//! does.

use crate::config::{Mode, Scenario};
use crate::error::RigError;
use crate::exec::now_ns;
use crate::ipc::PLANT_WAIT_FACTOR;
use crate::msg::{AttitudeSetpoint, MotorCommand, ProcessKind, VehicleState};
use crate::stage::{Cycles, Schedule, Source, Stage};
use crate::stats::CycleStats;

/// A message as it is published, in the order of publication.
#[derive(Debug, Clone, Copy)]
pub enum Published<'a> {
    /// The plant's state `k`.
    State(&'a VehicleState),
    /// The outer loop's setpoint.
    Setpoint(&'a AttitudeSetpoint),
    /// The inner loop's motor command.
    Command(&'a MotorCommand),
}

/// The lockstep schedules of the three processes, as their mains build them.
#[derive(Debug, Clone)]
pub struct Schedules {
    /// The plant's ([`Schedule::plant`]).
    pub plant: Schedule,
    /// The outer loop's ([`Schedule::outer`]).
    pub outer: Schedule,
    /// The inner loop's ([`Schedule::inner`]).
    pub inner: Schedule,
}

impl Schedules {
    /// The lockstep schedules of scenario `s`.
    pub fn lockstep<O, I>(s: &Scenario<O, I>) -> Self {
        Self {
            plant: Schedule::plant(s, Mode::Lockstep),
            outer: Schedule::outer(s, Mode::Lockstep, ProcessKind::Outer),
            inner: Schedule::inner(s, Mode::Lockstep, ProcessKind::Inner),
        }
    }
}

/// The statistics of each stage's cycles, as its process would report them.
#[derive(Debug, Clone)]
pub struct LockstepStats {
    /// The plant's steps.
    pub plant: CycleStats,
    /// The outer loop's cycles.
    pub outer: CycleStats,
    /// The inner loop's cycles.
    pub inner: CycleStats,
}

/// The error a lockstep process reports when its peer does not answer `what`.
fn no_answer(peer: &str, what: String, timeout_ms: u64) -> RigError {
    RigError::Timeout {
        peer: peer.to_owned(),
        what,
        timeout_ms,
    }
}

/// Runs `steps` plant steps (and the final state) of a lockstep run in this process: `plant`,
/// `outer` and `inner` on `schedules`, in the order of the module docs. `publish` sees every
/// state, setpoint and command as it is published; an error from it ends the run.
pub fn lockstep<P, O, I, E>(
    plant: &mut P,
    outer: &mut O,
    inner: &mut I,
    schedules: Schedules,
    steps: u64,
    mut publish: impl FnMut(Published<'_>) -> Result<(), E>,
) -> Result<LockstepStats, E>
where
    P: Source,
    O: Stage<Output = AttitudeSetpoint>,
    I: Stage<Output = MotorCommand>,
    E: From<RigError>,
{
    let mut pc = Cycles::new(schedules.plant);
    let mut oc = Cycles::new(schedules.outer);
    let mut ic = Cycles::new(schedules.inner);
    // What the inner loop's and the plant's inboxes hold between their cycles.
    let mut setpoints: Vec<AttitudeSetpoint> = Vec::new();
    let mut commands: Vec<MotorCommand> = Vec::new();
    for k in 0..=steps {
        let started_ns = now_ns();
        let state = pc.source_state(plant, (k, None), steps);
        publish(Published::State(&state))?;
        if k == steps {
            break;
        }
        let handoff_ns = now_ns();
        oc.observe(outer, &state);
        ic.observe(inner, &state);
        if oc.schedule.due(k) {
            let index = k / oc.schedule.ratio;
            let (started, out) = oc.step(outer, index, state, now_ns());
            if let Some(sp) = out {
                publish(Published::Setpoint(&sp))?;
                setpoints.push(sp);
            }
            oc.end(index, None, (started, 0), outer.counts());
        }
        if ic.schedule.due(k) {
            let mut answered = false;
            for sp in setpoints.drain(..) {
                answered |= sp.stamp.source_seq == k;
                ic.take_setpoint(inner, &sp, now_ns());
            }
            if ic.schedule.setpoint_due(k) && !answered {
                let timeout_ms = ic.schedule.answer_timeout_ms;
                let what = format!("the setpoint for state {k}");
                return Err(no_answer("outer-loop", what, timeout_ms).into());
            }
            let index = k / ic.schedule.ratio;
            let (started, out) = ic.step(inner, index, state, now_ns());
            if let Some(c) = out {
                publish(Published::Command(&c))?;
                commands.push(c);
            }
            ic.end(index, None, (started, 0), inner.counts());
        }
        let mut answered = false;
        for c in commands.drain(..) {
            answered |= c.stamp.source_seq == k;
            pc.take_command(plant, &c, now_ns());
        }
        if pc.schedule.due(k) && !answered {
            let timeout_ms = PLANT_WAIT_FACTOR * pc.schedule.answer_timeout_ms;
            let what = format!("the motor command for state {k}");
            return Err(no_answer("inner-loop", what, timeout_ms).into());
        }
        let waited_ns = now_ns().saturating_sub(handoff_ns);
        pc.integrate(plant, k, None, started_ns, waited_ns);
    }
    Ok(LockstepStats {
        plant: pc.into_stats(),
        outer: oc.into_stats(),
        inner: ic.into_stats(),
    })
}

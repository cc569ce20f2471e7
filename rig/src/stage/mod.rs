//! The one cycle every process runs, written once. A stage provides only its step, and its
//! step only the payload; the executor owns the rest: lockstep waits, the realtime timer, `dt`
//! from the simulation stamps and its clamp, the output's envelope ([`Envelope`]: sequence
//! number, stamps, compute time), hop / input-age / compute statistics (compute without the
//! waits), fault injection, publish and wake, status reports and the finish.
//!
//! Two shapes, after PX4's `ModuleBase` + `ScheduledWorkItem` (a module writes only its
//! `Run()`) and copper-rs's `CuTask` (`process(input, output)`; the runtime schedules and
//! times it):
//!
//! - a **loop** ([`Stage`], run by [`Executor::serve`]) answers plant states on its grid
//!   (every `ratio` plant steps): the inner loop, the outer loop and the bridge's modes. In
//!   lockstep it waits for the due state (and, where it reads setpoints, for the setpoint the
//!   outer loop computes from that state when the outer loop is due too); in realtime it wakes
//!   on its timer and takes the newest inputs.
//! - a **relay** (a [`Stage`] whose ports carry a [`Relay`]): the estimator, whose output stands
//!   in for the plant's states. It answers every state in order and wakes each loop on the
//!   steps it is due, as the plant does when no estimator runs.
//! - the **clock** ([`Source`], run by [`Executor::serve_source`]): the plant publishes state
//!   `k`, wakes the loops due at `k`, waits for the inner loop's answer where it is due (lockstep:
//!   always; realtime: within `realtime.plant_command_wait_us`) and integrates one step.
//!
//! Adding a stage: implement [`Stage`] (or [`Source`]), open its ports with a [`LoopPorts`]
//! constructor, pick its [`Schedule`] and call [`Executor::serve`]; the main stays a few lines.

use std::path::Path;
use std::process::ExitCode;
use std::time::Duration;

use crate::config::{EstimatorSection, Injector, Mode, Poison, Scenario};
use crate::error::{Result, RigError};
use crate::exec::{CycleTimer, Tick, now_ns, sleep_until_ns, spin_for_ns};
use crate::ipc::{
    Inbox, LOOP_BUFFER, LOOP_WAIT_FACTOR, Outbox, PLANT_WAIT_FACTOR, Payload, Wake, names,
    next_due_state, open_notifier, wait_for,
};
use crate::msg::{
    AttitudeSetpoint, CycleRecord, MotorCommand, NO_TIME, ProcessKind, Stamp, TIMING_BATCH,
    VehicleState, cycle_flags, state_flags,
};
use crate::process::Process;
use crate::stats::{CycleStats, RealtimeCycle};

mod cycles;
mod ports;

pub(crate) use cycles::Cycles;
pub use ports::{LoopPorts, Relay, states_topic};
use ports::{SourcePorts, SourceWake};

/// How long a process waits for the supervisor's start command.
const START_TIMEOUT: Duration = Duration::from_secs(60);

/// Poll interval of the plant's realtime command wait \[ns\]. The wait polls with short
/// absolute sleeps: an iceoryx2 event wait times out through `SO_RCVTIMEO`, which the kernel
/// rounds up to a whole jiffy (measured: a 300 µs wait took 1.1 ms).
const COMMAND_POLL_NS: u64 = 5_000;

/// A stage's counters, reported as `fallbacks` and `non_finite` in its status.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    /// Steps that fell back (a solver fallback, a peer that did not answer).
    pub fallbacks: u64,
    /// Inputs rejected or outputs held for a non-finite value.
    pub non_finite: u64,
}

/// What one cycle of a loop works on.
#[derive(Debug, Clone, Copy)]
pub struct Cycle {
    /// Cycle index: the state's sequence number over the loop's ratio (lockstep) or the
    /// timer's index (realtime). Faults are injected by it.
    pub index: u64,
    /// The plant state this cycle answers, as the loops sense it
    /// ([`VehicleState::as_sensed`]).
    pub state: VehicleState,
    /// When the state was received \[ns\].
    pub received_ns: u64,
    /// When the step started, after every wait \[ns\] (for the output's `compute_ns`).
    pub started_ns: u64,
    /// Time step \[s\]: the simulated time since the previous cycle's state, clamped to
    /// `[0.5, 2]` design periods (PX4 style); the design period on the first cycle.
    pub dt_s: f64,
    /// Realtime: load of the previous cycle in ‰ of the period (0 in lockstep).
    pub load_permille: u16,
}

impl Cycle {
    /// The stamp of an output computed in this cycle: sequence `seq`, published now, from
    /// this cycle's state.
    pub fn stamp(&self, seq: u64) -> Stamp {
        Stamp {
            seq,
            publish_ns: now_ns(),
            source_seq: self.state.stamp.seq,
            source_publish_ns: self.state.stamp.publish_ns,
        }
    }
}

/// The envelope of a stage's output, which the executor fills in before it publishes it: a stage
/// returns only its payload, with a default stamp and compute time.
pub trait Envelope {
    /// Seals the message computed in `cycle` as the `seq`-th output of its stage: its stamp
    /// (sequence, publish time now, the state it answers) and, where it carries one, its
    /// compute time since the cycle started.
    fn seal(&mut self, cycle: &Cycle, seq: u64);
}

impl Envelope for AttitudeSetpoint {
    fn seal(&mut self, cycle: &Cycle, seq: u64) {
        self.stamp = cycle.stamp(seq);
        self.compute_ns = self.stamp.publish_ns.saturating_sub(cycle.started_ns);
    }
}

impl Envelope for MotorCommand {
    fn seal(&mut self, cycle: &Cycle, seq: u64) {
        self.stamp = cycle.stamp(seq);
        self.compute_ns = self.stamp.publish_ns.saturating_sub(cycle.started_ns);
    }
}

/// A relay's output stands in for the plant's state: it keeps the plant's stamp.
impl Envelope for VehicleState {
    fn seal(&mut self, _cycle: &Cycle, _seq: u64) {}
}

/// A loop: it answers plant states with one output per cycle.
pub trait Stage {
    /// What it publishes.
    type Output: Payload + Poison + Envelope;

    /// The controller code it reports in its status.
    fn variant(&self) -> u32;

    /// One step on `cycle`; `None` publishes nothing this cycle. `stats` is for the counters
    /// only the stage knows (failsafe cycles).
    fn step(&mut self, cycle: &Cycle, stats: &mut CycleStats) -> Option<Self::Output>;

    /// A state received, as the stage sees it ([`VehicleState::as_sensed`]): every one, in
    /// order, whether the stage is due on it or not, just before the step on a due one. A
    /// stage slower than the plant that filters its input reads the states between its steps
    /// here (the outer loop's observer on a noisy state); the others ignore them.
    fn observe(&mut self, _state: &VehicleState) {}

    /// Takes an attitude setpoint received at `received_ns` (stages with setpoint ports).
    fn take_setpoint(&mut self, _sp: &AttitudeSetpoint, _received_ns: u64) {}

    /// Realtime: a tick before the first plant state arrived.
    fn idle(&mut self) {}

    /// The plant's last state (END_OF_RUN) arrived: what to publish in answer, if anything
    /// (a stage whose output stands in for the plant's states forwards it, so that its readers
    /// end too).
    fn end_of_run(&mut self, _state: &VehicleState) -> Option<Self::Output> {
        None
    }

    /// Its counters.
    fn counts(&self) -> Counts;

    /// After the last cycle, before the final report: writes the stage's own run files into
    /// `run_dir`.
    fn stop(&mut self, _run_dir: &Path) -> std::io::Result<()> {
        Ok(())
    }
}

/// The clock: the plant. The executor stamps, publishes and wakes; the source builds the state,
/// takes commands and integrates.
pub trait Source {
    /// The state at simulated time `sim_ns` (the executor fills its stamp and END_OF_RUN).
    fn state(&mut self, sim_ns: u64) -> VehicleState;

    /// Takes a motor command received at `received_ns`.
    fn take_command(&mut self, command: &MotorCommand, received_ns: u64, stats: &mut CycleStats);

    /// Integrates step `k` (from `sim_ns`).
    fn step(&mut self, k: u64, sim_ns: u64, stats: &mut CycleStats);

    /// Its counters (the executor adds the realtime commands that missed their window to
    /// `fallbacks`).
    fn counts(&self) -> Counts;
}

/// When a loop runs, from the scenario and its role.
#[derive(Debug, Clone)]
pub struct Schedule {
    /// Lockstep or realtime.
    pub mode: Mode,
    /// Plant steps per cycle (the plant: per inner-loop cycle).
    pub ratio: u64,
    /// Lockstep, loops that read setpoints: plant steps per outer-loop cycle. At a state on
    /// that grid the loop waits for the setpoint computed from it.
    pub setpoint_ratio: u64,
    /// Realtime period \[ns\].
    pub period_ns: u64,
    /// Realtime phase after the epoch \[ns\].
    pub phase_ns: u64,
    /// Realtime start tolerance \[ns\].
    pub tolerance_ns: u64,
    /// Design time step \[s\] (the centre of the `dt` clamp).
    pub dt_s: f64,
    /// `lockstep.answer_timeout_ms`.
    pub answer_timeout_ms: u64,
    /// The plant in realtime: how long it waits for the inner loop's command at a step the
    /// inner loop is due (`realtime.plant_command_wait_us`) \[ns\]; 0 elsewhere.
    pub command_wait_ns: u64,
    /// Faults to inject.
    pub inject: Injector,
    /// The plant: an estimator stands between it and the loops (it wakes the estimator on
    /// every step instead of the loops on theirs).
    pub estimator: bool,
}

impl Schedule {
    fn on_grid<O, I>(s: &Scenario<O, I>, mode: Mode, kind: ProcessKind, hz: u32) -> Self {
        Self {
            mode,
            ratio: 1,
            setpoint_ratio: s.rates.outer_ratio(),
            period_ns: 1_000_000_000 / u64::from(hz),
            phase_ns: 0,
            tolerance_ns: s.realtime.start_tolerance_us * 1000,
            dt_s: 1.0 / f64::from(hz),
            answer_timeout_ms: s.lockstep.answer_timeout_ms,
            command_wait_ns: 0,
            inject: Injector::for_process(&s.inject, kind),
            estimator: false,
        }
    }

    /// The estimator's: every plant step, halfway between the plant's publish and the inner
    /// loop's phase.
    pub fn estimator<O, I>(s: &Scenario<O, I>, mode: Mode) -> Self {
        Self {
            phase_ns: s.realtime.inner_phase_us * 500,
            ..Self::on_grid(s, mode, ProcessKind::Estimator, s.rates.plant_hz)
        }
    }

    /// On the inner loop's grid (the inner loop, the bridge in its place), injecting the
    /// faults of `kind`.
    pub fn inner<O, I>(s: &Scenario<O, I>, mode: Mode, kind: ProcessKind) -> Self {
        Self {
            ratio: s.rates.inner_ratio(),
            phase_ns: s.realtime.inner_phase_us * 1000,
            ..Self::on_grid(s, mode, kind, s.rates.inner_hz)
        }
    }

    /// On the outer loop's grid (the outer loop, the bridge in its place).
    pub fn outer<O, I>(s: &Scenario<O, I>, mode: Mode, kind: ProcessKind) -> Self {
        Self {
            ratio: s.rates.outer_ratio(),
            phase_ns: s.realtime.outer_phase_us * 1000,
            ..Self::on_grid(s, mode, kind, s.rates.outer_hz)
        }
    }

    /// The plant's: every plant step. `ratio` is the inner loop's (the steps at which the
    /// plant waits for its command) and `setpoint_ratio` the outer loop's (the steps at which
    /// it wakes it).
    pub fn plant<O, I>(s: &Scenario<O, I>, mode: Mode) -> Self {
        let command_wait_ns = match mode {
            Mode::Lockstep => 0,
            Mode::Realtime => s.realtime.plant_command_wait_us * 1000,
        };
        Self {
            ratio: s.rates.inner_ratio(),
            command_wait_ns,
            estimator: EstimatorSection::runs(s.estimator.as_ref()),
            ..Self::on_grid(s, mode, ProcessKind::Plant, s.rates.plant_hz)
        }
    }

    fn lockstep(&self) -> bool {
        self.mode == Mode::Lockstep
    }

    /// Plant step `k` is on this schedule's grid: a loop answers it; the plant waits there for
    /// the inner loop's command and wakes the inner loop.
    pub fn due(&self, k: u64) -> bool {
        k.is_multiple_of(self.ratio)
    }

    /// Plant step `k` is on the outer loop's grid: the plant wakes the outer loop, and a loop
    /// that reads setpoints waits (lockstep) for the one computed from state `k`.
    pub fn setpoint_due(&self, k: u64) -> bool {
        k.is_multiple_of(self.setpoint_ratio)
    }
}

/// Runs one process's cycles and accounts for them.
#[derive(Debug)]
pub struct Executor<'p> {
    proc: &'p Process,
    cycles: Cycles,
    /// The plant in realtime: states whose command missed the wait window.
    late_answers: u64,
}

impl<'p> Executor<'p> {
    /// An executor for `proc` on `schedule`.
    pub fn new(proc: &'p Process, schedule: Schedule) -> Self {
        Self {
            proc,
            cycles: Cycles::traced(schedule),
            late_answers: 0,
        }
    }

    /// The statistics so far.
    pub fn stats(&self) -> &CycleStats {
        self.cycles.stats()
    }

    /// Runs a loop: READY, the start command, the cycles until the plant's last state (or an
    /// error), the stage's [`Stage::stop`], the final report and the exit code.
    pub fn serve<S: Stage>(
        mut self,
        stage: &mut S,
        ports: &LoopPorts<S::Output>,
    ) -> Result<ExitCode> {
        let start = self
            .proc
            .ready_and_wait_start(stage.variant(), START_TIMEOUT)?;
        // Everyone is up: connect the ports now rather than in the first cycles.
        self.proc.connect_reports()?;
        ports.states.connect()?;
        if let Some(sp) = &ports.setpoints {
            sp.connect()?;
        }
        ports.output.connect()?;
        let mut result = if self.cycles.schedule.lockstep() {
            self.lockstep(stage, ports)
        } else {
            self.realtime(stage, ports, start.epoch_ns)
        };
        let stopped = stage
            .stop(&self.proc.args.run_dir)
            .map_err(|e| RigError::Io {
                what: format!("writing the run files of {}", self.proc.kind.name()),
                source: e,
            });
        if result.is_ok() {
            result = stopped;
        }
        let sim_ns = self.cycles.last_sim_ns.unwrap_or(0);
        self.finish(result, stage.variant(), stage.counts(), sim_ns)
    }

    /// Publishes the kept cycle records once there are at least `min`.
    fn publish_records(&mut self, min: usize) -> Result<()> {
        match self.cycles.take_records(min) {
            Some(records) => self.proc.publish_timing(&records),
            None => Ok(()),
        }
    }

    fn finish(
        mut self,
        mut result: Result<()>,
        variant: u32,
        c: Counts,
        sim_ns: u64,
    ) -> Result<ExitCode> {
        // The last records before the final report, so the supervisor has them when it stops.
        let published = self.publish_records(1);
        if result.is_ok() {
            result = published;
        }
        let counts = (c.fallbacks + self.late_answers, c.non_finite);
        self.proc.finish(
            result.as_ref().err(),
            variant,
            self.cycles.stats(),
            counts,
            sim_ns,
        )
    }

    fn report(&self, variant: u32, c: Counts, sim_ns: u64) -> Result<()> {
        let fallbacks = c.fallbacks + self.late_answers;
        self.proc.maybe_report(
            variant,
            self.cycles.stats(),
            fallbacks,
            c.non_finite,
            sim_ns,
        )
    }

    fn lockstep<S: Stage>(&mut self, stage: &mut S, ports: &LoopPorts<S::Output>) -> Result<()> {
        if ports.relay.is_some() {
            return self.lockstep_every_state(stage, ports);
        }
        let ratio = self.cycles.schedule.ratio;
        let timeout_ms = self.cycles.schedule.answer_timeout_ms;
        let proc = self.proc;
        let mut next_due = 0u64;
        loop {
            let cycles = &mut self.cycles;
            let (state, received) = next_due_state(
                &ports.states,
                ratio,
                next_due,
                timeout_ms,
                || proc.stop_requested(),
                |st| cycles.observe(stage, st),
            )?;
            if state.flags & state_flags::END_OF_RUN != 0 {
                return self.end_of_run(stage, ports, &state);
            }
            let k = state.stamp.seq;
            next_due = k + 1;
            if let Some(inbox) = &ports.setpoints {
                let due = self.cycles.schedule.setpoint_due(k).then_some(k);
                self.take_setpoints(stage, inbox, due)?;
            }
            self.cycle(stage, ports, k / ratio, (state, received), None)?;
        }
    }

    /// Lockstep for a stage whose output stands in for the plant's states (the estimator): it
    /// answers every state, in order, however many the plant published since it last woke (the
    /// plant waits only where a loop is due, so it may be a few steps ahead). Lockstep
    /// publishers never drop, so none is missed and the run stays deterministic.
    fn lockstep_every_state<S: Stage>(
        &mut self,
        stage: &mut S,
        ports: &LoopPorts<S::Output>,
    ) -> Result<()> {
        let timeout_ms = self.cycles.schedule.answer_timeout_ms;
        let proc = self.proc;
        let mut next_due = 0u64;
        let mut batch: Vec<(VehicleState, u64)> = Vec::with_capacity(LOOP_BUFFER);
        loop {
            let mut pending = std::mem::take(&mut batch);
            wait_for(
                &ports.states,
                LOOP_WAIT_FACTOR * timeout_ms,
                "plant",
                format_args!("the next state"),
                || proc.stop_requested(),
                |inbox| {
                    inbox.drain(|st, t| {
                        if st.stamp.seq >= next_due {
                            pending.push((*st, t));
                        }
                    })?;
                    Ok((!pending.is_empty()).then_some(()))
                },
            )?;
            for &(state, received) in &pending {
                if state.flags & state_flags::END_OF_RUN != 0 {
                    return self.end_of_run(stage, ports, &state);
                }
                let k = state.stamp.seq;
                next_due = k + 1;
                self.cycle(stage, ports, k, (state, received), None)?;
            }
            pending.clear();
            batch = pending;
        }
    }

    fn realtime<S: Stage>(
        &mut self,
        stage: &mut S,
        ports: &LoopPorts<S::Output>,
        epoch_ns: u64,
    ) -> Result<()> {
        let start_ns = epoch_ns + self.cycles.schedule.phase_ns;
        let mut timer = CycleTimer::new(start_ns, self.cycles.schedule.period_ns);
        let mut state: Option<(VehicleState, u64)> = None;
        loop {
            let tick = timer.wait();
            if self.proc.stop_requested()? {
                return Ok(());
            }
            let cycles = &mut self.cycles;
            ports.states.drain(|st, t| {
                cycles.observe(stage, st);
                state = Some((*st, t));
            })?;
            if let Some(inbox) = &ports.setpoints {
                self.take_setpoints(stage, inbox, None)?;
            }
            let Some(input) = state else {
                stage.idle();
                continue;
            };
            if input.0.flags & state_flags::END_OF_RUN != 0 {
                return self.end_of_run(stage, ports, &input.0);
            }
            self.cycle(stage, ports, tick.index, input, Some(tick))?;
        }
    }

    /// Takes every setpoint received so far. With `due = Some(k)` (lockstep, the outer loop
    /// is due at state `k`) it waits until the one computed from state `k` arrived.
    fn take_setpoints<S: Stage>(
        &mut self,
        stage: &mut S,
        inbox: &Inbox<AttitudeSetpoint>,
        due: Option<u64>,
    ) -> Result<()> {
        let cycles = &mut self.cycles;
        let timeout_ms = cycles.schedule.answer_timeout_ms;
        let mut take = |inbox: &Inbox<AttitudeSetpoint>| {
            let mut answered = false;
            inbox.drain(|sp, t| {
                answered |= Some(sp.stamp.source_seq) == due;
                cycles.take_setpoint(stage, sp, t);
            })?;
            Ok(answered.then_some(()))
        };
        let Some(k) = due else {
            return take(inbox).map(|_| ());
        };
        let proc = self.proc;
        wait_for(
            inbox,
            timeout_ms,
            "outer-loop",
            format_args!("the setpoint for state {k}"),
            || proc.stop_requested(),
            take,
        )
    }

    /// The plant's last state: publishes the stage's answer to it, if it has one, and wakes
    /// its readers.
    fn end_of_run<S: Stage>(
        &mut self,
        stage: &mut S,
        ports: &LoopPorts<S::Output>,
        state: &VehicleState,
    ) -> Result<()> {
        if let Some(out) = stage.end_of_run(state) {
            ports.output.publish(out)?;
            match &ports.relay {
                Some(relay) => relay.wake(state.stamp.seq, true)?,
                None => ports.output.wake()?,
            }
        }
        Ok(())
    }

    /// One step of a loop on `input` (state, receive time), then publish, inject, account and
    /// report.
    fn cycle<S: Stage>(
        &mut self,
        stage: &mut S,
        ports: &LoopPorts<S::Output>,
        index: u64,
        (state, received_ns): (VehicleState, u64),
        tick: Option<Tick>,
    ) -> Result<()> {
        let (started_ns, out) = self.cycles.step(stage, index, state, received_ns);
        let mut handed_off_ns = 0;
        if let Some(out) = out {
            ports.output.publish(out)?;
            // Lockstep: the peer woken may run at once on this core; its time is not ours.
            let wake_ns = now_ns();
            match &ports.relay {
                Some(relay) => relay.wake(state.stamp.seq, false)?,
                None => ports.output.wake()?,
            }
            handed_off_ns = now_ns().saturating_sub(wake_ns);
        }
        self.cycles
            .end(index, tick, (started_ns, handed_off_ns), stage.counts());
        self.publish_records(TIMING_BATCH)?;
        self.report(stage.variant(), stage.counts(), state.sim_time_ns)
    }

    /// Runs the plant: READY, the start command, `steps + 1` states (the last one marked
    /// END_OF_RUN), the final report and the exit code.
    pub fn serve_source<S: Source>(mut self, source: &mut S, steps: u64) -> Result<ExitCode> {
        let node = &self.proc.node;
        let lockstep = self.cycles.schedule.lockstep();
        let ports = SourcePorts {
            states: Outbox::open(node, names::STATE, None, lockstep)?,
            wake: if self.cycles.schedule.estimator {
                SourceWake::Estimator(Box::new(open_notifier(node, names::WAKE_ESTIMATOR)?))
            } else {
                SourceWake::Loops(Box::new(Relay {
                    inner: open_notifier(node, names::WAKE_INNER_STATE)?,
                    outer: open_notifier(node, names::WAKE_OUTER_STATE)?,
                    inner_ratio: self.cycles.schedule.ratio,
                    outer_ratio: self.cycles.schedule.setpoint_ratio,
                }))
            },
            commands: Inbox::open(
                node,
                names::MOTOR,
                Some(names::WAKE_PLANT_COMMAND),
                LOOP_BUFFER,
            )?,
        };
        let start = self.proc.ready_and_wait_start(0, START_TIMEOUT)?;
        self.proc.connect_reports()?;
        ports.states.connect()?;
        ports.commands.connect()?;
        let result = self.clock(source, &ports, steps, start.epoch_ns);
        let sim_ns = *result.as_ref().unwrap_or(&0);
        self.finish(result.map(|_| ()), 0, source.counts(), sim_ns)
    }

    /// The plant's cycles; returns the simulated time reached \[ns\].
    fn clock<S: Source>(
        &mut self,
        source: &mut S,
        ports: &SourcePorts,
        steps: u64,
        epoch_ns: u64,
    ) -> Result<u64> {
        let dt_ns = self.cycles.schedule.period_ns;
        let lockstep = self.cycles.schedule.lockstep();
        // a stall of more than the loops' common period (the outer loop's: a whole number of
        // inner periods) slips the simulated clock by whole such periods
        let mut timer =
            CycleTimer::catching_up(epoch_ns, dt_ns, self.cycles.schedule.setpoint_ratio);
        for k in 0..=steps {
            let tick = (!lockstep).then(|| timer.wait());
            let started_ns = tick.map_or_else(now_ns, |t| t.woke_ns);
            let sim_ns = k * dt_ns;
            let state = self.cycles.source_state(source, (k, tick), steps);
            ports.states.publish(state)?;
            // From here until the commands are taken the plant hands the core to the loops it
            // wakes and waits for their answer: not its compute time.
            let handoff_ns = now_ns();
            // The plant wakes each loop only on the steps where it is due.
            let end = k == steps;
            let inner_due = self.cycles.schedule.due(k);
            match &ports.wake {
                SourceWake::Loops(loops) => loops.wake(k, end)?,
                // the estimator wakes the loops with its estimate of this state
                SourceWake::Estimator(estimator) => estimator.notify()?,
            }
            if end {
                return Ok(sim_ns);
            }
            // the command window is on the grid: a cycle that started late waits less, so that
            // one late wake-up does not make the next cycle late as well
            let window_ns = tick.map_or(started_ns, |t| t.scheduled_ns);
            self.take_commands(source, &ports.commands, k, inner_due, window_ns)?;
            let waited_ns = now_ns().saturating_sub(handoff_ns);
            if self.proc.stop_requested()? {
                return Err(RigError::Stopped);
            }
            self.cycles
                .integrate(source, k, tick, started_ns, waited_ns);
            self.publish_records(TIMING_BATCH)?;
            self.report(0, source.counts(), sim_ns)?;
        }
        Ok(steps * dt_ns)
    }

    /// Takes the motor commands received so far; where the inner loop is due at `k`, waits
    /// for the one computed from state `k` (lockstep: until it comes; realtime: up to
    /// `realtime.plant_command_wait_us` after `window_ns`, the cycle's scheduled start; a later
    /// one is applied at the next step and counted).
    fn take_commands<S: Source>(
        &mut self,
        source: &mut S,
        commands: &Inbox<MotorCommand>,
        k: u64,
        inner_due: bool,
        window_ns: u64,
    ) -> Result<()> {
        let lockstep = self.cycles.schedule.lockstep();
        let wait_ns = self.cycles.schedule.command_wait_ns;
        let timeout_ms = self.cycles.schedule.answer_timeout_ms;
        let cycles = &mut self.cycles;
        let mut answered = false;
        if !inner_due || (!lockstep && wait_ns == 0) {
            return drain_commands(cycles, source, commands, k, &mut answered);
        }
        if lockstep {
            // Lockstep: time advances only once the inner loop answered this state.
            let proc = self.proc;
            wait_for(
                commands,
                PLANT_WAIT_FACTOR * timeout_ms,
                "inner-loop",
                format_args!("the motor command for state {k}"),
                || proc.stop_requested(),
                |inbox| {
                    drain_commands(cycles, source, inbox, k, &mut answered)?;
                    Ok(answered.then_some(()))
                },
            )?;
        } else {
            let deadline = window_ns + wait_ns;
            loop {
                drain_commands(cycles, source, commands, k, &mut answered)?;
                let now = now_ns();
                if answered || now >= deadline {
                    break;
                }
                sleep_until_ns((now + COMMAND_POLL_NS).min(deadline));
            }
            self.late_answers += u64::from(!answered);
        }
        Ok(())
    }
}

/// Hands every received motor command to `source`; sets `answered` once the one computed from
/// state `k` is among them.
fn drain_commands<S: Source>(
    cycles: &mut Cycles,
    source: &mut S,
    inbox: &Inbox<MotorCommand>,
    k: u64,
    answered: &mut bool,
) -> Result<()> {
    inbox.drain(|c, t| {
        cycles.take_command(source, c, t);
        *answered |= c.stamp.source_seq == k;
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const PERIOD_NS: u64 = 1_000_000;

    /// A realtime schedule of 1 ms cycles (also `cycles.rs`'s tests').
    pub(super) fn realtime() -> Schedule {
        Schedule {
            mode: Mode::Realtime,
            ratio: 1,
            setpoint_ratio: 1,
            period_ns: PERIOD_NS,
            phase_ns: 0,
            tolerance_ns: 200_000,
            dt_s: 1e-3,
            answer_timeout_ms: 100,
            command_wait_ns: 0,
            inject: Injector::default(),
            estimator: false,
        }
    }

    #[test]
    fn every_cycle_due_has_one_record_of_what_it_recorded() {
        let mut c = Cycles::traced(realtime());
        // A grid far ahead of the clock: no cycle can overrun while the test runs.
        let t0 = now_ns() + 10_000_000_000;
        let tick = |index: u64, late_ns: u64| Tick {
            index,
            scheduled_ns: t0 + index * PERIOD_NS,
            woke_ns: t0 + index * PERIOD_NS + late_ns,
        };
        let counts = |fallbacks| Counts {
            fallbacks,
            non_finite: 0,
        };
        // cycle 0: on time, with a hop and an input age, and a fallback
        c.stats.hop.record(5_000);
        c.stats.input_age.record(7_000);
        let t = tick(0, 1_000);
        c.end(0, Some(t), (t.woke_ns, 0), counts(1));
        // cycle 1: 300 µs late (tolerance 200 µs), nothing received, no new fallback
        let t = tick(1, 300_000);
        c.end(1, Some(t), (t.woke_ns, 0), counts(1));
        // cycles 2 and 3 skipped by the timer; cycle 4 in failsafe
        c.stats.failsafe_cycles += 1;
        let t = tick(4, 1_000);
        c.end(4, Some(t), (t.woke_ns, 0), counts(1));

        let r = c.take_records(1).expect("records kept");
        assert_eq!(
            r.iter().map(|r| r.cycle).collect::<Vec<_>>(),
            [0, 1, 2, 3, 4]
        );
        assert_eq!(r.len() as u64, c.stats().cycles, "one record per cycle due");
        assert_eq!((r[0].hop_ns, r[0].input_age_ns), (5_000, 7_000));
        assert_eq!(r[0].flags, cycle_flags::FALLBACK);
        assert_eq!((r[1].hop_ns, r[1].e2e_ns), (NO_TIME, NO_TIME));
        assert_eq!(r[1].flags, cycle_flags::LATE_START);
        assert_eq!(r[1].late_ns, 300_000);
        for s in &r[2..4] {
            assert_eq!(s.flags, cycle_flags::SKIPPED);
            assert_eq!(s.scheduled_ns, t0 + s.cycle * PERIOD_NS);
        }
        assert_eq!(r[4].flags, cycle_flags::FAILSAFE);
        assert!(c.take_records(1).is_none(), "taken once");
        // An untraced executor keeps nothing.
        let mut plain = Cycles::new(realtime());
        plain.end(0, Some(tick(0, 0)), (t0, 0), counts(0));
        assert!(plain.take_records(1).is_none());
    }
}

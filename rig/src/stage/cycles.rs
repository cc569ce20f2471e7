//! The part of a cycle that touches no port, written once for the processes' executor and
//! the one-process run ([`crate::inproc`]).

use super::*;

/// What a process does each cycle apart from its ports, written once: `dt` from the stamps and
/// its clamp, the [`Cycle`] handed to a stage, fault injection, the plant's state stamps, and
/// the accounting of compute against waits. The processes' [`Executor`] runs its cycles through
/// it between its waits, publishes and wakes; [`crate::inproc`] runs the same calls in the
/// lockstep order in one process.
#[derive(Debug)]
pub(crate) struct Cycles {
    pub(crate) schedule: Schedule,
    pub(super) stats: CycleStats,
    pub(super) last_sim_ns: Option<u64>,
    pub(super) load_permille: u16,
    /// Simulated time of the state the current cycle works on \[ns\].
    pub(super) cycle_sim_ns: u64,
    /// The per-cycle records, where they are kept ([`Cycles::traced`]).
    pub(super) trace: Option<Trace>,
    /// Outputs sealed so far: the sequence number of the next.
    pub(super) sealed: u64,
}

/// The per-cycle records of a process not yet published, and what its statistics held after
/// the previous cycle: a value recorded since belongs to this cycle.
#[derive(Debug, Default)]
pub(super) struct Trace {
    pub(super) records: Vec<CycleRecord>,
    pub(super) marks: Marks,
}

/// Counters of [`CycleStats`] and [`Counts`] after a cycle.
#[derive(Debug, Default, Clone, Copy)]
pub(super) struct Marks {
    pub(super) input_age: u64,
    pub(super) hop: u64,
    pub(super) hop_secondary: u64,
    e2e: u64,
    pub(super) late_starts: u64,
    pub(super) skipped: u64,
    pub(super) failsafe: u64,
    pub(super) counts: Counts,
}

impl Marks {
    pub(super) fn of(stats: &CycleStats, counts: Counts) -> Self {
        Self {
            input_age: stats.input_age.recorded(),
            hop: stats.hop.recorded(),
            hop_secondary: stats.hop_secondary.recorded(),
            e2e: stats.e2e.recorded(),
            late_starts: stats.late_starts,
            skipped: stats.skipped_cycles,
            failsafe: stats.failsafe_cycles,
            counts,
        }
    }
}

/// The cycle a step is known by, in its record and when an injected fault is looked up: the
/// timer's grid index in realtime (the one `misses.csv` names; the plant's step index falls
/// behind it where a stall slipped the simulated clock, and the cycles the timer skipped are
/// counted on the grid), the step's own index in lockstep.
fn grid_cycle(index: u64, tick: Option<Tick>) -> u64 {
    tick.map_or(index, |t| t.index)
}

impl Cycles {
    /// No cycle run yet on `schedule`.
    pub(crate) fn new(schedule: Schedule) -> Self {
        Self {
            schedule,
            stats: CycleStats::default(),
            last_sim_ns: None,
            load_permille: 0,
            cycle_sim_ns: 0,
            trace: None,
            sealed: 0,
        }
    }

    /// As [`Cycles::new`], keeping a [`CycleRecord`] of every cycle for [`Cycles::take_records`].
    pub(crate) fn traced(schedule: Schedule) -> Self {
        Self {
            trace: Some(Trace {
                records: Vec::with_capacity(2 * TIMING_BATCH),
                marks: Marks::default(),
            }),
            ..Self::new(schedule)
        }
    }

    /// The records kept since the last call, once there are at least `min` of them.
    pub(crate) fn take_records(&mut self, min: usize) -> Option<Vec<CycleRecord>> {
        let trace = self.trace.as_mut()?;
        (trace.records.len() >= min.max(1)).then(|| std::mem::take(&mut trace.records))
    }

    /// The statistics so far.
    pub(crate) fn stats(&self) -> &CycleStats {
        &self.stats
    }

    /// The statistics, once the cycles are over.
    pub(crate) fn into_stats(self) -> CycleStats {
        self.stats
    }

    /// A loop's step `index` on `state` received at `received_ns`: records the hop and the
    /// input age, builds the [`Cycle`] and runs the stage. Returns when the step started and
    /// the output as it is to be published: sealed ([`Envelope`]), then poisoned where a
    /// `nan-output` fault is injected.
    pub(crate) fn step<S: Stage>(
        &mut self,
        stage: &mut S,
        index: u64,
        state: VehicleState,
        received_ns: u64,
    ) -> (u64, Option<S::Output>) {
        let started_ns = now_ns();
        let published = state.stamp.publish_ns;
        self.stats.hop.record(received_ns.saturating_sub(published));
        self.stats
            .input_age
            .record(started_ns.saturating_sub(published));
        let dt_s = self.dt_s(state.sim_time_ns);
        self.cycle_sim_ns = state.sim_time_ns;
        let cycle = Cycle {
            index,
            // the loops see what they sense (`[sensing]`); the recorder keeps the truth
            state: state.as_sensed(),
            received_ns,
            started_ns,
            dt_s,
            load_permille: self.load_permille,
        };
        let out = stage.step(&cycle, &mut self.stats).map(|mut o| {
            o.seal(&cycle, self.sealed);
            self.sealed += 1;
            self.schedule.inject.output(index, o)
        });
        (started_ns, out)
    }

    /// Shows `stage` a state it received ([`Stage::observe`]), as it sees it.
    pub(crate) fn observe<S: Stage>(&mut self, stage: &mut S, state: &VehicleState) {
        stage.observe(&state.as_sensed());
    }

    /// Hands a setpoint received at `received_ns` to `stage` and records its hop.
    pub(crate) fn take_setpoint<S: Stage>(
        &mut self,
        stage: &mut S,
        sp: &AttitudeSetpoint,
        received_ns: u64,
    ) {
        self.stats
            .hop_secondary
            .record(received_ns.saturating_sub(sp.stamp.publish_ns));
        stage.take_setpoint(sp, received_ns);
    }

    /// The end of cycle `index` that started at `started_ns` and spent `waited_ns` handing the
    /// core to a peer, with the stage's counters after it: the injected overrun, then the
    /// accounting.
    pub(crate) fn end(
        &mut self,
        index: u64,
        tick: Option<Tick>,
        (started_ns, waited_ns): (u64, u64),
        counts: Counts,
    ) {
        let cycle = grid_cycle(index, tick);
        spin_for_ns(self.schedule.inject.overrun_ns(cycle));
        let ended_ns = self.account(tick, started_ns, waited_ns);
        self.trace(cycle, tick, (started_ns, ended_ns, waited_ns), counts);
    }

    /// The plant's state `k` of a run of `steps` steps, as it is published now in the cycle of
    /// `tick` (realtime): built by the source at `k` plant periods, the last one marked
    /// END_OF_RUN, stamped, poisoned where a `nan-output` fault is injected.
    pub(crate) fn source_state<S: Source>(
        &mut self,
        source: &mut S,
        (k, tick): (u64, Option<Tick>),
        steps: u64,
    ) -> VehicleState {
        let mut state = source.state(k * self.schedule.period_ns);
        if k == steps {
            state.flags |= state_flags::END_OF_RUN;
        }
        let publish_ns = now_ns();
        state.stamp = Stamp {
            seq: k,
            publish_ns,
            source_seq: k,
            source_publish_ns: publish_ns,
        };
        self.schedule.inject.output(grid_cycle(k, tick), state)
    }

    /// Hands a motor command received at `received_ns` to the plant.
    pub(crate) fn take_command<S: Source>(
        &mut self,
        source: &mut S,
        command: &MotorCommand,
        received_ns: u64,
    ) {
        source.take_command(command, received_ns, &mut self.stats);
    }

    /// Integrates plant step `k`; with the injected overrun and the accounting of a step that
    /// started at `started_ns` (`tick` in realtime) and waited `waited_ns` for the loops.
    pub(crate) fn integrate<S: Source>(
        &mut self,
        source: &mut S,
        k: u64,
        tick: Option<Tick>,
        started_ns: u64,
        waited_ns: u64,
    ) {
        self.cycle_sim_ns = k * self.schedule.period_ns;
        source.step(k, self.cycle_sim_ns, &mut self.stats);
        let counts = source.counts();
        self.end(k, tick, (started_ns, waited_ns), counts);
    }

    /// `dt` from the simulated time since the previous cycle, clamped around the design period.
    pub(super) fn dt_s(&mut self, sim_ns: u64) -> f64 {
        let design = self.schedule.dt_s;
        let dt = match self.last_sim_ns {
            Some(last) if sim_ns > last => {
                ((sim_ns - last) as f64 * 1e-9).clamp(0.5 * design, 2.0 * design)
            }
            _ => design,
        };
        self.last_sim_ns = Some(sim_ns);
        dt
    }

    /// Records a cycle that started at `started_ns` and spent `waited_ns` waiting for (or
    /// handing the core to) a peer: that time counts against the deadline, not as compute.
    /// Returns when the cycle ended.
    pub(super) fn account(&mut self, tick: Option<Tick>, started_ns: u64, waited_ns: u64) -> u64 {
        let ended_ns = now_ns();
        let Some(t) = tick else {
            let compute = ended_ns
                .saturating_sub(started_ns)
                .saturating_sub(waited_ns);
            self.stats.record_lockstep(compute);
            return ended_ns;
        };
        let period_ns = self.schedule.period_ns;
        let busy = ended_ns.saturating_sub(t.woke_ns);
        self.load_permille = (busy * 1000 / period_ns).min(1000) as u16;
        let timing = RealtimeCycle {
            cycle: t.index,
            scheduled_ns: t.scheduled_ns,
            started_ns: t.woke_ns,
            ended_ns,
            waited_ns,
        };
        self.stats
            .record_realtime_cycle(&timing, period_ns, self.schedule.tolerance_ns);
        ended_ns
    }

    /// Keeps the record of cycle `index` ([`grid_cycle`]; and of the cycles the timer skipped
    /// before it) from what the accounting and the stage recorded since the previous cycle.
    pub(super) fn trace(
        &mut self,
        index: u64,
        tick: Option<Tick>,
        (started_ns, ended_ns, waited_ns): (u64, u64, u64),
        counts: Counts,
    ) {
        let Some(trace) = self.trace.as_mut() else {
            return;
        };
        // A realtime cycle starts when its timer woke it, as the accounting has it.
        let started_ns = tick.map_or(started_ns, |t| t.woke_ns);
        let stats = &self.stats;
        let m = trace.marks;
        let period_ns = self.schedule.period_ns;
        let scheduled_ns = tick.map_or(started_ns, |t| t.scheduled_ns);
        let skipped = stats.skipped_cycles - m.skipped;
        for i in (1..=skipped).rev() {
            trace.records.push(CycleRecord {
                cycle: index.saturating_sub(i),
                scheduled_ns: scheduled_ns.saturating_sub(i * period_ns),
                input_age_ns: NO_TIME,
                hop_ns: NO_TIME,
                hop_secondary_ns: NO_TIME,
                e2e_ns: NO_TIME,
                flags: cycle_flags::SKIPPED,
                ..CycleRecord::default()
            });
        }
        let mut flags = 0;
        let set = |flags: &mut u32, on: bool, bit: u32| *flags |= if on { bit } else { 0 };
        set(
            &mut flags,
            stats.late_starts > m.late_starts,
            cycle_flags::LATE_START,
        );
        set(
            &mut flags,
            tick.is_some() && ended_ns > scheduled_ns + period_ns,
            cycle_flags::OVERRUN,
        );
        set(
            &mut flags,
            stats.failsafe_cycles > m.failsafe,
            cycle_flags::FAILSAFE,
        );
        set(
            &mut flags,
            counts.fallbacks > m.counts.fallbacks,
            cycle_flags::FALLBACK,
        );
        set(
            &mut flags,
            counts.non_finite > m.counts.non_finite,
            cycle_flags::NON_FINITE,
        );
        trace.records.push(CycleRecord {
            cycle: index,
            sim_time_ns: self.cycle_sim_ns,
            scheduled_ns,
            started_ns,
            compute_ns: ended_ns
                .saturating_sub(started_ns)
                .saturating_sub(waited_ns),
            late_ns: started_ns.saturating_sub(scheduled_ns),
            input_age_ns: stats.input_age.last_after(m.input_age).unwrap_or(NO_TIME),
            hop_ns: stats.hop.last_after(m.hop).unwrap_or(NO_TIME),
            hop_secondary_ns: stats
                .hop_secondary
                .last_after(m.hop_secondary)
                .unwrap_or(NO_TIME),
            e2e_ns: stats.e2e.last_after(m.e2e).unwrap_or(NO_TIME),
            flags,
            reserved: 0,
        });
        trace.marks = Marks::of(stats, counts);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// GIVEN a realtime plant whose step index fell behind the timer's grid (a stall made the
    /// timer jump, which slips the simulated clock)
    /// THEN each cycle is recorded once, by its grid index, and the cycles the timer skipped
    /// are recorded between (before, they took the step index, which named cycles again).
    #[test]
    fn a_step_behind_the_grid_is_recorded_once_by_its_grid_cycle() {
        let mut c = Cycles::traced(crate::stage::tests::realtime());
        let start = now_ns();
        for (step, grid) in [(0, 0), (1, 1), (2, 2), (3, 3), (4, 24), (5, 25)] {
            let scheduled_ns = start + grid * 1_000_000;
            let tick = Tick {
                index: grid,
                scheduled_ns,
                woke_ns: scheduled_ns,
            };
            c.end(step, Some(tick), (scheduled_ns, 0), Counts::default());
        }
        let records = c.take_records(1).unwrap_or_default();
        let cycles: Vec<u64> = records.iter().map(|r| r.cycle).collect();
        assert_eq!(cycles, (0..=25).collect::<Vec<_>>());
        let skipped = |r: &&CycleRecord| r.flags & cycle_flags::SKIPPED != 0;
        assert_eq!(records.iter().filter(skipped).count(), 20);
    }
}

//! Per-cycle timing statistics: compute time, start lateness, input age, hop and end-to-end
//! latency, kept in HDR histograms and summarised as [`Percentiles`].

use hdrhistogram::Histogram;

use crate::msg::Percentiles;

/// Highest value a histogram tracks \[ns\] (60 s); larger values saturate.
const MAX_NS: u64 = 60_000_000_000;

/// One HDR histogram of nanosecond values (3 significant digits), and the last value recorded
/// (for the per-cycle records).
///
/// The histogram is `None` only if hdrhistogram rejected the constant bounds, which its
/// documented preconditions (low ≥ 1, high ≥ 2·low, sigfig ≤ 5) rule out; recording then only
/// keeps the last value instead of panicking.
#[derive(Debug, Clone)]
pub struct NsHistogram {
    hist: Option<Histogram<u64>>,
    recorded: u64,
    last_ns: u64,
}

impl Default for NsHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl NsHistogram {
    /// An empty histogram.
    pub fn new() -> Self {
        Self {
            hist: Histogram::new_with_bounds(1, MAX_NS, 3).ok(),
            recorded: 0,
            last_ns: 0,
        }
    }

    /// Records one value \[ns\], saturating at 60 s.
    pub fn record(&mut self, ns: u64) {
        self.recorded += 1;
        self.last_ns = ns;
        if let Some(h) = &mut self.hist {
            h.saturating_record(ns.min(MAX_NS));
        }
    }

    /// The last value recorded, if any was after the first `mark` values \[ns\].
    pub fn last_after(&self, mark: u64) -> Option<u64> {
        (self.recorded > mark).then_some(self.last_ns)
    }

    /// How many values were recorded (the `mark` of [`NsHistogram::last_after`]).
    pub fn recorded(&self) -> u64 {
        self.recorded
    }

    /// Number of values recorded.
    pub fn len(&self) -> u64 {
        self.hist.as_ref().map_or(0, Histogram::len)
    }

    /// True if nothing was recorded.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// p50 / p90 / p99 / p99.9 / max.
    pub fn percentiles(&self) -> Percentiles {
        match &self.hist {
            Some(h) if !h.is_empty() => Percentiles {
                count: h.len(),
                p50_ns: h.value_at_quantile(0.50),
                p90_ns: h.value_at_quantile(0.90),
                p99_ns: h.value_at_quantile(0.99),
                p999_ns: h.value_at_quantile(0.999),
                max_ns: h.max(),
            },
            _ => Percentiles::default(),
        }
    }

    /// Non-empty buckets as `(value_ns, count)`, for plots and JSON.
    pub fn buckets(&self) -> Vec<(u64, u64)> {
        self.hist
            .as_ref()
            .map(|h| {
                h.iter_recorded()
                    .map(|v| (v.value_iterated_to(), v.count_at_value()))
                    .collect()
            })
            .unwrap_or_default()
    }
}

/// Why a realtime cycle missed its deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, strum::IntoStaticStr)]
#[strum(serialize_all = "kebab-case")]
pub enum MissKind {
    /// It started later than the tolerance after its scheduled time.
    LateStart,
    /// Its work ended after its period.
    Overrun,
    /// Both.
    #[strum(serialize = "late-start+overrun")]
    LateStartAndOverrun,
    /// It never ran: the process was more than a period behind and the timer skipped it.
    Skipped,
}

impl MissKind {
    /// Name as in `misses.csv`.
    pub fn name(self) -> &'static str {
        self.into()
    }
}

/// One deadline miss, for `misses.csv`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Miss {
    /// Cycle index.
    pub cycle: u64,
    /// Why.
    pub kind: MissKind,
    /// When the cycle was due \[ns\].
    pub scheduled_ns: u64,
    /// When it started \[ns\] (0 if skipped).
    pub started_ns: u64,
    /// When its work ended \[ns\] (0 if skipped).
    pub ended_ns: u64,
}

/// Statistics of one process's cycles.
#[derive(Debug, Clone, Default)]
pub struct CycleStats {
    /// Cycles due: the cycles run and, in realtime, the ones the timer skipped (so that every
    /// miss rate has the same denominator).
    pub cycles: u64,
    /// Cycles whose work ended after the period, or that started later than the tolerance.
    pub deadline_misses: u64,
    /// Of those, late starts.
    pub late_starts: u64,
    /// Of those, cycles the timer skipped because the process was more than a period behind.
    pub skipped_cycles: u64,
    /// Cycles spent in a failsafe (stale input).
    pub failsafe_cycles: u64,
    /// Compute time per cycle.
    pub compute: NsHistogram,
    /// Start lateness (realtime only).
    pub lateness: NsHistogram,
    /// Age of the newest input when the cycle started.
    pub input_age: NsHistogram,
    /// Hop latency (publish → receive) of the main input.
    pub hop: NsHistogram,
    /// Hop latency of the second input (the inner loop's setpoints).
    pub hop_secondary: NsHistogram,
    /// State-to-actuation latency through the inner loop (plant only).
    pub e2e: NsHistogram,
    /// State-to-actuation latency through the outer and inner loops (plant only).
    pub e2e_outer: NsHistogram,
    /// The first misses, kept for the report (bounded).
    pub misses: Vec<Miss>,
    /// Index of the cycle expected next (realtime), to notice skipped cycles; `None` before
    /// the first cycle (a restarted process joins the grid at a later index).
    next_cycle: Option<u64>,
}

/// The times of one realtime cycle, for [`CycleStats::record_realtime_cycle`] \[ns\].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RealtimeCycle {
    /// Cycle index on the timer's grid.
    pub cycle: u64,
    /// When it was due.
    pub scheduled_ns: u64,
    /// When it started.
    pub started_ns: u64,
    /// When its work ended.
    pub ended_ns: u64,
    /// Time it spent waiting for a peer (not compute).
    pub waited_ns: u64,
}

/// At most this many individual misses are kept per process.
pub const MAX_KEPT_MISSES: usize = 10_000;

impl CycleStats {
    /// Records a lockstep cycle: compute time only (there are no deadlines).
    pub fn record_lockstep(&mut self, compute_ns: u64) {
        self.cycles += 1;
        self.compute.record(compute_ns);
    }

    /// The non-empty histograms with their names in `histograms.json`.
    pub fn named_histograms(&self) -> Vec<(&'static str, &NsHistogram)> {
        [
            ("compute", &self.compute),
            ("lateness", &self.lateness),
            ("input_age", &self.input_age),
            ("hop", &self.hop),
            ("setpoint_hop", &self.hop_secondary),
            ("e2e", &self.e2e),
            ("e2e_outer", &self.e2e_outer),
        ]
        .into_iter()
        .filter(|(_, h)| !h.is_empty())
        .collect()
    }

    fn keep(&mut self, miss: Miss) {
        self.deadline_misses += 1;
        if self.misses.len() < MAX_KEPT_MISSES {
            self.misses.push(miss);
        }
    }

    /// Records a realtime cycle due at `scheduled_ns` with period `period_ns`, started at
    /// `started_ns` and finished at `ended_ns`; returns true if it is a deadline miss. Cycle
    /// indices between the previous cycle and this one were skipped: each is a miss and a cycle.
    pub fn record_realtime(
        &mut self,
        cycle: u64,
        scheduled_ns: u64,
        started_ns: u64,
        ended_ns: u64,
        period_ns: u64,
        start_tolerance_ns: u64,
    ) -> bool {
        let timing = RealtimeCycle {
            cycle,
            scheduled_ns,
            started_ns,
            ended_ns,
            waited_ns: 0,
        };
        self.record_realtime_cycle(&timing, period_ns, start_tolerance_ns)
    }

    /// As [`CycleStats::record_realtime`], for a cycle that spent `t.waited_ns` of its time
    /// waiting for a peer: the wait counts against the deadline but not as compute.
    pub fn record_realtime_cycle(
        &mut self,
        t: &RealtimeCycle,
        period_ns: u64,
        start_tolerance_ns: u64,
    ) -> bool {
        let RealtimeCycle {
            cycle,
            scheduled_ns,
            started_ns,
            ended_ns,
            waited_ns,
        } = *t;
        for skipped in self.next_cycle.unwrap_or(cycle)..cycle {
            self.cycles += 1;
            self.skipped_cycles += 1;
            self.keep(Miss {
                cycle: skipped,
                kind: MissKind::Skipped,
                scheduled_ns: scheduled_ns.saturating_sub((cycle - skipped) * period_ns),
                started_ns: 0,
                ended_ns: 0,
            });
        }
        self.next_cycle = Some(self.next_cycle.map_or(cycle + 1, |n| n.max(cycle + 1)));
        self.cycles += 1;
        let late = started_ns.saturating_sub(scheduled_ns);
        self.lateness.record(late);
        self.compute.record(
            ended_ns
                .saturating_sub(started_ns)
                .saturating_sub(waited_ns),
        );
        let late_start = late > start_tolerance_ns;
        let overrun = ended_ns > scheduled_ns + period_ns;
        if late_start {
            self.late_starts += 1;
        }
        let kind = match (late_start, overrun) {
            (true, true) => MissKind::LateStartAndOverrun,
            (true, false) => MissKind::LateStart,
            (false, true) => MissKind::Overrun,
            (false, false) => return false,
        };
        self.keep(Miss {
            cycle,
            kind,
            scheduled_ns,
            started_ns,
            ended_ns,
        });
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn miss_kinds_are_named_as_in_misses_csv() {
        let names = [
            MissKind::LateStart,
            MissKind::Overrun,
            MissKind::LateStartAndOverrun,
            MissKind::Skipped,
        ]
        .map(MissKind::name);
        assert_eq!(
            names,
            ["late-start", "overrun", "late-start+overrun", "skipped"]
        );
    }

    #[test]
    fn percentiles_of_a_known_series() {
        let mut h = NsHistogram::new();
        for v in 1..=1000u64 {
            h.record(v * 1000);
        }
        let p = h.percentiles();
        assert_eq!(p.count, 1000);
        // 3 significant digits: values are exact to within 0.1 %.
        let near = |a: u64, b: u64| (a as f64 - b as f64).abs() <= b as f64 * 1e-3;
        assert!(near(p.p50_ns, 500_000), "{p:?}");
        assert!(near(p.p90_ns, 900_000), "{p:?}");
        assert!(near(p.p99_ns, 990_000), "{p:?}");
        assert!(near(p.p999_ns, 999_000), "{p:?}");
        assert!(near(p.max_ns, 1_000_000), "{p:?}");
    }

    #[test]
    fn overruns_and_late_starts_are_counted_exactly() {
        let mut s = CycleStats::default();
        let period = 1_000_000;
        for k in 0..100u64 {
            let sched = k * period;
            let (start, end) = match k {
                10 | 20 => (sched + 10, sched + 1_500_000), // overrun
                30 => (sched + 300_000, sched + 310_000),   // late start past 200 µs
                _ => (sched + 10, sched + 50_000),
            };
            s.record_realtime(k, sched, start, end, period, 200_000);
        }
        assert_eq!(s.cycles, 100);
        assert_eq!(s.deadline_misses, 3);
        assert_eq!(s.late_starts, 1);
        assert_eq!(
            s.misses
                .iter()
                .map(|m| (m.cycle, m.kind))
                .collect::<Vec<_>>(),
            vec![
                (10, MissKind::Overrun),
                (20, MissKind::Overrun),
                (30, MissKind::LateStart)
            ]
        );
    }

    #[test]
    fn skipped_cycles_are_misses() {
        let mut s = CycleStats::default();
        let period = 1_000_000;
        // The first cycle may have any index (a process restarted mid-run joins late).
        for k in [7u64, 8, 11, 12] {
            let sched = k * period;
            s.record_realtime(k, sched, sched + 10, sched + 100, period, 200_000);
        }
        // Four cycles ran and two were skipped: six were due, two of them missed (one
        // denominator for every rate).
        assert_eq!(s.cycles, 6);
        assert_eq!(s.skipped_cycles, 2);
        assert_eq!(s.deadline_misses, 2);
        let skipped: Vec<_> = s.misses.iter().map(|m| (m.cycle, m.scheduled_ns)).collect();
        assert_eq!(skipped, vec![(9, 9 * period), (10, 10 * period)]);
        assert!(s.misses.iter().all(|m| m.kind == MissKind::Skipped));
        assert_eq!(
            s.compute.len(),
            4,
            "only the cycles that ran have a compute time"
        );
    }

    #[test]
    fn a_wait_for_a_peer_is_not_compute() {
        let mut s = CycleStats::default();
        let t = RealtimeCycle {
            cycle: 0,
            scheduled_ns: 0,
            started_ns: 10_000,
            ended_ns: 510_000,
            waited_ns: 400_000,
        };
        assert!(!s.record_realtime_cycle(&t, 1_000_000, 200_000));
        let c = s.compute.percentiles();
        assert!((99_900..=100_100).contains(&c.max_ns), "{c:?}");
    }
}

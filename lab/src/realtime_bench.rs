//! `rig bench realtime`: the rig's late starts in a realtime run against a bare timer's,
//! measured at the same time on the same cores.
//!
//! While the scenario runs in realtime, one thread per rig process (plant, inner loop, outer
//! loop) sleeps on the same absolute-deadline timer the processes use
//! ([`rig::exec::CycleTimer`], `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`), pinned to
//! that process's core with its period and phase after the run's epoch (the same wake-up
//! instants: a stall of the machine meets both alike) at one SCHED_FIFO priority above it
//! (so that it never waits for the process's own work), and does no work — what
//! cyclictest measures, with the rig's own timer and lateness rule (a start later than
//! `realtime.start_tolerance_us`), and its catch-up rule: the plant's baseline never skips a
//! cycle, as the plant does not, so that a stall longer than a period costs both the same
//! late starts; the loops' baselines skip, as the loops do. What the rig adds to what the
//! machine gives a bare timer is the difference of the two late-start rates; the machine's
//! steal time over the run (`/proc/stat`) says how much of it the hypervisor took. Written by
//! hand rather than with cyclictest (rt-tests) because the baseline must use the rig's timer,
//! grids, cores, priorities and catch-up rule exactly, and run inside the same measurement
//! window. Cycle by cycle, the rig's late starts (`misses.csv`) whose baseline, due at the same
//! instant, started on time are listed (`rig_late_alone`): what the rig adds, event by event.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;

use anyhow::{Context, Result, bail};
use serde_json::{Value, json};

use rig::config::Mode;
use rig::exec::{CycleTimer, pin_to_core, rate_monotonic_priority, setup_realtime};
use rig::msg::ProcessKind;

use supervisor::run::FullScenario;
use supervisor::summary::Summary;

/// The processes a baseline timer stands beside.
const KINDS: [ProcessKind; 3] = [ProcessKind::Plant, ProcessKind::Inner, ProcessKind::Outer];

/// One bare timer's wake-ups: (scheduled ns, start lateness ns, cycles skipped before it).
type Ticks = Vec<(u64, u64, u64)>;

/// A bare timer's thread: its wake-ups, and whether SCHED_FIFO was refused it.
type Timer = JoinHandle<Result<(Ticks, bool)>>;

/// What one bare timer saw over the rig's window.
#[derive(Debug, Clone, Copy, Default)]
struct TimerCount {
    /// Cycles due (skipped ones included).
    cycles: u64,
    /// Cycles that started later than the tolerance.
    late_starts: u64,
    /// Cycles skipped because the timer was more than a period late.
    skipped: u64,
    /// Largest start lateness, ns.
    max_late_ns: u64,
}

impl TimerCount {
    /// The wake-ups scheduled in `[from_ns, to_ns)` (the rig's cycles: its grid from the
    /// epoch for the run's duration), counted with lateness rule `tolerance_ns`.
    fn within(ticks: &Ticks, from_ns: u64, to_ns: u64, tolerance_ns: u64) -> Self {
        let mut c = Self::default();
        for &(_, late, skipped) in ticks.iter().filter(|t| (from_ns..to_ns).contains(&t.0)) {
            c.cycles += 1 + skipped;
            c.skipped += skipped;
            c.max_late_ns = c.max_late_ns.max(late);
            if late > tolerance_ns {
                c.late_starts += 1;
            }
        }
        c
    }
}

/// Aggregate CPU counters of `/proc/stat`'s first line: (steal, total) in clock ticks.
fn cpu_ticks() -> Option<(u64, u64)> {
    let text = std::fs::read_to_string("/proc/stat").ok()?;
    let line = text.lines().find(|l| l.starts_with("cpu "))?;
    let v: Vec<u64> = line
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .collect();
    // user nice system idle iowait irq softirq steal [guest guest_nice: inside user/nice]
    let steal = *v.get(7)?;
    Some((steal, v.iter().take(8).sum()))
}

/// The 1-minute load average of `/proc/loadavg`.
pub(crate) fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// The baseline timer's SCHED_FIFO priority beside a process at `process`: one above, so that
/// at the instant both wake the bare timer takes the core first, for the microsecond it needs,
/// and never waits for the process's work (at equal priority the outer loop's baseline waited
/// for the MPC step whenever the outer loop woke first, and 18–82 % of its cycles were late).
/// SCHED_OTHER stays SCHED_OTHER.
fn baseline_priority(process: i32) -> i32 {
    if process == 0 {
        0
    } else {
        (process + 1).min(99)
    }
}

/// The cycle grid of one rig process, which its baseline timer runs on.
#[derive(Debug, Clone, Copy)]
struct Grid {
    core: usize,
    priority: i32,
    period_ns: u64,
    /// After the run's epoch, as the process's `realtime.*_phase_us`.
    phase_ns: u64,
    /// The timer catches up, as the plant's, slipping a stall longer than this many periods
    /// by whole such periods (a stall makes the cycles it caught up late too, and each
    /// counts); `None`: it skips what it missed, as the loops'.
    catch_up: Option<u64>,
    /// Wake-ups to make room for before the first: the run's, with a margin.
    capacity: usize,
}

/// A bare timer on `grid` from the run's epoch (set in `epoch` once START is sent; until then
/// it waits) until `stop`: its wake-ups, and whether the system refused part of the realtime
/// setup. On the process's own grid it wakes at the same instants the process does, so a
/// stall of the machine meets both alike.
fn bare_timer(grid: Grid, epoch: &AtomicU64, stop: &AtomicBool) -> Result<(Ticks, bool)> {
    let Grid {
        core,
        priority,
        period_ns,
        phase_ns,
        catch_up,
        capacity,
    } = grid;
    pin_to_core(core).with_context(|| format!("pinning a baseline timer to core {core}"))?;
    let refused = setup_realtime(priority)
        .notes
        .iter()
        .any(|n| n.contains("refused"));
    // Every page of the record written before the run: a record that grew during it would
    // reallocate at each power of two of wake-ups, and the timer, a priority above the
    // process beside it, would hold that process up while it copied (the plant's cycles
    // 16384 and 32768 started 260-300 µs late behind it, its own wake-ups on time).
    let mut ticks = vec![(0, 0, 0); capacity];
    ticks.clear();
    let epoch_ns = loop {
        match epoch.load(Ordering::Acquire) {
            0 if stop.load(Ordering::Relaxed) => return Ok((ticks, refused)),
            0 => std::thread::sleep(std::time::Duration::from_millis(1)),
            e => break e,
        }
    };
    let start_ns = epoch_ns + phase_ns;
    let mut timer = match catch_up {
        Some(slip) => CycleTimer::catching_up(start_ns, period_ns, slip),
        None => CycleTimer::new(start_ns, period_ns),
    };
    let mut expected = 0;
    while !stop.load(Ordering::Relaxed) {
        let tick = timer.wait();
        ticks.push((
            tick.scheduled_ns,
            tick.lateness_ns(),
            tick.index.saturating_sub(expected),
        ));
        expected = tick.index + 1;
    }
    Ok((ticks, refused))
}

fn per_10k(events: u64, cycles: u64) -> f64 {
    if cycles == 0 {
        f64::NAN
    } else {
        1e4 * events as f64 / cycles as f64
    }
}

/// Runs the benchmark for `seconds` of scenario `scenario` (default: the embedded calm
/// helix); prints a table and returns it as JSON.
pub fn realtime(scenario: Option<&Path>, seconds: f64) -> Result<Value> {
    if !(seconds.is_finite() && seconds > 0.0) {
        bail!("--seconds = {seconds}: allowed is a positive number of seconds");
    }
    let (s, file, dir) = bench_scenario(scenario, seconds)?;
    let tolerance_ns = s.realtime.start_tolerance_us * 1000;
    let stop = Arc::new(AtomicBool::new(false));
    let epoch = Arc::new(AtomicU64::new(0));
    let (load_before, ticks_before) = (load_average(), cpu_ticks());
    let timers = start_timers(&s, seconds, &epoch, &stop)?;
    let run = supervisor::run::run(&supervisor::run::RunOptions {
        epoch: Some(Arc::clone(&epoch)),
        ..supervisor::run::RunOptions::quiet(file, Mode::Realtime, dir.join("run"))
    });
    stop.store(true, Ordering::Relaxed);
    let ticks: Vec<(Ticks, bool)> = timers
        .into_iter()
        .map(|t| match t.join() {
            Ok(r) => r,
            Err(_) => bail!("a baseline timer thread panicked"),
        })
        .collect::<Result<_>>()?;
    let (run_dir, ok) = run?;
    if !ok {
        bail!("the realtime rig run failed; see {}", run_dir.display());
    }
    let (load_after, ticks_after) = (load_average(), cpu_ticks());
    let steal_percent = match (ticks_before, ticks_after) {
        (Some((s0, t0)), Some((s1, t1))) if t1 > t0 => {
            100.0 * s1.saturating_sub(s0) as f64 / (t1 - t0) as f64
        }
        _ => f64::NAN,
    };
    let summary = Summary::read(&run_dir)?;
    // the bare timers over the rig's own window: its grid from the epoch, for the duration
    // and the plant periods its timer skipped (a stall slips the simulated clock: the plant
    // runs every step, later), the rig's start-up, which the processes do not time, left out
    let plant_slip_ns = summary.timing.plant.as_ref().map_or(0, |p| {
        p.skipped_cycles * 1_000_000_000 / u64::from(summary.rates_hz.plant.max(1))
    });
    let window = (
        summary.epoch_ns,
        summary.epoch_ns + (summary.duration_s * 1e9) as u64 + plant_slip_ns,
    );
    let (rig_rate, bare_rate, per_process) = per_process(&summary, &ticks, window, tolerance_ns)?;
    let alone = late_alone(&run_dir, &ticks, window, tolerance_ns);
    println!(
        "all: rig {rig_rate:.2} late starts per 10 000 cycles, bare timer {bare_rate:.2}; steal {steal_percent:.2} % of CPU time; load average {} -> {}",
        load_before.map_or("?".into(), |l| format!("{l:.2}")),
        load_after.map_or("?".into(), |l| format!("{l:.2}")),
    );
    Ok(json!({
        "scenario": summary.scenario,
        "seconds": seconds,
        "start_tolerance_us": s.realtime.start_tolerance_us,
        "rig_late_starts_per_10k": rig_rate,
        "baseline_late_starts_per_10k": bare_rate,
        "processes": per_process,
        "rig_late_alone": alone,
        "steal_percent": steal_percent,
        "load_average_before": load_before,
        "load_average_after": load_after,
        "run_dir": run_dir,
    }))
}

/// The bench's scenario: `scenario` (or the default) for `seconds`, written into a directory
/// of its own in the temporary directory; returns the scenario, its file and that directory.
fn bench_scenario(
    scenario: Option<&Path>,
    seconds: f64,
) -> Result<(FullScenario, PathBuf, PathBuf)> {
    let (s, text, origin) = supervisor::run::load_scenario(scenario, &[])?;
    let mut doc: toml::Table = text
        .parse()
        .with_context(|| format!("{}: re-reading the scenario", origin.display()))?;
    if let Some(run) = doc.get_mut("run").and_then(toml::Value::as_table_mut) {
        run.insert("duration_s".into(), toml::Value::Float(seconds));
    }
    let dir = std::env::temp_dir().join(format!("quadrig-bench-realtime-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let file = dir.join("scenario.toml");
    std::fs::write(&file, toml::to_string(&doc)?)
        .with_context(|| format!("writing {}", file.display()))?;
    Ok((s, file, dir))
}

/// One bare timer per rig process on its grid (core, period, phase, priority and catch-up
/// rule), sized for a run of `seconds`, counting from `epoch` until `stop`.
fn start_timers(
    s: &FullScenario,
    seconds: f64,
    epoch: &Arc<AtomicU64>,
    stop: &Arc<AtomicBool>,
) -> Result<Vec<Timer>> {
    let rt = &s.realtime;
    let periods = [
        s.rates.plant_period_ns(),
        1_000_000_000 / u64::from(s.rates.inner_hz),
        1_000_000_000 / u64::from(s.rates.outer_hz),
    ];
    let cores = [rt.plant_core, rt.inner_core, rt.outer_core];
    let phases = [0, rt.inner_phase_us * 1000, rt.outer_phase_us * 1000];
    (0..KINDS.len())
        .map(|i| {
            let (stop, epoch) = (Arc::clone(stop), Arc::clone(epoch));
            let kind = KINDS[i];
            let grid = Grid {
                core: cores[i],
                priority: baseline_priority(rate_monotonic_priority(rt.fifo_priority, kind)),
                period_ns: periods[i],
                phase_ns: phases[i],
                catch_up: (kind == ProcessKind::Plant).then(|| s.rates.outer_ratio()),
                // the run and its start-up and shut-down, at this grid's rate
                capacity: ((seconds + 30.0) * 1e9 / periods[i] as f64) as usize,
            };
            std::thread::Builder::new()
                .name(format!("bare-timer-{}", kind.name()))
                .spawn(move || bare_timer(grid, &epoch, &stop))
        })
        .collect::<std::io::Result<_>>()
        .context("starting the baseline timers")
}

/// The rig's late starts per process against its bare timer's over `window`, printed as a
/// table; returns the rates of all processes together (rig, bare timer) and the table as JSON.
fn per_process(
    summary: &Summary,
    ticks: &[(Ticks, bool)],
    window: (u64, u64),
    tolerance_ns: u64,
) -> Result<(f64, f64, serde_json::Map<String, Value>)> {
    println!(
        "{:<12} {:>9} {:>12} {:>9} {:>12} {:>14} {:>14}",
        "process",
        "rig cyc",
        "rig late/10k",
        "bare cyc",
        "bare late/10k",
        "rig skipped",
        "bare max [us]"
    );
    let (mut rig_late, mut rig_cycles, mut bare_late, mut bare_cycles) = (0, 0, 0, 0);
    let mut table = serde_json::Map::new();
    for (kind, (t, refused)) in KINDS.iter().zip(ticks) {
        let c = TimerCount::within(t, window.0, window.1, tolerance_ns);
        let Some(p) = summary.timing.get(*kind) else {
            bail!("the run's summary has no timing for {}", kind.name());
        };
        rig_late += p.late_starts;
        rig_cycles += p.cycles;
        bare_late += c.late_starts;
        bare_cycles += c.cycles;
        let (r, b) = (
            per_10k(p.late_starts, p.cycles),
            per_10k(c.late_starts, c.cycles),
        );
        println!(
            "{:<12} {:>9} {:>12.2} {:>9} {:>12.2} {:>14} {:>14.1}",
            kind.name(),
            p.cycles,
            r,
            c.cycles,
            b,
            p.skipped_cycles,
            c.max_late_ns as f64 / 1000.0
        );
        table.insert(
            kind.name().into(),
            json!({
                "rig_cycles": p.cycles,
                "rig_late_starts": p.late_starts,
                "rig_skipped_cycles": p.skipped_cycles,
                "rig_late_starts_per_10k": r,
                "baseline_cycles": c.cycles,
                "baseline_late_starts": c.late_starts,
                "baseline_skipped_cycles": c.skipped,
                "baseline_late_starts_per_10k": b,
                "baseline_max_late_us": c.max_late_ns as f64 / 1000.0,
                "baseline_realtime_refused": refused,
            }),
        );
    }
    Ok((
        per_10k(rig_late, rig_cycles),
        per_10k(bare_late, bare_cycles),
        table,
    ))
}

/// Cycle by cycle, per process: the rig's late starts (`misses.csv` of `run_dir`) whose
/// baseline, due at the same instant, was not late; the first few are printed.
fn late_alone(
    run_dir: &Path,
    ticks: &[(Ticks, bool)],
    window: (u64, u64),
    tolerance_ns: u64,
) -> serde_json::Map<String, Value> {
    let misses = match supervisor::report::read_misses(&run_dir.join("misses.csv")) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("note: {e:#}: the rig's late starts are not paired cycle by cycle");
            Vec::new()
        }
    };
    let mut alone = serde_json::Map::new();
    for (kind, (t, _)) in KINDS.iter().zip(ticks) {
        let late: std::collections::HashMap<u64, u64> =
            t.iter().map(|&(at, late, _)| (at, late)).collect();
        let events: Vec<Value> = misses
            .iter()
            .filter(|m| m.process == kind.name() && m.kind.starts_with("late-start"))
            .filter_map(|m| {
                let baseline = late.get(&m.scheduled_ns).copied();
                (baseline.is_none_or(|b| b <= tolerance_ns)).then(|| {
                    json!({
                        "at_s": m.scheduled_ns.saturating_sub(window.0) as f64 * 1e-9,
                        "rig_late_us": m.late_ns as f64 / 1000.0,
                        "baseline_late_us": baseline.map(|b| b as f64 / 1000.0),
                    })
                })
            })
            .collect();
        if !events.is_empty() {
            let shown: Vec<String> = events
                .iter()
                .take(6)
                .map(|e| {
                    format!(
                        "{:.3} s: {:.0} / {} us",
                        e["at_s"].as_f64().unwrap_or(f64::NAN),
                        e["rig_late_us"].as_f64().unwrap_or(f64::NAN),
                        e["baseline_late_us"]
                            .as_f64()
                            .map_or("-".into(), |b| format!("{b:.0}"))
                    )
                })
                .collect();
            println!(
                "{}: {} late starts the baseline did not have (rig / baseline lateness): {}",
                kind.name(),
                events.len(),
                shown.join(", ")
            );
        }
        alone.insert(kind.name().into(), Value::Array(events));
    }
    alone
}

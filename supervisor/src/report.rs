//! `rig report <run-dir>`: a readable tracking, deadline-miss and latency report of any run,
//! from its `summary.json` and `misses.csv`; and the merge of the processes' timing files.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result, bail};
use serde::Deserialize;
use serde_json::Value;

use rig::config::Mode;
use rig::msg::ProcessKind;

use crate::summary::{Pct, Summary};

const KINDS: [ProcessKind; 5] = [
    ProcessKind::Plant,
    ProcessKind::Estimator,
    ProcessKind::Inner,
    ProcessKind::Outer,
    ProcessKind::Bridge,
];
const PROCESSES: [&str; 5] = ["plant", "estimator", "inner-loop", "outer-loop", "bridge"];

/// The report of a run directory without `summary.json`: a run whose supervisor died (the
/// processes say so in their logs, `rig::process::EXIT_SUPERVISOR_LOST`) or that is still on.
/// What each process said when it stopped, and how far the recording got.
fn report_without_summary(dir: &Path) -> String {
    let mut o = String::new();
    let _ = writeln!(o, "run        {}", dir.display());
    let mut lost = Vec::new();
    for p in PROCESSES {
        let Ok(log) = std::fs::read_to_string(dir.join("logs").join(format!("{p}.log"))) else {
            continue;
        };
        if let Some(line) = log.lines().find(|l| l.contains("the supervisor was lost")) {
            lost.push(line.to_owned());
        }
    }
    if lost.is_empty() {
        let _ = writeln!(
            o,
            "result     NO SUMMARY: the run has not finished, or its supervisor died before its \
             processes started (no process log says why)"
        );
    } else {
        let _ = writeln!(
            o,
            "result     NO SUMMARY: the supervisor was lost; its processes stopped on their own:"
        );
        for line in lost {
            let _ = writeln!(o, "  {line}");
        }
    }
    // how far the recording got: the last row's time
    if let Ok(text) = std::fs::read_to_string(dir.join("trajectory.csv")) {
        let rows = text.lines().count().saturating_sub(1);
        let last_t = text
            .lines()
            .skip(1)
            .filter_map(|l| l.split(',').next()?.parse::<f64>().ok())
            .last();
        match last_t {
            Some(t) => {
                let _ = writeln!(
                    o,
                    "recorded   trajectory.csv: {rows} rows, up to t = {t:.3} s"
                );
            }
            None => {
                let _ = writeln!(o, "recorded   trajectory.csv: no rows");
            }
        }
    }
    o
}

/// One deadline miss read back from `misses.csv` (header `rig::process::MISSES_CSV_HEADER`;
/// the columns not named here are skipped).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct MissRow {
    /// Process name.
    pub process: String,
    /// Cycle index.
    pub cycle: u64,
    /// `late-start`, `overrun`, `late-start+overrun` or `skipped`.
    pub kind: String,
    /// When the cycle was due \[ns, CLOCK_MONOTONIC\].
    pub scheduled_ns: u64,
    /// Start lateness \[ns\].
    pub late_ns: u64,
    /// End of the work after the scheduled start \[ns\] (0 if skipped).
    pub end_ns: u64,
}

/// Reads a `misses.csv` (or one process's `misses-<process>.csv`).
pub fn read_misses(path: &Path) -> Result<Vec<MissRow>> {
    let mut r =
        csv::Reader::from_path(path).with_context(|| format!("reading {}", path.display()))?;
    let header = r
        .headers()
        .with_context(|| format!("reading {}", path.display()))?
        .iter()
        .collect::<Vec<_>>()
        .join(",");
    if format!("{header}\n") != rig::process::MISSES_CSV_HEADER {
        bail!(
            "{}: header `{header}` is not `{}`",
            path.display(),
            rig::process::MISSES_CSV_HEADER.trim_end()
        );
    }
    r.deserialize()
        .enumerate()
        .map(|(i, row)| row.with_context(|| format!("{}: line {}", path.display(), i + 2)))
        .collect()
}

/// Merges the processes' `misses-<process>.csv` into `misses.csv` (ordered by scheduled time)
/// and their `histograms-<process>.json` into `histograms.json` (`{ process: { name:
/// [[value_ns, count], …] } }`), then removes the per-process files. A file that cannot be read
/// is left in place and named in the returned notes.
pub fn merge_timing_files(dir: &Path) -> Result<Vec<String>> {
    let mut notes = Vec::new();
    let mut rows: Vec<(u64, csv::StringRecord)> = Vec::new();
    let mut histograms = serde_json::Map::new();
    for p in PROCESSES {
        let misses = dir.join(format!("misses-{p}.csv"));
        if misses.is_file() {
            let read = csv::Reader::from_path(&misses)
                .and_then(|mut r| r.records().collect::<csv::Result<Vec<_>>>());
            match read {
                Ok(records) => {
                    for rec in records {
                        let scheduled = rec.get(3).and_then(|x| x.parse().ok()).unwrap_or(0);
                        rows.push((scheduled, rec));
                    }
                    let _ = std::fs::remove_file(&misses);
                }
                Err(e) => notes.push(format!("could not read {}: {e}", misses.display())),
            }
        }
        let hist = dir.join(format!("histograms-{p}.json"));
        if hist.is_file() {
            match std::fs::read_to_string(&hist)
                .map_err(anyhow::Error::from)
                .and_then(|t| Ok(serde_json::from_str::<Value>(&t)?))
            {
                Ok(v) => {
                    histograms.insert(p.to_owned(), v);
                    let _ = std::fs::remove_file(&hist);
                }
                Err(e) => notes.push(format!("could not read {}: {e}", hist.display())),
            }
        }
    }
    rows.sort_by_key(|(t, _)| *t);
    let path = dir.join("misses.csv");
    let write = || -> Result<()> {
        let mut w = csv::WriterBuilder::new()
            .terminator(csv::Terminator::Any(b'\n'))
            .from_path(&path)?;
        w.write_record(rig::process::MISSES_CSV_HEADER.trim_end().split(','))?;
        for (_, rec) in &rows {
            w.write_record(rec)?;
        }
        w.flush()?;
        Ok(())
    };
    write().with_context(|| format!("writing {}", path.display()))?;
    let path = dir.join("histograms.json");
    std::fs::write(&path, Value::Object(histograms).to_string() + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(notes)
}

fn pct(v: &Pct) -> String {
    format!(
        "p50 {:>8.1}  p99 {:>8.1}  p99.9 {:>8.1}  max {:>8.1}",
        v.p50, v.p99, v.p999, v.max
    )
}

/// A distribution that has values.
fn some(p: Option<&Pct>) -> Option<&Pct> {
    p.filter(|p| p.count > 0)
}

/// Builds the report text of the run in `dir`.
pub fn report(dir: &Path) -> Result<String> {
    if !dir.join("summary.json").is_file() && dir.join("logs").is_dir() {
        return Ok(report_without_summary(dir));
    }
    let s = Summary::read(dir)?;
    let mut o = String::new();
    outcome(&mut o, dir, &s);
    tracking(&mut o, &s.tracking);
    if let Some(e) = &s.estimation {
        estimation(&mut o, e);
    }
    timing(&mut o, &s);
    misses(&mut o, dir, &s)?;
    Ok(o)
}

/// The run, its scenario, its time and how it ended (and the autopilot's and the remote
/// host's links).
fn outcome(o: &mut String, dir: &Path, s: &Summary) {
    let name = |c: &Option<String>| c.clone().unwrap_or_else(|| "?".to_owned());
    let _ = writeln!(o, "run        {}", dir.display());
    let _ = writeln!(
        o,
        "scenario   {} ({} mode, wind {}), outer {} / inner {}",
        s.scenario,
        s.mode.name(),
        s.wind,
        name(&s.controllers.outer),
        name(&s.controllers.inner),
    );
    let _ = writeln!(
        o,
        "time       {:.3} s simulated in {:.3} s wall",
        s.duration_s, s.wall_s
    );
    match &s.failure {
        Some(fail) => {
            let _ = writeln!(
                o,
                "FAILED     in {} at t = {:.3} s: {}",
                fail.process, fail.sim_time_s, fail.cause
            );
            if let Some(stopped) = fail.stopped_after_s {
                let _ = writeln!(
                    o,
                    "           every process stopped {:.1} ms after the supervisor saw it",
                    stopped * 1e3
                );
            }
        }
        None => {
            let _ = writeln!(o, "result     ok");
        }
    }
    if let Some(a) = &s.autopilot
        && a.lost
    {
        let _ = writeln!(
            o,
            "autopilot  LOST: simulator link dropped {} time(s), {} lockstep answer(s) missed, {} at the end",
            a.disconnects,
            a.answer_timeouts,
            if a.connected_at_end {
                "connected again"
            } else {
                "not connected"
            }
        );
    }
    if let Some(h) = &s.hosts {
        let _ = writeln!(
            o,
            "host       `{}` ({}) ran {}; clock offset {} ns, handshake round trip {:.0} µs{}",
            h.name,
            h.address,
            h.processes.join(", "),
            h.clock_offset_ns,
            h.handshake_rtt_us,
            if h.lost { "; LOST during the run" } else { "" }
        );
    }
}

/// The tracking errors (computed on the truth).
fn tracking(o: &mut String, t: &crate::summary::TrackingSummary) {
    let _ = writeln!(o, "\ntracking [m]            x          y          z");
    for (label, a) in [
        ("mean (signed)", &t.mean_m),
        ("MAE 0-end", &t.mae_m),
        ("MAE after 5 s", &t.mae_after_5s_m),
    ] {
        let _ = writeln!(o, "  {label:<16} {:>9.4}  {:>9.4}  {:>9.4}", a.x, a.y, a.z);
    }
    let v = &t.variance_m2;
    let _ = writeln!(
        o,
        "  variance [m²]    {:>9.5}  {:>9.5}  {:>9.5}",
        v.x, v.y, v.z
    );
    let _ = writeln!(
        o,
        "  RMSE {:.4} m, max {:.4} m; after 5 s RMSE {:.4} m, max {:.4} m; effort {:.1} rad/s",
        t.rmse_m, t.max_err_m, t.rmse_after_5s_m, t.max_err_after_5s_m, t.control_effort_rad_s
    );
}

/// The estimator against the truth.
fn estimation(o: &mut String, e: &serde_json::Value) {
    let f = |k: &str| e[k].as_f64().unwrap_or(f64::NAN);
    let nees = |i: usize| e["mean_nees"][i].as_f64().unwrap_or(f64::NAN);
    let fixes = |i: usize| e["fixes"][i].as_u64().unwrap_or(0);
    let _ = writeln!(
        o,
        "\nestimation (against the truth): RMSE position {:.4} m, velocity {:.4} m/s, \
         attitude {:.4} rad; mean NEES {:.1} / {:.1} / {:.1} (3 dof each); fixes fused {}, \
         too old {}, early {}, rejected {}, resets to a fix {}",
        f("position_rmse_m"),
        f("velocity_rmse_m_s"),
        f("attitude_rmse_rad"),
        nees(0),
        nees(1),
        nees(2),
        fixes(0),
        fixes(1),
        fixes(2),
        fixes(3),
        fixes(4),
    );
    // the aiding sensors, where the filter fused them (a run without has zeros, or, from
    // before they were fused, no counts)
    let aids = [
        ("baro_samples", "barometer", true),
        ("mag_samples", "magnetometer", false),
    ];
    for (key, name, has_offset) in aids {
        let n = |i: usize| e[key][i].as_u64().unwrap_or(0);
        if n(0) + n(1) == 0 {
            continue;
        }
        let restarts = match has_offset {
            true => format!(", its offset set again {}", n(3)),
            false => String::new(),
        };
        let _ = writeln!(
            o,
            "  {name} samples fused {}, refused {}, not fused {}{restarts}",
            n(0),
            n(1),
            n(2),
        );
    }
    let lost = |i: usize| e["lost_samples"][i].as_u64().unwrap_or(0);
    if (0..3).any(|i| lost(i) > 0) {
        let _ = writeln!(
            o,
            "  samples lost to outages: fixes {}, barometer {}, magnetometer {}",
            lost(0),
            lost(1),
            lost(2),
        );
    }
}

/// Each process's cycles, misses and latencies, and the paths through the loops.
fn timing(o: &mut String, s: &Summary) {
    let realtime = s.mode == Mode::Realtime;
    let _ = writeln!(o, "\ntiming [us]");
    for kind in KINDS {
        let Some(v) = s.timing.get(kind) else {
            continue;
        };
        let p = kind.name();
        let rate = if v.cycles > 0 {
            100.0 * v.deadline_misses as f64 / v.cycles as f64
        } else {
            0.0
        };
        let _ = writeln!(
            o,
            "  {p:<11} {} cycles, {} deadline misses ({rate:.3} %), {} late starts, {} fallbacks, {} non-finite, {} in failsafe",
            v.cycles,
            v.deadline_misses,
            v.late_starts,
            v.fallbacks,
            v.non_finite,
            v.failsafe_cycles,
        );
        for r in &v.restarts {
            let _ = writeln!(
                o,
                "    restarted at t = {:.3} s (ready {:.1} ms later): {}",
                r.sim_time_s,
                r.ready_after_ms.unwrap_or(f64::NAN),
                r.cause
            );
        }
        if kind == ProcessKind::Plant && realtime {
            let _ = writeln!(
                o,
                "    (plant fallbacks: commands that missed realtime.plant_command_wait_us)"
            );
        }
        if let Some(c) = &v.compute_us {
            let _ = writeln!(o, "    compute      {}", pct(c));
        }
        if realtime && let Some(l) = &v.lateness_us {
            let _ = writeln!(o, "    lateness     {}", pct(l));
        }
        if let Some(h) = some(v.hop_latency_us.as_ref()) {
            let _ = writeln!(o, "    hop          {}", pct(h));
        }
        if let Some(h) = some(v.setpoint_hop_latency_us.as_ref()) {
            let _ = writeln!(o, "    setpoint hop {}", pct(h));
        }
    }
    for (label, v) in [
        ("state → inner → plant", s.timing.e2e_latency_us.as_ref()),
        (
            "state → outer → inner → plant",
            s.timing.e2e_outer_latency_us.as_ref(),
        ),
    ] {
        if let Some(v) = some(v) {
            let _ = writeln!(o, "  {label:<30} {}", pct(v));
        }
    }
}

/// The deadline misses of `misses.csv`, per process, with a timeline of the run.
fn misses(o: &mut String, dir: &Path, s: &Summary) -> Result<()> {
    let _ = writeln!(o, "\ndeadline misses");
    let file = dir.join("misses.csv");
    let rows = if file.is_file() {
        read_misses(&file)?
    } else {
        Vec::new()
    };
    // Timeline from the run's epoch (realtime), else from the first miss.
    let t0 = Some(s.epoch_ns)
        .filter(|&e| e > 0)
        .or_else(|| rows.iter().map(|r| r.scheduled_ns).min())
        .unwrap_or(0);
    let span_s = (s.duration_s.max(0.0).ceil() as usize).clamp(1, 3600);
    for p in PROCESSES {
        let mine: Vec<&MissRow> = rows.iter().filter(|r| r.process == p).collect();
        if mine.is_empty() {
            continue;
        }
        let count = |k: &str| mine.iter().filter(|r| r.kind == k).count();
        let late = mine.iter().map(|r| r.late_ns).max().unwrap_or(0);
        let end = mine.iter().map(|r| r.end_ns).max().unwrap_or(0);
        let _ = writeln!(
            o,
            "  {p:<11} {} misses: {} late starts, {} overruns, {} both, {} skipped; worst start {:.1} us late, worst end {:.1} us after the scheduled start",
            mine.len(),
            count("late-start"),
            count("overrun"),
            count("late-start+overrun"),
            count("skipped"),
            late as f64 / 1e3,
            end as f64 / 1e3
        );
        let mut per_s = vec![0usize; span_s];
        for r in &mine {
            let i = (r.scheduled_ns.saturating_sub(t0) / 1_000_000_000) as usize;
            if let Some(c) = per_s.get_mut(i.min(span_s - 1)) {
                *c += 1;
            }
        }
        let line: String = per_s
            .iter()
            .map(|&c| match c {
                0 => '.',
                1 => '1',
                2..=9 => '+',
                _ => '#',
            })
            .collect();
        let _ = writeln!(
            o,
            "    per second of the run (. none, 1, + 2-9, # 10+): {line}"
        );
        for r in mine.iter().take(5) {
            let _ = writeln!(
                o,
                "    cycle {:>7} {:<18} started {:>8.1} us late, ended {:>8.1} us after schedule",
                r.cycle,
                r.kind,
                r.late_ns as f64 / 1e3,
                r.end_ns as f64 / 1e3
            );
        }
    }
    if rows.is_empty() {
        let _ = writeln!(o, "  none");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn misses_read_back_by_column_name() {
        let dir = std::env::temp_dir().join(format!("misses-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("misses.csv");
        let text = format!(
            "{}plant,7,overrun,1000,1010,2500,10,1500\ninner-loop,3,skipped,4000,0,0,0,0\n",
            rig::process::MISSES_CSV_HEADER
        );
        std::fs::write(&path, text).unwrap();
        let rows = read_misses(&path).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(
            rows[0],
            MissRow {
                process: "plant".into(),
                cycle: 7,
                kind: "overrun".into(),
                scheduled_ns: 1000,
                late_ns: 10,
                end_ns: 1500,
            }
        );
        assert_eq!(rows[1].kind, "skipped");
        // A bad number names the line.
        std::fs::write(
            &path,
            format!(
                "{}plant,x,overrun,1,1,1,1,1\n",
                rig::process::MISSES_CSV_HEADER
            ),
        )
        .unwrap();
        let e = format!("{:#}", read_misses(&path).unwrap_err());
        assert!(e.contains("line 2"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_estimation_report_counts_the_fixes_and_the_aiding_sensors() {
        let e = serde_json::json!({
            "position_rmse_m": 0.1,
            "velocity_rmse_m_s": 0.05,
            "attitude_rmse_rad": 0.006,
            "mean_nees": [2.4, 3.0, 3.0],
            "fixes": [99, 0, 0, 2, 1],
            "baro_samples": [990, 250, 1, 1],
            "mag_samples": [995, 0, 0],
            "lost_samples": [30, 0, 0],
        });
        let mut o = String::new();
        estimation(&mut o, &e);
        assert!(o.contains("rejected 2, resets to a fix 1"), "{o}");
        assert!(
            o.contains(
                "barometer samples fused 990, refused 250, not fused 1, its offset set again 1\n"
            ),
            "{o}"
        );
        assert!(
            o.contains("magnetometer samples fused 995, refused 0, not fused 0\n"),
            "{o}"
        );
        assert!(
            o.contains("samples lost to outages: fixes 30, barometer 0, magnetometer 0\n"),
            "{o}"
        );
        // a run without them (or from before they were fused) says nothing of them
        let mut o = String::new();
        estimation(&mut o, &serde_json::json!({ "fixes": [100, 0, 0, 0, 0] }));
        assert!(!o.contains("samples"), "{o}");
    }

    #[test]
    fn per_process_misses_merge_in_time_order() {
        let dir = std::env::temp_dir().join(format!("merge-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let h = rig::process::MISSES_CSV_HEADER;
        std::fs::write(
            dir.join("misses-plant.csv"),
            format!("{h}plant,1,overrun,300,0,0,0,0\nplant,2,overrun,100,0,0,0,0\n"),
        )
        .unwrap();
        std::fs::write(
            dir.join("misses-inner-loop.csv"),
            format!("{h}inner-loop,5,skipped,200,0,0,0,0\n"),
        )
        .unwrap();
        let notes = merge_timing_files(&dir).unwrap();
        assert!(notes.is_empty(), "{notes:?}");
        let text = std::fs::read_to_string(dir.join("misses.csv")).unwrap();
        assert_eq!(
            text,
            format!(
                "{h}plant,2,overrun,100,0,0,0,0\ninner-loop,5,skipped,200,0,0,0,0\nplant,1,overrun,300,0,0,0,0\n"
            )
        );
        assert!(!dir.join("misses-plant.csv").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

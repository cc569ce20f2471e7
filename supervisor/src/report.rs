//! `rig report <run-dir>`: a readable tracking, deadline-miss and latency report of any run,
//! from its `summary.json` and `misses.csv`; and the merge of the processes' timing files.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result, bail};
use serde_json::Value;

const PROCESSES: [&str; 4] = ["plant", "inner-loop", "outer-loop", "bridge"];

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

fn pct(v: &Value) -> String {
    format!(
        "p50 {:>8.1}  p99 {:>8.1}  p99.9 {:>8.1}  max {:>8.1}",
        f(&v["p50"]),
        f(&v["p99"]),
        f(&v["p999"]),
        f(&v["max"])
    )
}

/// One deadline miss read back from `misses.csv` (header `rig::process::MISSES_CSV_HEADER`).
#[derive(Debug, Clone, PartialEq)]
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
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header = lines.next().unwrap_or_default();
    if format!("{header}\n") != rig::process::MISSES_CSV_HEADER {
        bail!(
            "{}: header `{header}` is not `{}`",
            path.display(),
            rig::process::MISSES_CSV_HEADER.trim_end()
        );
    }
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate() {
        let v: Vec<&str> = line.split(',').collect();
        let num = |j: usize| -> Result<u64> {
            v.get(j)
                .and_then(|x| x.parse().ok())
                .with_context(|| format!("{}: line {}: bad field {j}", path.display(), i + 2))
        };
        let text = |j: usize| -> Result<String> {
            v.get(j)
                .map(|x| (*x).to_owned())
                .with_context(|| format!("{}: line {}: missing field {j}", path.display(), i + 2))
        };
        rows.push(MissRow {
            process: text(0)?,
            cycle: num(1)?,
            kind: text(2)?,
            scheduled_ns: num(3)?,
            late_ns: num(6)?,
            end_ns: num(7)?,
        });
    }
    Ok(rows)
}

/// Merges the processes' `misses-<process>.csv` into `misses.csv` (ordered by scheduled time)
/// and their `histograms-<process>.json` into `histograms.json` (`{ process: { name:
/// [[value_ns, count], …] } }`), then removes the per-process files. A file that cannot be read
/// is left in place and named in the returned notes.
pub fn merge_timing_files(dir: &Path) -> Result<Vec<String>> {
    let mut notes = Vec::new();
    let mut rows: Vec<(u64, String)> = Vec::new();
    let mut histograms = serde_json::Map::new();
    for p in PROCESSES {
        let misses = dir.join(format!("misses-{p}.csv"));
        if misses.is_file() {
            match std::fs::read_to_string(&misses) {
                Ok(text) => {
                    for line in text.lines().skip(1) {
                        let scheduled = line
                            .split(',')
                            .nth(3)
                            .and_then(|x| x.parse().ok())
                            .unwrap_or(0);
                        rows.push((scheduled, line.to_owned()));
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
    let mut text = String::from(rig::process::MISSES_CSV_HEADER);
    for (_, line) in rows {
        text.push_str(&line);
        text.push('\n');
    }
    let path = dir.join("misses.csv");
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    let path = dir.join("histograms.json");
    std::fs::write(&path, Value::Object(histograms).to_string() + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(notes)
}

/// Builds the report text of the run in `dir`.
pub fn report(dir: &Path) -> Result<String> {
    let path = dir.join("summary.json");
    let s: Value = serde_json::from_str(
        &std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?,
    )
    .with_context(|| format!("parsing {}", path.display()))?;
    let mut o = String::new();
    let _ = writeln!(o, "run        {}", dir.display());
    let _ = writeln!(
        o,
        "scenario   {} ({} mode, wind {}), outer {} / inner {}",
        s["scenario"].as_str().unwrap_or("?"),
        s["mode"].as_str().unwrap_or("?"),
        s["wind"],
        s["controllers"]["outer"].as_str().unwrap_or("?"),
        s["controllers"]["inner"].as_str().unwrap_or("?"),
    );
    let _ = writeln!(
        o,
        "time       {:.3} s simulated in {:.3} s wall",
        f(&s["duration_s"]),
        f(&s["wall_s"])
    );
    match s.get("failure") {
        Some(fail) if !fail.is_null() => {
            let _ = writeln!(
                o,
                "FAILED     in {} at t = {:.3} s: {}",
                fail["process"].as_str().unwrap_or("?"),
                f(&fail["sim_time_s"]),
                fail["cause"].as_str().unwrap_or("?")
            );
        }
        _ => {
            let _ = writeln!(o, "result     ok");
        }
    }
    let t = &s["tracking"];
    let _ = writeln!(o, "\ntracking [m]            x          y          z");
    for (label, key) in [
        ("mean (signed)", "mean_m"),
        ("MAE 0-end", "mae_m"),
        ("MAE after 5 s", "mae_after_5s_m"),
    ] {
        let _ = writeln!(
            o,
            "  {label:<16} {:>9.4}  {:>9.4}  {:>9.4}",
            f(&t[key]["x"]),
            f(&t[key]["y"]),
            f(&t[key]["z"])
        );
    }
    let _ = writeln!(
        o,
        "  variance [m²]    {:>9.5}  {:>9.5}  {:>9.5}",
        f(&t["variance_m2"]["x"]),
        f(&t["variance_m2"]["y"]),
        f(&t["variance_m2"]["z"])
    );
    let _ = writeln!(
        o,
        "  RMSE {:.4} m, max {:.4} m; after 5 s RMSE {:.4} m, max {:.4} m; effort {:.1} rad/s",
        f(&t["rmse_m"]),
        f(&t["max_err_m"]),
        f(&t["rmse_after_5s_m"]),
        f(&t["max_err_after_5s_m"]),
        f(&t["control_effort_rad_s"])
    );
    let _ = writeln!(o, "\ntiming [us]");
    for p in PROCESSES {
        let v = &s["timing"][p];
        if v.is_null() {
            continue;
        }
        let cycles = v["cycles"].as_u64().unwrap_or(0);
        let misses = v["deadline_misses"].as_u64().unwrap_or(0);
        let rate = if cycles > 0 {
            100.0 * misses as f64 / cycles as f64
        } else {
            0.0
        };
        let _ = writeln!(
            o,
            "  {p:<11} {cycles} cycles, {misses} deadline misses ({rate:.3} %), {} late starts, {} fallbacks, {} non-finite, {} in failsafe",
            v["late_starts"].as_u64().unwrap_or(0),
            v["fallbacks"].as_u64().unwrap_or(0),
            v["non_finite"].as_u64().unwrap_or(0),
            v["failsafe_cycles"].as_u64().unwrap_or(0),
        );
        if let Some(rs) = v["restarts"].as_array() {
            for r in rs {
                let _ = writeln!(
                    o,
                    "    restarted at t = {:.3} s (ready {:.1} ms later): {}",
                    f(&r["sim_time_s"]),
                    f(&r["ready_after_ms"]),
                    r["cause"].as_str().unwrap_or("?")
                );
            }
        }
        if p == "plant" && s["mode"] == "realtime" {
            let _ = writeln!(
                o,
                "    (plant fallbacks: commands that missed realtime.plant_command_wait_us)"
            );
        }
        let _ = writeln!(o, "    compute      {}", pct(&v["compute_us"]));
        if s["mode"] == "realtime" {
            let _ = writeln!(o, "    lateness     {}", pct(&v["lateness_us"]));
        }
        if v["hop_latency_us"]["count"].as_u64().unwrap_or(0) > 0 {
            let _ = writeln!(o, "    hop          {}", pct(&v["hop_latency_us"]));
        }
        if v["setpoint_hop_latency_us"]["count"].as_u64().unwrap_or(0) > 0 {
            let _ = writeln!(o, "    setpoint hop {}", pct(&v["setpoint_hop_latency_us"]));
        }
    }
    for (label, key) in [
        ("state → inner → plant", "e2e_latency_us"),
        ("state → outer → inner → plant", "e2e_outer_latency_us"),
    ] {
        let v = &s["timing"][key];
        if !v.is_null() {
            let _ = writeln!(o, "  {label:<30} {}", pct(v));
        }
    }
    let _ = writeln!(o, "\ndeadline misses");
    let file = dir.join("misses.csv");
    let rows = if file.is_file() {
        read_misses(&file)?
    } else {
        Vec::new()
    };
    // Timeline from the run's epoch (realtime), else from the first miss.
    let t0 = s["epoch_ns"]
        .as_u64()
        .filter(|&e| e > 0)
        .or_else(|| rows.iter().map(|r| r.scheduled_ns).min())
        .unwrap_or(0);
    let span_s = (f(&s["duration_s"]).max(0.0).ceil() as usize).clamp(1, 3600);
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
    Ok(o)
}

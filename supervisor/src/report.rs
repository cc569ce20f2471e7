//! `rig report <run-dir>`: a readable tracking, deadline-miss and latency report of any run,
//! from its `summary.json` and `misses-<process>.csv`.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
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

/// One deadline miss read back from `misses-<process>.csv`.
struct MissRow {
    cycle: u64,
    scheduled_ns: u64,
    late_ns: u64,
    overrun_ns: u64,
}

fn read_misses(path: &Path) -> Result<Vec<MissRow>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let v: Vec<&str> = line.split(',').collect();
        let num = |j: usize| -> Result<u64> {
            v.get(j)
                .and_then(|x| x.parse().ok())
                .with_context(|| format!("{}: line {}: bad field {j}", path.display(), i + 1))
        };
        rows.push(MissRow {
            cycle: num(1)?,
            scheduled_ns: num(2)?,
            late_ns: num(5)?,
            overrun_ns: num(6)?,
        });
    }
    Ok(rows)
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
    let mut any = false;
    for p in PROCESSES {
        let file = dir.join(format!("misses-{p}.csv"));
        if !file.is_file() {
            continue;
        }
        let rows = read_misses(&file)?;
        if rows.is_empty() {
            continue;
        }
        any = true;
        let t0 = rows[0].scheduled_ns;
        // Timeline: misses per second of the run.
        let span_s = ((rows[rows.len() - 1].scheduled_ns - t0) / 1_000_000_000 + 1) as usize;
        let mut per_s = vec![0usize; span_s.min(3600)];
        for r in &rows {
            let i = ((r.scheduled_ns - t0) / 1_000_000_000) as usize;
            if let Some(c) = per_s.get_mut(i) {
                *c += 1;
            }
        }
        let late = rows
            .iter()
            .filter(|r| r.late_ns > 0)
            .map(|r| r.late_ns)
            .max()
            .unwrap_or(0);
        let over = rows.iter().map(|r| r.overrun_ns).max().unwrap_or(0);
        let _ = writeln!(
            o,
            "  {p:<11} {} misses; worst start {:.1} us late, worst end {:.1} us after the deadline's start",
            rows.len(),
            late as f64 / 1e3,
            over as f64 / 1e3
        );
        let line: String = per_s
            .iter()
            .map(|&c| match c {
                0 => '.',
                1 => '1',
                2..=9 => '+',
                _ => '#',
            })
            .collect();
        let _ = writeln!(o, "    per second from the first miss: {line}");
        for r in rows.iter().take(5) {
            let _ = writeln!(
                o,
                "    cycle {:>7}: started {:>8.1} us late, ended {:>8.1} us after schedule",
                r.cycle,
                r.late_ns as f64 / 1e3,
                r.overrun_ns as f64 / 1e3
            );
        }
    }
    if !any {
        let _ = writeln!(o, "  none");
    }
    Ok(o)
}

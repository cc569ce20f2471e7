//! The end of a run in numbers: [`Summary`] from the recorder and the processes' last reports,
//! the autopilot's link as the bridge counted it, `timing.json`, and the human summary.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use bridge::config::BridgeMode;
use bridge::link::LinkStats;
use rig::config::{Mode, OnAutopilotLoss};
use rig::msg::ProcessKind;

use super::FullScenario;
use super::record::Recording;
use super::spawn::Proc;
use super::watch::Fault;
use crate::summary::{
    AutopilotLink, Controllers, Failure, Pct, ProcessTiming, RatesHz, RecorderSummary, Summary,
    Timing, TrackingSummary,
};
use strum::VariantArray as _;

/// The part of the bridge's `link-stats.json` read here.
#[derive(Debug, Deserialize)]
struct LinkStatsFile {
    sim: SimSection,
}

#[derive(Debug, Deserialize)]
struct SimSection {
    link: LinkStats,
}

/// The autopilot's simulator link over the run (modes px4-sim and px4-inner), from the bridge's
/// `link-stats.json`; `None` without such a bridge. A file that is missing or unreadable is a
/// note, not a loss.
pub(super) fn autopilot_link(
    run_dir: &Path,
    bridge: Option<BridgeMode>,
    on_loss: OnAutopilotLoss,
    notes: &mut Vec<String>,
) -> Option<AutopilotLink> {
    if !matches!(bridge, Some(BridgeMode::Px4Sim | BridgeMode::Px4Inner)) {
        return None;
    }
    let path = run_dir.join("link-stats.json");
    let read = std::fs::read_to_string(&path)
        .map_err(anyhow::Error::from)
        .and_then(|t| Ok(serde_json::from_str::<LinkStatsFile>(&t)?));
    let link = match read {
        Ok(f) => f.sim.link,
        Err(e) => {
            notes.push(format!("could not read {}: {e:#}", path.display()));
            return None;
        }
    };
    Some(AutopilotLink {
        connects: link.connects,
        disconnects: link.disconnects,
        answer_timeouts: link.timeouts,
        lost: link.disconnects > 0 || link.timeouts > 0,
        connected_at_end: link.connects > link.disconnects,
        on_loss,
    })
}

/// The failure a lost autopilot is, under the scenario's policy: with `fail` any loss, with
/// `reconnect` only an autopilot that was not back when the run ended.
pub(super) fn autopilot_fault(a: &AutopilotLink) -> Option<Fault> {
    let fails = match a.on_loss {
        OnAutopilotLoss::Fail => a.lost,
        OnAutopilotLoss::Reconnect => a.lost && !a.connected_at_end,
    };
    fails.then(|| {
        (
            "bridge".to_owned(),
            format!(
                "the autopilot was lost: its simulator link dropped {} time(s) and {} lockstep answer(s) did not come{} (supervision.autopilot.on_loss = \"{}\")",
                a.disconnects,
                a.answer_timeouts,
                if a.connected_at_end {
                    ""
                } else {
                    "; not connected at the end"
                },
                match a.on_loss {
                    OnAutopilotLoss::Fail => "fail",
                    OnAutopilotLoss::Reconnect => "reconnect",
                }
            ),
        )
    })
}

/// Who flew, from the processes' reported variants.
fn controllers(procs: &[Proc]) -> Controllers {
    let mut c = Controllers::default();
    let px4 = || Some("px4 (bridge)".to_owned());
    for p in procs {
        let Some(st) = &p.status else { continue };
        match p.kind {
            ProcessKind::Outer => {
                c.outer = Some(
                    outer_loop::OuterVariant::from_code(st.variant)
                        .map_or("unknown", |v| v.name())
                        .to_owned(),
                );
            }
            ProcessKind::Inner => {
                c.inner = Some(
                    inner_loop::InnerVariant::from_code(st.variant)
                        .map_or("unknown", |v| v.name())
                        .to_owned(),
                );
            }
            ProcessKind::Bridge if st.variant == bridge::controller_id::OFFBOARD => {
                c.outer = Some("mavlink offboard client (bridge)".to_owned());
            }
            ProcessKind::Bridge if st.variant == bridge::controller_id::PX4_INNER => {
                c.inner = px4()
            }
            ProcessKind::Bridge => {
                c.outer = px4();
                c.inner = px4();
            }
            ProcessKind::Plant | ProcessKind::Estimator => {}
        }
    }
    c
}

fn process_timing(p: &Proc) -> ProcessTiming {
    ProcessTiming::new(p.status.as_ref(), &p.earlier, &p.restarts)
}

/// Everything `summary.json` holds.
#[derive(Debug)]
pub(super) struct Ending<'a> {
    pub scenario: &'a FullScenario,
    pub mode: Mode,
    pub prefix: &'a str,
    /// Wall time of the run proper \[s\].
    pub wall_s: f64,
    /// Of it, from the first spawn to START \[s\].
    pub startup_s: f64,
    /// Wall time when the failure (if any) was seen \[s\].
    pub detected_s: f64,
    pub detected_unix_ms: u64,
    /// Wall time when every local process had been stopped and reaped \[s\].
    pub stopped_s: Option<f64>,
    pub failure: Option<&'a Fault>,
    pub notes: &'a [String],
    pub epoch_ns: u64,
    pub autopilot: Option<AutopilotLink>,
    pub hosts: Option<crate::summary::HostLink>,
}

/// Builds the summary of a run.
pub(super) fn summarize(e: Ending, rec: &Recording, procs: &[Proc]) -> Summary {
    let s = e.scenario;
    let [all, late] = rec.recorder.tracking.map(|a| a.tracking());
    let flight = rec.recorder.flight.as_ref();
    let mut timing = Timing::default();
    for p in procs {
        *timing.slot(p.kind) = Some(process_timing(p));
    }
    if let Some(plant) = procs
        .iter()
        .find(|p| p.kind == ProcessKind::Plant)
        .and_then(|p| p.status.as_ref())
    {
        timing.e2e_latency_us = Some((&plant.e2e).into());
        timing.e2e_outer_latency_us = Some((&plant.e2e_outer).into());
    }
    let sim_s = rec.sim_s();
    Summary {
        ok: e.failure.is_none(),
        scenario: s.run.name.clone(),
        mode: e.mode,
        duration_s: sim_s,
        planned_duration_s: s.run.duration_s,
        wall_s: e.wall_s,
        startup_s: e.startup_s,
        realtime_factor: if e.wall_s > 0.0 {
            sim_s / e.wall_s
        } else {
            0.0
        },
        iox_prefix: e.prefix.to_owned(),
        rates_hz: RatesHz {
            plant: s.rates.plant_hz,
            inner: s.rates.inner_hz,
            outer: s.rates.outer_hz,
        },
        controllers: controllers(procs),
        wind: s.wind.enabled,
        tracking: TrackingSummary::new(&all, &late),
        timing,
        recorder: RecorderSummary {
            rows: all.samples as u64 + rec.recorder.non_finite_rows,
            dropped_states: rec.recorder.dropped_states,
            non_finite_rows: rec.recorder.non_finite_rows,
            timing_records: flight.map_or_else(Default::default, |f| {
                f.timing_records
                    .iter()
                    .map(|(k, v)| ((*k).to_owned(), *v))
                    .collect()
            }),
            timing_batches_lost: flight.map_or(0, |f| f.timing_batches_lost),
            live: flight.and_then(|f| f.live_stats),
        },
        autopilot: e.autopilot,
        hosts: e.hosts,
        notes: e.notes.to_vec(),
        failure: e.failure.map(|(who, why)| Failure {
            process: who.clone(),
            cause: why.clone(),
            sim_time_s: sim_s,
            detected_after_start_s: e.detected_s,
            detected_unix_ms: e.detected_unix_ms,
            stopped_after_s: e.stopped_s.map(|s| (s - e.detected_s).max(0.0)),
        }),
        epoch_ns: e.epoch_ns,
        restarts: procs.iter().map(|p| p.restarts.len()).sum(),
        estimation: None,
    }
}

/// One process in `timing.json`: its timing, and for the plant the end-to-end paths.
#[derive(Debug, Serialize)]
struct TimingEntry {
    #[serde(flatten)]
    timing: ProcessTiming,
    #[serde(skip_serializing_if = "Option::is_none")]
    e2e_latency_us: Option<Pct>,
    #[serde(skip_serializing_if = "Option::is_none")]
    e2e_outer_latency_us: Option<Pct>,
}

/// Writes `timing.json`: the timing of every process.
pub(super) fn write_timing(run_dir: &Path, procs: &[Proc]) -> Result<()> {
    let m: BTreeMap<&str, TimingEntry> = procs
        .iter()
        .map(|p| {
            let plant = p.status.as_ref().filter(|_| p.kind == ProcessKind::Plant);
            let entry = TimingEntry {
                timing: process_timing(p),
                e2e_latency_us: plant.map(|s| (&s.e2e).into()),
                e2e_outer_latency_us: plant.map(|s| (&s.e2e_outer).into()),
            };
            (p.kind.name(), entry)
        })
        .collect();
    let path = run_dir.join("timing.json");
    std::fs::write(&path, serde_json::to_string_pretty(&m)? + "\n")
        .with_context(|| format!("writing {}", path.display()))
}

/// The human summary on stdout.
pub(super) fn print_summary(s: &Summary, run_dir: &Path) {
    let t = &s.tracking;
    let mut out = std::io::stdout().lock();
    let name = |c: &Option<String>| c.clone().unwrap_or_else(|| "?".to_owned());
    let _ = writeln!(out, "run:       {}", run_dir.display());
    let _ = writeln!(
        out,
        "scenario:  {} ({}), outer {} / inner {}, {:.2} s simulated in {:.3} s wall",
        s.scenario,
        s.mode.name(),
        name(&s.controllers.outer),
        name(&s.controllers.inner),
        s.duration_s,
        s.wall_s,
    );
    let _ = writeln!(
        out,
        "MAE 0-end: x {:.4}  y {:.4}  z {:.4} m   RMSE {:.4} m   max {:.4} m",
        t.mae_m.x, t.mae_m.y, t.mae_m.z, t.rmse_m, t.max_err_m,
    );
    let _ = writeln!(
        out,
        "MAE >5 s:  x {:.4}  y {:.4}  z {:.4} m",
        t.mae_after_5s_m.x, t.mae_after_5s_m.y, t.mae_after_5s_m.z,
    );
    for &kind in ProcessKind::VARIANTS {
        // Only the processes that ran (in px4-sim the bridge stands in for the loops).
        let Some(p) = s.timing.get(kind) else {
            continue;
        };
        let compute = match p.compute_us {
            Some(c) => format!(
                "compute p50 {:.1} us  p99 {:.1} us  max {:.1} us",
                c.p50, c.p99, c.max
            ),
            None => "compute: no cycle timed".to_owned(),
        };
        let _ = writeln!(
            out,
            "{:<11} cycles {:>6}  misses {:>4}  {compute}",
            kind.name(),
            p.cycles,
            p.deadline_misses,
        );
    }
    if let Some(a) = &s.autopilot
        && a.lost
    {
        let _ = writeln!(
            out,
            "autopilot: LOST ({} disconnects, {} missed answers){}",
            a.disconnects,
            a.answer_timeouts,
            if a.connected_at_end {
                ", reconnected"
            } else {
                ""
            }
        );
    }
}

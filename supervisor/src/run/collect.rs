//! `rig run`'s last phases, once the watch is over. **Collect**: the processes stopped and
//! reaped, what they and the remote host wrote gathered, the recording finished and closed.
//! **Conclude**: `summary.json` and `timing.json` written, the outcome printed. From the
//! recording's end on, a failed write (a full disk) is a note beside the run's outcome, never
//! the end of the report: what can still be written is.

use std::time::Instant;

use anyhow::{Context, Result};

use bridge::config::BridgeMode;
use rig::config::Mode;
use rig::msg::ProcessKind;

use super::record::Recording;
use super::summarize::{self, Ending};
use super::watch::{Ctx, RunState};
use super::{REMOTE_FILES_TIMEOUT, spawn};
use crate::summary::AutopilotLink;

/// How long the run took, as the supervisor saw it.
pub(super) struct Walls {
    /// From spawning the processes until every one had finished \[s\].
    pub wall_s: f64,
    /// Of it, until START was sent \[s\].
    pub startup_s: f64,
    /// Until the supervisor saw the run end \[s\].
    pub detected_s: f64,
    /// When it saw it \[ms since the Unix epoch\].
    pub detected_unix_ms: u64,
}

impl Walls {
    /// The walls of a run whose processes were spawned at `wall`, read now.
    pub(super) fn of(st: &RunState, wall: Instant) -> Self {
        Self {
            wall_s: st
                .finished_at
                .map_or_else(|| wall.elapsed(), |t| t.duration_since(wall))
                .as_secs_f64(),
            startup_s: st
                .started_at
                .map_or(0.0, |t| t.duration_since(wall).as_secs_f64()),
            detected_s: wall.elapsed().as_secs_f64(),
            detected_unix_ms: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_millis() as u64),
        }
    }
}

/// Stops and reaps the processes, gathers the remote host's files, finishes the recording,
/// merges the timing files, reads the autopilot link's report, draws the realtime timing plots
/// and closes `run.mcap`; every fault found fails `st`, every remark is one of its notes.
pub(super) fn collect(
    ctx: &Ctx,
    st: &mut RunState,
    rec: &mut Recording,
    bridge_mode: Option<BridgeMode>,
) -> Result<Option<AutopilotLink>> {
    let run_dir = &ctx.run_dir;
    spawn::stop_and_reap(ctx.control, rec, &mut st.procs, &mut st.notes)?;
    st.stopped_at = Some(Instant::now());
    if let Some(r) = ctx.remote {
        st.notes.extend(r.notes.iter().cloned());
        st.notes
            .extend(r.collect_files(run_dir, REMOTE_FILES_TIMEOUT));
        st.notes.push(r.describe());
    }
    let bad_exit = st.procs.iter().find_map(|p| {
        let code = p.exit.filter(|c| !c.success())?;
        let who = p.kind.name();
        Some((
            who.to_owned(),
            format!("{who} exited with {code} at the end of the run"),
        ))
    });
    if let Some(fault) = bad_exit {
        st.fail(fault);
    }
    rec.recorder.finish()?;
    if let Some(why) = rec.recorder.failed()
        && st.failure.is_none()
    {
        st.fail((
            "supervisor".into(),
            format!("recording failed at the end: {why}"),
        ));
    }
    match crate::report::merge_timing_files(run_dir) {
        Ok(notes) => st.notes.extend(notes),
        Err(e) => st
            .notes
            .push(format!("the processes' timing files not merged: {e:#}")),
    }
    let autopilot = summarize::autopilot_link(
        run_dir,
        bridge_mode,
        ctx.scenario.supervision.autopilot.on_loss,
        &mut st.notes,
    );
    if let Some(fault) = autopilot.as_ref().and_then(summarize::autopilot_fault) {
        st.fail(fault);
    }
    if ctx.mode == Mode::Realtime {
        timing_plots(ctx, st, rec);
    }
    match rig::ipc::remove_dead_nodes(ctx.node) {
        Ok(0) => {}
        Ok(n) => st.notes.push(format!(
            "removed the iceoryx2 resources of {n} dead process(es)"
        )),
        Err(e) => st
            .notes
            .push(format!("could not clean up dead iceoryx2 nodes: {e}")),
    }
    if let Some(flight) = &mut rec.recorder.flight {
        for note in &st.notes {
            flight.event(false, "supervisor", note.clone());
        }
        match &st.failure {
            Some((who, why)) => flight.event(true, who, format!("run failed: {why}")),
            None => flight.event(false, "supervisor", "run finished".to_owned()),
        }
        if let Err(e) = flight.close() {
            st.notes.push(format!("run.mcap not closed: {e:#}"));
        }
    }
    Ok(autopilot)
}

/// A realtime run's timing plots, each process on its own period; one not drawn is a note.
fn timing_plots(ctx: &Ctx, st: &mut RunState, rec: &Recording) {
    let r = &ctx.scenario.rates;
    let periods: Vec<(&str, u64)> = st
        .procs
        .iter()
        .map(|p| {
            let hz = match p.kind {
                ProcessKind::Plant | ProcessKind::Bridge | ProcessKind::Estimator => r.plant_hz,
                ProcessKind::Inner => r.inner_hz,
                ProcessKind::Outer => r.outer_hz,
            };
            (p.kind.name(), 1_000_000_000 / u64::from(hz))
        })
        .collect();
    let epoch_ns = st.epoch_ns.unwrap_or(0);
    for (what, outcome) in crate::plots::timing_plots(&ctx.run_dir, epoch_ns, rec.sim_s(), &periods)
    {
        if let Err(e) = outcome {
            st.notes.push(format!("{what} not drawn: {e:#}"));
        }
    }
}

/// Writes `summary.json` (with the estimator's `estimation.json`, where one ran) and
/// `timing.json`, prints the summary unless `quiet`, and says a failure on stderr. An error
/// writing them is returned after the failure is said.
pub(super) fn conclude(
    ctx: &Ctx,
    st: &RunState,
    rec: &Recording,
    walls: Walls,
    autopilot: Option<AutopilotLink>,
) -> Result<()> {
    let run_dir = &ctx.run_dir;
    let mut summary = summarize::summarize(
        Ending {
            scenario: ctx.scenario,
            mode: ctx.mode,
            prefix: &ctx.spawner.prefix,
            wall_s: walls.wall_s,
            startup_s: walls.startup_s,
            detected_s: walls.detected_s,
            detected_unix_ms: walls.detected_unix_ms,
            stopped_s: st
                .stopped_at
                .map(|t| t.duration_since(st.wall).as_secs_f64()),
            failure: st.failure.as_ref(),
            notes: &st.notes,
            epoch_ns: st.epoch_ns.unwrap_or(0),
            autopilot,
            hosts: ctx.remote.map(|r| r.summary()),
        },
        rec,
        &st.procs,
    );
    if st.procs.iter().any(|p| p.kind == ProcessKind::Estimator) {
        let path = run_dir.join("estimation.json");
        match std::fs::read_to_string(&path)
            .map_err(anyhow::Error::from)
            .and_then(|t| Ok(serde_json::from_str(&t)?))
        {
            Ok(v) => summary.estimation = Some(v),
            Err(e) => summary.notes.push(format!(
                "the estimator's {} is unreadable: {e}",
                path.display()
            )),
        }
    }
    let written = summary
        .write(run_dir)
        .and_then(|()| summarize::write_timing(run_dir, &st.procs));
    if !ctx.quiet && written.is_ok() {
        summarize::print_summary(&summary, run_dir);
    }
    if let Some((who, why)) = &st.failure {
        eprintln!("rig: run failed in {who}: {why}");
    }
    written.with_context(|| format!("writing the summary of the run to {}", run_dir.display()))
}

//! A process that died or reported a failure: restarted when its `[supervision]` policy allows
//! (realtime only, while the run is on), else the run fails. A restarted instance gets START
//! with the run's epoch once it is ready, and joins the running rig on the run's grid.

use std::time::{Duration, Instant};

use anyhow::Result;

use rig::config::{Mode, Restart};
use rig::msg::phase;

use super::record::Recording;
use super::spawn::{Handle, Proc, tail};
use super::watch::{Ctx, RunState, send_start};
use crate::summary::RestartRecord;

/// How long a restarted instance has to report READY.
const REJOIN_TIMEOUT: Duration = Duration::from_secs(30);

/// Why `p` has failed, if it has (it exited before finishing, or exited badly, or reported
/// FAILED); reaps it if it exited.
fn why_failed(p: &mut Proc) -> Result<Option<String>> {
    if p.exit.is_none()
        && let Some(st) = p.child.try_wait()?
    {
        p.exit = Some(st);
        let finished = p.is(phase::FINISHED);
        if !(st.success() && finished) {
            return Ok(Some(format!(
                "{} exited ({st}) {}; last log lines:\n{}",
                p.kind.name(),
                if finished {
                    "after finishing"
                } else {
                    "before finishing"
                },
                last_lines(p, 8)
            )));
        }
    }
    if p.is(phase::FAILED) {
        return Ok(Some(format!(
            "{} reported a failure; last log lines:\n{}",
            p.kind.name(),
            last_lines(p, 4)
        )));
    }
    Ok(None)
}

/// The last `n` lines of `p`'s log (a remote process's: as its host reported them).
fn last_lines(p: &Proc, n: usize) -> String {
    match p.child.remote() {
        Some(host) => host
            .exit_of(p.kind)
            .map(|(_, t)| t)
            .unwrap_or_else(|| format!("(the log is on host `{}`)", host.host.name)),
        None => tail(&p.log, n),
    }
}

/// Checks every child; restarts a failed one if its policy allows, else fails the run. Returns
/// whether one was restarted (`processes.json` must then be rewritten).
pub(super) fn check_children(ctx: &Ctx, st: &mut RunState, rec: &Recording) -> Result<bool> {
    let mut restarted = false;
    let (started, got_end) = (st.started(), rec.got_end);
    for i in 0..st.procs.len() {
        let Some(why) = why_failed(&mut st.procs[i])? else {
            continue;
        };
        if st.failure.is_some() {
            continue;
        }
        let p = &mut st.procs[i];
        let policy = ctx.scenario.supervision.policy(p.kind);
        let may_restart = ctx.mode == Mode::Realtime
            && p.child.remote().is_none()
            && started
            && !got_end
            && policy.restart == Restart::OnFailure
            && (p.restarts.len() as u32) < policy.max_restarts;
        if !may_restart {
            let who = p.kind.name().to_owned();
            st.fail((who, why));
            continue;
        }
        // Make sure the old instance is gone, free its iceoryx2 ports, start a new one.
        if p.exit.is_none() {
            let _ = p.child.kill();
            p.exit = p.child.wait().ok();
        }
        let _ = rig::ipc::remove_dead_nodes(ctx.node);
        let cause = why
            .split("; last log lines")
            .next()
            .unwrap_or_default()
            .to_owned();
        match ctx.spawner.spawn(p.kind, Some(&cause)) {
            Ok((child, _)) => {
                let sim_s = rec.sim_s();
                eprintln!(
                    "rig: {} failed at t = {sim_s:.3} s ({cause}); restarting ({} of {})",
                    p.kind.name(),
                    p.restarts.len() + 1,
                    policy.max_restarts
                );
                p.earlier.extend(p.status.take());
                p.restarts.push(RestartRecord {
                    sim_time_s: sim_s,
                    wall_s: st.wall.elapsed().as_secs_f64(),
                    cause,
                    old_pid: p.child.id(),
                    new_pid: child.id(),
                    ready_after_ms: None,
                });
                p.child = Handle::Local(child);
                p.exit = None;
                p.awaiting_start = Some(Instant::now());
                restarted = true;
            }
            Err(e) => {
                let who = p.kind.name().to_owned();
                st.fail((who, format!("{why}\nrestarting it failed: {e:#}")));
            }
        }
    }
    Ok(restarted)
}

/// Sends START to restarted instances that have become ready; fails the run if one does not
/// within [`REJOIN_TIMEOUT`].
pub(super) fn start_rejoining(ctx: &Ctx, st: &mut RunState) -> Result<()> {
    let epoch_ns = st.epoch_ns.unwrap_or(0);
    let mut late = None;
    for p in &mut st.procs {
        let Some(since) = p.awaiting_start else {
            continue;
        };
        if p.reached(phase::READY) {
            send_start(ctx.control, epoch_ns)?;
            if let Some(r) = p.restarts.last_mut() {
                r.ready_after_ms = Some(since.elapsed().as_secs_f64() * 1e3);
            }
            p.awaiting_start = None;
        } else if since.elapsed() > REJOIN_TIMEOUT && late.is_none() {
            late = Some(p.kind.name().to_owned());
        }
    }
    if let Some(who) = late {
        st.fail((
            who,
            format!(
                "restarted, but did not become ready within {} s",
                REJOIN_TIMEOUT.as_secs()
            ),
        ));
    }
    Ok(())
}

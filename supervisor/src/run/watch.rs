//! Watching a run: the supervisor's loop from the spawn to the end of the run. It records, sends
//! START once every process is ready, restarts or fails on a dead process, notices the end of
//! the run and a process that hangs after it, and shows progress.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Result;
use iceoryx2::prelude::{Node, ipc};

use rig::config::Mode;
use rig::exec::{now_ns, sleep_until_ns};
use rig::ipc::Outbox;
use rig::msg::{ProcessKind, RunControl, command, phase};

use super::FullScenario;
use super::record::Recording;
use super::spawn::{Proc, Spawner, write_pids};

/// How long after the plant's last state every process must have reported FINISHED.
const END_GRACE: Duration = Duration::from_secs(2);

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigint(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// Makes SIGINT end the run cleanly (failed, everything recorded so far kept).
pub(super) fn install_sigint() {
    // SAFETY: installing a handler that only stores to an atomic is async-signal-safe.
    unsafe { libc::signal(libc::SIGINT, on_sigint as *const () as libc::sighandler_t) };
}

/// Who failed and why.
pub(super) type Fault = (String, String);

/// What stays fixed while a run is watched.
#[derive(Debug)]
pub(super) struct Ctx<'a> {
    pub scenario: &'a FullScenario,
    pub mode: Mode,
    pub run_dir: PathBuf,
    pub kinds: &'static [ProcessKind],
    pub spawner: Spawner,
    pub node: &'a Node<ipc::Service>,
    pub control: &'a Outbox<RunControl>,
    /// The run's remote host, if it has one.
    pub remote: Option<&'a std::sync::Arc<crate::hosts::remote::Remote>>,
    /// No progress line.
    pub quiet: bool,
    /// Where the epoch goes once START is sent ([`super::RunOptions::epoch`]).
    pub epoch: Option<&'a std::sync::Arc<AtomicU64>>,
}

/// What the supervisor knows of the run as it goes: one value instead of loose flags.
#[derive(Debug)]
pub(super) struct RunState {
    pub procs: Vec<Proc>,
    /// The first failure; it ends the run.
    pub failure: Option<Fault>,
    /// Remarks for `summary.json`.
    pub notes: Vec<String>,
    /// Set when START was sent: the start of the realtime grid \[ns, CLOCK_MONOTONIC\].
    pub epoch_ns: Option<u64>,
    /// When the plant's END_OF_RUN state was first seen.
    pub end_seen: Option<Instant>,
    /// When START was sent.
    pub started_at: Option<Instant>,
    /// When every process had finished after the end of the run.
    pub finished_at: Option<Instant>,
    /// When every local process had been stopped and reaped, however the run ended.
    pub stopped_at: Option<Instant>,
    /// When the processes were spawned.
    pub wall: Instant,
}

impl RunState {
    /// START was sent.
    pub fn started(&self) -> bool {
        self.epoch_ns.is_some()
    }

    /// Records `fault` unless an earlier failure already ended the run.
    pub fn fail(&mut self, fault: Fault) {
        self.failure.get_or_insert(fault);
    }

    fn names_where(&self, pred: impl Fn(&Proc) -> bool) -> String {
        self.procs
            .iter()
            .filter(|p| pred(p))
            .map(|p| p.kind.name())
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// Sends START with the run's epoch (to everyone; a running process ignores it).
pub(super) fn send_start(control: &Outbox<RunControl>, epoch_ns: u64) -> Result<()> {
    control.publish(RunControl {
        command: command::START,
        reserved: 0,
        epoch_ns,
    })?;
    Ok(())
}

/// Watches the run until it ends or fails (then `st.failure` says why).
pub(super) fn watch(ctx: &Ctx, st: &mut RunState, rec: &mut Recording) -> Result<()> {
    // The bridge becomes ready only once PX4 (or the offboard client) has connected.
    let ready_timeout = match ctx.scenario.bridge {
        Some(_) => Duration::from_secs(3600),
        None => Duration::from_secs(30),
    };
    let ready_deadline = Instant::now() + ready_timeout;
    let mut progress = Progress::new(ctx);
    loop {
        if INTERRUPTED.load(Ordering::SeqCst) {
            st.fail(("supervisor".into(), "interrupted (SIGINT)".into()));
        }
        rec.drain(&mut st.procs)?;
        if let Some(why) = rec.recorder.failed() {
            // a full disk: the run ends here, the processes stopped, what was recorded kept
            st.fail((
                "supervisor".into(),
                format!("recording failed at t = {:.3} s: {why}", rec.sim_s()),
            ));
        }
        if let Some(r) = ctx.remote
            && r.lost()
        {
            let names = r
                .host
                .processes
                .iter()
                .map(|k| k.name())
                .collect::<Vec<_>>()
                .join(", ");
            st.fail((
                names,
                format!(
                    "host `{}` ({}) lost at t = {:.3} s: the link to it broke, or was silent for longer than the lease ({} ms)",
                    r.host.name,
                    r.host.address,
                    rec.sim_s(),
                    ctx.scenario.hosts.as_ref().map_or(0, |h| h.lease_ms)
                ),
            ));
        }
        if super::restart::check_children(ctx, st, rec)? {
            write_pids(&ctx.run_dir, &st.procs)?;
        }
        super::restart::start_rejoining(ctx, st)?;
        if st.failure.is_some() {
            return Ok(());
        }
        if !st.started() {
            let all_ready = st.procs.len() == ctx.kinds.len()
                && st.procs.iter().all(|p| p.reached(phase::READY));
            if all_ready {
                let epoch_ns = now_ns() + ctx.scenario.realtime.start_delay_ms * 1_000_000;
                send_start(ctx.control, epoch_ns)?;
                st.epoch_ns = Some(epoch_ns);
                if let Some(sink) = ctx.epoch {
                    sink.store(epoch_ns, Ordering::Release);
                }
                st.started_at = Some(Instant::now());
            } else if Instant::now() > ready_deadline {
                let missing = st.names_where(|p| !p.reached(phase::READY));
                st.fail((
                    missing,
                    format!("did not become ready within {ready_timeout:?}"),
                ));
                return Ok(());
            }
        }
        if rec.got_end {
            if st.started() && st.procs.iter().all(|p| p.is(phase::FINISHED)) {
                st.finished_at = Some(Instant::now());
                return Ok(());
            }
            // The plant ended the run; whoever has not finished shortly after is hung.
            let ended = *st.end_seen.get_or_insert_with(Instant::now);
            if ended.elapsed() > END_GRACE {
                let hung = st.names_where(|p| !p.is(phase::FINISHED));
                st.fail((
                    hung,
                    format!(
                        "did not finish within {END_GRACE:?} of the end of the run (hung or stopped)"
                    ),
                ));
                return Ok(());
            }
        }
        rec.flush_now_and_then()?;
        if st.started() {
            progress.show(rec, st);
        }
        sleep_until_ns(now_ns() + 1_000_000);
    }
}

/// The progress line on stderr: rewritten in place on a terminal, every 5 s otherwise.
#[derive(Debug)]
struct Progress {
    on: bool,
    tty: bool,
    mode: Mode,
    total_ns: u64,
    last: Instant,
}

impl Progress {
    fn new(ctx: &Ctx) -> Self {
        let s = ctx.scenario;
        Self {
            on: !ctx.quiet,
            tty: std::io::stderr().is_terminal() && !ctx.quiet,
            mode: ctx.mode,
            total_ns: s.plant_steps() * s.rates.plant_period_ns(),
            last: Instant::now(),
        }
    }

    fn show(&mut self, rec: &Recording, st: &RunState) {
        let every = Duration::from_millis(if self.tty { 100 } else { 5000 });
        if !self.on || self.last.elapsed() <= every {
            return;
        }
        let sim = rec.recorder.last_state.map_or(0, |s| s.sim_time_ns);
        let pct = 100.0 * sim as f64 / self.total_ns.max(1) as f64;
        let line = format!(
            "[{}] t = {:6.2} / {:.2} s ({pct:3.0} %), wall {:.2} s",
            self.mode.name(),
            sim as f64 * 1e-9,
            self.total_ns as f64 * 1e-9,
            st.wall.elapsed().as_secs_f64()
        );
        if self.tty {
            eprint!("\r{line}");
        } else {
            eprintln!("{line}");
        }
        self.last = Instant::now();
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        if self.tty {
            eprintln!();
        }
    }
}

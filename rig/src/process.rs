//! What every controller/plant process shares: its command line, its node, the start/stop
//! handshake with the supervisor and its status reports.

use std::cell::Cell;
use std::path::PathBuf;
use std::sync::atomic::{AtomicI32, Ordering};
use std::time::Duration;

use iceoryx2::prelude::*;

use crate::config::{Mode, Scenario};
use crate::error::{Result, RigError};
use crate::exec::{now_ns, sleep_until_ns};
use crate::ipc::{Inbox, Outbox, names};
use crate::msg::{
    CycleRecord, ProcessKind, ProcessStatus, RunControl, TIMING_BATCH, TimingBatch, command, phase,
};
use crate::stats::CycleStats;

/// Command line of the plant and loop processes; the supervisor fills it in.
#[derive(Debug, Clone, clap::Parser)]
pub struct ProcessArgs {
    /// The run's resolved scenario file.
    #[arg(long)]
    pub config: PathBuf,
    /// The run directory (for files this process writes).
    #[arg(long)]
    pub run_dir: PathBuf,
    /// iceoryx2 prefix of the run.
    #[arg(long)]
    pub iox_prefix: String,
    /// Timing mode.
    #[arg(long, value_parser = parse_mode)]
    pub mode: Mode,
    /// This host's CLOCK_MONOTONIC minus the supervisor's \[ns\] (a process on a remote host;
    /// see [`crate::exec::set_clock_offset_ns`]).
    #[arg(long, default_value_t = 0, allow_hyphen_values = true)]
    pub clock_offset_ns: i64,
    /// Descriptor of the run's wake board, which the supervisor gives the processes it starts
    /// on its own host ([`crate::wake`]); absent, lockstep wake-ups go through iceoryx2's
    /// events.
    #[arg(long)]
    pub wake_fd: Option<i32>,
}

/// Parses `lockstep` / `realtime`.
pub fn parse_mode(s: &str) -> std::result::Result<Mode, String> {
    match s {
        "lockstep" => Ok(Mode::Lockstep),
        "realtime" => Ok(Mode::Realtime),
        other => Err(format!(
            "unknown mode `{other}`: allowed are lockstep, realtime"
        )),
    }
}

/// A running process's link to the supervisor.
#[derive(Debug)]
pub struct Process {
    /// The process's iceoryx2 node.
    pub node: Node<ipc::Service>,
    /// Which process this is.
    pub kind: ProcessKind,
    /// The arguments it was started with.
    pub args: ProcessArgs,
    control: Inbox<RunControl>,
    status: Outbox<ProcessStatus>,
    timing: Outbox<TimingBatch>,
    timing_seq: Cell<u64>,
    stop: Cell<bool>,
    last_report_ns: Cell<u64>,
}

/// Exit status of a process whose supervisor died (128 + SIGHUP, as a shell reports a process
/// that signal ended). The supervisor spawns every process with `PR_SET_PDEATHSIG` = SIGHUP:
/// on that signal the process stops as on the supervisor's STOP (the loops leave their
/// cycles, the plant stops integrating), writes its run files, says so in its log, and exits
/// with this status. SIGTERM stops it the same way, with status 143 (128 + SIGTERM).
pub const EXIT_SUPERVISOR_LOST: u8 = 129;

/// The stop signal received (0: none), set by [`on_stop_signal`].
static SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_stop_signal(sig: libc::c_int) {
    SIGNAL.store(sig, Ordering::Relaxed);
}

/// Installs the handler of SIGHUP and SIGTERM.
fn install_stop_signals() {
    for sig in [libc::SIGHUP, libc::SIGTERM] {
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
        unsafe { libc::signal(sig, on_stop_signal as *const () as libc::sighandler_t) };
    }
}

/// Why a stop signal came, if one did.
fn stop_signal() -> Option<&'static str> {
    match SIGNAL.load(Ordering::Relaxed) {
        0 => None,
        libc::SIGHUP => Some("the supervisor was lost (SIGHUP)"),
        _ => Some("terminated (SIGTERM)"),
    }
}

/// Places the calling process in the role `role` (the process it is, or stands in for): pins
/// it to that role's core for `mode` (lockstep: `[lockstep] core`; realtime: the role's core in
/// `[realtime]`, the bridge standing in for the inner loop on `inner_core`) and, in realtime
/// mode, applies [`crate::exec::setup_realtime`] at the role's rate-monotonic priority,
/// logging every outcome to stderr (the process log) under `name`.
pub fn place<O, I>(name: &str, role: ProcessKind, s: &Scenario<O, I>, mode: Mode) -> Result<()> {
    let rt = &s.realtime;
    crate::exec::pin_to_core(match (mode, role) {
        (Mode::Lockstep, _) => s.lockstep.core,
        (Mode::Realtime, ProcessKind::Plant) => rt.plant_core,
        // the estimator runs just before the inner loop, on its core, at a higher priority
        (Mode::Realtime, ProcessKind::Inner | ProcessKind::Bridge | ProcessKind::Estimator) => {
            rt.inner_core
        }
        (Mode::Realtime, ProcessKind::Outer) => rt.outer_core,
    })?;
    if mode == Mode::Realtime {
        let priority = crate::exec::rate_monotonic_priority(rt.fifo_priority, role);
        for note in crate::exec::setup_realtime(priority).notes {
            eprintln!("{name}: realtime setup: {note}");
        }
    }
    Ok(())
}

/// Header of `misses-<process>.csv` (and of the run's merged `misses.csv`); `late_ns` is the
/// start lateness, `end_ns` the end of the work after the scheduled start (skipped cycles: 0).
pub const MISSES_CSV_HEADER: &str =
    "process,cycle,kind,scheduled_ns,started_ns,ended_ns,late_ns,end_ns\n";

/// Interval of the periodic status reports \[ns\].
pub const REPORT_INTERVAL_NS: u64 = 500_000_000;

impl Process {
    /// Creates the node and opens the control and status services.
    pub fn connect(kind: ProcessKind, args: ProcessArgs) -> Result<Self> {
        install_stop_signals();
        crate::exec::set_clock_offset_ns(args.clock_offset_ns);
        if let Some(fd) = args.wake_fd {
            crate::wake::use_board(fd)?;
        }
        let node = crate::ipc::node(&args.iox_prefix, kind.name())?;
        let control = Inbox::open(&node, names::CONTROL, None, 16)?;
        let status = Outbox::open(&node, names::STATUS, None, false)?;
        // Lockstep: no cycle's record is ever dropped (the process waits for the supervisor);
        // realtime: a slow supervisor loses batches (counted from the gaps), never a deadline.
        let lockstep = args.mode == Mode::Lockstep;
        let timing = Outbox::open(&node, names::TIMING, None, lockstep)?;
        Ok(Self {
            node,
            kind,
            args,
            control,
            status,
            timing,
            timing_seq: Cell::new(0),
            stop: Cell::new(false),
            last_report_ns: Cell::new(0),
        })
    }

    /// Publishes `records` (consecutive cycles, oldest first) in batches of [`TIMING_BATCH`].
    pub fn publish_timing(&self, records: &[CycleRecord]) -> Result<()> {
        for chunk in records.chunks(TIMING_BATCH) {
            let mut batch = TimingBatch {
                process: self.kind.code(),
                pid: std::process::id(),
                seq: self.timing_seq.get(),
                len: chunk.len() as u32,
                reserved: 0,
                records: [CycleRecord::default(); TIMING_BATCH],
            };
            batch.records[..chunk.len()].copy_from_slice(chunk);
            self.timing.publish(batch)?;
            self.timing_seq.set(self.timing_seq.get() + 1);
        }
        Ok(())
    }

    /// Connects the status and timing publishers to the supervisor now (after START).
    pub fn connect_reports(&self) -> Result<()> {
        self.status.connect()?;
        self.timing.connect()
    }

    /// True once the supervisor has sent STOP, or a stop signal came (sticky; see
    /// [`EXIT_SUPERVISOR_LOST`]).
    pub fn stop_requested(&self) -> Result<bool> {
        if !self.stop.get()
            && let Some(why) = stop_signal()
        {
            eprintln!(
                "{}: {why} at {:.3} s monotonic: stopping",
                self.kind.name(),
                now_ns() as f64 * 1e-9
            );
            self.stop.set(true);
        }
        if !self.stop.get() {
            self.control.drain(|c, _| {
                if c.command == command::STOP {
                    self.stop.set(true);
                }
            })?;
        }
        Ok(self.stop.get())
    }

    /// Announces that all ports are open and waits for START; returns it (with the epoch).
    pub fn ready_and_wait_start(&self, variant: u32, timeout: Duration) -> Result<RunControl> {
        self.publish_status(phase::READY, variant, &CycleStats::default(), 0, 0, 0)?;
        let deadline = now_ns() + timeout.as_nanos() as u64;
        let mut last_ready = now_ns();
        loop {
            let mut start = None;
            self.control.drain(|c, _| match c.command {
                command::START => start = Some(*c),
                command::STOP => self.stop.set(true),
                _ => {}
            })?;
            if let Some(s) = start {
                return Ok(s);
            }
            if self.stop.get() {
                return Err(RigError::Stopped);
            }
            let now = now_ns();
            if now > deadline {
                return Err(RigError::Timeout {
                    peer: "supervisor".into(),
                    what: "the start command".into(),
                    timeout_ms: timeout.as_millis() as u64,
                });
            }
            // Repeat READY now and then: the supervisor may have subscribed after the first one.
            if now - last_ready > 50_000_000 {
                self.publish_status(phase::READY, variant, &CycleStats::default(), 0, 0, 0)?;
                last_ready = now;
            }
            sleep_until_ns(now + 1_000_000);
        }
    }

    /// Publishes a status report now.
    pub fn publish_status(
        &self,
        phase: u32,
        variant: u32,
        stats: &CycleStats,
        fallbacks: u64,
        non_finite: u64,
        sim_time_ns: u64,
    ) -> Result<()> {
        let now = now_ns();
        self.last_report_ns.set(now);
        self.status.publish(ProcessStatus {
            process: self.kind.code(),
            phase,
            pid: std::process::id(),
            variant,
            publish_ns: now,
            cycles: stats.cycles,
            deadline_misses: stats.deadline_misses,
            late_starts: stats.late_starts,
            skipped_cycles: stats.skipped_cycles,
            fallbacks,
            non_finite,
            failsafe_cycles: stats.failsafe_cycles,
            sim_time_ns,
            compute: stats.compute.percentiles(),
            lateness: stats.lateness.percentiles(),
            input_age: stats.input_age.percentiles(),
            hop: stats.hop.percentiles(),
            hop_secondary: stats.hop_secondary.percentiles(),
            e2e: stats.e2e.percentiles(),
            e2e_outer: stats.e2e_outer.percentiles(),
        })
    }

    /// Publishes a RUNNING report if the last one is older than [`REPORT_INTERVAL_NS`].
    pub fn maybe_report(
        &self,
        variant: u32,
        stats: &CycleStats,
        fallbacks: u64,
        non_finite: u64,
        sim_time_ns: u64,
    ) -> Result<()> {
        if now_ns() - self.last_report_ns.get() >= REPORT_INTERVAL_NS {
            self.publish_status(
                phase::RUNNING,
                variant,
                stats,
                fallbacks,
                non_finite,
                sim_time_ns,
            )?;
        }
        Ok(())
    }

    /// After the final report: waits until the supervisor says STOP (it has read everything this
    /// process published) or `timeout` passes, so that no sample is lost with the process.
    pub fn linger(&self, timeout: Duration) -> Result<()> {
        let deadline = now_ns() + timeout.as_nanos() as u64;
        while !self.stop_requested()? && now_ns() < deadline {
            sleep_until_ns(now_ns() + 1_000_000);
        }
        Ok(())
    }

    /// Ends the process after its cycles: logs `error` if cycling failed (before the FAILED
    /// report, so the supervisor finds the reason in the log), publishes the final report,
    /// writes the misses, waits for the supervisor's STOP so that nothing published is lost,
    /// and returns the exit code.
    pub fn finish<E: std::fmt::Display>(
        &self,
        error: Option<&E>,
        variant: u32,
        stats: &CycleStats,
        counts: (u64, u64),
        sim_time_ns: u64,
    ) -> Result<std::process::ExitCode> {
        match (error, stop_signal()) {
            (Some(_), Some(why)) => eprintln!("{}: stopped: {why}", self.kind.name()),
            (Some(e), None) => eprintln!("{}: error: {e:#}", self.kind.name()),
            (None, _) => {}
        }
        let ph = if error.is_none() {
            phase::FINISHED
        } else {
            phase::FAILED
        };
        let (fallbacks, non_finite) = counts;
        self.publish_status(ph, variant, stats, fallbacks, non_finite, sim_time_ns)?;
        self.write_misses(stats)?;
        self.write_histograms(stats)?;
        self.linger(Duration::from_secs(10))?;
        let signal = SIGNAL.load(Ordering::Relaxed);
        Ok(if signal == libc::SIGHUP {
            std::process::ExitCode::from(EXIT_SUPERVISOR_LOST)
        } else if signal != 0 {
            std::process::ExitCode::from(128 + signal as u8)
        } else if error.is_none() {
            std::process::ExitCode::SUCCESS
        } else {
            std::process::ExitCode::FAILURE
        })
    }

    /// Writes this process's histograms to `<run_dir>/histograms-<process>.json`:
    /// `{ "<name>": [[value_ns, count], …] }` for each non-empty one (the supervisor merges the
    /// files into `histograms.json` and plots them).
    pub fn write_histograms(&self, stats: &CycleStats) -> Result<()> {
        let map: serde_json::Map<String, serde_json::Value> = stats
            .named_histograms()
            .into_iter()
            .map(|(name, h)| (name.to_owned(), serde_json::json!(h.buckets())))
            .collect();
        let path = self
            .args
            .run_dir
            .join(format!("histograms-{}.json", self.kind.name()));
        std::fs::write(&path, serde_json::Value::Object(map).to_string()).map_err(|e| {
            RigError::Io {
                what: format!("writing {}", path.display()),
                source: e,
            }
        })
    }

    /// Writes this process's deadline misses to `<run_dir>/misses-<process>.csv`.
    pub fn write_misses(&self, stats: &CycleStats) -> Result<()> {
        use std::fmt::Write as _;
        let mut text = String::from(MISSES_CSV_HEADER);
        for m in &stats.misses {
            let _ = writeln!(
                text,
                "{},{},{},{},{},{},{},{}",
                self.kind.name(),
                m.cycle,
                m.kind.name(),
                m.scheduled_ns,
                m.started_ns,
                m.ended_ns,
                m.started_ns.saturating_sub(m.scheduled_ns),
                m.ended_ns.saturating_sub(m.scheduled_ns),
            );
        }
        let path = self
            .args
            .run_dir
            .join(format!("misses-{}.csv", self.kind.name()));
        std::fs::write(&path, text).map_err(|e| RigError::Io {
            what: format!("writing {}", path.display()),
            source: e,
        })
    }
}

/// The end of a process's `main`: the exit code `result` carries, or `FAILURE` with the error
/// logged under `name` (setup errors; errors while cycling were reported by the executor).
pub fn exit<E: std::fmt::Display>(
    name: &str,
    result: std::result::Result<std::process::ExitCode, E>,
) -> std::process::ExitCode {
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("{name}: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// The start of a process in its own role: loads the scenario `args` names and [`place`]s the
/// process as `kind`.
pub fn load_and_place<O, I>(kind: ProcessKind, args: &ProcessArgs) -> Result<Scenario<O, I>>
where
    O: serde::de::DeserializeOwned,
    I: serde::de::DeserializeOwned,
{
    let s = crate::config::load(&args.config)?;
    place(kind.name(), kind, &s, args.mode)?;
    Ok(s)
}

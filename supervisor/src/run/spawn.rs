//! Starting, stopping and reaping the processes of a run: which processes a bridge mode needs,
//! the child processes with their logs, `processes.json`, and the cores kept awake meanwhile.

use std::fs::File;
use std::io::Write;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};

use bridge::config::BridgeMode;
use rig::config::Mode;
use rig::exec::{now_ns, pin_to_core, sleep_until_ns};
use rig::ipc::Outbox;
use rig::msg::{ProcessKind, ProcessStatus, RunControl, command};

use super::record::Recording;
use crate::hosts::remote::Remote;
use crate::summary::RestartRecord;

/// The processes a run starts: the three of the rig (and the estimator where it runs), or
/// those of the bridge's mode.
pub(super) fn kinds(bridge: Option<BridgeMode>, estimator: bool) -> &'static [ProcessKind] {
    use ProcessKind::{Estimator, Inner, Outer, Plant};
    match (bridge, estimator) {
        (Some(mode), _) => mode.processes(),
        (None, false) => &[Plant, Inner, Outer],
        (None, true) => &[Plant, Estimator, Inner, Outer],
    }
}

/// A process of the run: a child of the supervisor, or a process a remote host started.
#[derive(Debug)]
pub(crate) enum Handle {
    /// A child of this supervisor.
    Local(Child),
    /// Started by the run's remote host; its exit comes as the host's report.
    Remote {
        /// Its process id on that host.
        pid: u32,
        /// Which process it is.
        kind: ProcessKind,
        /// The host.
        host: Arc<Remote>,
    },
}

impl Handle {
    /// Its process id (on its host).
    pub fn id(&self) -> u32 {
        match self {
            Self::Local(c) => c.id(),
            Self::Remote { pid, .. } => *pid,
        }
    }

    /// Its exit, if it has exited (a remote one: if its host reported it).
    pub fn try_wait(&mut self) -> std::io::Result<Option<ExitStatus>> {
        match self {
            Self::Local(c) => c.try_wait(),
            Self::Remote { kind, host, .. } => Ok(host.exit_of(*kind).map(|(s, _)| s)),
        }
    }

    /// Kills it (a remote one: asks its host to).
    pub fn kill(&mut self) -> std::io::Result<()> {
        match self {
            Self::Local(c) => c.kill(),
            Self::Remote { kind, host, .. } => {
                host.kill(*kind);
                Ok(())
            }
        }
    }

    /// Waits for its exit (a remote one: up to [`STOP_GRACE`], while its host is reachable).
    pub fn wait(&mut self) -> std::io::Result<ExitStatus> {
        match self {
            Self::Local(c) => c.wait(),
            Self::Remote { kind, host, .. } => {
                let deadline = Instant::now() + STOP_GRACE;
                while Instant::now() < deadline && !host.lost() {
                    if let Some((s, _)) = host.exit_of(*kind) {
                        return Ok(s);
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
                Err(std::io::Error::other(format!(
                    "no exit reported by host `{}`",
                    host.host.name
                )))
            }
        }
    }

    /// The remote host it runs on, if any.
    pub fn remote(&self) -> Option<&Remote> {
        match self {
            Self::Local(_) => None,
            Self::Remote { host, .. } => Some(host),
        }
    }
}

/// A started process and what the supervisor knows of it.
#[derive(Debug)]
pub(super) struct Proc {
    pub kind: ProcessKind,
    pub child: Handle,
    pub log: PathBuf,
    pub exit: Option<ExitStatus>,
    pub status: Option<ProcessStatus>,
    /// The last status of each earlier instance (one per restart).
    pub earlier: Vec<ProcessStatus>,
    /// One record per restart, for `summary.json`.
    pub restarts: Vec<RestartRecord>,
    /// A restarted instance not yet sent START: when it was started.
    pub awaiting_start: Option<Instant>,
}

impl Proc {
    /// The phase of its last report is at least `phase` (see [`rig::msg::phase`]).
    pub fn reached(&self, phase: u32) -> bool {
        self.status.is_some_and(|s| s.phase >= phase)
    }

    /// Its last report is `phase`.
    pub fn is(&self, phase: u32) -> bool {
        self.status.is_some_and(|s| s.phase == phase)
    }
}

/// Makes the child of `command` die with this process: it gets SIGHUP when the thread that
/// spawned it ends (`PR_SET_PDEATHSIG`; every spawn happens on the run's main thread), and a
/// child whose parent died before that was set up exits before its `exec`. A supervisor killed
/// with SIGKILL (or by the OOM killer) so leaves no process flying; the child stops as on the
/// supervisor's STOP and exits with 129 (`rig::process::EXIT_SUPERVISOR_LOST`).
fn die_with_this_process(command: &mut Command) {
    // SAFETY: the hook runs in the forked child before `exec` and calls only async-signal-safe
    // functions (prctl, getppid); it allocates nothing.
    let parent = std::process::id() as libc::pid_t;
    unsafe {
        command.pre_exec(move || {
            if libc::prctl(
                libc::PR_SET_PDEATHSIG,
                libc::SIGHUP as libc::c_ulong,
                0,
                0,
                0,
            ) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            if libc::getppid() != parent {
                // the supervisor is gone (ESRCH: no such process), said without allocating
                return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
            }
            Ok(())
        });
    }
}

/// Starts the processes of one run, all with the same arguments.
#[derive(Debug)]
pub(crate) struct Spawner {
    pub config_path: PathBuf,
    pub run_dir: PathBuf,
    pub prefix: String,
    pub mode: Mode,
    /// This host's CLOCK_MONOTONIC minus the supervisor's \[ns\] (0 on the supervisor's).
    pub clock_offset_ns: i64,
    /// The run's wake board, given to every process started (a lockstep run whose processes
    /// all run on this host; see [`rig::wake`]).
    pub wake: Option<rig::wake::WakeBoard>,
}

impl Spawner {
    /// Starts one process; `restart` (why it is started again) appends to its log instead of
    /// creating it.
    pub fn spawn(&self, kind: ProcessKind, restart: Option<&str>) -> Result<(Child, PathBuf)> {
        let bin = sibling_binary(kind.name())?;
        let log = self
            .run_dir
            .join("logs")
            .join(format!("{}.log", kind.name()));
        let mut file = match restart {
            None => File::create(&log),
            Some(_) => File::options().append(true).create(true).open(&log),
        }
        .with_context(|| format!("opening {}", log.display()))?;
        if let Some(why) = restart {
            writeln!(file, "--- restarted by the supervisor after: {why}")?;
        }
        let mut command = Command::new(&bin);
        die_with_this_process(&mut command);
        if let Some(board) = &self.wake {
            let fd = board.raw_fd();
            command.arg("--wake-fd").arg(fd.to_string());
            // SAFETY: the hook runs in the forked child before `exec` and makes one fcntl call
            // (async-signal-safe); it allocates nothing.
            unsafe {
                command.pre_exec(move || rig::wake::WakeBoard::inherit_in_child(fd));
            }
        }
        let child = command
            .arg("--config")
            .arg(&self.config_path)
            .arg("--run-dir")
            .arg(&self.run_dir)
            .arg("--iox-prefix")
            .arg(&self.prefix)
            .arg("--mode")
            .arg(self.mode.name())
            .arg("--clock-offset-ns")
            .arg(self.clock_offset_ns.to_string())
            .stdin(Stdio::null())
            .stdout(file.try_clone()?)
            .stderr(file)
            .process_group(0)
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?;
        Ok((child, log))
    }

    /// Starts every process of `kinds` in order; the ones `remote` runs were started by its
    /// host (see [`Remote::start`]). The first that
    /// cannot be started ends the list; its name and the error are returned with the ones
    /// started.
    pub(super) fn start_all(
        &self,
        kinds: &[ProcessKind],
        remote: Option<&Arc<Remote>>,
    ) -> (Vec<Proc>, Option<(String, String)>) {
        let mut procs = Vec::new();
        for &kind in kinds {
            let log = self
                .run_dir
                .join("logs")
                .join(format!("{}.log", kind.name()));
            let started = match remote.filter(|h| h.host.processes.contains(&kind)) {
                Some(host) => match host.pids.iter().find(|(k, _)| *k == kind) {
                    Some(&(_, pid)) => Ok((
                        Handle::Remote {
                            pid,
                            kind,
                            host: host.clone(),
                        },
                        log,
                    )),
                    None => Err(anyhow!("host `{}` did not start it", host.host.name)),
                },
                None => self
                    .spawn(kind, None)
                    .map(|(c, log)| (Handle::Local(c), log)),
            };
            match started {
                Ok((child, log)) => procs.push(Proc {
                    kind,
                    child,
                    log,
                    exit: None,
                    status: None,
                    earlier: Vec::new(),
                    restarts: Vec::new(),
                    awaiting_start: None,
                }),
                Err(e) => return (procs, Some((kind.name().to_owned(), format!("{e:#}")))),
            }
        }
        (procs, None)
    }
}

fn sibling_binary(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the rig executable")?;
    let dir = exe
        .parent()
        .ok_or_else(|| anyhow!("rig executable has no directory"))?;
    let bin = dir.join(name);
    if bin.is_file() {
        Ok(bin)
    } else {
        bail!(
            "{} not found next to {}: build the whole workspace (`cargo build --release`)",
            name,
            exe.display()
        )
    }
}

/// The last `lines` lines of a log.
pub(crate) fn tail(path: &Path, lines: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

/// Writes `processes.json`: the PID of every process of the run (rewritten after a restart).
pub(super) fn write_pids(run_dir: &Path, procs: &[Proc]) -> Result<()> {
    let pids: std::collections::BTreeMap<&str, u32> = procs
        .iter()
        .map(|p| (p.kind.name(), p.child.id()))
        .collect();
    // Written aside and renamed, so that a reader never sees a half-written file.
    let tmp = run_dir.join(".processes.json.tmp");
    std::fs::write(&tmp, serde_json::to_string_pretty(&pids)? + "\n")
        .context("writing processes.json")?;
    std::fs::rename(&tmp, run_dir.join("processes.json")).context("writing processes.json")
}

/// How long the processes have to exit after STOP before they are killed.
const STOP_GRACE: Duration = Duration::from_secs(3);

/// Sends STOP (the processes linger until then so that nothing they published is lost), keeps
/// recording until every process has exited, kills whoever is still there after
/// [`STOP_GRACE`], and reaps them all (a zombie would keep its iceoryx2 resources).
pub(super) fn stop_and_reap(
    control: &Outbox<RunControl>,
    rec: &mut Recording,
    procs: &mut [Proc],
    notes: &mut Vec<String>,
) -> Result<()> {
    let _ = control.publish(RunControl {
        command: command::STOP,
        reserved: 0,
        epoch_ns: 0,
    });
    let deadline = Instant::now() + STOP_GRACE;
    loop {
        rec.drain(procs)?;
        for p in procs.iter_mut() {
            if p.exit.is_none() {
                p.exit = p.child.try_wait()?;
            }
        }
        if procs.iter().all(|p| p.exit.is_some() || gone(p)) {
            note_gone(procs, notes);
            return Ok(());
        }
        if Instant::now() > deadline {
            note_gone(procs, notes);
            for p in procs.iter_mut().filter(|p| p.exit.is_none() && !gone(p)) {
                let _ = p.child.kill();
                p.exit = p.child.wait().ok();
                notes.push(format!(
                    "{} did not stop within {STOP_GRACE:?} and was killed",
                    p.kind.name()
                ));
            }
            return Ok(());
        }
        sleep_until_ns(now_ns() + 1_000_000);
    }
}

/// A remote process whose host was lost: its end cannot be known here.
fn gone(p: &Proc) -> bool {
    p.child.remote().is_some_and(Remote::lost)
}

fn note_gone(procs: &[Proc], notes: &mut Vec<String>) {
    for p in procs.iter().filter(|p| p.exit.is_none() && gone(p)) {
        let note = format!(
            "{} ran on host `{}`, which was lost: its end is not known here (its host stops it)",
            p.kind.name(),
            p.child.remote().map_or("?", |r| r.host.name.as_str())
        );
        if !notes.contains(&note) {
            notes.push(note);
        }
    }
}

/// SCHED_IDLE spinner threads, one per core, that keep the cores from idling while a realtime
/// run is on (see `realtime.keep_cores_awake`); stopped when dropped.
#[derive(Debug)]
pub(super) struct KeepAwake {
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl KeepAwake {
    pub fn start(cores: &[usize]) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let threads = cores
            .iter()
            .map(|&core| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    if pin_to_core(core).is_err() {
                        return;
                    }
                    let param = libc::sched_param { sched_priority: 0 };
                    // SAFETY: plain syscall on the calling thread with a valid parameter.
                    if unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) } != 0 {
                        return; // never spin at normal priority
                    }
                    while !stop.load(Ordering::Relaxed) {
                        std::hint::spin_loop();
                    }
                })
            })
            .collect();
        Self { stop, threads }
    }
}

impl Drop for KeepAwake {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

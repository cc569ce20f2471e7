//! `rig run`: starts the plant and both loops as separate processes on a per-run iceoryx2
//! prefix, waits until every one is connected, runs the scenario, records it, stops and reaps
//! the processes, and writes the run directory. A failure of any process stops the rest, keeps
//! what was recorded, and is written to `summary.json` under `failure`.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{IsTerminal, Write};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use serde_json::{Value, json};

use inner_loop::config::InnerConfig;
use outer_loop::OuterConfig;
use rig::config::{Mode, Restart, Scenario};
use rig::exec::{now_ns, pin_to_core, sleep_until_ns};
use rig::ipc::{Inbox, Outbox, RECORDER_BUFFER, create_services, names, node, unique_prefix};
use rig::metrics::tracking;
use rig::msg::{
    AttitudeSetpoint, Percentiles, ProcessKind, ProcessStatus, RunControl, VehicleState, command,
    phase, state_flags,
};

use crate::recorder::Recorder;

/// The scenario type with every section typed.
pub type FullScenario = Scenario<OuterConfig, InnerConfig>;

/// The default scenario, embedded so that `rig run` works from anywhere.
pub const DEFAULT_SCENARIO: &str = include_str!("../../configs/helix-calm.toml");

/// Options of one run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Scenario file; `None` runs the embedded default.
    pub scenario: Option<PathBuf>,
    /// Timing mode override.
    pub mode: Option<Mode>,
    /// Run directory; default `runs/<name>-<mode>-<unix time>`.
    pub out: Option<PathBuf>,
    /// iceoryx2 prefix; default unique per run.
    pub iox_prefix: Option<String>,
    /// Suppress the progress line and the human summary.
    pub quiet: bool,
}

/// How long after the plant's last state every process must have reported FINISHED.
const END_GRACE: Duration = Duration::from_secs(2);

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigint(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// SCHED_IDLE spinner threads, one per core, that keep the cores from idling while a realtime
/// run is on (see `realtime.keep_cores_awake`); stopped when dropped.
struct KeepAwake {
    stop: std::sync::Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl KeepAwake {
    fn start(cores: &[usize]) -> Self {
        let stop = std::sync::Arc::new(AtomicBool::new(false));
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

/// Loads and fully validates a scenario: shared sections and both controller sections.
pub fn load_scenario(path: Option<&Path>) -> Result<(FullScenario, String, PathBuf)> {
    let (text, origin) = match path {
        Some(p) => (
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            p.to_path_buf(),
        ),
        None => (
            DEFAULT_SCENARIO.to_owned(),
            PathBuf::from("<embedded configs/helix-calm.toml>"),
        ),
    };
    let text = crate::params::resolve(&text, &origin)?;
    let s = scenario_from_text(&text, &origin)?;
    Ok((s, text, origin))
}

/// Parses and validates a scenario's text: every section typed and checked, every error naming
/// `origin`, the key, the value and what is allowed. Never panics, whatever the text (fuzzed in
/// `crate::fuzz`).
pub fn scenario_from_text(text: &str, origin: &Path) -> Result<FullScenario> {
    let origin = origin.to_path_buf();
    let text = crate::params::resolve(text, &origin)?;
    let s: FullScenario = rig::config::parse(&text, &origin)?;
    s.validate().map_err(|e| e.in_file(&origin))?;
    s.outer.validate().map_err(|e| {
        anyhow!(
            "{}: key `outer.{}` = {}: allowed is {}",
            origin.display(),
            e.key,
            e.value,
            e.allowed
        )
    })?;
    s.inner.validate().map_err(|e| {
        anyhow!(
            "{}: key `inner.{}` = {}: allowed is {}",
            origin.display(),
            e.key,
            e.value,
            e.allowed
        )
    })?;
    if let Some(b) = &s.bridge {
        let cfg = bridge::config::BridgeConfig::from_value(b.clone())
            .map_err(|e| anyhow!("{}: [bridge]: {e}", origin.display()))?;
        match cfg.mode {
            bridge::config::BridgeMode::Px4Sim => {}
            bridge::config::BridgeMode::Offboard if s.run.mode != Mode::Realtime => bail!(
                "{}: key `run.mode` = \"{}\": allowed with bridge.mode = \"offboard\" is \"realtime\" (an offboard client cannot follow the rig's lockstep clock)",
                origin.display(),
                s.run.mode.name()
            ),
            bridge::config::BridgeMode::Offboard | bridge::config::BridgeMode::Px4Inner => {}
        }
    }
    let hover = s.vehicle.mass_kg * s.vehicle.gravity_m_s2;
    if (s.inner.hover_thrust_n - hover).abs() > 1e-6 * hover {
        bail!(
            "{}: key `inner.hover_thrust_n` = {}: allowed is the vehicle's weight m g = {hover} N",
            origin.display(),
            s.inner.hover_thrust_n
        );
    }
    Ok(s)
}

/// A started child process.
struct Proc {
    kind: ProcessKind,
    child: Child,
    log: PathBuf,
    exit: Option<ExitStatus>,
    status: Option<ProcessStatus>,
    /// The last status of each earlier instance (one per restart).
    earlier: Vec<ProcessStatus>,
    /// One record per restart, for `summary.json`.
    restarts: Vec<Value>,
    /// A restarted instance not yet sent START: when it was started.
    awaiting_start: Option<Instant>,
}

fn tail(path: &Path, lines: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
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

fn pct_us(p: &Percentiles) -> Value {
    let us = |ns: u64| ns as f64 / 1000.0;
    json!({
        "count": p.count, "p50": us(p.p50_ns), "p90": us(p.p90_ns), "p99": us(p.p99_ns),
        "p999": us(p.p999_ns), "max": us(p.max_ns),
    })
}

/// Runs a scenario; returns the run directory and whether it succeeded.
pub fn run(opts: &RunOptions) -> Result<(PathBuf, bool)> {
    let (scenario, text, origin) = load_scenario(opts.scenario.as_deref())?;
    let mode = opts.mode.unwrap_or(scenario.run.mode);
    let bridge_mode = match &scenario.bridge {
        Some(b) => Some(bridge::config::BridgeConfig::from_value(b.clone())?.mode),
        None => None,
    };
    let offboard = bridge_mode == Some(bridge::config::BridgeMode::Offboard);
    if offboard && mode != Mode::Realtime {
        bail!(
            "--mode {}: bridge.mode = \"offboard\" runs in realtime only (an offboard client cannot follow the rig's lockstep clock)",
            mode.name()
        );
    }
    let run_dir = match &opts.out {
        Some(d) => d.clone(),
        None => PathBuf::from("runs").join(format!(
            "{}-{}-{}",
            scenario.run.name,
            mode.name(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs())
        )),
    };
    std::fs::create_dir_all(run_dir.join("logs"))
        .with_context(|| format!("creating {}", run_dir.display()))?;
    let config_path = run_dir.join("config.toml");
    let mut resolved = format!(
        "# scenario: {}\n# mode of this run: {}\n",
        origin.display(),
        mode.name()
    );
    resolved.push_str(&text);
    std::fs::write(&config_path, resolved)
        .with_context(|| format!("writing {}", config_path.display()))?;

    let prefix = opts.iox_prefix.clone().unwrap_or_else(unique_prefix);
    let node = node(&prefix, "supervisor")?;
    let _services = create_services(&node, mode)?;
    let states = Inbox::<VehicleState>::open(&node, names::STATE, None, RECORDER_BUFFER)?;
    let setpoints = Inbox::<AttitudeSetpoint>::open(&node, names::SETPOINT, None, RECORDER_BUFFER)?;
    let statuses = Inbox::<ProcessStatus>::open(&node, names::STATUS, None, 256)?;
    let control = Outbox::<RunControl>::open(&node, names::CONTROL, None, false)?;
    let mut recorder =
        Recorder::create(&run_dir.join("trajectory.csv"), scenario.reference.clone())?;

    // SAFETY: installing a handler that only stores to an atomic is async-signal-safe.
    unsafe { libc::signal(libc::SIGINT, on_sigint as *const () as libc::sighandler_t) };

    let wall = Instant::now();
    let mut procs = Vec::new();
    let mut failure: Option<(String, String)> = None;
    // With a bridge in px4-sim mode, PX4 flies: the bridge takes both loops' places; in
    // offboard mode an offboard client is the outer loop: the bridge takes the outer loop's;
    // in px4-inner mode PX4 is the inner loop: the bridge takes the inner loop's.
    let kinds: &[ProcessKind] = match bridge_mode {
        Some(bridge::config::BridgeMode::Offboard) => {
            &[ProcessKind::Plant, ProcessKind::Inner, ProcessKind::Bridge]
        }
        Some(bridge::config::BridgeMode::Px4Inner) => {
            &[ProcessKind::Plant, ProcessKind::Outer, ProcessKind::Bridge]
        }
        Some(_) => &[ProcessKind::Plant, ProcessKind::Bridge],
        None => &[ProcessKind::Plant, ProcessKind::Inner, ProcessKind::Outer],
    };
    // The bridge becomes ready only once PX4 (or the offboard client) has connected.
    let ready_timeout = match scenario.bridge {
        Some(_) => Duration::from_secs(3600),
        None => Duration::from_secs(30),
    };
    // Starts one process; `restart` appends to its log instead of creating it.
    let spawn = |kind: ProcessKind, restart: Option<&str>| -> Result<(Child, PathBuf)> {
        let bin = sibling_binary(kind.name())?;
        let log = run_dir.join("logs").join(format!("{}.log", kind.name()));
        let mut file = match restart {
            None => File::create(&log),
            Some(_) => File::options().append(true).create(true).open(&log),
        }
        .with_context(|| format!("opening {}", log.display()))?;
        if let Some(why) = restart {
            writeln!(file, "--- restarted by the supervisor after: {why}")?;
        }
        let child = Command::new(&bin)
            .arg("--config")
            .arg(&config_path)
            .arg("--run-dir")
            .arg(&run_dir)
            .arg("--iox-prefix")
            .arg(&prefix)
            .arg("--mode")
            .arg(mode.name())
            .stdin(Stdio::null())
            .stdout(file.try_clone()?)
            .stderr(file)
            .process_group(0)
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?;
        Ok((child, log))
    };
    for &kind in kinds {
        match spawn(kind, None) {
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
            Err(e) => {
                failure = Some((kind.name().to_owned(), format!("{e:#}")));
                break;
            }
        }
    }

    write_pids(&run_dir, &procs)?;
    let awake = match mode {
        Mode::Realtime if scenario.realtime.keep_cores_awake => {
            let r = &scenario.realtime;
            let mut cores = vec![r.plant_core, r.inner_core, r.outer_core];
            cores.sort_unstable();
            cores.dedup();
            Some(KeepAwake::start(&cores))
        }
        _ => None,
    };
    let sup_core = match mode {
        Mode::Lockstep => scenario.lockstep.supervisor_core,
        Mode::Realtime => scenario.realtime.supervisor_core,
    };
    let mut notes = Vec::new();
    if let Err(e) = pin_to_core(sup_core) {
        notes.push(format!("supervisor not pinned: {e}"));
    }

    // Wait until every process is connected and ready.
    let mut started = false;
    let mut epoch_ns = 0u64;
    let ready_deadline = Instant::now() + ready_timeout;
    let total_ns = scenario.plant_steps() * scenario.rates.plant_period_ns();
    let tty = std::io::stderr().is_terminal() && !opts.quiet;
    let mut last_progress = Instant::now();
    let mut last_flush = Instant::now();
    let mut finished_at: Option<Instant> = None;
    let mut got_end = false;
    let mut end_seen: Option<Instant> = None;
    let mut pending_states: Vec<VehicleState> = Vec::with_capacity(RECORDER_BUFFER);

    loop {
        if INTERRUPTED.load(Ordering::SeqCst) && failure.is_none() {
            failure = Some(("supervisor".into(), "interrupted (SIGINT)".into()));
        }
        // Statuses.
        statuses.drain(|s, _| {
            // By pid: a late report of a replaced instance is not the new one's.
            if let Some(p) = procs
                .iter_mut()
                .find(|p| p.kind as u32 == s.process && p.child.id() == s.pid)
            {
                p.status = Some(*s);
            }
        })?;
        // Record: states first, then setpoints (see recorder docs).
        pending_states.clear();
        states.drain(|s, _| pending_states.push(*s))?;
        setpoints.drain(|sp, _| recorder.on_setpoint(*sp))?;
        for s in &pending_states {
            got_end |= s.flags & state_flags::END_OF_RUN != 0;
            recorder.on_state(*s)?;
        }
        // Children: a failed one is restarted if its policy allows, else the run fails.
        let mut restarted = false;
        for p in &mut procs {
            let mut why = None;
            if p.exit.is_none()
                && let Some(st) = p.child.try_wait()?
            {
                p.exit = Some(st);
                let finished = p.status.is_some_and(|s| s.phase == phase::FINISHED);
                if !(st.success() && finished) {
                    why = Some(format!(
                        "{} exited ({st}) {}; last log lines:\n{}",
                        p.kind.name(),
                        if finished {
                            "after finishing"
                        } else {
                            "before finishing"
                        },
                        tail(&p.log, 8)
                    ));
                }
            }
            if why.is_none() && p.status.is_some_and(|s| s.phase == phase::FAILED) {
                why = Some(format!(
                    "{} reported a failure; last log lines:\n{}",
                    p.kind.name(),
                    tail(&p.log, 4)
                ));
            }
            let Some(why) = why else { continue };
            if failure.is_some() {
                continue;
            }
            let policy = scenario.supervision.policy(p.kind);
            let may_restart = mode == Mode::Realtime
                && started
                && !got_end
                && policy.restart == Restart::OnFailure
                && (p.restarts.len() as u32) < policy.max_restarts;
            if !may_restart {
                failure = Some((p.kind.name().to_owned(), why));
                continue;
            }
            // Restart: make sure the old instance is gone, free its iceoryx2 ports, start a
            // new one; it gets START (with the run's epoch) once it reports READY.
            if p.exit.is_none() {
                let _ = p.child.kill();
                p.exit = p.child.wait().ok();
            }
            let _ = rig::ipc::remove_dead_nodes(&node);
            let cause = why
                .split("; last log lines")
                .next()
                .unwrap_or_default()
                .to_owned();
            match spawn(p.kind, Some(&cause)) {
                Ok((child, _)) => {
                    let sim_s = recorder
                        .last_state
                        .map_or(0.0, |st| st.sim_time_ns as f64 * 1e-9);
                    eprintln!(
                        "rig: {} failed at t = {sim_s:.3} s ({cause}); restarting ({} of {})",
                        p.kind.name(),
                        p.restarts.len() + 1,
                        policy.max_restarts
                    );
                    p.earlier.extend(p.status.take());
                    p.restarts.push(json!({
                        "sim_time_s": sim_s,
                        "wall_s": wall.elapsed().as_secs_f64(),
                        "cause": cause,
                        "old_pid": p.child.id(),
                        "new_pid": child.id(),
                    }));
                    p.child = child;
                    p.exit = None;
                    p.awaiting_start = Some(Instant::now());
                    restarted = true;
                }
                Err(e) => {
                    failure = Some((
                        p.kind.name().to_owned(),
                        format!("{why}\nrestarting it failed: {e:#}"),
                    ));
                }
            }
        }
        if restarted {
            write_pids(&run_dir, &procs)?;
        }
        // A restarted instance that is ready joins the running rig on the run's grid.
        for p in &mut procs {
            let Some(since) = p.awaiting_start else {
                continue;
            };
            if p.status.is_some_and(|s| s.phase >= phase::READY) {
                control.publish(RunControl {
                    command: command::START,
                    reserved: 0,
                    epoch_ns,
                })?;
                if let Some(r) = p.restarts.last_mut() {
                    r["ready_after_ms"] = json!(since.elapsed().as_secs_f64() * 1e3);
                }
                p.awaiting_start = None;
            } else if since.elapsed() > Duration::from_secs(30) && failure.is_none() {
                failure = Some((
                    p.kind.name().to_owned(),
                    "restarted, but did not become ready within 30 s".to_owned(),
                ));
            }
        }
        if failure.is_some() {
            break;
        }
        if !started {
            let all_ready = procs.len() == kinds.len()
                && procs
                    .iter()
                    .all(|p| p.status.is_some_and(|s| s.phase >= phase::READY));
            if all_ready {
                epoch_ns = now_ns() + scenario.realtime.start_delay_ms * 1_000_000;
                control.publish(RunControl {
                    command: command::START,
                    reserved: 0,
                    epoch_ns,
                })?;
                started = true;
            } else if Instant::now() > ready_deadline {
                let missing: Vec<&str> = procs
                    .iter()
                    .filter(|p| p.status.is_none_or(|s| s.phase < phase::READY))
                    .map(|p| p.kind.name())
                    .collect();
                failure = Some((
                    missing.join(", "),
                    format!("did not become ready within {ready_timeout:?}"),
                ));
                break;
            }
        }
        let all_finished = started
            && procs
                .iter()
                .all(|p| p.status.is_some_and(|s| s.phase == phase::FINISHED));
        if all_finished && got_end {
            finished_at.get_or_insert_with(Instant::now);
            break;
        }
        // The plant ended the run; whoever has not finished shortly after is hung.
        if got_end {
            let ended = *end_seen.get_or_insert_with(Instant::now);
            if ended.elapsed() > END_GRACE {
                let hung: Vec<&str> = procs
                    .iter()
                    .filter(|p| p.status.is_none_or(|s| s.phase != phase::FINISHED))
                    .map(|p| p.kind.name())
                    .collect();
                failure = Some((
                    hung.join(", "),
                    format!(
                        "did not finish within {END_GRACE:?} of the end of the run (hung or stopped)"
                    ),
                ));
                break;
            }
        }
        if last_flush.elapsed() > Duration::from_millis(500) {
            recorder.flush()?;
            last_flush = Instant::now();
        }
        if started
            && !opts.quiet
            && last_progress.elapsed() > Duration::from_millis(if tty { 100 } else { 5000 })
        {
            let sim = recorder.last_state.map_or(0, |s| s.sim_time_ns);
            let pct = 100.0 * sim as f64 / total_ns.max(1) as f64;
            let line = format!(
                "[{}] t = {:6.2} / {:.2} s ({pct:3.0} %), wall {:.2} s",
                mode.name(),
                sim as f64 * 1e-9,
                total_ns as f64 * 1e-9,
                wall.elapsed().as_secs_f64()
            );
            if tty {
                eprint!("\r{line}");
            } else {
                eprintln!("{line}");
            }
            last_progress = Instant::now();
        }
        sleep_until_ns(now_ns() + 1_000_000);
    }
    let wall_s = finished_at
        .map_or_else(|| wall.elapsed(), |t| t.duration_since(wall))
        .as_secs_f64();
    let detected_s = wall.elapsed().as_secs_f64();
    let detected_unix_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64);
    if tty {
        eprintln!();
    }

    drop(awake);
    // Stop everyone (they linger until STOP so that nothing they published is lost), reap.
    let _ = control.publish(RunControl {
        command: command::STOP,
        reserved: 0,
        epoch_ns: 0,
    });
    let stop_deadline = Instant::now() + Duration::from_secs(3);
    loop {
        statuses.drain(|s, _| {
            // By pid: a late report of a replaced instance is not the new one's.
            if let Some(p) = procs
                .iter_mut()
                .find(|p| p.kind as u32 == s.process && p.child.id() == s.pid)
            {
                p.status = Some(*s);
            }
        })?;
        pending_states.clear();
        states.drain(|s, _| pending_states.push(*s))?;
        setpoints.drain(|sp, _| recorder.on_setpoint(*sp))?;
        for s in &pending_states {
            recorder.on_state(*s)?;
        }
        for p in &mut procs {
            if p.exit.is_none() {
                p.exit = p.child.try_wait()?;
            }
        }
        if procs.iter().all(|p| p.exit.is_some()) {
            break;
        }
        if Instant::now() > stop_deadline {
            for p in &mut procs {
                if p.exit.is_none() {
                    let _ = p.child.kill();
                    p.exit = p.child.wait().ok();
                    notes.push(format!(
                        "{} did not stop within 3 s and was killed",
                        p.kind.name()
                    ));
                }
            }
            break;
        }
        sleep_until_ns(now_ns() + 1_000_000);
    }
    if failure.is_none() {
        for p in &procs {
            if let Some(st) = p.exit
                && !st.success()
            {
                failure = Some((
                    p.kind.name().to_owned(),
                    format!("{} exited with {st} at the end of the run", p.kind.name()),
                ));
            }
        }
    }
    recorder.finish()?;
    notes.extend(crate::report::merge_timing_files(&run_dir)?);
    if mode == Mode::Realtime {
        let r = &scenario.rates;
        let periods: Vec<(&str, u64)> = procs
            .iter()
            .map(|p| {
                let hz = match p.kind {
                    ProcessKind::Plant | ProcessKind::Bridge => r.plant_hz,
                    ProcessKind::Inner => r.inner_hz,
                    ProcessKind::Outer => r.outer_hz,
                };
                (p.kind.name(), 1_000_000_000 / u64::from(hz))
            })
            .collect();
        let sim_s = recorder
            .last_state
            .map_or(0.0, |st| st.sim_time_ns as f64 * 1e-9);
        for (what, outcome) in crate::plots::timing_plots(&run_dir, epoch_ns, sim_s, &periods) {
            if let Err(e) = outcome {
                notes.push(format!("{what} not drawn: {e:#}"));
            }
        }
    }
    match rig::ipc::remove_dead_nodes(&node) {
        Ok(0) => {}
        Ok(n) => notes.push(format!(
            "removed the iceoryx2 resources of {n} dead process(es)"
        )),
        Err(e) => notes.push(format!("could not clean up dead iceoryx2 nodes: {e}")),
    }

    let mut summary = summarize(
        &scenario,
        mode,
        wall_s,
        &recorder,
        &procs,
        failure.as_ref(),
        &notes,
        &prefix,
    );
    summary["epoch_ns"] = json!(epoch_ns);
    summary["restarts"] = json!(procs.iter().map(|p| p.restarts.len()).sum::<usize>());
    if let Some(f) = summary.get_mut("failure").and_then(Value::as_object_mut) {
        f.insert("detected_after_start_s".into(), json!(detected_s));
        f.insert("detected_unix_ms".into(), json!(detected_unix_ms));
    }
    let summary_path = run_dir.join("summary.json");
    std::fs::write(
        &summary_path,
        serde_json::to_string_pretty(&summary)? + "\n",
    )
    .with_context(|| format!("writing {}", summary_path.display()))?;
    write_timing(&run_dir, &procs)?;
    if !opts.quiet {
        print_summary(&summary, &run_dir);
    }
    if let Some((who, why)) = &failure {
        eprintln!("rig: run failed in {who}: {why}");
    }
    Ok((run_dir, failure.is_none()))
}

/// Writes `processes.json`: the PID of every process of the run (rewritten after a restart).
fn write_pids(run_dir: &Path, procs: &[Proc]) -> Result<()> {
    let pids: serde_json::Map<String, Value> = procs
        .iter()
        .map(|p| (p.kind.name().to_owned(), json!(p.child.id())))
        .collect();
    // Written aside and renamed, so that a reader never sees a half-written file.
    let tmp = run_dir.join(".processes.json.tmp");
    std::fs::write(
        &tmp,
        serde_json::to_string_pretty(&Value::Object(pids))? + "\n",
    )
    .context("writing processes.json")?;
    std::fs::rename(&tmp, run_dir.join("processes.json")).context("writing processes.json")
}

/// A process's timing block. After restarts the counters are totals over every instance (an
/// earlier instance's as of its last report, at most 0.5 s before it died); the percentiles are
/// the last instance's.
fn process_timing(p: &Proc) -> Value {
    let Some(s) = &p.status else {
        return json!({ "phase": "never reported", "restarts": p.restarts });
    };
    let total = |f: fn(&ProcessStatus) -> u64| f(s) + p.earlier.iter().map(f).sum::<u64>();
    json!({
        "phase": match s.phase { phase::READY => "ready", phase::RUNNING => "running", phase::FINISHED => "finished", phase::FAILED => "failed", _ => "unknown" },
        "cycles": total(|s| s.cycles),
        "deadline_misses": total(|s| s.deadline_misses),
        "late_starts": total(|s| s.late_starts),
        "skipped_cycles": total(|s| s.skipped_cycles),
        "fallbacks": total(|s| s.fallbacks),
        "non_finite": total(|s| s.non_finite),
        "failsafe_cycles": total(|s| s.failsafe_cycles),
        "compute_us": pct_us(&s.compute),
        "lateness_us": pct_us(&s.lateness),
        "input_age_us": pct_us(&s.input_age),
        "hop_latency_us": pct_us(&s.hop),
        "restarts": p.restarts,
    })
}

#[allow(clippy::too_many_arguments)]
fn summarize(
    s: &FullScenario,
    mode: Mode,
    wall_s: f64,
    rec: &Recorder,
    procs: &[Proc],
    failure: Option<&(String, String)>,
    notes: &[String],
    prefix: &str,
) -> Value {
    let all = tracking(&rec.samples, 0.0);
    let late = tracking(&rec.samples, 5.0);
    let mut timing = serde_json::Map::new();
    let mut controllers = BTreeMap::new();
    for p in procs {
        timing.insert(p.kind.name().to_owned(), process_timing(p));
        if let Some(st) = &p.status {
            match p.kind {
                ProcessKind::Outer => {
                    let v = outer_loop::OuterVariant::from_u32(st.variant)
                        .map_or("unknown", |v| v.name());
                    controllers.insert("outer", v);
                }
                ProcessKind::Inner => {
                    let v = inner_loop::InnerVariant::from_u32(st.variant)
                        .map_or("unknown", |v| v.name());
                    controllers.insert("inner", v);
                }
                ProcessKind::Bridge if st.variant == bridge::controller_id::OFFBOARD => {
                    controllers.insert("outer", "mavlink offboard client (bridge)");
                }
                ProcessKind::Bridge if st.variant == bridge::controller_id::PX4_INNER => {
                    controllers.insert("inner", "px4 (bridge)");
                }
                ProcessKind::Bridge => {
                    controllers.insert("outer", "px4 (bridge)");
                    controllers.insert("inner", "px4 (bridge)");
                }
                ProcessKind::Plant => {}
            }
        }
    }
    if let Some(plant) = procs
        .iter()
        .find(|p| p.kind == ProcessKind::Plant)
        .and_then(|p| p.status.as_ref())
    {
        timing.insert("e2e_latency_us".into(), pct_us(&plant.e2e));
    }
    let sim_s = rec
        .last_state
        .map_or(0.0, |st| st.sim_time_ns as f64 * 1e-9);
    json!({
        "ok": failure.is_none(),
        "scenario": s.run.name,
        "mode": mode.name(),
        "duration_s": sim_s,
        "planned_duration_s": s.run.duration_s,
        "wall_s": wall_s,
        "realtime_factor": if wall_s > 0.0 { sim_s / wall_s } else { 0.0 },
        "iox_prefix": prefix,
        "rates_hz": { "plant": s.rates.plant_hz, "inner": s.rates.inner_hz, "outer": s.rates.outer_hz },
        "controllers": controllers,
        "wind": s.wind.enabled,
        "tracking": {
            "samples": all.samples,
            "mean_m": all.mean_m,
            "mae_m": all.mae_m,
            "variance_m2": all.variance_m2,
            "rmse_m": all.rmse_m,
            "max_err_m": all.max_err_m,
            "control_effort_rad_s": all.control_effort_rad_s,
            "mae_after_5s_m": late.mae_m,
            "rmse_after_5s_m": late.rmse_m,
            "max_err_after_5s_m": late.max_err_m,
        },
        "timing": timing,
        "recorder": {
            "rows": rec.samples.len() as u64 + rec.non_finite_rows,
            "dropped_states": rec.dropped_states,
            "non_finite_rows": rec.non_finite_rows,
        },
        "notes": notes,
        "failure": failure.map(|(who, why)| json!({ "process": who, "cause": why, "sim_time_s": sim_s })),
    })
}

fn write_timing(run_dir: &Path, procs: &[Proc]) -> Result<()> {
    let mut m = serde_json::Map::new();
    for p in procs {
        let mut v = process_timing(p);
        if let (Some(s), Value::Object(o)) = (&p.status, &mut v)
            && p.kind == ProcessKind::Plant
        {
            o.insert("e2e_latency_us".into(), pct_us(&s.e2e));
            o.insert("e2e_outer_latency_us".into(), pct_us(&s.e2e_outer));
        }
        m.insert(p.kind.name().to_owned(), v);
    }
    let path = run_dir.join("timing.json");
    std::fs::write(
        &path,
        serde_json::to_string_pretty(&Value::Object(m))? + "\n",
    )
    .with_context(|| format!("writing {}", path.display()))
}

fn print_summary(s: &Value, run_dir: &Path) {
    let t = &s["tracking"];
    let f = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "run:       {}", run_dir.display());
    let _ = writeln!(
        out,
        "scenario:  {} ({}), outer {} / inner {}, {:.2} s simulated in {:.3} s wall",
        s["scenario"].as_str().unwrap_or("?"),
        s["mode"].as_str().unwrap_or("?"),
        s["controllers"]["outer"].as_str().unwrap_or("?"),
        s["controllers"]["inner"].as_str().unwrap_or("?"),
        f(&s["duration_s"]),
        f(&s["wall_s"]),
    );
    let _ = writeln!(
        out,
        "MAE 0-end: x {:.4}  y {:.4}  z {:.4} m   RMSE {:.4} m   max {:.4} m",
        f(&t["mae_m"]["x"]),
        f(&t["mae_m"]["y"]),
        f(&t["mae_m"]["z"]),
        f(&t["rmse_m"]),
        f(&t["max_err_m"]),
    );
    let _ = writeln!(
        out,
        "MAE >5 s:  x {:.4}  y {:.4}  z {:.4} m",
        f(&t["mae_after_5s_m"]["x"]),
        f(&t["mae_after_5s_m"]["y"]),
        f(&t["mae_after_5s_m"]["z"]),
    );
    for name in ProcessKind::ALL.map(ProcessKind::name) {
        // Only the processes that ran (in px4-sim the bridge stands in for the inner loop).
        let p = &s["timing"][name];
        if p.is_null() {
            continue;
        }
        let _ = writeln!(
            out,
            "{name:<11} cycles {:>6}  misses {:>4}  compute p50 {:.1} us  p99 {:.1} us  max {:.1} us",
            p["cycles"].as_u64().unwrap_or(0),
            p["deadline_misses"].as_u64().unwrap_or(0),
            f(&p["compute_us"]["p50"]),
            f(&p["compute_us"]["p99"]),
            f(&p["compute_us"]["max"]),
        );
    }
}

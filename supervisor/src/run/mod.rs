//! `rig run`: starts the plant and both loops as separate processes on a per-run iceoryx2
//! prefix, waits until every one is connected, runs the scenario, records it, stops and reaps
//! the processes, and writes the run directory. A failure of any process stops the rest, keeps
//! what was recorded, and is written to `summary.json` under `failure`.
//!
//! [`spawn`] starts, stops and reaps the processes; [`watch`] is the supervisor's loop while
//! the run is on, with its state in one [`watch::RunState`]; [`restart`] handles a failed
//! process; [`record`] takes in states, setpoints and status reports; [`summarize`] writes
//! `summary.json` and `timing.json`.

mod record;
mod restart;
pub(crate) mod spawn;
mod summarize;
mod watch;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicU64;
use std::time::Instant;

use anyhow::{Context, Result, anyhow, bail};

use inner_loop::config::InnerConfig;
use outer_loop::OuterConfig;
use rig::config::{LiveConfig, Mode, Scenario};
use rig::exec::pin_to_core;
use rig::ipc::{Outbox, create_services, names, node, unique_prefix};
use rig::msg::{ProcessKind, RunControl};

use crate::flight_record::{FlightRecord, Setup};
use crate::hosts::remote::Remote;
use crate::overrides::Set;
use record::Recording;
use spawn::{KeepAwake, Spawner};
use summarize::Ending;
use watch::{Ctx, RunState};

/// How long the supervisor waits for a remote host's files after its processes exited.
const REMOTE_FILES_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

/// The scenario type with every section typed.
pub type FullScenario = Scenario<OuterConfig, InnerConfig>;

/// The default scenario, embedded so that `rig run` works from anywhere.
pub const DEFAULT_SCENARIO: &str = include_str!("../../../configs/helix-calm.toml");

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
    /// Serve the run live to Foxglove on this address (`host:port`); overrides `[live]`.
    pub live: Option<String>,
    /// Set to the realtime grid's epoch (ns, CLOCK_MONOTONIC) when START is sent: how
    /// `rig bench realtime` puts its baseline timers on the processes' grids.
    pub epoch: Option<Arc<AtomicU64>>,
    /// Keys of the scenario overridden (`--set`), in order.
    pub set: Vec<Set>,
}

impl RunOptions {
    /// A run of `scenario` in `mode` into `out`, as the benchmarks and experiments start one:
    /// a unique prefix, nothing printed, no live view.
    pub fn quiet(scenario: PathBuf, mode: Mode, out: PathBuf) -> Self {
        Self {
            scenario: Some(scenario),
            mode: Some(mode),
            out: Some(out),
            iox_prefix: None,
            quiet: true,
            live: None,
            epoch: None,
            set: Vec::new(),
        }
    }
}

/// Loads and fully validates a scenario, `sets` laid on its keys first: shared sections and
/// both controller sections.
pub fn load_scenario(path: Option<&Path>, sets: &[Set]) -> Result<(FullScenario, String, PathBuf)> {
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
    let text =
        crate::overrides::apply(&text, sets).with_context(|| format!("{}", origin.display()))?;
    let text = crate::params::resolve(&text, &origin)?;
    let s = scenario_from_text(&text, &origin).map_err(|e| match sets {
        [] => e,
        _ => e.context(format!(
            "with {}",
            sets.iter()
                .map(|s| format!("--set {s}"))
                .collect::<Vec<_>>()
                .join(" ")
        )),
    })?;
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
    s.outer
        .validate()
        .map_err(|e| e.under("outer").in_file(&origin))?;
    s.inner
        .validate()
        .map_err(|e| e.under("inner").in_file(&origin))?;
    if let Some(b) = &s.bridge {
        let cfg = bridge::config::BridgeConfig::from_value(b.clone())
            .map_err(|e| anyhow!("{}: [bridge]: {e}", origin.display()))?;
        cfg.validate_in(&s, s.run.mode)
            .map_err(|e| anyhow!("{}: {e}", origin.display()))?;
        if cfg.mode.realtime_only() && s.run.mode != Mode::Realtime {
            bail!(
                "{}: key `run.mode` = \"{}\": allowed with bridge.mode = \"{}\" is \"realtime\" (an offboard client cannot follow the rig's lockstep clock)",
                origin.display(),
                s.run.mode.name(),
                cfg.mode.name()
            );
        }
    }
    Ok(s)
}

/// A run's iceoryx2 prefix, given back ([`rig::ipc::release_prefix`]) when dropped: after the
/// supervisor's own node and ports, and the children reaped, nothing of the run stays in
/// `/dev/shm`. (A prefix still in use, by a child that would not stop, is kept.)
struct PrefixLease(String);

impl Drop for PrefixLease {
    fn drop(&mut self) {
        if let Err(e) = rig::ipc::release_prefix(&self.0) {
            eprintln!("rig: iceoryx2 prefix {} not given back: {e}", self.0);
        }
    }
}

/// Gives back the prefixes of runs whose supervisor died (`rig clean`, and before every run):
/// how many.
pub fn clean_orphans() -> usize {
    rig::ipc::orphaned_prefixes()
        .iter()
        .filter(|p| rig::ipc::release_prefix(p).is_ok_and(|r| r.counter_removed))
        .count()
}

/// Runs a scenario; returns the run directory and whether it succeeded.
pub fn run(opts: &RunOptions) -> Result<(PathBuf, bool)> {
    let (scenario, text, origin) = load_scenario(opts.scenario.as_deref(), &opts.set)?;
    let mode = opts.mode.unwrap_or(scenario.run.mode);
    let bridge_mode = match &scenario.bridge {
        Some(b) => {
            let cfg = bridge::config::BridgeConfig::from_value(b.clone())?;
            // Again with the run's mode (`--mode` may differ from the scenario's).
            cfg.validate_in(&scenario, mode)
                .map_err(|e| anyhow!("{}: {e} (with --mode {})", origin.display(), mode.name()))?;
            if !opts.quiet {
                for (name, t) in cfg.links() {
                    println!(
                        "bridge {}{}",
                        bridge::config::BridgeConfig::describe(name, &t),
                        if cfg.signed(name) {
                            " (MAVLink 2 signed)"
                        } else {
                            ""
                        }
                    );
                }
            }
            Some(cfg.mode)
        }
        None => None,
    };
    if let Some(b) = bridge_mode
        && b.realtime_only()
        && mode != Mode::Realtime
    {
        bail!(
            "--mode {}: bridge.mode = \"{}\" runs in realtime only (an offboard client cannot follow the rig's lockstep clock)",
            mode.name(),
            b.name()
        );
    }
    if scenario.hosts.is_some() && mode == Mode::Lockstep {
        bail!(
            "--mode lockstep: allowed with [hosts] is {}",
            rig::config::LOCKSTEP_ACROSS_HOSTS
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
    // A remote host that does not answer, or runs another version, is refused here, before
    // anything of the run exists.
    let run_name = run_dir
        .file_name()
        .map_or_else(|| "run".to_owned(), |n| n.to_string_lossy().into_owned());
    let mut remote = match &scenario.hosts {
        Some(h) => {
            let fifo = match mode {
                Mode::Realtime => crate::hosts::link::priority(scenario.realtime.fifo_priority),
                Mode::Lockstep => None,
            };
            Some(Remote::connect(h, &run_name, fifo)?)
        }
        None => None,
    };
    std::fs::create_dir_all(run_dir.join("logs"))
        .with_context(|| format!("creating {}", run_dir.display()))?;
    let config_path = run_dir.join("config.toml");
    let mut resolved = format!(
        "# scenario: {}\n# mode of this run: {}\n",
        origin.display(),
        mode.name()
    );
    for s in &opts.set {
        resolved.push_str(&format!("# --set {s}\n"));
    }
    resolved.push_str(&text);
    std::fs::write(&config_path, &resolved)
        .with_context(|| format!("writing {}", config_path.display()))?;

    // Pinned before the live server starts, so that its threads stay on this core too.
    let sup_core = match mode {
        Mode::Lockstep => scenario.lockstep.supervisor_core,
        Mode::Realtime => scenario.realtime.supervisor_core,
    };
    let pinned = pin_to_core(sup_core);
    let live = match &opts.live {
        Some(a) => Some(
            LiveConfig { address: a.clone() }
                .socket_addr()
                .map_err(|e| anyhow!("--live {a}: allowed is {}", e.allowed))?,
        ),
        None => match &scenario.live {
            Some(l) => Some(l.socket_addr().map_err(|e| anyhow!("{e}"))?),
            None => None,
        },
    };
    let mcap = run_dir.join("run.mcap");
    let flight = FlightRecord::create(&Setup::of(&scenario, &text, &mcap, mode, live))?;
    if let (Some(addr), false) = (flight.live_address(), opts.quiet) {
        println!("live: Foxglove WebSocket on ws://{addr}");
    }

    let prefix = opts.iox_prefix.clone().unwrap_or_else(unique_prefix);
    // declared before the node: given back once every handle below is dropped, on any return
    let _lease = PrefixLease(prefix.clone());
    let orphans = clean_orphans();
    let node = node(&prefix, "supervisor")?;
    let _services = create_services(&node, mode)?;
    let sensed = scenario.sensing.is_some()
        || rig::config::EstimatorSection::runs(scenario.estimator.as_ref());
    let mut rec = Recording::open(
        &node,
        &run_dir,
        scenario.reference.clone(),
        flight,
        (rig::stage::states_topic(&scenario), sensed),
    )?;
    let control = Outbox::<RunControl>::open(&node, names::CONTROL, None, false)?;
    // A host that refuses the run now fails it like a process that cannot be started: the
    // run directory says why.
    let mut remote_failure = None;
    if let (Some(r), Some(h)) = (&mut remote, &scenario.hosts) {
        let fifo = crate::hosts::link::priority(scenario.realtime.fifo_priority);
        if let Err(e) = r.start(&prefix, &resolved, mode, h, fifo) {
            remote_failure = Some((format!("host `{}`", r.host.name), format!("{e:#}")));
        }
    }
    let remote = remote.map(Arc::new);
    watch::install_sigint();

    let ctx = Ctx {
        scenario: &scenario,
        mode,
        run_dir: run_dir.clone(),
        kinds: spawn::kinds(
            bridge_mode,
            rig::config::EstimatorSection::runs(scenario.estimator.as_ref()),
        ),
        spawner: Spawner {
            config_path,
            run_dir: run_dir.clone(),
            prefix: prefix.clone(),
            mode,
            clock_offset_ns: 0,
        },
        node: &node,
        control: &control,
        remote: remote.as_ref(),
        quiet: opts.quiet,
        epoch: opts.epoch.as_ref(),
    };
    let wall = Instant::now();
    let (procs, failure) = match remote_failure {
        Some(f) => (Vec::new(), Some(f)),
        None => ctx.spawner.start_all(ctx.kinds, remote.as_ref()),
    };
    let mut st = RunState {
        procs,
        failure,
        notes: match orphans {
            0 => Vec::new(),
            n => vec![format!(
                "gave back the shared memory of {n} earlier run(s) whose supervisor died"
            )],
        },
        epoch_ns: None,
        end_seen: None,
        started_at: None,
        finished_at: None,
        wall,
    };
    spawn::write_pids(&run_dir, &st.procs)?;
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
    if let Err(e) = pinned {
        st.notes.push(format!("supervisor not pinned: {e}"));
    }

    watch::watch(&ctx, &mut st, &mut rec)?;
    let wall_s = st
        .finished_at
        .map_or_else(|| wall.elapsed(), |t| t.duration_since(wall))
        .as_secs_f64();
    let startup_s = st
        .started_at
        .map_or(0.0, |t| t.duration_since(wall).as_secs_f64());
    let detected_s = wall.elapsed().as_secs_f64();
    let detected_unix_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64);

    drop(awake);
    spawn::stop_and_reap(&control, &mut rec, &mut st.procs, &mut st.notes)?;
    if let Some(r) = &remote {
        st.notes.extend(r.notes.iter().cloned());
        st.notes
            .extend(r.collect_files(&run_dir, REMOTE_FILES_TIMEOUT));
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
    if let Some(why) = &rec.recorder.broken
        && st.failure.is_none()
    {
        st.fail((
            "supervisor".into(),
            format!("recording failed at the end: {why}"),
        ));
    }
    // From here on a failed write (a full disk) is said, never the end of the report: what
    // can still be written is.
    match crate::report::merge_timing_files(&run_dir) {
        Ok(notes) => st.notes.extend(notes),
        Err(e) => st
            .notes
            .push(format!("the processes' timing files not merged: {e:#}")),
    }
    let autopilot = summarize::autopilot_link(
        &run_dir,
        bridge_mode,
        scenario.supervision.autopilot.on_loss,
        &mut st.notes,
    );
    if let Some(fault) = autopilot.as_ref().and_then(summarize::autopilot_fault) {
        st.fail(fault);
    }
    let epoch_ns = st.epoch_ns.unwrap_or(0);
    if mode == Mode::Realtime {
        let r = &scenario.rates;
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
        for (what, outcome) in crate::plots::timing_plots(&run_dir, epoch_ns, rec.sim_s(), &periods)
        {
            if let Err(e) = outcome {
                st.notes.push(format!("{what} not drawn: {e:#}"));
            }
        }
    }
    match rig::ipc::remove_dead_nodes(&node) {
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
    let mut summary = summarize::summarize(
        Ending {
            scenario: &scenario,
            mode,
            prefix: &prefix,
            wall_s,
            startup_s,
            detected_s,
            detected_unix_ms,
            failure: st.failure.as_ref(),
            notes: &st.notes,
            epoch_ns,
            autopilot,
            hosts: remote.as_ref().map(|r| r.summary()),
        },
        &rec,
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
        .write(&run_dir)
        .and_then(|()| summarize::write_timing(&run_dir, &st.procs));
    if !opts.quiet && written.is_ok() {
        summarize::print_summary(&summary, &run_dir);
    }
    if let Some((who, why)) = &st.failure {
        eprintln!("rig: run failed in {who}: {why}");
    }
    written.with_context(|| format!("writing the summary of the run to {}", run_dir.display()))?;
    Ok((run_dir, st.failure.is_none()))
}

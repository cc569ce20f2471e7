//! `rig run`: starts the plant and both loops as separate processes on a per-run iceoryx2
//! prefix, waits until every one is connected, runs the scenario, records it, stops and reaps
//! the processes, and writes the run directory. A failure of any process stops the rest, keeps
//! what was recorded, and is written to `summary.json` under `failure`.
//!
//! [`run`] goes through its phases in order: `prepare` loads and checks the scenario and
//! makes the run directory; then the supervisor's node, the recording and the processes start
//! (`spawn` starts, stops and reaps them); `watch` is the supervisor's loop while the run
//! is on, with its state in one `watch::RunState` (`restart` handles a failed process,
//! `record` takes in states, setpoints and status reports); `collect` stops the processes
//! and gathers what they wrote, and concludes with `summary.json` and `timing.json`
//! (`summarize`).

mod collect;
mod prepare;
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
use rig::msg::RunControl;

use crate::flight_record::{FlightRecord, Setup};
use crate::overrides::Set;
use collect::Walls;
use prepare::Prepared;
use record::Recording;
use spawn::{KeepAwake, Spawner};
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
    if s.hosts.is_some() && !cfg!(feature = "hosts") {
        bail!(
            "{}: [hosts]: this rig was built without runs across hosts; build it with `{}`",
            origin.display(),
            crate::hosts::BUILD_WITH_HOSTS
        );
    }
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
    let Prepared {
        scenario,
        text,
        mode,
        bridge_mode,
        run_dir,
        config_path,
        resolved,
        mut remote,
    } = prepare::prepare(opts)?;

    // Pinned before the live server starts, so that its threads stay on this core too.
    let sup_core = match mode {
        Mode::Lockstep => scenario.lockstep.supervisor_core,
        Mode::Realtime => scenario.realtime.supervisor_core,
    };
    let pinned = pin_to_core(sup_core);
    let live = live_address(opts, &scenario)?;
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
    let estimator = rig::config::EstimatorSection::runs(scenario.estimator.as_ref());
    let mut rec = Recording::open(
        &node,
        &run_dir,
        scenario.reference.clone(),
        flight,
        (
            rig::stage::states_topic(&scenario),
            scenario.sensing.is_some() || estimator,
        ),
        crate::recorder::Recorder::decimation_of(&scenario),
    )?;
    let control = Outbox::<RunControl>::open(&node, names::CONTROL, None, false)?;
    // A host that refuses the run now fails it like a process that cannot be started: the
    // run directory says why.
    let mut remote_failure = None;
    if let (Some(r), Some(h)) = (&mut remote, &scenario.hosts) {
        let fifo = crate::hosts::priority(scenario.realtime.fifo_priority);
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
        kinds: spawn::kinds(bridge_mode, estimator),
        spawner: Spawner {
            config_path,
            run_dir: run_dir.clone(),
            prefix,
            mode,
            clock_offset_ns: 0,
            // processes on another host are woken over the link, through iceoryx2's events
            wake: match (mode, &remote) {
                (Mode::Lockstep, None) => Some(rig::wake::WakeBoard::create()?),
                _ => None,
            },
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
        stopped_at: None,
        wall,
    };
    spawn::write_pids(&run_dir, &st.procs)?;
    let awake = keep_awake(&scenario, mode);
    if let Err(e) = pinned {
        st.notes.push(format!("supervisor not pinned: {e}"));
    }

    watch::watch(&ctx, &mut st, &mut rec)?;
    let walls = Walls::of(&st, wall);
    drop(awake);
    let autopilot = collect::collect(&ctx, &mut st, &mut rec, bridge_mode)?;
    collect::conclude(&ctx, &st, &rec, walls, autopilot)?;
    Ok((run_dir, st.failure.is_none()))
}

/// Where the run is served live to Foxglove: `--live`, else the scenario's `[live]`.
fn live_address(
    opts: &RunOptions,
    scenario: &FullScenario,
) -> Result<Option<std::net::SocketAddr>> {
    Ok(match (&opts.live, &scenario.live) {
        (Some(a), _) => Some(
            LiveConfig { address: a.clone() }
                .socket_addr()
                .map_err(|e| anyhow!("--live {a}: allowed is {}", e.allowed))?,
        ),
        (None, Some(l)) => Some(l.socket_addr().map_err(|e| anyhow!("{e}"))?),
        (None, None) => None,
    })
}

/// A realtime run that asks for it keeps its processes' cores out of deep idle states.
fn keep_awake(scenario: &FullScenario, mode: Mode) -> Option<KeepAwake> {
    let r = &scenario.realtime;
    (mode == Mode::Realtime && r.keep_cores_awake).then(|| {
        let mut cores = vec![r.plant_core, r.inner_core, r.outer_core];
        cores.sort_unstable();
        cores.dedup();
        KeepAwake::start(&cores)
    })
}

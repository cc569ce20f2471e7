//! `rig node`: the rig's agent on a remote host. It listens on a Zenoh endpoint, answers the
//! supervisor's handshake (name, version, clock), and for a run creates the run's services on
//! its own iceoryx2 prefix, starts its end of the link and its processes, follows the
//! supervisor's START and STOP (they cross the link like every other sample), reports each
//! exit, and when its processes are done sends back the files they wrote. If the supervisor
//! is lost (its liveliness token vanishes) it stops its processes itself. One run at a time.

use std::collections::BTreeMap;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::ExitStatus;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use iceoryx2::prelude::{Node, ipc};
use zenoh::Wait;
use zenoh::query::Query;
use zenoh::sample::SampleKind;

use rig::ipc::{Outbox, ServiceHandles, create_services, names, unique_prefix};
use rig::msg::{ProcessKind, RunControl, command};

use super::link::LinkEnd;
use super::{NodeOptions, Reply, Report, Request, RunRequest, decode, encode};
use crate::run::spawn::{Spawner, tail};

/// How long the node's processes have after its STOP (the supervisor lost) before they are
/// killed.
const STOP_GRACE: Duration = Duration::from_secs(15);

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// Serves runs until SIGINT or SIGTERM.
pub fn serve(opts: &NodeOptions) -> Result<()> {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
    std::fs::create_dir_all(&opts.dir)
        .with_context(|| format!("creating {}", opts.dir.display()))?;
    let (session, refused) = super::open_session(
        super::zenoh_config(&[opts.listen.as_str()], &[], opts.lease_ms)?,
        (opts.fifo_priority > 0).then_some(opts.fifo_priority),
    )?;
    if let Some(why) = refused {
        eprintln!("rig node: {why}");
    }
    let _alive = session
        .liveliness()
        .declare_token(super::node_alive_key(&opts.name))
        .wait()
        .map_err(|e| anyhow!("declaring the node's liveliness: {e}"))?;
    let queries = session
        .declare_queryable(super::node_key(&opts.name))
        .wait()
        .map_err(|e| anyhow!("declaring the node's queryable: {e}"))?;
    eprintln!(
        "rig node `{}`: listening on {} ({})",
        opts.name,
        opts.listen,
        super::version()
    );
    let mut current: Option<NodeRun> = None;
    loop {
        let interrupted = INTERRUPTED.load(Ordering::SeqCst);
        if let Some(r) = &mut current {
            if interrupted {
                r.stop("the node was interrupted");
            }
            if r.poll(&session, &opts.name)? {
                eprintln!("rig node: run `{}` done", r.run);
                current = None;
            }
        } else if interrupted {
            return Ok(());
        }
        match queries.recv_timeout(Duration::from_millis(5)) {
            Ok(Some(q)) => {
                let reply = answer(&q, opts, &session, &mut current);
                let body = encode(&reply)?;
                if let Err(e) = q.reply(q.key_expr().clone(), body).wait() {
                    eprintln!("rig node: answering a query failed: {e}");
                }
            }
            Ok(None) => {}
            Err(e) => bail!("the node's queryable: {e}"),
        }
    }
}

fn answer(
    q: &Query,
    opts: &NodeOptions,
    session: &zenoh::Session,
    current: &mut Option<NodeRun>,
) -> Reply {
    let version = opts.claim_version.clone().unwrap_or_else(super::version);
    let Some(payload) = q.payload() else {
        return Reply::Refused {
            why: "a query without a body".into(),
        };
    };
    let request = match decode::<Request>(&payload.to_bytes(), "request") {
        Ok(r) => r,
        Err(e) => return Reply::Refused { why: e.to_string() },
    };
    match request {
        Request::Hello { .. } => Reply::Hello {
            name: opts.name.clone(),
            version,
            now_ns: rig::exec::host_monotonic_ns(),
        },
        Request::Run(req) => {
            if req.version != version {
                return Reply::Refused {
                    why: format!(
                        "node `{}` runs {version}, the supervisor {}",
                        opts.name, req.version
                    ),
                };
            }
            if let Some(r) = current {
                return Reply::Refused {
                    why: format!("node `{}` is busy with run `{}`", opts.name, r.run),
                };
            }
            match NodeRun::start(&req, opts, session) {
                Ok((run, reply)) => {
                    eprintln!("rig node: run `{}` started", req.run);
                    *current = Some(run);
                    reply
                }
                Err(e) => Reply::Refused {
                    why: format!("node `{}` could not start the run: {e:#}", opts.name),
                },
            }
        }
        Request::Kill { run, process } => {
            if let Some(r) = current
                && r.run == run
            {
                r.kill(process);
            }
            Reply::Done
        }
    }
}

/// A started process of the node's run.
#[derive(Debug)]
struct Child {
    kind: ProcessKind,
    child: std::process::Child,
    log: PathBuf,
    exit: Option<ExitStatus>,
}

/// The node's part of one run.
#[derive(Debug)]
struct NodeRun {
    run: String,
    dir: PathBuf,
    children: Vec<Child>,
    notes: Vec<String>,
    stop_sent: Option<Instant>,
    supervisor_lost: Arc<AtomicBool>,
    // Dropped in this order: the link first, then the services and the node.
    _link: LinkEnd,
    control: Outbox<RunControl>,
    _supervisor: zenoh::pubsub::Subscriber<()>,
    _services: ServiceHandles,
    node: Node<ipc::Service>,
}

impl NodeRun {
    fn start(
        req: &RunRequest,
        opts: &NodeOptions,
        session: &zenoh::Session,
    ) -> Result<(Self, Reply)> {
        let origin = PathBuf::from(format!("<run `{}` from the supervisor>", req.run));
        let scenario = crate::run::scenario_from_text(&req.scenario, &origin)?;
        let mut dir = opts.dir.join(&req.run);
        let mut n = 1;
        while dir.exists() {
            n += 1;
            dir = opts.dir.join(format!("{}-{n}", req.run));
        }
        std::fs::create_dir_all(dir.join("logs"))
            .with_context(|| format!("creating {}", dir.display()))?;
        let config_path = dir.join("config.toml");
        std::fs::write(&config_path, &req.scenario)
            .with_context(|| format!("writing {}", config_path.display()))?;

        let prefix = unique_prefix();
        let node = rig::ipc::node(&prefix, "node")?;
        let services = create_services(&node, req.mode)?;
        let control = Outbox::<RunControl>::open(&node, names::CONTROL, None, false)?;
        let fifo = (req.mode == rig::config::Mode::Realtime)
            .then(|| super::priority(scenario.realtime.fifo_priority))
            .flatten();
        let link = LinkEnd::start(
            &prefix,
            session.clone(),
            Duration::from_micros(req.link_poll_us),
            fifo,
        )?;
        let lost = Arc::new(AtomicBool::new(false));
        let supervisor = {
            let lost = lost.clone();
            session
                .liveliness()
                .declare_subscriber(super::supervisor_alive_key(&req.run))
                .history(true)
                .callback(move |s| {
                    if s.kind() == SampleKind::Delete {
                        lost.store(true, Ordering::SeqCst);
                    }
                })
                .wait()
                .map_err(|e| anyhow!("watching the supervisor's liveliness: {e}"))?
        };
        let spawner = Spawner {
            config_path,
            run_dir: dir.clone(),
            prefix,
            mode: req.mode,
            clock_offset_ns: req.clock_offset_ns,
            // the supervisor's processes are on another host: wake-ups go over the link
            wake: None,
        };
        let mut children = Vec::new();
        for &kind in &req.processes {
            match spawner.spawn(kind, None) {
                Ok((child, log)) => children.push(Child {
                    kind,
                    child,
                    log,
                    exit: None,
                }),
                Err(e) => {
                    for c in &mut children {
                        let _ = c.child.kill();
                        let _ = c.child.wait();
                    }
                    return Err(e.context(format!("starting {}", kind.name())));
                }
            }
        }
        let pids = children.iter().map(|c| (c.kind, c.child.id())).collect();
        let reply = Reply::Accepted {
            run_dir: dir.display().to_string(),
            pids,
        };
        Ok((
            Self {
                run: req.run.clone(),
                dir,
                children,
                notes: Vec::new(),
                stop_sent: None,
                supervisor_lost: lost,
                _link: link,
                control,
                _supervisor: supervisor,
                _services: services,
                node,
            },
            reply,
        ))
    }

    /// Sends STOP to the node's processes (once), noting why.
    fn stop(&mut self, why: &str) {
        if self.stop_sent.is_some() {
            return;
        }
        eprintln!("rig node: stopping run `{}`: {why}", self.run);
        self.notes
            .push(format!("the node stopped its processes: {why}"));
        let _ = self.control.publish(RunControl {
            command: command::STOP,
            reserved: 0,
            epoch_ns: 0,
        });
        self.stop_sent = Some(Instant::now());
    }

    fn kill(&mut self, kind: ProcessKind) {
        for c in self.children.iter_mut().filter(|c| c.kind == kind) {
            let _ = c.child.kill();
        }
    }

    /// Reaps exited processes and reports them; once every one has exited, sends the run's
    /// files and returns true.
    fn poll(&mut self, session: &zenoh::Session, host: &str) -> Result<bool> {
        if self.supervisor_lost.load(Ordering::SeqCst) {
            self.stop("the supervisor was lost (the link dropped or the supervisor died)");
        }
        let report_key = super::report_key(host);
        for c in &mut self.children {
            if c.exit.is_some() {
                continue;
            }
            let Some(status) = c.child.try_wait()? else {
                continue;
            };
            c.exit = Some(status);
            let report = Report::Exited {
                run: self.run.clone(),
                process: c.kind,
                raw_status: status.into_raw(),
                log_tail: tail(&c.log, 8),
            };
            put(session, &report_key, &report);
        }
        if let Some(since) = self.stop_sent
            && since.elapsed() > STOP_GRACE
        {
            for c in self.children.iter_mut().filter(|c| c.exit.is_none()) {
                let _ = c.child.kill();
                self.notes.push(format!(
                    "{} did not stop within {STOP_GRACE:?} and was killed",
                    c.kind.name()
                ));
            }
        }
        if self.children.iter().any(|c| c.exit.is_none()) {
            return Ok(false);
        }
        if let Err(e) = rig::ipc::remove_dead_nodes(&self.node) {
            self.notes
                .push(format!("could not clean up dead iceoryx2 nodes: {e}"));
        }
        let files = collect_files(&self.dir, &mut self.notes);
        let report = Report::Files {
            run: self.run.clone(),
            files,
            notes: self.notes.clone(),
        };
        put(session, &report_key, &report);
        Ok(true)
    }
}

fn put(session: &zenoh::Session, key: &str, report: &Report) {
    let outcome = encode(report).and_then(|body| {
        session
            .put(key, body)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| anyhow!("{e}"))
    });
    if let Err(e) = outcome {
        eprintln!("rig node: sending a report failed (the files stay on this host): {e:#}");
    }
}

/// The text files of a run directory (its top level and `logs/`), by relative path; the
/// scenario the supervisor sent is left out.
fn collect_files(dir: &Path, notes: &mut Vec<String>) -> BTreeMap<String, String> {
    let mut files = BTreeMap::new();
    for sub in ["", "logs"] {
        let Ok(entries) = std::fs::read_dir(dir.join(sub)) else {
            continue;
        };
        for e in entries.flatten() {
            let path = e.path();
            if !path.is_file() || path.file_name().is_some_and(|n| n == "config.toml") {
                continue;
            }
            let rel = match sub {
                "" => e.file_name().to_string_lossy().into_owned(),
                s => format!("{s}/{}", e.file_name().to_string_lossy()),
            };
            match std::fs::read_to_string(&path) {
                Ok(text) => {
                    files.insert(rel, text);
                }
                Err(err) => notes.push(format!("{rel} not sent: {err}")),
            }
        }
    }
    files
}

//! The supervisor's side of a remote host: the handshake (refused before the run starts if the
//! host does not answer in time or runs another version), the clock offset, starting the
//! host's processes and its end of the link, and what the host reports back (exits, files,
//! its loss).

use std::collections::BTreeMap;
use std::os::unix::process::ExitStatusExt;
use std::path::Path;
use std::process::ExitStatus;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow, bail};
use zenoh::Wait;
use zenoh::sample::SampleKind;

use rig::config::{HostsConfig, Mode, RemoteHost};
use rig::exec::host_monotonic_ns;
use rig::msg::ProcessKind;

use super::link::LinkEnd;
use super::{Reply, Report, Request, RunRequest, decode, encode};

/// Handshake round trips for the clock offset (the one with the shortest round trip counts).
const CLOCK_PINGS: usize = 16;

/// What a remote host reported, shared with the Zenoh callbacks.
#[derive(Debug, Default)]
pub struct HostState {
    /// The host's session is gone (its liveliness token was deleted).
    pub lost: AtomicBool,
    /// Exits reported: process → (wait status, last log lines).
    pub exits: Mutex<BTreeMap<ProcessKind, (i32, String)>>,
    /// The files of the host's processes, once they are all done.
    pub files: Mutex<Option<HostFiles>>,
}

/// What a node sends when its processes are done.
#[derive(Debug)]
pub struct HostFiles {
    /// Path in the run directory → contents.
    pub files: BTreeMap<String, String>,
    /// The node's remarks.
    pub notes: Vec<String>,
}

/// A remote host of the run, connected and answering.
#[derive(Debug)]
pub struct Remote {
    /// The host as `[[hosts.remote]]` gives it.
    pub host: RemoteHost,
    /// What it reported.
    pub state: Arc<HostState>,
    /// Its CLOCK_MONOTONIC minus ours \[ns\] (0 when it cannot be told from 0).
    pub clock_offset_ns: i64,
    /// The shortest handshake round trip \[ns\].
    pub rtt_ns: u64,
    /// The host's processes and their process ids there, once started.
    pub pids: Vec<(ProcessKind, u32)>,
    /// Remarks for the run's summary (a priority refused).
    pub notes: Vec<String>,
    run: String,
    session: zenoh::Session,
    link: Option<LinkEnd>,
    _token: zenoh::liveliness::LivelinessToken,
    _reports: zenoh::pubsub::Subscriber<()>,
    _alive: zenoh::pubsub::Subscriber<()>,
}

/// Sends `req` to host `host` and waits up to `timeout` for its answer.
fn ask(
    session: &zenoh::Session,
    host: &str,
    req: &Request,
    timeout: Duration,
) -> Result<Option<Reply>> {
    let replies = session
        .get(super::node_key(host))
        .payload(encode(req)?)
        .timeout(timeout)
        .wait()
        .map_err(|e| anyhow!("querying host `{host}`: {e}"))?;
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            return Ok(Some(decode(&sample.payload().to_bytes(), "reply")?));
        }
    }
    Ok(None)
}

impl Remote {
    /// Connects to the (one) remote host of `hosts` for run `run` and shakes hands: refused,
    /// with the host named, if it does not answer within `hosts.answer_timeout_ms` or runs
    /// another version. Zenoh's threads run at `fifo_priority` (SCHED_FIFO) where given.
    pub fn connect(hosts: &HostsConfig, run: &str, fifo_priority: Option<i32>) -> Result<Self> {
        let host = hosts
            .remote
            .first()
            .ok_or_else(|| anyhow!("[hosts] names no remote host"))?
            .clone();
        let (session, refused) = super::open_session(
            super::zenoh_config(&[], &[host.address.as_str()], hosts.lease_ms)?,
            fifo_priority,
        )?;
        let state = Arc::new(HostState::default());
        let token = session
            .liveliness()
            .declare_token(super::supervisor_alive_key(run))
            .wait()
            .map_err(|e| anyhow!("declaring the supervisor's liveliness: {e}"))?;
        let reports = {
            let state = state.clone();
            let run = run.to_owned();
            session
                .declare_subscriber(super::report_key(&host.name))
                .callback(
                    move |s| match decode::<Report>(&s.payload().to_bytes(), "report") {
                        Ok(Report::Exited {
                            run: r,
                            process,
                            raw_status,
                            log_tail,
                        }) if r == run => {
                            if let Ok(mut e) = state.exits.lock() {
                                e.insert(process, (raw_status, log_tail));
                            }
                        }
                        Ok(Report::Files {
                            run: r,
                            files,
                            notes,
                        }) if r == run => {
                            if let Ok(mut f) = state.files.lock() {
                                *f = Some(HostFiles { files, notes });
                            }
                        }
                        Ok(_) => {}
                        Err(e) => eprintln!("rig: {e:#}"),
                    },
                )
                .wait()
                .map_err(|e| anyhow!("subscribing to host `{}`'s reports: {e}", host.name))?
        };
        let alive = {
            let state = state.clone();
            session
                .liveliness()
                .declare_subscriber(super::node_alive_key(&host.name))
                .callback(move |s| {
                    if s.kind() == SampleKind::Delete {
                        state.lost.store(true, Ordering::SeqCst);
                    }
                })
                .wait()
                .map_err(|e| anyhow!("watching host `{}`'s liveliness: {e}", host.name))?
        };
        let (clock_offset_ns, rtt_ns) = handshake(&session, &host, hosts.answer_timeout_ms)?;
        Ok(Self {
            host,
            state,
            clock_offset_ns,
            rtt_ns,
            pids: Vec::new(),
            notes: refused.into_iter().collect(),
            run: run.to_owned(),
            session,
            link: None,
            _token: token,
            _reports: reports,
            _alive: alive,
        })
    }

    /// Starts this side's end of the link on `prefix` and asks the host to run its processes
    /// (their process ids are then in [`Remote::pids`]).
    pub fn start(
        &mut self,
        prefix: &str,
        scenario: &str,
        mode: Mode,
        hosts: &HostsConfig,
        fifo_priority: Option<i32>,
    ) -> Result<()> {
        self.link = Some(LinkEnd::start(
            prefix,
            self.session.clone(),
            Duration::from_micros(hosts.link_poll_us),
            fifo_priority,
        )?);
        let req = Request::Run(Box::new(RunRequest {
            version: super::version(),
            run: self.run.clone(),
            scenario: scenario.to_owned(),
            mode,
            processes: self.host.processes.clone(),
            clock_offset_ns: self.clock_offset_ns,
            link_poll_us: hosts.link_poll_us,
        }));
        let timeout = Duration::from_millis(hosts.answer_timeout_ms);
        match ask(&self.session, &self.host.name, &req, timeout)? {
            Some(Reply::Accepted { pids, .. }) => {
                self.pids = pids;
                Ok(())
            }
            Some(Reply::Refused { why }) => {
                bail!("host `{}` refused the run: {why}", self.host.name)
            }
            Some(other) => bail!("host `{}` answered the run with {other:?}", self.host.name),
            None => bail!(
                "host `{}` ({}) did not answer the run within {timeout:?}",
                self.host.name,
                self.host.address
            ),
        }
    }

    /// The host's session is gone.
    pub fn lost(&self) -> bool {
        self.state.lost.load(Ordering::SeqCst)
    }

    /// The exit `kind` reported, with its last log lines.
    pub fn exit_of(&self, kind: ProcessKind) -> Option<(ExitStatus, String)> {
        let exits = self.state.exits.lock().ok()?;
        exits
            .get(&kind)
            .map(|(raw, tail)| (ExitStatus::from_raw(*raw), tail.clone()))
    }

    /// Asks the host to kill `kind` now (does not wait).
    pub fn kill(&self, kind: ProcessKind) {
        let req = Request::Kill {
            run: self.run.clone(),
            process: kind,
        };
        if let Ok(body) = encode(&req) {
            let _ = self
                .session
                .get(super::node_key(&self.host.name))
                .payload(body)
                .timeout(Duration::from_millis(500))
                .wait();
        }
    }

    /// The link's wake-ups and failed calls, and its last error.
    pub fn link_counts(&self) -> Option<(u64, u64, Option<String>)> {
        self.link
            .as_ref()
            .map(|l| (l.counts().0, l.counts().1, l.last_error()))
    }

    /// The host's part of `summary.json`.
    pub fn summary(&self) -> crate::summary::HostLink {
        let (link_wakeups, link_errors, _) = self.link_counts().unwrap_or((0, 0, None));
        crate::summary::HostLink {
            name: self.host.name.clone(),
            address: self.host.address.clone(),
            processes: self
                .host
                .processes
                .iter()
                .map(|k| k.name().to_owned())
                .collect(),
            clock_offset_ns: self.clock_offset_ns,
            handshake_rtt_us: self.rtt_ns as f64 * 1e-3,
            lost: self.lost(),
            link_wakeups,
            link_errors,
        }
    }

    /// One line for the run's notes: the host, its processes, the clock and the link.
    pub fn describe(&self) -> String {
        let procs: Vec<&str> = self.host.processes.iter().map(|k| k.name()).collect();
        let link = match self.link_counts() {
            Some((wakes, 0, _)) => format!("{wakes} link wake-ups, no failed call"),
            Some((wakes, errors, last)) => format!(
                "{wakes} link wake-ups, {errors} failed call(s), the last: {}",
                last.unwrap_or_default()
            ),
            None => "no link".to_owned(),
        };
        format!(
            "host `{}` ({}) ran {}; its clock minus ours: {} ns (handshake round trip {:.0} µs); {link}",
            self.host.name,
            self.host.address,
            procs.join(", "),
            self.clock_offset_ns,
            self.rtt_ns as f64 * 1e-3
        )
    }

    /// Waits up to `timeout` for the files of the host's processes and writes them into
    /// `run_dir`; returns remarks for the summary.
    pub fn collect_files(&self, run_dir: &Path, timeout: Duration) -> Vec<String> {
        let name = &self.host.name;
        let deadline = Instant::now() + timeout;
        loop {
            let got = self.state.files.lock().ok().and_then(|mut f| f.take());
            if let Some(HostFiles {
                files,
                notes: node_notes,
            }) = got
            {
                let mut notes: Vec<String> = node_notes
                    .into_iter()
                    .map(|n| format!("host `{name}`: {n}"))
                    .collect();
                for (rel, text) in &files {
                    let safe = !rel.contains("..") && !rel.starts_with('/');
                    let path = run_dir.join(rel);
                    if !safe || std::fs::write(&path, text).is_err() {
                        notes.push(format!("host `{name}`: could not write {rel}"));
                    }
                }
                notes.push(format!(
                    "host `{name}`: {} file(s) of its processes copied into the run directory",
                    files.len()
                ));
                return notes;
            }
            if self.lost() || Instant::now() > deadline {
                return vec![format!(
                    "host `{name}`: the files of its processes did not arrive (they stay on that host, under its `rig node --dir`)"
                )];
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// Says hello until the host answers or `timeout_ms` passes, then measures the clock offset
/// over [`CLOCK_PINGS`] round trips.
fn handshake(session: &zenoh::Session, host: &RemoteHost, timeout_ms: u64) -> Result<(i64, u64)> {
    let hello = Request::Hello {
        version: super::version(),
    };
    let deadline = Instant::now() + Duration::from_millis(timeout_ms);
    let mut samples = Vec::with_capacity(CLOCK_PINGS);
    while samples.len() < CLOCK_PINGS {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() && samples.is_empty() {
            bail!(
                "host `{}` ({}) did not answer within {timeout_ms} ms: is `rig node --name {}` running there, and reachable?",
                host.name,
                host.address,
                host.name
            );
        }
        let t0 = host_monotonic_ns();
        let reply = ask(
            session,
            &host.name,
            &hello,
            left.max(Duration::from_millis(200)),
        )?;
        let t1 = host_monotonic_ns();
        match reply {
            Some(Reply::Hello {
                name,
                version,
                now_ns,
            }) => {
                if version != super::version() {
                    bail!(
                        "host `{}` ({}) runs {version}, this supervisor {}: run the same build on both",
                        host.name,
                        host.address,
                        super::version()
                    );
                }
                if name != host.name {
                    bail!(
                        "the node at {} is `{name}`, not `{}`",
                        host.address,
                        host.name
                    );
                }
                samples.push((t0, now_ns, t1));
            }
            Some(other) => bail!("host `{}` answered hello with {other:?}", host.name),
            None => std::thread::sleep(Duration::from_millis(50)),
        }
    }
    clock_offset(&samples).ok_or_else(|| anyhow!("no answer from host `{}`", host.name))
}

/// The far clock minus ours and the round trip \[ns\] from handshakes `(sent, far clock at the
/// answer, received)`: the one with the shortest round trip, whose answer is taken to be from
/// its midpoint (as NTP does). An offset within half that round trip cannot be told from none,
/// and is 0 (the same clock).
fn clock_offset(samples: &[(u64, u64, u64)]) -> Option<(i64, u64)> {
    let &(t0, far, t1) = samples.iter().min_by_key(|(t0, _, t1)| t1 - t0)?;
    let rtt = t1 - t0;
    let offset = far as i64 - (t0 + rtt / 2) as i64;
    Some((
        if offset.unsigned_abs() <= rtt / 2 {
            0
        } else {
            offset
        },
        rtt,
    ))
}

#[cfg(test)]
mod tests {
    use super::clock_offset;

    #[test]
    fn the_clock_offset_comes_from_the_shortest_round_trip() {
        // Far clock 1000 s ahead; the second exchange is the quickest (200 µs).
        let ahead = 1_000_000_000_000u64;
        let samples = [
            (10_000_000, ahead + 10_900_000, 12_000_000),
            (20_000_000, ahead + 20_100_000, 20_200_000),
            (30_000_000, ahead + 30_050_000, 30_900_000),
        ];
        assert_eq!(clock_offset(&samples), Some((ahead as i64, 200_000)));
        // Behind by 5 ms.
        assert_eq!(
            clock_offset(&[(20_000_000, 15_100_000, 20_200_000)]),
            Some((-5_000_000, 200_000))
        );
        // Within half the round trip of ours: the same clock.
        assert_eq!(
            clock_offset(&[(20_000_000, 20_150_000, 20_200_000)]),
            Some((0, 200_000))
        );
        assert_eq!(clock_offset(&[]), None);
    }
}

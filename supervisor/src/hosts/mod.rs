//! Runs across computers (`[hosts]`): the supervisor's host and each `rig node` join one Zenoh
//! session network; iceoryx2's link (`link`) relays the run's services over it, and the same
//! sessions carry the node's handshake, its reports and the hosts' liveliness ([`remote`] on
//! the supervisor's side, [`node`] on the node's).
//!
//! The handshake is a Zenoh query (`quadrig/node/<name>`) answered by the node, with JSON
//! bodies ([`Request`], [`Reply`]); the node reports exits and, at the end, the files its
//! processes wrote on `quadrig/node/<name>/report` ([`Report`]). A host's liveliness token
//! vanishes when its session is lost (after the lease), which is how each side learns that the
//! other is gone.
//!
//! Zenoh and the link are built with the supervisor's `hosts` feature only; without it
//! `without` stands in for `node` and `remote`, refusing with the command to build them.

#![cfg_attr(not(feature = "hosts"), allow(dead_code))] // the protocol serves node and remote

#[cfg(feature = "hosts")]
pub mod link;
#[cfg(feature = "hosts")]
pub mod node;
#[cfg(feature = "hosts")]
pub mod remote;
#[cfg(not(feature = "hosts"))]
mod without;
#[cfg(not(feature = "hosts"))]
pub use without::{node, remote};

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Result, anyhow};
use serde::{Deserialize, Serialize};

use rig::config::Mode;
use rig::msg::ProcessKind;

/// The link thread's SCHED_FIFO priority in a realtime run whose processes run at
/// `fifo_priority` and above (see [`rig::exec::rate_monotonic_priority`]): one below the
/// lowest of them, so that it never delays a cycle's start (at the plant's priority, beside the
/// plant on the supervisor's core, the plant missed 584–937 deadlines in a 20 s run, against
/// 7–16 one below), yet ahead of every ordinary thread. `None` when the rig itself runs without realtime priorities.
pub fn priority(fifo_priority: i32) -> Option<i32> {
    (fifo_priority > 0).then(|| (fifo_priority - 1).max(1))
}

/// How to build a rig that runs across hosts (what a build without the `hosts` feature says).
pub const BUILD_WITH_HOSTS: &str = "cargo build --release --features supervisor/hosts";

/// Options of `rig node` (its command line).
#[derive(Debug, Clone, clap::Args)]
pub struct NodeOptions {
    /// This host's name, as the scenario's `[[hosts.remote]] name` gives it.
    #[arg(long)]
    pub name: String,
    /// Zenoh endpoint to listen on, e.g. `tcp/0.0.0.0:7447`.
    #[arg(long)]
    pub listen: String,
    /// Where the runs' files are kept.
    #[arg(long, default_value = "runs-node")]
    pub dir: PathBuf,
    /// Silence in ms after which the supervisor counts as lost (the Zenoh lease).
    #[arg(long, default_value_t = 1000)]
    pub lease_ms: u64,
    /// SCHED_FIFO priority of the node's Zenoh threads, one below the rig's processes (the
    /// default for the shipped `realtime.fifo_priority = 50`); 0: ordinary priority.
    #[arg(long, default_value_t = 49)]
    pub fifo_priority: i32,
    /// Answer with this version string instead of ours (tests the supervisor's refusal).
    #[arg(long, hide = true)]
    pub claim_version: Option<String>,
}

/// What a node and a supervisor must agree on: the rig's version and this protocol's.
pub fn version() -> String {
    format!("quadrig {} (hosts protocol 1)", env!("CARGO_PKG_VERSION"))
}

/// The key a node answers queries on.
pub fn node_key(host: &str) -> String {
    format!("quadrig/node/{host}")
}

/// The key a node publishes its [`Report`]s on.
pub fn report_key(host: &str) -> String {
    format!("quadrig/node/{host}/report")
}

/// The liveliness token of a node.
pub fn node_alive_key(host: &str) -> String {
    format!("quadrig/node/{host}/alive")
}

/// The liveliness token of the supervisor of run `run`.
pub fn supervisor_alive_key(run: &str) -> String {
    format!("quadrig/run/{run}/supervisor")
}

/// A supervisor's question to a node.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub enum Request {
    /// Who are you, which version do you run, and what does your clock say?
    Hello {
        /// The supervisor's [`version`].
        version: String,
    },
    /// Run these processes of this run.
    Run(Box<RunRequest>),
    /// Kill this process of the current run now.
    Kill {
        /// The run.
        run: String,
        /// The process.
        process: ProcessKind,
    },
}

/// What a node needs to run its part of a run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunRequest {
    /// The supervisor's [`version`].
    pub version: String,
    /// The run's name (its run directory's name on the supervisor).
    pub run: String,
    /// The run's resolved scenario, as the supervisor's `config.toml`.
    pub scenario: String,
    /// The run's timing mode.
    pub mode: Mode,
    /// The processes this node starts.
    pub processes: Vec<ProcessKind>,
    /// The node's CLOCK_MONOTONIC minus the supervisor's \[ns\], as measured at the handshake.
    pub clock_offset_ns: i64,
    /// The link's poll period \[µs\] (`hosts.link_poll_us`).
    pub link_poll_us: u64,
}

/// A node's answer.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub enum Reply {
    /// Its name, [`version`] and clock when it answered (its own CLOCK_MONOTONIC \[ns\]).
    Hello {
        /// The node's name.
        name: String,
        /// The node's version.
        version: String,
        /// The node's clock when it answered.
        now_ns: u64,
    },
    /// The run is on: the processes started, with their process ids.
    Accepted {
        /// Where the node keeps the run's files.
        run_dir: String,
        /// Each started process and its pid.
        pids: Vec<(ProcessKind, u32)>,
    },
    /// Done (a kill request).
    Done,
    /// Refused, and why.
    Refused {
        /// Why.
        why: String,
    },
}

/// What a node reports during and after a run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub enum Report {
    /// One of its processes exited.
    Exited {
        /// The run.
        run: String,
        /// The process.
        process: ProcessKind,
        /// Its wait status (`ExitStatusExt::into_raw`).
        raw_status: i32,
        /// Its log's last lines.
        log_tail: String,
    },
    /// Every process has exited: the files they wrote (path in the run directory → contents).
    Files {
        /// The run.
        run: String,
        /// The files.
        files: BTreeMap<String, String>,
        /// Remarks of the node (e.g. that it lost the supervisor).
        notes: Vec<String>,
    },
}

/// Encodes a message body.
pub fn encode<T: Serialize>(msg: &T) -> Result<Vec<u8>> {
    Ok(serde_json::to_vec(msg)?)
}

/// Decodes a message body, naming what it should have been.
pub fn decode<T: for<'de> Deserialize<'de>>(bytes: &[u8], what: &str) -> Result<T> {
    serde_json::from_slice(bytes).map_err(|e| anyhow!("a malformed {what} over the link: {e}"))
}

#[cfg(feature = "hosts")]
/// The Zenoh configuration of a rig's session: peer mode, no scouting (only the endpoints
/// named are reached, so runs on one network stay apart), and a lease of `lease_ms` after
/// which a silent peer counts as gone.
pub fn zenoh_config(listen: &[&str], connect: &[&str], lease_ms: u64) -> Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, key: &str, value: String| {
        c.insert_json5(key, &value)
            .map_err(|e| anyhow!("zenoh config `{key}` = {value}: {e}"))
    };
    let list = |v: &[&str]| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
    set(&mut c, "mode", "\"peer\"".into())?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    set(&mut c, "listen/endpoints", list(listen))?;
    set(&mut c, "connect/endpoints", list(connect))?;
    set(&mut c, "transport/link/tx/lease", lease_ms.to_string())?;
    Ok(c)
}

#[cfg(feature = "hosts")]
/// Opens a Zenoh session whose runtime threads run under SCHED_FIFO at `fifo_priority`, where
/// permitted (a refusal is returned as a remark). Zenoh starts them from the opening thread,
/// and a thread inherits its creator's policy, so the session is opened from a short-lived
/// thread set up for it. Every sample across hosts passes through these threads: at ordinary
/// priority, beside the rig's realtime processes, they doubled state-to-actuation across the
/// link (`docs/measurements.md`, "Across hosts").
pub fn open_session(
    config: zenoh::Config,
    fifo_priority: Option<i32>,
) -> Result<(zenoh::Session, Option<String>)> {
    use zenoh::Wait;
    std::thread::scope(|scope| {
        scope
            .spawn(|| {
                let refused = fifo_priority.and_then(|p| {
                    let param = libc::sched_param { sched_priority: p };
                    // SAFETY: plain syscall on the calling thread with a valid parameter.
                    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
                    (rc != 0).then(|| {
                        format!(
                            "Zenoh's threads at ordinary priority: SCHED_FIFO {p} refused ({})",
                            std::io::Error::last_os_error()
                        )
                    })
                });
                zenoh::open(config)
                    .wait()
                    .map(|s| (s, refused))
                    .map_err(|e| anyhow!("opening the Zenoh session: {e}"))
            })
            .join()
            .map_err(|_| anyhow!("opening the Zenoh session: its thread panicked"))?
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_round_trip_and_malformed_ones_are_errors() -> Result<()> {
        let r = Request::Kill {
            run: "a".into(),
            process: ProcessKind::Inner,
        };
        let back: Request = decode(&encode(&r)?, "request")?;
        assert!(matches!(
            back,
            Request::Kill { ref run, process: ProcessKind::Inner } if run == "a"
        ));
        let e = decode::<Request>(b"{\"Kill\":", "request").err();
        assert!(e.is_some_and(|e| e.to_string().contains("malformed request")));
        Ok(())
    }

    #[cfg(feature = "hosts")]
    #[test]
    fn the_session_config_names_only_the_given_endpoints() -> Result<()> {
        let c = zenoh_config(&["tcp/127.0.0.1:7447"], &[], 1000)?;
        let text = format!("{c}");
        assert!(text.contains("tcp/127.0.0.1:7447"), "{text}");
        Ok(())
    }
}

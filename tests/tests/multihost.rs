//! End to end across hosts (`[hosts]`, `rig node`): on one machine, two network namespaces
//! joined by a veth pair stand for two computers. The supervisor and the plant run in one, a
//! `rig node` with both loops in the other, with its own `/dev/shm` and `/tmp/iceoryx2` (its
//! own mount namespace), so nothing but the link joins them. Creating namespaces needs root
//! (CAP_SYS_ADMIN): without it these tests say so and pass, except under CI
//! (`QUADRIG_REQUIRE_NETNS=1`), where they fail. The refusals (a host that never answers, a
//! node of another version, lockstep) need no namespace.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // a failed unwrap is a failed test

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use e2e::{binary, clean, f, iox_prefix, num, s, scenario, scratch, summary, wait_exit};

/// The realtime rigs of this file fly one after the other (two SCHED_FIFO rigs on two cores
/// disturb each other's timing).
static ONE_RIG_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Two network namespaces `a` (10.77.0.1) and `b` (10.77.0.2) joined by a veth pair; removed
/// when dropped.
struct Namespaces {
    a: String,
    b: String,
    veth_a: String,
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip {args:?}: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {args:?}: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

impl Namespaces {
    /// The namespaces, or `None` (said on stderr) where this machine does not permit them;
    /// under CI that is a failure.
    fn create(tag: &str) -> Option<Self> {
        let id = format!("{}{tag}", std::process::id() % 100_000);
        let ns = Self {
            a: format!("qa{id}"),
            b: format!("qb{id}"),
            veth_a: format!("va{id}"),
        };
        let veth_b = format!("vb{id}");
        let setup = || -> Result<(), String> {
            ip(&["netns", "add", &ns.a])?;
            ip(&["netns", "add", &ns.b])?;
            ip(&[
                "link", "add", &ns.veth_a, "type", "veth", "peer", "name", &veth_b,
            ])?;
            ip(&["link", "set", &ns.veth_a, "netns", &ns.a])?;
            ip(&["link", "set", &veth_b, "netns", &ns.b])?;
            ip(&[
                "-n",
                &ns.a,
                "addr",
                "add",
                "10.77.0.1/24",
                "dev",
                &ns.veth_a,
            ])?;
            ip(&["-n", &ns.b, "addr", "add", "10.77.0.2/24", "dev", &veth_b])?;
            for (n, dev) in [(&ns.a, ns.veth_a.as_str()), (&ns.b, veth_b.as_str())] {
                ip(&["-n", n, "link", "set", dev, "up"])?;
                ip(&["-n", n, "link", "set", "lo", "up"])?;
            }
            Ok(())
        };
        match setup() {
            Ok(()) => Some(ns),
            Err(e) => {
                drop(ns);
                assert!(
                    std::env::var_os("QUADRIG_REQUIRE_NETNS").is_none(),
                    "network namespaces are required here (QUADRIG_REQUIRE_NETNS) but: {e}"
                );
                eprintln!("skipped: this machine does not permit network namespaces: {e}");
                None
            }
        }
    }

    /// `cmd` run inside namespace `ns`; a `remote` host's gets a private `/dev/shm` and
    /// `/tmp/iceoryx2`, and a CLOCK_MONOTONIC 1000 s ahead (a time namespace: a computer that
    /// booted earlier), so that the run must map the clocks.
    fn command(&self, ns: &str, remote: bool, program: &Path, args: &[&str]) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", ns]);
        if remote {
            c.args([
                "unshare",
                "--mount",
                "--propagation",
                "private",
                "--time",
                "--monotonic",
                "1000",
                "sh",
                "-c",
                "mount -t tmpfs tmpfs /dev/shm && mkdir -p /tmp/iceoryx2 && \
                 mount -t tmpfs tmpfs /tmp/iceoryx2 && exec \"$0\" \"$@\"",
            ]);
        }
        c.arg(program).args(args);
        c
    }

    /// Takes the link down (the cable pulled).
    fn cut(&self) {
        ip(&["-n", &self.a, "link", "set", &self.veth_a, "down"]).unwrap();
    }
}

impl Drop for Namespaces {
    fn drop(&mut self) {
        // The veth pair goes with its namespaces.
        let _ = ip(&["netns", "del", &self.a]);
        let _ = ip(&["netns", "del", &self.b]);
    }
}

/// A `rig node` named `flight` listening on `listen`, its output in `dir/node.log`; killed
/// when dropped.
struct NodeProc {
    child: Child,
    log: PathBuf,
}

impl NodeProc {
    fn start(mut cmd: Command, dir: &Path) -> Self {
        let log = dir.join("node.log");
        let file = std::fs::File::create(&log).unwrap();
        let child = cmd
            .stdin(Stdio::null())
            .stdout(file.try_clone().unwrap())
            .stderr(file)
            .spawn()
            .unwrap();
        let n = Self { child, log };
        e2e::wait_until("the node listening", Duration::from_secs(30), || {
            n.text().contains("listening on")
        });
        n
    }

    fn text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for NodeProc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn node_args<'a>(listen: &'a str, dir: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = vec!["node", "--name", "flight", "--listen", listen, "--dir", dir];
    v.extend_from_slice(extra);
    v
}

/// How long a node has to answer the handshake and the run \[ms\]: generous, since a shared
/// two-core machine under a test suite's load has taken more than 5 s to start a node's
/// processes (the tests are about what the run does once started, not how fast it starts).
const ANSWER_MS: u64 = 30_000;

/// The calm helix in realtime, `seconds` long, with both loops on host `flight` at `address`
/// (`None`: all local).
fn helix(seconds: f64, address: Option<&str>) -> String {
    let text = scenario(
        "helix-calm.toml",
        &[("run.duration_s", f(seconds)), ("run.mode", s("realtime"))],
    );
    match address {
        None => text,
        Some(a) => format!(
            "{text}\n[hosts]\nanswer_timeout_ms = {ANSWER_MS}\nlease_ms = 1000\nlink_poll_us = 200\n\n\
             [[hosts.remote]]\nname = \"flight\"\naddress = \"{a}\"\nprocesses = [\"inner-loop\", \"outer-loop\"]\n"
        ),
    }
}

/// Waits (bounded) until the run across hosts has flown 2 000 plant steps; a supervisor that
/// ended before is the failure, with its summary's cause.
fn under_way(sup: &mut Child, out: &Path) {
    e2e::wait_until("the run under way", Duration::from_secs(90), || {
        if let Ok(Some(code)) = sup.try_wait() {
            let cause = std::fs::read_to_string(out.join("summary.json")).unwrap_or_default();
            panic!("the run ended ({code}) before it got under way: {cause}");
        }
        e2e::recorded_rows(out) > 2000
    });
}

fn rig_run_args<'a>(file: &'a str, out: &'a str, prefix: &'a str) -> Vec<&'a str> {
    vec!["run", file, "--out", out, "--iox-prefix", prefix, "--quiet"]
}

fn stderr_of(child: Child) -> (bool, String) {
    let out = child.wait_with_output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn multihost_calm_helix_across_namespaces_tracks_within_twice_the_local_run() {
    let _one = ONE_RIG_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let Some(ns) = Namespaces::create("h") else {
        return;
    };
    let dir = scratch("multihost-helix");
    let seconds = 8.0;

    // The same run with every process local, for the comparison.
    let local_file = dir.join("local.toml");
    std::fs::write(&local_file, helix(seconds, None)).unwrap();
    let local_out = dir.join("local");
    let p = iox_prefix("local");
    let r = e2e::rig(
        &rig_run_args(
            local_file.to_str().unwrap(),
            local_out.to_str().unwrap(),
            &p,
        ),
        Duration::from_secs(120),
    );
    assert!(
        r.output.status.success(),
        "local run failed:\n{}",
        r.stderr()
    );
    let local = summary(&local_out);

    let (node, mut sup, out, _) = start_across(&ns, &dir, "remote", seconds);
    let code = wait_exit(&mut sup, Duration::from_secs(180));
    let (_, err) = stderr_of(sup);
    assert_eq!(
        code,
        Some(0),
        "run across hosts failed:\n{err}\nnode:\n{}",
        node.text()
    );

    let remote = summary(&out);
    let (e_local, e_remote) = (
        num(&local, "/tracking/rmse_m"),
        num(&remote, "/tracking/rmse_m"),
    );
    eprintln!("rmse local {e_local:.4} m, across hosts {e_remote:.4} m");
    assert!(
        e_remote <= 2.0 * e_local,
        "across hosts rmse {e_remote} m is more than twice the local {e_local} m"
    );
    // The loops ran on the node and reported over the link.
    assert!(num(&remote, "/timing/inner-loop/cycles") > 0.0);
    assert!(num(&remote, "/timing/outer-loop/cycles") > 0.0);
    assert!(num(&remote, "/timing/e2e_latency_us/count") > 0.0);
    // Their files came back into the run directory.
    assert!(out.join("logs/inner-loop.log").is_file());
    let histograms: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("histograms.json")).unwrap())
            .unwrap();
    assert!(histograms["outer-loop"].is_object(), "{histograms}");
    assert!(histograms["inner-loop"].is_object(), "{histograms}");
    // The node's clock is 1000 s ahead; the handshake measured it.
    let offset_s = num(&remote, "/hosts/clock_offset_ns") * 1e-9;
    assert!(
        (offset_s - 1000.0).abs() < 1e-3,
        "clock offset {offset_s} s"
    );
    assert_eq!(remote["hosts"]["lost"], false);
    let report = e2e::rig(&["report", out.to_str().unwrap()], Duration::from_secs(30));
    let text = String::from_utf8_lossy(&report.output.stdout);
    assert!(
        text.contains("`flight` (tcp/10.77.0.2:7447) ran inner-loop, outer-loop"),
        "{text}"
    );
    drop(node);
    drop(ns);
    clean(&dir);
}

/// Starts a `rig node` in namespace `b` and a `seconds` long calm helix with both loops on it
/// from namespace `a`, into `dir/<run>`; returns the node, the supervisor, the run directory
/// and the run's iceoryx2 prefix.
fn start_across(
    ns: &Namespaces,
    dir: &Path,
    run: &str,
    seconds: f64,
) -> (NodeProc, Child, PathBuf, String) {
    let node_dir = dir.join("node");
    let node = NodeProc::start(
        ns.command(
            &ns.b,
            true,
            &binary("rig"),
            &node_args("tcp/10.77.0.2:7447", node_dir.to_str().unwrap(), &[]),
        ),
        dir,
    );
    let file = dir.join(format!("{run}.toml"));
    std::fs::write(&file, helix(seconds, Some("tcp/10.77.0.2:7447"))).unwrap();
    let out = dir.join(run);
    let p = iox_prefix(run);
    let sup = ns
        .command(
            &ns.a,
            false,
            &binary("rig"),
            &rig_run_args(file.to_str().unwrap(), out.to_str().unwrap(), &p),
        )
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    (node, sup, out, p)
}

#[test]
fn multihost_a_remote_loop_that_dies_fails_the_run_naming_it_with_its_log() {
    let _one = ONE_RIG_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let Some(ns) = Namespaces::create("k") else {
        return;
    };
    let dir = scratch("multihost-kill");
    let (node, mut sup, out, _) = start_across(&ns, &dir, "kill", 30.0);
    under_way(&mut sup, &out);
    // processes.json has the remote processes' ids on their host (here: the same pid space).
    e2e::signal(e2e::pid_of(&out, "outer-loop"), "-KILL");
    let code = wait_exit(&mut sup, Duration::from_secs(60));
    let (_, err) = stderr_of(sup);
    assert_ne!(code, Some(0), "the run should fail when a remote loop dies");
    let sum = summary(&out);
    assert_eq!(sum["failure"]["process"], "outer-loop", "{err}");
    let cause = sum["failure"]["cause"].as_str().unwrap();
    // The node's report: the exit status and the last lines of the log it keeps.
    assert!(
        cause.contains("exited") && cause.contains("signal: 9"),
        "{cause}"
    );
    assert!(cause.contains("outer-loop:"), "no log lines in: {cause}");
    // The inner loop on the node stopped normally and its files came back.
    e2e::wait_until("the node done", Duration::from_secs(30), || {
        node.text().contains("done")
    });
    assert!(out.join("logs/inner-loop.log").is_file());
    drop(node);
    drop(ns);
    clean(&dir);
}

#[test]
fn multihost_link_cut_mid_run_engages_the_failsafes_and_names_the_lost_host() {
    let _one = ONE_RIG_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let Some(ns) = Namespaces::create("c") else {
        return;
    };
    let dir = scratch("multihost-cut");
    let (node, mut sup, out, _) = start_across(&ns, &dir, "cut", 30.0);
    // Cut once the rig has flown a while.
    under_way(&mut sup, &out);
    let cut_at = Instant::now();
    ns.cut();
    let code = wait_exit(&mut sup, Duration::from_secs(60));
    let (_, err) = stderr_of(sup);
    eprintln!("supervisor ended {:?} after the cut", cut_at.elapsed());
    assert_ne!(code, Some(0), "the run should fail when its host is lost");
    assert!(
        err.contains("host `flight`") && err.contains("lost"),
        "stderr does not name the lost host:\n{err}"
    );
    let sum = summary(&out);
    let why = sum["failure"].to_string();
    assert!(why.contains("host `flight`"), "{why}");
    // The plant's failsafe held, then cut the motors, once the commands stopped coming.
    assert!(
        num(&sum, "/timing/plant/failsafe_cycles") > 0.0,
        "plant failsafe never engaged: {}",
        sum["timing"]["plant"]
    );
    // What was recorded up to the end is kept.
    assert!(e2e::recorded_rows(&out) > 2000);
    assert!(out.join("run.mcap").is_file());
    // The node noticed the lost supervisor and stopped its loops itself.
    e2e::wait_until(
        "the node stopping its loops",
        Duration::from_secs(30),
        || node.text().contains("the supervisor was lost") && node.text().contains("done"),
    );
    drop(node);
    drop(ns);
    clean(&dir);
}

/// GIVEN a realtime run with both loops on a node, under way
/// WHEN the supervisor is killed (SIGKILL: nothing of it says goodbye)
/// THEN the node finds the supervisor's host silent and stops its processes itself: both
/// loops on it exit, as the plant beside the supervisor does (its SIGHUP).
#[test]
fn multihost_a_killed_supervisor_stops_the_nodes_processes() {
    let _one = ONE_RIG_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let Some(ns) = Namespaces::create("s") else {
        return;
    };
    let dir = scratch("multihost-supervisor-killed");
    let (node, mut sup, out, prefix) = start_across(&ns, &dir, "killed", 30.0);
    under_way(&mut sup, &out);
    // one pid space on this machine: the node's processes are visible here
    let pids = ["plant", "inner-loop", "outer-loop"].map(|p| (p, e2e::pid_of(&out, p)));
    assert!(pids.iter().all(|&(_, pid)| !e2e::ended(pid)), "{pids:?}");
    let killed_at = Instant::now();
    sup.kill().unwrap();
    let _ = sup.wait();
    // when each ended (the plant's zombie is reaped by init, the loops' by their node)
    let mut ended: Vec<(&str, Duration)> = Vec::new();
    e2e::wait_until(
        "every process of the run ended",
        Duration::from_secs(30),
        || {
            for &(p, pid) in &pids {
                if e2e::ended(pid) && !ended.iter().any(|(q, _)| *q == p) {
                    ended.push((p, killed_at.elapsed()));
                }
            }
            ended.len() == pids.len()
        },
    );
    eprintln!("ended after the supervisor was killed: {ended:?}");
    e2e::wait_until("the node done", Duration::from_secs(30), || {
        node.text().contains("the supervisor was lost") && node.text().contains("done")
    });
    drop(node);
    drop(ns);
    // what the killed supervisor's run left in shared memory (its prefix is the test's own,
    // so `rig clean` without one does not take it for a dead run's) is given back
    let r = e2e::rig(&["clean", &prefix], Duration::from_secs(60));
    assert!(r.output.status.success(), "{}", r.stderr());
    clean(&dir);
}

/// A free TCP port on loopback (nothing listens there once this returns).
fn free_tcp_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

/// Runs scenario `text` as `dir/<run>` and returns its stderr, checking that the run was
/// refused before it started (it failed, and nothing of it exists).
fn refused(dir: &Path, run: &str, text: &str) -> String {
    let file = dir.join(format!("{run}.toml"));
    std::fs::write(&file, text).unwrap();
    let out = dir.join(run);
    let p = iox_prefix(run);
    let r = e2e::rig(
        &rig_run_args(file.to_str().unwrap(), out.to_str().unwrap(), &p),
        Duration::from_secs(60),
    );
    assert!(!r.output.status.success());
    assert!(!out.exists(), "the refused run left {}", out.display());
    r.stderr()
}

#[test]
fn multihost_a_host_that_never_answers_is_refused_in_time_and_named() {
    let dir = scratch("multihost-silent");
    let text = helix(2.0, Some(&format!("tcp/127.0.0.1:{}", free_tcp_port()))).replace(
        &format!("answer_timeout_ms = {ANSWER_MS}"),
        "answer_timeout_ms = 1000",
    );
    let err = refused(&dir, "silent", &text);
    assert!(
        err.contains("host `flight`") && err.contains("did not answer within 1000 ms"),
        "{err}"
    );
    clean(&dir);
}

#[test]
fn multihost_a_node_of_another_version_is_refused_and_named() {
    let dir = scratch("multihost-version");
    let listen = format!("tcp/127.0.0.1:{}", free_tcp_port());
    let node_dir = dir.join("node");
    let mut cmd = Command::new(binary("rig"));
    cmd.args(node_args(
        &listen,
        node_dir.to_str().unwrap(),
        &["--claim-version", "quadrig 0.0.1 (hosts protocol 0)"],
    ));
    let node = NodeProc::start(cmd, &dir);
    let err = refused(&dir, "version", &helix(2.0, Some(&listen)));
    assert!(
        err.contains("host `flight`") && err.contains("runs quadrig 0.0.1"),
        "{err}"
    );
    drop(node);
    clean(&dir);
}

#[test]
fn multihost_lockstep_is_refused_with_the_reason() {
    let dir = scratch("multihost-lockstep");
    let file = dir.join("lockstep.toml");
    let text = helix(2.0, Some("tcp/127.0.0.1:7447"))
        .replace("mode = \"realtime\"", "mode = \"lockstep\"");
    std::fs::write(&file, text).unwrap();
    let r = e2e::rig(&["check", file.to_str().unwrap()], Duration::from_secs(30));
    let err = r.stderr();
    assert!(!r.output.status.success());
    assert!(
        err.contains("run.mode") && err.contains("backpressure"),
        "{err}"
    );
    clean(&dir);
}

//! `rig bench latency`: the rig's own hop against a raw iceoryx2 ping-pong of the same payload
//! (busy-poll and event wake-up, same core and across cores), and the rig's state-to-actuation
//! latency in realtime mode, measured in one invocation on this machine. `--load N` runs N
//! busy threads beside it to show what a busy neighbour does. The same ping-pong also runs
//! through a wake board's futex words ([`rig::wake`], what a lockstep run's processes wait
//! on), on the same core, beside iceoryx2's event.
//!
//! The ping-pong peer is this same executable (`rig bench pong`, hidden), so both ends are
//! separate processes exactly like the rig's.

use std::os::unix::process::CommandExt as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use iceoryx2::prelude::*;
use serde_json::{Value, json};

use rig::exec::{now_ns, pin_to_core};
use rig::ipc::{Inbox, Outbox, ServiceHandles, node, unique_prefix};
use rig::msg::{Stamp, VehicleState};
use rig::stats::NsHistogram;
use rig::wake::{SlotId, WakeBoard};

const PING: &str = "bench/ping";
const PONG: &str = "bench/pong";
const PING_EV: &str = "bench/ping/wake";
const PONG_EV: &str = "bench/pong/wake";

/// How the two ends of a ping-pong wake each other.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wakeup {
    /// Neither sleeps: each polls its inbox.
    Poll,
    /// iceoryx2's event next to each topic.
    Event,
    /// A wake board's futex words.
    Board,
}

/// One end's wake-ups: what it notifies after a publish and waits on before a receive.
enum End {
    Poll,
    Event,
    Board {
        board: WakeBoard,
        notify: SlotId,
        wait: SlotId,
        seen: AtomicU32,
    },
}

impl End {
    /// The end whose board (if any) is `board`, notifying `notify` and waiting on `wait`.
    fn new(wakeup: Wakeup, board: Option<WakeBoard>, notify: &str, wait: &str) -> Result<Self> {
        Ok(match (wakeup, board) {
            (Wakeup::Poll, _) => End::Poll,
            (Wakeup::Event, _) => End::Event,
            (Wakeup::Board, Some(board)) => {
                let slot = |e| WakeBoard::slot_of(e).context("a wake board event");
                let (notify, wait) = (slot(notify)?, slot(wait)?);
                let seen = AtomicU32::new(board.seen_now(wait));
                End::Board {
                    board,
                    notify,
                    wait,
                    seen,
                }
            }
            (Wakeup::Board, None) => bail!("a wake board ping-pong without its board"),
        })
    }

    fn event(&self) -> bool {
        matches!(self, End::Event)
    }

    fn notify(&self, outbox: &Outbox<VehicleState>) -> Result<()> {
        match self {
            End::Poll => {}
            End::Event => outbox.wake()?,
            End::Board { board, notify, .. } => board.notify(*notify)?,
        }
        Ok(())
    }

    fn wait(&self, inbox: &Inbox<VehicleState>, timeout: Duration) -> Result<()> {
        match self {
            End::Poll => {}
            End::Event => inbox.wait(timeout)?,
            End::Board {
                board, wait, seen, ..
            } => board.wait(*wait, seen, timeout)?,
        }
        Ok(())
    }
}

/// The board slots a ping and its pong notify: the lockstep run's state and command wake-ups.
const PING_SLOT: &str = rig::ipc::names::WAKE_INNER_STATE;
const PONG_SLOT: &str = rig::ipc::names::WAKE_PLANT_COMMAND;

fn payload(seq: u64) -> VehicleState {
    VehicleState {
        stamp: Stamp {
            seq,
            publish_ns: now_ns(),
            source_seq: seq,
            source_publish_ns: 0,
        },
        sim_time_ns: 0,
        position_m: [0.0; 3],
        velocity_m_s: [0.0; 3],
        attitude_wxyz: [1.0, 0.0, 0.0, 0.0],
        body_rates_rad_s: [0.0; 3],
        rotor_speed_rad_s: [0.0; 4],
        applied_command_rad_s: [0.0; 4],
        applied_command_seq: 0,
        wind_force_n: [0.0; 3],
        sensed: rig::msg::Sensed::default(),
        flags: 0,
        reserved: 0,
    }
}

fn create(prefix: &str) -> Result<(Node<ipc::Service>, ServiceHandles)> {
    let n = node(prefix, "bench")?;
    let mut keep: ServiceHandles = Vec::new();
    for name in [PING, PONG] {
        let s = n
            .service_builder(&ServiceName::new(name).map_err(|e| anyhow::anyhow!("{e:?}"))?)
            .publish_subscribe::<VehicleState>()
            .subscriber_max_buffer_size(16)
            .enable_safe_overflow(true)
            .create()
            .map_err(|e| anyhow::anyhow!("creating {name}: {e:?}"))?;
        keep.push(Box::new(s));
    }
    for name in [PING_EV, PONG_EV] {
        let s = n
            .service_builder(&ServiceName::new(name).map_err(|e| anyhow::anyhow!("{e:?}"))?)
            .event()
            .create()
            .map_err(|e| anyhow::anyhow!("creating {name}: {e:?}"))?;
        keep.push(Box::new(s));
    }
    Ok((n, keep))
}

/// The echo side: returns every ping, stamped with its receive time in `source_publish_ns`;
/// a board's ping-pong maps the board of descriptor `wake_fd`.
pub fn pong(
    prefix: &str,
    (wakeup, wake_fd): (Wakeup, Option<i32>),
    core: usize,
    rounds: u64,
) -> Result<()> {
    pin_to_core(core)?;
    let board = match (wakeup, wake_fd) {
        (Wakeup::Board, Some(fd)) => Some(WakeBoard::from_fd(fd)?),
        _ => None,
    };
    let end = End::new(wakeup, board, PONG_SLOT, PING_SLOT)?;
    let event = end.event();
    let n = node(prefix, "pong")?;
    let inbox = Inbox::<VehicleState>::open(&n, PING, event.then_some(PING_EV), 16)?;
    let outbox = Outbox::<VehicleState>::open(&n, PONG, event.then_some(PONG_EV), false)?;
    let deadline = now_ns() + 60_000_000_000;
    let mut done = 0;
    while done < rounds && now_ns() < deadline {
        end.wait(&inbox, Duration::from_millis(100))?;
        let mut got = Vec::new();
        inbox.drain(|s, t| {
            let mut r = *s;
            r.stamp.source_publish_ns = t;
            got.push(r);
        })?;
        for r in got {
            outbox.publish(r)?;
            end.notify(&outbox)?;
            done += 1;
        }
    }
    Ok(())
}

/// Round trips and one-way hops of one configuration.
fn ping_pong(
    wakeup: Wakeup,
    ping_core: usize,
    pong_core: usize,
    rounds: u64,
) -> Result<(NsHistogram, NsHistogram)> {
    let prefix = unique_prefix();
    let (n, _keep) = create(&prefix)?;
    let exe = std::env::current_exe()?;
    let mut command = Command::new(exe);
    let board = match wakeup {
        Wakeup::Board => {
            let b = WakeBoard::create()?;
            let fd = b.raw_fd();
            // SAFETY: the hook runs in the forked child before `exec` and makes one fcntl call
            // (async-signal-safe); it allocates nothing.
            unsafe {
                command.pre_exec(move || WakeBoard::inherit_in_child(fd));
            }
            Some(b)
        }
        _ => None,
    };
    let wake_arg = board.as_ref().map(|b| format!("--wake-fd={}", b.raw_fd()));
    let end = End::new(wakeup, board, PING_SLOT, PONG_SLOT)?;
    let event = end.event();
    let mut child = command
        .args([
            "bench",
            "pong",
            "--prefix",
            &prefix,
            "--core",
            &pong_core.to_string(),
            "--rounds",
            &rounds.to_string(),
        ])
        .args(if event { vec!["--event"] } else { vec![] })
        .args(wake_arg)
        .stdin(Stdio::null())
        .spawn()
        .context("starting the pong peer")?;
    pin_to_core(ping_core)?;
    let outbox = Outbox::<VehicleState>::open(&n, PING, event.then_some(PING_EV), false)?;
    let inbox = Inbox::<VehicleState>::open(&n, PONG, event.then_some(PONG_EV), 16)?;
    std::thread::sleep(Duration::from_millis(300)); // let the peer connect
    let (mut rtt, mut hop) = (NsHistogram::new(), NsHistogram::new());
    for seq in 0..rounds {
        let sent = payload(seq);
        outbox.publish(sent)?;
        end.notify(&outbox)?;
        let give_up = now_ns() + 1_000_000_000;
        loop {
            end.wait(&inbox, Duration::from_millis(100))?;
            let mut back = None;
            inbox.drain(|s, t| {
                if s.stamp.seq == seq {
                    back = Some((*s, t));
                }
            })?;
            if let Some((s, t)) = back {
                rtt.record(t - s.stamp.publish_ns);
                hop.record(s.stamp.source_publish_ns.saturating_sub(s.stamp.publish_ns));
                break;
            }
            if now_ns() > give_up {
                let _ = child.kill();
                bail!("the pong peer did not answer ping {seq}");
            }
        }
    }
    let _ = child.wait();
    Ok((rtt, hop))
}

fn pct(h: &NsHistogram) -> Value {
    let p = h.percentiles();
    json!({ "p50_us": p.p50_ns as f64 / 1e3, "p99_us": p.p99_ns as f64 / 1e3, "max_us": p.max_ns as f64 / 1e3, "count": p.count })
}

/// Busy threads beside the benchmark (`--load N`), spinning until stopped.
struct BackgroundLoad {
    /// Set to stop the threads.
    stop: Arc<AtomicBool>,
    /// The threads.
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl BackgroundLoad {
    /// Starts `load` busy threads.
    fn start(load: usize) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let mut threads = Vec::new();
        for _ in 0..load {
            let stop = stop.clone();
            threads.push(std::thread::spawn(move || {
                let mut x = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            }));
        }
        Self { stop, threads }
    }

    /// Stops the threads and waits for them.
    fn stop(self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads {
            let _ = t.join();
        }
    }
}

/// Prints one row of the table: `label` and the p50, p99 and max \[us\] of `v`.
fn print_row(label: &str, v: &Value) {
    println!(
        "{label:<36} {:>10.1} {:>10.1} {:>10.1}",
        v["p50_us"].as_f64().unwrap_or(f64::NAN),
        v["p99_us"].as_f64().unwrap_or(f64::NAN),
        v["max_us"].as_f64().unwrap_or(f64::NAN)
    );
}

/// Runs the raw iceoryx2 ping-pongs (busy-poll cross-core, event same core, event cross-core)
/// and the wake board's (same core) of `rounds` each; prints each one's hop and returns their
/// hops and round trips by key.
fn raw_ping_pongs(rounds: u64) -> Result<serde_json::Map<String, Value>> {
    let mut out = serde_json::Map::new();
    for (label, key, wakeup, a, b) in [
        (
            "raw iceoryx2, busy-poll, cross-core",
            "raw_poll_cross_core",
            Wakeup::Poll,
            0,
            1,
        ),
        (
            "raw iceoryx2, event, same core",
            "raw_event_same_core",
            Wakeup::Event,
            0,
            0,
        ),
        (
            "raw iceoryx2, event, cross-core",
            "raw_event_cross_core",
            Wakeup::Event,
            0,
            1,
        ),
        (
            "wake board (futex), same core",
            "board_same_core",
            Wakeup::Board,
            0,
            0,
        ),
    ] {
        let (rtt, hop) = ping_pong(wakeup, a, b, rounds)?;
        let v = json!({ "hop": pct(&hop), "round_trip": pct(&rtt) });
        print_row(label, &v["hop"]);
        out.insert(key.into(), v);
    }
    Ok(out)
}

/// The default scenario as a TOML text, flown by the PD pair for `rig_seconds`.
fn pd_scenario(rig_seconds: f64) -> Result<String> {
    // The PD pair: the hop then measures the transport and the scheduling, not an MPC solve
    // that happens to run on the same core first.
    let mut doc: toml::Table = supervisor::run::DEFAULT_SCENARIO.parse()?;
    let set = |doc: &mut toml::Table, table: &str, key: &str, v: toml::Value| {
        if let Some(t) = doc.get_mut(table).and_then(toml::Value::as_table_mut) {
            t.insert(key.to_owned(), v);
        }
    };
    set(
        &mut doc,
        "run",
        "duration_s",
        toml::Value::Float(rig_seconds),
    );
    set(
        &mut doc,
        "outer",
        "controller",
        toml::Value::String("pd".into()),
    );
    set(
        &mut doc,
        "inner",
        "controller",
        toml::Value::String("pd".into()),
    );
    Ok(toml::to_string(&doc)?)
}

/// Flies the PD pair for `rig_seconds` through the rig in lockstep and in realtime mode; prints
/// each run's rows (and the realtime run's deadline misses) and returns the runs by mode.
fn rig_runs(rig_seconds: f64) -> Result<Value> {
    let dir = std::env::temp_dir().join(format!("quadrig-bench-latency-{}", std::process::id()));
    let mut rig_hops = serde_json::Map::new();
    for (mode, name) in [
        (rig::config::Mode::Lockstep, "lockstep"),
        (rig::config::Mode::Realtime, "realtime"),
    ] {
        let text = pd_scenario(rig_seconds)?;
        std::fs::create_dir_all(&dir)?;
        let file = dir.join(format!("{name}.toml"));
        std::fs::write(&file, text)?;
        let (run_dir, ok) = supervisor::run::run(&supervisor::run::RunOptions::quiet(
            file,
            mode,
            dir.join(name),
        ))?;
        if !ok {
            bail!("the {name} rig run failed; see {}", run_dir.display());
        }
        let (latencies, misses) = rig_latencies(&run_dir, name)?;
        rig_hops.insert(name.into(), latencies);
        if mode == rig::config::Mode::Realtime {
            println!(
                "{:<36} {misses} over {rig_seconds} s",
                "rig deadline misses, realtime"
            );
        }
    }
    Ok(Value::Object(rig_hops))
}

/// Reads the `summary.json` of the rig run in `run_dir` (mode `name`) and prints its state →
/// inner-loop hop and state → actuation rows; returns the run's JSON entry (those latencies,
/// the deadline misses of its processes, its folder) and the deadline misses.
fn rig_latencies(run_dir: &Path, name: &str) -> Result<(Value, u64)> {
    let s: Value = serde_json::from_str(&std::fs::read_to_string(run_dir.join("summary.json"))?)?;
    let us = |v: &Value| json!({ "p50_us": v["p50"], "p99_us": v["p99"], "max_us": v["max"] });
    let hop = us(&s["timing"]["inner-loop"]["hop_latency_us"]);
    print_row(&format!("rig state → inner-loop hop, {name}"), &hop);
    let e2e = us(&s["timing"]["e2e_latency_us"]);
    print_row(&format!("rig state → actuation, {name}"), &e2e);
    let misses: u64 = ["plant", "inner-loop", "outer-loop"]
        .iter()
        .map(|p| s["timing"][p]["deadline_misses"].as_u64().unwrap_or(0))
        .sum();
    Ok((
        json!({ "state_to_inner_hop": hop, "state_to_actuation": e2e, "deadline_misses": misses, "run_dir": run_dir }),
        misses,
    ))
}

/// Prints the rig's lockstep hop p99 over the raw same-core event hop p99, from the
/// benchmark's JSON `out`.
fn print_ratio(out: &serde_json::Map<String, Value>) {
    let raw = out["raw_event_same_core"]["hop"]["p99_us"]
        .as_f64()
        .unwrap_or(f64::NAN);
    let rig_hop = out["rig"]["lockstep"]["state_to_inner_hop"]["p99_us"]
        .as_f64()
        .unwrap_or(f64::NAN);
    println!(
        "rig hop p99 / raw same-core event hop p99 = {:.2}",
        rig_hop / raw
    );
}

/// Runs the whole latency benchmark; prints a table and returns it as JSON.
pub fn latency(rounds: u64, load: usize, rig_seconds: f64) -> Result<Value> {
    let background = BackgroundLoad::start(load);
    println!(
        "{:<36} {:>10} {:>10} {:>10}",
        "one-way hop [us]", "p50", "p99", "max"
    );
    let mut out = raw_ping_pongs(rounds)?;
    // The rig itself: a lockstep run (event wake-ups, one core) for the hop, and a realtime
    // run for state-to-actuation.
    out.insert("rig".into(), rig_runs(rig_seconds)?);
    out.insert("background_load_threads".into(), json!(load));
    background.stop();
    print_ratio(&out);
    Ok(Value::Object(out))
}

/// Where `rig bench latency --json` writes by default.
pub fn default_json() -> PathBuf {
    PathBuf::from("runs").join("bench-latency.json")
}

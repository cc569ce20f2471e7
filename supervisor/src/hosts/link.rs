//! One end of the link between two hosts' iceoryx2 systems: a thread that runs iceoryx2's
//! `Link` with a Zenoh carrier (`iceoryx2-link-tunnel`) on the run's prefix, relaying every
//! `quadrig/` publish-subscribe and event service to the other end.
//!
//! The thread wakes every `hosts.link_poll_us` on an absolute grid and moves what arrived
//! from either side (a local publisher does not wake it, and the carrier's reactive wake-up
//! comes through a wait set that rounds its timers to whole milliseconds). Discovery of new
//! services (0.6–0.85 ms a call here) runs every [`DISCOVERY_INTERVAL`] only, not on every
//! wake: the run's services exist before the link starts, and with a discovery on every wake
//! a hop across namespaces took 1.3–1.6 ms at the median instead of 0.23 ms (measured when the
//! link was surveyed, without the rig).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use iceoryx2::prelude::*;
use iceoryx2_integrations_zenoh_link_carrier::ZenohCarrier;
use iceoryx2_link::Link;
use iceoryx2_link_tunnel::Tunnel;

/// How often the link looks for services that appeared or vanished.
pub const DISCOVERY_INTERVAL: Duration = Duration::from_millis(250);

/// What the link thread counted.
#[derive(Debug, Default)]
pub struct LinkCounters {
    /// Wake-ups (each one propagates).
    pub wakes: AtomicU64,
    /// Failed `discover` or `propagate` calls.
    pub errors: AtomicU64,
}

/// A running link end; stopped and joined when dropped.
#[derive(Debug)]
pub struct LinkEnd {
    stop: Arc<AtomicBool>,
    counters: Arc<LinkCounters>,
    thread: Option<JoinHandle<Result<()>>>,
    last_error: Arc<std::sync::Mutex<Option<String>>>,
}

impl LinkEnd {
    /// Starts the link on `prefix` over `session`, polling every `poll`; in realtime mode the
    /// thread runs under SCHED_FIFO at `fifo_priority` (where permitted), since every sample
    /// across hosts waits for it.
    pub fn start(
        prefix: &str,
        session: zenoh::Session,
        poll: Duration,
        fifo_priority: Option<i32>,
    ) -> Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let counters = Arc::new(LinkCounters::default());
        let last_error = Arc::new(std::sync::Mutex::new(None));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<()>>();
        let thread = {
            let (stop, counters, last_error) = (stop.clone(), counters.clone(), last_error.clone());
            let prefix = prefix.to_owned();
            std::thread::Builder::new()
                .name("link".into())
                .spawn(move || {
                    if let Some(p) = fifo_priority {
                        // Said only when refused (the supervisor's stderr is the user's).
                        for note in rig::exec::setup_realtime(p).notes {
                            if !note.ends_with(": ok") {
                                eprintln!("link: realtime setup: {note}");
                            }
                        }
                    }
                    run(
                        &prefix,
                        session,
                        poll,
                        &stop,
                        &counters,
                        &last_error,
                        ready_tx,
                    )
                })
                .context("starting the link thread")?
        };
        match ready_rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(e),
            Err(_) => {
                return Err(match thread.join() {
                    Ok(Err(e)) => e,
                    _ => anyhow!("the link thread ended before it was ready"),
                });
            }
        }
        Ok(Self {
            stop,
            counters,
            thread: Some(thread),
            last_error,
        })
    }

    /// Wake-ups so far and failed calls.
    pub fn counts(&self) -> (u64, u64) {
        (
            self.counters.wakes.load(Ordering::Relaxed),
            self.counters.errors.load(Ordering::Relaxed),
        )
    }

    /// The last failed call's error, if any.
    pub fn last_error(&self) -> Option<String> {
        self.last_error.lock().ok().and_then(|e| e.clone())
    }
}

impl Drop for LinkEnd {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn run(
    prefix: &str,
    session: zenoh::Session,
    poll: Duration,
    stop: &AtomicBool,
    counters: &LinkCounters,
    last_error: &std::sync::Mutex<Option<String>>,
    ready: std::sync::mpsc::Sender<Result<()>>,
) -> Result<()> {
    let setup = || -> Result<_> {
        let node = rig::ipc::node(prefix, "link")?;
        let config = node.config().clone();
        let carrier =
            ZenohCarrier::open(session).map_err(|e| anyhow!("opening the Zenoh carrier: {e}"))?;
        let mut link = Link::new(node, Tunnel::new(carrier, &config))
            .with_filter(|name: &ServiceName| name.as_str().starts_with("quadrig/"));
        let listener = link
            .listener()
            .map_err(|e| anyhow!("the link's listener: {e:?}"))?;
        Ok((link, listener))
    };
    let (mut link, listener) = match setup() {
        Ok(x) => x,
        Err(e) => {
            let why = format!("{e:#}");
            let _ = ready.send(Err(e));
            return Err(anyhow!(why));
        }
    };
    let note = |what: &str, e: &dyn std::fmt::Display| {
        counters.errors.fetch_add(1, Ordering::Relaxed);
        if let Ok(mut slot) = last_error.lock() {
            *slot = Some(format!("{what}: {e}"));
        }
    };
    if let Err(e) = link.discover() {
        note("discover", &e);
    }
    let _ = ready.send(Ok(()));
    // An absolute grid, as the rig's own timers: iceoryx2's wait set rounds its timeouts up
    // to whole milliseconds (epoll), which made a 200 µs poll a 1 ms one.
    let period_ns = poll.as_nanos() as u64;
    let mut next = rig::exec::now_ns();
    let mut discovered = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let _ = listener.try_wait(|_| {});
        counters.wakes.fetch_add(1, Ordering::Relaxed);
        if discovered.elapsed() >= DISCOVERY_INTERVAL {
            discovered = Instant::now();
            if let Err(e) = link.discover() {
                note("discover", &e);
            }
        }
        if let Err(e) = link.propagate() {
            note("propagate", &e);
        }
        next += period_ns;
        let now = rig::exec::now_ns();
        if next < now {
            next = now; // behind: no burst of catch-up cycles
        }
        rig::exec::sleep_until_ns(next);
    }
    Ok(())
}

//! iceoryx2 wiring: service names, per-run isolation, and typed in/out ports.
//!
//! The supervisor owns the topology: [`create_services`] creates every service of a run with
//! its buffer and overflow settings; the processes only open them ([`Outbox::open`],
//! [`Inbox::open`]). Each run gets its own iceoryx2 `global.prefix`, so parallel runs and tests
//! never see each other's services.
//!
//! Wake-ups: pub/sub wakes nobody, so every topic a lockstep process blocks on has an event
//! service next to it. The plant notifies the inner loop only on inner ticks and the outer loop
//! only on outer ticks, so no process wakes for a state it does not need. Where the supervisor
//! gave a process a wake board ([`crate::wake`]: the processes of one host), its wake-ups go
//! through the board's futex words instead of the events.

use std::sync::atomic::AtomicU32;
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeCreateError;

use crate::config::Mode;
use crate::error::{Result, RigError, ipc, ipc_lazy};
use crate::exec::now_ns;
use crate::msg::{
    AttitudeSetpoint, MotorCommand, ProcessStatus, RunControl, TimingBatch, VehicleState,
    state_flags,
};
use crate::wake::{SlotId, WakeBoard};

/// Service names, in one place.
pub mod names {
    /// Plant → everyone: [`crate::msg::VehicleState`] at the plant rate.
    pub const STATE: &str = "quadrig/state";
    /// Outer → inner: [`crate::msg::AttitudeSetpoint`].
    pub const SETPOINT: &str = "quadrig/attitude_setpoint";
    /// Inner → plant: [`crate::msg::MotorCommand`].
    pub const MOTOR: &str = "quadrig/motor_command";
    /// Processes → supervisor: [`crate::msg::ProcessStatus`].
    pub const STATUS: &str = "quadrig/status";
    /// Processes → supervisor: [`crate::msg::TimingBatch`], every cycle's timing.
    pub const TIMING: &str = "quadrig/timing";
    /// Supervisor → processes: [`crate::msg::RunControl`].
    pub const CONTROL: &str = "quadrig/control";
    /// Event: a state the inner loop must answer (lockstep).
    pub const WAKE_INNER_STATE: &str = "quadrig/wake/inner/state";
    /// Event: a state the outer loop must answer (lockstep).
    pub const WAKE_OUTER_STATE: &str = "quadrig/wake/outer/state";
    /// Event: a new attitude setpoint (lockstep).
    pub const WAKE_INNER_SETPOINT: &str = "quadrig/wake/inner/setpoint";
    /// Event: a new motor command (lockstep).
    pub const WAKE_PLANT_COMMAND: &str = "quadrig/wake/plant/command";
    /// The estimator's estimate: plant states with the estimated kinematics in `sensed`, which
    /// the loops read in place of [`STATE`] when the estimator runs.
    pub const ESTIMATE: &str = "quadrig/estimate";
    /// Wakes the estimator (lockstep: every plant step).
    pub const WAKE_ESTIMATOR: &str = "quadrig/wake/estimator/state";
}

/// Subscriber queue depth of a controller process; must exceed the plant steps per outer cycle.
pub const LOOP_BUFFER: usize = 256;
/// Subscriber queue depth of the supervisor's recorder.
pub const RECORDER_BUFFER: usize = 8192;
/// Subscriber queue depth of the supervisor's timing inbox, in batches of
/// [`crate::msg::TIMING_BATCH`] cycles (a batch is 6 KiB: this queue is 3 MiB per publisher).
pub const TIMING_BUFFER: usize = 512;

/// A fresh, valid iceoryx2 prefix for one run: `qr<pid>_<ns>_<n>_`, `n` counting the
/// prefixes this process made (runs started at once from several threads, as an experiment's
/// jobs are, never share one).
pub fn unique_prefix() -> String {
    static MADE: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = MADE.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    format!("qr{}_{}_{n}_", std::process::id(), now_ns())
}

/// The iceoryx2 configuration of a run: the defaults under `prefix`, with iceoryx2's files
/// under [`ROOT_PATH`].
fn config_for(prefix: &str) -> Result<Config> {
    let mut config = Config::default();
    config.global.prefix =
        FileName::new(prefix.as_bytes()).map_err(ipc(format!("prefix `{prefix}`")))?;
    let root = Path::new(ROOT_PATH.as_bytes()).map_err(ipc(format!("path `{ROOT_PATH}`")))?;
    config.global.set_root_path(&root);
    Ok(config)
}

/// Where iceoryx2 keeps its files (node details, services' static configs, port and service
/// tags): in shared memory beside its segments, not its default `/tmp/iceoryx2/`. iceoryx2
/// writes each of them with an `fsync`, 95 in a run of three processes; where `/tmp` is a disk
/// (as on Debian and Ubuntu) each is a journal commit, with the run's own files in it. On
/// tmpfs an `fsync` is free: the calm helix's whole `rig run` took 0.84× as long (start-up
/// 0.036 s against 0.044). The files live as long as the run's segments, which is all they
/// are for.
pub const ROOT_PATH: &str = "/dev/shm/quadrig-iceoryx2/";

/// Creates a node whose services live under `prefix`.
pub fn node(prefix: &str, name: &str) -> Result<Node<ipc::Service>> {
    let config = config_for(prefix)?;
    let node_name = NodeName::new(name).map_err(ipc(format!("node name `{name}`")))?;
    NodeBuilder::new()
        .name(&node_name)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(ipc("creating node"))
}

/// Removes the iceoryx2 resources of nodes under this node's prefix whose process died
/// (a killed child leaves them behind); returns how many dead nodes were cleaned up. The
/// supervisor calls it after reaping its children, so that nothing stale stays in `/dev/shm`.
pub fn remove_dead_nodes(node: &Node<ipc::Service>) -> Result<usize> {
    let mut dead = Vec::new();
    Node::<ipc::Service>::list(node.config(), |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .map_err(ipc("listing nodes"))?;
    let n = dead.len();
    for view in dead {
        view.try_remove_stale_resources()
            .map_err(ipc("removing a dead node's resources"))?;
    }
    Ok(n)
}

/// What [`release_prefix`] found under a run's prefix and removed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Released {
    /// Dead nodes (of killed processes) whose resources were removed.
    pub dead_nodes: usize,
    /// Nodes still alive (or not inspectable): while there are any, the prefix is kept.
    pub alive_nodes: usize,
    /// The prefix's node counter segment was removed.
    pub counter_removed: bool,
}

/// Gives a finished run's prefix back: removes what its dead nodes left (as
/// [`remove_dead_nodes`]) and, once no node of the prefix is alive, the one segment iceoryx2
/// keeps per prefix for ever (the counter it draws node ids from,
/// `<prefix>…_node.<version>.global_mgmt` in `/dev/shm`), which would otherwise stay behind
/// after every run, a clean one included, since every run has its own prefix. Only this
/// prefix's resources are touched, through iceoryx2's own removal; runs under other prefixes
/// are not disturbed.
pub fn release_prefix(prefix: &str) -> Result<Released> {
    let config = config_for(prefix)?;
    let (mut dead, mut alive_nodes) = (Vec::new(), 0);
    Node::<ipc::Service>::list(&config, |state| {
        match state {
            NodeState::Dead(view) => dead.push(view),
            _ => alive_nodes += 1,
        }
        CallbackProgression::Continue
    })
    .map_err(ipc("listing nodes"))?;
    let dead_nodes = dead.len();
    for view in dead {
        view.try_remove_stale_resources()
            .map_err(ipc("removing a dead node's resources"))?;
    }
    let counter_removed = if alive_nodes == 0 {
        // The removal is iceoryx2's own (exposed, undocumented, in its `testing` module: 0.10
        // has no other way to give a prefix back; the version is pinned in Cargo.toml).
        // SAFETY: its contract is that no process uses the prefix any more: every node under
        // it is gone (listed above), and a run's prefix is never reused; a node created under
        // it afterwards would only make a fresh counter.
        unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&config) }
            .map_err(ipc("removing the prefix's node counter"))?
    } else {
        false
    };
    Ok(Released {
        dead_nodes,
        alive_nodes,
        counter_removed,
    })
}

/// The prefixes of runs whose supervisor is gone: every `qr<pid>_…` prefix (as
/// [`unique_prefix`] makes them) with a node counter segment in `/dev/shm` and no process
/// `pid`. (Only the names are read here; [`release_prefix`] removes what each left.)
pub fn orphaned_prefixes() -> Vec<String> {
    let Ok(dir) = std::fs::read_dir("/dev/shm") else {
        return Vec::new();
    };
    let mut out: Vec<String> = dir
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter_map(|name| {
            // `<prefix><40 hex digits of the segment's type>_node.<version>.global_mgmt`
            let head = name.strip_suffix(".global_mgmt")?;
            let (head, _) = head.rsplit_once("_node.")?;
            let prefix = head.get(..head.len().checked_sub(40)?)?;
            let pid: i32 = prefix.strip_prefix("qr")?.split('_').next()?.parse().ok()?;
            // SAFETY: kill with signal 0 only checks whether the process exists.
            let gone = unsafe { libc::kill(pid, 0) } != 0
                && std::io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH);
            gone.then(|| prefix.to_owned())
        })
        .collect();
    out.sort();
    out.dedup();
    out
}

fn service_name(name: &str) -> Result<ServiceName> {
    ServiceName::new(name).map_err(ipc(format!("service name `{name}`")))
}

/// Handles that keep a run's services alive while they are held.
pub type ServiceHandles = Vec<Box<dyn std::any::Any>>;

/// Creates every service of a run (supervisor only). Lockstep runs disable overflow so that no
/// sample is ever lost (a full queue makes the publisher wait); realtime runs overwrite the
/// oldest sample so that a slow reader never stalls a loop, and the recorder counts the gaps.
pub fn create_services(node: &Node<ipc::Service>, mode: Mode) -> Result<ServiceHandles> {
    let overflow = mode == Mode::Realtime;
    let mut keep: ServiceHandles = Vec::new();
    macro_rules! pubsub {
        ($name:expr, $t:ty) => {
            pubsub!($name, $t, 8, RECORDER_BUFFER)
        };
        ($name:expr, $t:ty, $subscribers:expr, $buffer:expr) => {{
            let s = node
                .service_builder(&service_name($name)?)
                .publish_subscribe::<$t>()
                .max_publishers(4)
                .max_subscribers($subscribers)
                .subscriber_max_buffer_size($buffer)
                .history_size(0)
                .enable_safe_overflow(overflow)
                .create()
                .map_err(|e| {
                    let taken = e == PublishSubscribeCreateError::AlreadyExists;
                    created(node, &format!("service {}", $name), taken, e)
                })?;
            keep.push(Box::new(s));
        }};
    }
    pubsub!(names::STATE, VehicleState);
    pubsub!(names::ESTIMATE, VehicleState);
    pubsub!(names::SETPOINT, AttitudeSetpoint);
    pubsub!(names::MOTOR, MotorCommand);
    pubsub!(names::STATUS, ProcessStatus);
    pubsub!(names::CONTROL, RunControl);
    // Read by the supervisor only.
    pubsub!(names::TIMING, TimingBatch, 2, TIMING_BUFFER);
    for name in [
        names::WAKE_INNER_STATE,
        names::WAKE_OUTER_STATE,
        names::WAKE_INNER_SETPOINT,
        names::WAKE_PLANT_COMMAND,
        names::WAKE_ESTIMATOR,
    ] {
        let s = node
            .service_builder(&service_name(name)?)
            .event()
            .max_notifiers(4)
            .max_listeners(4)
            .create()
            .map_err(|e| {
                let taken = e == EventCreateError::AlreadyExists;
                created(node, &format!("event {name}"), taken, e)
            })?;
        keep.push(Box::new(s));
    }
    Ok(keep)
}

/// The error of creating a run's service or event: one that already exists belongs to another
/// run under the same prefix, which is what the message says.
fn created(
    node: &Node<ipc::Service>,
    what: &str,
    taken: bool,
    e: impl std::fmt::Debug,
) -> RigError {
    let what = if taken {
        format!(
            "creating {what}: another run is using the iceoryx2 prefix `{}` (give this one \
             another `--iox-prefix`, or none for a unique one)",
            node.config().global.prefix
        )
    } else {
        format!("creating {what}")
    };
    ipc(what)(e)
}

/// Payload types that travel over the rig's services.
pub trait Payload: std::fmt::Debug + Copy + ZeroCopySend + 'static {}
impl<T: std::fmt::Debug + Copy + ZeroCopySend + 'static> Payload for T {}

/// A publisher, optionally with the event that wakes its lockstep reader.
#[derive(Debug)]
pub struct Outbox<T: Payload> {
    publisher: Publisher<ipc::Service, T, ()>,
    wake: Option<Wake>,
    topic: &'static str,
}

impl<T: Payload> Outbox<T> {
    /// Opens the topic `topic` and, if given, the event `wake`. Lockstep publishers wait for a
    /// full reader instead of dropping (`block_when_full`).
    pub fn open(
        node: &Node<ipc::Service>,
        topic: &'static str,
        wake: Option<&'static str>,
        block_when_full: bool,
    ) -> Result<Self> {
        let service = node
            .service_builder(&service_name(topic)?)
            .publish_subscribe::<T>()
            .open()
            .map_err(ipc(format!("opening {topic}")))?;
        let strategy = if block_when_full {
            BackpressureStrategy::RetryUntilDelivered
        } else {
            BackpressureStrategy::DiscardData
        };
        let publisher = service
            .publisher_builder()
            .backpressure_strategy(strategy)
            .create()
            .map_err(ipc(format!("publisher on {topic}")))?;
        let wake = match wake {
            Some(name) => Some(open_notifier(node, name)?),
            None => None,
        };
        Ok(Self {
            publisher,
            wake,
            topic,
        })
    }

    /// Connects to every subscriber now, so that the first publish does not pay for it (call
    /// once all processes are up, i.e. after START).
    pub fn connect(&self) -> Result<()> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.publisher
            .update_connections()
            .map_err(ipc(format!("connecting the publisher on {}", self.topic)))
    }

    /// Publishes `msg` (written straight into shared memory) without waking anyone.
    pub fn publish(&self, msg: T) -> Result<()> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(ipc_lazy(|| format!("loan on {}", self.topic)))?;
        sample
            .write_payload(msg)
            .send()
            .map_err(ipc_lazy(|| format!("send on {}", self.topic)))?;
        Ok(())
    }

    /// Wakes the lockstep reader of this topic.
    pub fn wake(&self) -> Result<()> {
        match &self.wake {
            Some(w) => w.notify(),
            None => Ok(()),
        }
    }
}

/// A notifier on one of the rig's wake-up events: through this process's wake board where it
/// has one ([`crate::wake`]), else through iceoryx2's event.
#[derive(Debug)]
pub struct Wake {
    via: WakeVia,
    name: &'static str,
}

#[derive(Debug)]
enum WakeVia {
    Board(&'static WakeBoard, SlotId),
    Event(Box<Notifier<ipc::Service>>),
}

impl Wake {
    /// Wakes the listeners of this event.
    pub fn notify(&self) -> Result<()> {
        match &self.via {
            WakeVia::Board(b, slot) => b.notify(*slot),
            WakeVia::Event(n) => {
                n.notify()
                    .map_err(ipc_lazy(|| format!("notify on {}", self.name)))?;
                Ok(())
            }
        }
    }
}

/// This process's board and the slot of `name` on it, if it has one that carries the event.
fn board_slot(name: &str) -> Option<(&'static WakeBoard, SlotId)> {
    Some((crate::wake::board()?, WakeBoard::slot_of(name)?))
}

/// Opens a notifier on an event service.
pub fn open_notifier(node: &Node<ipc::Service>, name: &'static str) -> Result<Wake> {
    if let Some((b, slot)) = board_slot(name) {
        return Ok(Wake {
            via: WakeVia::Board(b, slot),
            name,
        });
    }
    let notifier = node
        .service_builder(&service_name(name)?)
        .event()
        .open()
        .map_err(ipc(format!("opening event {name}")))?
        .notifier_builder()
        .create()
        .map_err(ipc(format!("notifier on {name}")))?;
    Ok(Wake {
        via: WakeVia::Event(Box::new(notifier)),
        name,
    })
}

/// What wakes an inbox in lockstep: its slot on this process's wake board (with the counter it
/// has seen), or iceoryx2's event.
#[derive(Debug)]
enum Listen {
    Board(&'static WakeBoard, SlotId, AtomicU32),
    Event(Box<Listener<ipc::Service>>),
}

/// A subscriber, optionally with the event that wakes it in lockstep mode.
#[derive(Debug)]
pub struct Inbox<T: Payload> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    wake: Option<Listen>,
    topic: &'static str,
}

impl<T: Payload> Inbox<T> {
    /// Opens the topic `topic` with queue depth `buffer` and, if given, the event `wake`.
    pub fn open(
        node: &Node<ipc::Service>,
        topic: &'static str,
        wake: Option<&'static str>,
        buffer: usize,
    ) -> Result<Self> {
        let service = node
            .service_builder(&service_name(topic)?)
            .publish_subscribe::<T>()
            .open()
            .map_err(ipc(format!("opening {topic}")))?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(ipc(format!("subscriber on {topic}")))?;
        let wake = match wake {
            Some(name) => Some(match board_slot(name) {
                Some((b, slot)) => Listen::Board(b, slot, AtomicU32::new(b.seen_now(slot))),
                None => Listen::Event(Box::new(
                    node.service_builder(&service_name(name)?)
                        .event()
                        .open()
                        .map_err(ipc(format!("opening event {name}")))?
                        .listener_builder()
                        .create()
                        .map_err(ipc(format!("listener on {name}")))?,
                )),
            }),
            None => None,
        };
        Ok(Self {
            subscriber,
            wake,
            topic,
        })
    }

    /// Connects to every publisher now (maps their data segments), so that the first receive
    /// does not pay for it: measured 1.7 ms for the inner loop's first state otherwise. Call
    /// once all processes are up, i.e. after START.
    pub fn connect(&self) -> Result<()> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.subscriber
            .update_connections()
            .map_err(ipc(format!("connecting the subscriber on {}", self.topic)))
    }

    /// Takes every queued sample, oldest first, calling `f(sample, receive_ns)`.
    pub fn drain(&self, mut f: impl FnMut(&T, u64)) -> Result<usize> {
        let mut n = 0;
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(ipc_lazy(|| format!("receive on {}", self.topic)))?
        {
            f(&sample, now_ns());
            n += 1;
        }
        Ok(n)
    }

    /// Blocks until the wake event fires or `timeout` passes; drains the event's notifications.
    /// Returns at once for an inbox without an event.
    pub fn wait(&self, timeout: Duration) -> Result<()> {
        match &self.wake {
            Some(Listen::Board(b, slot, seen)) => b.wait(*slot, seen, timeout),
            Some(Listen::Event(l)) => {
                l.timed_wait(|_| {}, timeout)
                    .map_err(ipc_lazy(|| format!("wait for {}", self.topic)))?;
                Ok(())
            }
            None => Ok(()),
        }
    }
}

/// Slice of a lockstep wait between checks of the supervisor's stop command.
pub const WAIT_SLICE: Duration = Duration::from_millis(20);

/// Lockstep: waits on `inbox` until `take` (which drains it) yields a value, checking `stop`
/// between slices; fails with [`RigError::Timeout`] naming `peer` and `what` after
/// `timeout_ms`. `what` is formatted only then: the plant waits at every inner-loop step, and
/// formatting it eagerly cost as much CPU as the plant's dynamics (profiled).
pub fn wait_for<T: Payload, R>(
    inbox: &Inbox<T>,
    timeout_ms: u64,
    peer: &str,
    what: std::fmt::Arguments<'_>,
    mut stop: impl FnMut() -> Result<bool>,
    mut take: impl FnMut(&Inbox<T>) -> Result<Option<R>>,
) -> Result<R> {
    let deadline = now_ns() + timeout_ms * 1_000_000;
    loop {
        if let Some(r) = take(inbox)? {
            return Ok(r);
        }
        if stop()? {
            return Err(RigError::Stopped);
        }
        let now = now_ns();
        if now >= deadline {
            return Err(RigError::Timeout {
                peer: peer.to_owned(),
                what: what.to_string(),
                timeout_ms,
            });
        }
        inbox.wait(WAIT_SLICE.min(Duration::from_nanos(deadline - now)))?;
    }
}

/// How many answer timeouts the plant waits for the inner loop (see [`next_due_state`]).
pub const PLANT_WAIT_FACTOR: u64 = 2;
/// How many answer timeouts a loop waits for the plant (see [`next_due_state`]).
pub const LOOP_WAIT_FACTOR: u64 = 3;

/// Lockstep: waits for the next plant state a loop running every `ratio` plant steps must
/// answer (the first with `seq >= next_due` on its grid, or the last of the run, marked
/// END_OF_RUN) and returns it with its receive time. Fails with [`RigError::Timeout`] naming
/// the plant.
///
/// Lockstep waits form a chain (a loop waits for the plant, the plant for the inner loop, the
/// inner loop for the outer loop), and the innermost wait must expire first so that the
/// process that hangs is the one named: the inner loop waits `answer_timeout_ms` for the outer
/// loop, the plant [`PLANT_WAIT_FACTOR`] times that for the inner loop, and a loop
/// [`LOOP_WAIT_FACTOR`] times that for the plant.
///
/// `observe` sees every state from `next_due` up to the due one, in order (the states the
/// loop is not due on included). In lockstep the plant publishes nothing past a state a
/// loop is due on before that loop answered it, so a wait ends at its due state.
pub fn next_due_state(
    states: &Inbox<VehicleState>,
    ratio: u64,
    next_due: u64,
    answer_timeout_ms: u64,
    stop: impl FnMut() -> Result<bool>,
    mut observe: impl FnMut(&VehicleState),
) -> Result<(VehicleState, u64)> {
    wait_for(
        states,
        LOOP_WAIT_FACTOR * answer_timeout_ms,
        "plant",
        format_args!("the next state"),
        stop,
        |inbox| {
            let mut due = None;
            inbox.drain(|st, t| {
                let end = st.flags & state_flags::END_OF_RUN != 0;
                if st.stamp.seq >= next_due && due.is_none() {
                    observe(st);
                    if st.stamp.seq.is_multiple_of(ratio) || end {
                        due = Some((*st, t));
                    }
                }
            })?;
            Ok(due)
        },
    )
}

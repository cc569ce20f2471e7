//! The run in Foxglove: every recorded row, every cycle's timing and the run's events as
//! `run.mcap`, and with `--live` the same channels served over Foxglove's WebSocket protocol.
//!
//! Messages are typed by the Foxglove SDK (`foxglove` crate): Foxglove's well-known schemas
//! (`FrameTransform`, `SceneUpdate`, `PoseInFrame`, `Log`) and our own rows, protobuf through
//! its `Encode` derive. Each message is encoded once and written to `run.mcap` by
//! [`crate::mcap_file`], not through the SDK's sinks: their fan-out (its channel's sink lookup,
//! a lock and a map per message) cost 0.67 µs of the 1.8 µs a message took, more than a third
//! of the recording, whose rows are most of the supervisor's work. With `--live`, the same
//! message also goes to the SDK's channel of the live server (which encodes it for its
//! clients), whose queue per client is lossy: a client that stalls loses its oldest messages
//! and never blocks the recorder. The server runs on the SDK's own tokio threads inside the
//! supervisor, which is pinned off the rig's cores before the server starts (the threads
//! inherit the pinning).
//!
//! Log time: lockstep runs log at simulated time (nanoseconds from the run's start), so a
//! lockstep file says what happened in the simulation, not when the machine got to it;
//! realtime runs log at each message's `CLOCK_MONOTONIC` stamp mapped to wall-clock time by
//! one offset, `CLOCK_REALTIME − CLOCK_MONOTONIC`, read once at the start between two
//! monotonic reads (so the file stays monotonic if the wall clock is stepped during the run).
//! Timing records log at the cycle's scheduled time (realtime) or its simulated time
//! (lockstep): both strictly increase per process.
//!
//! Channels: one message per `trajectory.csv` row on `/state`, `/reference`, `/error`,
//! `/attitude_setpoint`, `/motors`, `/wind`, `/tf` (world → `base_link`) and
//! `/reference/pose`, and where the loops fly on a sensed state (`[sensing]`, the estimator)
//! what they were given on `/sensed/pose`; the quad's model (`/scene/vehicle`) and the reference path
//! (`/scene/reference`) once per second of log time, so a client that joins late or seeks
//! sees them; one message per cycle on `/timing/<process>`; deadline misses, failsafes,
//! fallbacks and the run's outcome on `/log`; the scenario as MCAP metadata.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{Context as _, Result, anyhow};
use foxglove::WebSocketServerHandle;
use foxglove::messages::{
    Color, CubePrimitive, CylinderPrimitive, FrameTransform, LinePrimitive, Log, Point3, Pose,
    PoseInFrame, Quaternion, SceneEntity, SceneUpdate, Timestamp, Vector3, line_primitive, log,
};
use foxglove::websocket::{Capability, ServerListener};
use foxglove::{Channel, Context, Encode, WebSocketServer};

use crate::mcap_file::McapFile;

use rig::config::{Mode, ReferenceConfig};
use rig::exec::now_ns;
use rig::msg::{
    AttitudeSetpoint, CycleRecord, NO_TIME, ProcessKind, TimingBatch, VehicleState, cycle_flags,
    state_flags,
};
use rig::reference::ReferencePoint;
use rig::vehicle::Vehicle;
use strum::VariantArray as _;

/// Log time between two publications of the static scene (model, path) \[ns\].
const SCENE_EVERY_NS: u64 = 1_000_000_000;
/// Target uncompressed size of one `run.mcap` chunk \[bytes\]: 256 KiB (about a quarter of
/// a second of the recording), not the 1 MiB of Foxglove's writers: a chunk is
/// written once full, so a run cut short (a full disk, a killed supervisor) loses at most the
/// last 256 KiB. With 1 MiB, a run directory on a 1 MiB tmpfs kept no readable message.
const MCAP_CHUNK_BYTES: usize = 256 * 1024;
/// Points of the reference path's line strip, at most.
const PATH_POINTS: usize = 2000;
/// Messages a live client may have queued before its oldest data messages are dropped.
const LIVE_BACKLOG: usize = 4096;
/// Log time between two broadcasts of the run's clock to live clients \[ns\] (the viewer's
/// clock is the run's: simulated time in lockstep).
const LIVE_CLOCK_EVERY_NS: u64 = 10_000_000;
/// Frame of the vehicle's body.
const BODY_FRAME: &str = "base_link";
/// The world frame (ENU, z up).
const WORLD_FRAME: &str = "world";

/// Our own message types; their names are the schema names Foxglove shows
/// (`<name lower-cased>.<name>`).
mod schema {
    use foxglove::Encode;
    use foxglove::bytes::BufMut;
    use foxglove::prost_types::{DescriptorProto, FileDescriptorProto, field_descriptor_proto};

    /// A vector with named axes, as Foxglove plots address it (`/wind.force_n.x`).
    #[derive(Debug, Clone, Copy)]
    pub struct Vec3 {
        pub x: f64,
        pub y: f64,
        pub z: f64,
    }

    impl From<[f64; 3]> for Vec3 {
        fn from([x, y, z]: [f64; 3]) -> Self {
            Self { x, y, z }
        }
    }

    /// Roll, pitch, yaw \[rad\].
    #[derive(Debug, Clone, Copy)]
    pub struct Rpy {
        pub roll: f64,
        pub pitch: f64,
        pub yaw: f64,
    }

    /// What Foxglove's derive makes of [`Vec3`] and [`Rpy`] (same names, same fields), for
    /// their schema. Their encoding is written by hand ([`three_doubles!`]): the derive encodes
    /// a nested message into a buffer of its own, allocated and grown for each field of each
    /// message, which cost a fifth of a PD–PD run's recording (callgrind).
    pub(super) mod derived {
        use foxglove::Encode;

        #[derive(Debug, Clone, Copy, Encode)]
        pub struct Vec3 {
            pub x: f64,
            pub y: f64,
            pub z: f64,
        }

        #[derive(Debug, Clone, Copy, Encode)]
        pub struct Rpy {
            pub roll: f64,
            pub pitch: f64,
            pub yaw: f64,
        }
    }

    /// A nested message of three doubles, fields 1 to 3, as protobuf writes it: each field
    /// a tag (`number << 3 | 1`, fixed 64-bit) and its little-endian bytes, 27 bytes in all.
    /// The schema is the derived twin's, and a test holds the bytes equal to its encoding.
    macro_rules! three_doubles {
        ($t:ident: $a:ident, $b:ident, $c:ident) => {
            impl foxglove::protobuf::ProtobufField for $t {
                fn field_type() -> field_descriptor_proto::Type {
                    <derived::$t as foxglove::protobuf::ProtobufField>::field_type()
                }
                fn wire_type() -> u32 {
                    <derived::$t as foxglove::protobuf::ProtobufField>::wire_type()
                }
                fn write(&self, buf: &mut impl BufMut) {
                    buf.put_u8(27);
                    for (number, v) in [(1u8, self.$a), (2, self.$b), (3, self.$c)] {
                        buf.put_u8(number << 3 | 1);
                        buf.put_f64_le(v);
                    }
                }
                /// The fields' length without the length prefix, as the derive counts it.
                fn encoded_len(&self) -> usize {
                    27
                }
                fn type_name() -> Option<String> {
                    <derived::$t as foxglove::protobuf::ProtobufField>::type_name()
                }
                fn message_descriptor() -> Option<DescriptorProto> {
                    <derived::$t as foxglove::protobuf::ProtobufField>::message_descriptor()
                }
                fn file_descriptor() -> Option<FileDescriptorProto> {
                    <derived::$t as foxglove::protobuf::ProtobufField>::file_descriptor()
                }
                fn file_descriptors() -> Vec<FileDescriptorProto> {
                    <derived::$t as foxglove::protobuf::ProtobufField>::file_descriptors()
                }
            }
        };
    }
    three_doubles!(Vec3: x, y, z);
    three_doubles!(Rpy: roll, pitch, yaw);

    /// `/state`: the vehicle's true state of one row.
    #[derive(Debug, Encode)]
    pub struct VehicleState {
        pub t_s: f64,
        pub state_seq: u64,
        pub position_m: Vec3,
        pub velocity_m_s: Vec3,
        pub attitude_wxyz: [f64; 4],
        pub attitude_rad: Rpy,
        pub body_rates_rad_s: Vec3,
    }

    /// `/reference`: the reference of one row.
    #[derive(Debug, Encode)]
    pub struct Reference {
        pub t_s: f64,
        pub position_m: Vec3,
        pub velocity_m_s: Vec3,
    }

    /// `/error`: position minus reference of one row \[m\].
    #[derive(Debug, Encode)]
    pub struct TrackingError {
        pub t_s: f64,
        pub x: f64,
        pub y: f64,
        pub z: f64,
        pub norm: f64,
    }

    /// `/attitude_setpoint`: the setpoint in force at one row (NaN before the first).
    #[derive(Debug, Encode)]
    pub struct AttitudeSetpoint {
        pub t_s: f64,
        pub thrust_n: f64,
        pub attitude_wxyz: [f64; 4],
        pub attitude_rad: Rpy,
        /// Sequence number of the state it was computed from (-1: none yet).
        pub source_seq: i64,
    }

    /// `/motors`: the command applied over one row's step and the rotor speeds at its start.
    #[derive(Debug, Encode)]
    pub struct Motors {
        pub t_s: f64,
        pub command_rad_s: [f64; 4],
        pub rotor_speed_rad_s: [f64; 4],
    }

    /// `/wind`: the air's force on the vehicle (wind and drag) of one row \[N\].
    #[derive(Debug, Encode)]
    pub struct Wind {
        pub t_s: f64,
        pub force_n: Vec3,
    }

    /// `/timing/<process>`: one cycle. Times in µs; NaN where the cycle had no such input.
    #[derive(Debug, Encode)]
    pub struct CycleTiming {
        pub cycle: u64,
        pub sim_time_s: f64,
        pub compute_us: f64,
        pub late_us: f64,
        pub input_age_us: f64,
        pub hop_us: f64,
        pub setpoint_hop_us: f64,
        pub e2e_us: f64,
        pub deadline_miss: bool,
        pub late_start: bool,
        pub overrun: bool,
        pub skipped: bool,
        pub failsafe: bool,
        pub fallback: bool,
        pub non_finite: bool,
    }
}

/// One row of the recording, as `trajectory.csv` has it.
#[derive(Debug, Clone, Copy)]
pub struct Row<'a> {
    /// Simulated time \[s\].
    pub t_s: f64,
    /// The reference at `t_s`.
    pub reference: &'a ReferencePoint,
    /// The plant's state.
    pub state: &'a VehicleState,
    /// Its roll, pitch, yaw \[rad\].
    pub rpy: (f64, f64, f64),
    /// The rotor command applied over the step.
    pub command_rad_s: &'a [f64; 4],
    /// The setpoint in force, with its roll, pitch, yaw.
    pub setpoint: Option<(&'a AttitudeSetpoint, (f64, f64, f64))>,
}

/// How log times are made.
#[derive(Debug, Clone, Copy)]
enum LogClock {
    /// Simulated time.
    Sim,
    /// `CLOCK_MONOTONIC` plus this offset: wall-clock time \[ns\].
    Wall { offset_ns: i128 },
}

impl LogClock {
    fn for_mode(mode: Mode) -> Self {
        match mode {
            Mode::Lockstep => Self::Sim,
            Mode::Realtime => {
                let before = now_ns();
                let wall = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_nanos() as i128);
                let after = now_ns();
                let mono = (i128::from(before) + i128::from(after)) / 2;
                Self::Wall {
                    offset_ns: wall - mono,
                }
            }
        }
    }

    /// Log time of something at simulated time `sim_ns` and monotonic time `mono_ns`.
    fn at(self, sim_ns: u64, mono_ns: u64) -> u64 {
        match self {
            Self::Sim => sim_ns,
            Self::Wall { offset_ns } => u64::try_from(i128::from(mono_ns) + offset_ns).unwrap_or(0),
        }
    }
}

/// Counts of the live server's clients.
#[derive(Debug, Default)]
struct ClientCounter {
    connected: AtomicU64,
    disconnected: AtomicU64,
}

impl ServerListener for ClientCounter {
    fn on_client_connect(&self) {
        self.connected.fetch_add(1, Ordering::Relaxed);
    }

    fn on_client_disconnect(&self) {
        self.disconnected.fetch_add(1, Ordering::Relaxed);
    }
}

/// The live server of a run.
struct Live {
    /// Accepts on the run's address (dropped after `server` has stopped).
    _front: crate::legacy_ws::Front,
    server: WebSocketServerHandle,
    clients: Arc<ClientCounter>,
    address: std::net::SocketAddr,
    next_clock_ns: u64,
}

/// What the live server saw, for the summary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct LiveStats {
    /// Clients that connected.
    pub clients_connected: u64,
    /// Clients whose connection closed during the run. A client that stops reading is cut off
    /// by the server once its queue of control messages is full, but counted here only when
    /// its connection closes.
    pub clients_disconnected: u64,
}

/// One process's timing channel and what its last cycle was in.
struct ProcessTiming {
    channel: Topic<schema::CycleTiming>,
    name: &'static str,
    next_seq: Option<u64>,
    failsafe_since: Option<u64>,
    fallback_since: Option<u64>,
}

/// One channel of the recording: its topic, its id in `run.mcap` from its first message on,
/// and where the run is served live, its channel on the live server.
struct Topic<T: Encode> {
    topic: String,
    id: Option<u16>,
    sequence: u32,
    live: Option<Channel<T>>,
}

impl<T: Encode> Topic<T> {
    /// The channel `topic`, served live on `ctx` if there is one.
    fn new(topic: &str, ctx: Option<&Arc<Context>>) -> Self {
        Self {
            topic: topic.to_owned(),
            id: None,
            sequence: 0,
            live: ctx.map(|c| c.channel_builder(topic).build()),
        }
    }
}

/// `run.mcap` as it is written: its writer, the buffer each message is encoded into, and the
/// first write that failed (from which on no message is written, so that the file stays
/// readable up to its last whole chunk; closing still tries to finish it).
struct McapOut {
    writer: Option<McapFile<BufWriter<File>>>,
    buf: Vec<u8>,
    failed: Option<String>,
}

impl McapOut {
    /// Writes `msg` on `topic` at log time `t` (its publish time too), and serves it live.
    fn put<T: Encode>(&mut self, topic: &mut Topic<T>, msg: &T, t: u64) {
        if let Some(live) = &topic.live {
            live.log_with_time(msg, t);
        }
        if self.failed.is_some() {
            return;
        }
        let Some(w) = &mut self.writer else {
            return;
        };
        if let Err(e) = Self::write(w, &mut self.buf, topic, msg, t) {
            self.failed = Some(format!("writing run.mcap ({}): {e:#}", topic.topic));
        }
    }

    fn write<T: Encode>(
        w: &mut McapFile<BufWriter<File>>,
        buf: &mut Vec<u8>,
        topic: &mut Topic<T>,
        msg: &T,
        t: u64,
    ) -> Result<()> {
        let id = match topic.id {
            Some(id) => id,
            None => {
                let schema = match T::get_schema() {
                    Some(s) => w.add_schema(&s.name, &s.encoding, &s.data)?,
                    None => 0,
                };
                let encoding = T::get_message_encoding();
                *topic
                    .id
                    .insert(w.add_channel(schema, &topic.topic, &encoding)?)
            }
        };
        buf.clear();
        msg.encode(buf)
            .map_err(|e| anyhow!("encoding a message: {e}"))?;
        topic.sequence += 1;
        w.write(id, topic.sequence, t, t, buf)?;
        Ok(())
    }
}

/// The Foxglove channels and sinks of one run.
pub struct FlightRecord {
    /// The live server's channels, where the run is served live.
    _ctx: Option<Arc<Context>>,
    mcap: McapOut,
    live: Option<Live>,
    clock: LogClock,
    state: Topic<schema::VehicleState>,
    reference: Topic<schema::Reference>,
    error: Topic<schema::TrackingError>,
    setpoint: Topic<schema::AttitudeSetpoint>,
    motors: Topic<schema::Motors>,
    wind: Topic<schema::Wind>,
    tf: Topic<FrameTransform>,
    reference_pose: Topic<PoseInFrame>,
    sensed_pose: Topic<PoseInFrame>,
    /// The last `/tf`, `/reference/pose` and `/sensed/pose` messages, reused row after row.
    tf_msg: FrameTransform,
    reference_pose_msg: PoseInFrame,
    sensed_pose_msg: PoseInFrame,
    scene_vehicle: Topic<SceneUpdate>,
    scene_reference: Topic<SceneUpdate>,
    log: Topic<Log>,
    timing: Vec<(ProcessKind, ProcessTiming)>,
    vehicle_scene: SceneUpdate,
    reference_scene: SceneUpdate,
    next_scene_ns: u64,
    last_log_ns: u64,
    last_event_ns: u64,
    /// Timing batches lost between received ones (realtime overflow), from sequence gaps.
    pub timing_batches_lost: u64,
    /// Cycle records received, per process name.
    pub timing_records: BTreeMap<&'static str, u64>,
    /// What the live server saw, once closed.
    pub live_stats: Option<LiveStats>,
}

impl std::fmt::Debug for FlightRecord {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FlightRecord")
            .field("live", &self.live.as_ref().map(|l| l.address))
            .field("timing_records", &self.timing_records)
            .finish_non_exhaustive()
    }
}

/// What a run's recording is made from.
#[derive(Debug, Clone, Copy)]
pub struct Setup<'a> {
    /// Where `run.mcap` goes.
    pub path: &'a Path,
    /// The run's timing mode.
    pub mode: Mode,
    /// The scenario's name.
    pub name: &'a str,
    /// The resolved scenario text, as `config.toml` has it.
    pub config_text: &'a str,
    /// Simulated duration \[s\].
    pub duration_s: f64,
    /// The reference.
    pub reference: &'a ReferenceConfig,
    /// The vehicle the controllers are told about (its size draws the model).
    pub vehicle: &'a Vehicle,
    /// Serve the run live on this address.
    pub live: Option<std::net::SocketAddr>,
}

impl<'a> Setup<'a> {
    /// The recording of scenario `s` (resolved text `config_text`) run in `mode` into `path`.
    pub fn of<O, I>(
        s: &'a rig::config::Scenario<O, I>,
        config_text: &'a str,
        path: &'a Path,
        mode: Mode,
        live: Option<std::net::SocketAddr>,
    ) -> Self {
        Self {
            path,
            mode,
            name: &s.run.name,
            config_text,
            duration_s: s.run.duration_s,
            reference: &s.reference,
            vehicle: &s.vehicle,
            live,
        }
    }
}

impl FlightRecord {
    /// Creates `run.mcap`, writes the scenario's metadata and, if asked, starts the live server
    /// (a port in use is an error here, before any process starts).
    pub fn create(setup: &Setup<'_>) -> Result<Self> {
        let ctx = setup.live.map(|_| Context::new());
        let live = match (setup.live, &ctx) {
            (Some(addr), Some(ctx)) => Some(start_live(ctx, addr)?),
            _ => None,
        };
        // Replaced if there, as `trajectory.csv` is (a run directory may be run again).
        let file = File::create(setup.path)
            .with_context(|| format!("creating {}", setup.path.display()))?;
        let library = concat!("quadrig ", env!("CARGO_PKG_VERSION"));
        let mut mcap = McapFile::new(BufWriter::new(file), library, MCAP_CHUNK_BYTES)
            .with_context(|| format!("starting {}", setup.path.display()))?;
        let metadata = BTreeMap::from([
            ("name".to_owned(), setup.name.to_owned()),
            ("mode".to_owned(), setup.mode.name().to_owned()),
            ("config".to_owned(), setup.config_text.to_owned()),
            (
                "log_time".to_owned(),
                match setup.mode {
                    Mode::Lockstep => "simulated time".to_owned(),
                    Mode::Realtime => "CLOCK_MONOTONIC mapped to wall-clock time".to_owned(),
                },
            ),
        ]);
        mcap.metadata("scenario", &metadata)
            .context("writing the scenario to run.mcap")?;
        fn ch<T: Encode>(topic: &str, ctx: &Option<Arc<Context>>) -> Topic<T> {
            Topic::new(topic, ctx.as_ref())
        }
        let timing = ProcessKind::VARIANTS
            .iter()
            .map(|&kind| {
                let name = kind.name();
                let channel = ch(&format!("/timing/{name}"), &ctx);
                let t = ProcessTiming {
                    channel,
                    name,
                    next_seq: None,
                    failsafe_since: None,
                    fallback_since: None,
                };
                (kind, t)
            })
            .collect();
        Ok(Self {
            state: ch("/state", &ctx),
            reference: ch("/reference", &ctx),
            error: ch("/error", &ctx),
            setpoint: ch("/attitude_setpoint", &ctx),
            motors: ch("/motors", &ctx),
            wind: ch("/wind", &ctx),
            tf: ch("/tf", &ctx),
            reference_pose: ch("/reference/pose", &ctx),
            sensed_pose: ch("/sensed/pose", &ctx),
            tf_msg: FrameTransform {
                parent_frame_id: WORLD_FRAME.into(),
                child_frame_id: BODY_FRAME.into(),
                ..FrameTransform::default()
            },
            reference_pose_msg: PoseInFrame {
                frame_id: WORLD_FRAME.into(),
                ..PoseInFrame::default()
            },
            sensed_pose_msg: PoseInFrame {
                frame_id: WORLD_FRAME.into(),
                ..PoseInFrame::default()
            },
            scene_vehicle: ch("/scene/vehicle", &ctx),
            scene_reference: ch("/scene/reference", &ctx),
            log: ch("/log", &ctx),
            timing,
            vehicle_scene: vehicle_scene(setup.vehicle),
            reference_scene: reference_scene(setup.reference, setup.duration_s),
            next_scene_ns: 0,
            last_log_ns: 0,
            last_event_ns: 0,
            timing_batches_lost: 0,
            timing_records: BTreeMap::new(),
            live_stats: None,
            clock: LogClock::for_mode(setup.mode),
            mcap: McapOut {
                writer: Some(mcap),
                buf: Vec::with_capacity(1024),
                failed: None,
            },
            live,
            _ctx: ctx,
        })
    }

    /// The live server's address, if one runs.
    pub fn live_address(&self) -> Option<std::net::SocketAddr> {
        self.live.as_ref().map(|l| l.address)
    }

    /// One recorded row on every per-row channel.
    pub fn on_row(&mut self, row: &Row<'_>) {
        let st = row.state;
        let t = self.clock.at(st.sim_time_ns, st.stamp.publish_ns);
        self.last_log_ns = self.last_log_ns.max(t);
        if let Some(live) = &mut self.live
            && t >= live.next_clock_ns
        {
            live.server.broadcast_time(t);
            live.next_clock_ns = t + LIVE_CLOCK_EVERY_NS;
        }
        if t >= self.next_scene_ns {
            let stamp = Some(timestamp(t));
            for e in &mut self.vehicle_scene.entities {
                e.timestamp = stamp;
            }
            for e in &mut self.reference_scene.entities {
                e.timestamp = stamp;
            }
            self.mcap
                .put(&mut self.scene_vehicle, &self.vehicle_scene, t);
            self.mcap
                .put(&mut self.scene_reference, &self.reference_scene, t);
            self.next_scene_ns = t + SCENE_EVERY_NS;
        }
        let t_s = row.t_s;
        let rpy = |(roll, pitch, yaw): (f64, f64, f64)| schema::Rpy { roll, pitch, yaw };
        self.mcap.put(
            &mut self.state,
            &schema::VehicleState {
                t_s,
                state_seq: st.stamp.seq,
                position_m: st.position_m.into(),
                velocity_m_s: st.velocity_m_s.into(),
                attitude_wxyz: st.attitude_wxyz,
                attitude_rad: rpy(row.rpy),
                body_rates_rad_s: st.body_rates_rad_s.into(),
            },
            t,
        );
        let r = row.reference;
        self.mcap.put(
            &mut self.reference,
            &schema::Reference {
                t_s,
                position_m: r.position_m.into(),
                velocity_m_s: r.velocity_m_s.into(),
            },
            t,
        );
        let e = [0, 1, 2].map(|i| st.position_m[i] - r.position_m[i]);
        self.mcap.put(
            &mut self.error,
            &schema::TrackingError {
                t_s,
                x: e[0],
                y: e[1],
                z: e[2],
                norm: e.iter().map(|v| v * v).sum::<f64>().sqrt(),
            },
            t,
        );
        let nan = f64::NAN;
        let sp = match row.setpoint {
            Some((sp, angles)) => schema::AttitudeSetpoint {
                t_s,
                thrust_n: sp.thrust_n,
                attitude_wxyz: sp.attitude_wxyz,
                attitude_rad: rpy(angles),
                source_seq: sp.stamp.source_seq as i64,
            },
            None => schema::AttitudeSetpoint {
                t_s,
                thrust_n: nan,
                attitude_wxyz: [nan; 4],
                attitude_rad: rpy((nan, nan, nan)),
                source_seq: -1,
            },
        };
        self.mcap.put(&mut self.setpoint, &sp, t);
        self.mcap.put(
            &mut self.motors,
            &schema::Motors {
                t_s,
                command_rad_s: *row.command_rad_s,
                rotor_speed_rad_s: st.rotor_speed_rad_s,
            },
            t,
        );
        self.mcap.put(
            &mut self.wind,
            &schema::Wind {
                t_s,
                force_n: st.wind_force_n.into(),
            },
            t,
        );
        let [w, x, y, z] = st.attitude_wxyz;
        // Updated in place: the frame names are set once, not allocated per row.
        let tf = &mut self.tf_msg;
        tf.timestamp = Some(timestamp(t));
        tf.translation = Some(vector(st.position_m));
        tf.rotation = Some(Quaternion { x, y, z, w });
        self.mcap.put(&mut self.tf, tf, t);
        let pose = &mut self.reference_pose_msg;
        pose.timestamp = Some(timestamp(t));
        pose.pose = Some(Pose {
            position: Some(vector(r.position_m)),
            orientation: Some(yaw_quaternion(r.yaw_rad)),
        });
        self.mcap.put(&mut self.reference_pose, pose, t);
        if st.flags & state_flags::SENSED != 0 {
            let s = &st.sensed;
            let [w, x, y, z] = s.attitude_wxyz;
            let pose = &mut self.sensed_pose_msg;
            pose.timestamp = Some(timestamp(t));
            pose.pose = Some(Pose {
                position: Some(vector(s.position_m)),
                orientation: Some(Quaternion { x, y, z, w }),
            });
            self.mcap.put(&mut self.sensed_pose, pose, t);
        }
    }

    /// One batch of cycle records: each on its process's timing channel, and the misses,
    /// failsafes and fallbacks among them on `/log`.
    pub fn on_timing(&mut self, batch: &TimingBatch) {
        let Some(kind) = ProcessKind::from_code(batch.process) else {
            return;
        };
        let clock = self.clock;
        let Some((_, pt)) = self.timing.iter_mut().find(|(k, _)| *k == kind) else {
            return;
        };
        // A restarted process counts its batches from 0 again.
        match pt.next_seq {
            Some(next) if batch.seq > next => self.timing_batches_lost += batch.seq - next,
            _ => {}
        }
        pt.next_seq = Some(batch.seq + 1);
        *self.timing_records.entry(pt.name).or_default() += u64::from(batch.len);
        let mut events = Vec::new();
        for r in batch.records() {
            let t = clock.at(r.sim_time_ns, r.scheduled_ns);
            self.mcap.put(&mut pt.channel, &timing_msg(r), t);
            let has = |bit: u32| r.flags & bit != 0;
            if has(cycle_flags::LATE_START | cycle_flags::OVERRUN | cycle_flags::SKIPPED) {
                let what = miss_name(r.flags);
                events.push((
                    t,
                    log::Level::Warning,
                    format!(
                        "{}: deadline miss ({what}) in cycle {}: started {:.1} µs late, computed {:.1} µs",
                        pt.name,
                        r.cycle,
                        r.late_ns as f64 * 1e-3,
                        r.compute_ns as f64 * 1e-3
                    ),
                ));
            }
            for (on, since, what) in [
                (
                    has(cycle_flags::FAILSAFE),
                    &mut pt.failsafe_since,
                    "failsafe",
                ),
                (
                    has(cycle_flags::FALLBACK),
                    &mut pt.fallback_since,
                    "fallback",
                ),
            ] {
                match (on, *since) {
                    (true, None) => {
                        *since = Some(r.cycle);
                        events.push((
                            t,
                            log::Level::Warning,
                            format!("{}: {what} from cycle {}", pt.name, r.cycle),
                        ));
                    }
                    (false, Some(from)) => {
                        *since = None;
                        events.push((
                            t,
                            log::Level::Info,
                            format!(
                                "{}: {what} over after {} cycles (cycle {})",
                                pt.name,
                                r.cycle.saturating_sub(from),
                                r.cycle
                            ),
                        ));
                    }
                    _ => {}
                }
            }
            if has(cycle_flags::NON_FINITE) {
                events.push((
                    t,
                    log::Level::Error,
                    format!("{}: non-finite value in cycle {}", pt.name, r.cycle),
                ));
            }
        }
        let name = pt.name;
        for (t, level, message) in events {
            self.log_at(t, level, name, message);
        }
    }

    /// A message on `/log` at the newest log time so far.
    pub fn event(&mut self, error: bool, who: &str, message: String) {
        let level = if error {
            log::Level::Error
        } else {
            log::Level::Info
        };
        self.log_at(self.last_log_ns, level, who, message);
    }

    /// `/log` carries the event's time in its `timestamp`; its log time is when the recorder
    /// logged it, at least the previous one's (batches of different processes arrive out of
    /// time order).
    fn log_at(&mut self, t: u64, level: log::Level, who: &str, message: String) {
        self.last_log_ns = self.last_log_ns.max(t);
        self.last_event_ns = self.last_event_ns.max(t);
        let logged = self.last_event_ns;
        self.mcap.put(
            &mut self.log,
            &Log {
                timestamp: Some(timestamp(t)),
                level: level as i32,
                message,
                name: who.to_owned(),
                file: String::new(),
                line: 0,
            },
            logged,
        );
    }

    /// The first write of `run.mcap` that failed, if one did (nothing is written after it).
    pub fn failed(&self) -> Option<&str> {
        self.mcap.failed.as_deref()
    }

    /// Ends the current chunk and flushes the file (a crash of the supervisor loses little).
    pub fn flush(&mut self) -> Result<()> {
        let out = &mut self.mcap;
        if let Some(why) = &out.failed {
            return Err(anyhow!("{why}"));
        }
        match &mut out.writer {
            Some(w) => {
                let r = w.flush().context("flushing run.mcap");
                if let Err(e) = &r {
                    out.failed = Some(format!("{e:#}"));
                }
                r
            }
            None => Ok(()),
        }
    }

    /// Closes the file (its summary and index written) and stops the live server, keeping
    /// what it saw in [`FlightRecord::live_stats`]. Later calls do nothing.
    pub fn close(&mut self) -> Result<()> {
        if let Some(l) = self.live.take() {
            self.live_stats = Some(LiveStats {
                clients_connected: l.clients.connected.load(Ordering::Relaxed),
                clients_disconnected: l.clients.disconnected.load(Ordering::Relaxed),
            });
            // Stops accepting and closes the clients; the handle returned only waits for it.
            drop(l.server.stop());
        }
        let Some(mut w) = self.mcap.writer.take() else {
            return Ok(());
        };
        let finished = w.finish().context("closing run.mcap");
        match &self.mcap.failed {
            Some(why) => Err(anyhow!("{why}")),
            None => finished,
        }
    }
}

impl Drop for FlightRecord {
    /// A run that ends on an error still leaves a finished, indexed file.
    fn drop(&mut self) {
        if let Err(e) = self.close() {
            eprintln!("rig: {e:#}");
        }
    }
}

/// The live server: the SDK's on a free loopback port, behind the front door on `addr` that
/// also serves the legacy subprotocol ([`crate::legacy_ws`]).
fn start_live(ctx: &Arc<Context>, addr: std::net::SocketAddr) -> Result<Live> {
    let clients = Arc::new(ClientCounter::default());
    let loopback = std::net::Ipv4Addr::LOCALHOST;
    let server = WebSocketServer::new()
        .name("quadrig")
        .bind(loopback.to_string(), 0)
        .message_backlog_size(LIVE_BACKLOG)
        .capabilities([Capability::Time])
        .listener(clients.clone())
        .context(ctx)
        .start_blocking()
        .map_err(|e| anyhow!("--live: cannot start the Foxglove server: {e}"))?;
    let backend = std::net::SocketAddr::new(loopback.into(), server.port());
    let front = crate::legacy_ws::Front::start(addr, backend)
        .map_err(|e| anyhow!("--live: cannot serve Foxglove on {addr}: {e}"))?;
    Ok(Live {
        address: front.address(),
        _front: front,
        server,
        clients,
        next_clock_ns: 0,
    })
}

fn timestamp(ns: u64) -> Timestamp {
    Timestamp::new(
        u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX),
        (ns % 1_000_000_000) as u32,
    )
}

fn vector([x, y, z]: [f64; 3]) -> Vector3 {
    Vector3 { x, y, z }
}

fn yaw_quaternion(yaw: f64) -> Quaternion {
    let (s, c) = (0.5 * yaw).sin_cos();
    Quaternion {
        x: 0.0,
        y: 0.0,
        z: s,
        w: c,
    }
}

fn us(ns: u64) -> f64 {
    if ns == NO_TIME {
        f64::NAN
    } else {
        ns as f64 * 1e-3
    }
}

fn timing_msg(r: &CycleRecord) -> schema::CycleTiming {
    let has = |bit: u32| r.flags & bit != 0;
    let skipped = has(cycle_flags::SKIPPED);
    schema::CycleTiming {
        cycle: r.cycle,
        sim_time_s: r.sim_time_ns as f64 * 1e-9,
        compute_us: if skipped { f64::NAN } else { us(r.compute_ns) },
        late_us: if skipped { f64::NAN } else { us(r.late_ns) },
        input_age_us: us(r.input_age_ns),
        hop_us: us(r.hop_ns),
        setpoint_hop_us: us(r.hop_secondary_ns),
        e2e_us: us(r.e2e_ns),
        deadline_miss: has(cycle_flags::LATE_START | cycle_flags::OVERRUN | cycle_flags::SKIPPED),
        late_start: has(cycle_flags::LATE_START),
        overrun: has(cycle_flags::OVERRUN),
        skipped,
        failsafe: has(cycle_flags::FAILSAFE),
        fallback: has(cycle_flags::FALLBACK),
        non_finite: has(cycle_flags::NON_FINITE),
    }
}

fn miss_name(flags: u32) -> &'static str {
    let has = |bit: u32| flags & bit != 0;
    match (
        has(cycle_flags::SKIPPED),
        has(cycle_flags::LATE_START),
        has(cycle_flags::OVERRUN),
    ) {
        (true, _, _) => "skipped",
        (_, true, true) => "late start and overrun",
        (_, true, false) => "late start",
        _ => "overrun",
    }
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Option<Color> {
    Some(Color { r, g, b, a })
}

fn pose(position: [f64; 3], yaw: f64) -> Option<Pose> {
    Some(Pose {
        position: Some(vector(position)),
        orientation: Some(yaw_quaternion(yaw)),
    })
}

/// The quad in its body frame (FLU, X configuration): two arms, a body, four rotor discs and
/// a red nose on +x, sized by the arm length.
fn vehicle_scene(v: &Vehicle) -> SceneUpdate {
    let l = v.arm_length_m;
    let arm_width = 0.08 * l;
    let arms = [1.0f64, -1.0].map(|s| CubePrimitive {
        pose: pose([0.0; 3], s * std::f64::consts::FRAC_PI_4),
        size: Some(vector([2.0 * l, arm_width, arm_width])),
        color: color(0.2, 0.2, 0.25, 1.0),
    });
    let body = CubePrimitive {
        pose: pose([0.0; 3], 0.0),
        size: Some(vector([0.5 * l, 0.35 * l, 0.15 * l])),
        color: color(0.3, 0.3, 0.35, 1.0),
    };
    let nose = CubePrimitive {
        pose: pose([0.3 * l, 0.0, 0.0], 0.0),
        size: Some(vector([0.1 * l, 0.1 * l, 0.1 * l])),
        color: color(0.9, 0.1, 0.1, 1.0),
    };
    let a = l * std::f64::consts::FRAC_1_SQRT_2;
    let rotors = [(a, a), (-a, -a), (a, -a), (-a, a)].map(|(x, y)| CylinderPrimitive {
        pose: pose([x, y, 0.06 * l], 0.0),
        size: Some(vector([0.9 * l, 0.9 * l, 0.02 * l])),
        bottom_scale: 1.0,
        top_scale: 1.0,
        color: color(0.2, 0.6, 0.9, 0.5),
    });
    let mut cubes = arms.to_vec();
    cubes.extend([body, nose]);
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![SceneEntity {
            frame_id: BODY_FRAME.into(),
            id: "quad".into(),
            frame_locked: true,
            cubes,
            cylinders: rotors.to_vec(),
            ..SceneEntity::default()
        }],
    }
}

/// The reference path over the run as a line strip in the world frame.
fn reference_scene(reference: &ReferenceConfig, duration_s: f64) -> SceneUpdate {
    let n = PATH_POINTS
        .min((duration_s * 20.0).ceil() as usize + 1)
        .max(2);
    let points = (0..n)
        .map(|i| {
            let p = reference
                .at(duration_s * i as f64 / (n - 1) as f64)
                .position_m;
            Point3 {
                x: p[0],
                y: p[1],
                z: p[2],
            }
        })
        .collect();
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![SceneEntity {
            frame_id: WORLD_FRAME.into(),
            id: "reference".into(),
            lines: vec![LinePrimitive {
                r#type: line_primitive::Type::LineStrip as i32,
                pose: pose([0.0; 3], 0.0),
                thickness: 2.0,
                scale_invariant: true,
                points,
                color: color(0.1, 0.8, 0.3, 1.0),
                ..LinePrimitive::default()
            }],
            ..SceneEntity::default()
        }],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A row of the nested types encoded by hand ([`schema`]) and its twin of the derive's.
    mod by_hand {
        #[derive(foxglove::Encode)]
        pub struct Row {
            pub t: f64,
            pub v: super::schema::Vec3,
            pub a: [f64; 2],
            pub r: super::schema::Rpy,
        }
    }
    mod by_derive {
        #[derive(foxglove::Encode)]
        pub struct Row {
            pub t: f64,
            pub v: super::schema::derived::Vec3,
            pub a: [f64; 2],
            pub r: super::schema::derived::Rpy,
        }
    }

    proptest! {
        #[test]
        fn nested_messages_encoded_by_hand_are_the_derives_bytes_and_schema(
            t in any::<f64>(), v in any::<[f64; 3]>(), a in any::<[f64; 2]>(), r in any::<[f64; 3]>(),
        ) {
            let [x, y, z] = v;
            let [roll, pitch, yaw] = r;
            let hand = by_hand::Row {
                t, a, v: schema::Vec3 { x, y, z }, r: schema::Rpy { roll, pitch, yaw },
            };
            let derived = by_derive::Row {
                t, a,
                v: schema::derived::Vec3 { x, y, z },
                r: schema::derived::Rpy { roll, pitch, yaw },
            };
            let (mut h, mut d) = (Vec::new(), Vec::new());
            hand.encode(&mut h).expect("a Vec grows");
            derived.encode(&mut d).expect("a Vec grows");
            prop_assert_eq!(h, d);
            prop_assert_eq!(Encode::encoded_len(&hand), Encode::encoded_len(&derived));
            let (hs, ds) = (by_hand::Row::get_schema(), by_derive::Row::get_schema());
            prop_assert_eq!(hs.map(|s| (s.name, s.data)), ds.map(|s| (s.name, s.data)));
        }
    }

    #[test]
    fn realtime_log_times_follow_the_monotonic_clock_in_wall_time() {
        let clock = LogClock::for_mode(Mode::Realtime);
        let mono = now_ns();
        let wall = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        let t = clock.at(0, mono);
        assert!(t.abs_diff(wall) < 50_000_000, "{t} vs {wall}");
        assert_eq!(clock.at(0, mono + 1000) - t, 1000);
        assert_eq!(LogClock::for_mode(Mode::Lockstep).at(42, mono), 42);
    }

    #[test]
    fn a_missing_time_is_not_a_number_and_flags_name_the_miss() {
        assert!(us(NO_TIME).is_nan());
        assert_eq!(us(1500), 1.5);
        assert_eq!(
            miss_name(cycle_flags::LATE_START | cycle_flags::OVERRUN),
            "late start and overrun"
        );
        assert_eq!(miss_name(cycle_flags::SKIPPED), "skipped");
        let m = timing_msg(&CycleRecord {
            flags: cycle_flags::SKIPPED,
            ..CycleRecord::default()
        });
        assert!(m.deadline_miss && m.skipped && m.compute_us.is_nan());
    }
}

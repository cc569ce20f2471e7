//! The two vehicle-side links: [`OffboardLink`] (mode `offboard`: the rig as a PX4-like
//! vehicle that an offboard client such as MAVSDK flies) and [`GcsLink`] (telemetry for a
//! ground station in every mode). Both send the same [`crate::telemetry`] messages; the
//! offboard link also answers commands through [`crate::vehicle::Vehicle`].

use std::time::Duration;

use mavlink::dialects::common::{COMMAND_ACK_DATA, MavAutopilot, MavMessage, MavResult, MavState};
use rig::exec::now_ns;
use rig::msg::VehicleState;
use rig::stats::NsHistogram;

use crate::config::{BridgeConfig, LinkName, Transport};
use crate::error::Result;
use crate::link::LinkStats;
use crate::telemetry::{TelemetryStream, VehicleStatus, heartbeat};
use crate::transport::MavConn;
use crate::vehicle::{Output, ThrustMap, Vehicle};

/// Latency of the bridge's MAVLink output.
#[derive(Debug, Default)]
pub struct OutLatency {
    /// Plant state published → the MAVLink datagram carrying it handed to the OS \[ns\].
    pub state_to_send: NsHistogram,
    /// Plant state received by the bridge → sent \[ns\] (the bridge's own processing).
    pub receive_to_send: NsHistogram,
}

impl OutLatency {
    /// As JSON: counts and p50 / p99 / max in µs.
    pub fn to_json(&self) -> serde_json::Value {
        let p = |h: &NsHistogram| {
            let s = h.percentiles();
            let us = |ns: u64| ns as f64 / 1000.0;
            serde_json::json!({"count": s.count, "p50": us(s.p50_ns), "p99": us(s.p99_ns), "max": us(s.max_ns)})
        };
        serde_json::json!({
            "state_to_send_us": p(&self.state_to_send),
            "receive_to_send_us": p(&self.receive_to_send),
        })
    }
}

/// The rig as a vehicle on the offboard link.
#[derive(Debug)]
pub struct OffboardLink {
    conn: MavConn,
    /// The state machine.
    pub vehicle: Vehicle,
    stream: TelemetryStream,
    heartbeat_period_ns: u64,
    last_heartbeat_ns: Option<u64>,
    /// Latency of the telemetry sent on this link.
    pub latency: OutLatency,
}

impl OffboardLink {
    /// Opens the configured offboard link with the vehicle's thrust range.
    pub fn open(cfg: &BridgeConfig, map: ThrustMap) -> Result<Self> {
        Self::with_transport(cfg, &cfg.offboard_transport(), map)
    }

    /// As [`OffboardLink::open`] on an explicit transport (tests bind port 0).
    pub fn with_transport(
        cfg: &BridgeConfig,
        transport: &Transport,
        map: ThrustMap,
    ) -> Result<Self> {
        let o = &cfg.offboard;
        let conn = MavConn::open(
            "offboard",
            transport,
            o.vehicle_system_id,
            o.vehicle_component_id,
        )?
        .with_signing(cfg.signing_for(LinkName::Offboard));
        Ok(Self {
            conn,
            vehicle: {
                let v = Vehicle::new(
                    o.vehicle_system_id,
                    o.vehicle_component_id,
                    map,
                    o.setpoint_timeout_ms * 1_000_000,
                );
                if o.client_arming {
                    v
                } else {
                    v.locked_in_offboard()
                }
            },
            stream: TelemetryStream::new(
                f64::from(o.telemetry_rate_hz),
                o.heartbeat_rate_hz,
                cfg.origin.clone(),
            ),
            heartbeat_period_ns: (1e9 / o.heartbeat_rate_hz) as u64,
            last_heartbeat_ns: None,
            latency: OutLatency::default(),
        })
    }

    /// Local address of the UDP socket.
    pub fn local_addr(&self) -> Option<std::net::SocketAddr> {
        self.conn.local_addr()
    }

    /// Link counters.
    pub fn stats(&self) -> &LinkStats {
        &self.conn.stats
    }

    /// Handles everything received so far (answers commands), waiting at most `timeout` for
    /// the first message. Returns how many messages were handled.
    pub fn poll(&mut self, timeout: Duration) -> usize {
        let mut n = 0;
        let mut wait = timeout;
        while let Some(r) = self.conn.recv(wait) {
            wait = Duration::ZERO;
            n += 1;
            if let Some(reply) = self.vehicle.handle(&r, now_ns(), &mut self.conn.stats) {
                self.conn.send(&reply);
            }
        }
        n
    }

    /// Before the run: sends a HEARTBEAT (at the heartbeat rate, by the wall clock) and handles
    /// what arrives for up to `slice`. True once the client has been heard.
    pub fn wait_for_client(&mut self, slice: Duration) -> bool {
        let now = now_ns();
        if self
            .last_heartbeat_ns
            .is_none_or(|t| now.saturating_sub(t) >= self.heartbeat_period_ns)
        {
            self.conn.send(&heartbeat(&self.vehicle.status()));
            self.last_heartbeat_ns = Some(now);
        }
        self.poll(slice);
        self.conn.stats.frames_rx > 0
    }

    /// Advances the state machine and sends the telemetry due at `state` (received by the
    /// bridge at `received_ns`); returns what to publish to the inner loop.
    pub fn cycle(&mut self, state: &VehicleState, received_ns: u64, load_permille: u16) -> Output {
        let out = self.vehicle.update(now_ns());
        let status = self.vehicle.status();
        let msgs = self
            .stream
            .due(state, &status, load_permille, &self.conn.stats);
        send_all(&mut self.conn, &msgs, state, received_ns, &mut self.latency);
        out
    }
}

fn send_all(
    conn: &mut MavConn,
    msgs: &[MavMessage],
    state: &VehicleState,
    received_ns: u64,
    latency: &mut OutLatency,
) {
    for m in msgs {
        if conn.send(m) {
            let sent = now_ns();
            latency
                .state_to_send
                .record(sent.saturating_sub(state.stamp.publish_ns));
            latency
                .receive_to_send
                .record(sent.saturating_sub(received_ns));
        }
    }
}

/// Ground-station telemetry: the rig's truth as a vehicle, at `[bridge.telemetry] rate_hz`.
/// Incoming messages are read and counted; commands are answered MAV_RESULT_UNSUPPORTED (this
/// link only watches).
#[derive(Debug)]
pub struct GcsLink {
    conn: MavConn,
    stream: TelemetryStream,
    /// Latency of the telemetry sent on this link.
    pub latency: OutLatency,
    /// Commands answered UNSUPPORTED.
    pub commands_refused: u64,
}

impl GcsLink {
    /// Opens the configured telemetry link if it is enabled.
    pub fn open(cfg: &BridgeConfig) -> Result<Option<Self>> {
        if !cfg.telemetry.enabled {
            return Ok(None);
        }
        Self::with_transport(cfg, &cfg.telemetry_transport()).map(Some)
    }

    /// As [`GcsLink::open`] on an explicit transport.
    pub fn with_transport(cfg: &BridgeConfig, transport: &Transport) -> Result<Self> {
        let t = &cfg.telemetry;
        Ok(Self {
            conn: MavConn::open("telemetry", transport, t.system_id, t.component_id)?
                .with_signing(cfg.signing_for(LinkName::Telemetry)),
            stream: TelemetryStream::new(f64::from(t.rate_hz), 1.0, cfg.origin.clone()),
            latency: OutLatency::default(),
            commands_refused: 0,
        })
    }

    /// Link counters.
    pub fn stats(&self) -> &LinkStats {
        &self.conn.stats
    }

    /// Sends what is due at `state` with `status` in the HEARTBEAT, and reads what arrived.
    pub fn update(&mut self, state: &VehicleState, received_ns: u64, status: &VehicleStatus) {
        while let Some(r) = self.conn.recv(Duration::ZERO) {
            let cmd = match &r.msg {
                MavMessage::COMMAND_LONG(c) => Some(c.command),
                MavMessage::COMMAND_INT(c) => Some(c.command),
                _ => None,
            };
            if let Some(command) = cmd {
                self.commands_refused += 1;
                self.conn.send(&MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                    command,
                    result: MavResult::MAV_RESULT_UNSUPPORTED,
                    progress: 0,
                    result_param2: 0,
                    target_system: r.header.system_id as u8,
                    target_component: r.header.component_id,
                }));
            }
        }
        let msgs = self.stream.due(state, status, 0, &self.conn.stats);
        send_all(&mut self.conn, &msgs, state, received_ns, &mut self.latency);
    }
}

/// The HEARTBEAT status of the rig's truth in `px4-sim` mode: a generic autopilot, armed as
/// PX4 reports itself in HIL_ACTUATOR_CONTROLS.
pub fn px4_sim_status(armed: bool) -> VehicleStatus {
    VehicleStatus {
        armed,
        custom_mode: 0,
        autopilot: MavAutopilot::MAV_AUTOPILOT_GENERIC,
        system_status: if armed {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        },
    }
}

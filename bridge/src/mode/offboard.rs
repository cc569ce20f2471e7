//! Mode `offboard` (realtime only): the bridge in the outer loop's place. A MAVLink offboard
//! client flies the rig through the vehicle state machine (`bridge::offboard::OffboardLink`);
//! a position target is flown by our outer-loop controller (the scenario's `[outer]`) run
//! here. A [`Stage`]: the executor in `rig` owns the cycle on the outer loop's grid.

use std::path::Path;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use nalgebra::{UnitQuaternion, Vector3};

use bridge::config::{BridgeConfig, LinkName};
use bridge::controller_id;
use bridge::offboard::{GcsLink, OffboardLink};
use bridge::vehicle::{Output, PositionTarget, ThrustMap};
use outer_loop::{
    OuterConfig, OuterController, OuterInput, OuterStatus, ReferenceSample, VehicleModel,
};
use rig::config::{Mode, Scenario};
use rig::exec::now_ns;
use rig::ipc::names;
use rig::msg::{AttitudeSetpoint, ProcessKind, SetpointStatus, Stamp};
use rig::process::{Process, ProcessArgs};
use rig::stage::{Counts, Cycle, Executor, LoopPorts, Schedule, Stage};
use rig::stats::{CycleStats, NsHistogram};

use crate::{BridgeScenario, gcs_json, write_json};

/// The bridge in the outer loop's place.
struct OffboardStage {
    link: OffboardLink,
    gcs: Option<GcsLink>,
    map: ThrustMap,
    /// Cycles in HOLD (nothing published: the inner loop's failsafe flies).
    hold_cycles: u64,
    /// Cycles that published the idle setpoint.
    idle_cycles: u64,
    /// Cycles that published the client's target.
    target_cycles: u64,
    /// Cycles that flew the client's position target with our outer-loop controller.
    position_cycles: u64,
    /// Of those, with a solver fallback or a non-finite value.
    position_fallbacks: u64,
    /// Our outer-loop controller, for position targets.
    outer: OuterController,
    /// Its design period \[s\].
    outer_dt_s: f64,
    preview: Vec<ReferenceSample>,
    /// Heading held while flying a position target without yaw \[rad\].
    held_yaw: Option<f64>,
    /// Age of the client's target when it was published \[ns\].
    target_age: NsHistogram,
}

impl Stage for OffboardStage {
    type Output = AttitudeSetpoint;

    fn variant(&self) -> u32 {
        controller_id::OFFBOARD
    }

    /// One cycle: link in, state machine, telemetry out; the setpoint to publish.
    fn step(&mut self, cycle: &Cycle, _stats: &mut CycleStats) -> Option<AttitudeSetpoint> {
        let (state, received_ns, started) = (&cycle.state, cycle.received_ns, cycle.started_ns);
        self.link.poll(Duration::ZERO);
        let out = self.link.cycle(state, received_ns, cycle.load_permille);
        if let Some(g) = &mut self.gcs {
            g.update(state, received_ns, &self.link.vehicle.status());
        }
        if !matches!(out, Output::Position(_)) {
            self.held_yaw = None;
        }
        let (attitude_wxyz, thrust_n, yaw_rate_rad_s, status) = match out {
            Output::Position(t) => {
                self.position_cycles += 1;
                self.target_age
                    .record(started.saturating_sub(t.received_ns));
                let (q, thrust, yaw_rate, ok) = self.fly_position(&cycle.state, &t, cycle.dt_s);
                self.position_fallbacks += u64::from(!ok);
                let status = if ok {
                    SetpointStatus::Position
                } else {
                    SetpointStatus::PositionFallback
                };
                (q, thrust, yaw_rate, status)
            }
            Output::Hold => {
                self.hold_cycles += 1;
                return None;
            }
            Output::Idle => {
                self.idle_cycles += 1;
                let q = bridge::frames::quat_from_wxyz(state.attitude_wxyz)
                    .unwrap_or_else(UnitQuaternion::identity);
                let (_, _, yaw) = q.euler_angles();
                let level = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
                (
                    bridge::frames::quat_to_wxyz(&level),
                    self.map.min_thrust_n,
                    0.0,
                    SetpointStatus::Idle,
                )
            }
            Output::Target(t) => {
                self.target_cycles += 1;
                self.target_age
                    .record(started.saturating_sub(t.received_ns));
                (
                    t.attitude_wxyz,
                    t.thrust_n,
                    t.yaw_rate_rad_s,
                    SetpointStatus::Ok,
                )
            }
        };
        let reference_speed_m_s = match out {
            Output::Position(t) => Vector3::from(t.velocity_m_s).norm(),
            _ => 0.0,
        };

        Some(AttitudeSetpoint {
            stamp: Stamp::UNSEALED,
            thrust_n,
            attitude_wxyz,
            yaw_rate_rad_s,
            reference_speed_m_s,
            controller: controller_id::OFFBOARD,
            status: status.code(),
            compute_ns: 0,
        })
    }

    /// No state yet: still answer the client.
    fn idle(&mut self) {
        self.link.poll(Duration::ZERO);
    }

    fn counts(&self) -> Counts {
        Counts {
            fallbacks: self.position_fallbacks,
            non_finite: self.link.stats().invalid_values,
        }
    }

    /// Writes `link-stats.json`.
    fn stop(&mut self, run_dir: &Path) -> std::io::Result<()> {
        let l = &self.link;
        let age = self.target_age.percentiles();
        let doc = serde_json::json!({
            "mode": "offboard",
            "offboard": {
                "link": l.stats(),
                "vehicle": l.vehicle.counters,
                "final_mode": l.vehicle.mode(),
                "final_armed": l.vehicle.armed(),
                "target_cycles": self.target_cycles,
                "position_cycles": self.position_cycles,
                "position_fallbacks": self.position_fallbacks,
                "outer_controller": self.outer.variant().name(),
                "idle_cycles": self.idle_cycles,
                "hold_cycles": self.hold_cycles,
                "target_age_us": {
                    "count": age.count,
                    "p50": age.p50_ns as f64 / 1000.0,
                    "p99": age.p99_ns as f64 / 1000.0,
                    "max": age.max_ns as f64 / 1000.0,
                },
                "latency": l.latency.to_json(),
                "errors": l.stats().errors(),
            },
            "telemetry": gcs_json(self.gcs.as_ref()),
        });
        write_json(run_dir, &doc)
    }
}

impl OffboardStage {
    /// Our outer-loop controller on the client's position target: the reference over the
    /// controller's preview is the target moving with its velocity feed-forward. Returns the
    /// attitude `[w,x,y,z]`, thrust \[N\], yaw rate \[rad/s\] and whether the step was clean.
    fn fly_position(
        &mut self,
        state: &rig::msg::VehicleState,
        t: &PositionTarget,
        dt_s: f64,
    ) -> ([f64; 4], f64, f64, bool) {
        let attitude = bridge::frames::quat_from_wxyz(state.attitude_wxyz)
            .unwrap_or_else(UnitQuaternion::identity);
        let yaw = match t.yaw_rad {
            Some(y) => y,
            None => *self.held_yaw.get_or_insert(attitude.euler_angles().2),
        };
        let (p, v) = (Vector3::from(t.position_m), Vector3::from(t.velocity_m_s));
        self.preview.clear();
        for i in 0..self.outer.preview_len().max(1) {
            self.preview.push(ReferenceSample {
                position_m: p + v * (i as f64 * self.outer_dt_s),
                velocity_m_s: v,
                acceleration_m_s2: Vector3::zeros(),
                yaw_rad: yaw,
                yaw_rate_rad_s: 0.0,
            });
        }
        let out = self.outer.step(
            &OuterInput {
                position_m: Vector3::from(state.position_m),
                velocity_m_s: Vector3::from(state.velocity_m_s),
                attitude,
                reference: &self.preview,
            },
            dt_s,
        );
        let q = out.target.attitude.quaternion();
        (
            [q.w, q.i, q.j, q.k],
            out.target.thrust_n,
            out.target.yaw_rate_rad_s,
            out.status == OuterStatus::Ok,
        )
    }
}

/// Mode `offboard`: checks, the link and the client, then the executor. Realtime only (an
/// offboard client cannot follow a lockstep clock).
pub fn run(args: ProcessArgs, scenario: &BridgeScenario, cfg: &BridgeConfig) -> Result<ExitCode> {
    if args.mode != Mode::Realtime {
        bail!(
            "bridge.mode = \"offboard\" runs in realtime only (an offboard client cannot follow the rig's lockstep clock): set run.mode = \"realtime\" or pass --mode realtime"
        );
    }
    // In the outer loop's place (offboard): its core and priority.
    rig::process::place("bridge", ProcessKind::Outer, scenario, args.mode)
        .context("placing the bridge")?;
    let v = &scenario.vehicle;
    let map = ThrustMap {
        min_thrust_n: v.min_thrust_n(),
        max_thrust_n: v.max_thrust_n(),
    };
    // Position targets are flown by our outer-loop controller (the scenario's `[outer]`),
    // run here on the outer loop's grid.
    let typed: Scenario<OuterConfig, toml::Value> = rig::config::load(&args.config)
        .with_context(|| format!("loading [outer] of {}", args.config.display()))?;
    let outer_dt_s = 1.0 / f64::from(scenario.rates.outer_hz);
    let outer = OuterController::new(&typed.outer, &VehicleModel::of(v), outer_dt_s)
        .context("building the outer controller for position targets")?;
    let link = OffboardLink::open(cfg, map).context("opening the offboard link")?;
    let gcs = GcsLink::open(cfg).context("opening the telemetry link")?;
    let proc = Process::connect(ProcessKind::Bridge, args).context("connecting to the rig")?;
    let ports = LoopPorts::outer(&proc, Mode::Realtime, names::STATE, false)?;
    let mut stage = OffboardStage {
        link,
        gcs,
        map,
        hold_cycles: 0,
        idle_cycles: 0,
        target_cycles: 0,
        position_cycles: 0,
        position_fallbacks: 0,
        outer,
        outer_dt_s,
        preview: Vec::new(),
        held_yaw: None,
        target_age: NsHistogram::new(),
    };
    eprintln!(
        "bridge: offboard: vehicle {}/{}; {}{}; waiting for the client (up to {} s)",
        cfg.offboard.vehicle_system_id,
        cfg.offboard.vehicle_component_id,
        BridgeConfig::describe("link", &cfg.offboard_transport()),
        if cfg.signing_for(LinkName::Offboard).is_some() {
            ", MAVLink 2 signed (unsigned and wrongly signed frames dropped)"
        } else {
            ""
        },
        cfg.offboard.connect_timeout_ms / 1000
    );
    let deadline = now_ns() + cfg.offboard.connect_timeout_ms * 1_000_000;
    while !stage.link.wait_for_client(Duration::from_millis(50)) {
        if proc.stop_requested()? {
            bail!("stopped while waiting for the offboard client");
        }
        if now_ns() > deadline {
            bail!(
                "no offboard client was heard on {:?} within {} ms",
                cfg.offboard_transport(),
                cfg.offboard.connect_timeout_ms
            );
        }
    }
    eprintln!("bridge: offboard: client heard");
    let schedule = Schedule::outer(scenario, Mode::Realtime, ProcessKind::Bridge);
    Ok(Executor::new(&proc, schedule).serve(&mut stage, &ports)?)
}

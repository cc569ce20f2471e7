//! The inner loop as a rig stage ([`rig::stage::Stage`]): wire messages in, the configured
//! attitude controller and allocation, a motor command out. The stale-setpoint failsafe and the
//! status code are here; the timing, the waits and the ports are the executor's in `rig`.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use rig::config::Scenario;
use rig::msg::{AttitudeSetpoint, CommandStatus, MotorCommand, NO_SEQ, Stamp};
use rig::stage::{Counts, Cycle, Stage};
use rig::stats::CycleStats;

use crate::allocation::Allocator;
use crate::config::InnerConfig;
use crate::{AttitudeModel, InnerController, InnerInput, InnerStatus};

/// Wire quaternion `[w, x, y, z]` to nalgebra (normalised; a zero quaternion stays NaN and is
/// caught by the controller's guard).
fn quat(wxyz: &[f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::new_unchecked(Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]).normalize())
}

/// The inner loop's controller, allocation and setpoint in force.
#[derive(Debug)]
pub struct InnerStage {
    ctrl: InnerController,
    alloc: Allocator,
    hover_thrust_n: f64,
    setpoint: Option<AttitudeSetpoint>,
    counts: Counts,
    /// Plant step \[ns\], to date a setpoint by the state it was computed from.
    plant_dt_ns: u64,
    /// A setpoint computed from a state older than this is stale \[ns of simulated time\].
    setpoint_timeout_ns: u64,
}

impl InnerStage {
    /// The stage of scenario `s`.
    pub fn new(s: &Scenario<toml::Value, InnerConfig>) -> crate::Result<Self> {
        let v = &s.vehicle;
        let dt_s = 1.0 / f64::from(s.rates.inner_hz);
        let ctrl = InnerController::new(&s.inner, &AttitudeModel::of(v), dt_s)?;
        let alloc = Allocator::new(
            &v.rotor_geometry(),
            v.min_rotor_speed_rad_s,
            v.max_rotor_speed_rad_s,
        )?
        .with_priority(s.inner.allocation.unwrap_or_default());
        Ok(Self {
            ctrl,
            alloc,
            hover_thrust_n: v.hover_thrust_n(),
            setpoint: None,
            counts: Counts::default(),
            plant_dt_ns: s.rates.plant_period_ns(),
            setpoint_timeout_ns: s.failsafe.setpoint_timeout_ms * 1_000_000,
        })
    }
}

impl Stage for InnerStage {
    type Output = MotorCommand;

    fn variant(&self) -> u32 {
        self.ctrl.variant().code()
    }

    /// Puts a received setpoint in force, unless it carries a NaN or infinite value: then it
    /// is rejected and counted (`non_finite`), and the one in force stays (the stale-setpoint
    /// failsafe takes over if no good one follows).
    fn take_setpoint(&mut self, sp: &AttitudeSetpoint, _received_ns: u64) {
        let finite = [sp.thrust_n, sp.yaw_rate_rad_s, sp.reference_speed_m_s]
            .iter()
            .chain(&sp.attitude_wxyz)
            .all(|v| v.is_finite());
        if finite {
            self.setpoint = Some(*sp);
        } else {
            self.counts.non_finite += 1;
        }
    }

    fn step(&mut self, cycle: &Cycle, stats: &mut CycleStats) -> Option<MotorCommand> {
        let state = &cycle.state;
        let attitude = quat(&state.attitude_wxyz);
        // Failsafe: before the first setpoint, or when the newest one was computed from a state
        // older than the timeout, hold a level attitude at hover thrust.
        let sp = self.setpoint.filter(|sp| {
            let source_ns = sp.stamp.source_seq.saturating_mul(self.plant_dt_ns);
            state.sim_time_ns.saturating_sub(source_ns) <= self.setpoint_timeout_ns
        });
        stats.failsafe_cycles += u64::from(sp.is_none());
        let (attitude_sp, thrust, yaw_rate, speed, sp_seq) = match &sp {
            Some(sp) => (
                quat(&sp.attitude_wxyz),
                sp.thrust_n,
                sp.yaw_rate_rad_s,
                sp.reference_speed_m_s,
                sp.stamp.seq,
            ),
            None => {
                let (_, _, yaw) = attitude.euler_angles();
                (
                    UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
                    self.hover_thrust_n,
                    0.0,
                    0.0,
                    NO_SEQ,
                )
            }
        };
        let out = self.ctrl.step(
            &InnerInput {
                attitude,
                body_rates_rad_s: Vector3::from(state.body_rates_rad_s),
                attitude_sp,
                thrust_sp_n: thrust,
                yaw_rate_sp_rad_s: yaw_rate,
                reference_speed_m_s: speed,
            },
            cycle.dt_s,
        );
        let status = match (out.status, sp.is_some()) {
            (InnerStatus::Ok, true) => CommandStatus::Ok,
            (InnerStatus::Ok, false) => CommandStatus::NoSetpoint,
            (InnerStatus::SolverFallback, _) => CommandStatus::SolverFallback,
            (InnerStatus::NonFinite, _) => CommandStatus::NonFinite,
        };
        self.counts.fallbacks += u64::from(out.status == InnerStatus::SolverFallback);
        self.counts.non_finite += u64::from(out.status == InnerStatus::NonFinite);
        let alloc = self.alloc.allocate(&out.wrench);
        let w = out.wrench;
        Some(MotorCommand {
            stamp: Stamp::UNSEALED,
            rotor_speed_rad_s: alloc.rotor_speed_rad_s,
            wrench: [w.thrust_n, w.torque_nm.x, w.torque_nm.y, w.torque_nm.z],
            setpoint_seq: sp_seq,
            setpoint_source_publish_ns: sp.map_or(0, |sp| sp.stamp.source_publish_ns),
            controller: self.variant(),
            status: status.code(),
            compute_ns: 0,
        })
    }

    fn counts(&self) -> Counts {
        self.counts
    }
}

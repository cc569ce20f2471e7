//! The outer loop as a rig stage ([`rig::stage::Stage`]): the plant state in, the scenario's
//! reference sampled over the controller's preview, the configured position controller, an
//! attitude setpoint out. The timing, the waits and the ports are the executor's in `rig`.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use rig::config::{ReferenceConfig, Scenario};
use rig::msg::{AttitudeSetpoint, SetpointStatus, Stamp, VehicleState};
use rig::stage::{Counts, Cycle, Stage};
use rig::stats::CycleStats;

use crate::{
    OuterConfig, OuterController, OuterInput, OuterStatus, ReferenceSample, StateSensing,
    StepStats, VehicleModel,
};

/// The outer loop's controller and reference.
#[derive(Debug)]
pub struct OuterStage {
    ctrl: OuterController,
    reference: ReferenceConfig,
    preview: Vec<ReferenceSample>,
    /// Design period \[s\]: the spacing of the preview samples.
    dt_s: f64,
    counts: Counts,
    /// The diagnostics of the last step.
    last: StepStats,
}

impl OuterStage {
    /// The stage of scenario `s`.
    pub fn new(s: &Scenario<OuterConfig, toml::Value>) -> crate::Result<Self> {
        let dt_s = 1.0 / f64::from(s.rates.outer_hz);
        let ctrl = OuterController::sensed(
            &s.outer,
            &VehicleModel::of(&s.vehicle),
            dt_s,
            StateSensing::of(s.sensing.as_ref()),
        )?;
        Ok(Self {
            ctrl,
            reference: s.reference.clone(),
            preview: Vec::new(),
            dt_s,
            counts: Counts::default(),
            last: StepStats::default(),
        })
    }

    /// Its controller: to choose how an MPC solves its QP (a bench's comparison).
    pub fn controller_mut(&mut self) -> &mut OuterController {
        &mut self.ctrl
    }

    /// The diagnostics of the last step (the QP's iterations and path, the PSO's fitness).
    pub fn last_step(&self) -> &StepStats {
        &self.last
    }
}

impl Stage for OuterStage {
    type Output = AttitudeSetpoint;

    fn variant(&self) -> u32 {
        self.ctrl.variant().code()
    }

    fn step(&mut self, cycle: &Cycle, _stats: &mut CycleStats) -> Option<AttitudeSetpoint> {
        let state = &cycle.state;
        let t0 = state.sim_time_ns as f64 * 1e-9;
        let n = self.ctrl.preview_len().max(1);
        self.preview.clear();
        for i in 0..n {
            let r = self.reference.at(t0 + i as f64 * self.dt_s);
            self.preview.push(ReferenceSample::from(&r));
        }
        let q = state.attitude_wxyz;
        let attitude =
            UnitQuaternion::new_unchecked(Quaternion::new(q[0], q[1], q[2], q[3]).normalize());
        let out = self.ctrl.step(
            &OuterInput {
                position_m: Vector3::from(state.position_m),
                velocity_m_s: Vector3::from(state.velocity_m_s),
                attitude,
                reference: &self.preview,
            },
            cycle.dt_s,
        );
        let status = match out.status {
            OuterStatus::Ok => SetpointStatus::Ok,
            OuterStatus::SolverFallback => SetpointStatus::SolverFallback,
            OuterStatus::NonFinite => SetpointStatus::NonFinite,
        };
        self.last = out.stats;
        self.counts.fallbacks += u64::from(out.status == OuterStatus::SolverFallback);
        self.counts.non_finite += u64::from(out.status == OuterStatus::NonFinite);
        let tq = out.target.attitude.quaternion();
        Some(AttitudeSetpoint {
            stamp: Stamp::UNSEALED,
            thrust_n: out.target.thrust_n,
            attitude_wxyz: [tq.w, tq.i, tq.j, tq.k],
            yaw_rate_rad_s: out.target.yaw_rate_rad_s,
            reference_speed_m_s: self.reference.at(t0).speed_m_s(),
            controller: self.variant(),
            status: status.code(),
            compute_ns: 0,
        })
    }

    fn observe(&mut self, state: &VehicleState) {
        self.ctrl.observe(
            &Vector3::from(state.position_m),
            &Vector3::from(state.velocity_m_s),
            state.sim_time_ns as f64 * 1e-9,
        );
    }

    fn counts(&self) -> Counts {
        self.counts
    }
}

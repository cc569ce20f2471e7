//! `OuterController`: the configured position law behind one `step`, with the NaN/Inf guard
//! and the counters every law shares.

use nalgebra::Vector3;

use crate::config::OuterConfig;
use crate::error::{Error, Result};
use crate::kinematics::{ThrustLimits, hover_target};
use crate::law::{LawContext, OuterVariant, PositionLaw};
use crate::types::{
    OuterInput, OuterOutput, OuterStatus, ReferenceSample, StateSensing, StepStats, VehicleModel,
};

/// The outer-loop position controller (PD, MPC, PSMC or geometric, chosen by config).
///
/// `step` never fails: numerical outcomes are reported in [`OuterOutput::status`].
#[derive(Debug)]
pub struct OuterController {
    variant: OuterVariant,
    model: VehicleModel,
    limits: ThrustLimits,
    dt_nominal_s: f64,
    law: Box<dyn PositionLaw>,
    fallback_count: u64,
    non_finite_count: u64,
}

fn finite_v(v: &Vector3<f64>) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl OuterController {
    /// Builds the controller. `dt_s` is the nominal outer-loop period (the spacing of the
    /// reference preview and of the MPC's prediction model), 1e-4 ..= 1 s.
    pub fn new(cfg: &OuterConfig, model: &VehicleModel, dt_s: f64) -> Result<Self> {
        Self::sensed(cfg, model, dt_s, StateSensing::EXACT)
    }

    /// Builds the controller for a state measured with white noise `noise` (what the
    /// scenario's `[sensing]` tells the loop); [`Self::new`] is exact state. The laws that
    /// filter their input (the MPC's disturbance observer) design their filter for it.
    pub fn sensed(
        cfg: &OuterConfig,
        model: &VehicleModel,
        dt_s: f64,
        noise: StateSensing,
    ) -> Result<Self> {
        cfg.validate().map_err(|e| e.under("outer"))?;
        // every variant commands at most the configured share of the rotors' thrust
        let model = &VehicleModel {
            max_thrust_n: cfg.max_thrust_n(model.max_thrust_n),
            ..*model
        };
        model.validate().map_err(Error::Model)?;
        if !(dt_s.is_finite() && (1e-4..=1.0).contains(&dt_s)) {
            return Err(Error::InvalidDt(dt_s));
        }
        let limits = ThrustLimits {
            min_thrust_n: model.min_thrust_n,
            max_thrust_n: model.max_thrust_n,
            tilt_limit_rad: cfg.tilt_limit_rad(),
        };
        let build = cfg.controller.select(cfg).map_err(Error::Config)?;
        let law = build(&LawContext {
            model,
            limits,
            dt_s,
            noise,
        });
        Ok(Self {
            variant: cfg.controller,
            model: *model,
            limits,
            dt_nominal_s: dt_s,
            law,
            fallback_count: 0,
            non_finite_count: 0,
        })
    }

    /// Number of reference samples `step` needs: 1 for PD and geometric, N_p + 1 for
    /// MPC/PSMC.
    pub fn preview_len(&self) -> usize {
        self.law.preview_len()
    }

    /// Which variant runs.
    pub fn variant(&self) -> OuterVariant {
        self.variant
    }

    /// Nominal period given at construction, s.
    pub fn dt_nominal_s(&self) -> f64 {
        self.dt_nominal_s
    }

    /// The MPC stage of the MPC and PSMC variants (`None` for the others), e.g. to set its
    /// iteration budget with [`crate::mpc::Mpc::set_max_iterations`].
    pub fn mpc_mut(&mut self) -> Option<&mut crate::mpc::Mpc> {
        self.law.mpc_mut()
    }

    /// The disturbance observer's estimate of the external acceleration, m/s², world frame
    /// (`None` for variants without an observer).
    pub fn disturbance_estimate(&self) -> Option<Vector3<f64>> {
        self.law.disturbance_estimate()
    }

    /// Steps that returned [`OuterStatus::SolverFallback`] so far.
    pub fn fallback_count(&self) -> u64 {
        self.fallback_count
    }

    /// Steps that returned [`OuterStatus::NonFinite`] so far.
    pub fn non_finite_count(&self) -> u64 {
        self.non_finite_count
    }

    /// Thrust and tilt limits every target respects.
    pub fn limits(&self) -> ThrustLimits {
        self.limits
    }

    /// A state the loop received at `time_s` (simulated, s): call it for every state, in
    /// order, the one [`Self::step`] is then called on included. The laws that filter their
    /// input (the MPC's observer on a noisy state) measure them all, not only the one they
    /// step on; without these calls they step on their input alone. Non-finite states are
    /// ignored (the step guards its own input).
    pub fn observe(&mut self, position_m: &Vector3<f64>, velocity_m_s: &Vector3<f64>, time_s: f64) {
        if finite_v(position_m) && finite_v(velocity_m_s) && time_s.is_finite() {
            self.law.observe(position_m, velocity_m_s, time_s);
        }
    }

    /// One outer-loop step. `dt_s` is the time since the previous step (used for the
    /// integral states and the PSO's mismatch measurement); a non-finite or non-positive
    /// `dt_s` is replaced by the nominal period.
    pub fn step(&mut self, input: &OuterInput, dt_s: f64) -> OuterOutput {
        let dt_s = if dt_s.is_finite() && dt_s > 0.0 {
            dt_s
        } else {
            self.dt_nominal_s
        };
        let need = self.preview_len();
        let reference = input.reference;
        let ok = !reference.is_empty()
            && finite_v(&input.position_m)
            && finite_v(&input.velocity_m_s)
            && input.attitude.coords.iter().all(|c| c.is_finite())
            && reference.iter().take(need).all(ReferenceSample::is_finite);
        if !ok {
            self.non_finite_count += 1;
            return self.non_finite_output(input);
        }
        let yaw_rate = reference[0].yaw_rate_rad_s;
        let OuterOutput {
            mut target,
            status,
            stats,
        } = self.law.step(input, dt_s);
        if status == OuterStatus::SolverFallback {
            self.fallback_count += 1;
        }
        target.yaw_rate_rad_s = yaw_rate;
        OuterOutput {
            target,
            status,
            stats,
        }
    }

    fn non_finite_output(&self, input: &OuterInput) -> OuterOutput {
        let yaw = match input.reference.first() {
            Some(r) if r.yaw_rad.is_finite() => r.yaw_rad,
            _ => {
                let q = input.attitude;
                if q.coords.iter().all(|c| c.is_finite()) {
                    let y = q.euler_angles().2;
                    if y.is_finite() { y } else { 0.0 }
                } else {
                    0.0
                }
            }
        };
        OuterOutput {
            target: hover_target(self.model.hover_thrust_n(), yaw, &self.limits),
            status: OuterStatus::NonFinite,
            stats: StepStats {
                pso_best_fitness: f64::NAN,
                ..StepStats::default()
            },
        }
    }
}

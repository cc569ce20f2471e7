//! The stateful MPC / PSMC position controller (Algorithm 2): error state with integral
//! action, re-linearisation, the MPC solve, the fallback plan, and the PSO compensation
//! whose fitness (eq. 35) uses the model mismatch measured at this step.
//!
//! # PSO fitness (our reading of eq. 35 and Algorithm 2)
//! Decision: Δu = (Δux, Δuy, ΔU1) within `±delta_u_bound` around the MPC's first input.
//! The one-step prediction is eq. (24) from the current error state with input
//! `ũ_MPC,0 + Δu`, plus the model mismatch measured now,
//! `m_k = ξ_k − ξ̂_{k|k−1}` (position and velocity), where `ξ̂_{k|k−1}` is the Euler step
//! from the previous state with the previous commanded thrust along the mean of the body z
//! axes measured at k−1 and k (so the inner loop's attitude lag is not mistaken for a
//! disturbance). The velocity mismatch is rescaled by `Δt_nominal / Δt_measured`. Then
//! ```text
//!   ê_{k+1} = A e_k + B (ũ_MPC,0 + Δu) − δ_0 + m_k      (prediction with mismatch)
//!   ē_{k+1} = A e_k + B ũ_MPC,0 − δ_0                   (the MPC plan's own prediction)
//!   f(Δu)  = Σ_a ‖ê_{k+1,a} − ē_{k+1,a}‖²_{Q_a} / Δt² + λ |Δu|² + ρ Penalty
//!          = Σ_a (q_pos,a m_p,a² + q_vel,a (Δt b_a Δu_a + m_v,a)²) / Δt² + λ |Δu|² + ρ Penalty
//!   λ      = λ0 (1 + |ė_k|),  ė_k = velocity error (m/s)
//!   Penalty = Σ_a max(0, |v̂_a| − v_max)² + max(0, U1 − U1max)² + max(0, U1min − U1)²
//!             + max(0, √(ux² + uy²) − sin(tilt_limit))²,   ρ = 1e6
//! ```
//! The tracking error is taken relative to the MPC plan's one-step prediction: the plan is
//! optimal over the horizon for the nominal model, and the compensation's job is to make
//! the next step come out as planned despite the mismatch. Using the raw error `ê_{k+1}`
//! instead turns the PSO into a one-step deadbeat velocity controller that fights the MPC:
//! in calm air it raised the post-transient error on the helix from 0.04 m to 0.19 m.
//! The division by Δt² (an error *rate*) is ours: the paper's `e_k² + λ ΔU1²` with
//! λ0 = 0.7 would outweigh the one-step effect of Δu (∝ Δt) by two to three orders of
//! magnitude and the compensation would vanish. With it, a constant disturbance
//! acceleration `d` gives Δux ≈ −d b/(b² + λ) (≈ 99 % compensation for b = g) and
//! ΔU1 ≈ −m d /(1 + λ m²) (≈ 59 % for λ = 0.7). Note the paper's text says λ should
//! *decrease* with |ė|, while its formula λ0 (1 + |ė|) increases; we follow the formula.
//! Output: (ux, uy) are clamped radially to `sin(tilt_limit)`, eq. (39) gives roll and
//! pitch, and the thrust is rescaled by `cos(tilt_k)/cos(tilt_cmd)` so that the vertical
//! acceleration the z subsystem planned at the measured attitude is kept at the
//! commanded attitude (without it the decoupled design starves the xy subsystem of
//! thrust when the tilt saturates, and the wind case diverged), then clamped.
//!
//! With Euler's position row the position terms do not depend on Δu (they are reported in
//! the fitness value only).
//!
//! # Thrust
//! Every input reaches the fitness functions and the output in the paper's form
//! `[ux, uy, U1]`, U1 computed at the measured `cos(tilt_k)` (an MPC with specific-thrust
//! inputs is converted by [`Mpc::thrust_inputs`]); the thrust sent is `U1 cos(tilt_k) /
//! cos(tilt_d)`, the vertical thrust as planned delivered at a tilt `tilt_d` ([`ThrustLaw`]):
//! - the paper's inputs: at the commanded tilt (the rescale above);
//! - specific-thrust inputs: at the tilt the attitude will have on average over the coming
//!   period, predicted with a first-order lag of the MPC's time constant τ
//!   (`z_{k+1} = normalise(z_k + (1 − e^{−Δt/τ}) (z_cmd − z_k))`, `tilt_d` that of
//!   `normalise(z_k + z_{k+1})`) — that MPC's model has the vertical specific thrust
//!   delivered at once while the direction turns. At the commanded
//!   tilt, the vehicle starting level from 5 m off the helix climbed 0.19 m in 0.5 s: the
//!   thrust for 65° was there before the tilt.
//!
//! This fitness is a convex quadratic in Δu plus penalties that are zero inside the
//! limits: its minimiser has a closed form, and the swarm only adds seeded noise around it.
//! It stays as the paper's reading (`paper` parameter set).
//!
//! # Rollout fitness (ours; `[outer.pso.rollout]`, the `tuned` set)
//! What a linear MPC cannot see is the nonlinearity between its plan and the vehicle: the
//! tilt disc clamps (ux, uy) radially, the thrust is rescaled by `cos(tilt_k)/cos(tilt_cmd)`
//! and clamped to its limits, the thrust direction lags its command, and the xy input
//! gain `U1/m` was frozen at the previous thrust. [`RolloutProblem`] simulates exactly that
//! over `steps` outer periods — the command at k is `u_MPC,0 + Δu`, later steps follow the
//! MPC plan (open loop) or the plan and the MPC's feedback (closed loop, below) — with the point mass of eq. (17) under the observer's estimated external
//! acceleration and the inner loop as the first-order lag of the MPC's model:
//! ```text
//!   z_{i+1} = normalise(z_i + (1 − e^{−Δt/τ}) (z_cmd,i − z_i)),  z̄ = normalise(z_i + z_{i+1})
//!   a_i = U1_i z̄ / m − g e3 + d̂,   p, v ← exact step under constant a_i
//!   f(Δu) = Σ_{i=1..steps} Σ_a (q_pos,a p̃²_{i,a} + q_vel,a ṽ²_{i,a}) + λ |Δu|²
//! ```
//! with the MPC's position and velocity weights. Where no limit is active this is nearly
//! the MPC's own cost and Δu stays near zero; where the tilt or thrust saturates the
//! fitness is non-smooth and not convex in Δu, and the swarm searches it.
//!
//! # Closed-loop rollout (ours; `continuation = "closed-loop"`)
//! With `continuation = "open-loop"` the steps after the first follow the plan as solved
//! at k: the candidate is scored as if the MPC never re-planned, and a correction that
//! repairs 1 s of the plan's mismatch with the nonlinear model in one step scores well,
//! although the MPC, re-planning at k+1, would repair it itself. The closed-loop
//! continuation lets the simulated MPC re-plan, to first order: at step i >= 1 the command
//! is the plan plus the MPC's own unconstrained feedback ([`Mpc::feedback_gains`], the
//! first-move gain of its condensed QP, eq. 34, on its prediction model and weights) on the
//! deviation of the simulated state from the state the MPC predicted for that step:
//! ```text
//!   u_i = u_MPC,i − K_a [p_i − p̂_i,  v_i − v̂_i,  Σ_{j<i} Δt (p_j − p̂_j),  ū_act,i − û_act,i]ᵀ
//! ```
//! per axis, in the MPC's input units (`ū_act` the achieved input of its lag model as the
//! controller measures it, `U1 z_B,xy / m` for specific thrust), then through the same
//! conversion, tilt clamp, thrust law and thrust clamp as the command at k. The first step
//! is `u_MPC,0 + Δu` (the state at k is the MPC's own initial state, so the feedback is
//! zero there). What the candidate buys is then what one step can do beyond the MPC's
//! re-planning — the compensation of eq. (9), `u* = u_MPC + Δu_PSO`, scored by Algorithm 2's
//! `‖y_pred − y_d‖_Q + λ|Δu|²` over the consequences of Δu, not by the open-loop plan's
//! mismatch. The plan, the predicted states and the gains do not depend on the candidate
//! and are computed once per step ([`ClosedLoop`]).
//!
//! # Acceptance margin (ours; `min_relative_improvement`)
//! The rollout is a model, and the swarm's answer is the minimiser of a model's prediction:
//! where the fitness is flat within the box the minimiser lies anywhere in it (often on its
//! faces) for a predicted gain far below the model's own error. The best Δu is therefore
//! applied only if `f(Δu) <= (1 − m) f(0)`; otherwise the MPC's input goes out unchanged
//! (Δu = 0, which the swarm always evaluates: particle 0 of [`crate::pso`]).

use nalgebra::Vector3;

use crate::config::{
    ConfigError, MpcConfig, MpcInputs, ObserverConfig, OuterConfig, PsoConfig, RolloutContinuation,
};
use crate::kinematics::{ThrustLimits, attitude_from_inputs, clamp_tilt_inputs};
use crate::law::{Build, OuterVariant, PositionLaw, table};
use crate::mpc::{InputForm, Linearisation, Mpc, MpcProblem};
use crate::observer::DisturbanceObserver;
use crate::pso::Pso;
use crate::types::{
    AttitudeTarget, OuterInput, OuterOutput, OuterStatus, ReferenceSample, StateSensing, StepStats,
    VehicleModel,
};

/// Weight of the constraint penalty in the PSO fitness.
pub const PSO_PENALTY_WEIGHT: f64 = 1.0e6;

/// Measurements and previous command that the mismatch of the next step needs.
#[derive(Debug, Clone, Copy)]
struct Previous {
    position_m: Vector3<f64>,
    velocity_m_s: Vector3<f64>,
    body_z: Vector3<f64>,
    thrust_n: f64,
}

/// PSO compensator stage: swarm, bounds and λ0.
#[derive(Debug, Clone)]
pub struct Compensator {
    pso: Pso<3>,
    bound: [f64; 3],
    lambda0: f64,
    rollout: Option<crate::config::RolloutConfig>,
    last_best: [f64; 3],
}

impl Compensator {
    /// From a validated `[outer.pso]` table.
    pub fn new(cfg: &PsoConfig) -> Self {
        let params = cfg.params();
        Self {
            pso: Pso::new(params, cfg.seed),
            bound: cfg.delta_u_bound,
            lambda0: cfg.lambda0,
            rollout: cfg.rollout.clone(),
            last_best: [0.0; 3],
        }
    }
}

impl Compensator {
    /// Runs the swarm over `±bound` (warm-started at the last answer) on `fitness` and adds
    /// the best Δu to `u` (eq. 37–38); the result goes into `stats`. With
    /// `min_relative_improvement` = m the best Δu is applied only if its fitness is at most
    /// (1 − m) f(0) (module docs, "Acceptance margin"), otherwise Δu = 0.
    fn compensate(
        &mut self,
        u: &mut [f64; 3],
        stats: &mut StepStats,
        min_relative_improvement: Option<f64>,
        mut fitness: impl FnMut(&[f64; 3]) -> f64,
    ) {
        let hi = self.bound;
        let lo = hi.map(|x| -x);
        let warm = self.last_best;
        let res = self.pso.optimise(&lo, &hi, Some(&warm), &mut fitness);
        self.last_best = res.best;
        let (best, best_fitness) = match min_relative_improvement {
            Some(m) => {
                let f0 = fitness(&[0.0; 3]);
                let accept = if f0.is_finite() {
                    res.fitness <= (1.0 - m) * f0
                } else {
                    res.fitness.is_finite()
                };
                if accept {
                    (res.best, res.fitness)
                } else {
                    ([0.0; 3], f0)
                }
            }
            None => (res.best, res.fitness),
        };
        stats.pso_best_fitness = best_fitness;
        stats.delta_u = best;
        for (ua, da) in u.iter_mut().zip(best) {
            *ua += da;
        }
    }
}

/// Everything the PSO fitness of eq. (35) needs at one step.
#[derive(Debug, Clone, Copy)]
pub struct CompensationProblem {
    /// MPC's one-step predicted error per axis, [p̃, ṽ] at k+1 (without Δu, without m_k).
    pub predicted_error: [[f64; 2]; 3],
    /// Measured mismatch per axis: position (m) and velocity (m/s, rescaled to Δt_nominal).
    pub mismatch: [[f64; 2]; 3],
    /// One-step velocity change per unit input, Δt b_a (eq. 27, 29).
    pub velocity_gain: [f64; 3],
    /// (pos, vel) weights per axis.
    pub weights: [[f64; 2]; 3],
    /// Reference velocity at k+1 per axis, m/s.
    pub reference_velocity_m_s: [f64; 3],
    /// MPC input [ux, uy, U1] the compensation is added to.
    pub u_mpc: [f64; 3],
    /// λ = λ0 (1 + |ė|).
    pub lambda: f64,
    /// Nominal Δt, s.
    pub dt_s: f64,
    /// Per-axis speed limit, m/s.
    pub max_speed_m_s: Option<f64>,
    /// Thrust/tilt limits.
    pub limits: ThrustLimits,
}

impl CompensationProblem {
    /// The fitness f(Δu) of eq. (35) as read in the module docs.
    pub fn fitness(&self, du: &[f64; 3]) -> f64 {
        let mut err = 0.0;
        let mut pen = 0.0;
        #[allow(clippy::needless_range_loop)] // a indexes five parallel per-axis arrays
        for a in 0..3 {
            // deviation of the mismatch-corrected prediction from the MPC's plan
            let dp = self.mismatch[a][0];
            let dv = self.mismatch[a][1] + self.velocity_gain[a] * du[a];
            err += self.weights[a][0] * dp * dp + self.weights[a][1] * dv * dv;
            let ev = self.predicted_error[a][1] + dv;
            if let Some(vmax) = self.max_speed_m_s {
                let v = self.reference_velocity_m_s[a] + ev;
                pen += (v.abs() - vmax).max(0.0).powi(2);
            }
        }
        let u1 = self.u_mpc[2] + du[2];
        pen += (u1 - self.limits.max_thrust_n).max(0.0).powi(2);
        pen += (self.limits.min_thrust_n - u1).max(0.0).powi(2);
        let tilt = (self.u_mpc[0] + du[0]).hypot(self.u_mpc[1] + du[1]);
        pen += (tilt - self.limits.tilt_limit_rad.sin()).max(0.0).powi(2);
        let du2 = du[0] * du[0] + du[1] * du[1] + du[2] * du[2];
        err / (self.dt_s * self.dt_s) + self.lambda * du2 + PSO_PENALTY_WEIGHT * pen
    }
}

/// Everything the rollout fitness (module docs, "Rollout fitness") needs at one step.
#[derive(Debug, Clone, Copy)]
pub struct RolloutProblem<'a> {
    /// Measured position, m, and velocity, m/s, at k.
    pub position_m: Vector3<f64>,
    /// Measured velocity, m/s, at k.
    pub velocity_m_s: Vector3<f64>,
    /// Measured body z axis at k (world frame, unit).
    pub body_z: Vector3<f64>,
    /// The MPC's plan of absolute inputs [ux, uy, U1] (U1 at `cos_tilt`), at least `steps`
    /// entries.
    pub plan: &'a [[f64; 3]],
    /// Reference samples k .. k + steps.
    pub reference: &'a [ReferenceSample],
    /// Estimated external acceleration, m/s².
    pub disturbance_m_s2: Vector3<f64>,
    /// cos(tilt_k) the plan's thrust was computed at (the thrust rescale of the module docs).
    pub cos_tilt: f64,
    /// Inner-loop time constant τ, s (`None`: the attitude is reached at once).
    pub attitude_time_constant_s: Option<f64>,
    /// How the controller delivers the thrust (module docs, "Thrust").
    pub thrust_law: ThrustLaw,
    /// (pos, vel) weights per axis.
    pub weights: [[f64; 2]; 3],
    /// Weight λ of |Δu|².
    pub lambda: f64,
    /// Outer periods simulated.
    pub steps: usize,
    /// Period Δt, s.
    pub dt_s: f64,
    /// Mass, kg.
    pub mass_kg: f64,
    /// Gravity, m/s².
    pub gravity_m_s2: f64,
    /// Thrust/tilt limits.
    pub limits: ThrustLimits,
    /// The closed-loop continuation (module docs, "Closed-loop rollout"); `None`: the steps
    /// after the first follow `plan` open loop.
    pub closed_loop: Option<ClosedLoop<'a>>,
}

/// What the closed-loop continuation of a rollout needs (module docs, "Closed-loop
/// rollout"): all of it independent of the candidate, computed once per step.
#[derive(Debug, Clone, Copy)]
pub struct ClosedLoop<'a> {
    /// The MPC's plan in its own input units, from the input applied at k on.
    pub plan: &'a [[f64; 3]],
    /// The state the MPC predicted for steps k+1, k+2, …
    pub predicted: &'a [PredictedState],
    /// The MPC's unconstrained feedback gains per axis [x, y, z], each
    /// `[p̃, ṽ, ∫p̃ dt, ũ_act]` ([`Mpc::feedback_gains`]).
    pub gains: [[f64; 4]; 3],
    /// The MPC's input form (conversion to `[ux, uy, U1]`, achieved input).
    pub form: InputForm,
}

/// One step of the MPC's prediction in absolute terms (reference plus predicted error).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictedState {
    /// Predicted position, m.
    pub position_m: Vector3<f64>,
    /// Predicted velocity, m/s.
    pub velocity_m_s: Vector3<f64>,
    /// Predicted achieved horizontal input of the lag model [x, y], the MPC's input units
    /// (reference input plus predicted `ũ_act`; unused without the lag model).
    pub achieved: [f64; 2],
}

/// The states an MPC solution `sol` predicts for steps 1 ..= N_p, in absolute terms (the
/// reference samples `refs[1..]` plus the predicted errors; the achieved lag input as the
/// reference input plus its predicted deviation), into `out` (cleared first). `lin` and `d`
/// are the solve's operating point and disturbance estimate.
pub fn predicted_states(
    mpc: &Mpc,
    sol: &crate::mpc::MpcSolution,
    refs: &[ReferenceSample],
    lin: &Linearisation,
    d: &Vector3<f64>,
    out: &mut Vec<PredictedState>,
) {
    out.clear();
    for ((e, lag), r) in sol
        .predicted_errors
        .iter()
        .zip(&sol.predicted_lag)
        .zip(refs.iter().skip(1))
    {
        let ur = mpc.reference_input(r, lin, d);
        out.push(PredictedState {
            position_m: r.position_m + Vector3::new(e[0][0], e[1][0], e[2][0]),
            velocity_m_s: r.velocity_m_s + Vector3::new(e[0][1], e[1][1], e[2][1]),
            achieved: [ur[0] + lag[0], ur[1] + lag[1]],
        });
    }
}

/// At which tilt the planned vertical thrust is delivered (module docs, "Thrust").
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ThrustLaw {
    /// At the commanded tilt (the paper's inputs).
    CommandedTilt,
    /// At the mean tilt over the coming period under the first-order attitude lag; `follow`
    /// = 1 − e^{−Δt/τ} is the fraction of the turn made in one period (1: no lag).
    PredictedTilt {
        /// 1 − e^{−Δt/τ}, in (0, 1].
        follow: f64,
    },
}

impl ThrustLaw {
    /// The law an MPC configured as `cfg` and run at period `dt_s` needs: predicted tilt for
    /// specific-thrust inputs, commanded tilt for the paper's.
    pub fn for_mpc(cfg: &MpcConfig, dt_s: f64) -> Self {
        match cfg.inputs {
            None | Some(MpcInputs::ThrustDirection) => Self::CommandedTilt,
            Some(MpcInputs::SpecificThrust) => Self::PredictedTilt {
                follow: cfg
                    .attitude_time_constant_s
                    .map_or(1.0, |tau| 1.0 - (-dt_s / tau).exp()),
            },
        }
    }
}

/// The command the controller sends for inputs `u` = [ux, uy, U1] computed at `cos_tilt`
/// with the body z axis at `body_z`: tilt clamp, vertical-thrust preserving rescale by
/// `law`, thrust clamp (module docs). Returns the commanded body z axis and thrust.
fn command(
    u: &[f64; 3],
    cos_tilt: f64,
    body_z: &Vector3<f64>,
    law: ThrustLaw,
    limits: &ThrustLimits,
) -> (Vector3<f64>, f64) {
    let (ux, uy) = clamp_tilt_inputs(u[0], u[1], limits.tilt_limit_rad);
    let cz = (1.0 - ux * ux - uy * uy).max(0.0).sqrt();
    let z_cmd = Vector3::new(ux, uy, cz);
    let cos_delivered = match law {
        ThrustLaw::CommandedTilt => cz,
        ThrustLaw::PredictedTilt { follow } => {
            let z_next = (body_z + follow * (z_cmd - body_z))
                .try_normalize(1e-9)
                .unwrap_or(z_cmd);
            (body_z + z_next).try_normalize(1e-9).unwrap_or(z_cmd).z
        }
    };
    let u1 =
        (u[2] * cos_tilt / cos_delivered.max(0.2)).clamp(limits.min_thrust_n, limits.max_thrust_n);
    (z_cmd, u1)
}

impl RolloutProblem<'_> {
    /// The rollout fitness f(Δu) of the module docs.
    pub fn fitness(&self, du: &[f64; 3]) -> f64 {
        self.run(du, &[], |_, _| {})
    }

    /// [`Self::fitness`], calling `on_step(i, p)` with the simulated position after step i.
    pub fn simulate(&self, du: &[f64; 3], on_step: impl FnMut(usize, &Vector3<f64>)) -> f64 {
        self.run(du, &[], on_step)
    }

    /// The accelerations of steps 1, 2, … of the open-loop rollout of a candidate that leaves
    /// the planned thrust direction alone (Δux = Δuy = 0, as the tuned set's thrust-only
    /// compensation always does), into `out` (cleared first; left empty for a closed-loop
    /// rollout). Such a candidate changes the collective of the first step only: the attitude
    /// path, and with it every later command, is the same for all of them, so the swarm
    /// computes it once instead of once per candidate (tilt clamp, square roots and
    /// normalisations were most of a rollout's cost).
    pub fn thrust_only_path(&self, out: &mut Vec<Vector3<f64>>) {
        out.clear();
        if self.closed_loop.is_none() {
            self.attitude_path(out);
        }
    }

    /// [`Self::fitness`] with the path of [`Self::thrust_only_path`] for the candidates it
    /// holds for; the same value to the bit as [`Self::fitness`] (the same operations on the
    /// same numbers, computed once).
    pub fn fitness_on_path(&self, du: &[f64; 3], path: &[Vector3<f64>]) -> f64 {
        let path = if du[0] == 0.0 && du[1] == 0.0 {
            path
        } else {
            &[]
        };
        self.run(du, path, |_, _| {})
    }

    fn steps_run(&self) -> usize {
        let mut n = self
            .steps
            .min(self.plan.len())
            .min(self.reference.len().saturating_sub(1));
        if let Some(cl) = &self.closed_loop {
            n = n.min(cl.plan.len()).min(cl.predicted.len() + 1);
        }
        n
    }

    fn follow(&self) -> f64 {
        match self.attitude_time_constant_s {
            Some(tau) => 1.0 - (-self.dt_s / tau).exp(),
            None => 1.0,
        }
    }

    /// One simulated step from the command for `u` at body z axis `z`: the acceleration, the
    /// next body z axis and the collective delivered.
    fn step_acceleration(
        &self,
        u: &[f64; 3],
        z: &Vector3<f64>,
        follow: f64,
    ) -> (Vector3<f64>, Vector3<f64>, f64) {
        let g = Vector3::new(0.0, 0.0, self.gravity_m_s2);
        let (z_cmd, u1) = command(u, self.cos_tilt, z, self.thrust_law, &self.limits);
        let z_next = (z + follow * (z_cmd - z)).normalize();
        let zbar = (z + z_next).normalize();
        let acc = u1 / self.mass_kg * zbar - g + self.disturbance_m_s2;
        (acc, z_next, u1)
    }

    /// The open-loop accelerations of steps 1 .. n for the planned first command.
    fn attitude_path(&self, out: &mut Vec<Vector3<f64>>) {
        let follow = self.follow();
        let (_, mut z, _) = self.step_acceleration(&self.plan[0], &self.body_z, follow);
        out.push(Vector3::zeros()); // step 0 is the candidate's own
        for u in self.plan.iter().take(self.steps_run()).skip(1) {
            let (acc, z_next, _) = self.step_acceleration(u, &z, follow);
            out.push(acc);
            z = z_next;
        }
    }

    /// The rollout; steps 1 .. `path.len()` take their acceleration from `path` when it is
    /// not empty.
    fn run(
        &self,
        du: &[f64; 3],
        path: &[Vector3<f64>],
        mut on_step: impl FnMut(usize, &Vector3<f64>),
    ) -> f64 {
        let dt = self.dt_s;
        let follow = self.follow();
        let (mut p, mut v, mut z) = (self.position_m, self.velocity_m_s, self.body_z);
        let mut cost = 0.0;
        let n = self.steps_run();
        // closed loop: integral of the position deviation, achieved input of the lag model
        let mut dint = Vector3::<f64>::zeros();
        let mut achieved = [0.0; 2];
        for i in 0..n {
            let acc = if i > 0 && i < path.len() {
                path[i]
            } else {
                let u = match (&self.closed_loop, i) {
                    (_, 0) => {
                        let mut u = self.plan[0];
                        for (ua, da) in u.iter_mut().zip(du) {
                            *ua += da;
                        }
                        u
                    }
                    (Some(cl), _) => {
                        let pr = &cl.predicted[i - 1];
                        let dp = p - pr.position_m;
                        let dv = v - pr.velocity_m_s;
                        let mut f = cl.plan[i];
                        for (a, (fa, k)) in f.iter_mut().zip(&cl.gains).enumerate() {
                            let dlag = if a < 2 {
                                achieved[a] - pr.achieved[a]
                            } else {
                                0.0
                            };
                            *fa -= k[0] * dp[a] + k[1] * dv[a] + k[2] * dint[a] + k[3] * dlag;
                        }
                        dint += dt * dp;
                        cl.form.thrust_inputs(&f, self.cos_tilt)
                    }
                    (None, _) => self.plan[i],
                };
                let (acc, z_next, u1) = self.step_acceleration(&u, &z, follow);
                if let Some(cl) = &self.closed_loop {
                    achieved = cl.form.achieved(u1, &z_next);
                }
                z = z_next;
                acc
            };
            p += dt * v + 0.5 * dt * dt * acc;
            v += dt * acc;
            on_step(i, &p);
            let r = &self.reference[i + 1];
            let (ep, ev) = (p - r.position_m, v - r.velocity_m_s);
            for a in 0..3 {
                cost += self.weights[a][0] * ep[a] * ep[a] + self.weights[a][1] * ev[a] * ev[a];
            }
        }
        cost + self.lambda * (du[0] * du[0] + du[1] * du[1] + du[2] * du[2])
    }
}

/// Where a step is, for the compensation after the MPC's solve.
#[derive(Debug, Clone, Copy)]
struct StepPoint<'a> {
    /// The reference preview, padded to the MPC's horizon.
    refs: &'a [ReferenceSample],
    lin: Linearisation,
    disturbance_m_s2: Vector3<f64>,
    /// The state planned from (the observer's, or the measurement).
    position_m: &'a Vector3<f64>,
    velocity_m_s: &'a Vector3<f64>,
    body_z: &'a Vector3<f64>,
    p_err: Vector3<f64>,
    v_err: Vector3<f64>,
    /// The MPC's input and the reference input, in the `[ux, uy, U1]` form.
    u_mpc: [f64; 3],
    ur0: [f64; 3],
    /// Time since the previous step \[s\].
    dt_s: f64,
}

/// MPC (and optionally PSO) controller state.
#[derive(Debug, Clone)]
pub struct PsmcController {
    mpc: Mpc,
    compensator: Option<Compensator>,
    observer: Option<DisturbanceObserver>,
    model: VehicleModel,
    limits: ThrustLimits,
    thrust_law: ThrustLaw,
    dt_s: f64,
    integral_limit_m_s: f64,
    integral: Vector3<f64>,
    last_thrust_n: f64,
    plan: Vec<[f64; 3]>,
    plan_age: usize,
    /// The states the last solved plan predicts, at 1 .. N_p steps after its solve (kept for
    /// the closed-loop rollout only).
    predicted: Vec<PredictedState>,
    previous: Option<Previous>,
    scratch_ref: Vec<ReferenceSample>,
    scratch_plan: Vec<[f64; 3]>,
    scratch_path: Vec<Vector3<f64>>,
}

/// The registration of `"mpc"` and `"psmc"` ([`crate::law`]): both read `[outer.mpc]` and,
/// if present, `[outer.observer]`; `"psmc"` also `[outer.pso]`, whose rollout may not look
/// further than the MPC's horizon.
pub fn select(cfg: &OuterConfig, v: OuterVariant) -> Result<Build<'_>, ConfigError> {
    let mpc = table(&cfg.mpc, "mpc", v)?;
    let pso = match v {
        OuterVariant::Psmc => Some(table(&cfg.pso, "pso", v)?),
        _ => None,
    };
    if let Some(r) = pso.and_then(|p| p.rollout.as_ref())
        && r.steps > mpc.prediction_horizon
    {
        return Err(ConfigError::new(
            "pso.rollout.steps",
            r.steps,
            "at most mpc.prediction_horizon",
        ));
    }
    let observer = cfg.observer.as_ref();
    Ok(Box::new(move |c| {
        let law = PsmcController::new(mpc, pso, observer, c.noise, c.model, c.limits, c.dt_s);
        Box::new(law)
    }))
}

impl PsmcController {
    /// MPC-only when `pso` is `None`, PSMC otherwise; offset-free when `observer` is given,
    /// which then also filters the measured state of noise `noise` (module
    /// [`crate::observer`]).
    pub fn new(
        mpc_cfg: &MpcConfig,
        pso: Option<&PsoConfig>,
        observer: Option<&ObserverConfig>,
        noise: StateSensing,
        model: &VehicleModel,
        limits: ThrustLimits,
        dt_s: f64,
    ) -> Self {
        Self {
            mpc: Mpc::new(mpc_cfg, model, limits.tilt_limit_rad, dt_s),
            thrust_law: ThrustLaw::for_mpc(mpc_cfg, dt_s),
            compensator: pso.map(Compensator::new),
            observer: observer.map(|o| DisturbanceObserver::new(o, noise)),
            model: *model,
            limits,
            dt_s,
            integral_limit_m_s: mpc_cfg.integral_limit_m_s,
            integral: Vector3::zeros(),
            last_thrust_n: model.hover_thrust_n(),
            plan: Vec::new(),
            plan_age: 0,
            predicted: Vec::new(),
            previous: None,
            scratch_ref: Vec::new(),
            scratch_plan: Vec::new(),
            scratch_path: Vec::new(),
        }
    }

    /// Reference samples needed: N_p + 1.
    pub fn preview_len(&self) -> usize {
        self.mpc.prediction_horizon() + 1
    }

    /// The disturbance observer's estimate of the external acceleration, m/s² (zero without
    /// an observer).
    pub fn disturbance_estimate(&self) -> Vector3<f64> {
        self.observer
            .as_ref()
            .map_or_else(Vector3::zeros, DisturbanceObserver::estimate)
    }

    /// Whether the controller runs a disturbance observer (offset-free MPC).
    pub fn has_observer(&self) -> bool {
        self.observer.is_some()
    }

    /// The MPC stage.
    pub fn mpc(&self) -> &Mpc {
        &self.mpc
    }

    /// The MPC stage, mutable (e.g. to set its iteration budget with
    /// [`Mpc::set_max_iterations`]).
    pub fn mpc_mut(&mut self) -> &mut Mpc {
        &mut self.mpc
    }

    /// The last solved plan [ux, uy, U1] over the prediction horizon (empty before the first
    /// solved step) and how many steps it has been shifted since: while solves fail, step
    /// `k` after the last success applies `plan[min(k, N_p − 1)]` (the plan shifted one step
    /// per failed solve; before any success, the reference input of eq. 21).
    pub fn plan(&self) -> (&[[f64; 3]], usize) {
        (&self.plan, self.plan_age)
    }

    /// One step (inputs already checked finite; `reference` non-empty).
    pub fn step(
        &mut self,
        position_m: &Vector3<f64>,
        velocity_m_s: &Vector3<f64>,
        body_z: &Vector3<f64>,
        reference: &[ReferenceSample],
        dt_s: f64,
    ) -> (AttitudeTarget, OuterStatus, StepStats) {
        let need = self.preview_len();
        let mut scratch = std::mem::take(&mut self.scratch_ref);
        let refs: &[ReferenceSample] = if reference.len() >= need {
            &reference[..need]
        } else {
            scratch.clear();
            scratch.extend_from_slice(reference);
            let last = reference[reference.len() - 1];
            scratch.resize(need, last);
            &scratch
        };
        let r0 = refs[0];
        let m = self.model.mass_kg;
        let g = self.model.gravity_m_s2;
        let lin = Linearisation {
            thrust_n: self.last_thrust_n.clamp(
                (0.5 * m * g).max(self.limits.min_thrust_n),
                self.limits.max_thrust_n,
            ),
            cos_tilt: body_z.z.max(0.2),
        };
        // the state to plan from: the observer's (the measurement itself on exact state)
        let (position_m, velocity_m_s) = match self.observer.as_mut() {
            Some(obs) => {
                let f = obs.update(position_m, velocity_m_s, body_z, m, g, dt_s);
                (f.position_m, f.velocity_m_s)
            }
            None => (*position_m, *velocity_m_s),
        };
        let (position_m, velocity_m_s) = (&position_m, &velocity_m_s);
        let p_err = position_m - r0.position_m;
        let v_err = velocity_m_s - r0.velocity_m_s;
        let error0 = [0, 1, 2].map(|a| Vector3::new(p_err[a], v_err[a], self.integral[a]));
        let d = self.disturbance_estimate();
        let sol = self.mpc.solve(&MpcProblem {
            error0,
            reference: refs,
            lin,
            disturbance_m_s2: d,
            tilt_inputs: [body_z.x, body_z.y],
        });
        let mut stats = StepStats {
            qp_iterations: sol.iterations,
            qp_path: (sol.status == clarabel::solver::SolverStatus::Solved).then_some(sol.path),
            pso_best_fitness: f64::NAN,
            delta_u: [0.0; 3],
        };
        // inputs in the paper's [ux, uy, U1] form from here on (module docs, "Thrust")
        let ur0 = self
            .mpc
            .thrust_inputs(&self.mpc.reference_input(&r0, &lin, &d), &lin);
        let closed_loop = self
            .compensator
            .as_ref()
            .and_then(|c| c.rollout.as_ref())
            .is_some_and(|r| r.continuation == RolloutContinuation::ClosedLoop);
        let (u_mpc, status) =
            if sol.status == clarabel::solver::SolverStatus::Solved && !sol.plan.is_empty() {
                if closed_loop {
                    predicted_states(&self.mpc, &sol, refs, &lin, &d, &mut self.predicted);
                }
                self.plan = sol.plan;
                self.plan_age = 0;
                (self.mpc.thrust_inputs(&self.plan[0], &lin), OuterStatus::Ok)
            } else {
                self.plan_age += 1;
                let u = if self.plan.is_empty() {
                    ur0
                } else {
                    let held = self.plan[self.plan_age.min(self.plan.len() - 1)];
                    self.mpc.thrust_inputs(&held, &lin)
                };
                (u, OuterStatus::SolverFallback)
            };
        let mut u = u_mpc;
        let at = StepPoint {
            refs,
            lin,
            disturbance_m_s2: d,
            position_m,
            velocity_m_s,
            body_z,
            p_err,
            v_err,
            u_mpc,
            ur0,
            dt_s,
        };
        let rollout = self.compensator.as_ref().and_then(|c| c.rollout.clone());
        match rollout {
            Some(rollout) => self.compensate_on_rollout(&at, &rollout, &mut u, &mut stats),
            None => self.compensate_one_step(&at, &mut u, &mut stats),
        }

        // Vertical-thrust preserving rescale: the z subsystem (eq. 27) planned U1 for the
        // vertical acceleration U1 cos(tilt_k)/m at the measured tilt; deliver that vertical
        // acceleration at the tilt of the thrust law (module docs, "Thrust").
        let (z_cmd, u1) = command(&u, lin.cos_tilt, body_z, self.thrust_law, &self.limits);
        let target = attitude_from_inputs(z_cmd.x, z_cmd.y, u1, r0.yaw_rad, &self.limits);

        // integral states (eq. 23), anti-windup clamp
        let lim = self.integral_limit_m_s;
        for a in 0..3 {
            self.integral[a] = (self.integral[a] + dt_s * p_err[a]).clamp(-lim, lim);
        }
        self.last_thrust_n = target.thrust_n;
        if let Some(obs) = self.observer.as_mut() {
            obs.commanded(target.thrust_n);
        }
        self.previous = Some(Previous {
            position_m: *position_m,
            velocity_m_s: *velocity_m_s,
            body_z: *body_z,
            thrust_n: target.thrust_n,
        });
        self.scratch_ref = scratch;
        (target, status, stats)
    }

    /// PSO compensation of `u` on the rollout fitness (Alg. 2 with the nonlinear rollout of
    /// the module docs): the plan from the input applied now on, open or closed loop.
    fn compensate_on_rollout(
        &mut self,
        at: &StepPoint<'_>,
        rollout: &crate::config::RolloutConfig,
        u: &mut [f64; 3],
        stats: &mut StepStats,
    ) {
        let Some(comp) = self.compensator.as_mut() else {
            return;
        };
        let StepPoint {
            refs,
            lin,
            disturbance_m_s2: d,
            position_m,
            velocity_m_s,
            body_z,
            u_mpc,
            ..
        } = *at;
        let m = self.model.mass_kg;
        let g = self.model.gravity_m_s2;
        // the plan from the input applied now on (shifted while solves fail)
        let mut plan = std::mem::take(&mut self.scratch_plan);
        plan.clear();
        if self.plan.is_empty() {
            plan.push(u_mpc);
        } else {
            let from = self.plan_age.min(self.plan.len() - 1);
            plan.extend(
                self.plan[from..]
                    .iter()
                    .map(|p| self.mpc.thrust_inputs(p, &lin)),
            );
        }
        let qw = self.mpc.state_weights();
        let age = self.plan_age;
        let gains =
            if rollout.continuation == RolloutContinuation::ClosedLoop && age < self.plan.len() {
                self.mpc.feedback_gains(&lin)
            } else {
                None
            };
        let closed_loop = gains.map(|gains| ClosedLoop {
            plan: &self.plan[age..],
            predicted: self.predicted.get(age..).unwrap_or(&[]),
            gains,
            form: self.mpc.input_form(),
        });
        let problem = RolloutProblem {
            position_m: *position_m,
            velocity_m_s: *velocity_m_s,
            body_z: *body_z,
            plan: &plan,
            reference: refs,
            disturbance_m_s2: d,
            cos_tilt: lin.cos_tilt,
            attitude_time_constant_s: self.mpc.attitude_time_constant(),
            thrust_law: self.thrust_law,
            weights: [0, 1, 2].map(|a| [qw[a][0], qw[a][1]]),
            lambda: rollout.lambda,
            steps: rollout.steps,
            dt_s: self.dt_s,
            mass_kg: m,
            gravity_m_s2: g,
            limits: self.limits,
            closed_loop,
        };
        let margin = Some(rollout.min_relative_improvement);
        let mut path = std::mem::take(&mut self.scratch_path);
        problem.thrust_only_path(&mut path);
        comp.compensate(u, stats, margin, |du| problem.fitness_on_path(du, &path));
        self.scratch_plan = plan;
        self.scratch_path = path;
    }

    /// PSO compensation of `u` on the one-step fitness of eq. (35) (Alg. 1–2 as the paper
    /// gives them), with the mismatch of the last step's prediction (eq. 36–38).
    fn compensate_one_step(&mut self, at: &StepPoint<'_>, u: &mut [f64; 3], stats: &mut StepStats) {
        let Some(comp) = self.compensator.as_mut() else {
            return;
        };
        let StepPoint {
            refs,
            lin,
            position_m,
            velocity_m_s,
            body_z,
            p_err,
            v_err,
            u_mpc,
            ur0,
            dt_s,
            ..
        } = *at;
        let m = self.model.mass_kg;
        let g = self.model.gravity_m_s2;
        // gains of the [ux, uy, U1] form at the operating point (eq. 27, 29)
        let b = [lin.thrust_n / m, lin.thrust_n / m, lin.cos_tilt / m];
        let dt = self.dt_s;
        let mut predicted_error = [[0.0; 2]; 3];
        let mut weights = [[0.0; 2]; 3];
        let qw = self.mpc.state_weights();
        for a in 0..3 {
            let d = self.mpc.reference_residual(&refs[0], &refs[1], a);
            let du = u_mpc[a] - ur0[a];
            predicted_error[a] = [
                p_err[a] + dt * v_err[a] + d[0],
                v_err[a] + dt * b[a] * du + d[1],
            ];
            weights[a] = [qw[a][0], qw[a][1]];
        }
        let mut mismatch = [[0.0; 2]; 3];
        if let Some(prev) = self.previous {
            let zbar = (prev.body_z + body_z).normalize();
            let acc = prev.thrust_n / m * zbar - Vector3::new(0.0, 0.0, g);
            let p_hat = prev.position_m + dt_s * prev.velocity_m_s;
            let v_hat = prev.velocity_m_s + dt_s * acc;
            let mp = position_m - p_hat;
            let mv = (velocity_m_s - v_hat) * (dt / dt_s);
            for a in 0..3 {
                if mp[a].is_finite() && mv[a].is_finite() {
                    mismatch[a] = [mp[a], mv[a]];
                }
            }
        }
        let problem = CompensationProblem {
            predicted_error,
            mismatch,
            velocity_gain: [dt * b[0], dt * b[1], dt * b[2]],
            weights,
            reference_velocity_m_s: [
                refs[1].velocity_m_s.x,
                refs[1].velocity_m_s.y,
                refs[1].velocity_m_s.z,
            ],
            u_mpc,
            lambda: comp.lambda0 * (1.0 + v_err.norm()),
            dt_s: dt,
            max_speed_m_s: self.mpc.max_speed(),
            limits: self.limits,
        };
        comp.compensate(u, stats, None, |du| problem.fitness(du));
    }
}

impl PositionLaw for PsmcController {
    fn preview_len(&self) -> usize {
        PsmcController::preview_len(self)
    }

    fn step(&mut self, input: &OuterInput, dt_s: f64) -> OuterOutput {
        let body_z = input.attitude * Vector3::z();
        let (target, status, stats) = PsmcController::step(
            self,
            &input.position_m,
            &input.velocity_m_s,
            &body_z,
            input.reference,
            dt_s,
        );
        OuterOutput {
            target,
            status,
            stats,
        }
    }

    fn observe(&mut self, position_m: &Vector3<f64>, velocity_m_s: &Vector3<f64>, time_s: f64) {
        if let Some(obs) = self.observer.as_mut() {
            obs.observe(position_m, velocity_m_s, time_s);
        }
    }

    fn mpc_mut(&mut self) -> Option<&mut Mpc> {
        Some(PsmcController::mpc_mut(self))
    }

    fn disturbance_estimate(&self) -> Option<Vector3<f64>> {
        self.has_observer()
            .then(|| PsmcController::disturbance_estimate(self))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use crate::pso::{Pso, PsoParams};

    /// Thrust range of the rig's vehicle and a 60° tilt limit: the rollout tests' limits.
    fn rollout_limits() -> ThrustLimits {
        ThrustLimits {
            min_thrust_n: 0.0,
            max_thrust_n: 27.2,
            tilt_limit_rad: 60f64.to_radians(),
        }
    }

    /// The swarm of both shipped sets (the paper's: 10 particles, 8 iterations).
    fn paper_swarm(seed: u64) -> Pso<3> {
        let params = PsoParams {
            particles: 10,
            iterations: 8,
            inertia_start: 0.9,
            inertia_end: 0.4,
            c1: 0.8,
            c2: 0.8,
        };
        Pso::new(params, seed)
    }

    fn reference(t0: f64, n: usize, dt: f64) -> Vec<ReferenceSample> {
        let w = std::f64::consts::PI / 5.0;
        (0..=n)
            .map(|i| {
                let t = t0 + dt * i as f64;
                let (s, c) = (w * t).sin_cos();
                ReferenceSample {
                    position_m: Vector3::new(5.0 * s, 5.0 * c, 0.5 * t),
                    velocity_m_s: Vector3::new(5.0 * w * c, -5.0 * w * s, 0.5),
                    acceleration_m_s2: Vector3::new(-5.0 * w * w * s, -5.0 * w * w * c, 0.0),
                    yaw_rad: 0.0,
                    yaw_rate_rad_s: 0.0,
                }
            })
            .collect()
    }

    /// GIVEN a state off the reference with the MPC's plan pressing on the tilt limit, a
    /// strong estimated wind and the attitude lag (the rollout fitness is then non-smooth)
    /// WHEN the swarm of the tuned set (10 particles, 8 iterations) minimises it
    /// THEN its answer is within 2 % of the improvement over Δu = 0 that a brute-force grid
    /// (41³ points over the same box) finds, or better than the grid.
    #[test]
    fn pso_reaches_the_grid_minimum_of_the_rollout_fitness() {
        let dt = 0.02;
        let refs = reference(3.0, 10, dt);
        let limits = rollout_limits();
        for (case, (ux, uy, u1, d)) in [
            (0.80, -0.30, 12.0, Vector3::new(-4.0, 3.0, -1.5)),
            (0.20, 0.10, 10.5, Vector3::new(2.0, 0.0, 0.0)),
            (0.60, 0.55, 26.0, Vector3::new(-5.0, -4.0, 2.0)),
        ]
        .into_iter()
        .enumerate()
        {
            let plan: Vec<[f64; 3]> = (0..10).map(|i| [ux - 0.01 * i as f64, uy, u1]).collect();
            let problem = RolloutProblem {
                position_m: refs[0].position_m + Vector3::new(0.3, -0.4, 0.1),
                velocity_m_s: refs[0].velocity_m_s + Vector3::new(-0.5, 0.2, 0.0),
                body_z: Vector3::new(0.3, -0.1, 1.0).normalize(),
                plan: &plan,
                reference: &refs,
                disturbance_m_s2: d,
                cos_tilt: 0.9,
                thrust_law: ThrustLaw::CommandedTilt,
                attitude_time_constant_s: Some(0.05),
                weights: [[40.0, 1.0], [40.0, 1.0], [40.0, 1.0]],
                lambda: 1.0,
                steps: 10,
                dt_s: dt,
                mass_kg: 1.0,
                gravity_m_s2: 9.8,
                limits,
                closed_loop: None,
            };
            let hi = [0.15, 0.15, 1.5];
            let lo = hi.map(|x: f64| -x);
            let mut pso = paper_swarm(1);
            let res = pso.optimise(&lo, &hi, None, |du| problem.fitness(du));
            let (grid_min, f0) = grid_minimum(|du| problem.fitness(du), &lo, &hi);
            let gain = f0 - grid_min;
            assert!(gain > 0.0, "case {case}: the grid finds no improvement");
            assert!(
                res.fitness <= grid_min + 0.02 * gain,
                "case {case}: PSO {} vs grid {grid_min} (f(0) = {f0})",
                res.fitness
            );
        }
    }

    /// The brute-force check of the swarm: 41³ grid points over `lo ..= hi`; returns the grid
    /// minimum and f(0).
    fn grid_minimum(f: impl Fn(&[f64; 3]) -> f64, lo: &[f64; 3], hi: &[f64; 3]) -> (f64, f64) {
        let n = 40;
        let mut grid_min = f64::INFINITY;
        for i in 0..=n {
            for j in 0..=n {
                for k in 0..=n {
                    let du = [
                        lo[0] + (hi[0] - lo[0]) * i as f64 / n as f64,
                        lo[1] + (hi[1] - lo[1]) * j as f64 / n as f64,
                        lo[2] + (hi[2] - lo[2]) * k as f64 / n as f64,
                    ];
                    grid_min = grid_min.min(f(&du));
                }
            }
        }
        (grid_min, f(&[0.0; 3]))
    }

    /// One step of the tuned set's PSMC as the controller builds it: the MPC (specific-thrust
    /// inputs, 50 ms lag, the tuned weights, 24.5 N ceiling, 65° tilt; a 30-step horizon with
    /// 8 moves to keep the test short) solved from a state off the helix, and everything its
    /// rollout fitness needs.
    struct ClosedCase {
        refs: Vec<ReferenceSample>,
        plan_paper: Vec<[f64; 3]>,
        plan_mpc: Vec<[f64; 3]>,
        predicted: Vec<PredictedState>,
        gains: [[f64; 4]; 3],
        form: InputForm,
        position_m: Vector3<f64>,
        velocity_m_s: Vector3<f64>,
        body_z: Vector3<f64>,
        lin: Linearisation,
        rollout_disturbance: Vector3<f64>,
        limits: ThrustLimits,
        law: ThrustLaw,
    }

    impl ClosedCase {
        /// `offset`: position and velocity off the helix at t0; `d_mpc` the MPC's estimate,
        /// `d_rollout` the rollout's external acceleration.
        fn new(
            t0: f64,
            offset: (Vector3<f64>, Vector3<f64>),
            body_z: Vector3<f64>,
            d_mpc: Vector3<f64>,
            d_rollout: Vector3<f64>,
        ) -> Self {
            let dt = 0.02;
            let cfg = MpcConfig {
                prediction_horizon: 30,
                control_horizon: 8,
                q_z_diag: [1000.0, 4.0],
                q_z_integral: 0.0,
                r_z: 1.0,
                q_xy_diag: [200.0, 200.0, 1.0, 1.0],
                q_xy_integral: 0.0,
                r_xy_diag: [0.0104, 0.0104],
                integral_limit_m_s: 2.0,
                max_speed_m_s: None,
                attitude_time_constant_s: Some(0.05),
                inputs: Some(MpcInputs::SpecificThrust),
            };
            let model = VehicleModel {
                mass_kg: 1.0,
                gravity_m_s2: 9.8,
                min_thrust_n: 0.0,
                max_thrust_n: 24.5,
            };
            let tilt = 65f64.to_radians();
            let mut mpc = Mpc::new(&cfg, &model, tilt, dt);
            let refs = reference(t0, 30, dt);
            let position_m = refs[0].position_m + offset.0;
            let velocity_m_s = refs[0].velocity_m_s + offset.1;
            let body_z = body_z.normalize();
            let lin = Linearisation {
                thrust_n: 9.8 / body_z.z,
                cos_tilt: body_z.z,
            };
            let (pe, ve) = (
                position_m - refs[0].position_m,
                velocity_m_s - refs[0].velocity_m_s,
            );
            let sol = mpc.solve(&MpcProblem {
                error0: [0, 1, 2].map(|a| Vector3::new(pe[a], ve[a], 0.0)),
                reference: &refs,
                lin,
                disturbance_m_s2: d_mpc,
                tilt_inputs: [body_z.x, body_z.y],
            });
            assert_eq!(sol.status, clarabel::solver::SolverStatus::Solved);
            let mut predicted = Vec::new();
            predicted_states(&mpc, &sol, &refs, &lin, &d_mpc, &mut predicted);
            let plan_paper = sol
                .plan
                .iter()
                .map(|u| mpc.thrust_inputs(u, &lin))
                .collect();
            Self {
                gains: mpc.feedback_gains(&lin).unwrap(),
                form: mpc.input_form(),
                law: ThrustLaw::for_mpc(&cfg, dt),
                refs,
                plan_paper,
                plan_mpc: sol.plan,
                predicted,
                position_m,
                velocity_m_s,
                body_z,
                lin,
                rollout_disturbance: d_rollout,
                limits: ThrustLimits {
                    min_thrust_n: 0.0,
                    max_thrust_n: 24.5,
                    tilt_limit_rad: tilt,
                },
            }
        }

        fn problem(&self, closed: bool) -> RolloutProblem<'_> {
            RolloutProblem {
                position_m: self.position_m,
                velocity_m_s: self.velocity_m_s,
                body_z: self.body_z,
                plan: &self.plan_paper,
                reference: &self.refs,
                disturbance_m_s2: self.rollout_disturbance,
                cos_tilt: self.lin.cos_tilt,
                attitude_time_constant_s: Some(0.05),
                thrust_law: self.law,
                weights: [[200.0, 1.0], [200.0, 1.0], [1000.0, 4.0]],
                lambda: 20.0,
                steps: 20,
                dt_s: 0.02,
                mass_kg: 1.0,
                gravity_m_s2: 9.8,
                limits: self.limits,
                closed_loop: closed.then_some(ClosedLoop {
                    plan: &self.plan_mpc,
                    predicted: &self.predicted,
                    gains: self.gains,
                    form: self.form,
                }),
            }
        }
    }

    /// The closed-loop cases: the 5 m start (the plan at the tilt limit), a wind step off the
    /// helix with the estimate lagging the force, and a climb at the ceiling.
    fn closed_cases() -> Vec<ClosedCase> {
        vec![
            ClosedCase::new(
                0.0,
                (
                    Vector3::new(0.0, -5.0, 0.0),
                    -reference(0.0, 0, 0.02)[0].velocity_m_s,
                ),
                Vector3::z(),
                Vector3::zeros(),
                Vector3::zeros(),
            ),
            ClosedCase::new(
                3.0,
                (Vector3::new(0.3, -0.4, 0.1), Vector3::new(-0.5, 0.2, 0.0)),
                Vector3::new(0.3, -0.1, 1.0),
                Vector3::new(-4.0, 3.0, -1.5),
                Vector3::new(-5.0, 4.0, -2.0),
            ),
            ClosedCase::new(
                1.0,
                (Vector3::new(0.5, -1.5, -1.0), Vector3::new(0.0, 0.5, -0.5)),
                Vector3::new(0.2, 0.4, 1.0),
                Vector3::new(1.0, 0.0, -2.0),
                Vector3::new(1.0, 0.0, -2.0),
            ),
        ]
    }

    /// GIVEN the tuned set's MPC solved at the closed-loop cases and its closed-loop rollout
    /// fitness (the plan plus the MPC's own feedback gain on the deviation from its
    /// prediction, 20 steps)
    /// WHEN the swarm of the tuned set (10 particles, 8 iterations) minimises it over
    /// ±(0.15, 0.15, 1.5 N)
    /// THEN its answer is within 2 % of the improvement over Δu = 0 that a brute-force grid
    /// (41³ points over the same box) finds, or better than the grid.
    #[test]
    fn pso_reaches_the_grid_minimum_of_the_closed_loop_rollout_fitness() {
        let hi = [0.15, 0.15, 1.5];
        let lo = hi.map(|x: f64| -x);
        for (case, c) in closed_cases().iter().enumerate() {
            let problem = c.problem(true);
            let mut pso = paper_swarm(1);
            let res = pso.optimise(&lo, &hi, None, |du| problem.fitness(du));
            let (grid_min, f0) = grid_minimum(|du| problem.fitness(du), &lo, &hi);
            let gain = f0 - grid_min;
            assert!(gain > 0.0, "case {case}: the grid finds no improvement");
            assert!(
                res.fitness <= grid_min + 0.02 * gain,
                "case {case}: PSO {} vs grid {grid_min} (f(0) = {f0})",
                res.fitness
            );
        }
    }

    /// GIVEN the open-loop rollouts of the closed-loop cases (the tuned set's lagged tilt and
    /// thrust law, and the paper's commanded tilt)
    /// WHEN a thrust-only candidate is scored on the attitude path computed once
    /// THEN its fitness is the full rollout's to the bit; a candidate that tilts, and a
    /// closed-loop rollout, get no path.
    #[test]
    fn thrust_only_candidates_score_the_same_on_the_shared_attitude_path() {
        let mut path = Vec::new();
        for c in closed_cases() {
            c.problem(true).thrust_only_path(&mut path);
            assert!(path.is_empty(), "a closed-loop rollout has no shared path");
            for law in [c.law, ThrustLaw::CommandedTilt] {
                let problem = RolloutProblem {
                    thrust_law: law,
                    ..c.problem(false)
                };
                problem.thrust_only_path(&mut path);
                assert_eq!(path.len(), 20);
                for k in -15..=15 {
                    let du = [0.0, -0.0, 0.1 * f64::from(k)];
                    let (full, shared) =
                        (problem.fitness(&du), problem.fitness_on_path(&du, &path));
                    assert_eq!(full.to_bits(), shared.to_bits(), "{law:?} du {du:?}");
                }
                let tilting = [0.05, 0.0, 0.3];
                assert_eq!(
                    problem.fitness(&tilting).to_bits(),
                    problem.fitness_on_path(&tilting, &path).to_bits()
                );
                assert_ne!(problem.fitness(&tilting), problem.fitness(&[0.0, 0.0, 0.3]));
            }
        }
    }

    /// GIVEN the MPC's plan made with an estimate that lags the force (the rollout's external
    /// acceleration is 1, 1 and 0.5 m/s² beyond the MPC's, the wind case off the helix)
    /// WHEN the rollout continues after the first step with the MPC's re-planning (closed
    /// loop) or with its plan as solved (open loop)
    /// THEN the closed-loop rollout ends nearer the MPC's predicted position (the feedback
    /// repairs the mismatch the plan does not know of), scores Δu = 0 better, and the
    /// swarm's correction on it is smaller: what the open-loop fitness pays the correction
    /// for, the re-planning does.
    #[test]
    fn closed_loop_rollout_repairs_a_mismatch_the_open_loop_plan_keeps() {
        let c = &closed_cases()[1];
        let (closed, open) = (c.problem(true), c.problem(false));
        let end = |p: &RolloutProblem| {
            let mut last = Vector3::zeros();
            p.simulate(&[0.0; 3], |_, q| last = *q);
            last
        };
        let want = c.predicted[19].position_m;
        let (dc, dopen) = ((end(&closed) - want).norm(), (end(&open) - want).norm());
        assert!(
            dc < 0.75 * dopen,
            "closed {dc} m, open {dopen} m off the prediction"
        );
        assert!(closed.fitness(&[0.0; 3]) < open.fitness(&[0.0; 3]));
        let hi = [0.15, 0.15, 1.5];
        let lo = hi.map(|x: f64| -x);
        let norm = |p: &RolloutProblem| {
            let r = paper_swarm(1).optimise(&lo, &hi, None, |du| p.fitness(du));
            (r.best[0] / hi[0])
                .hypot(r.best[1] / hi[1])
                .hypot(r.best[2] / hi[2])
        };
        let (nc, no) = (norm(&closed), norm(&open));
        assert!(
            nc < no,
            "closed-loop correction {nc} (of the bound) vs open loop {no}"
        );
    }

    /// GIVEN a fitness whose best Δu in the box improves on Δu = 0 by 5 %
    /// WHEN the compensator runs with an acceptance margin of 10 %, of 2 % and without one
    /// THEN with 10 % no correction is applied (and the stats say so), with 2 % and without a
    /// margin the swarm's answer is.
    #[test]
    fn acceptance_margin_applies_only_a_large_enough_predicted_improvement() {
        let cfg = PsoConfig {
            particles: 10,
            iterations: 8,
            inertia_start: 0.9,
            inertia_end: 0.4,
            c1: 0.8,
            c2: 0.8,
            lambda0: 0.7,
            delta_u_bound: [0.05, 0.05, 0.5],
            seed: 1,
            rollout: None,
        };
        let centre = [0.02, -0.01, 0.2];
        let c2: f64 = centre.iter().map(|c| c * c).sum();
        // f(0) = 1, f(centre) = 0.95
        let f = |du: &[f64; 3]| {
            let d2: f64 = du.iter().zip(centre).map(|(d, c)| (d - c) * (d - c)).sum();
            1.0 + (d2 - c2) * 0.05 / c2
        };
        for (margin, applied) in [(Some(0.1), false), (Some(0.02), true), (None, true)] {
            let mut comp = Compensator::new(&cfg);
            let mut u = [0.1, 0.2, 9.8];
            let mut stats = StepStats {
                qp_iterations: 0,
                qp_path: None,
                pso_best_fitness: f64::NAN,
                delta_u: [0.0; 3],
            };
            comp.compensate(&mut u, &mut stats, margin, f);
            let moved = (u[0] - 0.1).hypot(u[1] - 0.2).hypot(u[2] - 9.8);
            if applied {
                assert!(moved > 0.1, "{margin:?}: {u:?}");
                assert!(stats.pso_best_fitness < 0.96, "{margin:?}: {stats:?}");
            } else {
                assert_eq!(u, [0.1, 0.2, 9.8], "{margin:?}");
                assert_eq!(stats.delta_u, [0.0; 3]);
                assert_eq!(stats.pso_best_fitness, 1.0);
            }
        }
    }

    #[test]
    fn rollout_with_no_limit_active_and_no_disturbance_barely_corrects() {
        // GIVEN the vehicle on the reference with the reference's own inputs as the plan
        // THEN the best correction is small (the rollout agrees with the plan).
        let dt = 0.02;
        let refs = reference(1.0, 10, dt);
        let limits = rollout_limits();
        let z0 = (refs[0].acceleration_m_s2 + Vector3::new(0.0, 0.0, 9.8)).normalize();
        // the plan's U1 is rescaled by cos(tilt_k)/cos(tilt_cmd) when applied
        let plan: Vec<[f64; 3]> = refs[..10]
            .iter()
            .map(|r| {
                let f = r.acceleration_m_s2 + Vector3::new(0.0, 0.0, 9.8);
                let z = f.normalize();
                [z.x, z.y, f.norm() * z.z / z0.z]
            })
            .collect();
        let problem = RolloutProblem {
            position_m: refs[0].position_m,
            velocity_m_s: refs[0].velocity_m_s,
            body_z: z0,
            plan: &plan,
            reference: &refs,
            disturbance_m_s2: Vector3::zeros(),
            cos_tilt: z0.z,
            thrust_law: ThrustLaw::CommandedTilt,
            attitude_time_constant_s: None,
            weights: [[40.0, 1.0]; 3],
            lambda: 1.0,
            steps: 10,
            dt_s: dt,
            mass_kg: 1.0,
            gravity_m_s2: 9.8,
            limits,
            closed_loop: None,
        };
        let mut pso = paper_swarm(3);
        let res = pso.optimise(&[-0.15, -0.15, -1.5], &[0.15, 0.15, 1.5], None, |du| {
            problem.fitness(du)
        });
        assert!(
            problem.fitness(&[0.0; 3]) < 1e-3,
            "{}",
            problem.fitness(&[0.0; 3])
        );
        assert!(res.best.iter().all(|d| d.abs() < 0.05), "{:?}", res.best);
    }
}

//! Linear MPC of the paper's section 3.2.2 (eq. 23–34), decoupled into an altitude (z)
//! and a horizontal (xy) subsystem, re-linearised every step and solved with Clarabel.
//!
//! # Model (our reading of eq. 23–29)
//! Per axis a ∈ {x, y, z} the state of eq. (23) is `e = [p̃, ṽ, ∫p̃ dt]` with
//! `p̃ = p − p_r`, `ṽ = v − v_r`. Euler discretisation with period Δt (eq. 24, 27, 28):
//! ```text
//!   A = [[1, Δt, 0], [0, 1, 0], [Δt, 0, 1]],   B_a = [0, Δt b_a, 0]ᵀ
//!   b_x = b_y = U1_k / m   (eq. 29, input ũx = ux − uxr, ũy = uy − uyr, dimensionless)
//!   b_z = cos φ_k cos θ_k / m   (eq. 27, input ũz = U1 − U1r, N)
//! ```
//! `U1_k` is the thrust commanded at the previous step and `φ_k, θ_k` the measured attitude.
//! Reference inputs follow eq. (21): `uxr = m ẍr / U1_k`, `uyr = m ÿr / U1_k`,
//! `U1r = m (z̈r + g) / (cos θ_k cos φ_k)`, evaluated at every preview sample.
//! The reference preview is in general not an exact Euler trajectory; its one-step residual
//! `δ_i = [p_r,i+1 − p_r,i − Δt v_r,i,  v_r,i+1 − v_r,i − Δt a_r,i, 0]` enters as the known
//! affine term `e_{i+1} = A e_i + B ũ_i − δ_i`, so the predicted error is exactly the
//! error with respect to the preview samples. Subtracting the reference like this is the
//! same as the paper's deviation vectors of eq. (32)–(33) (x̂ − x̂_r, û − û_r).
//!
//! # Cost (eq. 30, 34)
//! `J = Σ_{i=1..Np} e_iᵀ Q e_i + Σ_{c=0..Nu−1} R ũ_c²` per axis, with `Q = diag(q_pos,
//! q_vel, q_int)`; inputs after the control horizon are held (`ũ_i = ũ_{Nu−1}`, i >= Nu).
//!
//! # QP (condensed: states eliminated)
//! So the problem is a small SOCP (Clarabel handles cones natively).
//! Decision vector `[ũx_0..Nu−1, ũy_0..Nu−1, ũz_0..Nu−1, (s_x, s_y, s_z)]`: `3 Nu`
//! variables, plus 3 slacks when a speed limit is set. Constraints, all as `G x <= h`:
//! - thrust `min <= U1r_c + ũz_c <= max` (2 Nu rows),
//! - tilt: `‖(uxr_c + ũx_c, uyr_c + ũy_c)‖ <= sin(tilt_limit)`, the exact disc, as one
//!   3-dimensional second-order cone per control move (3 Nu rows) — an inscribed
//!   octagon (linear rows) lost 7.6 % of the tilt and made the wind case untrackable,
//! - optional speed `|v_r,i + ṽ_i| <= v_max + s_a`, i = 1..Np, with `s_a >= 0` penalised by
//!   `1e4 s + 1e3 s²` (exact penalty: equals the hard constraint whenever that is
//!   feasible, and keeps the QP feasible when it is not) (6 Np + 3 rows).
//!
//! The unconstrained optimum is eq. (34); the constrained one comes from the active-set
//! method or Clarabel ("What a step solves").
//!
//! # Feedback gain (ours; the PSO's closed-loop rollout)
//! Without active constraints the condensed optimum is linear in the initial error:
//! with the prediction `e_i = M_i U + Φ_i e_0 + (reference terms)`, `Φ_i = A^i`, and the
//! Hessian block `H = Σ_i M_iᵀ Q M_i + R I`, the optimum is
//! `U* = −H⁻¹ Σ_i M_iᵀ Q (Φ_i e_0 + …)`, so the first move the MPC applies is
//! `ũ_0 = −K e_0 + …` with `K` the first row of `H⁻¹ Σ_i M_iᵀ Q Φ_i` (per axis; over the
//! lag model's 4 states where it has them). [`Mpc::feedback_gains`] returns it: the MPC's
//! own re-planning, to first order, as a feedback law (used by `crate::psmc`'s closed-loop
//! rollout). With `N_u = N_p` it is the first gain of the finite-horizon Riccati recursion.
//!
//! # What a step solves
//! What does not change between steps is not rebuilt: the prediction matrices, the Hessian
//! blocks and their Cholesky factors depend only on each axis's input gain and are kept until
//! it changes (with specific-thrust inputs, never).
//!
//! Each step first tries the unconstrained optimum, `x = −P⁻¹ q` (eq. 34): `P` is block
//! diagonal, one positive definite block per axis, so that is one solve with each kept factor,
//! a few microseconds. If it satisfies every row and every cone (the speed slacks held at
//! their bound 0), it *is* the QP's optimum: with all multipliers zero (the slack rows' equal
//! to their linear cost, positive) it meets the KKT conditions of a convex problem exactly,
//! which an interior-point solve only approaches to its tolerance. Tracking a reference the
//! vehicle can fly, that is most steps.
//!
//! In a transient at the tilt limit or the thrust ceiling (and, with the paper's inputs, at
//! every step) the constraints that bind change little from one step to the next, and the
//! active-set method of [`crate::active_set`] starts from the previous step's: its active set,
//! multipliers and optimum, each one move on (the bound on move `c + 1` is this step's bound
//! on move `c`; the last one-step move and the move held to the horizon's end stay). Newton's
//! method on that set's KKT system settles in 2–10 iterations and returns the optimum only
//! with its certificate (stationary, feasible, multipliers nonnegative). Where there is no
//! step before to start from (the first step at a constraint) or it does not settle, Clarabel
//! solves the QP, its solver built once and its data overwritten in place each step (the
//! sparsity pattern and the cones are fixed), and its binding constraints and duals are the
//! next step's start. [`Mpc::set_qp_method`] selects the kept solver at every step or a new
//! one at every step (the cold path), as comparisons.
//!
//! # Offset-free extension (ours; the `tuned` parameter set)
//! Two additions make the prediction match the vehicle it controls; both default off, so
//! the paper's model above stays as it is.
//! - **Disturbance.** An estimate `d` of the external acceleration (m/s², from
//!   [`crate::observer`]) enters the steady-state target: the reference inputs become
//!   `uxr = m (ẍr − d_x) / U1_k`, `uyr = m (ÿr − d_y) / U1_k`,
//!   `U1r = m (z̈r + g − d_z) / (cos θ_k cos φ_k)`, so that `b_a u_r + d_a = a_r` at every
//!   preview sample, and the error dynamics are unchanged: an estimated constant force
//!   leaves no steady-state error (the integral state is then not needed).
//! - **Inner-loop lag** (`attitude_time_constant_s` = τ). The horizontal thrust direction
//!   follows its command as a first-order lag; the x and y error states gain the achieved
//!   input deviation `ũ_act = u_act − u_r`, measured at k from the body z axis:
//!   ```text
//!     ṗ̃ = ṽ,   ṽ̇ = b ũ_act,   ũ̇_act = (ũ − ũ_act)/τ − u̇_r
//!   ```
//!   discretised exactly (zero-order hold), `ε = e^{−Δt/τ}`, `h = Δt`:
//!   ```text
//!     A = [[1, h, 0, b(τh − τ²(1−ε))], [0, 1, 0, bτ(1−ε)], [h, 0, 1, 0], [0, 0, 0, ε]]
//!     B = [b(h²/2 − τh + τ²(1−ε)), b(h − τ(1−ε)), 0, 1 − ε]ᵀ
//!   ```
//!   and the reference residual, exact for the previewed acceleration held over a step,
//!   `δ = [p_r,i+1 − p_r,i − h v_r,i − ½h² a_r,i,  v_r,i+1 − v_r,i − h a_r,i,  0,
//!   u_r,i+1 − u_r,i]`: the last entry is the jerk of the reference (its acceleration
//!   previewed along the horizon) divided by `b`. The z axis keeps the paper's model: the
//!   thrust magnitude follows its command within the motors' 5 ms, a quarter of a step.
//!
//! # Specific-thrust inputs (ours; `inputs = "specific-thrust"`, the `tuned` set)
//! The paper's inputs make the model wrong exactly where it matters, in the transient: the
//! horizontal acceleration is `U1 ux / m`, and with the vertical acceleration held
//! (`U1 = m (z̈ + g) / cos(tilt)`) it is `(z̈ + g) tan(tilt)`, so the gain `b_x = U1_k / m`
//! frozen at the measured tilt is 2.4× too small for a plan that tilts from level to 65°,
//! and too large on the way back. Planning the thrust vector per unit mass
//! `f = T z_B / m` instead (m/s², world frame) makes the translational model linear and
//! exact, `a = f − g e3 + d`, for every axis with the same `b_a = 1` — no
//! re-linearisation, the Hessian the same at every step — and the limits exact convex cones:
//! ```text
//!   tilt:    ‖(f_x, f_y)‖ <= tan(tilt_limit) f_z      (a 3-dimensional second-order cone)
//!   ceiling: ‖(f_x, f_y, f_z)‖ <= T_max / m           (a 4-dimensional second-order cone)
//!   floor:   f_z >= T_min / m                          (linear; sufficient for ‖f‖ >= T_min/m)
//! ```
//! The reference inputs are `f_r = a_r + g e3 − d`. With the inner-loop lag the lag state is
//! the horizontal specific thrust, measured at k as `U1_k z_B,xy / m`; the vertical one is
//! delivered at once if the controller sets the thrust for the tilt the attitude will have
//! during the coming period (`crate::psmc`, "Thrust"). [`Mpc::thrust_inputs`] turns a
//! planned `f` into the paper's `[ux, uy, U1]` form for the compensator and the output.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use nalgebra::{Cholesky, DMatrix, DVector, Dyn, Matrix3, Vector3};
use serde::Deserialize;

use crate::active_set::{ConicQp, Rows};
use crate::config::{ConfigError, all_in_range, in_range};
use crate::law::LawTable;
use crate::types::{ReferenceSample, VehicleModel};

mod condense;
mod constraints;
mod solve;

use condense::Condensed;
use constraints::Built;
pub use constraints::{ConeBlock, CooMatrix, QpData, RowKind};
use solve::SolverCache;
#[cfg(test)]
pub(crate) use solve::tight_clarabel_settings;

/// `[outer.mpc]`: the linear MPC of eq. (23)–(34).
///
/// Per axis the state of eq. (23) is `[p̃, ṽ, ∫p̃ dt]` (position error m, velocity error m/s,
/// integral of the position error m·s). The paper's `Qz = diag(40, 1)` has two entries for
/// three states and `Qxy = diag(40, 40, 1, 1)` four for six; we read them as weights on
/// (position, velocity) error — `q_z_diag = [z̃, ż̃]`, `q_xy_diag = [x̃, ỹ, ẋ̃, ẏ̃]` — and give
/// the integral states their own weights `q_z_integral`, `q_xy_integral` (0 disables
/// integral action: the integral state then has no influence on the optimum).
#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct MpcConfig {
    /// Prediction horizon N_p in steps of the outer-loop dt, 1 ..= 100.
    pub prediction_horizon: usize,
    /// Control horizon N_u (free input moves; the last is held to N_p), 1 ..= N_p.
    pub control_horizon: usize,
    /// z-subsystem state weights [z̃ (1/m²), ż̃ (s²/m²)], each >= 0, position > 0.
    pub q_z_diag: [f64; 2],
    /// Weight of the z integral state ∫z̃ dt (1/(m s)²), >= 0.
    pub q_z_integral: f64,
    /// z input weight, > 0: on Ũ1 = U1 − U1r (1/N²) with the paper's inputs, on the vertical
    /// specific thrust (1/(m/s²)²) with `inputs = "specific-thrust"`.
    pub r_z: f64,
    /// xy state weights [x̃, ỹ (1/m²), ẋ̃, ẏ̃ (s²/m²)], each >= 0, positions > 0.
    pub q_xy_diag: [f64; 4],
    /// Weight of the x and y integral states (1/(m s)²), >= 0.
    pub q_xy_integral: f64,
    /// xy input weights on ũx, ũy, each > 0: dimensionless inputs (eq. 18–19) with the
    /// paper's inputs, 1/(m/s²)² with `inputs = "specific-thrust"` (see [`MpcInputs`]).
    pub r_xy_diag: [f64; 2],
    /// Anti-windup bound on each integral state |∫p̃ dt|, m·s, >= 0.
    pub integral_limit_m_s: f64,
    /// Optional per-axis speed limit |v_i| <= max_speed_m_s over the prediction horizon,
    /// m/s, > 0. Imposed as an exact-penalty soft constraint (the QP stays feasible).
    pub max_speed_m_s: Option<f64>,
    /// Time constant τ of the closed inner (attitude) loop as the prediction model sees it,
    /// s, [0.001, 1]: the horizontal thrust direction follows its command as a first-order
    /// lag, `u̇_act = (u_cmd − u_act) / τ` (module docs of [`crate::mpc`]). Absent: the
    /// paper's model, in which the commanded attitude is reached at once.
    pub attitude_time_constant_s: Option<f64>,
    /// What the MPC plans (see [`MpcInputs`]). Absent: the paper's inputs, eq. (27)/(29).
    pub inputs: Option<MpcInputs>,
}

/// The MPC's input variables (module docs of [`crate::mpc`], "Specific-thrust inputs").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum MpcInputs {
    /// The paper's (eq. 18–19, 27, 29): the horizontal components (ux, uy) of the thrust
    /// direction and the collective thrust U1, the model linearised at the previous thrust
    /// and the measured tilt.
    ThrustDirection,
    /// The thrust vector per unit mass `f = T z_B / m` (m/s²), world frame: the translational
    /// model is then linear and exact (`a = f − g e3 + d`), the tilt limit a cone
    /// `|f_xy| <= tan(tilt_limit) f_z` and the thrust ceiling a cone `|f| <= T_max / m`.
    SpecificThrust,
}

impl LawTable for MpcConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=100).contains(&self.prediction_horizon) {
            return Err(ConfigError::new(
                "mpc.prediction_horizon",
                self.prediction_horizon,
                "1 ..= 100",
            ));
        }
        if !(1..=self.prediction_horizon).contains(&self.control_horizon) {
            return Err(ConfigError::new(
                "mpc.control_horizon",
                self.control_horizon,
                "1 ..= prediction_horizon",
            ));
        }
        all_in_range("mpc.q_z_diag", &self.q_z_diag, 0.0, 1e6, false)?;
        in_range("mpc.q_z_diag", self.q_z_diag[0], 0.0, 1e6, true).map_err(|_| {
            ConfigError::new(
                "mpc.q_z_diag",
                self.q_z_diag,
                "position weight (first) in (0, 1e6], velocity in [0, 1e6]",
            )
        })?;
        in_range("mpc.q_z_integral", self.q_z_integral, 0.0, 1e6, false)?;
        in_range("mpc.r_z", self.r_z, 0.0, 1e6, true)?;
        all_in_range("mpc.q_xy_diag", &self.q_xy_diag, 0.0, 1e6, false)?;
        if !(self.q_xy_diag[0] > 0.0 && self.q_xy_diag[1] > 0.0) {
            return Err(ConfigError::new(
                "mpc.q_xy_diag",
                self.q_xy_diag,
                "position weights (first two) in (0, 1e6], velocity in [0, 1e6]",
            ));
        }
        in_range("mpc.q_xy_integral", self.q_xy_integral, 0.0, 1e6, false)?;
        all_in_range("mpc.r_xy_diag", &self.r_xy_diag, 0.0, 1e6, true)?;
        in_range(
            "mpc.integral_limit_m_s",
            self.integral_limit_m_s,
            0.0,
            1e3,
            false,
        )?;
        if let Some(v) = self.max_speed_m_s {
            in_range("mpc.max_speed_m_s", v, 0.0, 100.0, true)?;
        }
        if let Some(v) = self.attitude_time_constant_s {
            in_range("mpc.attitude_time_constant_s", v, 0.001, 1.0, false)?;
        }
        Ok(())
    }
}

/// Linear penalty on the speed-limit slack (exact-penalty weight).
pub const SPEED_SLACK_LINEAR: f64 = 1.0e4;
/// Quadratic penalty on the speed-limit slack.
pub const SPEED_SLACK_QUADRATIC: f64 = 1.0e3;

/// Operating point of the re-linearisation (eq. 27, 29).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Linearisation {
    /// Thrust U1_k the xy input gain is evaluated at, N (> 0).
    pub thrust_n: f64,
    /// cos φ_k cos θ_k of the measured attitude (> 0).
    pub cos_tilt: f64,
}

/// One MPC problem: the current error state and the reference preview.
#[derive(Debug, Clone, Copy)]
pub struct MpcProblem<'a> {
    /// Error state per axis [x, y, z], each `[p̃ (m), ṽ (m/s), ∫p̃ dt (m s)]` (eq. 23).
    pub error0: [Vector3<f64>; 3],
    /// Reference samples `[0] = t_k` .. `[Np] = t_k + Np Δt` (at least Np + 1).
    pub reference: &'a [ReferenceSample],
    /// Operating point.
    pub lin: Linearisation,
    /// Estimated external acceleration, world frame, m/s² (zero: the paper's model).
    pub disturbance_m_s2: Vector3<f64>,
    /// Measured horizontal components (ux, uy) of the body z axis: the initial achieved
    /// input of the inner-loop lag model (unused without `attitude_time_constant_s`).
    pub tilt_inputs: [f64; 2],
}

/// Result of one MPC solve.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcSolution {
    /// `Solved` for an optimum (of any [`QpPath`]), else Clarabel's status; only `Solved`
    /// counts as a solution.
    pub status: SolverStatus,
    /// Interior-point iterations (0 when the unconstrained optimum or the active-set method
    /// settled the QP).
    pub iterations: u32,
    /// How the QP was solved (for a solve that failed: the way asked for).
    pub path: QpPath,
    /// Optimal input deviations ũ_c, c = 0..Nu−1, as [ũx, ũy, ũz] (−, −, N).
    pub delta_inputs: Vec<[f64; 3]>,
    /// Absolute inputs [ux, uy, U1] over the prediction horizon i = 0..Np−1 (eq. 37–38
    /// with Δu = 0): `u_i = u_r,i + ũ_{min(i, Nu−1)}`.
    pub plan: Vec<[f64; 3]>,
    /// Reference inputs [uxr, uyr, U1r] of eq. (21) at i = 0..Np−1.
    pub reference_inputs: Vec<[f64; 3]>,
    /// Predicted error states per axis at i = 1..Np.
    pub predicted_errors: Vec<[Vector3<f64>; 3]>,
    /// Predicted achieved input deviation `ũ_act` of the inner-loop lag model per
    /// horizontal axis [x, y] at i = 1..Np, in this MPC's input units (zeros without the
    /// lag model; module docs, "Offset-free extension").
    pub predicted_lag: Vec<[f64; 2]>,
    /// QP objective `½ xᵀ P x + qᵀ x` (without the constant term).
    pub objective: f64,
}

/// How [`Mpc::solve`] solves its QP (module docs, "What a step solves").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum QpMethod {
    /// The unconstrained optimum where it meets every constraint (then it is the QP's
    /// optimum), else the active-set method of [`crate::active_set`] from the previous
    /// step's active set, else Clarabel's kept solver: what the controller runs.
    #[default]
    ActiveSet,
    /// Clarabel's kept solver at every step, its data updated in place.
    Kept,
    /// A new Clarabel solver at every step: the cold path the controller bench compares
    /// against.
    Cold,
}

/// How one step's QP was solved.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum QpPath {
    /// The unconstrained optimum, which met every constraint (no interior-point iterations).
    Unconstrained,
    /// The active-set method, hot-started from the previous step's active set.
    ActiveSet,
    /// Clarabel's kept solver.
    Kept,
    /// A new Clarabel solver.
    Cold,
}

/// An MPC's input variables and the vehicle constants that convert them
/// ([`Mpc::input_form`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputForm {
    /// The input variables.
    pub inputs: MpcInputs,
    /// Mass, kg.
    pub mass_kg: f64,
    /// Thrust floor, N.
    pub min_thrust_n: f64,
}

impl InputForm {
    /// [`Mpc::thrust_inputs`] with the measured `cos_tilt` the paper's U1 refers to.
    pub fn thrust_inputs(&self, u: &[f64; 3], cos_tilt: f64) -> [f64; 3] {
        match self.inputs {
            MpcInputs::ThrustDirection => *u,
            MpcInputs::SpecificThrust => {
                let norm = (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt();
                if !(norm > 0.0 && u[2] > 0.0) {
                    // not a thrust the vehicle can give: the floor of the QP excludes it,
                    // so only a caller's own input gets here; no tilt, the floor thrust
                    return [0.0, 0.0, self.min_thrust_n / cos_tilt];
                }
                [u[0] / norm, u[1] / norm, self.mass_kg * u[2] / cos_tilt]
            }
        }
    }

    /// The achieved horizontal input of the inner-loop lag model (module docs,
    /// "Offset-free extension") for the body z axis `body_z` under the collective
    /// `thrust_n`: the tilt components themselves with the paper's inputs, the horizontal
    /// specific thrust `thrust_n z_B,xy / m` with specific-thrust inputs.
    pub fn achieved(&self, thrust_n: f64, body_z: &Vector3<f64>) -> [f64; 2] {
        let scale = match self.inputs {
            MpcInputs::ThrustDirection => 1.0,
            MpcInputs::SpecificThrust => thrust_n / self.mass_kg,
        };
        [scale * body_z.x, scale * body_z.y]
    }
}

/// The condensed MPC (see the module docs). Construct once, call [`Mpc::solve`] each step.
#[derive(Debug, Clone)]
pub struct Mpc {
    np: usize,
    nu: usize,
    dt_s: f64,
    mass_kg: f64,
    gravity_m_s2: f64,
    min_thrust_n: f64,
    max_thrust_n: f64,
    tilt_limit_rad: f64,
    q: [[f64; 3]; 3],
    r: [f64; 3],
    max_speed_m_s: Option<f64>,
    attitude_tau_s: Option<f64>,
    inputs: MpcInputs,
    settings: DefaultSettings<f64>,
    condensed: [Option<Condensed>; 3],
    method: QpMethod,
    solver: SolverCache,
    /// The constraints that bound the previous step's optimum (one flag per constraint of
    /// [`crate::active_set::ConicQp`]; empty before the first solve): where the active-set
    /// method starts.
    active: Vec<bool>,
    /// The multipliers of the previous step's optimum, one per constraint (zero where it
    /// does not bind).
    multipliers: Vec<f64>,
    /// The previous step's optimum: its absolute moves `u_r,c + ũ_c` and the speed slacks.
    previous: Option<(Vec<[f64; 3]>, Vec<f64>)>,
}

impl Mpc {
    /// Builds the MPC. `tilt_limit_rad` in (0, π/2), `dt_s` the prediction period.
    pub fn new(cfg: &MpcConfig, model: &VehicleModel, tilt_limit_rad: f64, dt_s: f64) -> Self {
        // Presolve off and structural zeros kept: what Clarabel's data updates need. The QP
        // has no infinite bounds, so presolve would not change it anyway. Equilibration off:
        // a kept solver would keep the first step's scaling, and on this QP Ruiz scaling costs
        // iterations rather than saving them (`rig bench controllers`, tuned helix: p50 7
        // iterations without it, 10 with it on a new solver and 15 with it on a kept one).
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .input_sparse_dropzeros(false)
            .equilibrate_enable(false)
            .build()
            .unwrap_or_else(|_| DefaultSettings {
                verbose: false,
                presolve_enable: false,
                input_sparse_dropzeros: false,
                equilibrate_enable: false,
                ..DefaultSettings::default()
            });
        Self {
            np: cfg.prediction_horizon,
            nu: cfg.control_horizon,
            dt_s,
            mass_kg: model.mass_kg,
            gravity_m_s2: model.gravity_m_s2,
            min_thrust_n: model.min_thrust_n,
            max_thrust_n: model.max_thrust_n,
            tilt_limit_rad,
            q: [
                [cfg.q_xy_diag[0], cfg.q_xy_diag[2], cfg.q_xy_integral],
                [cfg.q_xy_diag[1], cfg.q_xy_diag[3], cfg.q_xy_integral],
                [cfg.q_z_diag[0], cfg.q_z_diag[1], cfg.q_z_integral],
            ],
            r: [cfg.r_xy_diag[0], cfg.r_xy_diag[1], cfg.r_z],
            max_speed_m_s: cfg.max_speed_m_s,
            attitude_tau_s: cfg.attitude_time_constant_s,
            inputs: cfg.inputs.unwrap_or(MpcInputs::ThrustDirection),
            settings,
            condensed: [None, None, None],
            method: QpMethod::ActiveSet,
            solver: SolverCache::default(),
            active: Vec::new(),
            multipliers: Vec::new(),
            previous: None,
        }
    }

    /// Prediction horizon N_p.
    pub fn prediction_horizon(&self) -> usize {
        self.np
    }

    /// Control horizon N_u.
    pub fn control_horizon(&self) -> usize {
        self.nu
    }

    /// Optional per-axis speed limit, m/s.
    pub fn max_speed(&self) -> Option<f64> {
        self.max_speed_m_s
    }

    /// Number of QP variables: 3 N_u (+3 slacks with a speed limit).
    pub fn num_variables(&self) -> usize {
        3 * self.nu + if self.max_speed_m_s.is_some() { 3 } else { 0 }
    }

    /// Number of constraint rows: 2 N_u thrust rows + 3 N_u second-order-cone rows
    /// (specific thrust: N_u floor rows + 3 N_u + 4 N_u cone rows) (+6 N_p + 3 with a speed
    /// limit).
    pub fn num_constraints(&self) -> usize {
        let per_move = match self.inputs {
            MpcInputs::ThrustDirection => 5,
            MpcInputs::SpecificThrust => 8,
        };
        per_move * self.nu
            + if self.max_speed_m_s.is_some() {
                6 * self.np + 3
            } else {
                0
            }
    }

    /// State-transition matrix A of eq. (27)/(28) for one axis.
    pub fn a_matrix(&self) -> Matrix3<f64> {
        let dt = self.dt_s;
        Matrix3::new(1.0, dt, 0.0, 0.0, 1.0, 0.0, dt, 0.0, 1.0)
    }

    /// Input gains b_a per axis [x, y, z] (acceleration per unit input) at `lin`.
    pub fn input_gains(&self, lin: &Linearisation) -> [f64; 3] {
        match self.inputs {
            MpcInputs::ThrustDirection => {
                let bxy = lin.thrust_n / self.mass_kg;
                [bxy, bxy, lin.cos_tilt / self.mass_kg]
            }
            MpcInputs::SpecificThrust => [1.0; 3],
        }
    }

    /// The input variables this MPC plans.
    pub fn inputs(&self) -> MpcInputs {
        self.inputs
    }

    /// An input `u` of this MPC (a plan entry, a reference input) in the paper's form
    /// `[ux, uy, U1]` with U1 "computed at `lin.cos_tilt`" (the controller delivers the
    /// vertical thrust `U1 cos_tilt`). The identity for the paper's inputs; for specific
    /// thrust `f`, `(ux, uy) = f_xy / ‖f‖` and `U1 = m f_z / cos_tilt`, so that delivered at
    /// the commanded tilt the thrust is `m ‖f‖`.
    pub fn thrust_inputs(&self, u: &[f64; 3], lin: &Linearisation) -> [f64; 3] {
        self.input_form().thrust_inputs(u, lin.cos_tilt)
    }

    /// What turns this MPC's inputs into the paper's form and measures the lag model's
    /// achieved input, detached from the MPC (a `Copy` value a rollout can carry).
    pub fn input_form(&self) -> InputForm {
        InputForm {
            inputs: self.inputs,
            mass_kg: self.mass_kg,
            min_thrust_n: self.min_thrust_n,
        }
    }

    /// State weights diag(Q) per axis [x, y, z] as [pos, vel, int].
    pub fn state_weights(&self) -> [[f64; 3]; 3] {
        self.q
    }

    /// Input weights R per axis [x, y, z].
    pub fn input_weights(&self) -> [f64; 3] {
        self.r
    }

    /// Reference inputs of eq. (21) for one reference sample, with the estimated external
    /// acceleration `d` (m/s²) taken out (module docs, "Offset-free extension"; `d = 0` is
    /// eq. 21 as the paper gives it).
    pub fn reference_input(
        &self,
        r: &ReferenceSample,
        lin: &Linearisation,
        d: &Vector3<f64>,
    ) -> [f64; 3] {
        let m = self.mass_kg;
        let f = r.acceleration_m_s2 + Vector3::new(0.0, 0.0, self.gravity_m_s2) - d;
        match self.inputs {
            MpcInputs::ThrustDirection => [
                m * f.x / lin.thrust_n,
                m * f.y / lin.thrust_n,
                m * f.z / lin.cos_tilt,
            ],
            MpcInputs::SpecificThrust => [f.x, f.y, f.z],
        }
    }

    /// The inner-loop time constant τ of the prediction model, s (`None`: the paper's model).
    pub fn attitude_time_constant(&self) -> Option<f64> {
        self.attitude_tau_s
    }

    /// How the QP is solved from the next step on ([`QpMethod`]; the default
    /// [`QpMethod::ActiveSet`]). The others are the bench's and the tests' comparisons.
    pub fn set_qp_method(&mut self, method: QpMethod) {
        self.method = method;
        self.solver = SolverCache::default();
    }

    /// Sets Clarabel's interior-point iteration budget per solve (default 200; values
    /// below 1 are raised to 1). A solve that runs out returns `MaxIterations`, which the
    /// controller treats as a failed solve (see [`crate::OuterStatus::SolverFallback`]).
    pub fn set_max_iterations(&mut self, max_iter: u32) {
        self.settings.max_iter = max_iter.max(1);
        self.solver = SolverCache::default();
    }

    /// Clarabel's iteration budget per solve.
    pub fn max_iterations(&self) -> u32 {
        self.settings.max_iter
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn helix(t: f64) -> ReferenceSample {
        let w = std::f64::consts::PI / 5.0;
        let (s, c) = (w * t).sin_cos();
        ReferenceSample {
            position_m: Vector3::new(5.0 * s, 5.0 * c, 0.5 * t),
            velocity_m_s: Vector3::new(5.0 * w * c, -5.0 * w * s, 0.5),
            acceleration_m_s2: Vector3::new(-5.0 * w * w * s, -5.0 * w * w * c, 0.0),
            yaw_rad: 0.0,
            yaw_rate_rad_s: 0.0,
        }
    }

    fn cfg(np: usize, nu: usize) -> MpcConfig {
        MpcConfig {
            prediction_horizon: np,
            control_horizon: nu,
            q_z_diag: [40.0, 1.0],
            q_z_integral: 0.5,
            r_z: 1.0,
            q_xy_diag: [40.0, 30.0, 1.0, 2.0],
            q_xy_integral: 0.7,
            r_xy_diag: [1.0, 1.5],
            integral_limit_m_s: 2.0,
            max_speed_m_s: None,
            attitude_time_constant_s: None,
            inputs: None,
        }
    }

    const WIDE: VehicleModel = VehicleModel {
        mass_kg: 1.0,
        gravity_m_s2: 9.8,
        min_thrust_n: 0.0,
        max_thrust_n: 1000.0,
    };

    /// Independent finite-horizon LQ with affine term by backward Riccati recursion, on the
    /// 3-state model ([`riccati_dyn`] in fixed sizes).
    fn riccati(
        a: &Matrix3<f64>,
        b: &Vector3<f64>,
        d: &[Vector3<f64>],
        q: &Matrix3<f64>,
        r: f64,
        e0: &Vector3<f64>,
    ) -> Vec<f64> {
        let dy = |v: &Vector3<f64>| DVector::from_column_slice(v.as_slice());
        let dm = |m: &Matrix3<f64>| DMatrix::from_column_slice(3, 3, m.as_slice());
        let d: Vec<DVector<f64>> = d.iter().map(dy).collect();
        riccati_dyn(&dm(a), &dy(b), &d, &dm(q), r, &dy(e0))
    }

    #[test]
    fn unconstrained_mpc_equals_riccati_lq() {
        // GIVEN Nu = Np and constraints far from active, THEN Clarabel's plan equals the
        // backward Riccati solution of the same affine LQ problem to 1e-6.
        let np = 20;
        let mut mpc = Mpc::new(&cfg(np, np), &WIDE, 80f64.to_radians(), 0.02);
        let refs: Vec<_> = (0..=np).map(|i| helix(1.3 + 0.02 * i as f64)).collect();
        let lin = Linearisation {
            thrust_n: 10.4,
            cos_tilt: 0.95,
        };
        let e0 = [
            Vector3::new(0.04, -0.02, 0.05),
            Vector3::new(-0.03, 0.04, -0.3),
            Vector3::new(0.1, 0.05, 0.02),
        ];
        let sol = mpc.solve(&MpcProblem {
            error0: e0,
            reference: &refs,
            lin,
            disturbance_m_s2: Vector3::zeros(),
            tilt_inputs: [0.0; 2],
        });
        assert_eq!(sol.status, SolverStatus::Solved);
        let b = mpc.input_gains(&lin);
        for a in 0..3 {
            let d: Vec<_> = (0..np)
                .map(|i| mpc.reference_residual(&refs[i], &refs[i + 1], a))
                .collect();
            let qd = Matrix3::from_diagonal(&Vector3::from(mpc.state_weights()[a]));
            let bv = Vector3::new(0.0, 0.02 * b[a], 0.0);
            let u = riccati(
                &mpc.a_matrix(),
                &bv,
                &d,
                &qd,
                mpc.input_weights()[a],
                &e0[a],
            );
            for (i, ui) in u.iter().enumerate() {
                let got = sol.delta_inputs[i][a];
                assert!((got - ui).abs() < 1e-6, "axis {a} step {i}: {got} vs {ui}");
            }
        }
    }

    #[test]
    fn move_blocked_mpc_equals_batch_least_squares() {
        // GIVEN Nu < Np, THEN the plan equals the dense batch least-squares optimum.
        let (np, nu) = (30, 6);
        let mut mpc = Mpc::new(&cfg(np, nu), &WIDE, 80f64.to_radians(), 0.02);
        let refs: Vec<_> = (0..=np).map(|i| helix(0.4 + 0.02 * i as f64)).collect();
        let lin = Linearisation {
            thrust_n: 9.9,
            cos_tilt: 1.0,
        };
        let e0 = [
            Vector3::new(0.1, 0.1, 0.0),
            Vector3::new(-0.2, 0.0, 0.1),
            Vector3::new(0.05, -0.1, 0.0),
        ];
        let sol = mpc.solve(&MpcProblem {
            error0: e0,
            reference: &refs,
            lin,
            disturbance_m_s2: Vector3::zeros(),
            tilt_inputs: [0.0; 2],
        });
        assert_eq!(sol.status, SolverStatus::Solved);
        let b = mpc.input_gains(&lin);
        let am = mpc.a_matrix();
        for a in 0..3 {
            // stack e_i = Σ ... by simulating unit inputs (superposition)
            let sim = |u: &[f64]| {
                let mut e = e0[a];
                let mut out = Vec::new();
                for i in 0..np {
                    let ui = u[i.min(nu - 1)];
                    e = am * e
                        + Vector3::new(0.0, 0.02 * b[a] * ui, 0.0)
                        + mpc.reference_residual(&refs[i], &refs[i + 1], a);
                    out.push(e);
                }
                out
            };
            let base = sim(&vec![0.0; nu]);
            let w = mpc.state_weights()[a].map(f64::sqrt);
            let rows = 3 * np + nu;
            let mut g = DMatrix::<f64>::zeros(rows, nu);
            let mut y = nalgebra::DVector::<f64>::zeros(rows);
            for c in 0..nu {
                let mut u = vec![0.0; nu];
                u[c] = 1.0;
                let col = sim(&u);
                for i in 0..np {
                    for s in 0..3 {
                        g[(3 * i + s, c)] = w[s] * (col[i][s] - base[i][s]);
                    }
                }
                g[(3 * np + c, c)] = mpc.input_weights()[a].sqrt();
            }
            for i in 0..np {
                for s in 0..3 {
                    y[3 * i + s] = -w[s] * base[i][s];
                }
            }
            let u = g.svd(true, true).solve(&y, 1e-14).unwrap();
            for c in 0..nu {
                let got = sol.delta_inputs[c][a];
                assert!(
                    (got - u[c]).abs() < 1e-6,
                    "axis {a} move {c}: {got} vs {}",
                    u[c]
                );
            }
        }
    }

    /// Finite-horizon LQ with affine term on a general model (backward Riccati recursion).
    fn riccati_dyn(
        a: &DMatrix<f64>,
        b: &DVector<f64>,
        d: &[DVector<f64>],
        q: &DMatrix<f64>,
        r: f64,
        e0: &DVector<f64>,
    ) -> Vec<f64> {
        let n = d.len();
        let mut p = q.clone();
        let mut pv = DVector::zeros(a.nrows());
        let mut gains = Vec::with_capacity(n);
        for i in (0..n).rev() {
            let s = r + (b.transpose() * &p * b)[0];
            let kk = (b.transpose() * &p * a) / s;
            let kf = (b.transpose() * (&p * &d[i] + &pv))[0] / s;
            let acl = a - b * &kk;
            let qi = if i == 0 {
                DMatrix::zeros(a.nrows(), a.ncols())
            } else {
                q.clone()
            };
            let p_new = qi + acl.transpose() * &p * &acl + kk.transpose() * r * &kk;
            let pv_new =
                acl.transpose() * (&p * (&d[i] - b * kf) + &pv) + kk.transpose() * (r * kf);
            gains.push((kk.transpose(), kf));
            p = p_new;
            pv = pv_new;
        }
        gains.reverse();
        let mut e = e0.clone();
        let mut u = Vec::with_capacity(n);
        for i in 0..n {
            let ui = -(gains[i].0.dot(&e)) - gains[i].1;
            u.push(ui);
            e = a * &e + b * ui + &d[i];
        }
        u
    }

    #[test]
    fn unconstrained_offset_free_mpc_with_the_attitude_lag_equals_riccati_lq() {
        for inputs in [MpcInputs::ThrustDirection, MpcInputs::SpecificThrust] {
            lag_mpc_equals_riccati_lq(inputs);
        }
    }

    fn lag_mpc_equals_riccati_lq(inputs: MpcInputs) {
        // GIVEN the inner-loop lag model, an estimated disturbance and a measured tilt, with
        // Nu = Np and no active constraint
        // WHEN the MPC solves
        // THEN its x and y moves equal the backward Riccati solution of the same LQ problem,
        // whose model is discretised here independently (matrix exponential of the
        // continuous lag system, disturbance as a second input) to 1e-6.
        let (np, tau, h) = (20, 0.05, 0.02);
        let mut c = cfg(np, np);
        c.attitude_time_constant_s = Some(tau);
        c.inputs = Some(inputs);
        let mut mpc = Mpc::new(&c, &WIDE, 80f64.to_radians(), h);
        let refs: Vec<_> = (0..=np).map(|i| helix(2.1 + h * i as f64)).collect();
        let lin = Linearisation {
            thrust_n: 10.4,
            cos_tilt: 0.95,
        };
        let dist = Vector3::new(1.5, -2.0, 0.7);
        let tilt_inputs = [0.08, -0.05];
        let e0 = [
            Vector3::new(0.04, -0.02, 0.05),
            Vector3::new(-0.03, 0.04, -0.3),
            Vector3::new(0.1, 0.05, 0.02),
        ];
        let sol = mpc.solve(&MpcProblem {
            error0: e0,
            reference: &refs,
            lin,
            disturbance_m_s2: dist,
            tilt_inputs,
        });
        assert_eq!(sol.status, SolverStatus::Solved);
        let b = mpc.input_gains(&lin);
        let ur: Vec<[f64; 3]> = refs
            .iter()
            .map(|r| mpc.reference_input(r, &lin, &dist))
            .collect();
        for a in 0..2 {
            // continuous [p, v, u_act] with inputs [u_cmd, d], exact discretisation
            let mut m5 = nalgebra::Matrix5::<f64>::zeros();
            m5[(0, 1)] = 1.0;
            m5[(1, 2)] = b[a];
            m5[(2, 2)] = -1.0 / tau;
            m5[(2, 3)] = 1.0 / tau;
            m5[(1, 4)] = 1.0;
            let ex = (m5 * h).exp();
            let phi = ex.fixed_view::<3, 3>(0, 0).into_owned();
            let gam = ex.fixed_view::<3, 1>(0, 3).into_owned();
            let ed = ex.fixed_view::<3, 1>(0, 4).into_owned();
            // error state [p~, v~, integral, u~_act]
            let mut am = DMatrix::<f64>::zeros(4, 4);
            let mut bm = DVector::<f64>::zeros(4);
            let map = [0usize, 1, 3];
            for (i, &si) in map.iter().enumerate() {
                for (j, &sj) in map.iter().enumerate() {
                    am[(si, sj)] = phi[(i, j)];
                }
                bm[si] = gam[i];
            }
            am[(2, 0)] = h;
            am[(2, 2)] = 1.0;
            let res: Vec<DVector<f64>> = (0..np)
                .map(|i| {
                    let xr = |k: usize| {
                        nalgebra::Vector3::new(
                            refs[k].position_m[a],
                            refs[k].velocity_m_s[a],
                            ur[k][a],
                        )
                    };
                    let r3 = phi * xr(i) + gam * ur[i][a] + ed * dist[a] - xr(i + 1);
                    DVector::from_column_slice(&[r3[0], r3[1], 0.0, r3[2]])
                })
                .collect();
            let w = mpc.state_weights()[a];
            let q = DMatrix::from_diagonal(&DVector::from_column_slice(&[w[0], w[1], w[2], 0.0]));
            // the achieved input now: the tilt itself, or the horizontal specific thrust
            let achieved = match inputs {
                MpcInputs::ThrustDirection => tilt_inputs[a],
                MpcInputs::SpecificThrust => lin.thrust_n / WIDE.mass_kg * tilt_inputs[a],
            };
            let e =
                DVector::from_column_slice(&[e0[a][0], e0[a][1], e0[a][2], achieved - ur[0][a]]);
            let u = riccati_dyn(&am, &bm, &res, &q, mpc.input_weights()[a], &e);
            for (i, ui) in u.iter().enumerate() {
                let got = sol.delta_inputs[i][a];
                assert!(
                    (got - ui).abs() < 1e-6,
                    "{inputs:?} axis {a} step {i}: {got} vs {ui}"
                );
            }
        }
    }

    #[test]
    fn feedback_gain_is_the_first_riccati_gain_without_move_blocking() {
        // GIVEN N_u = N_p (no move blocking), the paper's model and the lag model
        // WHEN the MPC's feedback gains are formed from its condensed QP
        // THEN each axis's gain equals the first gain of the backward Riccati recursion on the
        // same model and weights to 1e-8 (relative).
        for tau in [None, Some(0.05)] {
            let np = 20;
            let mut c = cfg(np, np);
            c.attitude_time_constant_s = tau;
            c.inputs = Some(MpcInputs::SpecificThrust);
            let mut mpc = Mpc::new(&c, &WIDE, 80f64.to_radians(), 0.02);
            let lin = Linearisation {
                thrust_n: 9.8,
                cos_tilt: 1.0,
            };
            let k = mpc.feedback_gains(&lin).unwrap();
            for (a, ka) in k.iter().enumerate() {
                let model = mpc.axis_model(a, 1.0);
                let n = model.b.len();
                let w = mpc.state_weights()[a];
                let mut qd = DVector::<f64>::zeros(n);
                qd.rows_mut(0, 3).copy_from(&DVector::from_column_slice(&w));
                let q = DMatrix::from_diagonal(&qd);
                let r = mpc.input_weights()[a];
                // backward Riccati: P_Np = Q, K_i = (R + BᵀPB)⁻¹ BᵀPA, P_i = Q + AᵀP(A − BK)
                let mut pm = q.clone();
                let mut gain = nalgebra::RowDVector::<f64>::zeros(n);
                for i in (0..np).rev() {
                    let s = r + (model.b.transpose() * &pm * &model.b)[0];
                    gain = (model.b.transpose() * &pm * &model.a) / s;
                    let acl = &model.a - &model.b * &gain;
                    let qi = if i == 0 {
                        DMatrix::zeros(n, n)
                    } else {
                        q.clone()
                    };
                    pm = qi + model.a.transpose() * &pm * acl;
                }
                for s in 0..n {
                    let (got, want) = (ka[s], gain[s]);
                    assert!(
                        (got - want).abs() <= 1e-8 * want.abs().max(1.0),
                        "tau {tau:?} axis {a} state {s}: {got} vs {want}"
                    );
                }
                assert!(ka[n..].iter().all(|&x| x == 0.0));
            }
        }
    }

    #[test]
    fn feedback_gain_is_the_derivative_of_the_solved_first_move() {
        // GIVEN the tuned set's shape (specific thrust, 50 ms lag, N_u < N_p) and constraints
        // far from active
        // WHEN the initial error of one state is perturbed by h and the QP solved again
        // THEN the first move changes by −K h (central difference, 1e-4 relative).
        let (np, nu) = (40, 8);
        let mut c = cfg(np, nu);
        c.attitude_time_constant_s = Some(0.05);
        c.inputs = Some(MpcInputs::SpecificThrust);
        let mut mpc = Mpc::new(&c, &WIDE, 80f64.to_radians(), 0.02);
        let refs: Vec<_> = (0..=np).map(|i| helix(1.1 + 0.02 * i as f64)).collect();
        let lin = Linearisation {
            thrust_n: 10.0,
            cos_tilt: 0.98,
        };
        let k = mpc.feedback_gains(&lin).unwrap();
        let base = [
            Vector3::new(0.02, -0.01, 0.0),
            Vector3::new(-0.03, 0.02, 0.0),
            Vector3::new(0.01, 0.0, 0.0),
        ];
        let tilt = [0.05, -0.03];
        let mut first = |e0: [Vector3<f64>; 3], tilt: [f64; 2]| {
            let sol = mpc.solve(&MpcProblem {
                error0: e0,
                reference: &refs,
                lin,
                disturbance_m_s2: Vector3::new(0.5, -0.2, 0.1),
                tilt_inputs: tilt,
            });
            assert_eq!(sol.status, SolverStatus::Solved);
            sol.delta_inputs[0]
        };
        let h = 0.02;
        for a in 0..3 {
            for s in 0..2 {
                let (mut up, mut dn) = (base, base);
                up[a][s] += h;
                dn[a][s] -= h;
                let d = (first(up, tilt)[a] - first(dn, tilt)[a]) / (2.0 * h);
                let want = -k[a][s];
                assert!(
                    (d - want).abs() <= 1e-4 * want.abs().max(1.0),
                    "axis {a} state {s}: {d} vs {want}"
                );
            }
            if a < 2 {
                // the lag state: the achieved input is lin.thrust_n / m times the tilt input
                let (mut up, mut dn) = (tilt, tilt);
                up[a] += h;
                dn[a] -= h;
                let d = (first(base, up)[a] - first(base, dn)[a]) / (2.0 * h * lin.thrust_n);
                let want = -k[a][3];
                assert!(
                    (d - want).abs() <= 1e-4 * want.abs().max(1.0),
                    "axis {a} lag: {d} vs {want}"
                );
            }
        }
    }

    /// The rig's vehicle under the tuned set's limits: 24.5 N ceiling, 65° tilt.
    const CEILING: VehicleModel = VehicleModel {
        mass_kg: 1.0,
        gravity_m_s2: 9.8,
        min_thrust_n: 0.5,
        max_thrust_n: 24.5,
    };

    /// The helix preview of the specific-thrust cases (30 samples of 20 ms after t = 0).
    fn specific_thrust_preview() -> Vec<ReferenceSample> {
        (0..=30).map(|i| helix(0.02 * i as f64)).collect()
    }

    /// The specific-thrust case at error `e0` on `preview`: hover thrust, level, a wind.
    fn specific_thrust_problem(
        e0: [Vector3<f64>; 3],
        preview: &[ReferenceSample],
    ) -> MpcProblem<'_> {
        MpcProblem {
            error0: e0,
            reference: preview,
            lin: Linearisation {
                thrust_n: 9.8,
                cos_tilt: 1.0,
            },
            disturbance_m_s2: Vector3::new(3.0, -2.0, 1.0),
            tilt_inputs: [0.0; 2],
        }
    }

    /// The specific-thrust MPC with the rig's limits, its QP solved by `method`, at `e0`.
    fn specific_thrust_solve(e0: [Vector3<f64>; 3], method: QpMethod) -> (Mpc, MpcSolution) {
        let mut c = cfg(30, 8);
        c.attitude_time_constant_s = Some(0.05);
        c.inputs = Some(MpcInputs::SpecificThrust);
        c.r_xy_diag = [0.0104, 0.0104];
        let mut mpc = Mpc::new(&c, &CEILING, 65f64.to_radians(), 0.02);
        mpc.set_qp_method(method);
        let sol = mpc.solve(&specific_thrust_problem(e0, &specific_thrust_preview()));
        assert_eq!(sol.status, SolverStatus::Solved);
        (mpc, sol)
    }

    fn specific_thrust_plan(e0: [Vector3<f64>; 3]) -> (Mpc, MpcSolution) {
        specific_thrust_solve(e0, QpMethod::default())
    }

    #[test]
    fn specific_thrust_plan_keeps_the_tilt_and_thrust_cones_and_presses_on_them() {
        // GIVEN specific-thrust inputs, the rig's limits and the helix's 5 m start (5 m off in
        // y, and 1 m below for the second case)
        // WHEN the MPC plans
        // THEN every planned f keeps |f_xy| <= tan(65°) f_z, |f| <= 24.5 N / m and
        // f_z >= 0.5 N / m, and the plan presses on the tilt cone (first case) and on the
        // ceiling (second case) to 1e-6.
        let tan = 65f64.to_radians().tan();
        let at = |e0: [Vector3<f64>; 3]| {
            let (_, sol) = specific_thrust_plan(e0);
            let (mut tilt_active, mut ceiling_active) = (false, false);
            for f in &sol.plan {
                let fxy = f[0].hypot(f[1]);
                let norm = (fxy * fxy + f[2] * f[2]).sqrt();
                assert!(fxy <= tan * f[2] + 1e-6, "tilt cone: {f:?}");
                assert!(norm <= 24.5 + 1e-6, "ceiling: {f:?}");
                assert!(f[2] >= 0.5 - 1e-6, "floor: {f:?}");
                tilt_active |= fxy >= tan * f[2] - 1e-6;
                ceiling_active |= norm >= 24.5 - 1e-6;
            }
            (tilt_active, ceiling_active)
        };
        let y_off = [
            Vector3::zeros(),
            Vector3::new(-5.0, 0.0, 0.0),
            Vector3::zeros(),
        ];
        assert!(at(y_off).0, "the tilt cone binds in the 5 m start");
        let y_and_z_off = [
            Vector3::zeros(),
            Vector3::new(-5.0, 0.0, 0.0),
            Vector3::new(-1.0, -0.5, 0.0),
        ];
        assert!(at(y_and_z_off).1, "the ceiling binds when climbing too");
    }

    #[test]
    fn a_feasible_unconstrained_optimum_is_the_qps_optimum_and_clarabels() {
        // GIVEN the specific-thrust MPC a few cm off the helix (no constraint near), and the
        // 5 m start (the tilt cone binds)
        let near = [
            Vector3::new(0.03, -0.02, 0.0),
            Vector3::new(-0.02, 0.01, 0.0),
            Vector3::new(0.01, 0.0, 0.0),
        ];
        let far = [
            Vector3::zeros(),
            Vector3::new(-5.0, 0.0, 0.0),
            Vector3::zeros(),
        ];
        // WHEN it solves each unconstrained-first and with a new Clarabel solver
        let (mpc, fast) = specific_thrust_solve(near, QpMethod::ActiveSet);
        let (_, cold) = specific_thrust_solve(near, QpMethod::Cold);
        // THEN near the helix no interior-point iteration ran, the optimum is stationary
        // (P x + q = 0 to rounding) and feasible, no worse than Clarabel's objective, and
        // Clarabel's own optimum agrees with it to its tolerances
        assert_eq!((fast.path, fast.iterations), (QpPath::Unconstrained, 0));
        assert_eq!(cold.path, QpPath::Cold);
        let qp = mpc
            .qp_data(&specific_thrust_problem(near, &specific_thrust_preview()))
            .unwrap();
        let nu = mpc.nu;
        let x: Vec<f64> = (0..3)
            .flat_map(|a| fast.delta_inputs.iter().map(move |d| d[a]))
            .collect();
        let p_upper = qp.p_upper.to_dense();
        let p_full = &p_upper + p_upper.transpose() - DMatrix::from_diagonal(&p_upper.diagonal());
        let grad = &p_full * DVector::from_column_slice(&x) + DVector::from_column_slice(&qp.q);
        let scale = qp.q.iter().fold(1.0f64, |m, v| m.max(v.abs()));
        assert!(
            grad.amax() <= 1e-12 * scale,
            "stationarity {} of {scale}",
            grad.amax()
        );
        assert_eq!(x.len(), 3 * nu);
        assert!(fast.objective <= cold.objective + 1e-9 * cold.objective.abs());
        assert!(
            cold.objective - fast.objective <= 1e-7 * cold.objective.abs().max(1.0),
            "{} vs {}",
            fast.objective,
            cold.objective
        );
        let dx = fast
            .delta_inputs
            .iter()
            .zip(&cold.delta_inputs)
            .flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs()))
            .fold(0.0, f64::max);
        println!(
            "exact objective {} vs Clarabel's {}, largest input difference {dx:.1e}",
            fast.objective, cold.objective
        );
        assert!(dx <= 1e-9, "Clarabel's optimum {dx} from the exact one");
        // AND in the start the unconstrained plan breaks the tilt cone: with no step before to
        // start from, the active-set method starts from the cones it breaks (18 of 20, not a
        // consistent set) and leaves the QP to Clarabel, which solves it to the same plan as a
        // new solver's
        let (_, fast) = specific_thrust_solve(far, QpMethod::ActiveSet);
        let (_, cold) = specific_thrust_solve(far, QpMethod::Cold);
        assert_eq!(fast.path, QpPath::Kept);
        assert!(fast.iterations > 0);
        assert_eq!(fast.delta_inputs, cold.delta_inputs);
    }

    /// Clarabel's optimum of `qp` at tight tolerances (gap and feasibility 1e-12): `x` and
    /// the objective.
    fn tight_clarabel(qp: &QpData) -> (Vec<f64>, f64) {
        let n = qp.q.len();
        let (p, a) = (&qp.p_upper, &qp.a);
        let pm = CscMatrix::new_from_triplets(n, n, p.rows.clone(), p.cols.clone(), p.vals.clone());
        let am = CscMatrix::new_from_triplets(
            a.nrows,
            n,
            a.rows.clone(),
            a.cols.clone(),
            a.vals.clone(),
        );
        let cones: Vec<SupportedConeT<f64>> = qp.cones.iter().copied().map(Into::into).collect();
        let settings = tight_clarabel_settings();
        let mut solver = DefaultSolver::new(&pm, &qp.q, &am, &qp.b, &cones, settings).unwrap();
        solver.solve();
        assert!(matches!(
            solver.solution.status,
            SolverStatus::Solved | SolverStatus::AlmostSolved
        ));
        (solver.solution.x.clone(), solver.solution.obj_val)
    }

    #[test]
    fn the_active_set_optimum_from_a_hot_start_is_clarabels_at_tight_tolerances() {
        // GIVEN the specific-thrust MPC in the 5 m start (the tilt cones bind), solved once:
        // by Clarabel, there being no step before to start from
        let far = |dy: f64| {
            [
                Vector3::zeros(),
                Vector3::new(dy, 0.0, 0.0),
                Vector3::zeros(),
            ]
        };
        let (mut mpc, first) = specific_thrust_solve(far(-5.0), QpMethod::ActiveSet);
        assert_eq!(first.path, QpPath::Kept);
        let preview = specific_thrust_preview();
        let mut worst: f64 = 0.0;
        // WHEN the next steps come 2 cm nearer each
        for k in 1..=10 {
            let problem = specific_thrust_problem(far(-5.0 + 0.02 * f64::from(k)), &preview);
            let sol = mpc.solve(&problem);
            // THEN the active set from the step before settles every one, with an objective
            // no higher than Clarabel's at tight tolerances, and its plan is Clarabel's to
            // 1e-4 (measured 7.9e-6: where the cones bind the cost is flat along some input
            // directions and an interior point stops short there; `mpc_reference.rs` finds
            // the same between Clarabel and ECOS)
            assert_eq!(
                (sol.path, sol.iterations),
                (QpPath::ActiveSet, 0),
                "step {k}"
            );
            let (x, objective) = tight_clarabel(&mpc.qp_data(&problem).unwrap());
            let nu = mpc.nu;
            for (c, d) in sol.delta_inputs.iter().enumerate() {
                for (a, v) in d.iter().enumerate() {
                    worst = worst.max((v - x[a * nu + c]).abs());
                }
            }
            assert!(
                sol.objective <= objective + 1e-12 * objective.abs(),
                "step {k}: {} against Clarabel's {objective}",
                sol.objective
            );
        }
        println!("largest input difference to tight Clarabel {worst:.1e}");
        assert!(worst <= 1e-4, "{worst}");
    }

    #[test]
    fn specific_thrust_in_the_papers_form_is_the_same_thrust_vector() {
        // GIVEN a specific-thrust plan and the measured tilt the paper's form refers to
        // WHEN each entry is turned into [ux, uy, U1] and delivered at the commanded tilt
        // (U1 cos_tilt / cos_cmd)
        // THEN the thrust vector is m f (1e-12), and the reference input is a_r + g e3 − d.
        let (mpc, sol) = specific_thrust_plan([
            Vector3::new(0.2, 0.1, 0.0),
            Vector3::new(-0.3, 0.2, 0.0),
            Vector3::new(0.1, 0.0, 0.0),
        ]);
        let lin = Linearisation {
            thrust_n: 12.0,
            cos_tilt: 0.8,
        };
        for f in &sol.plan {
            let [ux, uy, u1] = mpc.thrust_inputs(f, &lin);
            let cos_cmd = (1.0 - ux * ux - uy * uy).sqrt();
            let thrust = u1 * lin.cos_tilt / cos_cmd;
            let vec = thrust * Vector3::new(ux, uy, cos_cmd) / CEILING.mass_kg;
            assert!((vec - Vector3::from(*f)).norm() < 1e-12, "{f:?} -> {vec:?}");
        }
        let r = helix(1.0);
        let d = Vector3::new(3.0, -2.0, 1.0);
        let ur = mpc.reference_input(&r, &lin, &d);
        let want = r.acceleration_m_s2 + Vector3::new(0.0, 0.0, 9.8) - d;
        assert!((Vector3::from(ur) - want).norm() < 1e-12);
    }
}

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

/// What the condensed prediction `e_i = M_i U + c_i` (i = 1..Np, over the axis's error state
/// of 3 entries, or 4 with the inner-loop lag) of one axis keeps from step to step: `M_i` and
/// the Hessian block `Σ M_iᵀ Q M_i + R I` depend only on the axis's model, i.e. its input gain
/// `b`. With specific-thrust inputs `b = 1` at every step and they are built once; with the
/// paper's inputs `b` follows the thrust and they are rebuilt when it changes.
#[derive(Debug, Clone)]
struct Condensed {
    b: f64,
    m: Vec<DMatrix<f64>>,
    hessian: DMatrix<f64>,
    /// The Hessian block's Cholesky factor (`None` if it is not positive definite): the
    /// unconstrained optimum `−H⁻¹ f` of `Mpc::unconstrained_minimiser`.
    factor: Option<Cholesky<f64, Dyn>>,
    /// The unconstrained first-move feedback gain `K` (module docs, "Feedback gain"), one
    /// entry per error state; `None` if the Hessian block is not positive definite.
    gain: Option<DVector<f64>>,
}

/// Clarabel's solver for the MPC's QP, kept between steps and updated in place
/// (`update_P`, `update_q`, `update_A`, `update_b`: the sparsity and the cones are the same at
/// every step), so that its setup (equilibration, KKT structure, symbolic factorisation) is
/// done once. A clone starts without one and builds its own at its first solve.
#[derive(Default)]
struct SolverCache {
    solver: Option<DefaultSolver<f64>>,
    /// The model changed at a step the unconstrained optimum settled, so the kept solver's
    /// `P` and `A` are a model behind: the next step that calls it updates them.
    model_behind: bool,
}

impl Clone for SolverCache {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl std::fmt::Debug for SolverCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SolverCache")
            .field("built", &self.solver.is_some())
            .field("model_behind", &self.model_behind)
            .finish()
    }
}

/// Clarabel's optimum of one step's QP.
struct ClarabelOptimum {
    x: Vec<f64>,
    /// The dual: a row's multiplier, a cone's `μ (1, −u/‖u‖)`.
    z: Vec<f64>,
    iterations: u32,
    objective: f64,
}

/// One axis's discrete error model `e⁺ = A e + B ũ + r_i` (module docs).
struct AxisModel {
    a: DMatrix<f64>,
    b: DVector<f64>,
}

/// The QP of [`Mpc::build`]: dense cost, constraint triplets, and what `solve` needs to
/// turn the optimum back into a plan.
struct Built {
    p: DMatrix<f64>,
    q: Vec<f64>,
    g: Triplets,
    n_lin: usize,
    /// The affine parts `c_i` of the prediction per axis (`M_i` are in the [`Condensed`]).
    offsets: [Vec<DVector<f64>>; 3],
    u_ref: Vec<[f64; 3]>,
    /// Whether a [`Condensed`] was rebuilt: only then do `P` and `A` differ from the previous
    /// step's (`q` and `b` change every step).
    model_changed: bool,
}

/// Constraint rows `G x + s = h` being assembled, with a kind per row.
#[derive(Default)]
struct Triplets {
    i: Vec<usize>,
    j: Vec<usize>,
    v: Vec<f64>,
    h: Vec<f64>,
    kinds: Vec<RowKind>,
}

impl Triplets {
    fn row(&mut self, kind: RowKind, coefs: &[(usize, f64)], rhs: f64) {
        let r = self.h.len();
        for &(j, v) in coefs {
            self.i.push(r);
            self.j.push(j);
            self.v.push(v);
        }
        self.h.push(rhs);
        self.kinds.push(kind);
    }
}

/// What a constraint row of the MPC QP encodes (module docs, "QP").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RowKind {
    /// `U1r_c + ũz_c <= max_thrust_n`.
    ThrustMax,
    /// `U1r_c + ũz_c >= min_thrust_n`.
    ThrustMin,
    /// `v_r,i + ṽ_i <= v_max + s_a`.
    SpeedUpper,
    /// `v_r,i + ṽ_i >= −v_max − s_a`.
    SpeedLower,
    /// `s_a >= 0`.
    SlackNonnegative,
    /// One of the three rows `(sin(tilt_limit), uxr_c + ũx_c, uyr_c + ũy_c)` of a tilt cone
    /// (specific thrust: `(tan(tilt_limit) f_z,c, f_x,c, f_y,c)`).
    TiltCone,
    /// One of the four rows `(T_max / m, f_x,c, f_y,c, f_z,c)` of a thrust-ceiling cone
    /// (specific-thrust inputs only; the floor is a `ThrustMin` row `f_z,c >= T_min / m`).
    ThrustCone,
}

/// A sparse matrix as coordinate triplets (row, column, value), 0-based, no duplicates.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct CooMatrix {
    /// Number of rows.
    pub nrows: usize,
    /// Number of columns.
    pub ncols: usize,
    /// Row index of each entry.
    pub rows: Vec<usize>,
    /// Column index of each entry.
    pub cols: Vec<usize>,
    /// Value of each entry.
    pub vals: Vec<f64>,
}

impl CooMatrix {
    fn push(&mut self, i: usize, j: usize, v: f64) {
        self.rows.push(i);
        self.cols.push(j);
        self.vals.push(v);
    }

    /// The dense matrix (entries summed).
    pub fn to_dense(&self) -> DMatrix<f64> {
        let mut m = DMatrix::zeros(self.nrows, self.ncols);
        for ((&i, &j), &v) in self.rows.iter().zip(&self.cols).zip(&self.vals) {
            m[(i, j)] += v;
        }
        m
    }
}

/// One block of the cone `K`, in row order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ConeBlock {
    /// `s_i >= 0` for `dim` rows.
    Nonnegative {
        /// Number of rows.
        dim: usize,
    },
    /// `s_0 >= ‖(s_1, …, s_{dim−1})‖₂` (Clarabel's `SecondOrderConeT`).
    SecondOrder {
        /// Number of rows, including the bound `s_0`.
        dim: usize,
    },
}

impl From<ConeBlock> for SupportedConeT<f64> {
    fn from(c: ConeBlock) -> Self {
        match c {
            ConeBlock::Nonnegative { dim } => Self::NonnegativeConeT(dim),
            ConeBlock::SecondOrder { dim } => Self::SecondOrderConeT(dim),
        }
    }
}

/// Clarabel's settings at tight tolerances (gap and feasibility 1e-12), for the tests that
/// compare an exact optimum with Clarabel's.
#[cfg(test)]
pub(crate) fn tight_clarabel_settings() -> DefaultSettings<f64> {
    DefaultSettings {
        verbose: false,
        tol_gap_abs: 1e-12,
        tol_gap_rel: 1e-12,
        tol_feas: 1e-12,
        tol_ktratio: 1e-10,
        ..DefaultSettings::default()
    }
}

impl ConeBlock {
    /// Its number of rows.
    pub fn dim(&self) -> usize {
        match *self {
            Self::Nonnegative { dim } | Self::SecondOrder { dim } => dim,
        }
    }
}

/// The MPC's conic QP in Clarabel's standard form:
/// `minimise ½ xᵀ P x + qᵀ x  subject to  A x + s = b,  s ∈ K`,
/// `K = ℝ₊^{n_lin} × SOC(3)^{N_u}` (specific thrust: `× SOC(4)^{N_u}`; [`Self::cones`] in
/// row order).
/// `x = [ũx_0..N_u−1, ũy_0..N_u−1, ũz_0..N_u−1, (s_x, s_y, s_z)]` (module docs).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct QpData {
    /// Upper triangle of the symmetric `P` (as given to Clarabel).
    pub p_upper: CooMatrix,
    /// Linear cost `q`.
    pub q: Vec<f64>,
    /// Constraint matrix `A` (Clarabel's `A`; the module docs call it `G`).
    pub a: CooMatrix,
    /// Right-hand side `b` (the module docs' `h`).
    pub b: Vec<f64>,
    /// Cone blocks of `K`, in row order.
    pub cones: Vec<ConeBlock>,
    /// What each row of `A` encodes.
    pub row_kinds: Vec<RowKind>,
    /// Reference inputs [uxr, uyr, U1r] of eq. (21) at i = 0..Np−1 (the absolute input is
    /// `u_c = u_r,c + [x_c, x_{N_u + c}, x_{2 N_u + c}]`).
    pub reference_inputs: Vec<[f64; 3]>,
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

    /// Whether axis `a` carries the inner-loop lag state.
    fn lagged(&self, a: usize) -> bool {
        a < 2 && self.attitude_tau_s.is_some()
    }

    /// The discrete error model of axis `a` with input gain `b` (module docs).
    fn axis_model(&self, a: usize, b: f64) -> AxisModel {
        let h = self.dt_s;
        match self.attitude_tau_s {
            Some(tau) if a < 2 => {
                let eps = (-h / tau).exp();
                let one = 1.0 - eps;
                let am = DMatrix::from_row_slice(
                    4,
                    4,
                    &[
                        1.0,
                        h,
                        0.0,
                        b * (tau * h - tau * tau * one),
                        0.0,
                        1.0,
                        0.0,
                        b * tau * one,
                        h,
                        0.0,
                        1.0,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        eps,
                    ],
                );
                let bm = DVector::from_column_slice(&[
                    b * (0.5 * h * h - tau * h + tau * tau * one),
                    b * (h - tau * one),
                    0.0,
                    one,
                ]);
                AxisModel { a: am, b: bm }
            }
            _ => {
                let a3 = self.a_matrix();
                AxisModel {
                    a: DMatrix::from_fn(3, 3, |i, j| a3[(i, j)]),
                    b: DVector::from_column_slice(&[0.0, h * b, 0.0]),
                }
            }
        }
    }

    /// Residual `r_i` of axis `a` between preview samples `i` → `i + 1` (module docs);
    /// `ur` are the reference inputs of the two samples on this axis.
    fn residual(
        &self,
        r0: &ReferenceSample,
        r1: &ReferenceSample,
        a: usize,
        ur: [f64; 2],
    ) -> DVector<f64> {
        if self.lagged(a) {
            let h = self.dt_s;
            let dp = r1.position_m[a]
                - r0.position_m[a]
                - h * r0.velocity_m_s[a]
                - 0.5 * h * h * r0.acceleration_m_s2[a];
            let dv = r1.velocity_m_s[a] - r0.velocity_m_s[a] - h * r0.acceleration_m_s2[a];
            DVector::from_column_slice(&[-dp, -dv, 0.0, -(ur[1] - ur[0])])
        } else {
            let d = self.reference_residual(r0, r1, a);
            DVector::from_column_slice(d.as_slice())
        }
    }

    /// Affine term `d_i = −δ_i` for axis `a` between preview samples `r0` → `r1`.
    pub fn reference_residual(
        &self,
        r0: &ReferenceSample,
        r1: &ReferenceSample,
        a: usize,
    ) -> Vector3<f64> {
        let dt = self.dt_s;
        let dp = r1.position_m[a] - r0.position_m[a] - dt * r0.velocity_m_s[a];
        let dv = r1.velocity_m_s[a] - r0.velocity_m_s[a] - dt * r0.acceleration_m_s2[a];
        Vector3::new(-dp, -dv, 0.0)
    }

    /// The prediction matrices `M_i` and the Hessian block of axis `a` with input gain `b`.
    fn condense(&self, a: usize, b: f64) -> Condensed {
        let (np, nu) = (self.np, self.nu);
        let model = self.axis_model(a, b);
        let n = model.b.len();
        let mut m = DMatrix::<f64>::zeros(n, nu);
        let mut next = m.clone();
        let mut ms = Vec::with_capacity(np);
        // Σ_i M_iᵀ Q M_i row by row (Q is diagonal and weights only the first three states;
        // the lag state is unweighted): written out instead of as matrix products, which
        // allocate per sample.
        let mut hessian = DMatrix::<f64>::zeros(nu, nu);
        // Σ_i M_iᵀ Q Φ_i with Φ_i = A^i: how the optimum moves with the initial error
        let mut phi = DMatrix::<f64>::identity(n, n);
        let mut phi_next = phi.clone();
        let mut sens = DMatrix::<f64>::zeros(nu, n);
        for i in 0..np {
            model.a.mul_to(&m, &mut next);
            let mut col = next.column_mut(i.min(nu - 1));
            col += &model.b;
            std::mem::swap(&mut m, &mut next);
            model.a.mul_to(&phi, &mut phi_next);
            std::mem::swap(&mut phi, &mut phi_next);
            for (r, &w) in self.q[a].iter().enumerate() {
                if w == 0.0 {
                    continue;
                }
                for j in 0..nu {
                    let wm = w * m[(r, j)];
                    for k in j..nu {
                        hessian[(j, k)] += wm * m[(r, k)];
                    }
                    for s in 0..n {
                        sens[(j, s)] += wm * phi[(r, s)];
                    }
                }
            }
            ms.push(m.clone());
        }
        for j in 0..nu {
            hessian[(j, j)] += self.r[a];
            for k in j + 1..nu {
                hessian[(k, j)] = hessian[(j, k)];
            }
        }
        // K = first row of H⁻¹ Σ M_iᵀ Q Φ_i (module docs, "Feedback gain")
        let factor = hessian.clone().cholesky();
        let gain = factor.as_ref().map(|ch| {
            let x = ch.solve(&sens);
            DVector::from_iterator(n, (0..n).map(|s| x[(0, s)]))
        });
        Condensed {
            b,
            m: ms,
            hessian,
            factor,
            gain,
        }
    }

    /// The unconstrained first-move feedback gains `K_a` of the x, y and z error states at
    /// the operating point `lin` (module docs, "Feedback gain"): without active constraints
    /// the first planned move is `ũ_0 = −K_a e_0 + (terms of the reference and the
    /// disturbance)`. Each row is `[p̃, ṽ, ∫p̃ dt, ũ_act]`, the last entry 0 on an axis
    /// without the inner-loop lag state. `None` if `lin` is unusable or a Hessian block is
    /// not positive definite (it is whenever the input weights are positive, as `validate`
    /// requires).
    pub fn feedback_gains(&mut self, lin: &Linearisation) -> Option<[[f64; 4]; 3]> {
        if !(lin.thrust_n > 0.0 && lin.cos_tilt > 0.0) {
            return None;
        }
        let b = self.input_gains(lin);
        let mut out = [[0.0; 4]; 3];
        for (a, row) in out.iter_mut().enumerate() {
            if self.condensed[a].as_ref().is_none_or(|c| c.b != b[a]) {
                self.condensed[a] = Some(self.condense(a, b[a]));
            }
            let gain = self.condensed[a].as_ref()?.gain.as_ref()?;
            for (o, g) in row.iter_mut().zip(gain.iter()) {
                *o = *g;
            }
        }
        Some(out)
    }

    /// The affine parts `c_i`, i = 1..Np, of axis `a`'s prediction from its initial error
    /// `e0` (3 or 4 entries).
    fn offsets(
        &self,
        e0: DVector<f64>,
        b: f64,
        reference: &[ReferenceSample],
        u_ref: &[[f64; 3]],
        a: usize,
    ) -> Vec<DVector<f64>> {
        let model = self.axis_model(a, b);
        let mut c = e0;
        let mut c_next = c.clone();
        let mut out = Vec::with_capacity(self.np);
        for i in 0..self.np {
            let ur = [u_ref[i][a], u_ref[(i + 1).min(u_ref.len() - 1)][a]];
            model.a.mul_to(&c, &mut c_next);
            c_next += self.residual(&reference[i], &reference[i + 1], a, ur);
            std::mem::swap(&mut c, &mut c_next);
            out.push(c.clone());
        }
        out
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

    /// Builds the condensed QP of the module docs (cost eq. 30/34 after eliminating the
    /// states, constraint rows in the order listed there). `None` when `problem` is unusable
    /// (preview shorter than N_p + 1, non-positive operating point).
    fn build(&self, problem: &MpcProblem, cache: &mut [Option<Condensed>; 3]) -> Option<Built> {
        let (np, nu) = (self.np, self.nu);
        let reference = problem.reference;
        let lin = problem.lin;
        if reference.len() < np + 1 || !(lin.thrust_n > 0.0 && lin.cos_tilt > 0.0) {
            return None;
        }
        let b = self.input_gains(&lin);
        let d = problem.disturbance_m_s2;
        if !d.iter().all(|x| x.is_finite()) || !problem.tilt_inputs.iter().all(|x| x.is_finite()) {
            return None;
        }
        let u_ref: Vec<[f64; 3]> = reference[..=np]
            .iter()
            .map(|r| self.reference_input(r, &lin, &d))
            .collect();
        // the achieved input now, in this MPC's units (lag model only)
        let achieved_scale = match self.inputs {
            MpcInputs::ThrustDirection => 1.0,
            MpcInputs::SpecificThrust => lin.thrust_n / self.mass_kg,
        };
        let mut model_changed = false;
        for (a, slot) in cache.iter_mut().enumerate() {
            if slot.as_ref().is_none_or(|c| c.b != b[a]) {
                *slot = Some(self.condense(a, b[a]));
                model_changed = true;
            }
        }
        let offsets: [Vec<DVector<f64>>; 3] = std::array::from_fn(|a| {
            let e = &problem.error0[a];
            let e0 = if self.lagged(a) {
                DVector::from_column_slice(&[
                    e[0],
                    e[1],
                    e[2],
                    achieved_scale * problem.tilt_inputs[a] - u_ref[0][a],
                ])
            } else {
                DVector::from_column_slice(e.as_slice())
            };
            self.offsets(e0, b[a], reference, &u_ref, a)
        });
        let mut u_ref = u_ref;
        u_ref.truncate(np);

        // ---- cost: P = 2 (Σ Mᵀ Q M + R I), q = 2 Σ Mᵀ Q c per axis block
        let speed = self.max_speed_m_s;
        let n = self.num_variables();
        let mut p = DMatrix::<f64>::zeros(n, n);
        let mut q = vec![0.0; n];
        for (a, (slot, cs)) in cache.iter().zip(&offsets).enumerate() {
            let cond = slot.as_ref()?;
            // Σ_i M_iᵀ Q c_i row by row, as the Hessian block (Q diagonal, lag unweighted)
            let off = a * nu;
            let mut f = vec![0.0; nu];
            for (mi, ci) in cond.m.iter().zip(cs) {
                for (r, &w) in self.q[a].iter().enumerate() {
                    if w == 0.0 {
                        continue;
                    }
                    for (j, fj) in f.iter_mut().enumerate() {
                        *fj += w * mi[(r, j)] * ci[r];
                    }
                }
            }
            for j in 0..nu {
                for k in 0..nu {
                    p[(off + j, off + k)] = 2.0 * cond.hessian[(j, k)];
                }
                q[off + j] = 2.0 * f[j];
            }
        }
        if speed.is_some() {
            for a in 0..3 {
                p[(3 * nu + a, 3 * nu + a)] = 2.0 * SPEED_SLACK_QUADRATIC;
                q[3 * nu + a] = SPEED_SLACK_LINEAR;
            }
        }

        // ---- constraints G x + s = h, s in the cones, as triplets
        let mut g = Triplets::default();
        let m = self.mass_kg;
        for (c, ur) in u_ref.iter().enumerate().take(nu) {
            let jz = 2 * nu + c;
            match self.inputs {
                MpcInputs::ThrustDirection => {
                    g.row(RowKind::ThrustMax, &[(jz, 1.0)], self.max_thrust_n - ur[2]);
                    g.row(RowKind::ThrustMin, &[(jz, -1.0)], ur[2] - self.min_thrust_n);
                }
                MpcInputs::SpecificThrust => {
                    g.row(
                        RowKind::ThrustMin,
                        &[(jz, -1.0)],
                        ur[2] - self.min_thrust_n / m,
                    );
                }
            }
        }
        if let Some(vmax) = speed {
            let mut coefs = Vec::with_capacity(nu + 1);
            for (a, (slot, cs)) in cache.iter().zip(&offsets).enumerate() {
                let cond = slot.as_ref()?;
                let js = 3 * nu + a;
                for (i, (mi, ci)) in cond.m.iter().zip(cs).enumerate() {
                    let vr = reference[i + 1].velocity_m_s[a];
                    coefs.clear();
                    coefs.extend((0..nu).map(|k| (a * nu + k, mi[(1, k)])));
                    coefs.push((js, -1.0));
                    g.row(RowKind::SpeedUpper, &coefs, vmax - vr - ci[1]);
                    for cf in coefs.iter_mut().take(nu) {
                        cf.1 = -cf.1;
                    }
                    g.row(RowKind::SpeedLower, &coefs, vmax + vr + ci[1]);
                }
                g.row(RowKind::SlackNonnegative, &[(js, -1.0)], 0.0);
            }
        }
        let n_lin = g.h.len();
        // tilt: (sin(limit), uxr + ũx, uyr + ũy) in the second-order cone, one per c;
        // specific thrust: (tan(limit) f_z, f_x, f_y), then the ceiling (T_max/m, f)
        for (c, ur) in u_ref.iter().enumerate().take(nu) {
            match self.inputs {
                MpcInputs::ThrustDirection => {
                    g.row(RowKind::TiltCone, &[], self.tilt_limit_rad.sin());
                }
                MpcInputs::SpecificThrust => {
                    let t = self.tilt_limit_rad.tan();
                    g.row(RowKind::TiltCone, &[(2 * nu + c, -t)], t * ur[2]);
                }
            }
            g.row(RowKind::TiltCone, &[(c, -1.0)], ur[0]);
            g.row(RowKind::TiltCone, &[(nu + c, -1.0)], ur[1]);
        }
        if self.inputs == MpcInputs::SpecificThrust {
            for (c, ur) in u_ref.iter().enumerate().take(nu) {
                g.row(RowKind::ThrustCone, &[], self.max_thrust_n / m);
                for (a, &ura) in ur.iter().enumerate() {
                    g.row(RowKind::ThrustCone, &[(a * nu + c, -1.0)], ura);
                }
            }
        }
        Some(Built {
            p,
            q,
            g,
            n_lin,
            offsets,
            u_ref,
            model_changed,
        })
    }

    /// The upper triangle of `p` on the QP's fixed sparsity pattern (the axis blocks and the
    /// slack diagonal, zeros included: the pattern a kept solver's `update_P` needs).
    fn p_upper_triplets(&self, p: &DMatrix<f64>) -> (Vec<usize>, Vec<usize>, Vec<f64>) {
        let nu = self.nu;
        let (mut pi, mut pj, mut pv) = (Vec::new(), Vec::new(), Vec::new());
        for a in 0..3 {
            for k in 0..nu {
                for j in 0..=k {
                    pi.push(a * nu + j);
                    pj.push(a * nu + k);
                    pv.push(p[(a * nu + j, a * nu + k)]);
                }
            }
        }
        for j in 3 * nu..p.ncols() {
            pi.push(j);
            pj.push(j);
            pv.push(p[(j, j)]);
        }
        (pi, pj, pv)
    }

    /// The cone blocks of the QP, in row order, after `n_lin` linear rows.
    fn cones(&self, n_lin: usize) -> Vec<ConeBlock> {
        let mut cones = vec![ConeBlock::Nonnegative { dim: n_lin }];
        cones.extend((0..self.nu).map(|_| ConeBlock::SecondOrder { dim: 3 }));
        if self.inputs == MpcInputs::SpecificThrust {
            cones.extend((0..self.nu).map(|_| ConeBlock::SecondOrder { dim: 4 }));
        }
        cones
    }

    /// The conic QP that [`Mpc::solve`] hands to Clarabel for `problem`, in Clarabel's
    /// standard form `min ½ xᵀ P x + qᵀ x  s.t.  A x + s = b,  s ∈ K` (see [`QpData`]).
    /// Exported so that an independent solver can check the solve and the cone encoding
    /// (`outer-loop/tests/reference/mpc_reference.py`). `None` when `problem` is unusable
    /// (the same condition under which `solve` returns `Unsolved`).
    pub fn qp_data(&self, problem: &MpcProblem) -> Option<QpData> {
        let mut cache = self.condensed.clone();
        let built = self.build(problem, &mut cache)?;
        let n = built.q.len();
        let (rows, cols, vals) = self.p_upper_triplets(&built.p);
        let p_upper = CooMatrix {
            nrows: n,
            ncols: n,
            rows,
            cols,
            vals,
        };
        let mut a = CooMatrix {
            nrows: built.g.h.len(),
            ncols: n,
            ..CooMatrix::default()
        };
        for ((&i, &j), &v) in built.g.i.iter().zip(&built.g.j).zip(&built.g.v) {
            a.push(i, j, v);
        }
        let cones = self.cones(built.n_lin);
        Some(QpData {
            p_upper,
            q: built.q,
            a,
            b: built.g.h,
            cones,
            row_kinds: built.g.kinds,
            reference_inputs: built.u_ref,
        })
    }

    /// The unconstrained minimiser of the QP (module docs, "What a step solves"), eq. (34).
    /// `P` is block diagonal (one kept Hessian block per axis, the slack diagonal), so the minimiser
    /// is one Cholesky solve per axis with the factor kept beside the block; the speed-limit
    /// slacks, whose linear cost pushes them below zero, are held at their bound `s = 0`
    /// (that row's multiplier is then their linear cost, positive). `None` if a Hessian block
    /// has no factor.
    fn unconstrained_minimiser(&self, built: &Built) -> Option<Vec<f64>> {
        let nu = self.nu;
        let mut x = vec![0.0; built.q.len()];
        for (a, slot) in self.condensed.iter().enumerate() {
            let factor = slot.as_ref()?.factor.as_ref()?;
            // P_a = 2 H_a, q_a = 2 f_a: x_a = −H_a⁻¹ f_a
            let f = DVector::from_iterator(nu, (0..nu).map(|k| -0.5 * built.q[a * nu + k]));
            let xa = factor.solve(&f);
            x[a * nu..(a + 1) * nu].copy_from_slice(xa.as_slice());
        }
        x.iter().all(|v| v.is_finite()).then_some(x)
    }

    /// The optimum of `built` without Clarabel (module docs, "What a step solves"): the
    /// unconstrained minimiser where it meets every constraint, else the active-set method
    /// from the previous step's active set (or, with none, from the constraints the
    /// unconstrained minimiser violates). Keeps the active set it finds for the next step.
    /// `None` where neither settles.
    fn without_clarabel(&mut self, built: &Built) -> Option<(Vec<f64>, f64, QpPath)> {
        let x = self.unconstrained_minimiser(built)?;
        let (rows, cones) = self.rows_and_cones(built)?;
        let qp = ConicQp {
            p: &built.p,
            q: &built.q,
            rows: &rows,
            cones: &cones,
        };
        let violated = qp.violated(&x);
        if !violated.iter().any(|&v| v) {
            self.active = violated;
            let objective = qp.objective(&x);
            return Some((x, objective, QpPath::Unconstrained));
        }
        // the previous step's active set, multipliers and optimum one move on; at the first
        // constrained step of a transient the constraints the unconstrained minimiser violates
        let shift = self.constraint_shift(built);
        let (start, mu0) = if self.active.len() == violated.len()
            && self.multipliers.len() == violated.len()
            && self.active.iter().any(|&a| a)
        {
            (
                shift.iter().map(|&i| self.active[i]).collect(),
                shift.iter().map(|&i| self.multipliers[i]).collect(),
            )
        } else {
            (violated, vec![0.0; shift.len()])
        };
        let x0 = self.shifted_previous(built).unwrap_or(x);
        let sol = qp.solve(&start, &x0, &mu0)?;
        self.active = sol.active;
        self.multipliers = sol.multipliers;
        Some((sol.x, sol.objective, QpPath::ActiveSet))
    }

    /// `built`'s constraints as the active-set method reads them: `G` by rows with `h`, and
    /// the cones in row order.
    fn rows_and_cones(&self, built: &Built) -> Option<(Rows, Vec<ConeBlock>)> {
        let g = &built.g;
        let rows = Rows::from_sorted_triplets(&g.i, &g.j, &g.v, &g.h)?;
        Some((rows, self.cones(built.n_lin)))
    }

    /// The previous step's optimum one move on, in this step's variables: the move planned for
    /// `c + 1` is this step's move `c`, less this step's reference input; the last one-step
    /// move is kept, and so is the last move (held to the horizon's end).
    fn shifted_previous(&self, built: &Built) -> Option<Vec<f64>> {
        let (moves, slacks) = self.previous.as_ref()?;
        let nu = self.nu;
        let mut x = vec![0.0; built.q.len()];
        for c in 0..nu {
            let m = moves.get(if c + 2 < nu { c + 1 } else { c })?;
            for a in 0..3 {
                x[a * nu + c] = m[a] - built.u_ref.get(c)?[a];
            }
        }
        x[3 * nu..].copy_from_slice(slacks.get(..built.q.len() - 3 * nu)?);
        Some(x)
    }

    /// For each constraint of `built` (rows of the orthant, then cones), the previous step's
    /// constraint it continues one move on: the bound on move `c + 1` (or prediction step
    /// `i + 1`) is this step's bound on `c` (`i`), the last one held; the slack bounds stay.
    fn constraint_shift(&self, built: &Built) -> Vec<usize> {
        let kinds = &built.g.kinds;
        let mut kind_of: Vec<RowKind> = kinds[..built.n_lin].to_vec();
        let mut row = built.n_lin;
        for cone in self.cones(built.n_lin).into_iter().skip(1) {
            kind_of.push(kinds[row]);
            row += cone.dim();
        }
        // the constraints of each kind in order; a kind's group length (moves or steps)
        let mut by_kind: Vec<(RowKind, Vec<usize>)> = Vec::new();
        let mut ordinal = Vec::with_capacity(kind_of.len());
        for (i, &k) in kind_of.iter().enumerate() {
            let slot = match by_kind.iter().position(|(kk, _)| *kk == k) {
                Some(p) => p,
                None => {
                    by_kind.push((k, Vec::new()));
                    by_kind.len() - 1
                }
            };
            ordinal.push((slot, by_kind[slot].1.len()));
            by_kind[slot].1.push(i);
        }
        ordinal
            .iter()
            .enumerate()
            .map(|(i, &(slot, ord))| {
                let (kind, members) = &by_kind[slot];
                // how many of a group move on (the rest stay): all prediction steps but the
                // last; all moves but the last two (the last one held to the horizon's end)
                let (group, moving) = match kind {
                    RowKind::SlackNonnegative => (1, 0),
                    RowKind::SpeedUpper | RowKind::SpeedLower => {
                        (self.np, self.np.saturating_sub(1))
                    }
                    RowKind::ThrustMax
                    | RowKind::ThrustMin
                    | RowKind::TiltCone
                    | RowKind::ThrustCone => (self.nu, self.nu.saturating_sub(2)),
                };
                if ord % group.max(1) < moving {
                    members.get(ord + 1).copied().unwrap_or(i)
                } else {
                    i
                }
            })
            .collect()
    }

    /// The constraints that bind at Clarabel's optimum `x` of `built` (to its tolerance) and
    /// their multipliers from its dual `z` (a row's entry, a cone's first), as the next step's
    /// start.
    fn binding(&self, built: &Built, x: &[f64], z: &[f64]) -> (Vec<bool>, Vec<f64>) {
        let Some((rows, cones)) = self.rows_and_cones(built) else {
            return (Vec::new(), Vec::new());
        };
        let qp = ConicQp {
            p: &built.p,
            q: &built.q,
            rows: &rows,
            cones: &cones,
        };
        let active = qp.near_boundary(x, 1e-6);
        let mut multipliers = qp.multipliers_from_dual(z).unwrap_or_default();
        multipliers.resize(active.len(), 0.0);
        for (m, &a) in multipliers.iter_mut().zip(&active) {
            if !a {
                *m = 0.0;
            }
        }
        (active, multipliers)
    }

    /// `P` (upper triangle) and `A` of `built` in Clarabel's compressed-column form.
    fn matrices(&self, built: &Built) -> (CscMatrix<f64>, CscMatrix<f64>) {
        let n = built.q.len();
        let g = &built.g;
        let (pi, pj, pv) = self.p_upper_triplets(&built.p);
        let pm = CscMatrix::new_from_triplets(n, n, pi, pj, pv);
        let gm = CscMatrix::new_from_triplets(g.h.len(), n, g.i.clone(), g.j.clone(), g.v.clone());
        (pm, gm)
    }

    /// Clarabel's optimum of `built`: the kept solver with its data overwritten in place, or
    /// a new one (no solver yet, [`QpMethod::Cold`], or an update refused — it cannot be: the
    /// pattern is the same every step). `Err` carries a status other than `Solved` (or a
    /// non-finite optimum) and the iterations it took.
    fn clarabel(&mut self, built: &Built) -> Result<ClarabelOptimum, (SolverStatus, u32)> {
        let g = &built.g;
        let kept = self.method != QpMethod::Cold;
        // P and A only when the model changed (with specific-thrust inputs: never) or for a
        // new solver
        let model_changed = built.model_changed || self.solver.model_behind;
        let mut matrices =
            (model_changed || !kept || self.solver.solver.is_none()).then(|| self.matrices(built));
        let updated = kept
            && self
                .solver
                .solver
                .as_mut()
                .is_some_and(|s| match &matrices {
                    Some((pm, gm)) => {
                        s.update_P(pm).is_ok()
                            && s.update_q(&built.q).is_ok()
                            && s.update_A(gm).is_ok()
                            && s.update_b(&g.h).is_ok()
                    }
                    None => s.update_q(&built.q).is_ok() && s.update_b(&g.h).is_ok(),
                });
        if !updated {
            let cones: Vec<SupportedConeT<f64>> = self
                .cones(built.n_lin)
                .into_iter()
                .map(Into::into)
                .collect();
            let (pm, gm) = matrices.take().unwrap_or_else(|| self.matrices(built));
            self.solver.solver =
                DefaultSolver::new(&pm, &built.q, &gm, &g.h, &cones, self.settings.clone()).ok();
        }
        self.solver.model_behind = false;
        let Some(solver) = self.solver.solver.as_mut() else {
            return Err((SolverStatus::NumericalError, 0));
        };
        solver.solve();
        let sol = &solver.solution;
        let out = if sol.status != SolverStatus::Solved || sol.x.iter().any(|v| !v.is_finite()) {
            Err((sol.status, sol.iterations))
        } else {
            Ok(ClarabelOptimum {
                x: sol.x.clone(),
                z: sol.z.clone(),
                iterations: sol.iterations,
                objective: sol.obj_val,
            })
        };
        if !kept {
            self.solver.solver = None;
        }
        out
    }

    /// Solves the MPC QP once. Needs `problem.reference.len() >= Np + 1` (the controller
    /// pads a short preview); with fewer samples the status is `Unsolved` and the plan
    /// empty.
    pub fn solve(&mut self, problem: &MpcProblem) -> MpcSolution {
        let (np, nu) = (self.np, self.nu);
        let asked = match self.method {
            QpMethod::Cold => QpPath::Cold,
            QpMethod::ActiveSet | QpMethod::Kept => QpPath::Kept,
        };
        let unsolved = |status, iterations| MpcSolution {
            status,
            iterations,
            path: asked,
            delta_inputs: Vec::new(),
            plan: Vec::new(),
            reference_inputs: Vec::new(),
            predicted_errors: Vec::new(),
            predicted_lag: Vec::new(),
            objective: f64::NAN,
        };
        let mut cache = std::mem::take(&mut self.condensed);
        let built = self.build(problem, &mut cache);
        self.condensed = cache;
        let Some(built) = built else {
            return unsolved(SolverStatus::Unsolved, 0);
        };
        let fast = match self.method {
            QpMethod::ActiveSet => self.without_clarabel(&built),
            QpMethod::Kept | QpMethod::Cold => None,
        };
        let (x, iterations, objective, path) = match fast {
            Some((x, objective, path)) => {
                // the kept solver did not see this step's model
                self.solver.model_behind |= built.model_changed;
                (x, 0, objective, path)
            }
            None => match self.clarabel(&built) {
                Ok(opt) => {
                    (self.active, self.multipliers) = self.binding(&built, &opt.x, &opt.z);
                    (opt.x, opt.iterations, opt.objective, asked)
                }
                Err((status, iterations)) => return unsolved(status, iterations),
            },
        };
        let Built { offsets, u_ref, .. } = built;
        let delta_inputs: Vec<[f64; 3]> =
            (0..nu).map(|c| [x[c], x[nu + c], x[2 * nu + c]]).collect();
        self.previous = Some((
            delta_inputs
                .iter()
                .zip(&u_ref)
                .map(|(d, r)| [r[0] + d[0], r[1] + d[1], r[2] + d[2]])
                .collect(),
            x[3 * nu..].to_vec(),
        ));
        let plan = (0..np)
            .map(|i| {
                let d = delta_inputs[i.min(nu - 1)];
                [u_ref[i][0] + d[0], u_ref[i][1] + d[1], u_ref[i][2] + d[2]]
            })
            .collect();
        let mut predicted_lag = vec![[0.0; 2]; np];
        let predicted_errors = (0..np)
            .map(|i| {
                let mut e = [Vector3::zeros(); 3];
                for (a, (slot, cs)) in self.condensed.iter().zip(&offsets).enumerate() {
                    let Some(cond) = slot else { continue };
                    let ua = nalgebra::DVector::from_iterator(nu, (0..nu).map(|k| x[a * nu + k]));
                    let ei = &cond.m[i] * ua + &cs[i];
                    e[a] = Vector3::new(ei[0], ei[1], ei[2]);
                    if a < 2 && ei.len() > 3 {
                        predicted_lag[i][a] = ei[3];
                    }
                }
                e
            })
            .collect();
        MpcSolution {
            status: SolverStatus::Solved,
            iterations,
            path,
            delta_inputs,
            plan,
            reference_inputs: u_ref,
            predicted_errors,
            predicted_lag,
            objective,
        }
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

//! Typed configuration of the `[outer]` table of a scenario file, with range checks.
//!
//! Every gain and weight is required (no serde defaults). [`OuterConfig::validate`] names
//! the offending key as a dotted path relative to `[outer]` (e.g. `mpc.q_xy_diag`).

use serde::Deserialize;

use crate::law::OuterVariant;

/// A configuration value outside its allowed range (or a missing required table).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{key}` = {value}: allowed {allowed}")]
pub struct ConfigError {
    /// Dotted key relative to `[outer]`, e.g. `mpc.q_xy_diag`.
    pub key: String,
    /// The offending value as written.
    pub value: String,
    /// The allowed range or condition.
    pub allowed: String,
}

impl ConfigError {
    /// Builds an error from a key, any debug-printable value and the allowed range.
    pub fn new(key: &str, value: impl std::fmt::Debug, allowed: &str) -> Self {
        Self {
            key: key.to_owned(),
            value: format!("{value:?}"),
            allowed: allowed.to_owned(),
        }
    }
}

/// The `[outer]` table.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OuterConfig {
    /// Which controller runs: `"pd"`, `"mpc"`, `"psmc"` or `"geometric"`.
    pub controller: OuterVariant,
    /// Largest tilt of the body z axis from world z, degrees, (0, 80].
    pub tilt_limit_deg: f64,
    /// Largest collective thrust the outer loop commands, as a fraction of what the rotors
    /// give together, (0, 1]: the rest is the attitude loop's torque headroom (a collective at
    /// the rotors' limit leaves them no thrust difference to turn the vehicle with). Absent:
    /// 1, the rotors' whole thrust (as the paper set flies).
    pub thrust_limit_fraction: Option<f64>,
    /// `[outer.pd]`, required for `"pd"`.
    pub pd: Option<PdConfig>,
    /// `[outer.mpc]`, required for `"mpc"` and `"psmc"`.
    pub mpc: Option<MpcConfig>,
    /// `[outer.pso]`, required for `"psmc"`.
    pub pso: Option<PsoConfig>,
    /// `[outer.geometric]`, required for `"geometric"`.
    pub geometric: Option<GeometricConfig>,
    /// `[outer.observer]`: the disturbance observer of the offset-free MPC (MPC and PSMC
    /// only, see [`crate::observer`]). Absent: no disturbance estimate, as in the paper.
    pub observer: Option<ObserverConfig>,
}

/// `[outer.observer]`: the disturbance observer of [`crate::observer`].
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObserverConfig {
    /// Time constant T_d of the estimate's error decay, s, [0.01, 10]; a force that varies
    /// is followed with a lag of about T_d.
    pub time_constant_s: f64,
    /// Bound on each axis of the estimated external acceleration, m/s², (0, 100].
    pub limit_m_s2: f64,
    /// σ_a: the acceleration the model does not explain within a step, m/s², (0, 100]:
    /// the process noise's scale against the measurement noise when the state is noisy
    /// (unused on exact state, where `time_constant_s` alone sets the filter).
    pub model_noise_m_s2: f64,
    /// κ: relative uncertainty of the thrust's effect (the model's mass and thrust
    /// coefficient against the vehicle's), [0, 1]. With a noisy state a change `Δα` of the
    /// commanded acceleration changes the unexplained force by about `κ Δα`, and the filter's
    /// force process noise grows by that much for the step (unused on exact state).
    pub thrust_gain_uncertainty: f64,
}

impl ObserverConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check(
            "observer.time_constant_s",
            self.time_constant_s,
            0.01,
            10.0,
            false,
        )?;
        check("observer.limit_m_s2", self.limit_m_s2, 0.0, 100.0, true)?;
        check(
            "observer.model_noise_m_s2",
            self.model_noise_m_s2,
            0.0,
            100.0,
            true,
        )?;
        check(
            "observer.thrust_gain_uncertainty",
            self.thrust_gain_uncertainty,
            0.0,
            1.0,
            false,
        )
    }
}

/// `[outer.geometric]`: the translational law of Lee, Leok and McClamroch (2010),
/// `F = m (−kx∘e_x − kv∘e_v + g e3 + ẍ_d)` with `e_x = p − p_ref`, `e_v = v − v_ref`, per
/// world axis x, y, z (see [`crate::geometric`]). Gains are in acceleration units (Lee's
/// `kx / m`, `kv / m`), so they do not change with the mass.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeometricConfig {
    /// Position gains kx, 1/s², per axis [x, y, z], each in (0, 1000].
    pub kx_per_s2: [f64; 3],
    /// Velocity gains kv, 1/s, per axis [x, y, z], each in (0, 1000].
    pub kv_per_s: [f64; 3],
}

/// `[outer.pd]`: `a_cmd = a_ref + kp∘(p_ref − p) + kd∘(v_ref − v)` per world axis x, y, z.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PdConfig {
    /// Position gains, 1/s², per axis [x, y, z], each in [0, 1000].
    pub kp_per_s2: [f64; 3],
    /// Velocity gains, 1/s, per axis [x, y, z], each in [0, 1000].
    pub kd_per_s: [f64; 3],
}

/// `[outer.mpc]`: the linear MPC of eq. (23)–(34).
///
/// Per axis the state of eq. (23) is `[p̃, ṽ, ∫p̃ dt]` (position error m, velocity error m/s,
/// integral of the position error m·s). The paper's `Qz = diag(40, 1)` has two entries for
/// three states and `Qxy = diag(40, 40, 1, 1)` four for six; we read them as weights on
/// (position, velocity) error — `q_z_diag = [z̃, ż̃]`, `q_xy_diag = [x̃, ỹ, ẋ̃, ẏ̃]` — and give
/// the integral states their own weights `q_z_integral`, `q_xy_integral` (0 disables
/// integral action: the integral state then has no influence on the optimum).
#[derive(Debug, Clone, PartialEq, Deserialize)]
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
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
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

/// `[outer.pso]`: the PSO compensator of Algorithm 1 / eq. (13)–(16), (35)–(38).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PsoConfig {
    /// Swarm size N, 1 ..= 1000 (paper: 10).
    pub particles: usize,
    /// Iterations n_max, 1 ..= 1000 (paper: 8).
    pub iterations: usize,
    /// Inertia weight at the first iteration ω_max, [0, 2] (paper: 0.9).
    pub inertia_start: f64,
    /// Inertia weight at the last iteration ω_min, [0, inertia_start] (paper: 0.4).
    pub inertia_end: f64,
    /// Cognitive factor c1, [0, 4] (paper: 0.8).
    pub c1: f64,
    /// Social factor c2, [0, 4] (paper: 0.8).
    pub c2: f64,
    /// λ0 of the compensation weight λ = λ0 (1 + |ė|), >= 0 (paper: 0.7).
    pub lambda0: f64,
    /// Symmetric bound on the compensation |Δu| per input [Δux (-), Δuy (-), ΔU1 (N)];
    /// ux, uy in [0, 1], U1 in [0, 100].
    pub delta_u_bound: [f64; 3],
    /// Seed of the swarm's random generator (Pcg64), any u64.
    pub seed: u64,
    /// `[outer.pso.rollout]`: score each candidate by a rollout of the nonlinear model
    /// (see [`crate::psmc`]). Absent: the one-step fitness, our reading of eq. (35).
    pub rollout: Option<RolloutConfig>,
}

/// `[outer.pso.rollout]`: the rollout fitness of [`crate::psmc::RolloutProblem`].
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutConfig {
    /// Outer-loop steps simulated per candidate, 1 ..= 50 (at most the MPC's N_p).
    pub steps: usize,
    /// Weight λ of |Δu|² in the rollout fitness, >= 0 (units of the tracking cost).
    pub lambda: f64,
    /// What the simulated vehicle is commanded after the first step (required: it decides
    /// what the swarm optimises).
    pub continuation: RolloutContinuation,
    /// Acceptance margin m, [0, 1): the swarm's best Δu is applied only if its fitness is at
    /// most (1 − m) times the fitness of Δu = 0, i.e. only if the rollout predicts a relative
    /// improvement of at least m; otherwise no correction (see [`crate::psmc`], "Acceptance
    /// margin"). 0: the best Δu is always applied.
    pub min_relative_improvement: f64,
}

/// `[outer.pso.rollout] continuation`: the commands of a rollout's steps after the first,
/// on which the candidate Δu is applied (see [`crate::psmc`], "Rollout fitness").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RolloutContinuation {
    /// The MPC's plan as solved at this step, open loop: the candidate is scored as if the
    /// MPC never re-planned.
    OpenLoop,
    /// The plan plus the MPC's own unconstrained feedback (`crate::mpc`, "Feedback gain") on
    /// the deviation of the simulated state from the state the MPC predicted: a first-order
    /// stand-in for the MPC re-planning at every step, as it does.
    ClosedLoop,
}

fn check(key: &str, v: f64, lo: f64, hi: f64, lo_open: bool) -> Result<(), ConfigError> {
    let lo_ok = if lo_open { v > lo } else { v >= lo };
    if v.is_finite() && lo_ok && v <= hi {
        Ok(())
    } else {
        let allowed = format!("{}{lo}, {hi}]", if lo_open { "(" } else { "[" });
        Err(ConfigError::new(key, v, &allowed))
    }
}

fn check_arr(key: &str, v: &[f64], lo: f64, hi: f64, lo_open: bool) -> Result<(), ConfigError> {
    for &x in v {
        if check(key, x, lo, hi, lo_open).is_err() {
            let allowed = format!(
                "every entry in {}{lo}, {hi}]",
                if lo_open { "(" } else { "[" }
            );
            return Err(ConfigError::new(key, v, &allowed));
        }
    }
    Ok(())
}

impl PdConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check_arr("pd.kp_per_s2", &self.kp_per_s2, 0.0, 1000.0, false)?;
        check_arr("pd.kd_per_s", &self.kd_per_s, 0.0, 1000.0, false)
    }
}

impl GeometricConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        // Lee et al. require positive gains (their Proposition 1).
        check_arr("geometric.kx_per_s2", &self.kx_per_s2, 0.0, 1000.0, true)?;
        check_arr("geometric.kv_per_s", &self.kv_per_s, 0.0, 1000.0, true)
    }
}

impl MpcConfig {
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
        check_arr("mpc.q_z_diag", &self.q_z_diag, 0.0, 1e6, false)?;
        check("mpc.q_z_diag", self.q_z_diag[0], 0.0, 1e6, true).map_err(|_| {
            ConfigError::new(
                "mpc.q_z_diag",
                self.q_z_diag,
                "position weight (first) in (0, 1e6], velocity in [0, 1e6]",
            )
        })?;
        check("mpc.q_z_integral", self.q_z_integral, 0.0, 1e6, false)?;
        check("mpc.r_z", self.r_z, 0.0, 1e6, true)?;
        check_arr("mpc.q_xy_diag", &self.q_xy_diag, 0.0, 1e6, false)?;
        if !(self.q_xy_diag[0] > 0.0 && self.q_xy_diag[1] > 0.0) {
            return Err(ConfigError::new(
                "mpc.q_xy_diag",
                self.q_xy_diag,
                "position weights (first two) in (0, 1e6], velocity in [0, 1e6]",
            ));
        }
        check("mpc.q_xy_integral", self.q_xy_integral, 0.0, 1e6, false)?;
        check_arr("mpc.r_xy_diag", &self.r_xy_diag, 0.0, 1e6, true)?;
        check(
            "mpc.integral_limit_m_s",
            self.integral_limit_m_s,
            0.0,
            1e3,
            false,
        )?;
        if let Some(v) = self.max_speed_m_s {
            check("mpc.max_speed_m_s", v, 0.0, 100.0, true)?;
        }
        if let Some(v) = self.attitude_time_constant_s {
            check("mpc.attitude_time_constant_s", v, 0.001, 1.0, false)?;
        }
        Ok(())
    }
}

impl PsoConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=1000).contains(&self.particles) {
            return Err(ConfigError::new(
                "pso.particles",
                self.particles,
                "1 ..= 1000",
            ));
        }
        if !(1..=1000).contains(&self.iterations) {
            return Err(ConfigError::new(
                "pso.iterations",
                self.iterations,
                "1 ..= 1000",
            ));
        }
        check("pso.inertia_start", self.inertia_start, 0.0, 2.0, false)?;
        check(
            "pso.inertia_end",
            self.inertia_end,
            0.0,
            self.inertia_start,
            false,
        )?;
        check("pso.c1", self.c1, 0.0, 4.0, false)?;
        check("pso.c2", self.c2, 0.0, 4.0, false)?;
        check("pso.lambda0", self.lambda0, 0.0, 1e6, false)?;
        let b = self.delta_u_bound;
        // Each element on its own: `f64::min` would pass a NaN through (found by the fuzzer).
        if check("pso.delta_u_bound", b[0], 0.0, 1.0, false).is_err()
            || check("pso.delta_u_bound", b[1], 0.0, 1.0, false).is_err()
            || check("pso.delta_u_bound", b[2], 0.0, 100.0, false).is_err()
        {
            return Err(ConfigError::new(
                "pso.delta_u_bound",
                b,
                "[ux in [0, 1], uy in [0, 1], U1 in [0, 100] N]",
            ));
        }
        if let Some(r) = &self.rollout {
            if !(1..=50).contains(&r.steps) {
                return Err(ConfigError::new("pso.rollout.steps", r.steps, "1 ..= 50"));
            }
            check("pso.rollout.lambda", r.lambda, 0.0, 1e6, false)?;
            if !(r.min_relative_improvement.is_finite()
                && (0.0..1.0).contains(&r.min_relative_improvement))
            {
                return Err(ConfigError::new(
                    "pso.rollout.min_relative_improvement",
                    r.min_relative_improvement,
                    "[0, 1)",
                ));
            }
        }
        Ok(())
    }
}

impl OuterConfig {
    /// Tilt limit in radians.
    pub fn tilt_limit_rad(&self) -> f64 {
        self.tilt_limit_deg.to_radians()
    }

    /// The collective thrust ceiling for rotors that give `rotor_max_thrust_n` together, N.
    pub fn max_thrust_n(&self, rotor_max_thrust_n: f64) -> f64 {
        rotor_max_thrust_n * self.thrust_limit_fraction.unwrap_or(1.0)
    }

    /// Checks every range and that the tables the chosen controller needs are present.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check("tilt_limit_deg", self.tilt_limit_deg, 0.0, 80.0, true)?;
        if let Some(f) = self.thrust_limit_fraction {
            check("thrust_limit_fraction", f, 0.0, 1.0, true)?;
        }
        // the tables the chosen controller reads are present
        self.controller.select(self).map(drop)?;
        if let Some(pd) = &self.pd {
            pd.validate()?;
        }
        if let Some(mpc) = &self.mpc {
            mpc.validate()?;
        }
        if let Some(pso) = &self.pso {
            pso.validate()?;
        }
        if let Some(geometric) = &self.geometric {
            geometric.validate()?;
        }
        if let Some(observer) = &self.observer {
            observer.validate()?;
        }
        if let (Some(pso), Some(mpc)) = (&self.pso, &self.mpc)
            && let Some(r) = &pso.rollout
            && r.steps > mpc.prediction_horizon
        {
            return Err(ConfigError::new(
                "pso.rollout.steps",
                r.steps,
                "at most mpc.prediction_horizon",
            ));
        }
        Ok(())
    }
}

//! LQR attitude law of section 3.3: eq. (42)–(50), gain scheduling by reference speed
//! (section 3.3, last paragraph) or by state energy (eq. 51), and control-rate relaxation.
//!
//! # Model and cost
//!
//! Each body axis `i` is the double integrator of eq. (42), `x = [angle error, rate error]`,
//! `A = [0 1; 0 0]`, `B = [0; 1/I_i]` (eq. 45), with `Q0_i = diag(q_angle_i, q_rate_i)` and
//! `R_i` from the config (see [`crate::config::LqrConfig`] for the mapping of the paper's
//! 4-entry `Q`). The control law is `u = −K x` (eq. 50), applied as
//! `τ_i = k_angle_i e_i − k_rate_i (ω_i − ω_sp,i)` with `e` the quaternion error of
//! [`crate::attitude`].
//!
//! # Relaxation (eq. 46–50)
//!
//! Penalising `ε ẋ'ẋ` with `ẋ = A x + B u` gives eq. (48): `Q + εA'A`, `R + εB'B` and a cross
//! term `2ε x'A'B u`. `"paper"` drops the cross term (eq. 49–50); `"exact"` keeps it as
//! `N = εA'B` in the Riccati equation and gain `K = R⁻¹(B'P + N')`. For the attitude double
//! integrator `A'B = [0 1; 0 0]' [0; b] = 0`, so the two coincide exactly (tested); they differ
//! only for models with `A'B ≠ 0`, e.g. if rate damping or gyroscopic coupling were modelled.
//! With `B'B = 1/I²` (62 500 for `Ixx = 4e-3`), `ε = 1e-4` already raises `R` from 1 to 7.25.
//!
//! # Scheduling
//!
//! The scheduled weight is `Q = f Q0 (+ εA'A)`, a scalar factor `f` on the nominal weight:
//! `"speed"`: `f = 1` below `speed_low_m_s`, `speed_q_factor` above `speed_high_m_s`, linear in
//! between; `"energy"`: `f = min(1 + ρ‖x_r‖², energy_q_factor_max)` (eq. 51) with
//! `‖x_r‖² = ‖e‖² + ‖ω − ω_sp‖²` over all three axes. Gains are solved at construction on
//! `schedule_grid_points` factors evenly spaced over the factor range, and `step` interpolates
//! them linearly in `f`: no Riccati solve at run time.
//!
//! # Rate limit (`rate_limit_rad_s`, ours)
//!
//! The same law, regrouped as a rate loop, `τ_i = k_rate_i (ω_r,i − ω̃_i)` with the rate it
//! steers toward `ω_r,i = (k_angle_i / k_rate_i) e_i` — and that rate clamped to `±limit_i`
//! (PX4's `MC_ROLLRATE_MAX` in its cascade). Within the limit it is the LQR exactly; for a large
//! attitude error the vehicle turns at the limit and can brake in time, where the linear law
//! asks for torque the rotors cannot give and overshoots.
//!
//! # Discretisation
//!
//! `design = "discrete"` (recommended): DARE on the exact zero-order-hold model at the
//! controller's `dt` (`A_d = [1 dt; 0 1]`, `B_d = [dt²/(2I); dt/I]`) with the continuous cost
//! sampled as `Q dt`, `R dt`, `N dt`; the gain tends to the continuous one as `dt → 0` and
//! accounts for the sample-and-hold delay at 500 Hz. `design = "continuous"`: CARE of eq. (49)
//! (or with `N`), gains applied unchanged.

use nalgebra::{DMatrix, Matrix2, Vector2, Vector3};
use serde::Deserialize;

use crate::attitude::AxisErrors;
use crate::config::{ConfigError, InnerConfig, in_range, missing, validate_weights};
use crate::law::{
    AttitudeLaw, AttitudeProblem, ControllerKind, InnerVariant, LawTable, Selected, table,
};
use crate::riccati::{RiccatiOptions, solve_care, solve_dare, stability_margins};
use crate::{AttitudeModel, Error, InnerStatus, Result};

/// Whether LQR gains come from the discrete or the continuous Riccati equation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum LqrDesign {
    /// Discrete LQR: DARE on the exact zero-order-hold model at the controller's `dt`, with the
    /// continuous cost sampled as `Q dt`, `R dt`, `N dt` (recommended at 500 Hz).
    Discrete,
    /// Continuous LQR: CARE of eq. (49) on eq. (45), gains applied unchanged at any `dt`.
    Continuous,
}

/// Gain scheduling of the LQR state weight.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Deserialize,
    strum::IntoStaticStr,
    strum::VariantArray,
    schemars::JsonSchema,
)]
#[serde(rename_all = "lowercase")]
#[strum(serialize_all = "lowercase")]
pub enum Scheduling {
    /// Fixed `Q`.
    None,
    /// `Q` scaled by reference speed (section 3.3): ×1 below `speed_low_m_s`, ×`speed_q_factor`
    /// above `speed_high_m_s`, linear in between.
    Speed,
    /// `Q_k = Q0 (1 + ρ‖x_r‖²)` (eq. 51), with the factor capped at `energy_q_factor_max`.
    Energy,
}

/// Control-rate relaxation of eq. (46)–(50).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Deserialize,
    strum::IntoStaticStr,
    strum::VariantArray,
    schemars::JsonSchema,
)]
#[serde(rename_all = "lowercase")]
#[strum(serialize_all = "lowercase")]
pub enum Relaxation {
    /// ε = 0.
    Off,
    /// The paper's eq. (49)–(50): `Q + εA'A`, `R + εB'B`, cross term `2ε x'A'B u` dropped.
    Paper,
    /// Eq. (48) kept whole: the cross term `N = εA'B` enters the Riccati equation and gain.
    Exact,
}

/// `[inner.lqr]`: weights and options of the LQR inner loop.
///
/// # How the paper's 4-entry `Q` maps onto three channels
///
/// Eq. (42) splits the attitude into three double integrators (roll, pitch, yaw), each with
/// state `[angle error, rate error]`. The paper's `Q = diag(200, 200, 2, 2)` (section 5.1) has
/// four entries; we read them as `[q_roll_angle, q_pitch_angle, q_roll_rate, q_pitch_rate]`,
/// consistent with section 3.3 ("[10, 200] for attitude states and [1, 20] for angular
/// rates"). The paper holds yaw at zero and does not state its weight, so the yaw channel has
/// its own explicit key `q_yaw_diag = [q_yaw_angle, q_yaw_rate]`.
#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LqrConfig {
    /// `"discrete"` or `"continuous"`, see [`LqrDesign`].
    pub design: LqrDesign,
    /// `[q_roll_angle (1/rad²), q_pitch_angle (1/rad²), q_roll_rate (s²/rad²),
    /// q_pitch_rate (s²/rad²)]`. Range: angles (0, 1e6], rates [0, 1e6].
    pub q_diag: [f64; 4],
    /// `[q_yaw_angle, q_yaw_rate]`, same units and ranges as `q_diag`.
    pub q_yaw_diag: [f64; 2],
    /// Torque weights `[r_roll, r_pitch, r_yaw]` \[1/(N m)²\]. Range (0, 1e6].
    pub r_diag: [f64; 3],
    /// `"none"`, `"speed"` or `"energy"`, see [`Scheduling`].
    pub scheduling: Scheduling,
    /// `"off"`, `"paper"` or `"exact"`, see [`Relaxation`].
    pub relaxation: Relaxation,
    /// Relaxation factor ε \[s²\] of eq. (46); required unless `relaxation = "off"`. Range [0, 1].
    pub relaxation_epsilon: Option<f64>,
    /// Speed below which `Q` is unscaled \[m/s\]; required for `"speed"`. Range [0, 100].
    pub speed_low_m_s: Option<f64>,
    /// Speed above which `Q` is scaled by `speed_q_factor` \[m/s\]; `> speed_low_m_s`, ≤ 100.
    pub speed_high_m_s: Option<f64>,
    /// Scale of `Q` at high speed (paper: 1.4); required for `"speed"`. Range [0.1, 100].
    pub speed_q_factor: Option<f64>,
    /// `ρ` of eq. (51) [1/rad², rates counted as rad/s]; required for `"energy"`. Range [0, 1e4].
    pub energy_rho: Option<f64>,
    /// Cap on the eq. (51) factor `1 + ρ‖x‖²`; required for `"energy"`. Range [1, 100].
    pub energy_q_factor_max: Option<f64>,
    /// Number of precomputed gains over the factor range, interpolated linearly in between;
    /// required unless `scheduling = "none"`. Range [2, 1000].
    pub schedule_grid_points: Option<usize>,
    /// Largest body rate the law steers toward, per axis \[rad/s\] (roll, pitch, yaw), in
    /// (0, 100]: the law written as a rate loop, `τ = −k_rate (ω̃ − clamp((k_angle / k_rate) e,
    /// ±limit))`, the LQR itself while the rate it asks for is within the limit (see
    /// [`crate::lqr`]). Absent: no limit (the paper's law).
    pub rate_limit_rad_s: Option<[f64; 3]>,
}

impl LqrConfig {
    /// Checks the LQR keys; `prefix` is the dotted path of this table (`"lqr"`).
    pub fn validate_at(&self, prefix: &str) -> std::result::Result<(), ConfigError> {
        validate_weights(prefix, &self.q_diag, &self.q_yaw_diag, &self.r_diag)?;
        let k = |name: &str| format!("{prefix}.{name}");
        if self.relaxation != Relaxation::Off {
            let e = self
                .relaxation_epsilon
                .ok_or_else(|| missing(&k("relaxation_epsilon"), "unless relaxation = \"off\""))?;
            in_range(&k("relaxation_epsilon"), e, 0.0, 1.0, false)?;
        }
        if let Some(l) = &self.rate_limit_rad_s {
            for v in l {
                in_range(&k("rate_limit_rad_s"), *v, 0.0, 100.0, true)?;
            }
        }
        if self.scheduling != Scheduling::None {
            let n = self.schedule_grid_points.ok_or_else(|| {
                missing(&k("schedule_grid_points"), "unless scheduling = \"none\"")
            })?;
            if !(2..=1000).contains(&n) {
                return Err(ConfigError::new(
                    &k("schedule_grid_points"),
                    n,
                    "integer in [2, 1000]",
                ));
            }
        }
        match self.scheduling {
            Scheduling::None => {}
            Scheduling::Speed => {
                let when = "when scheduling = \"speed\"";
                let lo = self
                    .speed_low_m_s
                    .ok_or_else(|| missing(&k("speed_low_m_s"), when))?;
                let hi = self
                    .speed_high_m_s
                    .ok_or_else(|| missing(&k("speed_high_m_s"), when))?;
                let f = self
                    .speed_q_factor
                    .ok_or_else(|| missing(&k("speed_q_factor"), when))?;
                in_range(&k("speed_low_m_s"), lo, 0.0, 100.0, false)?;
                if !(hi.is_finite() && hi > lo && hi <= 100.0) {
                    return Err(ConfigError::new(
                        &k("speed_high_m_s"),
                        hi,
                        &format!("finite, in ({lo}, 100] (above speed_low_m_s)"),
                    ));
                }
                in_range(&k("speed_q_factor"), f, 0.1, 100.0, false)?;
            }
            Scheduling::Energy => {
                let when = "when scheduling = \"energy\"";
                let rho = self
                    .energy_rho
                    .ok_or_else(|| missing(&k("energy_rho"), when))?;
                let fmax = self
                    .energy_q_factor_max
                    .ok_or_else(|| missing(&k("energy_q_factor_max"), when))?;
                in_range(&k("energy_rho"), rho, 0.0, 1e4, false)?;
                in_range(&k("energy_q_factor_max"), fmax, 1.0, 100.0, false)?;
            }
        }
        Ok(())
    }

    /// The relaxation factor in effect (0 when `relaxation = "off"`).
    pub fn epsilon(&self) -> f64 {
        match self.relaxation {
            Relaxation::Off => 0.0,
            _ => self.relaxation_epsilon.unwrap_or(0.0),
        }
    }
}

impl LawTable for LqrConfig {
    fn validate(&self) -> std::result::Result<(), ConfigError> {
        self.validate_at("lqr")
    }
}

/// The registration of `"lqr"` ([`crate::law`]): reads `[inner.lqr]`; the variant it reports
/// says which of the paper's options (scheduling, relaxation) are on.
pub fn select(
    cfg: &InnerConfig,
    k: ControllerKind,
) -> std::result::Result<Selected<'_>, ConfigError> {
    let lqr = table(&cfg.lqr, "lqr", k)?;
    let variant = match (
        lqr.scheduling != Scheduling::None,
        lqr.relaxation != Relaxation::Off,
    ) {
        (false, false) => InnerVariant::Lqr,
        (true, false) => InnerVariant::LqrScheduled,
        (false, true) => InnerVariant::LqrRelaxed,
        (true, true) => InnerVariant::LqrFull,
    };
    Ok(Selected::new(variant, move |model, dt_s| {
        Ok(Box::new(LqrLaw::new(lqr, model, dt_s)?))
    }))
}

/// Gains of one axis: `[k_angle (N m/rad), k_rate (N m s/rad)]`.
pub type AxisGain = [f64; 2];

#[derive(Debug, Clone, PartialEq)]
enum Schedule {
    None,
    Speed {
        low_m_s: f64,
        high_m_s: f64,
        factor: f64,
    },
    Energy {
        rho: f64,
        factor_max: f64,
    },
}

/// The LQR law with its precomputed gain table.
#[derive(Debug, Clone, PartialEq)]
pub struct LqrLaw {
    schedule: Schedule,
    /// Schedule factors `f` of the grid, increasing.
    factors: Vec<f64>,
    /// `gains[j][axis]` at `factors\[j\]`.
    gains: Vec<[AxisGain; 3]>,
    inertia_kg_m2: Vector3<f64>,
    dt_s: f64,
    rate_limit_rad_s: Option<[f64; 3]>,
}

/// Exact zero-order-hold model of `θ'' = τ / I` at period `dt`.
pub fn zoh_double_integrator(inertia_kg_m2: f64, dt_s: f64) -> (Matrix2<f64>, Vector2<f64>) {
    (
        Matrix2::new(1.0, dt_s, 0.0, 1.0),
        Vector2::new(dt_s * dt_s / (2.0 * inertia_kg_m2), dt_s / inertia_kg_m2),
    )
}

/// Solves one axis: nominal weights `q0 = [q_angle, q_rate]`, `r`, schedule factor `f`,
/// relaxation `ε` (and whether the cross term is kept).
#[allow(clippy::too_many_arguments)]
pub fn axis_gain(
    design: LqrDesign,
    inertia_kg_m2: f64,
    dt_s: f64,
    q0: [f64; 2],
    r: f64,
    factor: f64,
    epsilon: f64,
    keep_cross_term: bool,
) -> Result<AxisGain> {
    let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, 0.0]);
    let b = DMatrix::from_row_slice(2, 1, &[0.0, 1.0 / inertia_kg_m2]);
    let q = DMatrix::from_row_slice(2, 2, &[factor * q0[0], 0.0, 0.0, factor * q0[1]])
        + a.transpose() * &a * epsilon;
    let r = DMatrix::from_element(1, 1, r) + b.transpose() * &b * epsilon;
    let n = a.transpose() * &b * epsilon;
    let n = keep_cross_term.then_some(n);
    let opts = RiccatiOptions::default();
    let sol = match design {
        LqrDesign::Continuous => solve_care(&a, &b, &q, &r, n.as_ref(), &opts)?,
        LqrDesign::Discrete => {
            let (ad, bd) = zoh_double_integrator(inertia_kg_m2, dt_s);
            let ad = DMatrix::from_column_slice(2, 2, ad.as_slice());
            let bd = DMatrix::from_column_slice(2, 1, bd.as_slice());
            let nd = n.map(|n| n * dt_s);
            solve_dare(&ad, &bd, &(q * dt_s), &(r * dt_s), nd.as_ref(), &opts)?
        }
    };
    Ok([sol.k[(0, 0)], sol.k[(0, 1)]])
}

impl LqrLaw {
    /// Designs the gain table for a validated `[inner.lqr]`, the model and the period `dt_s`.
    pub fn new(cfg: &LqrConfig, model: &AttitudeModel, dt_s: f64) -> Result<Self> {
        cfg.validate_at("lqr")?;
        let eps = cfg.epsilon();
        let keep_cross = cfg.relaxation == Relaxation::Exact;
        let missing = |key: &'static str| Error::InvalidArgument {
            what: key,
            value: "<missing>".into(),
            allowed: "set",
        };
        let (schedule, lo, hi) = match cfg.scheduling {
            Scheduling::None => (Schedule::None, 1.0, 1.0),
            Scheduling::Speed => {
                let factor = cfg
                    .speed_q_factor
                    .ok_or_else(|| missing("lqr.speed_q_factor"))?;
                let s = Schedule::Speed {
                    low_m_s: cfg
                        .speed_low_m_s
                        .ok_or_else(|| missing("lqr.speed_low_m_s"))?,
                    high_m_s: cfg
                        .speed_high_m_s
                        .ok_or_else(|| missing("lqr.speed_high_m_s"))?,
                    factor,
                };
                (s, factor.min(1.0), factor.max(1.0))
            }
            Scheduling::Energy => {
                let factor_max = cfg
                    .energy_q_factor_max
                    .ok_or_else(|| missing("lqr.energy_q_factor_max"))?;
                let s = Schedule::Energy {
                    rho: cfg.energy_rho.ok_or_else(|| missing("lqr.energy_rho"))?,
                    factor_max,
                };
                (s, 1.0, factor_max)
            }
        };
        let points = if matches!(schedule, Schedule::None) || hi <= lo {
            1
        } else {
            cfg.schedule_grid_points.unwrap_or(2).max(2)
        };
        let factors: Vec<f64> = (0..points)
            .map(|j| {
                if points == 1 {
                    lo
                } else {
                    lo + (hi - lo) * j as f64 / (points - 1) as f64
                }
            })
            .collect();
        let q0 = [
            [cfg.q_diag[0], cfg.q_diag[2]],
            [cfg.q_diag[1], cfg.q_diag[3]],
            cfg.q_yaw_diag,
        ];
        let mut gains = Vec::with_capacity(points);
        for &f in &factors {
            let mut g = [[0.0; 2]; 3];
            for (axis, gi) in g.iter_mut().enumerate() {
                *gi = axis_gain(
                    cfg.design,
                    model.inertia_kg_m2[axis],
                    dt_s,
                    q0[axis],
                    cfg.r_diag[axis],
                    f,
                    eps,
                    keep_cross,
                )?;
            }
            gains.push(g);
        }
        let law = Self {
            schedule,
            factors,
            gains,
            inertia_kg_m2: model.inertia_kg_m2,
            dt_s,
            rate_limit_rad_s: cfg.rate_limit_rad_s,
        };
        // The sampled loop must be stable at every grid factor and between them (continuous
        // gains can fail this at long periods: their fast pole ignores the hold).
        let mut probes = law.factors.clone();
        probes.extend(law.factors.windows(2).map(|w| 0.5 * (w[0] + w[1])));
        for f in probes {
            match law.sampled_spectral_radius(f) {
                Some(rho) if rho < 1.0 => {}
                other => {
                    return Err(Error::InvalidArgument {
                        what: "LQR gain sampled at dt_s (closed-loop spectral radius)",
                        value: format!("{other:?} at schedule factor {f}, dt_s = {dt_s}"),
                        allowed: "< 1; use design = \"discrete\" or a shorter dt_s",
                    });
                }
            }
        }
        Ok(law)
    }

    /// The grid of schedule factors the gains were solved at.
    pub fn grid_factors(&self) -> &[f64] {
        &self.factors
    }

    /// The schedule factor `f` for the current errors and reference speed.
    pub fn schedule_factor(&self, err: &AxisErrors, speed_m_s: f64) -> f64 {
        match self.schedule {
            Schedule::None => 1.0,
            Schedule::Speed {
                low_m_s,
                high_m_s,
                factor,
            } => {
                let t = ((speed_m_s - low_m_s) / (high_m_s - low_m_s)).clamp(0.0, 1.0);
                1.0 + (factor - 1.0) * t
            }
            Schedule::Energy { rho, factor_max } => (1.0 + rho * err.energy()).min(factor_max),
        }
    }

    /// Gains at schedule factor `f`, linearly interpolated on the grid (clamped to its ends).
    pub fn gains_at(&self, factor: f64) -> [AxisGain; 3] {
        let n = self.factors.len();
        let (first, last) = (self.factors[0], self.factors[n - 1]);
        if n == 1 || !factor.is_finite() || factor <= first {
            return self.gains[0];
        }
        if factor >= last {
            return self.gains[n - 1];
        }
        let pos = (factor - first) / (last - first) * (n - 1) as f64;
        let j = (pos.floor() as usize).min(n - 2);
        let t = pos - j as f64;
        let mut g = [[0.0; 2]; 3];
        for (axis, ga) in g.iter_mut().enumerate() {
            for (c, v) in ga.iter_mut().enumerate() {
                *v = (1.0 - t) * self.gains[j][axis][c] + t * self.gains[j + 1][axis][c];
            }
        }
        g
    }

    /// Body torque \[N m\]: `τ_i = k_angle_i e_i − k_rate_i (ω_i − ω_sp,i)` at the scheduled
    /// gains; with a rate limit, the same law as a rate loop whose rate setpoint
    /// `(k_angle_i / k_rate_i) e_i` is clamped to `±limit_i` (module docs).
    pub fn torque(&self, err: &AxisErrors, speed_m_s: f64) -> Vector3<f64> {
        let g = self.gains_at(self.schedule_factor(err, speed_m_s));
        Vector3::from_fn(|i, _| {
            let [ka, kr] = g[i];
            match self.rate_limit_rad_s {
                Some(l) if kr > 0.0 => {
                    let rate_sp = (ka / kr * err.angle_rad[i]).clamp(-l[i], l[i]);
                    kr * (rate_sp - err.rate_rad_s[i])
                }
                _ => ka * err.angle_rad[i] - kr * err.rate_rad_s[i],
            }
        })
    }

    /// Largest closed-loop eigenvalue modulus over the three axes of the sampled loop
    /// (ZOH model at the design `dt`, gain at factor `f`); `< 1` means stable. Works for both
    /// designs, since continuous gains are also applied at `dt`.
    pub fn sampled_spectral_radius(&self, factor: f64) -> Option<f64> {
        let g = self.gains_at(factor);
        let mut worst: f64 = 0.0;
        for (axis, ga) in g.iter().enumerate() {
            let (ad, bd) = zoh_double_integrator(self.inertia_kg_m2[axis], self.dt_s);
            let k = nalgebra::RowVector2::new(ga[0], ga[1]);
            let cl = ad - bd * k;
            let cl = DMatrix::from_column_slice(2, 2, cl.as_slice());
            let m = stability_margins(&cl, false)?;
            worst = m.iter().copied().fold(worst, f64::max);
        }
        Some(worst)
    }
}

impl AttitudeLaw for LqrLaw {
    fn torque(&mut self, p: &AttitudeProblem) -> (Vector3<f64>, InnerStatus) {
        (
            LqrLaw::torque(self, &p.errors, p.reference_speed_m_s),
            InnerStatus::Ok,
        )
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    fn cfg(scheduling: &str, relaxation: &str, design: &str) -> LqrConfig {
        toml::from_str(&format!(
            r#"
            design = "{design}"
            q_diag = [200.0, 200.0, 2.0, 2.0]
            q_yaw_diag = [20.0, 2.0]
            r_diag = [1.0, 1.0, 1.0]
            scheduling = "{scheduling}"
            relaxation = "{relaxation}"
            relaxation_epsilon = 1e-4
            speed_low_m_s = 1.0
            speed_high_m_s = 3.0
            speed_q_factor = 1.4
            energy_rho = 5.0
            energy_q_factor_max = 3.0
            schedule_grid_points = 9
            "#
        ))
        .unwrap()
    }

    #[test]
    fn discrete_gain_matches_scipy_value() {
        // scipy solve_discrete_are on the ZOH roll model, Q dt, R dt (riccati_reference.json).
        let law = LqrLaw::new(
            &cfg("none", "off", "discrete"),
            &AttitudeModel::paper(),
            0.002,
        )
        .unwrap();
        let g = law.gains_at(1.0);
        assert!((g[0][0] - 9.901942113767463).abs() < 1e-8);
        assert!((g[0][1] - 1.0294173658697312).abs() < 1e-8);
    }

    #[test]
    fn rate_limit_is_the_lqr_within_it_and_caps_the_rate_beyond() {
        let plain = LqrLaw::new(
            &cfg("none", "off", "discrete"),
            &AttitudeModel::paper(),
            0.002,
        )
        .unwrap();
        let mut c = cfg("none", "off", "discrete");
        c.rate_limit_rad_s = Some([4.0, 4.0, 2.0]);
        let limited = LqrLaw::new(&c, &AttitudeModel::paper(), 0.002).unwrap();
        let [ka, kr] = plain.gains_at(1.0)[0];
        // GIVEN a small error (asked rate (ka/kr) 0.1 = 0.96 rad/s, inside the limit)
        let small = AxisErrors {
            angle_rad: Vector3::new(0.1, -0.05, 0.2),
            rate_rad_s: Vector3::new(0.3, 0.0, -0.1),
        };
        // THEN the two laws agree
        assert!((limited.torque(&small, 0.0) - plain.torque(&small, 0.0)).norm() < 1e-12);
        // GIVEN a 1 rad roll error while already turning at 4 rad/s toward it
        let large = AxisErrors {
            angle_rad: Vector3::new(1.0, 0.0, 0.0),
            rate_rad_s: Vector3::new(4.0, 0.0, 0.0), // ω − ω_sp > 0 closes e > 0
        };
        // THEN the limited law holds the rate (no torque) where the plain one still accelerates
        assert!(limited.torque(&large, 0.0).x.abs() < 1e-12);
        let push = plain.torque(&large, 0.0).x;
        assert!(
            (push - (ka - 4.0 * kr)).abs() < 1e-9 && push > 1.0,
            "{push}"
        );
        // AND a limit that is not positive is refused naming the key
        c.rate_limit_rad_s = Some([4.0, 0.0, 2.0]);
        assert_eq!(
            c.validate_at("lqr").unwrap_err().key,
            "lqr.rate_limit_rad_s"
        );
    }

    #[test]
    fn continuous_design_matches_closed_form() {
        let law = LqrLaw::new(
            &cfg("none", "off", "continuous"),
            &AttitudeModel::paper(),
            0.002,
        )
        .unwrap();
        let g = law.gains_at(1.0);
        assert!((g[0][0] - 200.0f64.sqrt()).abs() < 1e-9);
        assert!((g[2][0] - 20.0f64.sqrt()).abs() < 1e-9);
    }

    #[test]
    fn paper_and_exact_relaxation_coincide() {
        for design in ["discrete", "continuous"] {
            let p = LqrLaw::new(
                &cfg("speed", "paper", design),
                &AttitudeModel::paper(),
                0.002,
            )
            .unwrap();
            let e = LqrLaw::new(
                &cfg("speed", "exact", design),
                &AttitudeModel::paper(),
                0.002,
            )
            .unwrap();
            assert_eq!(p.gains, e.gains, "{design}");
        }
    }

    #[test]
    fn speed_schedule_is_piecewise_linear() {
        let law = LqrLaw::new(
            &cfg("speed", "off", "discrete"),
            &AttitudeModel::paper(),
            0.002,
        )
        .unwrap();
        let z = AxisErrors {
            angle_rad: Vector3::zeros(),
            rate_rad_s: Vector3::zeros(),
        };
        assert_eq!(law.schedule_factor(&z, 0.5), 1.0);
        assert!((law.schedule_factor(&z, 2.0) - 1.2).abs() < 1e-12);
        assert!((law.schedule_factor(&z, 5.0) - 1.4).abs() < 1e-12);
        // stiffer at high speed
        assert!(law.gains_at(1.4)[0][0] > law.gains_at(1.0)[0][0]);
    }

    #[test]
    fn energy_schedule_follows_eq_51_with_cap() {
        let law = LqrLaw::new(
            &cfg("energy", "paper", "discrete"),
            &AttitudeModel::paper(),
            0.002,
        )
        .unwrap();
        let e = AxisErrors {
            angle_rad: Vector3::new(0.1, 0.0, 0.0),
            rate_rad_s: Vector3::new(0.0, 0.2, 0.0),
        };
        assert!((law.schedule_factor(&e, 0.0) - (1.0 + 5.0 * 0.05)).abs() < 1e-12);
        let big = AxisErrors {
            angle_rad: Vector3::new(1.0, 0.0, 0.0),
            rate_rad_s: Vector3::zeros(),
        };
        assert_eq!(law.schedule_factor(&big, 0.0), 3.0);
    }

    #[test]
    fn interpolated_gain_is_close_to_exact_solve() {
        let c = cfg("energy", "off", "discrete");
        let law = LqrLaw::new(&c, &AttitudeModel::paper(), 0.002).unwrap();
        let f = 1.37;
        let exact = axis_gain(
            LqrDesign::Discrete,
            4e-3,
            0.002,
            [200.0, 2.0],
            1.0,
            f,
            0.0,
            false,
        )
        .unwrap();
        let interp = law.gains_at(f)[0];
        assert!(
            (interp[0] - exact[0]).abs() < 1e-2 * exact[0],
            "{interp:?} vs {exact:?}"
        );
        assert!((interp[1] - exact[1]).abs() < 1e-2 * exact[1]);
    }

    #[test]
    fn continuous_gains_unstable_when_sampled_are_rejected() {
        // At 250 Hz the continuous design's fast pole (about −500 rad/s at f = 2) is beyond
        // what a zero-order hold tolerates; construction refuses it.
        let r = LqrLaw::new(
            &cfg("energy", "off", "continuous"),
            &AttitudeModel::paper(),
            0.004,
        );
        assert!(matches!(r, Err(Error::InvalidArgument { .. })), "{r:?}");
        assert!(
            LqrLaw::new(
                &cfg("energy", "off", "discrete"),
                &AttitudeModel::paper(),
                0.004
            )
            .is_ok()
        );
    }

    #[test]
    fn every_scheduled_gain_is_stable() {
        // GIVEN every variant and both designs WHEN the sampled closed loop is formed at every
        // grid factor and halfway between THEN all eigenvalues lie inside the unit circle.
        for design in ["discrete", "continuous"] {
            for sched in ["none", "speed", "energy"] {
                for relax in ["off", "paper", "exact"] {
                    let dts: &[f64] = if design == "discrete" {
                        &[0.001, 0.002, 0.004, 0.01]
                    } else {
                        &[0.001, 0.002]
                    };
                    for &dt in dts {
                        let law =
                            LqrLaw::new(&cfg(sched, relax, design), &AttitudeModel::paper(), dt)
                                .unwrap();
                        let f = law.grid_factors().to_vec();
                        let mut probes = f.clone();
                        probes.extend(f.windows(2).map(|w| 0.5 * (w[0] + w[1])));
                        for p in probes {
                            let rho = law.sampled_spectral_radius(p).unwrap();
                            assert!(
                                rho < 1.0,
                                "{design} {sched} {relax} dt {dt} f {p}: |eig| {rho}"
                            );
                        }
                    }
                }
            }
        }
    }
}

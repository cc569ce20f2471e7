//! Typed `[inner]` configuration (a table of a scenario TOML file) and its validation.
//!
//! Every gain and weight must be given explicitly: there are no serde defaults. Keys carry
//! their unit in the name where they have one. [`InnerConfig::validate`] reports the first bad
//! key as a dotted path relative to `[inner]` (e.g. `lqr.q_diag`), the value and the range.
//!
//! ```toml
//! [inner]
//! controller = "lqr"              # "pd" | "lqr" | "mpc" | "geometric"
//! hover_thrust_n = 9.8            # thrust used when the commanded thrust is NaN/Inf
//!
//! [inner.pd]                      # required when controller = "pd"
//! kp_nm_per_rad = [1.6, 1.6, 1.0]     # roll, pitch, yaw
//! kd_nm_s_per_rad = [0.11, 0.11, 0.1]
//!
//! [inner.lqr]                     # required when controller = "lqr"
//! design = "discrete"             # "discrete" (DARE on the ZOH model at dt) | "continuous" (CARE)
//! q_diag = [200.0, 200.0, 2.0, 2.0]   # [roll angle, pitch angle, roll rate, pitch rate]
//! q_yaw_diag = [20.0, 2.0]            # [yaw angle, yaw rate]
//! r_diag = [1.0, 1.0, 1.0]            # roll, pitch, yaw torque
//! scheduling = "speed"            # "none" | "speed" | "energy"
//! relaxation = "paper"            # "off" | "paper" | "exact"
//! relaxation_epsilon = 1e-4       # required unless relaxation = "off"
//! speed_low_m_s = 1.0             # required when scheduling = "speed"
//! speed_high_m_s = 3.0
//! speed_q_factor = 1.4
//! # energy_rho = 2.0              # required when scheduling = "energy"
//! # energy_q_factor_max = 3.0
//! schedule_grid_points = 9        # required unless scheduling = "none"
//!
//! [inner.mpc]                     # required when controller = "mpc"
//! horizon_steps = 10
//! q_diag = [200.0, 200.0, 2.0, 2.0]
//! q_yaw_diag = [20.0, 2.0]
//! r_diag = [1.0, 1.0, 1.0]
//! torque_limit_nm = [0.5, 0.5, 0.1]
//! max_iter = 50
//! time_limit_ms = 1.0
//!
//! [inner.geometric]               # required when controller = "geometric"
//! kr_nm_per_rad = [1.6, 1.6, 0.8]     # k_R, body x, y, z (Lee et al. 2010, eq. 16)
//! kw_nm_s_per_rad = [0.12, 0.12, 0.12] # k_Ω
//! ```

use serde::Deserialize;

pub use crate::law::ControllerKind;

/// A bad configuration value: which key, what it was, what is allowed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigError {
    /// Dotted path relative to the `[inner]` table, e.g. `lqr.q_diag`.
    pub key: String,
    /// The offending value as written (or `<missing>`).
    pub value: String,
    /// The allowed range or set.
    pub allowed: String,
}

impl std::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "inner.{} = {} is invalid (allowed: {})",
            self.key, self.value, self.allowed
        )
    }
}

impl std::error::Error for ConfigError {}

fn err(key: &str, value: impl std::fmt::Debug, allowed: &str) -> ConfigError {
    ConfigError {
        key: key.to_string(),
        value: format!("{value:?}"),
        allowed: allowed.to_string(),
    }
}

pub(crate) fn missing(key: &str, when: &str) -> ConfigError {
    ConfigError {
        key: key.to_string(),
        value: "<missing>".to_string(),
        allowed: format!("required {when}"),
    }
}

fn check_range(key: &str, v: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(err(key, v, &format!("finite, in [{lo:e}, {hi:e}]")))
    }
}

fn check_all(key: &str, vs: &[f64], lo: f64, hi: f64) -> Result<(), ConfigError> {
    if vs.iter().all(|v| v.is_finite() && *v >= lo && *v <= hi) {
        Ok(())
    } else {
        Err(err(
            key,
            vs,
            &format!("every entry finite, in [{lo:e}, {hi:e}]"),
        ))
    }
}

/// The `[inner]` table.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InnerConfig {
    /// Which law runs: `"pd"`, `"lqr"`, `"mpc"` or `"geometric"`.
    pub controller: ControllerKind,
    /// Collective thrust \[N\] commanded when the outer loop's thrust setpoint is NaN/Inf
    /// (normally `m g`; 9.8 for the paper's 1 kg vehicle). Range (0, 1e4].
    pub hover_thrust_n: f64,
    /// `[inner.pd]`, required when `controller = "pd"`.
    pub pd: Option<PdConfig>,
    /// `[inner.lqr]`, required when `controller = "lqr"`.
    pub lqr: Option<LqrConfig>,
    /// `[inner.mpc]`, required when `controller = "mpc"`.
    pub mpc: Option<MpcConfig>,
    /// `[inner.geometric]`, required when `controller = "geometric"`.
    pub geometric: Option<GeometricConfig>,
    /// What the allocator gives up first when the rotors saturate:
    /// `"thrust-first"` or `"attitude-first"` (see [`crate::allocation`]). Absent:
    /// `"thrust-first"`, the rig's original policy.
    pub allocation: Option<crate::allocation::Priority>,
    /// Weight of the heading in the attitude error, (0, 1]: the tilt-prioritised error of
    /// [`crate::attitude::tilt_prioritised_setpoint`] (PX4's `MC_YAW_WEIGHT`) for the PD, LQR
    /// and MPC laws. Absent: the full quaternion error (the paper's eq. 44 state, weight 1).
    /// The geometric law keeps its SO(3) error.
    pub yaw_weight: Option<f64>,
}

/// `[inner.geometric]`: gains of the geometric SO(3) law,
/// `M = −k_R∘e_R − k_Ω∘e_Ω + Ω × JΩ` (see [`crate::geometric`]).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeometricConfig {
    /// Attitude gains k_R \[N m / rad\], body x, y, z. Range (0, 1e3].
    pub kr_nm_per_rad: [f64; 3],
    /// Rate gains k_Ω \[N m s / rad\], body x, y, z. Range (0, 1e3].
    pub kw_nm_s_per_rad: [f64; 3],
}

/// `[inner.pd]`: gains of the PD baseline, `τ = kp ∘ e − kd ∘ (ω − ω_sp)`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PdConfig {
    /// Proportional gains \[N m / rad\], roll, pitch, yaw. Range [0, 1e3].
    pub kp_nm_per_rad: [f64; 3],
    /// Derivative gains \[N m s / rad\], roll, pitch, yaw. Range [0, 1e3].
    pub kd_nm_s_per_rad: [f64; 3],
}

/// Whether LQR gains come from the discrete or the continuous Riccati equation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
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
    Debug, Clone, Copy, PartialEq, Eq, Deserialize, strum::IntoStaticStr, strum::VariantArray,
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
    Debug, Clone, Copy, PartialEq, Eq, Deserialize, strum::IntoStaticStr, strum::VariantArray,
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
#[derive(Debug, Clone, PartialEq, Deserialize)]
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

/// `[inner.mpc]`: the inner MPC of the MPC–MPC baseline (per-axis double integrator).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MpcConfig {
    /// Prediction (= control) horizon in inner-loop steps. Range [1, 50].
    pub horizon_steps: usize,
    /// Stage weights, same meaning and units as [`LqrConfig::q_diag`].
    pub q_diag: [f64; 4],
    /// Yaw stage weights, same meaning as [`LqrConfig::q_yaw_diag`].
    pub q_yaw_diag: [f64; 2],
    /// Torque weights \[1/(N m)²\], roll, pitch, yaw. Range (0, 1e6].
    pub r_diag: [f64; 3],
    /// Symmetric torque bound `|τ_i| ≤ limit_i` \[N m\], roll, pitch, yaw. Range (0, 100].
    pub torque_limit_nm: [f64; 3],
    /// Clarabel iteration limit per solve. Range [1, 1000].
    pub max_iter: u32,
    /// Clarabel wall-time limit per solve \[ms\]; a solve that hits it falls back. Range (0, 100].
    pub time_limit_ms: f64,
}

impl InnerConfig {
    /// Checks every key that the selected controller uses; the first bad one is reported.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_range(
            "hover_thrust_n",
            self.hover_thrust_n,
            f64::MIN_POSITIVE,
            1e4,
        )?;
        if let Some(w) = self.yaw_weight {
            check_range("yaw_weight", w, f64::MIN_POSITIVE, 1.0)?;
        }
        // the selected law's table: present and in range
        self.controller.select(self).map(drop)
    }
}

impl PdConfig {
    /// Checks the PD gains.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_all("pd.kp_nm_per_rad", &self.kp_nm_per_rad, 0.0, 1e3)?;
        check_all("pd.kd_nm_s_per_rad", &self.kd_nm_s_per_rad, 0.0, 1e3)
    }
}

impl GeometricConfig {
    /// Checks the geometric gains (Lee et al. require them positive).
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_all(
            "geometric.kr_nm_per_rad",
            &self.kr_nm_per_rad,
            f64::MIN_POSITIVE,
            1e3,
        )?;
        check_all(
            "geometric.kw_nm_s_per_rad",
            &self.kw_nm_s_per_rad,
            f64::MIN_POSITIVE,
            1e3,
        )
    }
}

pub(crate) fn validate_weights(
    prefix: &str,
    q: &[f64; 4],
    q_yaw: &[f64; 2],
    r: &[f64; 3],
) -> Result<(), ConfigError> {
    let qk = format!("{prefix}.q_diag");
    let qyk = format!("{prefix}.q_yaw_diag");
    if !(q[0] > 0.0
        && q[1] > 0.0
        && q[0].is_finite()
        && q[1].is_finite()
        && q[0] <= 1e6
        && q[1] <= 1e6)
        || !(q[2].is_finite()
            && q[3].is_finite()
            && q[2] >= 0.0
            && q[3] >= 0.0
            && q[2] <= 1e6
            && q[3] <= 1e6)
    {
        return Err(err(
            &qk,
            q,
            "angle weights (entries 1, 2) in (0, 1e6], rate weights (3, 4) in [0, 1e6]",
        ));
    }
    if !(q_yaw[0] > 0.0 && q_yaw[0] <= 1e6 && q_yaw[1] >= 0.0 && q_yaw[1] <= 1e6) {
        return Err(err(
            &qyk,
            q_yaw,
            "angle weight in (0, 1e6], rate weight in [0, 1e6]",
        ));
    }
    check_all(&format!("{prefix}.r_diag"), r, f64::MIN_POSITIVE, 1e6)
}

impl LqrConfig {
    /// Checks the LQR keys; `prefix` is the dotted path of this table (`"lqr"`).
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        validate_weights(prefix, &self.q_diag, &self.q_yaw_diag, &self.r_diag)?;
        let k = |name: &str| format!("{prefix}.{name}");
        if self.relaxation != Relaxation::Off {
            let e = self
                .relaxation_epsilon
                .ok_or_else(|| missing(&k("relaxation_epsilon"), "unless relaxation = \"off\""))?;
            check_range(&k("relaxation_epsilon"), e, 0.0, 1.0)?;
        }
        if let Some(l) = &self.rate_limit_rad_s {
            for v in l {
                check_range(&k("rate_limit_rad_s"), *v, f64::MIN_POSITIVE, 100.0)?;
            }
        }
        if self.scheduling != Scheduling::None {
            let n = self.schedule_grid_points.ok_or_else(|| {
                missing(&k("schedule_grid_points"), "unless scheduling = \"none\"")
            })?;
            if !(2..=1000).contains(&n) {
                return Err(err(&k("schedule_grid_points"), n, "integer in [2, 1000]"));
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
                check_range(&k("speed_low_m_s"), lo, 0.0, 100.0)?;
                if !(hi.is_finite() && hi > lo && hi <= 100.0) {
                    return Err(err(
                        &k("speed_high_m_s"),
                        hi,
                        &format!("finite, in ({lo}, 100] (above speed_low_m_s)"),
                    ));
                }
                check_range(&k("speed_q_factor"), f, 0.1, 100.0)?;
            }
            Scheduling::Energy => {
                let when = "when scheduling = \"energy\"";
                let rho = self
                    .energy_rho
                    .ok_or_else(|| missing(&k("energy_rho"), when))?;
                let fmax = self
                    .energy_q_factor_max
                    .ok_or_else(|| missing(&k("energy_q_factor_max"), when))?;
                check_range(&k("energy_rho"), rho, 0.0, 1e4)?;
                check_range(&k("energy_q_factor_max"), fmax, 1.0, 100.0)?;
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

impl MpcConfig {
    /// Checks the MPC keys.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=50).contains(&self.horizon_steps) {
            return Err(err(
                "mpc.horizon_steps",
                self.horizon_steps,
                "integer in [1, 50]",
            ));
        }
        validate_weights("mpc", &self.q_diag, &self.q_yaw_diag, &self.r_diag)?;
        check_all(
            "mpc.torque_limit_nm",
            &self.torque_limit_nm,
            f64::MIN_POSITIVE,
            100.0,
        )?;
        if !(1..=1000).contains(&self.max_iter) {
            return Err(err("mpc.max_iter", self.max_iter, "integer in [1, 1000]"));
        }
        check_range(
            "mpc.time_limit_ms",
            self.time_limit_ms,
            f64::MIN_POSITIVE,
            100.0,
        )
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    const PD: &str = r#"
        controller = "pd"
        hover_thrust_n = 9.8
        [pd]
        kp_nm_per_rad = [1.6, 1.6, 1.0]
        kd_nm_s_per_rad = [0.11, 0.11, 0.1]
    "#;

    const LQR_FULL: &str = r#"
        controller = "lqr"
        hover_thrust_n = 9.8
        [lqr]
        design = "discrete"
        q_diag = [200.0, 200.0, 2.0, 2.0]
        q_yaw_diag = [20.0, 2.0]
        r_diag = [1.0, 1.0, 1.0]
        scheduling = "speed"
        relaxation = "paper"
        relaxation_epsilon = 1e-4
        speed_low_m_s = 1.0
        speed_high_m_s = 3.0
        speed_q_factor = 1.4
        schedule_grid_points = 9
    "#;

    #[test]
    fn pd_parses_and_validates() {
        let c: InnerConfig = toml::from_str(PD).unwrap();
        c.validate().unwrap();
        assert_eq!(
            c.controller.select(&c).unwrap().variant,
            crate::InnerVariant::Pd
        );
    }

    #[test]
    fn lqr_full_parses_and_derives_variant() {
        let c: InnerConfig = toml::from_str(LQR_FULL).unwrap();
        c.validate().unwrap();
        assert_eq!(
            c.controller.select(&c).unwrap().variant,
            crate::InnerVariant::LqrFull
        );
    }

    #[test]
    fn unknown_key_is_rejected() {
        let s = PD.replace("[pd]", "[pd]\nki = 1.0");
        assert!(toml::from_str::<InnerConfig>(&s).is_err());
    }

    #[test]
    fn missing_gain_is_rejected_by_serde() {
        let s = PD.replace("kd_nm_s_per_rad = [0.11, 0.11, 0.1]", "");
        assert!(toml::from_str::<InnerConfig>(&s).is_err());
    }

    #[test]
    fn bad_value_names_the_key() {
        let s = LQR_FULL.replace("r_diag = [1.0, 1.0, 1.0]", "r_diag = [1.0, 0.0, 1.0]");
        let c: InnerConfig = toml::from_str(&s).unwrap();
        let e = c.validate().unwrap_err();
        assert_eq!(e.key, "lqr.r_diag");
        assert!(e.to_string().contains("inner.lqr.r_diag"));
    }

    #[test]
    fn missing_section_names_the_key() {
        let s = PD.replace("controller = \"pd\"", "controller = \"mpc\"");
        let c: InnerConfig = toml::from_str(&s).unwrap();
        assert_eq!(c.validate().unwrap_err().key, "mpc");
    }

    const GEOMETRIC: &str = r#"
        controller = "geometric"
        hover_thrust_n = 9.8
        [geometric]
        kr_nm_per_rad = [1.6, 1.6, 0.8]
        kw_nm_s_per_rad = [0.12, 0.12, 0.12]
    "#;

    #[test]
    fn geometric_parses_validates_and_names_bad_keys() {
        let c: InnerConfig = toml::from_str(GEOMETRIC).unwrap();
        c.validate().unwrap();
        assert_eq!(
            c.controller.select(&c).unwrap().variant,
            crate::InnerVariant::Geometric
        );
        let s = GEOMETRIC.replace("[1.6, 1.6, 0.8]", "[1.6, 0.0, 0.8]");
        let e = toml::from_str::<InnerConfig>(&s)
            .unwrap()
            .validate()
            .unwrap_err();
        assert_eq!(e.key, "geometric.kr_nm_per_rad");
        assert!(e.to_string().contains("inner.geometric.kr_nm_per_rad"));
        let s = GEOMETRIC.replace("[0.12, 0.12, 0.12]", "[0.12, 0.12, -1.0]");
        let e = toml::from_str::<InnerConfig>(&s)
            .unwrap()
            .validate()
            .unwrap_err();
        assert_eq!(e.key, "geometric.kw_nm_s_per_rad");
        let s = GEOMETRIC.replace("kw_nm_s_per_rad", "kw_typo");
        assert!(toml::from_str::<InnerConfig>(&s).is_err());
        let s = PD.replace("controller = \"pd\"", "controller = \"geometric\"");
        let c: InnerConfig = toml::from_str(&s).unwrap();
        assert_eq!(c.validate().unwrap_err().key, "geometric");
    }

    #[test]
    fn missing_schedule_key_is_reported() {
        let s = LQR_FULL.replace("speed_q_factor = 1.4", "");
        let c: InnerConfig = toml::from_str(&s).unwrap();
        assert_eq!(c.validate().unwrap_err().key, "lqr.speed_q_factor");
    }
}

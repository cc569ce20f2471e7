//! Typed `[inner]` configuration (a table of a scenario TOML file) and its validation.
//!
//! Every gain and weight must be given explicitly: there are no serde defaults. Keys carry
//! their unit in the name where they have one. [`InnerConfig::validate`] reports the first bad
//! key as a dotted path relative to `[inner]` (e.g. `lqr.q_diag`), the value and the range.
//!
//! ```toml
//! [inner]
//! controller = "lqr"              # "pd" | "lqr" | "mpc" | "geometric"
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

pub use crate::geometric::GeometricConfig;
pub use crate::law::{ControllerKind, InnerConfig, LawTable};
pub use crate::lqr::{LqrConfig, LqrDesign, Relaxation, Scheduling};
pub use crate::mpc::MpcConfig;
pub use crate::pd::PdConfig;

/// A bad configuration value (the rig's one configuration error): which key, relative to
/// `[inner]` (e.g. `lqr.q_diag`), what it was, what is allowed.
pub use rig::ConfigError;
pub(crate) use rig::check::{all_in_range, in_range, missing};

/// Checks the weights of a quadratic attitude cost (the LQR's and the MPC's) under `prefix`.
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
        return Err(ConfigError::new(
            &qk,
            q,
            "angle weights (entries 1, 2) in (0, 1e6], rate weights (3, 4) in [0, 1e6]",
        ));
    }
    if !(q_yaw[0] > 0.0 && q_yaw[0] <= 1e6 && q_yaw[1] >= 0.0 && q_yaw[1] <= 1e6) {
        return Err(ConfigError::new(
            &qyk,
            q_yaw,
            "angle weight in (0, 1e6], rate weight in [0, 1e6]",
        ));
    }
    all_in_range(&format!("{prefix}.r_diag"), r, 0.0, 1e6, true)
}

/// Declares [`InnerConfig`] with the tables the registry of [`crate::law`] names, each an
/// optional field checked by [`LawTable::validate`] whenever it is present.
macro_rules! inner_config {
    ($($table:ident: $ty:ty,)*) => {
        /// The `[inner]` table.
        #[derive(Debug, Clone, PartialEq, serde::Deserialize, schemars::JsonSchema)]
        #[serde(deny_unknown_fields)]
        pub struct InnerConfig {
            /// Which law runs: one of [`ControllerKind`]'s names (`"pd"`, `"lqr"`, …).
            pub controller: ControllerKind,
            $(
                #[doc = concat!("`[inner.", stringify!($table), "]`: see [`", stringify!($ty),
                    "`]; required when `controller = \"", stringify!($table), "\"`.")]
                pub $table: Option<$ty>,
            )*
            /// What the allocator gives up first when the rotors saturate:
            /// `"thrust-first"` or `"attitude-first"` (see [`crate::allocation`]). Absent:
            /// `"thrust-first"`, the rig's original policy.
            pub allocation: Option<crate::allocation::Priority>,
            /// Weight of the heading in the attitude error, (0, 1]: the tilt-prioritised error
            /// of [`crate::attitude::tilt_prioritised_setpoint`] (PX4's `MC_YAW_WEIGHT`) for
            /// the PD, LQR and MPC laws. Absent: the full quaternion error (the paper's eq. 44
            /// state, weight 1). The geometric law keeps its SO(3) error.
            pub yaw_weight: Option<f64>,
        }

        impl InnerConfig {
            /// Checks each law table that is present, in the registry's order.
            pub(crate) fn validate_tables(&self) -> std::result::Result<(), ConfigError> {
                $(
                    if let Some(t) = &self.$table {
                        LawTable::validate(t)?;
                    }
                )*
                Ok(())
            }
        }
    };
}
pub(crate) use inner_config;

impl InnerConfig {
    /// Checks every key: the tables the selected law reads are present, and every law table
    /// that is given is in range; the first bad key is reported.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if let Some(w) = self.yaw_weight {
            in_range("yaw_weight", w, 0.0, 1.0, true)?;
        }
        self.controller.select(self).map(drop)?;
        self.validate_tables()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    const PD: &str = r#"
        controller = "pd"
        [pd]
        kp_nm_per_rad = [1.6, 1.6, 1.0]
        kd_nm_s_per_rad = [0.11, 0.11, 0.1]
    "#;

    const LQR_FULL: &str = r#"
        controller = "lqr"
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
        // the controller's error names it within [inner]
        let built = crate::InnerController::new(&c, &crate::AttitudeModel::paper(), 0.002);
        assert!(
            built
                .unwrap_err()
                .to_string()
                .contains("key `inner.lqr.r_diag`")
        );
    }

    #[test]
    fn missing_section_names_the_key() {
        let s = PD.replace("controller = \"pd\"", "controller = \"mpc\"");
        let c: InnerConfig = toml::from_str(&s).unwrap();
        assert_eq!(c.validate().unwrap_err().key, "mpc");
    }

    const GEOMETRIC: &str = r#"
        controller = "geometric"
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
        assert!(
            e.under("inner")
                .to_string()
                .contains("key `inner.geometric.kr_nm_per_rad`")
        );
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

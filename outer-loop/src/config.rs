//! Typed configuration of the `[outer]` table of a scenario file, with range checks.
//!
//! Every gain and weight is required (no serde defaults). [`OuterConfig::validate`] names
//! the offending key as a dotted path relative to `[outer]` (e.g. `mpc.q_xy_diag`). The
//! tables of the laws (`[outer.pd]`, `[outer.mpc]`, …) are declared, with their checks, in
//! the file of the law that reads them, and become fields of [`OuterConfig`] through the
//! registry of [`crate::law`].

pub use crate::geometric::GeometricConfig;
pub use crate::law::{LawTable, OuterConfig, OuterVariant};
pub use crate::mpc::{MpcConfig, MpcInputs};
pub use crate::observer::ObserverConfig;
pub use crate::pd::PdConfig;
pub use crate::pso::{PsoConfig, RolloutConfig, RolloutContinuation};

/// A configuration value outside its allowed range (or a missing required table): the rig's
/// one configuration error, its key relative to `[outer]` (e.g. `mpc.q_xy_diag`).
pub use rig::ConfigError;
pub(crate) use rig::check::{all_in_range, in_range};

/// Declares [`OuterConfig`] with the tables the registry of [`crate::law`] names, each an
/// optional field checked by [`LawTable::validate`] whenever it is present.
macro_rules! outer_config {
    ($($table:ident: $ty:ty,)*) => {
        /// The `[outer]` table.
        #[derive(Debug, Clone, PartialEq, serde::Deserialize, schemars::JsonSchema)]
        #[serde(deny_unknown_fields)]
        pub struct OuterConfig {
            /// Which controller runs: one of [`OuterVariant`]'s names (`"pd"`, `"psmc"`, …).
            pub controller: OuterVariant,
            /// Largest tilt of the body z axis from world z, degrees, (0, 80].
            pub tilt_limit_deg: f64,
            /// Largest collective thrust the outer loop commands, as a fraction of what the
            /// rotors give together, (0, 1]: the rest is the attitude loop's torque headroom
            /// (a collective at the rotors' limit leaves them no thrust difference to turn the
            /// vehicle with). Absent: 1, the rotors' whole thrust (as the paper set flies).
            pub thrust_limit_fraction: Option<f64>,
            $(
                #[doc = concat!("`[outer.", stringify!($table), "]`: see [`", stringify!($ty),
                    "`]; required by the controllers whose registration reads it.")]
                pub $table: Option<$ty>,
            )*
        }

        impl OuterConfig {
            /// Checks each law table that is present, in the registry's order.
            pub(crate) fn validate_tables(&self) -> Result<(), ConfigError> {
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
pub(crate) use outer_config;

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
        in_range("tilt_limit_deg", self.tilt_limit_deg, 0.0, 80.0, true)?;
        if let Some(f) = self.thrust_limit_fraction {
            in_range("thrust_limit_fraction", f, 0.0, 1.0, true)?;
        }
        // the tables the chosen controller reads are present, and how they fit together
        self.controller.select(self).map(drop)?;
        self.validate_tables()
    }
}

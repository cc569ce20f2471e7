//! The inner loop's attitude laws: what one implements ([`AttitudeLaw`], [`LawTable`]) and
//! the one list of them (the `registry!` below, which declares [`ControllerKind`], its
//! [`ControllerKind::select`] and the law tables of [`InnerConfig`]), the only place a new law
//! is registered; [`InnerVariant`] names what ran on the wire and in reports.

use nalgebra::{UnitQuaternion, Vector3};
use serde::Deserialize;

use crate::attitude::AxisErrors;
use crate::config::{ConfigError, missing};
#[cfg(test)]
use crate::config::{Relaxation, Scheduling};
use crate::{AttitudeModel, InnerStatus, Result};

/// One step's attitude problem as [`crate::InnerController`] hands it to its law: every value
/// finite. On the guard's safe path (`safe`) the setpoint is level at the measured heading,
/// with no yaw-rate or speed, an unusable attitude is replaced by the identity and unusable
/// rates by zeros.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeProblem {
    /// Measured attitude, body → world.
    pub attitude: UnitQuaternion<f64>,
    /// Commanded attitude as given (laws on SO(3) use it; `errors` uses the heading-weighted
    /// one when `[inner] yaw_weight` is set).
    pub setpoint: UnitQuaternion<f64>,
    /// Measured body rates \[rad/s\].
    pub body_rates_rad_s: Vector3<f64>,
    /// Yaw-rate setpoint \[rad/s\].
    pub yaw_rate_sp_rad_s: f64,
    /// Per-axis angle error (eq. 44's state) and rate error net of the yaw-rate feed-forward.
    pub errors: AxisErrors,
    /// Reference speed \[m/s\] for speed scheduling.
    pub reference_speed_m_s: f64,
    /// The guard's safe path: a law with a fallback uses it.
    pub safe: bool,
}

/// An attitude law behind [`crate::InnerController`]: body torque \[N m\] for one problem and
/// how it was produced (the guard overrides the status on the safe path, and replaces a
/// non-finite torque by zero).
pub trait AttitudeLaw: std::fmt::Debug + Send {
    /// The torque of one step.
    fn torque(&mut self, problem: &AttitudeProblem) -> (Vector3<f64>, InnerStatus);
}

/// How to build a selected law for the vehicle and the design period \[s\].
pub type Build<'a> = Box<dyn FnOnce(&AttitudeModel, f64) -> Result<Box<dyn AttitudeLaw>> + 'a>;

/// A registered law's selection: the table of `cfg` it reads (missing is the error, as
/// [`table`] words it), the variant it reports, and how it is built.
pub type Select =
    for<'a> fn(&'a InnerConfig, ControllerKind) -> std::result::Result<Selected<'a>, ConfigError>;

/// A law's `[inner.<name>]` table, declared in the law's file: [`InnerConfig::validate`]
/// checks it whenever it is present, naming keys `<name>.<key>`.
pub trait LawTable {
    /// Every range of the table.
    fn validate(&self) -> std::result::Result<(), ConfigError>;
}

/// Declares the registry: [`ControllerKind`] (names, docs), its [`ControllerKind::select`],
/// the [`InnerVariant`]s each law reports (names, wire codes) and the law tables of
/// [`InnerConfig`], from one entry per law:
/// `Kind => select_fn, reports { Variant = code, … }, tables { name: Type, … };`.
macro_rules! registry {
    ($(
        $(#[$doc:meta])*
        $kind:ident => $select:path,
            reports { $( $(#[$vdoc:meta])* $reported:ident = $code:literal ),* $(,)? }
            $(, tables { $($table:ident: $ty:ty),* $(,)? })?;
    )*) => {
        /// The inner-loop variant that ran, on the wire (`MotorCommand::controller`) and in
        /// reports: the law, and for the LQR which of the paper's options it uses.
        #[derive(
            Debug,
            Clone,
            Copy,
            PartialEq,
            Eq,
            Hash,
            strum::IntoStaticStr,
            strum::FromRepr,
            strum::VariantArray,
        )]
        #[strum(serialize_all = "snake_case")]
        #[repr(u32)]
        pub enum InnerVariant {
            $($( $(#[$vdoc])* $reported = $code, )*)*
        }

        /// Which attitude law runs (`[inner] controller`).
        #[derive(
            Debug,
            Clone,
            Copy,
            PartialEq,
            Eq,
            Deserialize,
            schemars::JsonSchema,
            strum::IntoStaticStr,
            strum::EnumString,
            strum::VariantArray,
        )]
        #[serde(rename_all = "lowercase")]
        #[strum(serialize_all = "lowercase")]
        pub enum ControllerKind {
            $( $(#[$doc])* $kind, )*
        }

        impl ControllerKind {
            /// The law's selection: the table of `cfg` it reads, the variant it reports, and
            /// how it is built.
            pub fn select(
                self,
                cfg: &InnerConfig,
            ) -> std::result::Result<Selected<'_>, ConfigError> {
                let select: Select = match self {
                    $( Self::$kind => $select, )*
                };
                select(cfg, self)
            }
        }

        crate::config::inner_config! { $($( $($table: $ty,)* )?)* }
    };
}

// The registry: one entry per attitude law. A new one is its own file (the law, its table
// and the table's checks, its `select`) plus its entry here.
registry! {
    /// PD attitude control; needs `[inner.pd]`.
    Pd => crate::pd::select,
        reports {
            /// PD attitude control (the paper's "PD Control" baseline).
            Pd = 0,
        },
        tables { pd: crate::pd::PdConfig };
    /// LQR attitude control; needs `[inner.lqr]`.
    Lqr => crate::lqr::select,
        reports {
            /// Fixed-gain LQR, eq. (42)–(45), (50) with ε = 0.
            Lqr = 1,
            /// LQR with gain scheduling (by reference speed, section 3.3, or state energy,
            /// eq. (51)).
            LqrScheduled = 2,
            /// LQR with control-rate relaxation, eq. (46)–(50).
            LqrRelaxed = 3,
            /// LQR with both scheduling and relaxation (the paper's inner loop).
            LqrFull = 4,
        },
        tables { lqr: crate::lqr::LqrConfig };
    /// Inner MPC; needs `[inner.mpc]`.
    Mpc => crate::mpc::select,
        reports {
            /// Inner MPC (the paper's MPC–MPC baseline).
            Mpc = 5,
        },
        tables { mpc: crate::mpc::MpcConfig };
    /// Geometric SO(3) attitude law (Lee, Leok, McClamroch 2010); needs `[inner.geometric]`.
    Geometric => crate::geometric::select,
        reports {
            /// Geometric SO(3) attitude law (Lee, Leok, McClamroch 2010).
            Geometric = 6,
        },
        tables { geometric: crate::geometric::GeometricConfig };
}

impl ControllerKind {
    /// The name used in config files: "pd", "lqr", "mpc", "geometric".
    pub fn name(self) -> &'static str {
        self.into()
    }
}

/// A law chosen by [`ControllerKind::select`]: what it reports and how to build it.
pub struct Selected<'a> {
    /// The variant the law reports.
    pub variant: InnerVariant,
    /// Its constructor.
    pub build: Build<'a>,
}

impl<'a> Selected<'a> {
    /// A law that reports `variant`, built by `build`.
    pub fn new(
        variant: InnerVariant,
        build: impl FnOnce(&AttitudeModel, f64) -> Result<Box<dyn AttitudeLaw>> + 'a,
    ) -> Self {
        Self {
            variant,
            build: Box::new(build),
        }
    }
}

impl std::fmt::Debug for Selected<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Selected")
            .field("variant", &self.variant)
            .finish_non_exhaustive()
    }
}

/// The `[inner.<name>]` table a law needs, or the error that says it is missing.
pub fn table<'a, T>(
    t: &'a Option<T>,
    name: &str,
    controller: ControllerKind,
) -> std::result::Result<&'a T, ConfigError> {
    t.as_ref()
        .ok_or_else(|| missing(name, &format!("when controller = {:?}", controller.name())))
}

impl InnerVariant {
    /// Short lowercase name for logs and reports ("pd", "lqr_full", …).
    pub fn name(self) -> &'static str {
        self.into()
    }
}

rig::wire_code!(InnerVariant);

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use strum::VariantArray;

    #[test]
    fn variant_codes_round_trip() {
        for (i, v) in InnerVariant::VARIANTS.iter().copied().enumerate() {
            assert_eq!(v.code(), i as u32);
            assert_eq!(InnerVariant::from_code(v.code()), Some(v));
        }
        assert_eq!(InnerVariant::Geometric.code(), 6);
        assert_eq!(InnerVariant::Geometric.name(), "geometric");
        assert_eq!(InnerVariant::LqrScheduled.name(), "lqr_scheduled");
        assert_eq!(InnerVariant::from_code(7), None);
    }

    #[test]
    fn controller_names_are_the_config_spelling() {
        // and the LQR's options, as an experiment pair sets them (`"inner.lqr.scheduling"`)
        #[derive(Deserialize)]
        struct L {
            s: Scheduling,
            r: Relaxation,
        }
        for &s in Scheduling::VARIANTS {
            for &r in Relaxation::VARIANTS {
                let (sn, rn): (&str, &str) = (s.into(), r.into());
                let l: L = toml::from_str(&format!("s = \"{sn}\"\nr = \"{rn}\"")).unwrap();
                assert_eq!((l.s, l.r), (s, r));
            }
        }
        for k in ControllerKind::VARIANTS.iter().copied() {
            #[derive(Deserialize)]
            struct W {
                c: ControllerKind,
            }
            let w: W = toml::from_str(&format!("c = \"{}\"", k.name())).unwrap();
            assert_eq!(w.c, k);
            assert_eq!(k.name().parse::<ControllerKind>().unwrap(), k);
        }
    }
}

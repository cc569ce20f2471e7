//! The outer loop's controllers: what one implements ([`PositionLaw`], [`LawTable`]) and the
//! one list of them (the `registry!` below, which declares [`OuterVariant`], its
//! [`OuterVariant::select`] and the law tables of [`OuterConfig`]), the only place a new
//! controller is registered.

use nalgebra::Vector3;
use serde::Deserialize;

use crate::config::ConfigError;
use crate::kinematics::ThrustLimits;
use crate::mpc::Mpc;
use crate::types::{OuterInput, OuterOutput, StateSensing, VehicleModel};

/// A position controller behind [`crate::OuterController`], which guards its input (every
/// value finite, the reference preview non-empty) and fills in the target's yaw-rate
/// feed-forward.
pub trait PositionLaw: std::fmt::Debug + Send {
    /// Reference samples a step reads: 1 (the current one) unless the law previews.
    fn preview_len(&self) -> usize {
        1
    }

    /// One step on checked input; `dt_s` is the time since the previous step, positive.
    fn step(&mut self, input: &OuterInput, dt_s: f64) -> OuterOutput;

    /// A state received at `time_s` (simulated, s), finite: every one between two steps, the
    /// one the next step is on included (the loop is given states faster than it steps). A
    /// law that filters its input reads them; the others step on their input alone.
    fn observe(&mut self, _position_m: &Vector3<f64>, _velocity_m_s: &Vector3<f64>, _time_s: f64) {}

    /// The MPC the law runs, if any (e.g. to set its iteration budget).
    fn mpc_mut(&mut self) -> Option<&mut Mpc> {
        None
    }

    /// The law's estimate of the external acceleration, m/s², world frame, if it has one.
    fn disturbance_estimate(&self) -> Option<Vector3<f64>> {
        None
    }
}

/// What a law is built for besides its own tables.
#[derive(Debug, Clone, Copy)]
pub struct LawContext<'a> {
    /// The vehicle, with the configured thrust ceiling.
    pub model: &'a VehicleModel,
    /// Thrust and tilt limits every target respects.
    pub limits: ThrustLimits,
    /// Nominal period, s: the spacing of the reference preview.
    pub dt_s: f64,
    /// The noise on the state the law is given (its `[sensing]`; zero: exact state).
    pub noise: StateSensing,
}

/// How to build a selected law, its tables already found.
pub type Build<'a> = Box<dyn FnOnce(&LawContext) -> Box<dyn PositionLaw> + 'a>;

/// A registered law's selection: the tables of `cfg` it reads (a missing one is the error, as
/// [`table`] words it; so is a rule between its tables) and how it is built from them.
pub type Select = for<'a> fn(&'a OuterConfig, OuterVariant) -> Result<Build<'a>, ConfigError>;

/// A law's `[outer.<name>]` table, declared in the law's file: [`OuterConfig::validate`]
/// checks it whenever it is present, naming keys `<name>.<key>`.
pub trait LawTable {
    /// Every range of the table.
    fn validate(&self) -> Result<(), ConfigError>;
}

/// Declares the registry: [`OuterVariant`] (names, wire codes, docs), its
/// [`OuterVariant::select`], and the law tables of [`OuterConfig`], from one line per law:
/// `Variant = code => select_fn, tables { name: Type, … };` (a table is declared once, by the
/// first law that reads it; others read it too).
macro_rules! registry {
    ($(
        $(#[$doc:meta])*
        $variant:ident = $code:literal => $select:path $(, tables { $($table:ident: $ty:ty),* $(,)? })?;
    )*) => {
        /// Which position controller runs (`[outer] controller`), with its stable wire code.
        #[derive(
            Debug,
            Clone,
            Copy,
            PartialEq,
            Eq,
            Deserialize,
            strum::IntoStaticStr,
            strum::EnumString,
            strum::FromRepr,
            strum::VariantArray,
            schemars::JsonSchema,
        )]
        #[serde(rename_all = "lowercase")]
        #[strum(serialize_all = "lowercase")]
        #[repr(u32)]
        pub enum OuterVariant {
            $( $(#[$doc])* $variant = $code, )*
        }

        impl OuterVariant {
            /// The law's selection: the tables of `cfg` it reads and how it is built.
            pub fn select(self, cfg: &OuterConfig) -> Result<Build<'_>, ConfigError> {
                let select: Select = match self {
                    $( Self::$variant => $select, )*
                };
                select(cfg, self)
            }
        }

        crate::config::outer_config! { $($( $($table: $ty,)* )?)* }
    };
}

// The registry: one line per position controller. A new one is its own file (the law, its
// table and the table's checks, its `select`) plus one line here.
registry! {
    /// PD on position/velocity error with acceleration feed-forward (baseline).
    Pd = 0 => crate::pd::select, tables { pd: crate::pd::PdConfig };
    /// MPC only (eq. 23–34, 37–38 with Δu = 0).
    Mpc = 1 => crate::psmc::select, tables {
        mpc: crate::mpc::MpcConfig,
        observer: crate::observer::ObserverConfig,
    };
    /// MPC + PSO compensation (PSMC, Algorithm 2).
    Psmc = 2 => crate::psmc::select, tables { pso: crate::pso::PsoConfig };
    /// Geometric tracking on SE(3), translational part (Lee, Leok, McClamroch 2010).
    Geometric = 3 => crate::geometric::select, tables {
        geometric: crate::geometric::GeometricConfig,
    };
}

impl OuterVariant {
    /// The name used in config files: "pd", "mpc", "psmc", "geometric".
    pub fn name(self) -> &'static str {
        self.into()
    }
}

/// The `[outer.<name>]` table a controller needs, or the error that says it is missing.
pub fn table<'a, T>(
    t: &'a Option<T>,
    name: &str,
    controller: OuterVariant,
) -> Result<&'a T, ConfigError> {
    t.as_ref().ok_or_else(|| {
        ConfigError::new(
            name,
            "missing",
            &format!(
                "a [outer.{name}] table, required for controller = {:?}",
                controller.name()
            ),
        )
    })
}

rig::wire_code!(OuterVariant);

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use strum::VariantArray;

    /// A controller (whatever law it holds) can be moved to another thread, as a process
    /// embedding the library may want.
    #[test]
    fn controllers_are_send() {
        fn send<T: Send>() {}
        send::<crate::OuterController>();
    }

    #[test]
    fn variant_codes_and_names_round_trip() {
        for (i, v) in OuterVariant::VARIANTS.iter().copied().enumerate() {
            assert_eq!(v.code(), i as u32);
            assert_eq!(OuterVariant::from_code(v.code()), Some(v));
            // the config's spelling (serde) and the name (strum) agree
            #[derive(Deserialize)]
            struct W {
                c: OuterVariant,
            }
            let w: W = toml::from_str(&format!("c = \"{}\"", v.name())).unwrap();
            assert_eq!(w.c, v);
            assert_eq!(v.name().parse::<OuterVariant>().unwrap(), v);
        }
        assert_eq!(OuterVariant::from_code(4), None);
        assert_eq!(OuterVariant::Geometric.code(), 3);
        assert_eq!(OuterVariant::Psmc.name(), "psmc");
    }
}

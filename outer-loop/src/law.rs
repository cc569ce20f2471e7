//! The outer loop's controllers: what one implements ([`PositionLaw`]) and the one list of them
//! ([`OuterVariant`] and its [`OuterVariant::select`]), the only place a new controller is
//! registered.

use nalgebra::Vector3;
use serde::Deserialize;

use crate::config::{ConfigError, OuterConfig};
use crate::geometric::GeometricController;
use crate::kinematics::ThrustLimits;
use crate::mpc::Mpc;
use crate::pd::PdController;
use crate::psmc::PsmcController;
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
)]
#[serde(rename_all = "lowercase")]
#[strum(serialize_all = "lowercase")]
#[repr(u32)]
pub enum OuterVariant {
    /// PD on position/velocity error with acceleration feed-forward (baseline).
    Pd = 0,
    /// MPC only (eq. 23–34, 37–38 with Δu = 0).
    Mpc = 1,
    /// MPC + PSO compensation (PSMC, Algorithm 2).
    Psmc = 2,
    /// Geometric tracking on SE(3), translational part (Lee, Leok, McClamroch 2010).
    Geometric = 3,
}

impl OuterVariant {
    /// The registry: the tables of `cfg` each controller reads (a missing one is the error,
    /// named as `validate` names it) and how it is built from them.
    pub fn select<'a>(self, cfg: &'a OuterConfig) -> Result<Build<'a>, ConfigError> {
        let name = self.name();
        Ok(match self {
            Self::Pd => {
                let pd = table(cfg.pd.as_ref(), "pd", name)?;
                Box::new(move |c| Box::new(PdController::new(pd, c.model, c.limits)))
            }
            Self::Mpc | Self::Psmc => {
                let mpc = table(cfg.mpc.as_ref(), "mpc", name)?;
                let pso = match self {
                    Self::Psmc => Some(table(cfg.pso.as_ref(), "pso", name)?),
                    _ => None,
                };
                let observer = cfg.observer.as_ref();
                Box::new(move |c| {
                    let law =
                        PsmcController::new(mpc, pso, observer, c.noise, c.model, c.limits, c.dt_s);
                    Box::new(law)
                })
            }
            Self::Geometric => {
                let g = table(cfg.geometric.as_ref(), "geometric", name)?;
                Box::new(move |c| Box::new(GeometricController::new(g, c.model, c.limits)))
            }
        })
    }

    /// The name used in config files: "pd", "mpc", "psmc", "geometric".
    pub fn name(self) -> &'static str {
        self.into()
    }
}

/// The `[outer.<name>]` table a controller needs, or the error that says it is missing.
fn table<'a, T>(t: Option<&'a T>, name: &str, controller: &str) -> Result<&'a T, ConfigError> {
    t.ok_or_else(|| {
        ConfigError::new(
            name,
            "missing",
            &format!("a [outer.{name}] table, required for controller = {controller:?}"),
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

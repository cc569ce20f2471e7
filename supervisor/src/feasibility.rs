//! What a scenario demands of the vehicle: the tilt and collective thrust that flying the
//! reference exactly, under the modelled disturbance, needs at every instant, against the
//! vehicle's thrust range and the outer loop's tilt limit (`rig check`, and every `rig run`).
//!
//! For a point mass (eq. 17) to follow `p_r(t)` under the wind force `F_w(t)` the rotors
//! must give `F(t) = m (p̈_r + g e3) − F_w(t)`: thrust `|F|` and tilt `acos(F_z / |F|)`.
//! That is the steady demand; the transient from an initial state off the reference and
//! the feedback that corrects errors come on top, which is what the margins are for. With
//! `[drag]` the drag on the reference velocity relative to the air (`[air]`: mean and gusts
//! as given, Dryden turbulence as 3 σ more air-relative speed) is part of `F_w`, taken on a
//! level body.

use crate::run::FullScenario;

/// Tilt margin below which `rig check` warns, degrees.
pub const TILT_MARGIN_DEG: f64 = 10.0;
/// Thrust margin below which `rig check` warns, as a fraction of the largest thrust.
pub const THRUST_MARGIN: f64 = 0.15;

/// The worst instants of a scenario's demand.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Demand {
    /// Largest tilt demanded, degrees, and when, s.
    pub max_tilt_deg: (f64, f64),
    /// Largest thrust demanded, N, and when, s.
    pub max_thrust_n: (f64, f64),
    /// Smallest thrust demanded, N, and when, s.
    pub min_thrust_n: (f64, f64),
    /// The outer loop's tilt limit, degrees.
    pub tilt_limit_deg: f64,
    /// The thrust the outer loop may command, N: the rotors' range under the outer loop's
    /// `thrust_limit_fraction`.
    pub thrust_range_n: (f64, f64),
}

/// The demand of `s` sampled at the outer-loop rate over the whole run.
pub fn demand(s: &FullScenario) -> Demand {
    // the vehicle that flies: `[vehicle]` under `[mismatch]` (its rotors give the outer loop's
    // commands scaled by the thrust-coefficient error)
    let v = plant::scenario::params(s);
    let m = v.mass_kg;
    let g = v.gravity_m_s2;
    let w = &s.wind;
    let dt = 1.0 / f64::from(s.rates.outer_hz);
    let n = (s.run.duration_s / dt).ceil() as usize;
    let mut out = Demand {
        max_tilt_deg: (f64::NEG_INFINITY, 0.0),
        max_thrust_n: (f64::NEG_INFINITY, 0.0),
        min_thrust_n: (f64::INFINITY, 0.0),
        tilt_limit_deg: s.outer.tilt_limit_deg,
        thrust_range_n: (v.min_thrust_n(), s.outer.max_thrust_n(v.max_thrust_n())),
    };
    // the air without its turbulence (mean and gusts, exact), and the turbulence as a
    // worst-case 3 σ added to the air-relative speed; drag taken on a level body
    let drag = plant::scenario::drag(s);
    let (air, gust_3sigma) = match &s.air {
        Some(a) => {
            let sigma = match a.turbulence {
                Some(rig::config::Turbulence::Dryden { intensity_m_s, .. }) => {
                    intensity_m_s.iter().copied().fold(0.0, f64::max)
                }
                None => 0.0,
            };
            let calm = rig::config::AirConfig {
                turbulence: None,
                ..a.clone()
            };
            (plant::air::Air::new(&calm, dt), 3.0 * sigma)
        }
        None => (plant::air::Air::still(), 0.0),
    };
    let level = nalgebra::UnitQuaternion::identity();
    for k in 0..=n {
        let t = (k as f64 * dt).min(s.run.duration_s);
        let r = s.reference.at(t);
        let mut v_rel = nalgebra::Vector3::from(r.velocity_m_s) - air.velocity_m_s(t);
        if gust_3sigma > 0.0 {
            let dir = if v_rel.norm() > 1e-9 {
                v_rel.normalize()
            } else {
                nalgebra::Vector3::x()
            };
            v_rel += dir * gust_3sigma;
        }
        let drag_n = if drag.is_none() {
            nalgebra::Vector3::zeros()
        } else {
            drag.force_n(&level, &v_rel)
        };
        let mut f = [0.0; 3];
        for (a, fa) in f.iter_mut().enumerate() {
            let wind = if w.enabled {
                w.amplitude_n[a]
                    * (std::f64::consts::TAU * w.frequency_hz[a] * t + w.phase_rad[a]).sin()
            } else {
                0.0
            };
            let gravity = if a == 2 { g } else { 0.0 };
            *fa = m * (r.acceleration_m_s2[a] + gravity) - wind - drag_n[a];
        }
        let thrust = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
        let tilt = if thrust > 0.0 {
            (f[2] / thrust).clamp(-1.0, 1.0).acos().to_degrees()
        } else {
            0.0
        };
        if tilt > out.max_tilt_deg.0 {
            out.max_tilt_deg = (tilt, t);
        }
        if thrust > out.max_thrust_n.0 {
            out.max_thrust_n = (thrust, t);
        }
        if thrust < out.min_thrust_n.0 {
            out.min_thrust_n = (thrust, t);
        }
    }
    out
}

impl Demand {
    /// The margins as lines of text, and the warnings: a demand beyond a limit (infeasible)
    /// or within the stated margin of it.
    pub fn report(&self) -> (Vec<String>, Vec<String>) {
        let (tilt, t_tilt) = self.max_tilt_deg;
        let (thrust, t_thrust) = self.max_thrust_n;
        let (low, t_low) = self.min_thrust_n;
        let (min_n, max_n) = self.thrust_range_n;
        let tilt_margin = self.tilt_limit_deg - tilt;
        let thrust_margin = (max_n - thrust) / max_n;
        let lines = vec![
            format!(
                "demand (reference + modelled wind, no transient): tilt up to {tilt:.1} deg at t = {t_tilt:.2} s against the {:.1} deg limit (margin {tilt_margin:.1} deg)",
                self.tilt_limit_deg
            ),
            format!(
                "demand: thrust {low:.2} .. {thrust:.2} N (max at t = {t_thrust:.2} s) against {min_n:.2} .. {max_n:.2} N (margin {:.0} %)",
                100.0 * thrust_margin
            ),
        ];
        let mut warnings = Vec::new();
        if tilt_margin < 0.0 {
            warnings.push(format!(
                "infeasible: the reference needs {tilt:.1} deg of tilt at t = {t_tilt:.2} s, over the {:.1} deg limit",
                self.tilt_limit_deg
            ));
        } else if tilt_margin < TILT_MARGIN_DEG {
            warnings.push(format!(
                "tilt margin {tilt_margin:.1} deg at t = {t_tilt:.2} s is below {TILT_MARGIN_DEG} deg: the transient and feedback will saturate the tilt"
            ));
        }
        if thrust > max_n {
            warnings.push(format!(
                "infeasible: the reference needs {thrust:.2} N of thrust at t = {t_thrust:.2} s, over the {max_n:.2} N the rotors give"
            ));
        } else if thrust_margin < THRUST_MARGIN {
            warnings.push(format!(
                "thrust margin {:.0} % at t = {t_thrust:.2} s is below {:.0} %",
                100.0 * thrust_margin,
                100.0 * THRUST_MARGIN
            ));
        }
        if low < min_n {
            warnings.push(format!(
                "infeasible: the reference needs {low:.2} N of thrust at t = {t_low:.2} s, below the {min_n:.2} N minimum"
            ));
        }
        (lines, warnings)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use std::path::Path;

    fn shipped(name: &str) -> FullScenario {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../configs")
            .join(name);
        crate::run::load_scenario(Some(&path), &[]).unwrap().0
    }

    #[test]
    fn calm_helix_demands_its_centripetal_tilt_only() {
        let d = demand(&shipped("helix-calm.toml"));
        // |a| = r w^2 = 5 (pi/5)^2 = 1.974 m/s^2: tilt atan(1.974 / 9.8) = 11.39 deg, always
        let expect = (5.0 * (std::f64::consts::PI / 5.0).powi(2) / 9.8f64)
            .atan()
            .to_degrees();
        assert!(
            (d.max_tilt_deg.0 - expect).abs() < 1e-9,
            "{:?}",
            d.max_tilt_deg
        );
        assert!((d.max_thrust_n.0 - (9.8f64.powi(2) + 1.974f64.powi(2)).sqrt()).abs() < 1e-2);
        let (_, warnings) = d.report();
        assert!(warnings.is_empty(), "{warnings:?}");
    }

    #[test]
    fn wind_helix_demand_and_a_too_low_tilt_limit_are_reported() {
        let mut s = shipped("helix-wind.toml");
        let d = demand(&s);
        // worst at t = 0: 4 N of y-wind on top of the 1.97 m/s^2 centripetal acceleration, and
        // the 2 N vertical wind lifting: atan(5.97 / 7.8) = 37.4 deg
        assert!(
            (37.0..38.0).contains(&d.max_tilt_deg.0),
            "{:?}",
            d.max_tilt_deg
        );
        s.outer.tilt_limit_deg = 35.0;
        let (_, warnings) = demand(&s).report();
        assert!(
            warnings
                .iter()
                .any(|w| w.starts_with("infeasible") && w.contains("tilt")),
            "{warnings:?}"
        );
        s.outer.tilt_limit_deg = d.max_tilt_deg.0 + 5.0;
        let (_, warnings) = demand(&s).report();
        assert!(
            warnings.iter().any(|w| w.starts_with("tilt margin")),
            "{warnings:?}"
        );
    }
}

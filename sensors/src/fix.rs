//! Position fixes: a motion-capture system or a GNSS receiver, each a profile of the same
//! model — a rate, a latency, white noise and a time-correlated (first-order Gauss–Markov)
//! error on position, optionally velocity and attitude. A fix is stamped with the time it
//! was measured and released `latency` later, as a receiver's message arrives.
//!
//! Profiles (every number overridable in `[sensors.fix]`):
//! - `mocap`: 200 Hz, 4 ms, 0.5 mm white per axis and 1 mrad on attitude, no correlated
//!   error (OptiTrack Prime 13: 240 Hz, 2.8 ms latency, ±0.2 mm 3-D accuracy; Vicon Vero:
//!   up to 330 Hz; both state sub-millimetre residuals).
//! - `gnss`: 5 Hz, 100 ms, a correlated error of 1.0 m horizontal / 1.5 m vertical σ with
//!   a 60 s correlation time plus 0.1 m white, velocity 0.05 m/s (u-blox NEO-M8N datasheet:
//!   2.5 m CEP horizontal, 0.05 m/s velocity, 5–10 Hz navigation rate; PX4's SITL GPS runs
//!   at 5 Hz with a 60 s correlation time).

use std::collections::VecDeque;

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::Truth;
use crate::error::{Result, check};
use crate::noise::{GaussMarkov, Gaussian};

/// The shipped fix profiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum FixProfile {
    /// A motion-capture system.
    Mocap,
    /// A GNSS receiver.
    Gnss,
}

/// `[sensors.fix]`: one position-fix source.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FixConfig {
    /// Fix rate, Hz, (0, 1000].
    pub rate_hz: f64,
    /// Time from measurement to arrival, ms, [0, 1000].
    pub latency_ms: f64,
    /// White position noise σ, m, `[horizontal, vertical]`, each in [0, 100].
    pub white_noise_m: [f64; 2],
    /// Stationary σ of the correlated position error, m, `[horizontal, vertical]`, each in
    /// [0, 100].
    pub correlated_noise_m: [f64; 2],
    /// Correlation time of that error, s, (0, 100000].
    pub correlation_time_s: f64,
    /// White velocity noise σ per axis, m/s, [0, 10]; absent: the fix has no velocity.
    pub velocity_noise_m_s: Option<f64>,
    /// White attitude noise σ per axis, rad, [0, 0.5]; absent: the fix has no attitude.
    pub attitude_noise_rad: Option<f64>,
}

impl FixConfig {
    /// The numbers of a profile (module docs).
    pub fn profile(p: FixProfile) -> Self {
        match p {
            FixProfile::Mocap => Self {
                rate_hz: 200.0,
                latency_ms: 4.0,
                white_noise_m: [5e-4, 5e-4],
                correlated_noise_m: [0.0, 0.0],
                correlation_time_s: 1.0,
                velocity_noise_m_s: None,
                attitude_noise_rad: Some(1e-3),
            },
            FixProfile::Gnss => Self {
                rate_hz: 5.0,
                latency_ms: 100.0,
                white_noise_m: [0.1, 0.1],
                correlated_noise_m: [1.0, 1.5],
                correlation_time_s: 60.0,
                velocity_noise_m_s: Some(0.05),
                attitude_noise_rad: None,
            },
        }
    }

    /// Checks ranges; errors name the key under `prefix` (e.g. `"sensors.fix"`).
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let k = |s: &str| format!("{prefix}.{s}");
        check(&k("rate_hz"), self.rate_hz, 0.0, 1000.0, true)?;
        check(&k("latency_ms"), self.latency_ms, 0.0, 1000.0, false)?;
        for v in self.white_noise_m {
            check(&k("white_noise_m"), v, 0.0, 100.0, false)?;
        }
        for v in self.correlated_noise_m {
            check(&k("correlated_noise_m"), v, 0.0, 100.0, false)?;
        }
        check(
            &k("correlation_time_s"),
            self.correlation_time_s,
            0.0,
            1e5,
            true,
        )?;
        if let Some(v) = self.velocity_noise_m_s {
            check(&k("velocity_noise_m_s"), v, 0.0, 10.0, false)?;
        }
        if let Some(v) = self.attitude_noise_rad {
            check(&k("attitude_noise_rad"), v, 0.0, 0.5, false)?;
        }
        Ok(())
    }

    /// The σ of the whole position error per axis (white and correlated), m: what the fix
    /// reports as its accuracy.
    pub fn position_sigma_m(&self) -> Vector3<f64> {
        let [wh, wv] = self.white_noise_m;
        let [ch, cv] = self.correlated_noise_m;
        let h = wh.hypot(ch);
        Vector3::new(h, h, wv.hypot(cv))
    }
}

/// One fix as it arrives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixSample {
    /// When it was measured, ns.
    pub measured_ns: u64,
    /// When it arrives, ns.
    pub arrival_ns: u64,
    /// Position, world ENU, m.
    pub position_m: Vector3<f64>,
    /// σ of the position per axis, m (the accuracy the source reports).
    pub position_sigma_m: Vector3<f64>,
    /// Velocity and its σ per axis, if the source measures it.
    pub velocity: Option<(Vector3<f64>, f64)>,
    /// Attitude (body FLU → world ENU) and its σ per axis, if the source measures it.
    pub attitude: Option<(UnitQuaternion<f64>, f64)>,
}

/// A position-fix source: its grid, its correlated error and the fixes on their way.
#[derive(Debug, Clone)]
pub struct PositionFix {
    cfg: FixConfig,
    period_ns: u64,
    latency_ns: u64,
    next_ns: Option<u64>,
    last_ns: u64,
    correlated: GaussMarkov,
    rng: Gaussian,
    in_flight: VecDeque<FixSample>,
}

impl PositionFix {
    /// The source of `cfg`, its noise drawn from `seed`.
    pub fn new(cfg: &FixConfig, seed: u64) -> Self {
        let mut rng = Gaussian::new(seed);
        let [ch, cv] = cfg.correlated_noise_m;
        let correlated =
            GaussMarkov::new(Vector3::new(ch, ch, cv), cfg.correlation_time_s, &mut rng);
        Self {
            cfg: *cfg,
            period_ns: (1e9 / cfg.rate_hz).round() as u64,
            latency_ns: (cfg.latency_ms * 1e6).round() as u64,
            next_ns: None,
            last_ns: 0,
            correlated,
            rng,
            in_flight: VecDeque::new(),
        }
    }

    /// The source's configuration.
    pub fn config(&self) -> &FixConfig {
        &self.cfg
    }

    /// Feeds the truth of one instant (call it at every plant step, times increasing) and
    /// returns the oldest fix that has arrived by then, if any: a fix is measured on the
    /// source's grid from the first truth on, and arrives `latency` after.
    pub fn step(&mut self, truth: &Truth) -> Option<FixSample> {
        let now = truth.time_ns;
        let next = *self.next_ns.get_or_insert(now);
        if now >= next {
            let dt_s = now.saturating_sub(self.last_ns) as f64 * 1e-9;
            let corr = self.correlated.step(dt_s, &mut self.rng);
            self.last_ns = now;
            let [wh, wv] = self.cfg.white_noise_m;
            let white = self.rng.vector(Vector3::new(wh, wh, wv));
            let velocity = self
                .cfg
                .velocity_noise_m_s
                .map(|s| (truth.velocity_m_s + self.rng.vector(Vector3::repeat(s)), s));
            let attitude = self.cfg.attitude_noise_rad.map(|s| {
                let err = UnitQuaternion::from_scaled_axis(self.rng.vector(Vector3::repeat(s)));
                (truth.attitude * err, s)
            });
            self.in_flight.push_back(FixSample {
                measured_ns: now,
                arrival_ns: now + self.latency_ns,
                position_m: truth.position_m + corr + white,
                position_sigma_m: self.cfg.position_sigma_m(),
                velocity,
                attitude,
            });
            self.next_ns = Some(next + self.period_ns);
        }
        match self.in_flight.front() {
            Some(f) if f.arrival_ns <= now => self.in_flight.pop_front(),
            _ => None,
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn truth(time_ns: u64) -> Truth {
        Truth {
            time_ns,
            position_m: Vector3::new(1.0, 2.0, 3.0),
            velocity_m_s: Vector3::zeros(),
            accel_m_s2: Vector3::zeros(),
            attitude: UnitQuaternion::identity(),
            body_rates_rad_s: Vector3::zeros(),
        }
    }

    /// GIVEN the gnss profile fed at 1 kHz for 10 s
    /// THEN it gives 5 fixes a second, each released when it arrives, 100 ms after it was
    /// measured, with a velocity and no attitude.
    #[test]
    fn rate_and_latency() {
        let mut fix = PositionFix::new(&FixConfig::profile(FixProfile::Gnss), 3);
        let mut got = Vec::new();
        for k in 0..10_000u64 {
            if let Some(f) = fix.step(&truth(k * 1_000_000)) {
                assert_eq!(f.arrival_ns, k * 1_000_000, "released when it arrives");
                got.push(f);
            }
        }
        // measured at 0, 0.2, …, 9.8 s, the last arriving at 9.9 s
        assert_eq!(got.len(), 50);
        for f in &got {
            assert_eq!(f.arrival_ns - f.measured_ns, 100_000_000);
            assert!(f.velocity.is_some() && f.attitude.is_none());
        }
        assert_eq!(got[1].measured_ns - got[0].measured_ns, 200_000_000);
    }

    /// The mocap profile is sub-millimetre; the gnss error is metre-level and correlated
    /// (successive fixes 200 ms apart differ far less than the error itself).
    #[test]
    fn profiles_have_their_error() {
        let err = |p, seed| {
            let mut fix = PositionFix::new(&FixConfig::profile(p), seed);
            let mut e = Vec::new();
            for k in 0..200_000u64 {
                if let Some(f) = fix.step(&truth(k * 1_000_000)) {
                    e.push(f.position_m - truth(0).position_m);
                }
            }
            e
        };
        let rms = |e: &[Vector3<f64>]| {
            (e.iter().map(|v| v.norm_squared()).sum::<f64>() / e.len() as f64).sqrt()
        };
        let mocap = err(FixProfile::Mocap, 1);
        assert!(rms(&mocap) < 1e-3, "mocap {}", rms(&mocap));
        let gnss: Vec<_> = (0..20).flat_map(|s| err(FixProfile::Gnss, s)).collect();
        let r = rms(&gnss);
        let want = FixConfig::profile(FixProfile::Gnss)
            .position_sigma_m()
            .norm();
        assert!((r / want - 1.0).abs() < 0.15, "gnss {r} against {want}");
        let steps: Vec<_> = gnss.windows(2).map(|w| w[1] - w[0]).collect();
        assert!(
            rms(&steps) < 0.25 * r,
            "correlated: steps {} against {r}",
            rms(&steps)
        );
    }

    #[test]
    fn a_bad_rate_is_named() {
        let bad = FixConfig {
            rate_hz: 0.0,
            ..FixConfig::profile(FixProfile::Mocap)
        };
        assert_eq!(
            bad.validate("sensors.fix").unwrap_err().key,
            "sensors.fix.rate_hz"
        );
        FixConfig::profile(FixProfile::Gnss)
            .validate("sensors.fix")
            .unwrap();
    }
}

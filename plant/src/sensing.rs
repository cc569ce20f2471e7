//! What the loops see (`[sensing]`): the truth of `delay` plant steps ago, with a constant
//! bias and seeded white noise on each kinematic quantity. Pure: the plant stage calls
//! [`Sensing::sense`] once per step with the truth of that step.

use std::collections::VecDeque;

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use rig::config::SensingConfig;
use rig::msg::Sensed;
use sensors::noise::Gaussian;

/// The sensing model of one run.
#[derive(Debug, Clone)]
pub struct Sensing {
    cfg: SensingConfig,
    delay: usize,
    history: VecDeque<Sensed>,
    rng: Gaussian,
}

impl Sensing {
    /// The model of `cfg` for a plant stepping every `plant_period_ns`.
    pub fn new(cfg: &SensingConfig, plant_period_ns: u64) -> Self {
        Self {
            cfg: *cfg,
            delay: cfg.delay_steps(plant_period_ns),
            history: VecDeque::new(),
            rng: Gaussian::new(cfg.seed),
        }
    }

    /// White noise of σ `sigma` on each axis (the sensor library's source, as the
    /// estimator's sensors draw theirs).
    fn noise3(&mut self, sigma: f64) -> Vector3<f64> {
        self.rng.vector(Vector3::repeat(sigma))
    }

    /// What the loops see at this step, given this step's truth: the truth of `delay` steps
    /// ago (the first truth until there is one that old), biased and noisy.
    pub fn sense(&mut self, truth: Sensed) -> Sensed {
        self.history.push_back(truth);
        while self.history.len() > self.delay + 1 {
            self.history.pop_front();
        }
        let t = self.history.front().copied().unwrap_or(truth);
        let c = self.cfg;
        let p = Vector3::from(t.position_m)
            + Vector3::from(c.position_bias_m)
            + self.noise3(c.position_noise_m);
        let v = Vector3::from(t.velocity_m_s)
            + Vector3::from(c.velocity_bias_m_s)
            + self.noise3(c.velocity_noise_m_s);
        let w = Vector3::from(t.body_rates_rad_s)
            + Vector3::from(c.rate_bias_rad_s)
            + self.noise3(c.rate_noise_rad_s);
        let [qw, qx, qy, qz] = t.attitude_wxyz;
        let q = UnitQuaternion::from_quaternion(Quaternion::new(qw, qx, qy, qz));
        let [br, bp, by] = c.attitude_bias_rad;
        let err = UnitQuaternion::from_euler_angles(br, bp, by)
            * UnitQuaternion::from_scaled_axis(self.noise3(c.attitude_noise_rad));
        let qs = q * err;
        Sensed {
            position_m: p.into(),
            velocity_m_s: v.into(),
            attitude_wxyz: [qs.w, qs.i, qs.j, qs.k],
            body_rates_rad_s: w.into(),
            // the noise's σ (the bias is what a sensor does not know of itself)
            position_sigma_m: [c.position_noise_m; 3],
            velocity_sigma_m_s: [c.velocity_noise_m_s; 3],
            attitude_sigma_rad: [c.attitude_noise_rad; 3],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> SensingConfig {
        SensingConfig {
            seed: 3,
            delay_ms: 0.0,
            position_noise_m: 0.0,
            position_bias_m: [0.0; 3],
            velocity_noise_m_s: 0.0,
            velocity_bias_m_s: [0.0; 3],
            attitude_noise_rad: 0.0,
            attitude_bias_rad: [0.0; 3],
            rate_noise_rad_s: 0.0,
            rate_bias_rad_s: [0.0; 3],
        }
    }

    fn truth(k: usize) -> Sensed {
        Sensed {
            position_m: [k as f64, 0.0, 1.0],
            velocity_m_s: [1.0, 0.0, 0.0],
            attitude_wxyz: [1.0, 0.0, 0.0, 0.0],
            body_rates_rad_s: [0.0; 3],
            ..Sensed::default()
        }
    }

    #[test]
    fn a_delay_of_d_steps_shows_the_truth_of_d_steps_ago() {
        let mut s = Sensing::new(
            &SensingConfig {
                delay_ms: 3.0,
                ..cfg()
            },
            1_000_000,
        );
        let seen: Vec<f64> = (0..8).map(|k| s.sense(truth(k)).position_m[0]).collect();
        assert_eq!(seen, [0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0]);
    }

    #[test]
    fn bias_and_noise_have_the_set_mean_and_spread() {
        let mut s = Sensing::new(
            &SensingConfig {
                position_noise_m: 0.05,
                position_bias_m: [0.2, -0.1, 0.0],
                rate_noise_rad_s: 0.01,
                attitude_bias_rad: [0.1, 0.0, 0.0],
                ..cfg()
            },
            1_000_000,
        );
        let n = 20_000;
        let xs: Vec<Sensed> = (0..n).map(|_| s.sense(truth(0))).collect();
        let mean = |f: &dyn Fn(&Sensed) -> f64| xs.iter().map(f).sum::<f64>() / n as f64;
        let mx = mean(&|x| x.position_m[0]);
        let my = mean(&|x| x.position_m[1]);
        assert!(
            (mx - 0.2).abs() < 0.002 && (my + 0.1).abs() < 0.002,
            "{mx} {my}"
        );
        let sd = mean(&|x| (x.position_m[0] - mx).powi(2)).sqrt();
        assert!((sd / 0.05 - 1.0).abs() < 0.03, "σ {sd}");
        let sr = mean(&|x| x.body_rates_rad_s[2].powi(2)).sqrt();
        assert!((sr / 0.01 - 1.0).abs() < 0.03, "rate σ {sr}");
        // the attitude bias is a 0.1 rad roll: 2 atan2(|v|, w) of the quaternion
        let q = xs[0].attitude_wxyz;
        assert!((2.0 * q[1].atan2(q[0]) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn the_same_seed_gives_the_same_noise() {
        let c = SensingConfig {
            position_noise_m: 0.1,
            ..cfg()
        };
        let run = |seed| {
            let mut s = Sensing::new(&SensingConfig { seed, ..c }, 1_000_000);
            (0..100)
                .map(|k| s.sense(truth(k)).position_m)
                .collect::<Vec<_>>()
        };
        assert_eq!(run(1), run(1));
        assert_ne!(run(1), run(2));
    }
}

//! Seeded noise processes the models share: white Gaussian vectors and the first-order
//! Gauss–Markov process of a time-correlated error.

use nalgebra::Vector3;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64;

/// A seeded source of standard normal samples (the same seed, the same samples).
#[derive(Debug, Clone)]
pub struct Gaussian(Pcg64);

impl Gaussian {
    /// The source of `seed`.
    pub fn new(seed: u64) -> Self {
        Self(Pcg64::seed_from_u64(seed))
    }

    /// One standard normal sample.
    pub fn sample(&mut self) -> f64 {
        StandardNormal.sample(&mut self.0)
    }

    /// A vector of independent samples of σ `sigma` per axis (zero costs no draw).
    pub fn vector(&mut self, sigma: Vector3<f64>) -> Vector3<f64> {
        Vector3::from_fn(|i, _| {
            if sigma[i] == 0.0 {
                0.0
            } else {
                sigma[i] * self.sample()
            }
        })
    }
}

/// A first-order Gauss–Markov error per axis, `e⁺ = φ e + σ √(1 − φ²) n` with
/// `φ = exp(−Δt / τ)`: stationary with σ `sigma` at every step size, correlated over `τ`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaussMarkov {
    sigma: Vector3<f64>,
    correlation_time_s: f64,
    value: Vector3<f64>,
}

impl GaussMarkov {
    /// A process of stationary σ `sigma` and correlation time `correlation_time_s` (> 0),
    /// started from its stationary distribution.
    pub fn new(sigma: Vector3<f64>, correlation_time_s: f64, rng: &mut Gaussian) -> Self {
        Self {
            sigma,
            correlation_time_s,
            value: rng.vector(sigma),
        }
    }

    /// The current error.
    pub fn value(&self) -> Vector3<f64> {
        self.value
    }

    /// Advances the process by `dt_s` and returns the new error.
    pub fn step(&mut self, dt_s: f64, rng: &mut Gaussian) -> Vector3<f64> {
        let phi = (-dt_s / self.correlation_time_s).exp();
        let drive = rng.vector(self.sigma * (1.0 - phi * phi).sqrt());
        self.value = phi * self.value + drive;
        self.value
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The process keeps its stationary σ at any step and decorrelates over τ.
    #[test]
    fn gauss_markov_is_stationary_and_correlated_over_its_time() {
        let mut rng = Gaussian::new(11);
        let sigma = Vector3::new(2.0, 2.0, 3.0);
        let tau = 0.5;
        let dt = 0.01;
        let (mut sum2, mut lag, mut n) = (Vector3::zeros(), 0.0, 0.0);
        let mut gm = GaussMarkov::new(sigma, tau, &mut rng);
        let lag_steps = (tau / dt) as usize;
        let mut history = Vec::new();
        for _ in 0..200_000 {
            let e = gm.step(dt, &mut rng);
            sum2 += e.component_mul(&e);
            history.push(e.x);
            if history.len() > lag_steps {
                lag += e.x * history[history.len() - 1 - lag_steps];
                n += 1.0;
            }
        }
        let sd = (sum2 / history.len() as f64).map(f64::sqrt);
        assert!((sd - sigma).norm() < 0.1, "σ {sd:?}");
        // correlation after τ: e⁻¹
        let rho = lag / n / (sigma.x * sigma.x);
        assert!((rho - (-1.0f64).exp()).abs() < 0.05, "ρ(τ) = {rho}");
    }
}

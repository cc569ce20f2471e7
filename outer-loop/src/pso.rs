//! Particle swarm optimiser of Algorithm 1 (eq. 11–16): bounded positions, clamped
//! velocities, linearly decreasing inertia, seeded `Pcg64` so runs are reproducible.
//!
//! Reading of the paper: eq. (13) `v ← ω v + c1 r1 (pbest − x) + c2 r2 (gbest − x)` with
//! r1, r2 ~ U[0, 1] drawn per particle and dimension; eq. (14) clamps each velocity to
//! `±ν_max`, here `ν_max,d = (upper_d − lower_d) / 2`; eq. (15) `x ← x + v`, then the
//! position is clamped to its bounds; eq. (16) `ω_t = ω_max − (ω_max − ω_min)(t − 1)/(T − 1)`
//! for iteration t = 1..T, so the first iteration uses ω_max and the last ω_min.
//! As in Algorithm 1, pbest and gbest are updated right after each particle's evaluation.
//! Initial swarm: particle 0 at the origin clamped into the bounds (the uncompensated
//! input, so the result is never worse than Δu = 0), particle 1 at the warm start if one is
//! given, the rest uniform in the bounds; initial velocities are zero.

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64;

/// Swarm parameters (Algorithm 1 inputs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PsoParams {
    /// Swarm size N (>= 1).
    pub particles: usize,
    /// Iterations T_max (>= 1).
    pub iterations: usize,
    /// ω at the first iteration.
    pub inertia_start: f64,
    /// ω at the last iteration.
    pub inertia_end: f64,
    /// Cognitive factor c1.
    pub c1: f64,
    /// Social factor c2.
    pub c2: f64,
}

/// Result of one optimisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PsoResult<const D: usize> {
    /// Global best position, inside the bounds.
    pub best: [f64; D],
    /// Its fitness.
    pub fitness: f64,
    /// Fitness evaluations made.
    pub evaluations: usize,
}

/// A reusable swarm over `D` decision variables (buffers allocated once).
#[derive(Debug, Clone)]
pub struct Pso<const D: usize> {
    params: PsoParams,
    rng: Pcg64,
    x: Vec<[f64; D]>,
    v: Vec<[f64; D]>,
    pbest: Vec<[f64; D]>,
    pbest_f: Vec<f64>,
}

fn clamp_into<const D: usize>(p: &[f64; D], lo: &[f64; D], hi: &[f64; D]) -> [f64; D] {
    let mut out = *p;
    for d in 0..D {
        let v = if out[d].is_finite() { out[d] } else { 0.0 };
        out[d] = v.max(lo[d]).min(hi[d]);
    }
    out
}

impl<const D: usize> Pso<D> {
    /// A swarm with its own `Pcg64` seeded by `seed` (`SeedableRng::seed_from_u64`).
    pub fn new(params: PsoParams, seed: u64) -> Self {
        let n = params.particles.max(1);
        Self {
            params: PsoParams {
                particles: n,
                iterations: params.iterations.max(1),
                ..params
            },
            rng: Pcg64::seed_from_u64(seed),
            x: vec![[0.0; D]; n],
            v: vec![[0.0; D]; n],
            pbest: vec![[0.0; D]; n],
            pbest_f: vec![f64::INFINITY; n],
        }
    }

    /// The parameters in use.
    pub fn params(&self) -> PsoParams {
        self.params
    }

    /// Inertia weight of iteration `t` (1-based) per eq. (16).
    pub fn inertia(&self, t: usize) -> f64 {
        let p = &self.params;
        if p.iterations <= 1 {
            p.inertia_start
        } else {
            let frac = (t.saturating_sub(1)) as f64 / (p.iterations - 1) as f64;
            p.inertia_start - (p.inertia_start - p.inertia_end) * frac
        }
    }

    /// Minimises `fitness` over the box `[lower, upper]` (requires `lower <= upper`).
    /// Non-finite fitness values count as +∞. The generator state carries over between
    /// calls, so a sequence of calls is reproducible from the seed.
    pub fn optimise<F>(
        &mut self,
        lower: &[f64; D],
        upper: &[f64; D],
        warm_start: Option<&[f64; D]>,
        mut fitness: F,
    ) -> PsoResult<D>
    where
        F: FnMut(&[f64; D]) -> f64,
    {
        let n = self.params.particles;
        let mut eval = |x: &[f64; D], count: &mut usize| {
            *count += 1;
            let f = fitness(x);
            if f.is_finite() { f } else { f64::INFINITY }
        };
        let mut vmax = [0.0; D];
        for d in 0..D {
            vmax[d] = 0.5 * (upper[d] - lower[d]).max(0.0);
        }
        let mut evaluations = 0;
        // --- initialise (Algorithm 1, lines 1–3)
        for i in 0..n {
            let xi = match (i, warm_start) {
                (0, _) => clamp_into(&[0.0; D], lower, upper),
                (1, Some(w)) => clamp_into(w, lower, upper),
                _ => {
                    let mut p = [0.0; D];
                    for d in 0..D {
                        let r: f64 = self.rng.random();
                        p[d] = lower[d] + r * (upper[d] - lower[d]);
                    }
                    clamp_into(&p, lower, upper)
                }
            };
            self.x[i] = xi;
            self.v[i] = [0.0; D];
            self.pbest[i] = xi;
            self.pbest_f[i] = eval(&xi, &mut evaluations);
        }
        let mut g = 0;
        for i in 1..n {
            if self.pbest_f[i] < self.pbest_f[g] {
                g = i;
            }
        }
        let mut gbest = self.pbest[g];
        let mut gbest_f = self.pbest_f[g];
        // --- iterate (Algorithm 1, lines 4–16)
        for t in 1..=self.params.iterations {
            let w = self.inertia(t);
            for i in 0..n {
                for d in 0..D {
                    let r1: f64 = self.rng.random();
                    let r2: f64 = self.rng.random();
                    let xi = self.x[i][d];
                    let vi = w * self.v[i][d]
                        + self.params.c1 * r1 * (self.pbest[i][d] - xi)
                        + self.params.c2 * r2 * (gbest[d] - xi);
                    let vi = vi.clamp(-vmax[d], vmax[d]); // eq. (14)
                    self.v[i][d] = vi;
                    self.x[i][d] = (xi + vi).clamp(lower[d], upper[d]); // eq. (15) + bounds
                }
                let xi = self.x[i];
                let f = eval(&xi, &mut evaluations);
                if f < self.pbest_f[i] {
                    self.pbest[i] = xi;
                    self.pbest_f[i] = f;
                    if f < gbest_f {
                        gbest = xi;
                        gbest_f = f;
                    }
                }
            }
        }
        PsoResult {
            best: gbest,
            fitness: gbest_f,
            evaluations,
        }
    }
}

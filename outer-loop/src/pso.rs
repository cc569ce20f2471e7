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
use serde::Deserialize;

use crate::config::{ConfigError, in_range};
use crate::law::LawTable;

/// `[outer.pso]`: the PSO compensator of Algorithm 1 / eq. (13)–(16), (35)–(38).
#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PsoConfig {
    /// Swarm size N, 1 ..= 1000 (paper: 10).
    pub particles: usize,
    /// Iterations n_max, 1 ..= 1000 (paper: 8).
    pub iterations: usize,
    /// Inertia weight at the first iteration ω_max, [0, 2] (paper: 0.9).
    pub inertia_start: f64,
    /// Inertia weight at the last iteration ω_min, [0, inertia_start] (paper: 0.4).
    pub inertia_end: f64,
    /// Cognitive factor c1, [0, 4] (paper: 0.8).
    pub c1: f64,
    /// Social factor c2, [0, 4] (paper: 0.8).
    pub c2: f64,
    /// λ0 of the compensation weight λ = λ0 (1 + |ė|), >= 0 (paper: 0.7).
    pub lambda0: f64,
    /// Symmetric bound on the compensation |Δu| per input [Δux (-), Δuy (-), ΔU1 (N)];
    /// ux, uy in [0, 1], U1 in [0, 100].
    pub delta_u_bound: [f64; 3],
    /// Seed of the swarm's random generator (Pcg64), any u64.
    pub seed: u64,
    /// `[outer.pso.rollout]`: score each candidate by a rollout of the nonlinear model
    /// (see [`crate::psmc`]). Absent: the one-step fitness, our reading of eq. (35).
    pub rollout: Option<RolloutConfig>,
}

/// `[outer.pso.rollout]`: the rollout fitness of [`crate::psmc::RolloutProblem`].
#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RolloutConfig {
    /// Outer-loop steps simulated per candidate, 1 ..= 50 (at most the MPC's N_p).
    pub steps: usize,
    /// Weight λ of |Δu|² in the rollout fitness, >= 0 (units of the tracking cost).
    pub lambda: f64,
    /// What the simulated vehicle is commanded after the first step (required: it decides
    /// what the swarm optimises).
    pub continuation: RolloutContinuation,
    /// Acceptance margin m, [0, 1): the swarm's best Δu is applied only if its fitness is at
    /// most (1 − m) times the fitness of Δu = 0, i.e. only if the rollout predicts a relative
    /// improvement of at least m; otherwise no correction (see [`crate::psmc`], "Acceptance
    /// margin"). 0: the best Δu is always applied.
    pub min_relative_improvement: f64,
}

/// `[outer.pso.rollout] continuation`: the commands of a rollout's steps after the first,
/// on which the candidate Δu is applied (see [`crate::psmc`], "Rollout fitness").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum RolloutContinuation {
    /// The MPC's plan as solved at this step, open loop: the candidate is scored as if the
    /// MPC never re-planned.
    OpenLoop,
    /// The plan plus the MPC's own unconstrained feedback (`crate::mpc`, "Feedback gain") on
    /// the deviation of the simulated state from the state the MPC predicted: a first-order
    /// stand-in for the MPC re-planning at every step, as it does.
    ClosedLoop,
}

impl PsoConfig {
    /// The swarm's parameters (Algorithm 1) of this table.
    pub fn params(&self) -> PsoParams {
        PsoParams {
            particles: self.particles,
            iterations: self.iterations,
            inertia_start: self.inertia_start,
            inertia_end: self.inertia_end,
            c1: self.c1,
            c2: self.c2,
        }
    }
}

impl LawTable for PsoConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=1000).contains(&self.particles) {
            return Err(ConfigError::new(
                "pso.particles",
                self.particles,
                "1 ..= 1000",
            ));
        }
        if !(1..=1000).contains(&self.iterations) {
            return Err(ConfigError::new(
                "pso.iterations",
                self.iterations,
                "1 ..= 1000",
            ));
        }
        in_range("pso.inertia_start", self.inertia_start, 0.0, 2.0, false)?;
        in_range(
            "pso.inertia_end",
            self.inertia_end,
            0.0,
            self.inertia_start,
            false,
        )?;
        in_range("pso.c1", self.c1, 0.0, 4.0, false)?;
        in_range("pso.c2", self.c2, 0.0, 4.0, false)?;
        in_range("pso.lambda0", self.lambda0, 0.0, 1e6, false)?;
        let b = self.delta_u_bound;
        // Each element on its own: `f64::min` would pass a NaN through (found by the fuzzer).
        if in_range("pso.delta_u_bound", b[0], 0.0, 1.0, false).is_err()
            || in_range("pso.delta_u_bound", b[1], 0.0, 1.0, false).is_err()
            || in_range("pso.delta_u_bound", b[2], 0.0, 100.0, false).is_err()
        {
            return Err(ConfigError::new(
                "pso.delta_u_bound",
                b,
                "[ux in [0, 1], uy in [0, 1], U1 in [0, 100] N]",
            ));
        }
        if let Some(r) = &self.rollout {
            if !(1..=50).contains(&r.steps) {
                return Err(ConfigError::new("pso.rollout.steps", r.steps, "1 ..= 50"));
            }
            in_range("pso.rollout.lambda", r.lambda, 0.0, 1e6, false)?;
            if !(r.min_relative_improvement.is_finite()
                && (0.0..1.0).contains(&r.min_relative_improvement))
            {
                return Err(ConfigError::new(
                    "pso.rollout.min_relative_improvement",
                    r.min_relative_improvement,
                    "[0, 1)",
                ));
            }
        }
        Ok(())
    }
}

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

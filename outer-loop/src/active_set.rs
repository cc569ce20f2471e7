//! A primal-dual active-set Newton method for the MPC's small conic QP, hot-started from the
//! previous step's active set; it returns an optimum only with its KKT certificate.
//!
//! # Problem
//! `minimise ½ xᵀ P x + qᵀ x  subject to  s = h − G x ∈ K`, `K` a product of a nonnegative
//! orthant (one constraint per row, `s_r >= 0`) and second-order cones (one constraint per
//! block, `s_0 >= ‖(s_1, …)‖`), `P` positive definite: Clarabel's standard form, the one
//! [`crate::mpc::QpData`] exports.
//!
//! # Why by hand
//! Clarabel solves this QP from scratch at every call: it is an interior-point method and has
//! no warm start, so a step in a transient costs its 7–11 iterations even when the
//! constraints that bind are those that bound the step before. Active-set methods
//! take that information (qpOASES's hot start is the classic one, for linear constraints);
//! no Rust crate offers one for second-order cones, and for a 30-variable QP with 20 cones the
//! method is short. It does not replace Clarabel: where it does not settle within its
//! budget, the caller solves with Clarabel.
//!
//! # Method
//! Each constraint is written `c_i(x) <= 0`: a row `c = gᵀ x − h`, a cone
//! `c = ‖u(x)‖ − t(x)` with `(t, u) = h − G x` (convex, smooth wherever `u ≠ 0`). For a
//! working set `W`, Newton's method on the equality-constrained problem's KKT system
//! ```text
//!   P x + q + Σ_{i∈W} μ_i ∇c_i(x) = 0,    c_i(x) = 0  (i ∈ W)
//! ```
//! converges quadratically (the cones' curvature `μ_i ∇²c_i` enters its matrix). Then the
//! primal-dual active-set update (Hintermüller, Ito and Kunisch 2003) drops the constraints
//! whose multiplier is negative and adds those the point violates, until neither is left:
//! then `x` with `μ` meets the KKT conditions of the convex problem — stationarity, primal
//! feasibility, `μ >= 0`, complementarity — to the tolerances below, and is its optimum. A
//! cone's multiplier `μ` is its dual `z = μ (1, −u/‖u‖)` in Clarabel's form.
//!
//! Two safeguards: Newton's step is halved until the residual falls (a full step from a point
//! where a cone's curvature was not yet known can leave its surface far behind); and a working
//! set on which Newton fails (constraints that cannot all bind at once, such as a row and a
//! cone whose surfaces do not meet) sends the method back to the set it came from (for the
//! start, the empty set), from where it adds only the most violated constraint, one per round.
//! Newton's iterations over all rounds are budgeted.
//!
//! Failure is an outcome, not an error: a singular Newton matrix, a cone at its apex
//! (`u = 0`, where `c` is not smooth), no convergence or a working set that repeats return
//! `None`, and the caller solves the QP another way.

use nalgebra::{DMatrix, DVector};

use crate::mpc::ConeBlock;

/// Newton iterations per solve, over all its working sets: a hot start settles in 2–10
/// (`rig bench controllers`), and a solve that needs more is left to the caller's solver
/// before it costs what that solver would.
const MAX_NEWTON_TOTAL: u32 = 16;
/// Working-set updates per solve.
const MAX_ROUNDS: usize = 8;
/// The shortest step the line search takes before it gives up.
const MIN_STEP: f64 = 1.0 / 32.0;
/// Relative tolerance of the sign and feasibility conditions (scaled by the data's
/// magnitude).
const TOL: f64 = 1e-9;
/// Relative residual at which Newton's method has converged: far below [`TOL`], a step or two
/// of quadratic convergence more, so the optimum is exact to rounding rather than to `TOL`.
const NEWTON_TOL: f64 = 1e-12;

/// `G` of `s = h − G x` by rows (compressed sparse rows), with `h`.
#[derive(Debug, Clone, Default)]
pub struct Rows {
    start: Vec<usize>,
    col: Vec<usize>,
    val: Vec<f64>,
    h: Vec<f64>,
}

impl Rows {
    /// From triplets sorted by row (`i` non-decreasing), `h.len()` rows.
    pub fn from_sorted_triplets(i: &[usize], j: &[usize], v: &[f64], h: &[f64]) -> Option<Self> {
        let n = h.len();
        if i.len() != j.len() || i.len() != v.len() || i.windows(2).any(|w| w[0] > w[1]) {
            return None;
        }
        let mut start = vec![0; n + 1];
        for &r in i {
            *start.get_mut(r + 1)? += 1;
        }
        for r in 0..n {
            start[r + 1] += start[r];
        }
        Some(Self {
            start,
            col: j.to_vec(),
            val: v.to_vec(),
            h: h.to_vec(),
        })
    }

    fn row(&self, r: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        let (a, b) = (self.start[r], self.start[r + 1]);
        self.col[a..b]
            .iter()
            .copied()
            .zip(self.val[a..b].iter().copied())
    }

    /// `s = h − G x`.
    fn slack(&self, x: &[f64]) -> Vec<f64> {
        (0..self.h.len())
            .map(|r| self.h[r] - self.row(r).map(|(j, v)| v * x[j]).sum::<f64>())
            .collect()
    }
}

/// One constraint `c_i(x) <= 0`: a row of the orthant or a whole cone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Constraint {
    Row(usize),
    Cone { first: usize, dim: usize },
}

/// The QP of the module docs.
#[derive(Debug, Clone, Copy)]
pub struct ConicQp<'a> {
    /// `P`, both triangles.
    pub p: &'a DMatrix<f64>,
    /// `q`.
    pub q: &'a [f64],
    /// `G` and `h`.
    pub rows: &'a Rows,
    /// The cone blocks, in row order.
    pub cones: &'a [ConeBlock],
}

/// An optimum with its certificate.
#[derive(Debug, Clone, PartialEq)]
pub struct ActiveSetSolution {
    /// The minimiser.
    pub x: Vec<f64>,
    /// `½ xᵀ P x + qᵀ x`.
    pub objective: f64,
    /// The constraints that bind, one flag per constraint (rows of the orthant, then cones,
    /// in row order): the next step's starting working set.
    pub active: Vec<bool>,
    /// The multipliers `μ_i >= 0`, one per constraint (zero where it does not bind).
    pub multipliers: Vec<f64>,
    /// Newton iterations over all working sets.
    pub newton_iterations: u32,
}

impl ConicQp<'_> {
    /// The constraints in order: each row of the orthant, then each cone (the order of the
    /// flags and multipliers in [`ActiveSetSolution`]).
    fn constraints(&self) -> Vec<Constraint> {
        let mut out = Vec::new();
        let mut row = 0;
        for cone in self.cones {
            match *cone {
                ConeBlock::Nonnegative { dim } => out.extend((row..row + dim).map(Constraint::Row)),
                ConeBlock::SecondOrder { dim } => out.push(Constraint::Cone { first: row, dim }),
            }
            row += cone.dim();
        }
        out
    }

    /// `½ xᵀ P x + qᵀ x`.
    pub fn objective(&self, x: &[f64]) -> f64 {
        let px = self.p * DVector::from_column_slice(x);
        x.iter()
            .zip(px.iter().zip(self.q))
            .map(|(xi, (pxi, qi))| xi * (0.5 * pxi + qi))
            .sum()
    }

    /// The constraints `x` violates (`c_i(x) > 0`), one flag per constraint. All false: `x`
    /// is feasible.
    pub fn violated(&self, x: &[f64]) -> Vec<bool> {
        let s = self.rows.slack(x);
        self.constraints()
            .into_iter()
            .map(|c| self.value(c, &s).0 > 0.0)
            .collect()
    }

    /// The constraints `x` meets with equality to within `tol` relative to their scale
    /// (`c_i(x) >= −tol · scale`), one flag per constraint: the active set of an optimum
    /// an interior-point solver approached.
    pub fn near_boundary(&self, x: &[f64], tol: f64) -> Vec<bool> {
        let s = self.rows.slack(x);
        self.constraints()
            .into_iter()
            .map(|c| {
                let (value, scale) = self.value(c, &s);
                value >= -tol * scale
            })
            .collect()
    }

    /// The multipliers, one per constraint, of Clarabel's dual `z` for this QP: a row's entry,
    /// a cone's first (`z = μ (1, −u/‖u‖)`). `None` if `z` is not one entry per row.
    pub fn multipliers_from_dual(&self, z: &[f64]) -> Option<Vec<f64>> {
        (z.len() == self.rows.h.len()).then(|| {
            self.constraints()
                .into_iter()
                .map(|c| match c {
                    Constraint::Row(r) => z[r],
                    Constraint::Cone { first, .. } => z[first],
                })
                .collect()
        })
    }

    /// `c_i(x)` from the slack `s`, and the scale its tolerance is relative to.
    fn value(&self, c: Constraint, s: &[f64]) -> (f64, f64) {
        match c {
            Constraint::Row(r) => (-s[r], 1.0 + self.rows.h[r].abs()),
            Constraint::Cone { first, dim } => {
                let norm = norm(&s[first + 1..first + dim]);
                (norm - s[first], 1.0 + s[first].abs())
            }
        }
    }

    /// Solves the QP from the working set `start` (one flag per constraint), the point `x0`
    /// and the multipliers `mu0` (one per constraint; those outside `start` are not read).
    /// `None` where the method does not settle (module docs).
    pub fn solve(&self, start: &[bool], x0: &[f64], mu0: &[f64]) -> Option<ActiveSetSolution> {
        let n = self.q.len();
        let cons = self.constraints();
        if start.len() != cons.len()
            || mu0.len() != cons.len()
            || x0.len() != n
            || self.p.shape() != (n, n)
            || self.rows.h.len() != self.cones.iter().map(ConeBlock::dim).sum::<usize>()
            || self.rows.col.iter().any(|&j| j >= n)
        {
            return None;
        }
        let q_scale = 1.0 + self.q.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
        let mut all_mu = mu0.to_vec();
        let mut working: Vec<usize> = (0..cons.len()).filter(|&i| start[i]).collect();
        let mut x = x0.to_vec();
        // where to go on if Newton fails on `working`: its predecessor (or, for the start,
        // the empty set) with only the most violated of the constraints added, from the
        // predecessor's optimum
        let mut retreat: Option<(Vec<usize>, Vec<f64>)> =
            (!working.is_empty()).then(|| (Vec::new(), x0.to_vec()));
        // after a failure, one violated constraint is added at a time
        let mut cautious = false;
        let mut tried: Vec<Vec<usize>> = Vec::new();
        let mut budget = MAX_NEWTON_TOTAL;
        let mut newton_iterations = 0;
        for _ in 0..MAX_ROUNDS {
            let mut mu: Vec<f64> = working.iter().map(|&i| all_mu[i]).collect();
            match self.newton(&cons, &working, &mut x, &mut mu, q_scale, budget) {
                Ok(its) => {
                    budget -= its;
                    newton_iterations += its;
                }
                Err(its) => {
                    budget -= its;
                    newton_iterations += its;
                    let (w, x_back) = retreat.take()?;
                    cautious = true;
                    for &i in &working {
                        if w.binary_search(&i).is_err() {
                            all_mu[i] = 0.0;
                        }
                    }
                    tried.push(std::mem::replace(&mut working, w));
                    x = x_back;
                    continue;
                }
            }
            // the primal-dual update: keep the members whose multiplier is not negative, add
            // the constraints the point violates
            let s = self.rows.slack(&x);
            let mu_scale = 1.0 + mu.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
            let kept: Vec<usize> = working
                .iter()
                .zip(&mu)
                .filter(|&(_, &m)| m >= -TOL * mu_scale)
                .map(|(&i, _)| i)
                .collect();
            let mut violated: Vec<(usize, f64)> = Vec::new();
            for (i, &c) in cons.iter().enumerate() {
                let (value, scale) = self.value(c, &s);
                if value > TOL * scale && working.binary_search(&i).is_err() {
                    violated.push((i, value / scale));
                }
            }
            for (&i, &m) in working.iter().zip(&mu) {
                all_mu[i] = m.max(0.0);
            }
            if violated.is_empty() && kept.len() == working.len() {
                // KKT to TOL: stationary, feasible, μ >= 0, complementary (c = 0 where μ > 0)
                let mut active = vec![false; cons.len()];
                let mut multipliers = vec![0.0; cons.len()];
                for &i in &working {
                    active[i] = true;
                    multipliers[i] = all_mu[i];
                }
                return Some(ActiveSetSolution {
                    objective: self.objective(&x),
                    x,
                    active,
                    multipliers,
                    newton_iterations,
                });
            }
            let with = |extra: &mut dyn Iterator<Item = usize>| {
                let mut w: Vec<usize> = kept.iter().copied().chain(extra).collect();
                w.sort_unstable();
                w
            };
            let most = violated.iter().max_by(|a, b| a.1.total_cmp(&b.1));
            let one = with(&mut most.map(|&(i, _)| i).into_iter());
            let next = if cautious {
                one
            } else {
                retreat = (violated.len() > 1).then(|| (one, x.clone()));
                with(&mut violated.iter().map(|&(i, _)| i))
            };
            for &(i, _) in &violated {
                all_mu[i] = 0.0;
            }
            if tried.contains(&next) {
                return None; // the working sets cycle
            }
            tried.push(std::mem::replace(&mut working, next));
        }
        None
    }

    /// Newton's method on the KKT system of the working set `w` (module docs), from `x` and
    /// the multipliers `mu` (one per member of `w`), both updated; returns the iterations
    /// taken, or, if it does not converge within `budget`, the iterations it spent. The step
    /// is halved until the residual falls (module docs).
    fn newton(
        &self,
        cons: &[Constraint],
        w: &[usize],
        x: &mut [f64],
        mu: &mut [f64],
        q_scale: f64,
        budget: u32,
    ) -> Result<u32, u32> {
        let n = x.len();
        let mut lin = self.linearise(cons, w, x, mu, q_scale).ok_or(0_u32)?;
        for it in 0..budget {
            if lin.stationarity <= NEWTON_TOL && lin.feasibility <= NEWTON_TOL {
                return Ok(it);
            }
            // [H  Jᵀ; J  0] [dx; μ⁺] = [−(P x + q); −c]
            let step = lin.kkt.lu().solve(&lin.rhs).ok_or(it + 1)?;
            if step.iter().any(|v| !v.is_finite()) {
                return Err(it + 1);
            }
            let merit = lin.stationarity + lin.feasibility;
            let mut alpha = 1.0;
            let (x_old, mu_old) = (x.to_vec(), mu.to_vec());
            lin = loop {
                for j in 0..n {
                    x[j] = x_old[j] + alpha * step[j];
                }
                for (a, m) in mu.iter_mut().enumerate() {
                    *m = mu_old[a] + alpha * (step[n + a] - mu_old[a]);
                }
                if let Some(trial) = self.linearise(cons, w, x, mu, q_scale)
                    && trial.stationarity + trial.feasibility < merit
                {
                    break trial;
                }
                alpha *= 0.5;
                if alpha < MIN_STEP {
                    return Err(it + 1);
                }
            };
        }
        Err(budget)
    }

    /// The KKT system of the working set `w` at `(x, μ)` (module docs) and its residuals,
    /// relative to the data's scale. `None` at a cone's apex (`c` is not smooth there).
    fn linearise(
        &self,
        cons: &[Constraint],
        w: &[usize],
        x: &[f64],
        mu: &[f64],
        q_scale: f64,
    ) -> Option<Linearised> {
        let n = x.len();
        let k = w.len();
        let s = self.rows.slack(x);
        let mut kkt = DMatrix::<f64>::zeros(n + k, n + k);
        let mut rhs = DVector::<f64>::zeros(n + k);
        kkt.view_mut((0, 0), (n, n)).copy_from(self.p);
        let px = self.p * DVector::from_column_slice(x);
        // the rhs over x is −(P x + q); the stationarity residual adds Σ μ ∇c
        let mut stationarity: Vec<f64> = (0..n).map(|j| px[j] + self.q[j]).collect();
        for j in 0..n {
            rhs[j] = -stationarity[j];
        }
        let mut feasibility = 0.0_f64;
        let mut grad = vec![0.0; n];
        for (a, &i) in w.iter().enumerate() {
            grad.fill(0.0);
            let (value, scale) = self.value(cons[i], &s);
            feasibility = feasibility.max(value.abs() / scale);
            match cons[i] {
                Constraint::Row(r) => {
                    for (j, v) in self.rows.row(r) {
                        grad[j] += v;
                    }
                }
                Constraint::Cone { first, dim } => {
                    let u = &s[first + 1..first + dim];
                    let norm = norm(u);
                    // at the apex (or a NaN): c is not smooth there
                    if norm.is_nan() || norm <= 1e-12 * (1.0 + s[first].abs()) {
                        return None;
                    }
                    // ∇c = G_0ᵀ − G_uᵀ û;  ∇²c = G_uᵀ (I − û ûᵀ)/‖u‖ G_u
                    for (j, v) in self.rows.row(first) {
                        grad[j] += v;
                    }
                    for (b, ub) in u.iter().enumerate() {
                        for (j, v) in self.rows.row(first + 1 + b) {
                            grad[j] -= v * ub / norm;
                        }
                    }
                    for (b1, u1) in u.iter().enumerate() {
                        for (b2, u2) in u.iter().enumerate() {
                            let eye = if b1 == b2 { 1.0 } else { 0.0 };
                            let m = (eye - u1 * u2 / (norm * norm)) / norm * mu[a];
                            if m == 0.0 {
                                continue;
                            }
                            for (j1, v1) in self.rows.row(first + 1 + b1) {
                                for (j2, v2) in self.rows.row(first + 1 + b2) {
                                    kkt[(j1, j2)] += m * v1 * v2;
                                }
                            }
                        }
                    }
                }
            }
            for (j, &gj) in grad.iter().enumerate() {
                if gj != 0.0 {
                    kkt[(j, n + a)] = gj;
                    kkt[(n + a, j)] = gj;
                    stationarity[j] += mu[a] * gj;
                }
            }
            rhs[n + a] = -value;
        }
        let stationarity = stationarity.iter().fold(0.0_f64, |m, v| m.max(v.abs())) / q_scale;
        Some(Linearised {
            kkt,
            rhs,
            stationarity,
            feasibility,
        })
    }
}

/// The Newton system of one iterate, with its residuals.
struct Linearised {
    kkt: DMatrix<f64>,
    rhs: DVector<f64>,
    /// `‖P x + q + Σ μ ∇c‖∞` over the cost's scale.
    stationarity: f64,
    /// `max |c_i(x)|` over each constraint's scale.
    feasibility: f64,
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|a| a * a).sum::<f64>().sqrt()
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use clarabel::algebra::CscMatrix;
    use clarabel::solver::{DefaultSolver, IPSolver, SolverStatus, SupportedConeT};

    /// `min ½‖x − a‖²` over `x ∈ ℝ²` subject to `‖x‖ <= 1` (the cone `(1, x)`) and
    /// `x_1 <= bound` (a row).
    fn disc(a: [f64; 2], bound: f64) -> (DMatrix<f64>, Vec<f64>, Rows, Vec<ConeBlock>) {
        let p = DMatrix::identity(2, 2);
        let q = vec![-a[0], -a[1]];
        // s = h − G x: row (bound − x_1), cone (1, x_0, x_1)
        let rows = Rows::from_sorted_triplets(
            &[0, 2, 3],
            &[1, 0, 1],
            &[1.0, -1.0, -1.0],
            &[bound, 1.0, 0.0, 0.0],
        )
        .unwrap();
        let cones = vec![
            ConeBlock::Nonnegative { dim: 1 },
            ConeBlock::SecondOrder { dim: 3 },
        ];
        (p, q, rows, cones)
    }

    #[test]
    fn the_projection_onto_a_disc_is_found_from_any_start() {
        // GIVEN the projection of a = (3, 4) onto the unit disc (x* = a/5, μ = ‖a‖ − 1 = 4),
        // with a row x_1 <= 2 that does not bind
        let (p, q, rows, cones) = disc([3.0, 4.0], 2.0);
        let qp = ConicQp {
            p: &p,
            q: &q,
            rows: &rows,
            cones: &cones,
        };
        // WHEN solved from the empty working set at a, from the constraints a violates, and
        // from both constraints
        for start in [[false, false], [false, true], [true, true]] {
            let sol = qp.solve(&start, &[3.0, 4.0], &[0.0, 0.0]).unwrap();
            // THEN the optimum and its multipliers are exact to rounding, the row dropped
            assert!((sol.x[0] - 0.6).abs() < 1e-12 && (sol.x[1] - 0.8).abs() < 1e-12);
            assert_eq!(sol.active, vec![false, true], "from {start:?}");
            assert!(
                (sol.multipliers[1] - 4.0).abs() < 1e-9,
                "{:?}",
                sol.multipliers
            );
            assert!((sol.objective - (0.5 * 16.0 - 12.5)).abs() < 1e-9);
        }
    }

    #[test]
    fn a_row_and_a_cone_bind_together() {
        // GIVEN a = (1, 3) and the row x_1 <= 0.5: the optimum is on the circle at x_1 = 0.5,
        // x* = (√0.75, 0.5), with μ_cone = 1/√0.75 − 1 and μ_row = 3 − 0.5 (1 + μ_cone)
        let (p, q, rows, cones) = disc([1.0, 3.0], 0.5);
        let qp = ConicQp {
            p: &p,
            q: &q,
            rows: &rows,
            cones: &cones,
        };
        // WHEN solved from the cone alone, at the disc's projection of a
        let norm = 10f64.sqrt();
        let sol = qp
            .solve(&[false, true], &[1.0 / norm, 3.0 / norm], &[0.0, 0.0])
            .unwrap();
        // THEN the row joins the cone, and the multipliers are the analytic ones
        let x0 = 0.75f64.sqrt();
        assert!((sol.x[0] - x0).abs() < 1e-12 && (sol.x[1] - 0.5).abs() < 1e-12);
        assert_eq!(sol.active, vec![true, true]);
        let mu_cone = 1.0 / x0 - 1.0;
        assert!(
            (sol.multipliers[1] - mu_cone).abs() < 1e-9,
            "{:?}",
            sol.multipliers
        );
        assert!((sol.multipliers[0] - (3.0 - 0.5 * (1.0 + mu_cone))).abs() < 1e-9);
    }

    #[test]
    fn a_cone_at_its_apex_or_malformed_data_is_left_to_the_caller() {
        // GIVEN ‖x‖ <= 0 (the optimum x = 0 is the cone's apex, where c is not smooth)
        let p = DMatrix::identity(2, 2);
        let q = vec![-1.0, 1.0];
        let rows =
            Rows::from_sorted_triplets(&[1, 2], &[0, 1], &[-1.0, -1.0], &[0.0, 0.0, 0.0]).unwrap();
        let cones = vec![ConeBlock::SecondOrder { dim: 3 }];
        let qp = ConicQp {
            p: &p,
            q: &q,
            rows: &rows,
            cones: &cones,
        };
        // WHEN solved; and given a start of the wrong length; and unsorted triplets
        // THEN none settles, and none panics
        assert_eq!(qp.solve(&[true], &[1.0, -1.0], &[0.0]), None);
        assert_eq!(qp.solve(&[true, false], &[1.0, -1.0], &[0.0, 0.0]), None);
        assert!(Rows::from_sorted_triplets(&[1, 0], &[0, 0], &[1.0, 1.0], &[0.0, 0.0]).is_none());
        assert!(Rows::from_sorted_triplets(&[3], &[0], &[1.0], &[0.0]).is_none());
        let beyond = Rows::from_sorted_triplets(&[1], &[5], &[-1.0], &[1.0, 0.0, 0.0]).unwrap();
        let qp = ConicQp {
            rows: &beyond,
            ..qp
        };
        assert_eq!(qp.solve(&[false], &[0.0, 0.0], &[0.0]), None);
    }

    /// A random QP with `n` variables, `rows` rows and cones of dimension 3 and 4 over
    /// distinct variables, strictly feasible at `x = 0`, and its optimum by Clarabel at tight
    /// tolerances (`x`, the dual `z`).
    struct Random {
        p: DMatrix<f64>,
        q: Vec<f64>,
        rows: Rows,
        cones: Vec<ConeBlock>,
        x: Vec<f64>,
        z: Vec<f64>,
        status: SolverStatus,
    }

    fn random(seed: u64) -> Random {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let n = 9;
        let m = DMatrix::from_fn(n, n, |_, _| rng.random_range(-1.0..1.0));
        let p = &m * m.transpose() + DMatrix::identity(n, n) * 0.1;
        let q: Vec<f64> = (0..n).map(|_| rng.random_range(-20.0..20.0)).collect();
        let (mut i, mut j, mut v, mut h) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        // two rows x_j <= b
        for (r, col) in [(0usize, 0usize), (1, 4)] {
            i.push(r);
            j.push(col);
            v.push(1.0);
            h.push(rng.random_range(0.2..2.0));
        }
        // a 3-dim cone ‖(x_1, x_2)‖ <= r + x_3 / 2 and a 4-dim cone ‖(x_5, x_6, x_7)‖ <= r
        let mut row = 2;
        let mut cone = |cols: &[usize], t_col: Option<usize>, r: f64| {
            if let Some(c) = t_col {
                i.push(row);
                j.push(c);
                v.push(-0.5);
            }
            h.push(r);
            row += 1;
            for &c in cols {
                i.push(row);
                j.push(c);
                v.push(-1.0);
                h.push(0.0);
                row += 1;
            }
        };
        cone(&[1, 2], Some(3), rng.random_range(0.5..2.0));
        cone(&[5, 6, 7], None, rng.random_range(0.5..2.0));
        let cones = vec![
            ConeBlock::Nonnegative { dim: 2 },
            ConeBlock::SecondOrder { dim: 3 },
            ConeBlock::SecondOrder { dim: 4 },
        ];
        // Clarabel at tight tolerances
        let (mut pi, mut pj, mut pv) = (Vec::new(), Vec::new(), Vec::new());
        for c in 0..n {
            for r in 0..=c {
                pi.push(r);
                pj.push(c);
                pv.push(p[(r, c)]);
            }
        }
        let pm = CscMatrix::new_from_triplets(n, n, pi, pj, pv);
        let am = CscMatrix::new_from_triplets(h.len(), n, i.clone(), j.clone(), v.clone());
        let settings = crate::mpc::tight_clarabel_settings();
        let kc: Vec<SupportedConeT<f64>> = cones.iter().copied().map(Into::into).collect();
        let mut solver = DefaultSolver::new(&pm, &q, &am, &h, &kc, settings).unwrap();
        solver.solve();
        assert!(matches!(
            solver.solution.status,
            SolverStatus::Solved | SolverStatus::AlmostSolved
        ));
        let rows = Rows::from_sorted_triplets(&i, &j, &v, &h).unwrap();
        Random {
            p,
            q,
            rows,
            cones,
            x: solver.solution.x.clone(),
            z: solver.solution.z.clone(),
            status: solver.solution.status,
        }
    }

    /// The KKT residuals of `sol` for `qp`, each relative to its scale: stationarity
    /// `‖P x + q + Gᵀ z‖∞` with Clarabel's dual `z` (a row's `μ`, a cone's `μ (1, −u/‖u‖)`),
    /// feasibility `max(0, −s_r, ‖u‖ − t)`, complementarity `max μ |c|`.
    fn kkt(qp: &ConicQp, sol: &ActiveSetSolution) -> (f64, f64, f64) {
        let s = qp.rows.slack(&sol.x);
        let mut z = vec![0.0; s.len()];
        let (mut feasibility, mut complementarity) = (0.0_f64, 0.0_f64);
        for (c, &mu) in qp.constraints().into_iter().zip(&sol.multipliers) {
            let (value, scale) = qp.value(c, &s);
            feasibility = feasibility.max(value / scale);
            complementarity = complementarity.max(mu * value.abs() / scale);
            match c {
                Constraint::Row(r) => z[r] = mu,
                Constraint::Cone { first, dim } => {
                    let norm = norm(&s[first + 1..first + dim]);
                    z[first] = mu;
                    for k in first + 1..first + dim {
                        z[k] = -mu * s[k] / norm;
                    }
                }
            }
        }
        let px = qp.p * DVector::from_column_slice(&sol.x);
        let mut grad: Vec<f64> = (0..sol.x.len()).map(|j| px[j] + qp.q[j]).collect();
        for (r, zr) in z.iter().enumerate() {
            for (j, v) in qp.rows.row(r) {
                grad[j] += v * zr;
            }
        }
        let scale = 1.0 + qp.q.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
        let stationarity = grad.iter().fold(0.0_f64, |m, v| m.max(v.abs())) / scale;
        (stationarity, feasibility, complementarity)
    }

    #[test]
    fn on_random_qps_every_optimum_it_returns_is_clarabels() {
        // GIVEN 300 random QPs and Clarabel's optima at tight tolerances
        let (mut hot_settled, mut cold_settled) = (0_u64, 0_u64);
        let mut worst_dx = 0.0_f64;
        let cases = 300_u64;
        for seed in 0..cases {
            let r = random(seed);
            let qp = ConicQp {
                p: &r.p,
                q: &r.q,
                rows: &r.rows,
                cones: &r.cones,
            };
            // WHEN solved hot, from Clarabel's binding constraints and duals (a row's z, a
            // cone's z_0) at a point 0.05 off its optimum in every coordinate, and cold, from
            // the constraints the unconstrained minimiser violates
            let binding = qp.near_boundary(&r.x, 1e-7);
            let mu0 = qp.multipliers_from_dual(&r.z).unwrap();
            let near: Vec<f64> =
                r.x.iter()
                    .enumerate()
                    .map(|(k, v)| v + if k % 2 == 0 { 0.05 } else { -0.05 })
                    .collect();
            let free =
                r.p.clone()
                    .cholesky()
                    .unwrap()
                    .solve(&-DVector::from_column_slice(&r.q));
            let hot = qp.solve(&binding, &near, &mu0);
            let cold = qp.solve(&qp.violated(free.as_slice()), free.as_slice(), &[0.0; 4]);
            hot_settled += u64::from(hot.is_some());
            cold_settled += u64::from(cold.is_some());
            // THEN every optimum returned meets the KKT conditions to 1e-10 (computed here
            // from the data, apart from the method's own residuals), its objective is no
            // higher than Clarabel's, and where Clarabel solved it is Clarabel's optimum to
            // Clarabel's accuracy (1e-5: where a constraint binds with a small multiplier an
            // interior point's optimum is off by about the square root of its tolerance)
            for sol in [hot, cold].into_iter().flatten() {
                let dx = sol
                    .x
                    .iter()
                    .zip(&r.x)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                let clarabel = qp.objective(&r.x);
                let (stationarity, feasibility, complementarity) = kkt(&qp, &sol);
                assert!(
                    stationarity <= 1e-10 && feasibility <= 1e-10 && complementarity <= 1e-10,
                    "seed {seed}: KKT residuals {stationarity:.1e} {feasibility:.1e} \
                     {complementarity:.1e}"
                );
                assert!(sol.objective <= clarabel + 1e-12 * clarabel.abs().max(1.0));
                // (where Clarabel stops short of its tolerances, `AlmostSolved`, the lower
                // objective above is the check)
                if r.status == SolverStatus::Solved {
                    worst_dx = worst_dx.max(dx);
                    assert!(dx <= 1e-5, "seed {seed}: x differs by {dx}");
                }
            }
        }
        // AND the hot start settles in most cases (measured 246 of 300, the cold start 195;
        // a step of the MPC starts far nearer its optimum than 0.05 in every coordinate, and
        // where it does not settle the MPC solves with Clarabel)
        println!(
            "settled: hot {hot_settled}, cold {cold_settled} of {cases}; largest distance to \
             Clarabel's optimum {worst_dx:.1e}"
        );
        assert!(
            hot_settled * 3 >= cases * 2,
            "hot start settled {hot_settled} of {cases}"
        );
    }
}

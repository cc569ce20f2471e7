//! Solving a step's QP (module docs, "What a step solves"): the unconstrained optimum where it
//! meets every constraint, else the active-set method hot-started from the previous step's
//! binding constraints, else Clarabel's kept solver, updated in place.

use super::*;

/// Clarabel's solver for the MPC's QP, kept between steps and updated in place
/// (`update_P`, `update_q`, `update_A`, `update_b`: the sparsity and the cones are the same at
/// every step), so that its setup (equilibration, KKT structure, symbolic factorisation) is
/// done once. A clone starts without one and builds its own at its first solve.
#[derive(Default)]
pub(super) struct SolverCache {
    pub(super) solver: Option<DefaultSolver<f64>>,
    /// The model changed at a step the unconstrained optimum settled, so the kept solver's
    /// `P` and `A` are a model behind: the next step that calls it updates them.
    pub(super) model_behind: bool,
}

impl Clone for SolverCache {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl std::fmt::Debug for SolverCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SolverCache")
            .field("built", &self.solver.is_some())
            .field("model_behind", &self.model_behind)
            .finish()
    }
}

/// Clarabel's optimum of one step's QP.
pub(super) struct ClarabelOptimum {
    pub(super) x: Vec<f64>,
    /// The dual: a row's multiplier, a cone's `μ (1, −u/‖u‖)`.
    pub(super) z: Vec<f64>,
    pub(super) iterations: u32,
    pub(super) objective: f64,
}

/// Clarabel's settings at tight tolerances (gap and feasibility 1e-12), for the tests that
/// compare an exact optimum with Clarabel's.
#[cfg(test)]
pub(crate) fn tight_clarabel_settings() -> DefaultSettings<f64> {
    DefaultSettings {
        verbose: false,
        tol_gap_abs: 1e-12,
        tol_gap_rel: 1e-12,
        tol_feas: 1e-12,
        tol_ktratio: 1e-10,
        ..DefaultSettings::default()
    }
}

impl Mpc {
    /// The unconstrained minimiser of the QP (module docs, "What a step solves"), eq. (34).
    /// `P` is block diagonal (one kept Hessian block per axis, the slack diagonal), so the minimiser
    /// is one Cholesky solve per axis with the factor kept beside the block; the speed-limit
    /// slacks, whose linear cost pushes them below zero, are held at their bound `s = 0`
    /// (that row's multiplier is then their linear cost, positive). `None` if a Hessian block
    /// has no factor.
    pub(super) fn unconstrained_minimiser(&self, built: &Built) -> Option<Vec<f64>> {
        let nu = self.nu;
        let mut x = vec![0.0; built.q.len()];
        for (a, slot) in self.condensed.iter().enumerate() {
            let factor = slot.as_ref()?.factor.as_ref()?;
            // P_a = 2 H_a, q_a = 2 f_a: x_a = −H_a⁻¹ f_a
            let f = DVector::from_iterator(nu, (0..nu).map(|k| -0.5 * built.q[a * nu + k]));
            let xa = factor.solve(&f);
            x[a * nu..(a + 1) * nu].copy_from_slice(xa.as_slice());
        }
        x.iter().all(|v| v.is_finite()).then_some(x)
    }

    /// The optimum of `built` without Clarabel (module docs, "What a step solves"): the
    /// unconstrained minimiser where it meets every constraint, else the active-set method
    /// from the previous step's active set (or, with none, from the constraints the
    /// unconstrained minimiser violates). Keeps the active set it finds for the next step.
    /// `None` where neither settles.
    pub(super) fn without_clarabel(&mut self, built: &Built) -> Option<(Vec<f64>, f64, QpPath)> {
        let x = self.unconstrained_minimiser(built)?;
        let (rows, cones) = self.rows_and_cones(built)?;
        let qp = ConicQp {
            p: &built.p,
            q: &built.q,
            rows: &rows,
            cones: &cones,
        };
        let violated = qp.violated(&x);
        if !violated.iter().any(|&v| v) {
            self.active = violated;
            let objective = qp.objective(&x);
            return Some((x, objective, QpPath::Unconstrained));
        }
        // the previous step's active set, multipliers and optimum one move on; at the first
        // constrained step of a transient the constraints the unconstrained minimiser violates
        let shift = self.constraint_shift(built);
        let (start, mu0) = if self.active.len() == violated.len()
            && self.multipliers.len() == violated.len()
            && self.active.iter().any(|&a| a)
        {
            (
                shift.iter().map(|&i| self.active[i]).collect(),
                shift.iter().map(|&i| self.multipliers[i]).collect(),
            )
        } else {
            (violated, vec![0.0; shift.len()])
        };
        let x0 = self.shifted_previous(built).unwrap_or(x);
        let sol = qp.solve(&start, &x0, &mu0)?;
        self.active = sol.active;
        self.multipliers = sol.multipliers;
        Some((sol.x, sol.objective, QpPath::ActiveSet))
    }

    /// `built`'s constraints as the active-set method reads them: `G` by rows with `h`, and
    /// the cones in row order.
    pub(super) fn rows_and_cones(&self, built: &Built) -> Option<(Rows, Vec<ConeBlock>)> {
        let g = &built.g;
        let rows = Rows::from_sorted_triplets(&g.i, &g.j, &g.v, &g.h)?;
        Some((rows, self.cones(built.n_lin)))
    }

    /// The previous step's optimum one move on, in this step's variables: the move planned for
    /// `c + 1` is this step's move `c`, less this step's reference input; the last one-step
    /// move is kept, and so is the last move (held to the horizon's end).
    pub(super) fn shifted_previous(&self, built: &Built) -> Option<Vec<f64>> {
        let (moves, slacks) = self.previous.as_ref()?;
        let nu = self.nu;
        let mut x = vec![0.0; built.q.len()];
        for c in 0..nu {
            let m = moves.get(if c + 2 < nu { c + 1 } else { c })?;
            for a in 0..3 {
                x[a * nu + c] = m[a] - built.u_ref.get(c)?[a];
            }
        }
        x[3 * nu..].copy_from_slice(slacks.get(..built.q.len() - 3 * nu)?);
        Some(x)
    }

    /// For each constraint of `built` (rows of the orthant, then cones), the previous step's
    /// constraint it continues one move on: the bound on move `c + 1` (or prediction step
    /// `i + 1`) is this step's bound on `c` (`i`), the last one held; the slack bounds stay.
    pub(super) fn constraint_shift(&self, built: &Built) -> Vec<usize> {
        let kinds = &built.g.kinds;
        let mut kind_of: Vec<RowKind> = kinds[..built.n_lin].to_vec();
        let mut row = built.n_lin;
        for cone in self.cones(built.n_lin).into_iter().skip(1) {
            kind_of.push(kinds[row]);
            row += cone.dim();
        }
        // the constraints of each kind in order; a kind's group length (moves or steps)
        let mut by_kind: Vec<(RowKind, Vec<usize>)> = Vec::new();
        let mut ordinal = Vec::with_capacity(kind_of.len());
        for (i, &k) in kind_of.iter().enumerate() {
            let slot = match by_kind.iter().position(|(kk, _)| *kk == k) {
                Some(p) => p,
                None => {
                    by_kind.push((k, Vec::new()));
                    by_kind.len() - 1
                }
            };
            ordinal.push((slot, by_kind[slot].1.len()));
            by_kind[slot].1.push(i);
        }
        ordinal
            .iter()
            .enumerate()
            .map(|(i, &(slot, ord))| {
                let (kind, members) = &by_kind[slot];
                // how many of a group move on (the rest stay): all prediction steps but the
                // last; all moves but the last two (the last one held to the horizon's end)
                let (group, moving) = match kind {
                    RowKind::SlackNonnegative => (1, 0),
                    RowKind::SpeedUpper | RowKind::SpeedLower => {
                        (self.np, self.np.saturating_sub(1))
                    }
                    RowKind::ThrustMax
                    | RowKind::ThrustMin
                    | RowKind::TiltCone
                    | RowKind::ThrustCone => (self.nu, self.nu.saturating_sub(2)),
                };
                if ord % group.max(1) < moving {
                    members.get(ord + 1).copied().unwrap_or(i)
                } else {
                    i
                }
            })
            .collect()
    }

    /// The constraints that bind at Clarabel's optimum `x` of `built` (to its tolerance) and
    /// their multipliers from its dual `z` (a row's entry, a cone's first), as the next step's
    /// start.
    pub(super) fn binding(&self, built: &Built, x: &[f64], z: &[f64]) -> (Vec<bool>, Vec<f64>) {
        let Some((rows, cones)) = self.rows_and_cones(built) else {
            return (Vec::new(), Vec::new());
        };
        let qp = ConicQp {
            p: &built.p,
            q: &built.q,
            rows: &rows,
            cones: &cones,
        };
        let active = qp.near_boundary(x, 1e-6);
        let mut multipliers = qp.multipliers_from_dual(z).unwrap_or_default();
        multipliers.resize(active.len(), 0.0);
        for (m, &a) in multipliers.iter_mut().zip(&active) {
            if !a {
                *m = 0.0;
            }
        }
        (active, multipliers)
    }

    /// `P` (upper triangle) and `A` of `built` in Clarabel's compressed-column form.
    pub(super) fn matrices(&self, built: &Built) -> (CscMatrix<f64>, CscMatrix<f64>) {
        let n = built.q.len();
        let g = &built.g;
        let (pi, pj, pv) = self.p_upper_triplets(&built.p);
        let pm = CscMatrix::new_from_triplets(n, n, pi, pj, pv);
        let gm = CscMatrix::new_from_triplets(g.h.len(), n, g.i.clone(), g.j.clone(), g.v.clone());
        (pm, gm)
    }

    /// Clarabel's optimum of `built`: the kept solver with its data overwritten in place, or
    /// a new one (no solver yet, [`QpMethod::Cold`], or an update refused — it cannot be: the
    /// pattern is the same every step). `Err` carries a status other than `Solved` (or a
    /// non-finite optimum) and the iterations it took.
    pub(super) fn clarabel(
        &mut self,
        built: &Built,
    ) -> Result<ClarabelOptimum, (SolverStatus, u32)> {
        let g = &built.g;
        let kept = self.method != QpMethod::Cold;
        // P and A only when the model changed (with specific-thrust inputs: never) or for a
        // new solver
        let model_changed = built.model_changed || self.solver.model_behind;
        let mut matrices =
            (model_changed || !kept || self.solver.solver.is_none()).then(|| self.matrices(built));
        let updated = kept
            && self
                .solver
                .solver
                .as_mut()
                .is_some_and(|s| match &matrices {
                    Some((pm, gm)) => {
                        s.update_P(pm).is_ok()
                            && s.update_q(&built.q).is_ok()
                            && s.update_A(gm).is_ok()
                            && s.update_b(&g.h).is_ok()
                    }
                    None => s.update_q(&built.q).is_ok() && s.update_b(&g.h).is_ok(),
                });
        if !updated {
            let cones: Vec<SupportedConeT<f64>> = self
                .cones(built.n_lin)
                .into_iter()
                .map(Into::into)
                .collect();
            let (pm, gm) = matrices.take().unwrap_or_else(|| self.matrices(built));
            self.solver.solver =
                DefaultSolver::new(&pm, &built.q, &gm, &g.h, &cones, self.settings.clone()).ok();
        }
        self.solver.model_behind = false;
        let Some(solver) = self.solver.solver.as_mut() else {
            return Err((SolverStatus::NumericalError, 0));
        };
        solver.solve();
        let sol = &solver.solution;
        let out = if sol.status != SolverStatus::Solved || sol.x.iter().any(|v| !v.is_finite()) {
            Err((sol.status, sol.iterations))
        } else {
            Ok(ClarabelOptimum {
                x: sol.x.clone(),
                z: sol.z.clone(),
                iterations: sol.iterations,
                objective: sol.obj_val,
            })
        };
        if !kept {
            self.solver.solver = None;
        }
        out
    }

    /// Solves the MPC QP once. Needs `problem.reference.len() >= Np + 1` (the controller
    /// pads a short preview); with fewer samples the status is `Unsolved` and the plan
    /// empty.
    pub fn solve(&mut self, problem: &MpcProblem) -> MpcSolution {
        let (np, nu) = (self.np, self.nu);
        let asked = match self.method {
            QpMethod::Cold => QpPath::Cold,
            QpMethod::ActiveSet | QpMethod::Kept => QpPath::Kept,
        };
        let unsolved = |status, iterations| MpcSolution {
            status,
            iterations,
            path: asked,
            delta_inputs: Vec::new(),
            plan: Vec::new(),
            reference_inputs: Vec::new(),
            predicted_errors: Vec::new(),
            predicted_lag: Vec::new(),
            objective: f64::NAN,
        };
        let mut cache = std::mem::take(&mut self.condensed);
        let built = self.build(problem, &mut cache);
        self.condensed = cache;
        let Some(built) = built else {
            return unsolved(SolverStatus::Unsolved, 0);
        };
        let fast = match self.method {
            QpMethod::ActiveSet => self.without_clarabel(&built),
            QpMethod::Kept | QpMethod::Cold => None,
        };
        let (x, iterations, objective, path) = match fast {
            Some((x, objective, path)) => {
                // the kept solver did not see this step's model
                self.solver.model_behind |= built.model_changed;
                (x, 0, objective, path)
            }
            None => match self.clarabel(&built) {
                Ok(opt) => {
                    (self.active, self.multipliers) = self.binding(&built, &opt.x, &opt.z);
                    (opt.x, opt.iterations, opt.objective, asked)
                }
                Err((status, iterations)) => return unsolved(status, iterations),
            },
        };
        let Built { offsets, u_ref, .. } = built;
        let delta_inputs: Vec<[f64; 3]> =
            (0..nu).map(|c| [x[c], x[nu + c], x[2 * nu + c]]).collect();
        self.previous = Some((
            delta_inputs
                .iter()
                .zip(&u_ref)
                .map(|(d, r)| [r[0] + d[0], r[1] + d[1], r[2] + d[2]])
                .collect(),
            x[3 * nu..].to_vec(),
        ));
        let plan = (0..np)
            .map(|i| {
                let d = delta_inputs[i.min(nu - 1)];
                [u_ref[i][0] + d[0], u_ref[i][1] + d[1], u_ref[i][2] + d[2]]
            })
            .collect();
        let mut predicted_lag = vec![[0.0; 2]; np];
        let predicted_errors = (0..np)
            .map(|i| {
                let mut e = [Vector3::zeros(); 3];
                for (a, (slot, cs)) in self.condensed.iter().zip(&offsets).enumerate() {
                    let Some(cond) = slot else { continue };
                    let ua = nalgebra::DVector::from_iterator(nu, (0..nu).map(|k| x[a * nu + k]));
                    let ei = &cond.m[i] * ua + &cs[i];
                    e[a] = Vector3::new(ei[0], ei[1], ei[2]);
                    if a < 2 && ei.len() > 3 {
                        predicted_lag[i][a] = ei[3];
                    }
                }
                e
            })
            .collect();
        MpcSolution {
            status: SolverStatus::Solved,
            iterations,
            path,
            delta_inputs,
            plan,
            reference_inputs: u_ref,
            predicted_errors,
            predicted_lag,
            objective,
        }
    }
}

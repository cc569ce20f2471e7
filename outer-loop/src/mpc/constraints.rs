//! The QP of one step (module docs, "QP"): the condensed cost, the constraint rows (thrust, speed
//! with its slacks, the tilt and thrust-ceiling cones) and the cones, and their export as
//! [`QpData`] in Clarabel's standard form.

use super::*;

/// The QP of [`Mpc::build`]: dense cost, constraint triplets, and what `solve` needs to
/// turn the optimum back into a plan.
pub(super) struct Built {
    pub(super) p: DMatrix<f64>,
    pub(super) q: Vec<f64>,
    pub(super) g: Triplets,
    pub(super) n_lin: usize,
    /// The affine parts `c_i` of the prediction per axis (`M_i` are in the [`Condensed`]).
    pub(super) offsets: [Vec<DVector<f64>>; 3],
    pub(super) u_ref: Vec<[f64; 3]>,
    /// Whether a [`Condensed`] was rebuilt: only then do `P` and `A` differ from the previous
    /// step's (`q` and `b` change every step).
    pub(super) model_changed: bool,
}

/// Constraint rows `G x + s = h` being assembled, with a kind per row.
#[derive(Default)]
pub(super) struct Triplets {
    pub(super) i: Vec<usize>,
    pub(super) j: Vec<usize>,
    pub(super) v: Vec<f64>,
    pub(super) h: Vec<f64>,
    pub(super) kinds: Vec<RowKind>,
}

impl Triplets {
    pub(super) fn row(&mut self, kind: RowKind, coefs: &[(usize, f64)], rhs: f64) {
        let r = self.h.len();
        for &(j, v) in coefs {
            self.i.push(r);
            self.j.push(j);
            self.v.push(v);
        }
        self.h.push(rhs);
        self.kinds.push(kind);
    }
}

/// What a constraint row of the MPC QP encodes (module docs, "QP").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RowKind {
    /// `U1r_c + ũz_c <= max_thrust_n`.
    ThrustMax,
    /// `U1r_c + ũz_c >= min_thrust_n`.
    ThrustMin,
    /// `v_r,i + ṽ_i <= v_max + s_a`.
    SpeedUpper,
    /// `v_r,i + ṽ_i >= −v_max − s_a`.
    SpeedLower,
    /// `s_a >= 0`.
    SlackNonnegative,
    /// One of the three rows `(sin(tilt_limit), uxr_c + ũx_c, uyr_c + ũy_c)` of a tilt cone
    /// (specific thrust: `(tan(tilt_limit) f_z,c, f_x,c, f_y,c)`).
    TiltCone,
    /// One of the four rows `(T_max / m, f_x,c, f_y,c, f_z,c)` of a thrust-ceiling cone
    /// (specific-thrust inputs only; the floor is a `ThrustMin` row `f_z,c >= T_min / m`).
    ThrustCone,
}

/// A sparse matrix as coordinate triplets (row, column, value), 0-based, no duplicates.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct CooMatrix {
    /// Number of rows.
    pub nrows: usize,
    /// Number of columns.
    pub ncols: usize,
    /// Row index of each entry.
    pub rows: Vec<usize>,
    /// Column index of each entry.
    pub cols: Vec<usize>,
    /// Value of each entry.
    pub vals: Vec<f64>,
}

impl CooMatrix {
    pub(super) fn push(&mut self, i: usize, j: usize, v: f64) {
        self.rows.push(i);
        self.cols.push(j);
        self.vals.push(v);
    }

    /// The dense matrix (entries summed).
    pub fn to_dense(&self) -> DMatrix<f64> {
        let mut m = DMatrix::zeros(self.nrows, self.ncols);
        for ((&i, &j), &v) in self.rows.iter().zip(&self.cols).zip(&self.vals) {
            m[(i, j)] += v;
        }
        m
    }
}

/// One block of the cone `K`, in row order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ConeBlock {
    /// `s_i >= 0` for `dim` rows.
    Nonnegative {
        /// Number of rows.
        dim: usize,
    },
    /// `s_0 >= ‖(s_1, …, s_{dim−1})‖₂` (Clarabel's `SecondOrderConeT`).
    SecondOrder {
        /// Number of rows, including the bound `s_0`.
        dim: usize,
    },
}

impl From<ConeBlock> for SupportedConeT<f64> {
    fn from(c: ConeBlock) -> Self {
        match c {
            ConeBlock::Nonnegative { dim } => Self::NonnegativeConeT(dim),
            ConeBlock::SecondOrder { dim } => Self::SecondOrderConeT(dim),
        }
    }
}

impl ConeBlock {
    /// Its number of rows.
    pub fn dim(&self) -> usize {
        match *self {
            Self::Nonnegative { dim } | Self::SecondOrder { dim } => dim,
        }
    }
}

/// The MPC's conic QP in Clarabel's standard form:
/// `minimise ½ xᵀ P x + qᵀ x  subject to  A x + s = b,  s ∈ K`,
/// `K = ℝ₊^{n_lin} × SOC(3)^{N_u}` (specific thrust: `× SOC(4)^{N_u}`; [`Self::cones`] in
/// row order).
/// `x = [ũx_0..N_u−1, ũy_0..N_u−1, ũz_0..N_u−1, (s_x, s_y, s_z)]` (module docs).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct QpData {
    /// Upper triangle of the symmetric `P` (as given to Clarabel).
    pub p_upper: CooMatrix,
    /// Linear cost `q`.
    pub q: Vec<f64>,
    /// Constraint matrix `A` (Clarabel's `A`; the module docs call it `G`).
    pub a: CooMatrix,
    /// Right-hand side `b` (the module docs' `h`).
    pub b: Vec<f64>,
    /// Cone blocks of `K`, in row order.
    pub cones: Vec<ConeBlock>,
    /// What each row of `A` encodes.
    pub row_kinds: Vec<RowKind>,
    /// Reference inputs [uxr, uyr, U1r] of eq. (21) at i = 0..Np−1 (the absolute input is
    /// `u_c = u_r,c + [x_c, x_{N_u + c}, x_{2 N_u + c}]`).
    pub reference_inputs: Vec<[f64; 3]>,
}

impl Mpc {
    /// Builds the condensed QP of the module docs (cost eq. 30/34 after eliminating the
    /// states, constraint rows in the order listed there). `None` when `problem` is unusable
    /// (preview shorter than N_p + 1, non-positive operating point).
    pub(super) fn build(
        &self,
        problem: &MpcProblem,
        cache: &mut [Option<Condensed>; 3],
    ) -> Option<Built> {
        let np = self.np;
        let reference = problem.reference;
        let lin = problem.lin;
        if reference.len() < np + 1 || !(lin.thrust_n > 0.0 && lin.cos_tilt > 0.0) {
            return None;
        }
        let b = self.input_gains(&lin);
        let d = problem.disturbance_m_s2;
        if !d.iter().all(|x| x.is_finite()) || !problem.tilt_inputs.iter().all(|x| x.is_finite()) {
            return None;
        }
        let u_ref: Vec<[f64; 3]> = reference[..=np]
            .iter()
            .map(|r| self.reference_input(r, &lin, &d))
            .collect();
        // the achieved input now, in this MPC's units (lag model only)
        let achieved_scale = match self.inputs {
            MpcInputs::ThrustDirection => 1.0,
            MpcInputs::SpecificThrust => lin.thrust_n / self.mass_kg,
        };
        let mut model_changed = false;
        for (a, slot) in cache.iter_mut().enumerate() {
            if slot.as_ref().is_none_or(|c| c.b != b[a]) {
                *slot = Some(self.condense(a, b[a]));
                model_changed = true;
            }
        }
        let offsets: [Vec<DVector<f64>>; 3] = std::array::from_fn(|a| {
            let e = &problem.error0[a];
            let e0 = if self.lagged(a) {
                DVector::from_column_slice(&[
                    e[0],
                    e[1],
                    e[2],
                    achieved_scale * problem.tilt_inputs[a] - u_ref[0][a],
                ])
            } else {
                DVector::from_column_slice(e.as_slice())
            };
            self.offsets(e0, b[a], reference, &u_ref, a)
        });
        let mut u_ref = u_ref;
        u_ref.truncate(np);

        let (p, q) = self.cost(cache, &offsets)?;
        let (g, n_lin) = self.constraint_rows(cache, &offsets, reference, &u_ref)?;
        Some(Built {
            p,
            q,
            g,
            n_lin,
            offsets,
            u_ref,
            model_changed,
        })
    }

    /// The QP's cost of module docs eq. (30)/(34): `P = 2 (Σ Mᵀ Q M + R I)` and
    /// `q = 2 Σ Mᵀ Q c` per axis block, with the speed slacks' weights; `None` where an axis
    /// has no condensed model.
    fn cost(
        &self,
        cache: &[Option<Condensed>; 3],
        offsets: &[Vec<DVector<f64>>; 3],
    ) -> Option<(DMatrix<f64>, Vec<f64>)> {
        let nu = self.nu;
        let n = self.num_variables();
        let mut p = DMatrix::<f64>::zeros(n, n);
        let mut q = vec![0.0; n];
        for (a, (slot, cs)) in cache.iter().zip(offsets).enumerate() {
            let cond = slot.as_ref()?;
            // Σ_i M_iᵀ Q c_i row by row, as the Hessian block (Q diagonal, lag unweighted)
            let off = a * nu;
            let mut f = vec![0.0; nu];
            for (mi, ci) in cond.m.iter().zip(cs) {
                for (r, &w) in self.q[a].iter().enumerate() {
                    if w == 0.0 {
                        continue;
                    }
                    for (j, fj) in f.iter_mut().enumerate() {
                        *fj += w * mi[(r, j)] * ci[r];
                    }
                }
            }
            for j in 0..nu {
                for k in 0..nu {
                    p[(off + j, off + k)] = 2.0 * cond.hessian[(j, k)];
                }
                q[off + j] = 2.0 * f[j];
            }
        }
        if self.max_speed_m_s.is_some() {
            for a in 0..3 {
                p[(3 * nu + a, 3 * nu + a)] = 2.0 * SPEED_SLACK_QUADRATIC;
                q[3 * nu + a] = SPEED_SLACK_LINEAR;
            }
        }
        Some((p, q))
    }

    /// The constraint rows `G x + s = h`, `s` in the cones, as triplets in the module docs'
    /// order (thrust, speed with its slacks, tilt cones, thrust-ceiling cones), and the number
    /// of linear rows before the cones; `None` where an axis has no condensed model.
    fn constraint_rows(
        &self,
        cache: &[Option<Condensed>; 3],
        offsets: &[Vec<DVector<f64>>; 3],
        reference: &[ReferenceSample],
        u_ref: &[[f64; 3]],
    ) -> Option<(Triplets, usize)> {
        let nu = self.nu;
        let mut g = Triplets::default();
        let m = self.mass_kg;
        for (c, ur) in u_ref.iter().enumerate().take(nu) {
            let jz = 2 * nu + c;
            match self.inputs {
                MpcInputs::ThrustDirection => {
                    g.row(RowKind::ThrustMax, &[(jz, 1.0)], self.max_thrust_n - ur[2]);
                    g.row(RowKind::ThrustMin, &[(jz, -1.0)], ur[2] - self.min_thrust_n);
                }
                MpcInputs::SpecificThrust => {
                    g.row(
                        RowKind::ThrustMin,
                        &[(jz, -1.0)],
                        ur[2] - self.min_thrust_n / m,
                    );
                }
            }
        }
        if let Some(vmax) = self.max_speed_m_s {
            let mut coefs = Vec::with_capacity(nu + 1);
            for (a, (slot, cs)) in cache.iter().zip(offsets).enumerate() {
                let cond = slot.as_ref()?;
                let js = 3 * nu + a;
                for (i, (mi, ci)) in cond.m.iter().zip(cs).enumerate() {
                    let vr = reference[i + 1].velocity_m_s[a];
                    coefs.clear();
                    coefs.extend((0..nu).map(|k| (a * nu + k, mi[(1, k)])));
                    coefs.push((js, -1.0));
                    g.row(RowKind::SpeedUpper, &coefs, vmax - vr - ci[1]);
                    for cf in coefs.iter_mut().take(nu) {
                        cf.1 = -cf.1;
                    }
                    g.row(RowKind::SpeedLower, &coefs, vmax + vr + ci[1]);
                }
                g.row(RowKind::SlackNonnegative, &[(js, -1.0)], 0.0);
            }
        }
        let n_lin = g.h.len();
        // tilt: (sin(limit), uxr + ũx, uyr + ũy) in the second-order cone, one per c;
        // specific thrust: (tan(limit) f_z, f_x, f_y), then the ceiling (T_max/m, f)
        for (c, ur) in u_ref.iter().enumerate().take(nu) {
            match self.inputs {
                MpcInputs::ThrustDirection => {
                    g.row(RowKind::TiltCone, &[], self.tilt_limit_rad.sin());
                }
                MpcInputs::SpecificThrust => {
                    let t = self.tilt_limit_rad.tan();
                    g.row(RowKind::TiltCone, &[(2 * nu + c, -t)], t * ur[2]);
                }
            }
            g.row(RowKind::TiltCone, &[(c, -1.0)], ur[0]);
            g.row(RowKind::TiltCone, &[(nu + c, -1.0)], ur[1]);
        }
        if self.inputs == MpcInputs::SpecificThrust {
            for (c, ur) in u_ref.iter().enumerate().take(nu) {
                g.row(RowKind::ThrustCone, &[], self.max_thrust_n / m);
                for (a, &ura) in ur.iter().enumerate() {
                    g.row(RowKind::ThrustCone, &[(a * nu + c, -1.0)], ura);
                }
            }
        }
        Some((g, n_lin))
    }

    /// The upper triangle of `p` on the QP's fixed sparsity pattern (the axis blocks and the
    /// slack diagonal, zeros included: the pattern a kept solver's `update_P` needs).
    pub(super) fn p_upper_triplets(&self, p: &DMatrix<f64>) -> (Vec<usize>, Vec<usize>, Vec<f64>) {
        let nu = self.nu;
        let (mut pi, mut pj, mut pv) = (Vec::new(), Vec::new(), Vec::new());
        for a in 0..3 {
            for k in 0..nu {
                for j in 0..=k {
                    pi.push(a * nu + j);
                    pj.push(a * nu + k);
                    pv.push(p[(a * nu + j, a * nu + k)]);
                }
            }
        }
        for j in 3 * nu..p.ncols() {
            pi.push(j);
            pj.push(j);
            pv.push(p[(j, j)]);
        }
        (pi, pj, pv)
    }

    /// The cone blocks of the QP, in row order, after `n_lin` linear rows.
    pub(super) fn cones(&self, n_lin: usize) -> Vec<ConeBlock> {
        let mut cones = vec![ConeBlock::Nonnegative { dim: n_lin }];
        cones.extend((0..self.nu).map(|_| ConeBlock::SecondOrder { dim: 3 }));
        if self.inputs == MpcInputs::SpecificThrust {
            cones.extend((0..self.nu).map(|_| ConeBlock::SecondOrder { dim: 4 }));
        }
        cones
    }

    /// The conic QP that [`Mpc::solve`] hands to Clarabel for `problem`, in Clarabel's
    /// standard form `min ½ xᵀ P x + qᵀ x  s.t.  A x + s = b,  s ∈ K` (see [`QpData`]).
    /// Exported so that an independent solver can check the solve and the cone encoding
    /// (`outer-loop/tests/reference/mpc_reference.py`). `None` when `problem` is unusable
    /// (the same condition under which `solve` returns `Unsolved`).
    pub fn qp_data(&self, problem: &MpcProblem) -> Option<QpData> {
        let mut cache = self.condensed.clone();
        let built = self.build(problem, &mut cache)?;
        let n = built.q.len();
        let (rows, cols, vals) = self.p_upper_triplets(&built.p);
        let p_upper = CooMatrix {
            nrows: n,
            ncols: n,
            rows,
            cols,
            vals,
        };
        let mut a = CooMatrix {
            nrows: built.g.h.len(),
            ncols: n,
            ..CooMatrix::default()
        };
        for ((&i, &j), &v) in built.g.i.iter().zip(&built.g.j).zip(&built.g.v) {
            a.push(i, j, v);
        }
        let cones = self.cones(built.n_lin);
        Some(QpData {
            p_upper,
            q: built.q,
            a,
            b: built.g.h,
            cones,
            row_kinds: built.g.kinds,
            reference_inputs: built.u_ref,
        })
    }
}

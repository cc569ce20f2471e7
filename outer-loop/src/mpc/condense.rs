//! Condensing (module docs, "QP"): each axis's error model, its prediction `e_i = M_i U + c_i`
//! with the states eliminated, the Hessian block and its factor kept from step to step, the
//! offsets the reference and the estimated force add, and the first-move feedback gain.

use super::*;

/// What the condensed prediction `e_i = M_i U + c_i` (i = 1..Np, over the axis's error state
/// of 3 entries, or 4 with the inner-loop lag) of one axis keeps from step to step: `M_i` and
/// the Hessian block `Σ M_iᵀ Q M_i + R I` depend only on the axis's model, i.e. its input gain
/// `b`. With specific-thrust inputs `b = 1` at every step and they are built once; with the
/// paper's inputs `b` follows the thrust and they are rebuilt when it changes.
#[derive(Debug, Clone)]
pub(super) struct Condensed {
    pub(super) b: f64,
    pub(super) m: Vec<DMatrix<f64>>,
    pub(super) hessian: DMatrix<f64>,
    /// The Hessian block's Cholesky factor (`None` if it is not positive definite): the
    /// unconstrained optimum `−H⁻¹ f` of `Mpc::unconstrained_minimiser`.
    pub(super) factor: Option<Cholesky<f64, Dyn>>,
    /// The unconstrained first-move feedback gain `K` (module docs, "Feedback gain"), one
    /// entry per error state; `None` if the Hessian block is not positive definite.
    pub(super) gain: Option<DVector<f64>>,
}

/// One axis's discrete error model `e⁺ = A e + B ũ + r_i` (module docs).
pub(super) struct AxisModel {
    pub(super) a: DMatrix<f64>,
    pub(super) b: DVector<f64>,
}

impl Mpc {
    /// Whether axis `a` carries the inner-loop lag state.
    pub(super) fn lagged(&self, a: usize) -> bool {
        a < 2 && self.attitude_tau_s.is_some()
    }

    /// The discrete error model of axis `a` with input gain `b` (module docs).
    pub(super) fn axis_model(&self, a: usize, b: f64) -> AxisModel {
        let h = self.dt_s;
        match self.attitude_tau_s {
            Some(tau) if a < 2 => {
                let eps = (-h / tau).exp();
                let one = 1.0 - eps;
                let am = DMatrix::from_row_slice(
                    4,
                    4,
                    &[
                        1.0,
                        h,
                        0.0,
                        b * (tau * h - tau * tau * one),
                        0.0,
                        1.0,
                        0.0,
                        b * tau * one,
                        h,
                        0.0,
                        1.0,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        eps,
                    ],
                );
                let bm = DVector::from_column_slice(&[
                    b * (0.5 * h * h - tau * h + tau * tau * one),
                    b * (h - tau * one),
                    0.0,
                    one,
                ]);
                AxisModel { a: am, b: bm }
            }
            _ => {
                let a3 = self.a_matrix();
                AxisModel {
                    a: DMatrix::from_fn(3, 3, |i, j| a3[(i, j)]),
                    b: DVector::from_column_slice(&[0.0, h * b, 0.0]),
                }
            }
        }
    }

    /// Residual `r_i` of axis `a` between preview samples `i` → `i + 1` (module docs);
    /// `ur` are the reference inputs of the two samples on this axis.
    pub(super) fn residual(
        &self,
        r0: &ReferenceSample,
        r1: &ReferenceSample,
        a: usize,
        ur: [f64; 2],
    ) -> DVector<f64> {
        if self.lagged(a) {
            let h = self.dt_s;
            let dp = r1.position_m[a]
                - r0.position_m[a]
                - h * r0.velocity_m_s[a]
                - 0.5 * h * h * r0.acceleration_m_s2[a];
            let dv = r1.velocity_m_s[a] - r0.velocity_m_s[a] - h * r0.acceleration_m_s2[a];
            DVector::from_column_slice(&[-dp, -dv, 0.0, -(ur[1] - ur[0])])
        } else {
            let d = self.reference_residual(r0, r1, a);
            DVector::from_column_slice(d.as_slice())
        }
    }

    /// Affine term `d_i = −δ_i` for axis `a` between preview samples `r0` → `r1`.
    pub fn reference_residual(
        &self,
        r0: &ReferenceSample,
        r1: &ReferenceSample,
        a: usize,
    ) -> Vector3<f64> {
        let dt = self.dt_s;
        let dp = r1.position_m[a] - r0.position_m[a] - dt * r0.velocity_m_s[a];
        let dv = r1.velocity_m_s[a] - r0.velocity_m_s[a] - dt * r0.acceleration_m_s2[a];
        Vector3::new(-dp, -dv, 0.0)
    }

    /// The prediction matrices `M_i` and the Hessian block of axis `a` with input gain `b`.
    pub(super) fn condense(&self, a: usize, b: f64) -> Condensed {
        let (np, nu) = (self.np, self.nu);
        let model = self.axis_model(a, b);
        let n = model.b.len();
        let mut m = DMatrix::<f64>::zeros(n, nu);
        let mut next = m.clone();
        let mut ms = Vec::with_capacity(np);
        // Σ_i M_iᵀ Q M_i row by row (Q is diagonal and weights only the first three states;
        // the lag state is unweighted): written out instead of as matrix products, which
        // allocate per sample.
        let mut hessian = DMatrix::<f64>::zeros(nu, nu);
        // Σ_i M_iᵀ Q Φ_i with Φ_i = A^i: how the optimum moves with the initial error
        let mut phi = DMatrix::<f64>::identity(n, n);
        let mut phi_next = phi.clone();
        let mut sens = DMatrix::<f64>::zeros(nu, n);
        for i in 0..np {
            model.a.mul_to(&m, &mut next);
            let mut col = next.column_mut(i.min(nu - 1));
            col += &model.b;
            std::mem::swap(&mut m, &mut next);
            model.a.mul_to(&phi, &mut phi_next);
            std::mem::swap(&mut phi, &mut phi_next);
            for (r, &w) in self.q[a].iter().enumerate() {
                if w == 0.0 {
                    continue;
                }
                for j in 0..nu {
                    let wm = w * m[(r, j)];
                    for k in j..nu {
                        hessian[(j, k)] += wm * m[(r, k)];
                    }
                    for s in 0..n {
                        sens[(j, s)] += wm * phi[(r, s)];
                    }
                }
            }
            ms.push(m.clone());
        }
        for j in 0..nu {
            hessian[(j, j)] += self.r[a];
            for k in j + 1..nu {
                hessian[(k, j)] = hessian[(j, k)];
            }
        }
        // K = first row of H⁻¹ Σ M_iᵀ Q Φ_i (module docs, "Feedback gain")
        let factor = hessian.clone().cholesky();
        let gain = factor.as_ref().map(|ch| {
            let x = ch.solve(&sens);
            DVector::from_iterator(n, (0..n).map(|s| x[(0, s)]))
        });
        Condensed {
            b,
            m: ms,
            hessian,
            factor,
            gain,
        }
    }

    /// The unconstrained first-move feedback gains `K_a` of the x, y and z error states at
    /// the operating point `lin` (module docs, "Feedback gain"): without active constraints
    /// the first planned move is `ũ_0 = −K_a e_0 + (terms of the reference and the
    /// disturbance)`. Each row is `[p̃, ṽ, ∫p̃ dt, ũ_act]`, the last entry 0 on an axis
    /// without the inner-loop lag state. `None` if `lin` is unusable or a Hessian block is
    /// not positive definite (it is whenever the input weights are positive, as `validate`
    /// requires).
    pub fn feedback_gains(&mut self, lin: &Linearisation) -> Option<[[f64; 4]; 3]> {
        if !(lin.thrust_n > 0.0 && lin.cos_tilt > 0.0) {
            return None;
        }
        let b = self.input_gains(lin);
        let mut out = [[0.0; 4]; 3];
        for (a, row) in out.iter_mut().enumerate() {
            if self.condensed[a].as_ref().is_none_or(|c| c.b != b[a]) {
                self.condensed[a] = Some(self.condense(a, b[a]));
            }
            let gain = self.condensed[a].as_ref()?.gain.as_ref()?;
            for (o, g) in row.iter_mut().zip(gain.iter()) {
                *o = *g;
            }
        }
        Some(out)
    }

    /// The affine parts `c_i`, i = 1..Np, of axis `a`'s prediction from its initial error
    /// `e0` (3 or 4 entries).
    pub(super) fn offsets(
        &self,
        e0: DVector<f64>,
        b: f64,
        reference: &[ReferenceSample],
        u_ref: &[[f64; 3]],
        a: usize,
    ) -> Vec<DVector<f64>> {
        let model = self.axis_model(a, b);
        let mut c = e0;
        let mut c_next = c.clone();
        let mut out = Vec::with_capacity(self.np);
        for i in 0..self.np {
            let ur = [u_ref[i][a], u_ref[(i + 1).min(u_ref.len() - 1)][a]];
            model.a.mul_to(&c, &mut c_next);
            c_next += self.residual(&reference[i], &reference[i + 1], a, ur);
            std::mem::swap(&mut c, &mut c_next);
            out.push(c.clone());
        }
        out
    }
}

//! Algebraic Riccati equations (continuous and discrete) with an optional cross term.
//!
//! nalgebra has no Riccati solver (and the `lqr` crate's continuous gains are wrong), so this
//! module provides both, for small dense problems (design time only, never in `step`).
//!
//! Cost `∫ or Σ (x'Qx + u'Ru + 2x'Nu)`. Both solvers first remove the cross term,
//! `Ā = A − B R⁻¹ N'`, `Q̄ = Q − N R⁻¹ N'`, `G = B R⁻¹ B'`, which is exact.
//!
//! * [`solve_care`]: `A'P + PA − (PB + N) R⁻¹ (B'P + N') + Q = 0` — eq. (49) of the paper is
//!   this with `Q → Q + εA'A`, `R → R + εB'B` and `N = 0` (or `N = εA'B`, eq. 48). Solved by
//!   the matrix sign function of the Hamiltonian (determinant scaling), then refined by
//!   Newton–Kleinman steps (each a Lyapunov solve), which start from the sign-function
//!   solution's gain, stabilising by construction.
//! * [`solve_dare`]: `P = A'PA − (A'PB + N)(R + B'PB)⁻¹(B'PA + N') + Q`. Solved by the
//!   structure-preserving doubling algorithm (SDA, Chu–Fan–Lin 2005).
//!
//! Both check the final relative residual against [`RiccatiOptions::residual_tol`] and that the
//! closed loop `A − BK` is stable; anything else is an [`Error::Riccati`], never a panic.

use nalgebra::DMatrix;

use crate::{Error, Result};

/// Stopping rules.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RiccatiOptions {
    /// Iteration cap of the main iteration (sign function or doubling).
    pub max_iter: usize,
    /// Relative step size at which the main iteration stops.
    pub step_tol: f64,
    /// Largest accepted relative residual of the Riccati equation.
    pub residual_tol: f64,
}

impl Default for RiccatiOptions {
    fn default() -> Self {
        Self {
            max_iter: 200,
            step_tol: 1e-14,
            residual_tol: 1e-10,
        }
    }
}

/// A stabilising solution and its gain.
#[derive(Debug, Clone, PartialEq)]
pub struct RiccatiSolution {
    /// The symmetric stabilising solution `P`.
    pub p: DMatrix<f64>,
    /// The optimal gain `K` of `u = −K x`: `R⁻¹(B'P + N')` (continuous) or
    /// `(R + B'PB)⁻¹(B'PA + N')` (discrete).
    pub k: DMatrix<f64>,
    /// Iterations of the main iteration.
    pub iterations: usize,
    /// Final relative residual of the Riccati equation.
    pub residual: f64,
}

fn fail(solver: &'static str, reason: impl Into<String>) -> Error {
    Error::Riccati {
        solver,
        reason: reason.into(),
    }
}

struct Reduced {
    a_bar: DMatrix<f64>,
    q_bar: DMatrix<f64>,
    g: DMatrix<f64>,
    r_inv: DMatrix<f64>,
}

fn check_and_reduce(
    solver: &'static str,
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    n: Option<&DMatrix<f64>>,
) -> Result<(DMatrix<f64>, Reduced)> {
    let (nx, nu) = (a.nrows(), b.ncols());
    let n = n.cloned().unwrap_or_else(|| DMatrix::zeros(nx, nu));
    let shapes_ok = a.is_square()
        && b.nrows() == nx
        && q.shape() == (nx, nx)
        && r.shape() == (nu, nu)
        && n.shape() == (nx, nu)
        && nx > 0
        && nu > 0;
    if !shapes_ok {
        return Err(fail(solver, "inconsistent matrix dimensions"));
    }
    let all_finite = [a, b, q, r, &n]
        .iter()
        .all(|m| m.iter().all(|v| v.is_finite()));
    if !all_finite {
        return Err(fail(solver, "non-finite matrix entry"));
    }
    let r_sym = (r + r.transpose()) * 0.5;
    let r_inv = r_sym
        .cholesky()
        .ok_or_else(|| fail(solver, "R is not positive definite"))?
        .inverse();
    let a_bar = a - b * &r_inv * n.transpose();
    let q_bar =
        (q - &n * &r_inv * n.transpose() + q.transpose() - &n * &r_inv * n.transpose()) * 0.5;
    let g = b * &r_inv * b.transpose();
    let g = (&g + g.transpose()) * 0.5;
    Ok((
        n,
        Reduced {
            a_bar,
            q_bar,
            g,
            r_inv,
        },
    ))
}

fn symmetrize(m: &DMatrix<f64>) -> DMatrix<f64> {
    (m + m.transpose()) * 0.5
}

fn eigen_moduli(m: &DMatrix<f64>, continuous: bool) -> Option<Vec<f64>> {
    let schur = m.clone().try_schur(1e-14, 10_000)?;
    let eig = schur.complex_eigenvalues();
    Some(
        eig.iter()
            .map(|c| if continuous { c.re } else { c.norm() })
            .collect(),
    )
}

/// Solves `Aᵀ X + X A + C = 0` for small `n` by the Kronecker form.
fn lyapunov(a: &DMatrix<f64>, c: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let n = a.nrows();
    let at = a.transpose();
    let eye = DMatrix::<f64>::identity(n, n);
    let l = eye.kronecker(&at) + at.kronecker(&eye);
    let rhs = DMatrix::from_column_slice(n * n, 1, (-c).as_slice());
    let x = l.lu().solve(&rhs)?;
    Some(symmetrize(&DMatrix::from_column_slice(n, n, x.as_slice())))
}

fn care_residual(red: &Reduced, p: &DMatrix<f64>) -> f64 {
    let ap = red.a_bar.transpose() * p;
    let pgp = p * &red.g * p;
    let res = &ap + ap.transpose() - &pgp + &red.q_bar;
    res.norm() / (2.0 * ap.norm() + pgp.norm() + red.q_bar.norm()).max(f64::MIN_POSITIVE)
}

/// Continuous algebraic Riccati equation `A'P + PA − (PB + N) R⁻¹ (B'P + N') + Q = 0`.
///
/// `(A, B)` must be stabilisable and the reduced pair detectable; `R > 0`. `n` is the cross
/// weight `N` (`None` = 0).
pub fn solve_care(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    n: Option<&DMatrix<f64>>,
    opts: &RiccatiOptions,
) -> Result<RiccatiSolution> {
    const S: &str = "care";
    let (n_mat, red) = check_and_reduce(S, a, b, q, r, n)?;
    let nx = a.nrows();
    // Hamiltonian H = [Ā, −G; −Q̄, −Āᵀ]; its stable invariant subspace is span [I; P].
    let mut z = DMatrix::<f64>::zeros(2 * nx, 2 * nx);
    z.view_mut((0, 0), (nx, nx)).copy_from(&red.a_bar);
    z.view_mut((0, nx), (nx, nx)).copy_from(&(-&red.g));
    z.view_mut((nx, 0), (nx, nx)).copy_from(&(-&red.q_bar));
    z.view_mut((nx, nx), (nx, nx))
        .copy_from(&(-red.a_bar.transpose()));
    let mut iterations = 0;
    while iterations < opts.max_iter {
        iterations += 1;
        let lu = z.clone().lu();
        let det = lu.determinant();
        let z_inv = lu
            .try_inverse()
            .ok_or_else(|| fail(S, "Hamiltonian has eigenvalues on the imaginary axis"))?;
        let c = if det.is_finite() && det != 0.0 {
            det.abs().powf(1.0 / (2.0 * nx as f64))
        } else {
            1.0
        };
        let next = (&z / c + &z_inv * c) * 0.5;
        let step = (&next - &z).norm() / next.norm().max(f64::MIN_POSITIVE);
        z = next;
        if !step.is_finite() {
            return Err(fail(S, "sign iteration diverged"));
        }
        if step < opts.step_tol.max(1e-13) || (step < 1e-9 && c < 1.0 + 1e-6 && c > 1.0 - 1e-6) {
            break;
        }
    }
    // A sign iteration stopped by max_iter is not fatal by itself: the Newton refinement
    // below and the residual check decide.
    let eye = DMatrix::<f64>::identity(nx, nx);
    let w11 = z.view((0, 0), (nx, nx)).clone_owned();
    let w12 = z.view((0, nx), (nx, nx)).clone_owned();
    let w21 = z.view((nx, 0), (nx, nx)).clone_owned();
    let w22 = z.view((nx, nx), (nx, nx)).clone_owned();
    let mut lhs = DMatrix::<f64>::zeros(2 * nx, nx);
    lhs.view_mut((0, 0), (nx, nx)).copy_from(&w12);
    lhs.view_mut((nx, 0), (nx, nx)).copy_from(&(w22 + &eye));
    let mut rhs = DMatrix::<f64>::zeros(2 * nx, nx);
    rhs.view_mut((0, 0), (nx, nx)).copy_from(&(-(w11 + &eye)));
    rhs.view_mut((nx, 0), (nx, nx)).copy_from(&(-w21));
    let p0 = lhs
        .svd(true, true)
        .solve(&rhs, 1e-14)
        .map_err(|e| fail(S, format!("subspace solve failed: {e}")))?;
    let mut p = symmetrize(&p0);
    let mut residual = care_residual(&red, &p);
    // Newton–Kleinman refinement: (Ā − G P)ᵀ X + X (Ā − G P) + Q̄ + P G P = 0.
    for _ in 0..8 {
        if residual < 1e-15 {
            break;
        }
        let ac = &red.a_bar - &red.g * &p;
        let c = &red.q_bar + &p * &red.g * &p;
        let Some(next) = lyapunov(&ac, &c) else { break };
        let r_next = care_residual(&red, &next);
        if r_next.is_nan() || r_next >= residual {
            break;
        }
        p = next;
        residual = r_next;
    }
    if !residual.is_finite() || residual > opts.residual_tol {
        return Err(fail(
            S,
            format!("relative residual {residual:e} after {iterations} iterations"),
        ));
    }
    let k = &red.r_inv * (b.transpose() * &p + n_mat.transpose());
    let closed = a - b * &k;
    let re = eigen_moduli(&closed, true)
        .ok_or_else(|| fail(S, "closed-loop eigenvalues did not converge"))?;
    if re.iter().any(|v| *v >= 0.0) {
        return Err(fail(
            S,
            format!("solution is not stabilising (closed-loop Re(eig) = {re:?})"),
        ));
    }
    Ok(RiccatiSolution {
        p,
        k,
        iterations,
        residual,
    })
}

fn dare_residual(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    n: &DMatrix<f64>,
    p: &DMatrix<f64>,
) -> Option<f64> {
    let apa = a.transpose() * p * a;
    let apb_n = a.transpose() * p * b + n;
    let s = r + b.transpose() * p * b;
    let corr = &apb_n * s.lu().solve(&apb_n.transpose())?;
    let res = &apa - &corr + q - p;
    Some(res.norm() / (p.norm() + apa.norm() + corr.norm() + q.norm()).max(f64::MIN_POSITIVE))
}

/// Discrete algebraic Riccati equation `P = A'PA − (A'PB + N)(R + B'PB)⁻¹(B'PA + N') + Q`.
///
/// `(A, B)` must be stabilisable, the reduced pair detectable, `R > 0`, and the reduced
/// `Q̄ = Q − N R⁻¹ N' ≥ 0` for the doubling iteration to converge. `n` is `N` (`None` = 0).
pub fn solve_dare(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    n: Option<&DMatrix<f64>>,
    opts: &RiccatiOptions,
) -> Result<RiccatiSolution> {
    const S: &str = "dare";
    let (n_mat, red) = check_and_reduce(S, a, b, q, r, n)?;
    let nx = a.nrows();
    let eye = DMatrix::<f64>::identity(nx, nx);
    // SDA: A_{k+1} = A_k W⁻¹ A_k, G_{k+1} = G_k + A_k W⁻¹ G_k A_kᵀ, H_{k+1} = H_k + A_kᵀ H_k W⁻¹ A_k,
    // W = I + G_k H_k; H_k → P.
    let (mut ak, mut gk, mut hk) = (red.a_bar.clone(), red.g.clone(), red.q_bar.clone());
    let mut iterations = 0;
    loop {
        if iterations >= opts.max_iter {
            return Err(fail(
                S,
                format!("doubling did not converge in {iterations} iterations"),
            ));
        }
        iterations += 1;
        let w = &eye + &gk * &hk;
        let lu = w.lu();
        let w_inv_a = lu
            .solve(&ak)
            .ok_or_else(|| fail(S, "singular I + G H in doubling"))?;
        let w_inv_g = lu
            .solve(&gk)
            .ok_or_else(|| fail(S, "singular I + G H in doubling"))?;
        let h_next = symmetrize(&(&hk + ak.transpose() * &hk * &w_inv_a));
        let g_next = symmetrize(&(&gk + &ak * &w_inv_g * ak.transpose()));
        let a_next = &ak * &w_inv_a;
        let step = (&h_next - &hk).norm() / h_next.norm().max(f64::MIN_POSITIVE);
        if !step.is_finite() {
            return Err(fail(S, "doubling diverged"));
        }
        ak = a_next;
        gk = g_next;
        hk = h_next;
        if step < opts.step_tol.max(1e-15) || (step < 1e-12 && ak.norm() < 1e-12) {
            break;
        }
        if ak.norm() < 1e-300 {
            break;
        }
    }
    let p = hk;
    let residual = dare_residual(a, b, q, r, &n_mat, &p)
        .ok_or_else(|| fail(S, "singular R + B'PB in the residual"))?;
    if !residual.is_finite() || residual > opts.residual_tol {
        return Err(fail(
            S,
            format!("relative residual {residual:e} after {iterations} iterations"),
        ));
    }
    let s = r + b.transpose() * &p * b;
    let k = s
        .lu()
        .solve(&(b.transpose() * &p * a + n_mat.transpose()))
        .ok_or_else(|| fail(S, "singular R + B'PB"))?;
    let closed = a - b * &k;
    let moduli = eigen_moduli(&closed, false)
        .ok_or_else(|| fail(S, "closed-loop eigenvalues did not converge"))?;
    if moduli.iter().any(|v| *v >= 1.0) {
        return Err(fail(
            S,
            format!("solution is not stabilising (closed-loop |eig| = {moduli:?})"),
        ));
    }
    Ok(RiccatiSolution {
        p,
        k,
        iterations,
        residual,
    })
}

/// Eigenvalue real parts (`continuous`) or moduli (discrete) of a square matrix, for stability
/// checks; `None` if the Schur iteration does not converge.
pub fn stability_margins(m: &DMatrix<f64>, continuous: bool) -> Option<Vec<f64>> {
    eigen_moduli(m, continuous)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    fn di(inertia: f64) -> (DMatrix<f64>, DMatrix<f64>) {
        (
            DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, 0.0]),
            DMatrix::from_row_slice(2, 1, &[0.0, 1.0 / inertia]),
        )
    }

    #[test]
    fn care_double_integrator_closed_form() {
        // K = [sqrt(q1/r), sqrt((q2 + 2 sqrt(q1 r)/b)/r)] for x'' = b u.
        let (a, b) = di(4e-3);
        let q = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![200.0, 2.0]));
        let r = DMatrix::from_element(1, 1, 1.0);
        let s = solve_care(&a, &b, &q, &r, None, &RiccatiOptions::default()).unwrap();
        let k1 = 200.0f64.sqrt();
        let k2 = ((2.0 + 2.0 * 200.0f64.sqrt() * 4e-3) / 1.0).sqrt();
        assert!((s.k[(0, 0)] - k1).abs() < 1e-9 * k1, "{}", s.k);
        assert!((s.k[(0, 1)] - k2).abs() < 1e-9 * k2, "{}", s.k);
    }

    #[test]
    fn undetectable_problem_is_an_error() {
        // An unstable mode that B cannot reach: no stabilising solution.
        let a = DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, 1.0]);
        let b = DMatrix::from_row_slice(2, 1, &[1.0, 0.0]);
        let q = DMatrix::identity(2, 2);
        let r = DMatrix::identity(1, 1);
        assert!(solve_care(&a, &b, &q, &r, None, &RiccatiOptions::default()).is_err());
        let ad = DMatrix::from_row_slice(2, 2, &[1.2, 0.0, 0.0, 1.1]);
        assert!(solve_dare(&ad, &b, &q, &r, None, &RiccatiOptions::default()).is_err());
    }

    #[test]
    fn bad_shapes_and_r_are_errors() {
        let (a, b) = di(4e-3);
        let q = DMatrix::identity(2, 2);
        assert!(
            solve_care(
                &a,
                &b,
                &q,
                &DMatrix::from_element(1, 1, 0.0),
                None,
                &RiccatiOptions::default()
            )
            .is_err()
        );
        assert!(
            solve_dare(
                &a,
                &b,
                &DMatrix::identity(3, 3),
                &DMatrix::identity(1, 1),
                None,
                &RiccatiOptions::default()
            )
            .is_err()
        );
    }
}

//! Minimum-snap trajectories through waypoints (Mellinger & Kumar, ICRA 2011; the closed form
//! of Richter, Bry & Roy, ISRR 2013): per axis, one 7th-order polynomial per segment.
//!
//! Minimising `∫ ‖d⁴p/dt⁴‖² dt` over piecewise polynomials with the positions fixed at the
//! waypoints and the vehicle at rest at both ends (velocity, acceleration and jerk zero) has
//! Euler–Lagrange equation `d⁸p/dt⁸ = 0` on each segment, so the minimiser is a 7th-order
//! polynomial per segment, and the free interior derivatives make it continuous up to the
//! 6th derivative at every interior waypoint (the natural conditions). Those conditions and
//! the fixed ones are `8 n` linear equations for the `8 n` coefficients of `n` segments: one
//! square solve per axis, written here because no well-kept Rust crate ships it (the QP form
//! would need a solver for an equality-only problem with a closed form).
//!
//! Each segment is parametrised on `τ = (t − t_i) / T_i ∈ [0, 1]`, which keeps the system's
//! entries near 1 whatever the segment times.

use nalgebra::{DMatrix, DVector};

/// Coefficients per segment (7th order).
const N: usize = 8;

/// A solved trajectory: segment start times and per-axis coefficients in `τ`.
#[derive(Debug, Clone, PartialEq)]
pub struct MinSnap {
    /// Start time of each segment, then the end time \[s\] (`n + 1` values, from 0).
    pub knots_s: Vec<f64>,
    /// `coeffs[axis][segment][j]`: `p(τ) = Σ_j c_j τ^j`.
    coeffs: [Vec<[f64; N]>; 3],
}

/// Why a trajectory could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MinSnapError {
    /// Fewer than two waypoints.
    #[error("at least two waypoints are needed, {0} given")]
    TooFewWaypoints(usize),
    /// Segment times do not match the waypoints, or one is not positive and finite.
    #[error("segment {0}: its time must be finite and > 0 s")]
    BadSegmentTime(usize),
    /// A non-finite coordinate.
    #[error("waypoint {0}: coordinates must be finite")]
    NonFinite(usize),
    /// The linear system is singular (cannot happen for positive segment times).
    #[error("the minimum-snap system is singular")]
    Singular,
}

/// `k`-th derivative of `τ^j` at `τ`, as a coefficient: `j!/(j−k)! τ^(j−k)`.
fn dpow(j: usize, k: usize, tau: f64) -> f64 {
    if k > j {
        return 0.0;
    }
    let falling: f64 = ((j - k + 1)..=j).map(|v| v as f64).product();
    falling * tau.powi((j - k) as i32)
}

impl MinSnap {
    /// Solves the minimum-snap trajectory through `waypoints` with `segment_times_s[i]` the
    /// duration of the segment from waypoint `i` to `i + 1`.
    pub fn solve(waypoints: &[[f64; 3]], segment_times_s: &[f64]) -> Result<Self, MinSnapError> {
        let n = waypoints.len().saturating_sub(1);
        if n == 0 {
            return Err(MinSnapError::TooFewWaypoints(waypoints.len()));
        }
        if let Some(i) = waypoints
            .iter()
            .position(|w| !w.iter().all(|x| x.is_finite()))
        {
            return Err(MinSnapError::NonFinite(i));
        }
        if segment_times_s.len() != n {
            return Err(MinSnapError::BadSegmentTime(segment_times_s.len().min(n)));
        }
        if let Some(i) = segment_times_s
            .iter()
            .position(|t| !(t.is_finite() && *t > 0.0))
        {
            return Err(MinSnapError::BadSegmentTime(i));
        }
        let mut knots_s = vec![0.0];
        for t in segment_times_s {
            knots_s.push(knots_s.last().copied().unwrap_or(0.0) + t);
        }
        // One matrix for the three axes (it depends only on the times).
        let dim = N * n;
        let mut a = DMatrix::<f64>::zeros(dim, dim);
        let mut row = 0;
        let col = |seg: usize, j: usize| N * seg + j;
        // Start at rest: p(0) = w0 (right-hand side), p', p'', p''' = 0.
        for k in 0..4 {
            for j in 0..N {
                a[(row, col(0, j))] = dpow(j, k, 0.0) / segment_times_s[0].powi(k as i32);
            }
            row += 1;
        }
        // Each interior knot: the end of segment i at its waypoint, the start of i + 1 at the
        // same waypoint, and derivatives 1..6 continuous (in seconds, hence the 1/T^k).
        for i in 0..n.saturating_sub(1) {
            let (ti, tn) = (segment_times_s[i], segment_times_s[i + 1]);
            for j in 0..N {
                a[(row, col(i, j))] = dpow(j, 0, 1.0);
            }
            row += 1;
            for j in 0..N {
                a[(row, col(i + 1, j))] = dpow(j, 0, 0.0);
            }
            row += 1;
            for k in 1..=6 {
                for j in 0..N {
                    a[(row, col(i, j))] = dpow(j, k, 1.0) / ti.powi(k as i32);
                    a[(row, col(i + 1, j))] = -dpow(j, k, 0.0) / tn.powi(k as i32);
                }
                row += 1;
            }
        }
        // End at rest: p(1) = w_n, p', p'', p''' = 0.
        let tl = segment_times_s[n - 1];
        for k in 0..4 {
            for j in 0..N {
                a[(row, col(n - 1, j))] = dpow(j, k, 1.0) / tl.powi(k as i32);
            }
            row += 1;
        }
        debug_assert_eq!(row, dim);
        let lu = a.lu();
        let mut coeffs: [Vec<[f64; N]>; 3] = [Vec::new(), Vec::new(), Vec::new()];
        for (axis, out) in coeffs.iter_mut().enumerate() {
            let mut b = DVector::<f64>::zeros(dim);
            b[0] = waypoints[0][axis];
            let mut r = 4;
            for i in 0..n.saturating_sub(1) {
                b[r] = waypoints[i + 1][axis];
                b[r + 1] = waypoints[i + 1][axis];
                r += 8;
            }
            b[r] = waypoints[n][axis];
            let x = lu.solve(&b).ok_or(MinSnapError::Singular)?;
            if !x.iter().all(|v| v.is_finite()) {
                return Err(MinSnapError::Singular);
            }
            *out = (0..n)
                .map(|s| std::array::from_fn(|j| x[col(s, j)]))
                .collect();
        }
        Ok(Self { knots_s, coeffs })
    }

    /// Total duration \[s\].
    pub fn duration_s(&self) -> f64 {
        self.knots_s.last().copied().unwrap_or(0.0)
    }

    /// Derivatives 0..=4 (position, velocity, acceleration, jerk, snap) at `t_s`, clamped to
    /// the trajectory (at rest at its first waypoint before 0 and at its last after the end).
    pub fn eval(&self, t_s: f64) -> [[f64; 3]; 5] {
        let n = self.knots_s.len() - 1;
        let t = t_s.clamp(0.0, self.duration_s());
        let seg = match self.knots_s[1..].iter().position(|k| t < *k) {
            Some(s) => s,
            None => n - 1,
        };
        let (t0, dur) = (self.knots_s[seg], self.knots_s[seg + 1] - self.knots_s[seg]);
        let tau = ((t - t0) / dur).clamp(0.0, 1.0);
        let at_rest = t_s < 0.0 || t_s > self.duration_s();
        let mut out = [[0.0; 3]; 5];
        for (axis, c) in self.coeffs.iter().enumerate() {
            for (k, d) in out.iter_mut().enumerate() {
                if k > 0 && at_rest {
                    continue;
                }
                let v: f64 = (0..N).map(|j| c[seg][j] * dpow(j, k, tau)).sum();
                d[axis] = v / dur.powi(k as i32);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> (Vec<[f64; 3]>, Vec<f64>) {
        (
            vec![
                [0.0, 0.0, 1.0],
                [3.0, 0.0, 1.5],
                [3.0, 3.0, 2.0],
                [0.0, 3.0, 1.5],
                [0.0, 0.0, 1.0],
            ],
            vec![3.0, 2.0, 4.0, 2.5],
        )
    }

    #[test]
    fn passes_its_waypoints_at_rest_at_both_ends() {
        let (w, t) = square();
        let m = MinSnap::solve(&w, &t).unwrap();
        for (i, wp) in w.iter().enumerate() {
            let p = m.eval(m.knots_s[i])[0];
            for a in 0..3 {
                assert!((p[a] - wp[a]).abs() < 1e-9, "waypoint {i} axis {a}: {p:?}");
            }
        }
        for end in [0.0, m.duration_s()] {
            let d = m.eval(end);
            for k in 1..4 {
                assert!(
                    d[k].iter().all(|v| v.abs() < 1e-8),
                    "t {end} derivative {k}: {d:?}"
                );
            }
        }
    }

    #[test]
    fn derivatives_up_to_snap_are_continuous_at_every_knot() {
        let (w, t) = square();
        let m = MinSnap::solve(&w, &t).unwrap();
        for i in 1..w.len() - 1 {
            let k = m.knots_s[i];
            let (before, after) = (m.eval(k - 1e-9), m.eval(k + 1e-9));
            for d in 0..5 {
                for a in 0..3 {
                    let scale = 1.0 + before[d][a].abs();
                    assert!(
                        (before[d][a] - after[d][a]).abs() < 1e-5 * scale,
                        "knot {i} derivative {d} axis {a}: {} vs {}",
                        before[d][a],
                        after[d][a]
                    );
                }
            }
        }
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let (w, t) = square();
        let m = MinSnap::solve(&w, &t).unwrap();
        let e = 1e-6;
        for ts in [0.7, 2.9, 4.2, 8.8, 10.9] {
            let (a, b, c) = (m.eval(ts - e), m.eval(ts + e), m.eval(ts));
            for k in 0..4 {
                for ax in 0..3 {
                    let fd = (b[k][ax] - a[k][ax]) / (2.0 * e);
                    assert!(
                        (fd - c[k + 1][ax]).abs() < 1e-4 * (1.0 + fd.abs()),
                        "t {ts} derivative {} axis {ax}: {fd} vs {}",
                        k + 1,
                        c[k + 1][ax]
                    );
                }
            }
        }
    }

    #[test]
    fn two_waypoints_give_the_rest_to_rest_septic() {
        // One segment, rest to rest: the classic 35τ⁴ − 84τ⁵ + 70τ⁶ − 20τ⁷ profile.
        let m = MinSnap::solve(&[[0.0; 3], [2.0, 0.0, 0.0]], &[4.0]).unwrap();
        for tau in [0.1f64, 0.5, 0.8] {
            let s =
                35.0 * tau.powi(4) - 84.0 * tau.powi(5) + 70.0 * tau.powi(6) - 20.0 * tau.powi(7);
            assert!((m.eval(4.0 * tau)[0][0] - 2.0 * s).abs() < 1e-9);
        }
        // before and after: at rest at the ends
        assert_eq!(m.eval(-1.0)[0], [0.0; 3]);
        assert_eq!(m.eval(9.0)[0], [2.0, 0.0, 0.0]);
        assert_eq!(m.eval(9.0)[1], [0.0; 3]);
    }

    #[test]
    fn its_snap_is_no_larger_than_a_perturbed_spline_through_the_same_points() {
        // Optimality: adding a bump that keeps positions and end conditions (zero with its
        // derivatives up to 3 at both ends of a segment) never lowers ∫ snap².
        let (w, t) = square();
        let m = MinSnap::solve(&w, &t).unwrap();
        let cost = |bump: f64| {
            let (mut c, steps) = (0.0, 4000);
            let dt = m.duration_s() / steps as f64;
            for k in 0..steps {
                let ts = (k as f64 + 0.5) * dt;
                let mut s = m.eval(ts)[4][0];
                if (3.0..5.0).contains(&ts) {
                    // τ⁴(1−τ)⁴ on segment 1: its 4th derivative
                    let tau = (ts - 3.0) / 2.0;
                    let h = 1e-3;
                    let f = |x: f64| x.powi(4) * (1.0 - x).powi(4);
                    let d4 = (f(tau + 2.0 * h) - 4.0 * f(tau + h) + 6.0 * f(tau)
                        - 4.0 * f(tau - h)
                        + f(tau - 2.0 * h))
                        / h.powi(4)
                        / 2f64.powi(4);
                    s += bump * d4;
                }
                c += s * s * dt;
            }
            c
        };
        let c0 = cost(0.0);
        for b in [-0.5, -0.05, 0.05, 0.5] {
            assert!(cost(b) >= c0 * (1.0 - 1e-9), "bump {b}: {} < {c0}", cost(b));
        }
    }

    /// The same problem as a QP, written separately: coefficients in absolute segment time,
    /// cost `∫ (p⁗)²` with its exact Hessian, equality constraints on the waypoints, rest at
    /// both ends and continuity only up to jerk (the optimum supplies the rest), solved through
    /// its KKT system. Returns position samples of one axis.
    fn qp_reference(w: &[[f64; 3]], t: &[f64], axis: usize, at: &[f64]) -> Vec<f64> {
        let n = t.len();
        let fact = |k: usize| (1..=k).map(|v| v as f64).product::<f64>();
        let row = |k: usize, x: f64| -> [f64; N] {
            std::array::from_fn(|j| {
                if j < k {
                    0.0
                } else {
                    fact(j) / fact(j - k) * x.powi((j - k) as i32)
                }
            })
        };
        let mut h = DMatrix::<f64>::zeros(N * n, N * n);
        for (s, &ts) in t.iter().enumerate() {
            for i in 4..N {
                for j in 4..N {
                    let p = (i + j - 7) as i32;
                    h[(N * s + i, N * s + j)] = 2.0 * fact(i) / fact(i - 4) * fact(j) / fact(j - 4)
                        * ts.powi(p)
                        / f64::from(p);
                }
            }
        }
        let mut a: Vec<(Vec<(usize, f64)>, f64)> = Vec::new();
        let put = |seg: usize, r: [f64; N], sign: f64| -> Vec<(usize, f64)> {
            (0..N).map(|j| (N * seg + j, sign * r[j])).collect()
        };
        for k in 0..4 {
            let v0 = if k == 0 { w[0][axis] } else { 0.0 };
            let vn = if k == 0 { w[n][axis] } else { 0.0 };
            a.push((put(0, row(k, 0.0), 1.0), v0));
            a.push((put(n - 1, row(k, t[n - 1]), 1.0), vn));
        }
        for s in 0..n - 1 {
            a.push((put(s, row(0, t[s]), 1.0), w[s + 1][axis]));
            a.push((put(s + 1, row(0, 0.0), 1.0), w[s + 1][axis]));
            for k in 1..4 {
                let mut r = put(s, row(k, t[s]), 1.0);
                r.extend(put(s + 1, row(k, 0.0), -1.0));
                a.push((r, 0.0));
            }
        }
        let (nv, nc) = (N * n, a.len());
        let mut kkt = DMatrix::<f64>::zeros(nv + nc, nv + nc);
        let mut rhs = DVector::<f64>::zeros(nv + nc);
        kkt.view_mut((0, 0), (nv, nv)).copy_from(&h);
        for (c, (entries, b)) in a.iter().enumerate() {
            for &(j, v) in entries {
                kkt[(nv + c, j)] += v;
                kkt[(j, nv + c)] += v;
            }
            rhs[nv + c] = *b;
        }
        let x = kkt.lu().solve(&rhs).unwrap();
        let mut knots = vec![0.0];
        for ts in t {
            knots.push(knots.last().unwrap() + ts);
        }
        at.iter()
            .map(|&ts| {
                let s = (0..n).rfind(|&s| knots[s] <= ts).unwrap_or(0).min(n - 1);
                let r = row(0, ts - knots[s]);
                (0..N).map(|j| r[j] * x[N * s + j]).sum()
            })
            .collect()
    }

    #[test]
    fn the_square_solve_equals_the_qp_of_the_same_problem() {
        let (w, t) = square();
        let m = MinSnap::solve(&w, &t).unwrap();
        let at: Vec<f64> = (0..100)
            .map(|k| k as f64 * m.duration_s() / 100.0)
            .collect();
        for axis in 0..3 {
            let qp = qp_reference(&w, &t, axis, &at);
            for (ts, want) in at.iter().zip(qp) {
                let got = m.eval(*ts)[0][axis];
                assert!(
                    (got - want).abs() < 1e-6 * (1.0 + want.abs()),
                    "axis {axis} t {ts}: {got} vs QP {want}"
                );
            }
        }
    }

    #[test]
    fn bad_inputs_are_refused() {
        assert_eq!(
            MinSnap::solve(&[[0.0; 3]], &[]),
            Err(MinSnapError::TooFewWaypoints(1))
        );
        assert_eq!(
            MinSnap::solve(&[[0.0; 3], [1.0; 3]], &[0.0]),
            Err(MinSnapError::BadSegmentTime(0))
        );
        assert_eq!(
            MinSnap::solve(&[[0.0; 3], [f64::NAN, 0.0, 0.0]], &[1.0]),
            Err(MinSnapError::NonFinite(1))
        );
    }
}

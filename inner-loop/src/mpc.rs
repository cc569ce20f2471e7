//! Inner MPC of the paper's MPC–MPC baseline (section 5): per-axis double integrator, short
//! horizon, torque limits, solved by Clarabel each step.
//!
//! Each body axis uses the exact ZOH model of eq. (42) at the controller's `dt`,
//! `x_{k+1} = A_d x_k + B_d u_k` with `x = [angle error, rate error]`. The QP minimises
//! `Σ_{k<N} (x_k' Q x_k + u_k' R u_k) dt + x_N' P x_N` subject to `|u_k| ≤ τ_max` per axis, with
//! `P` the DARE solution of the same sampled cost (so the unconstrained MPC equals the discrete
//! LQR and a short horizon is enough). The three axes are stacked in one condensed QP of
//! `3N` torques; only the linear term changes between steps (`update_q`, presolve off), so the
//! KKT structure is set up once.
//!
//! A solve that does not end in `SolverStatus::Solved` (iteration or time limit, numerical
//! trouble) returns [`InnerStatus::SolverFallback`] and the fallback law: the infinite-horizon
//! discrete LQR gain of the same weights, clipped to the torque limits.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus,
};
use nalgebra::{DMatrix, DVector, Vector3};
use serde::Deserialize;

use crate::attitude::AxisErrors;
use crate::config::{ConfigError, InnerConfig, all_in_range, in_range, validate_weights};
use crate::law::{
    AttitudeLaw, AttitudeProblem, ControllerKind, InnerVariant, LawTable, Selected, table,
};
use crate::lqr::zoh_double_integrator;
use crate::riccati::{RiccatiOptions, solve_dare};
use crate::{AttitudeModel, Error, InnerStatus, Result};

/// `[inner.mpc]`: the inner MPC of the MPC–MPC baseline (per-axis double integrator).
#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct MpcConfig {
    /// Prediction (= control) horizon in inner-loop steps. Range [1, 50].
    pub horizon_steps: usize,
    /// Stage weights, same meaning and units as [`crate::lqr::LqrConfig::q_diag`].
    pub q_diag: [f64; 4],
    /// Yaw stage weights, same meaning as [`crate::lqr::LqrConfig::q_yaw_diag`].
    pub q_yaw_diag: [f64; 2],
    /// Torque weights \[1/(N m)²\], roll, pitch, yaw. Range (0, 1e6].
    pub r_diag: [f64; 3],
    /// Symmetric torque bound `|τ_i| ≤ limit_i` \[N m\], roll, pitch, yaw. Range (0, 100].
    pub torque_limit_nm: [f64; 3],
    /// Clarabel iteration limit per solve. Range [1, 1000].
    pub max_iter: u32,
    /// Clarabel wall-time limit per solve \[ms\]; a solve that hits it falls back. Range (0, 100].
    pub time_limit_ms: f64,
}

impl LawTable for MpcConfig {
    /// Checks the MPC keys.
    fn validate(&self) -> std::result::Result<(), ConfigError> {
        if !(1..=50).contains(&self.horizon_steps) {
            return Err(ConfigError::new(
                "mpc.horizon_steps",
                self.horizon_steps,
                "integer in [1, 50]",
            ));
        }
        validate_weights("mpc", &self.q_diag, &self.q_yaw_diag, &self.r_diag)?;
        all_in_range(
            "mpc.torque_limit_nm",
            &self.torque_limit_nm,
            0.0,
            100.0,
            true,
        )?;
        if !(1..=1000).contains(&self.max_iter) {
            return Err(ConfigError::new(
                "mpc.max_iter",
                self.max_iter,
                "integer in [1, 1000]",
            ));
        }
        in_range("mpc.time_limit_ms", self.time_limit_ms, 0.0, 100.0, true)
    }
}

/// The registration of `"mpc"` ([`crate::law`]): reads `[inner.mpc]`.
pub fn select(
    cfg: &InnerConfig,
    k: ControllerKind,
) -> std::result::Result<Selected<'_>, ConfigError> {
    let mpc = table(&cfg.mpc, "mpc", k)?;
    Ok(Selected::new(InnerVariant::Mpc, move |model, dt_s| {
        Ok(Box::new(MpcLaw::new(mpc, model, dt_s)?))
    }))
}

/// The inner MPC law.
pub struct MpcLaw {
    solver: DefaultSolver<f64>,
    horizon: usize,
    /// Per axis: `F` (N×2) with `q = 2 F x0` for that axis' block of the QP.
    linear_terms: [DMatrix<f64>; 3],
    /// Per axis: the fallback gain `[k_angle, k_rate]`.
    fallback_gain: [[f64; 2]; 3],
    torque_limit_nm: Vector3<f64>,
    q_buffer: Vec<f64>,
    fallbacks: u64,
}

impl std::fmt::Debug for MpcLaw {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MpcLaw")
            .field("horizon", &self.horizon)
            .field("fallback_gain", &self.fallback_gain)
            .field("torque_limit_nm", &self.torque_limit_nm)
            .field("fallbacks", &self.fallbacks)
            .finish_non_exhaustive()
    }
}

impl MpcLaw {
    /// Sets up the QP for a validated `[inner.mpc]`, the model and the period `dt_s`.
    pub fn new(cfg: &MpcConfig, model: &AttitudeModel, dt_s: f64) -> Result<Self> {
        cfg.validate()?;
        let n = cfg.horizon_steps;
        let q_axes = [
            [cfg.q_diag[0], cfg.q_diag[2]],
            [cfg.q_diag[1], cfg.q_diag[3]],
            cfg.q_yaw_diag,
        ];
        let mut hessians = Vec::with_capacity(3);
        let mut linear_terms = Vec::with_capacity(3);
        let mut fallback_gain = [[0.0; 2]; 3];
        for axis in 0..3 {
            let (ad, bd) = zoh_double_integrator(model.inertia_kg_m2[axis], dt_s);
            let ad = DMatrix::from_column_slice(2, 2, ad.as_slice());
            let bd = DMatrix::from_column_slice(2, 1, bd.as_slice());
            // Cost scaled by 1/dt: Q, R per step and P/dt at the end (same minimiser).
            let q = DMatrix::from_diagonal(&DVector::from_vec(q_axes[axis].to_vec()));
            let r = DMatrix::from_element(1, 1, cfg.r_diag[axis]);
            let sol = solve_dare(
                &ad,
                &bd,
                &(&q * dt_s),
                &(&r * dt_s),
                None,
                &RiccatiOptions::default(),
            )?;
            fallback_gain[axis] = [sol.k[(0, 0)], sol.k[(0, 1)]];
            let p_end = &sol.p / dt_s;
            // Condensed prediction: X = Φ x0 + Γ U, X = [x_1; …; x_N].
            let mut phi = DMatrix::<f64>::zeros(2 * n, 2);
            let mut gamma = DMatrix::<f64>::zeros(2 * n, n);
            let mut a_pow = ad.clone();
            for k in 0..n {
                phi.view_mut((2 * k, 0), (2, 2)).copy_from(&a_pow);
                a_pow = &ad * a_pow;
            }
            for k in 0..n {
                let mut blk = bd.clone();
                for j in (0..=k).rev() {
                    gamma.view_mut((2 * k, j), (2, 1)).copy_from(&blk);
                    blk = &ad * blk;
                }
            }
            let mut q_bar = DMatrix::<f64>::zeros(2 * n, 2 * n);
            for k in 0..n {
                let w = if k + 1 == n { p_end.clone() } else { q.clone() };
                q_bar.view_mut((2 * k, 2 * k), (2, 2)).copy_from(&w);
            }
            // x_0' Q x_0 is constant and dropped.
            let h = gamma.transpose() * &q_bar * &gamma
                + DMatrix::<f64>::identity(n, n) * cfg.r_diag[axis];
            hessians.push((&h + h.transpose()) * 0.5);
            linear_terms.push(gamma.transpose() * &q_bar * &phi);
        }
        // Clarabel: minimise ½ U' P U + q' U with P = 2 blkdiag(H), s.t. [I; −I] U + s = [τ; τ], s ≥ 0.
        let nv = 3 * n;
        let (mut colptr, mut rowval, mut nzval) = (vec![0usize], Vec::new(), Vec::new());
        for col in 0..nv {
            let (axis, j) = (col / n, col % n);
            for i in 0..=j {
                let v = 2.0 * hessians[axis][(i, j)];
                if v != 0.0 {
                    rowval.push(axis * n + i);
                    nzval.push(v);
                }
            }
            colptr.push(rowval.len());
        }
        let p = CscMatrix::new(nv, nv, colptr, rowval, nzval);
        let mut colptr = vec![0usize];
        let (mut rowval, mut nzval) = (Vec::new(), Vec::new());
        for col in 0..nv {
            rowval.extend([col, nv + col]);
            nzval.extend([1.0, -1.0]);
            colptr.push(rowval.len());
        }
        let a = CscMatrix::new(2 * nv, nv, colptr, rowval, nzval);
        let limit = Vector3::from(cfg.torque_limit_nm);
        let b: Vec<f64> = (0..2 * nv).map(|i| limit[(i % nv) / n]).collect();
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .max_iter(cfg.max_iter)
            .time_limit(cfg.time_limit_ms * 1e-3)
            .build()
            .map_err(|e| Error::MpcSetup(e.to_string()))?;
        let q0 = vec![0.0; nv];
        let solver = DefaultSolver::new(&p, &q0, &a, &b, &[NonnegativeConeT(2 * nv)], settings)
            .map_err(|e| Error::MpcSetup(e.to_string()))?;
        let [l0, l1, l2]: [DMatrix<f64>; 3] = linear_terms
            .try_into()
            .map_err(|_| Error::MpcSetup("internal: expected three axes".into()))?;
        Ok(Self {
            solver,
            horizon: n,
            linear_terms: [l0, l1, l2],
            fallback_gain,
            torque_limit_nm: limit,
            q_buffer: q0,
            fallbacks: 0,
        })
    }

    /// Number of steps that used the fallback law because the QP was not solved.
    pub fn fallback_count(&self) -> u64 {
        self.fallbacks
    }

    /// The fallback law: discrete LQR gain of the MPC weights, clipped to the torque limits.
    pub fn fallback_torque(&self, err: &AxisErrors) -> Vector3<f64> {
        Vector3::from_fn(|i, _| {
            let g = self.fallback_gain[i];
            (g[0] * err.angle_rad[i] - g[1] * err.rate_rad_s[i])
                .clamp(-self.torque_limit_nm[i], self.torque_limit_nm[i])
        })
    }

    /// Solves the QP for the current errors; the first torque of the plan, or the fallback.
    pub fn torque(&mut self, err: &AxisErrors) -> (Vector3<f64>, InnerStatus) {
        let n = self.horizon;
        for axis in 0..3 {
            // State x = [η − η_ref, ω − ω_ref] = [−e, rate error].
            let x0 = nalgebra::Vector2::new(-err.angle_rad[axis], err.rate_rad_s[axis]);
            let f = &self.linear_terms[axis];
            for j in 0..n {
                self.q_buffer[axis * n + j] = 2.0 * (f[(j, 0)] * x0[0] + f[(j, 1)] * x0[1]);
            }
        }
        if self.solver.update_q(&self.q_buffer).is_err() {
            self.fallbacks += 1;
            return (self.fallback_torque(err), InnerStatus::SolverFallback);
        }
        self.solver.solve();
        let x = &self.solver.solution.x;
        let ok = self.solver.solution.status == SolverStatus::Solved && x.len() == 3 * n;
        if !ok {
            self.fallbacks += 1;
            return (self.fallback_torque(err), InnerStatus::SolverFallback);
        }
        let tau = Vector3::new(x[0], x[n], x[2 * n]);
        if tau.iter().all(|v| v.is_finite()) {
            (
                tau.zip_map(&self.torque_limit_nm, |t, l| t.clamp(-l, l)),
                InnerStatus::Ok,
            )
        } else {
            self.fallbacks += 1;
            (self.fallback_torque(err), InnerStatus::SolverFallback)
        }
    }
}

impl AttitudeLaw for MpcLaw {
    /// The QP's first torque; on the guard's safe path the fallback law, without a solve.
    fn torque(&mut self, p: &AttitudeProblem) -> (Vector3<f64>, InnerStatus) {
        if p.safe {
            (self.fallback_torque(&p.errors), InnerStatus::Ok)
        } else {
            MpcLaw::torque(self, &p.errors)
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    fn cfg(max_iter: u32) -> MpcConfig {
        MpcConfig {
            horizon_steps: 10,
            q_diag: [200.0, 200.0, 2.0, 2.0],
            q_yaw_diag: [20.0, 2.0],
            r_diag: [1.0, 1.0, 1.0],
            torque_limit_nm: [0.5, 0.5, 0.1],
            max_iter,
            // Generous: unoptimised test builds of Clarabel are ~20x slower than release.
            time_limit_ms: 100.0,
        }
    }

    fn err(angle: f64) -> AxisErrors {
        AxisErrors {
            angle_rad: Vector3::new(angle, -0.5 * angle, 0.2 * angle),
            rate_rad_s: Vector3::new(0.1, 0.0, -0.1),
        }
    }

    #[test]
    fn unconstrained_plan_equals_lqr_gain() {
        // With a small error no limit is active, so the first MPC move is the DARE gain's.
        let mut m = MpcLaw::new(&cfg(50), &AttitudeModel::paper(), 0.002).unwrap();
        let e = err(0.01);
        let (tau, status) = m.torque(&e);
        assert_eq!(status, InnerStatus::Ok);
        let lqr = m.fallback_torque(&e);
        assert!(
            (tau - lqr).norm() < 1e-5 * lqr.norm().max(1e-3),
            "{tau} vs {lqr}"
        );
    }

    #[test]
    fn torque_limits_hold() {
        let mut m = MpcLaw::new(&cfg(50), &AttitudeModel::paper(), 0.002).unwrap();
        let (tau, status) = m.torque(&err(1.0));
        assert_eq!(status, InnerStatus::Ok);
        assert!(tau.x <= 0.5 + 1e-9 && tau.x > 0.45, "{tau}");
        assert!(tau.z.abs() <= 0.1 + 1e-9);
    }

    #[test]
    fn iteration_limit_gives_fallback_status() {
        let mut m = MpcLaw::new(&cfg(1), &AttitudeModel::paper(), 0.002).unwrap();
        let (tau, status) = m.torque(&err(0.5));
        assert_eq!(status, InnerStatus::SolverFallback);
        assert_eq!(m.fallback_count(), 1);
        assert!(tau.x <= 0.5 && tau.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn repeated_solves_stay_solved_and_bounded() {
        // GIVEN one law reused over a sweep of errors (solve time is measured by
        // `rig bench controllers`, not asserted here)
        let mut m = MpcLaw::new(&cfg(50), &AttitudeModel::paper(), 0.002).unwrap();
        for i in 0..200 {
            // WHEN it solves again
            let (tau, status) = m.torque(&err(0.4 * (f64::from(i) * 0.1).sin()));
            // THEN every solve succeeds within the torque limits
            assert_eq!(status, InnerStatus::Ok, "solve {i}");
            assert!(
                tau.x.abs() <= 0.5 + 1e-9 && tau.z.abs() <= 0.1 + 1e-9,
                "{tau}"
            );
        }
        assert_eq!(m.fallback_count(), 0);
    }
}

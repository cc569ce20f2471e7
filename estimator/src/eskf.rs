//! The error-state Kalman filter (Solà 2017; equation numbers are that report's).
//!
//! # State
//! Nominal `x = (p, v, q, b_a, b_g, e_f)`: position and velocity in world ENU, attitude body
//! FLU → world, the accelerometer and gyro biases in the body frame, and the fix's correlated
//! error in the world frame. Error `δx = (δp, δv, δθ, δb_a, δb_g, δe_f)` (18), the attitude
//! error local: `q_true = q ⊗ Exp(δθ)`.
//!
//! # Prediction (eq. 260, 269–271), on each IMU sample `(f̃, ω̃)` over `Δt`
//! ```text
//!   a = R (f̃ − b_a) + g        p ← p + v Δt + ½ a Δt²     v ← v + a Δt
//!   q ← q ⊗ Exp((ω̃ − b_g) Δt)
//!   F: δp += δv Δt;  δv += −R [f̃ − b_a]ₓ δθ Δt − R δb_a Δt
//!      δθ ← Exp((ω̃ − b_g) Δt)ᵀ δθ − δb_g Δt
//!   e_f ← φ e_f,  φ = exp(−Δt / τ_f)     δe_f ← φ δe_f
//!   Q = diag(0, σ_a² Δt, σ_g² Δt, σ_ba² Δt, σ_bg² Δt, σ_f² (1 − φ²))   (Kalibr densities)
//! ```
//!
//! # The fix's correlated error
//! A GNSS receiver's error is mostly a first-order Gauss–Markov process of σ_f over τ_f
//! (about a metre over a minute), which white measurement noise does not describe: a filter
//! that takes it for white grows confident in a position that is off by that error. The
//! filter carries it as the state `e_f`, measures `p + e_f` and weighs a fix by its white
//! part alone, `σ² − σ_f²` of the σ it reports (PX4's EKF2 has no such state: it weighs
//! each GNSS fix by the accuracy it reports, and its position follows the receiver's drift).
//! A fix without a correlated error (`σ_f = 0`, motion capture) keeps `e_f` at zero with no
//! uncertainty: its updates are those of a 15-state filter.
//!
//! # Fusion at the measurement time
//! PX4's EKF2 runs its filter on a delayed horizon and carries the estimate to now with an
//! output predictor; this filter keeps the IMU history of the last `horizon_ms` instead,
//! with the state and covariance after each sample. A fix measured at `t_m` is fused into
//! the stored state of the last sample at or before `t_m` (at 1 kHz within 1 ms of it), and
//! the samples after it are predicted again. The estimate is then exact for the delayed
//! measurement, at the cost of re-predicting the fix's latency once per fix.
//!
//! Each update is one 3-row block (position, velocity or attitude), `P ← (I − K H) P` made
//! symmetric (with the optimal gain, the Joseph form of eq. 63 at a third of its cost; PX4's
//! EKF2 updates so) and the reset of eq. 285–287 after injection.

use std::collections::VecDeque;

use nalgebra::{Matrix3, SMatrix, UnitQuaternion, Vector3};
use sensors::{FixSample, ImuSample};

use crate::config::EstimatorConfig;

/// Size of the error state.
const N: usize = 18;
type MatN = SMatrix<f64, N, N>;
type MatNx3 = SMatrix<f64, N, 3>;

/// The error state's blocks, by their first row.
const P: usize = 0;
const V: usize = 3;
const TH: usize = 6;
const BA: usize = 9;
const BG: usize = 12;
const EF: usize = 15;

/// The nominal state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Nominal {
    /// Position, world ENU, m.
    pub position_m: Vector3<f64>,
    /// Velocity, world ENU, m/s.
    pub velocity_m_s: Vector3<f64>,
    /// Attitude, body FLU → world ENU.
    pub attitude: UnitQuaternion<f64>,
    /// Accelerometer bias, body, m/s².
    pub accel_bias_m_s2: Vector3<f64>,
    /// Gyro bias, body, rad/s.
    pub gyro_bias_rad_s: Vector3<f64>,
    /// The fix's correlated error, world ENU, m (zero for a fix without one).
    pub fix_error_m: Vector3<f64>,
}

/// The estimate at one instant: the nominal state, its error covariance and the latest
/// bias-corrected body rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Time of the last IMU sample predicted to, ns.
    pub time_ns: u64,
    /// The state.
    pub nominal: Nominal,
    /// Covariance of the error state `(δp, δv, δθ, δb_a, δb_g, δe_f)`.
    pub covariance: MatN,
    /// Body rate of the last sample less the gyro bias, rad/s.
    pub body_rates_rad_s: Vector3<f64>,
}

impl Estimate {
    /// The normalised estimation error squared of position, velocity and attitude against
    /// `truth` (position, velocity, attitude), each with its own 3×3 block: `eᵀ P⁻¹ e`
    /// (Bar-Shalom's NEES; χ² with 3 degrees of freedom when the filter is consistent).
    /// `None` where a block is singular.
    pub fn nees(
        &self,
        position_m: &Vector3<f64>,
        velocity_m_s: &Vector3<f64>,
        attitude: &UnitQuaternion<f64>,
    ) -> Option<[f64; 3]> {
        let n = &self.nominal;
        let errors = [
            n.position_m - position_m,
            n.velocity_m_s - velocity_m_s,
            // q_true = q̂ ⊗ Exp(δθ)
            (n.attitude.inverse() * attitude).scaled_axis(),
        ];
        let mut out = [0.0; 3];
        for (i, (e, b)) in errors.iter().zip([P, V, TH]).enumerate() {
            let block: Matrix3<f64> = self.covariance.fixed_view::<3, 3>(b, b).into_owned();
            out[i] = (e.transpose() * block.try_inverse()? * e)[0];
        }
        Some(out)
    }
}

/// What became of a fix.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FuseStatus {
    /// Fused at its measurement time.
    Fused,
    /// Measured before the filter's history (older than `horizon_ms`, or before its start).
    TooOld,
    /// Measured after the last IMU sample (it cannot have arrived yet): not fused.
    FromTheFuture,
    /// An innovation past the gate, or a non-finite value: refused, the filter unchanged.
    Rejected,
    /// The [`RESET_AFTER_REJECTED`]-th fix refused in a row: the filter is taken to have
    /// diverged and is reset to the fix (position, and velocity and attitude where the fix has
    /// them), with the fix's uncertainty and its history cleared.
    Reset,
}

/// Fixes refused in a row after which the filter resets to the next (PX4 EKF2 resets its
/// position to GNSS after its fusion times out; here counted in fixes, so that a 200 Hz
/// motion-capture source resets after 25 ms and a 5 Hz receiver after 1 s).
pub const RESET_AFTER_REJECTED: u32 = 5;

/// One IMU step of the history: the sample, its step and the state after it.
#[derive(Debug, Clone, Copy)]
struct Entry {
    imu: ImuSample,
    dt_s: f64,
    nominal: Nominal,
    covariance: MatN,
}

/// What the prediction and the update assume: the configuration, gravity, and whether the
/// fix has a correlated error (without one, `e_f` and its covariance stay zero and their
/// blocks are skipped).
#[derive(Debug, Clone, Copy)]
struct Model {
    cfg: EstimatorConfig,
    gravity: Vector3<f64>,
    correlated: bool,
}

/// The filter.
#[derive(Debug, Clone)]
pub struct Eskf {
    model: Model,
    nominal: Nominal,
    covariance: MatN,
    time_ns: Option<u64>,
    body_rates_rad_s: Vector3<f64>,
    history: VecDeque<Entry>,
    horizon_ns: u64,
    /// Fixes refused since the last one fused.
    rejected_in_a_row: u32,
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

fn finite<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> bool {
    m.iter().all(|x| x.is_finite())
}

impl Model {
    /// One prediction step of `(x, P)` over `dt_s` on `imu`, in place (module docs).
    fn propagate(&self, x: &mut Nominal, p: &mut MatN, imu: &ImuSample, dt_s: f64) {
        let r = x.attitude.to_rotation_matrix().into_inner();
        let f_b = imu.accel_m_s2 - x.accel_bias_m_s2;
        let w_b = imu.gyro_rad_s - x.gyro_bias_rad_s;
        let a = r * f_b + self.gravity;
        let dq = UnitQuaternion::from_scaled_axis(w_b * dt_s);
        let phi = (-dt_s / self.cfg.fix_correlation_time_s).exp(); // F[EF, EF] / I
        *x = Nominal {
            position_m: x.position_m + x.velocity_m_s * dt_s + 0.5 * a * dt_s * dt_s,
            velocity_m_s: x.velocity_m_s + a * dt_s,
            attitude: x.attitude * dq,
            fix_error_m: phi * x.fix_error_m,
            ..*x
        };
        // F P Fᵀ by blocks: F is the identity but for six 3×3 blocks, so F P changes four
        // block rows and (F P) Fᵀ four block columns (a fifth of the dense product's flops);
        // each set is computed from the matrix before it is written
        let a_th = -r * skew(&f_b) * dt_s; // F[V, TH]
        let a_ba = -r * dt_s; // F[V, BA]
        let r_th = dq.to_rotation_matrix().into_inner().transpose(); // F[TH, TH]
        let row = |p: &MatN, b: usize| p.fixed_rows::<3>(b).into_owned();
        let rows = [
            row(p, P) + row(p, V) * dt_s,
            row(p, V) + a_th * row(p, TH) + a_ba * row(p, BA),
            r_th * row(p, TH) - row(p, BG) * dt_s,
        ];
        for (b, r) in [P, V, TH].into_iter().zip(&rows) {
            p.fixed_rows_mut::<3>(b).copy_from(r);
        }
        if self.correlated {
            let r = row(p, EF) * phi;
            p.fixed_rows_mut::<3>(EF).copy_from(&r);
        }
        let col = |p: &MatN, b: usize| p.fixed_columns::<3>(b).into_owned();
        let cols = [
            col(p, P) + col(p, V) * dt_s,
            col(p, V) + col(p, TH) * a_th.transpose() + col(p, BA) * a_ba.transpose(),
            col(p, TH) * r_th.transpose() - col(p, BG) * dt_s,
        ];
        for (b, c) in [P, V, TH].into_iter().zip(&cols) {
            p.fixed_columns_mut::<3>(b).copy_from(c);
        }
        if self.correlated {
            let c = col(p, EF) * phi;
            p.fixed_columns_mut::<3>(EF).copy_from(&c);
        }
        let c = &self.cfg.imu;
        let fix_sigma = self.cfg.fix_correlated_sigma_m();
        let sq = |x: f64| x * x;
        for i in 0..3 {
            p[(V + i, V + i)] += sq(c.accel_noise_density_m_s2_sqrt_hz) * dt_s;
            p[(TH + i, TH + i)] += sq(c.gyro_noise_density_rad_s_sqrt_hz) * dt_s;
            p[(BA + i, BA + i)] += sq(c.accel_bias_random_walk_m_s3_sqrt_hz) * dt_s;
            p[(BG + i, BG + i)] += sq(c.gyro_bias_random_walk_rad_s2_sqrt_hz) * dt_s;
            p[(EF + i, EF + i)] += sq(fix_sigma[i]) * (1.0 - phi * phi);
        }
    }
}

impl Eskf {
    /// A filter of `cfg` (already validated) under gravity `gravity_m_s2`, started at
    /// `initial` with the configured initial uncertainty (the biases' from the IMU's turn-on
    /// σ).
    pub fn new(cfg: &EstimatorConfig, gravity_m_s2: f64, initial: Nominal) -> Self {
        let mut diag = SMatrix::<f64, N, 1>::zeros();
        let sq = |x: f64| x * x;
        for i in 0..3 {
            diag[P + i] = sq(cfg.initial_position_sigma_m);
            diag[V + i] = sq(cfg.initial_velocity_sigma_m_s);
            diag[TH + i] = sq(cfg.initial_attitude_sigma_rad);
            diag[BA + i] = sq(cfg.imu.accel_turn_on_bias_m_s2).max(1e-12);
            diag[BG + i] = sq(cfg.imu.gyro_turn_on_bias_rad_s).max(1e-12);
            diag[EF + i] = sq(cfg.fix_correlated_sigma_m()[i]);
        }
        Self {
            model: Model {
                cfg: *cfg,
                gravity: Vector3::new(0.0, 0.0, -gravity_m_s2),
                correlated: cfg.fix_correlated_sigma_m.iter().any(|s| *s > 0.0),
            },
            nominal: initial,
            covariance: MatN::from_diagonal(&diag),
            time_ns: None,
            body_rates_rad_s: Vector3::zeros(),
            history: VecDeque::new(),
            horizon_ns: (cfg.horizon_ms * 1e6) as u64,
            rejected_in_a_row: 0,
        }
    }

    /// The estimate now.
    pub fn estimate(&self) -> Estimate {
        Estimate {
            time_ns: self.time_ns.unwrap_or(0),
            nominal: self.nominal,
            covariance: self.covariance,
            body_rates_rad_s: self.body_rates_rad_s,
        }
    }

    /// Predicts to the IMU sample `imu` (its time after the previous sample's; the first
    /// sample only sets the time). A sample that is not later, or not finite, is skipped:
    /// `false`.
    pub fn predict(&mut self, imu: &ImuSample) -> bool {
        let ok = finite(&imu.accel_m_s2) && finite(&imu.gyro_rad_s);
        let Some(last) = self.time_ns else {
            if ok {
                self.time_ns = Some(imu.time_ns);
                self.body_rates_rad_s = imu.gyro_rad_s - self.nominal.gyro_bias_rad_s;
                // the start is a state a fix can be fused into
                self.history.push_back(Entry {
                    imu: *imu,
                    dt_s: 0.0,
                    nominal: self.nominal,
                    covariance: self.covariance,
                });
            }
            return ok;
        };
        if !ok || imu.time_ns <= last {
            return false;
        }
        let dt_s = (imu.time_ns - last) as f64 * 1e-9;
        // predicted in place in the history's new entry (the covariance is 2.6 kB: each copy
        // of it is a measurable part of a step)
        self.history.push_back(Entry {
            imu: *imu,
            dt_s,
            nominal: self.nominal,
            covariance: self.covariance,
        });
        let Some(e) = self.history.back_mut() else {
            return false;
        };
        self.model
            .propagate(&mut e.nominal, &mut e.covariance, imu, dt_s);
        if !(finite(&e.nominal.position_m)
            && finite(&e.nominal.velocity_m_s)
            && finite(&e.covariance))
        {
            self.history.pop_back();
            return false;
        }
        self.nominal = e.nominal;
        self.covariance = e.covariance;
        self.time_ns = Some(imu.time_ns);
        self.body_rates_rad_s = imu.gyro_rad_s - self.nominal.gyro_bias_rad_s;
        while self
            .history
            .front()
            .is_some_and(|e| imu.time_ns - e.imu.time_ns > self.horizon_ns)
        {
            self.history.pop_front();
        }
        true
    }

    /// Fuses `fix` at the time it was measured: into the stored state of the last IMU
    /// sample at or before then, the samples since predicted again.
    pub fn fuse(&mut self, fix: &FixSample) -> FuseStatus {
        let Some(now) = self.time_ns else {
            return FuseStatus::TooOld;
        };
        if fix.measured_ns > now {
            return FuseStatus::FromTheFuture;
        }
        // the state at the measurement: the current one when the fix is as new as the last
        // sample (or there is no history yet), else the last entry at or before it
        let newest = self.history.back().map_or(now, |e| e.imu.time_ns);
        let at = if fix.measured_ns >= newest {
            None
        } else {
            match self
                .history
                .iter()
                .rposition(|e| e.imu.time_ns <= fix.measured_ns)
            {
                Some(i) => Some(i),
                None => return FuseStatus::TooOld,
            }
        };
        let (mut x, mut p) = match at {
            None => (self.nominal, self.covariance),
            Some(i) => (self.history[i].nominal, self.history[i].covariance),
        };
        if !self.update(&mut x, &mut p, fix) {
            self.rejected_in_a_row += 1;
            if self.rejected_in_a_row < RESET_AFTER_REJECTED {
                return FuseStatus::Rejected;
            }
            return self.reset_to(fix, &x);
        }
        self.rejected_in_a_row = 0;
        let from = match at {
            Some(i) => {
                self.history[i].nominal = x;
                self.history[i].covariance = p;
                i + 1
            }
            None => self.history.len(),
        };
        if from == self.history.len()
            && let Some(last) = self.history.back_mut()
        {
            last.nominal = x;
            last.covariance = p;
        }
        for e in self.history.range_mut(from..) {
            self.model.propagate(&mut x, &mut p, &e.imu, e.dt_s);
            e.nominal = x;
            e.covariance = p;
        }
        self.nominal = x;
        self.covariance = p;
        self.body_rates_rad_s = self.history.back().map_or(self.body_rates_rad_s, |e| {
            e.imu.gyro_rad_s - x.gyro_bias_rad_s
        });
        FuseStatus::Fused
    }

    /// Resets the filter to `fix`, `at_fix` being the state at its measurement time: the
    /// current position moved by the fix's residual (and the velocity and attitude set to the
    /// fix's where it has them), their covariance the fix's (the velocity's the initial one
    /// without), every cross term dropped, the history cleared. A non-finite fix changes
    /// nothing (`Rejected`).
    fn reset_to(&mut self, fix: &FixSample, at_fix: &Nominal) -> FuseStatus {
        let shift = fix.position_m - at_fix.position_m - at_fix.fix_error_m;
        if !finite(&shift) || !finite(&fix.position_sigma_m) {
            return FuseStatus::Rejected;
        }
        let sq = |x: f64| x * x;
        let mut diag: SMatrix<f64, N, 1> = self.covariance.diagonal();
        self.nominal.position_m += shift;
        for i in 0..3 {
            diag[P + i] = sq(fix.position_sigma_m[i]);
            diag[V + i] = sq(self.model.cfg.initial_velocity_sigma_m_s);
        }
        if let Some((v, s)) = fix.velocity.filter(|(v, s)| finite(v) && s.is_finite()) {
            self.nominal.velocity_m_s = v;
            diag.fixed_rows_mut::<3>(V).fill(sq(s));
        }
        if let Some((q, s)) = fix
            .attitude
            .filter(|(q, s)| finite(q.as_vector()) && s.is_finite())
        {
            self.nominal.attitude = q;
            diag.fixed_rows_mut::<3>(TH).fill(sq(s));
        }
        self.covariance = MatN::from_diagonal(&diag);
        self.history.clear();
        self.rejected_in_a_row = 0;
        FuseStatus::Reset
    }

    /// The fix's blocks (position, then velocity and attitude where it has them) fused
    /// into `(x, p)` one after the other, each residual against the state as updated so
    /// far; `false` (both unchanged) when any innovation is past the gate or anything is
    /// not finite. The position measures `p + e_f`, weighed by the white part of the fix's
    /// σ (module docs; at least 0.1 mm).
    fn update(&self, x: &mut Nominal, p: &mut MatN, fix: &FixSample) -> bool {
        let gate = self.model.cfg.innovation_gate_sigma;
        let (mut xn, mut pn) = (*x, *p);
        let sigma = fix.position_sigma_m;
        let correlated = self.model.cfg.fix_correlated_sigma_m();
        let r = (sigma.component_mul(&sigma) - correlated.component_mul(&correlated))
            .map(|v| v.max(1e-8));
        let residual = fix.position_m - xn.position_m - xn.fix_error_m;
        let blocks: &[usize] = if self.model.correlated {
            &[P, EF]
        } else {
            &[P]
        };
        if !Self::update_block(&mut xn, &mut pn, blocks, &residual, &r, gate) {
            return false;
        }
        if let Some((v, s)) = fix.velocity {
            let residual = v - xn.velocity_m_s;
            let r = Vector3::repeat(s * s);
            if !Self::update_block(&mut xn, &mut pn, &[V], &residual, &r, gate) {
                return false;
            }
        }
        if let Some((q, s)) = fix.attitude {
            let residual = (xn.attitude.inverse() * q).scaled_axis();
            let r = Vector3::repeat(s * s);
            if !Self::update_block(&mut xn, &mut pn, &[TH], &residual, &r, gate) {
                return false;
            }
        }
        *x = xn;
        *p = pn;
        true
    }

    /// One 3-row update with `H` an identity at each block of `blocks` (`[P]`: the
    /// position; `[P, EF]`: the position plus the fix's error), residual `residual` and
    /// measurement variances `r_diag`, then injection and reset.
    fn update_block(
        x: &mut Nominal,
        p: &mut MatN,
        blocks: &[usize],
        residual: &Vector3<f64>,
        r_diag: &Vector3<f64>,
        gate: f64,
    ) -> bool {
        let r = Matrix3::from_diagonal(r_diag);
        // P Hᵀ, the sum of the blocks' columns; H P Hᵀ, the sum of their rows of it
        let pht: MatNx3 = blocks
            .iter()
            .map(|&b| p.fixed_columns::<3>(b).into_owned())
            .sum();
        let s = blocks
            .iter()
            .map(|&b| pht.fixed_rows::<3>(b).into_owned())
            .sum::<Matrix3<f64>>()
            + r;
        for i in 0..3 {
            // written so that a NaN residual is refused too
            let within = residual[i].abs() <= gate * s[(i, i)].sqrt();
            if !within {
                return false;
            }
        }
        let Some(s_inv) = s.try_inverse() else {
            return false;
        };
        let k = pht * s_inv;
        let dx = k * residual;
        // (I − K H) P = P − K (P Hᵀ)ᵀ, made symmetric below, as PX4's EKF2 updates its
        // covariance: with the optimal gain it equals the Joseph form (I − K H) P (I − K H)ᵀ
        // + K R Kᵀ, at a third of its cost (the Joseph form guards against a gain that is
        // not optimal, which this one is by construction)
        let pn = *p - k * pht.transpose();
        // injection (eq. 282–283)
        let dth = Vector3::new(dx[TH], dx[TH + 1], dx[TH + 2]);
        let xn = Nominal {
            position_m: x.position_m + dx.fixed_rows::<3>(P),
            velocity_m_s: x.velocity_m_s + dx.fixed_rows::<3>(V),
            attitude: x.attitude * UnitQuaternion::from_scaled_axis(dth),
            accel_bias_m_s2: x.accel_bias_m_s2 + dx.fixed_rows::<3>(BA),
            gyro_bias_rad_s: x.gyro_bias_rad_s + dx.fixed_rows::<3>(BG),
            fix_error_m: x.fix_error_m + dx.fixed_rows::<3>(EF),
        };
        // reset (eq. 285–287): G = diag(I, I, I − [½ δθ]ₓ, I, I), so G P Gᵀ changes the
        // attitude's block row and column only
        let g = Matrix3::identity() - skew(&(0.5 * dth));
        let mut pn = pn;
        let rows = g * pn.fixed_rows::<3>(TH);
        pn.fixed_rows_mut::<3>(TH).copy_from(&rows);
        let cols = pn.fixed_columns::<3>(TH) * g.transpose();
        pn.fixed_columns_mut::<3>(TH).copy_from(&cols);
        let pn = 0.5 * (pn + pn.transpose());
        if !(finite(&pn) && finite(&xn.position_m) && finite(&xn.velocity_m_s)) {
            return false;
        }
        *x = xn;
        *p = pn;
        true
    }
}

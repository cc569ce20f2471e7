//! The error-state Kalman filter (Solà 2017; equation numbers are that report's).
//!
//! # State
//! Nominal `x = (p, v, q, b_a, b_g, e_f, o_b, b_m)`: position and velocity in world ENU,
//! attitude body FLU → world, the accelerometer and gyro biases in the body frame, the fix's
//! correlated error in the world frame, the barometer's offset, and the magnetometer's bias in
//! the body frame. Error `δx = (δp, δv, δθ, δb_a, δb_g, δe_f, δo_b, δb_m)` (22), the attitude
//! error local: `q_true = q ⊗ Exp(δθ)`.
//!
//! # Prediction (eq. 260, 269–271), on each IMU sample `(f̃, ω̃)` over `Δt`
//! ```text
//!   a = R (f̃ − b_a) + g        p ← p + v Δt + ½ a Δt²     v ← v + a Δt
//!   q ← q ⊗ Exp((ω̃ − b_g) Δt)
//!   F: δp += δv Δt;  δv += −R [f̃ − b_a]ₓ δθ Δt − R δb_a Δt
//!      δθ ← Exp((ω̃ − b_g) Δt)ᵀ δθ − δb_g Δt
//!   e_f ← φ e_f,  φ = exp(−Δt / τ_f)     δe_f ← φ δe_f
//!   Q = diag(0, σ_a² Δt, σ_g² Δt, σ_ba² Δt, σ_bg² Δt, σ_f² (1 − φ²), σ_o² Δt, σ_bm² Δt)
//!                                                                    (Kalibr densities)
//! ```
//!
//! # The barometer
//! A barometer measures the pressure altitude `h̃ = p_z + o_b + n`: the height above the
//! world's origin plus an offset, the origin's pressure altitude and the sensor's bias, which
//! walks at `σ_o` (`BaroFilter`). Nothing else tells the offset, so the first sample sets it,
//! `o_b = h̃ − p_z`, with the covariance that relation implies (`δo_b = −δp_z − n`: the
//! height's row negated, its variance plus the sample's), as PX4's EKF2 starts its baro bias
//! from its height at the first sample; a reset of the filter to a fix starts it again, and so
//! do 5 s of refused samples (`BARO_RESTART_AFTER_NS`: a reading that jumped). From
//! then on the barometer pins the height between fixes, and against a GNSS height it tells the
//! receiver's vertical correlated error apart. Without a barometer `o_b` and its covariance
//! stay zero.
//!
//! # The magnetometer
//! A calibrated magnetometer measures the known field `m_w` in the body frame, plus what the
//! calibration left of its bias, `m̃ = Rᵀ m_w + b_m + n`. With `R = R̂ Exp(δθ)`,
//! `m̃ ≈ m̂ + [m̂_w]ₓ δθ + δb_m` where `m̂_w = R̂ᵀ m_w` and `m̂ = m̂_w + b̂_m`: one 3-row update on
//! the attitude and the bias (`H_θ = [m̂_w]ₓ`, `H_bm = I`), which gives the filter its yaw
//! where the motion does not (at rest, in a straight line), as EKF2's 3-axis fusion does. The
//! bias starts at zero with the calibration's σ and walks as the sensor's (EKF2's `mag_B`).
//! Where the motion tells the yaw (a turn, an acceleration against the fix) the bias is
//! learned; at rest its part across the field stays one with the yaw, and the covariance says
//! so. The field is not a state (EKF2 estimates it too; here it is the site's model).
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
//! # Fusion at the measurement time: a delayed horizon and an output predictor
//! As PX4's EKF2 does, the filter runs on a delayed horizon, `horizon_ms` behind the newest
//! IMU sample (the fix's latency and a little more): its state and covariance are those of
//! the sample there, and the samples since wait in a buffer. A fix measured at `t_m` moves
//! the horizon to the last sample at or before `t_m` (the filter predicts the buffered
//! samples up to there) and is fused into that state: at the time it was measured, not when
//! it arrived. The output predictor carries the delayed nominal state to the newest sample
//! on the buffered samples, nominal only: it propagates each new sample once, and after a
//! fix predicts the buffer again from the corrected delayed state. Every covariance
//! prediction is done once, when the horizon passes its sample, where keeping a state and
//! covariance per sample would predict the covariance of a fix's latency again on every fix.
//! A barometer or magnetometer sample, which has no latency, waits in a queue of its own until
//! the horizon reaches its time (by the IMU's samples or by a fix measured after it), as EKF2
//! buffers every sensor and fuses each on the delayed horizon.
//! The estimate is then the same as re-predicting the state and covariance since the fix
//! (the same operations on the same values), and the covariance published is the delayed
//! horizon's, as EKF2's is. A fix measured before the horizon is refused as too old.
//!
//! Each update is one 3-row block (position, velocity or attitude), `P ← (I − K H) P` made
//! symmetric (with the optimal gain, the Joseph form of eq. 63 at a third of its cost; PX4's
//! EKF2 updates so) and the reset of eq. 285–287 after injection.

use std::collections::VecDeque;

use nalgebra::{Matrix3, SMatrix, UnitQuaternion, Vector3};
use sensors::{BaroSample, FixSample, ImuSample, MagSample};

use crate::config::{BaroFilter, EstimatorConfig, MagFilter};

/// Size of the error state.
const N: usize = 22;
type MatN = SMatrix<f64, N, N>;
type MatNx3 = SMatrix<f64, N, 3>;

/// The error state's blocks, by their first row.
const P: usize = 0;
const V: usize = 3;
const TH: usize = 6;
const BA: usize = 9;
const BG: usize = 12;
const EF: usize = 15;
/// The barometer's offset (one row).
const OB: usize = 18;
/// The magnetometer's bias.
const MB: usize = 19;
/// The height's row.
const Z: usize = P + 2;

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
    /// The barometer's offset: the pressure altitude it reads at the world's origin, m (zero
    /// without a barometer, or before its first sample).
    pub baro_offset_m: f64,
    /// What the calibration left of the magnetometer's bias, body FLU, gauss (zero without a
    /// magnetometer).
    pub mag_bias_gauss: Vector3<f64>,
}

/// The estimate at one instant: the nominal state, its error covariance and the latest
/// bias-corrected body rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Time of the last IMU sample predicted to, ns.
    pub time_ns: u64,
    /// The state.
    pub nominal: Nominal,
    /// Covariance of the error state `(δp, δv, δθ, δb_a, δb_g, δe_f, δo_b, δb_m)` at the delayed
    /// horizon (module docs): up to `horizon_ms` older than the state.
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
    /// Measured before the delayed horizon (more than `horizon_ms` before the newest sample,
    /// or before the horizon a newer fix moved it to, or before the filter's start).
    TooOld,
    /// Measured after the last IMU sample (it cannot have arrived yet): not fused.
    FromTheFuture,
    /// An innovation past the gate, or a non-finite value: refused, the filter unchanged.
    Rejected,
    /// The [`RESET_AFTER_REJECTED`]-th fix refused in a row: the filter is taken to have
    /// diverged and is reset to the fix (position, and velocity and attitude where the fix has
    /// them), with the fix's uncertainty.
    Reset,
}

/// What became of an aiding sensor's samples (the barometer's, the magnetometer's).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AidCounts {
    /// Fused (the barometer's first one included, which sets its offset).
    pub fused: u64,
    /// An innovation past the gate, or a non-finite value: refused, the filter unchanged.
    pub rejected: u64,
    /// Measured before the delayed horizon, after the newest IMU sample, or before the
    /// filter's start: not fused.
    pub not_fused: u64,
    /// The barometer's offset set again by a sample (counted as fused too) after its samples
    /// were refused for [`BARO_RESTART_AFTER_NS`]; zero for the magnetometer.
    pub restarts: u64,
}

/// How long the barometer's samples may be refused before its offset is set again from the
/// next one, ns: PX4 EKF2's `hgt_fusion_timeout_max` (5 s), after which EKF2 gives up a
/// failing barometer beside another height source. Here the offset starts again against the
/// height the filter has from the fix, as at the first sample, so that a barometer whose
/// reading jumped (a pressure step, a bias that changed) is fused again from there.
pub const BARO_RESTART_AFTER_NS: u64 = 5_000_000_000;

/// Fixes refused in a row after which the filter resets to the next (PX4 EKF2 resets its
/// position to GNSS after its fusion times out; here counted in fixes, so that a 200 Hz
/// motion-capture source resets after 25 ms and a 5 Hz receiver after 1 s).
pub const RESET_AFTER_REJECTED: u32 = 5;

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
    /// The nominal state at the delayed horizon.
    delayed: Nominal,
    /// The error state's covariance at the delayed horizon.
    covariance: MatN,
    /// Time of the delayed horizon: of the last sample predicted to there, ns.
    delayed_ns: Option<u64>,
    /// The samples after the delayed horizon, oldest first, each with its step, s.
    buffer: VecDeque<(ImuSample, f64)>,
    /// The output predictor: the delayed nominal state carried to the newest sample.
    output: Nominal,
    /// Time of the newest sample, ns.
    time_ns: Option<u64>,
    /// The newest sample's gyro, rad/s.
    last_gyro_rad_s: Vector3<f64>,
    horizon_ns: u64,
    /// Fixes refused since the last one fused.
    rejected_in_a_row: u32,
    /// Barometer and magnetometer samples after the delayed horizon, oldest first.
    aids: VecDeque<Aid>,
    /// Whether the barometer's offset is set (by its first sample since the start or a reset).
    baro_started: bool,
    /// Time of the first of the barometer's samples refused since its last fused one.
    baro_refused_since_ns: Option<u64>,
    baro_counts: AidCounts,
    mag_counts: AidCounts,
}

/// A sample of a sensor without latency, queued until the delayed horizon reaches it.
#[derive(Debug, Clone, Copy)]
enum Aid {
    Baro(BaroSample),
    Mag(MagSample),
}

impl Aid {
    fn time_ns(&self) -> u64 {
        match self {
            Self::Baro(b) => b.time_ns,
            Self::Mag(m) => m.time_ns,
        }
    }
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

fn finite<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> bool {
    m.as_slice().iter().all(|x| x.is_finite())
}

/// The prediction's error-state Jacobian `F` by its blocks (module docs): the identity but
/// for `F[P, V] = I Δt`, `F[V, TH]`, `F[V, BA]`, `F[TH, TH]`, `F[TH, BG] = −I Δt` and
/// `F[EF, EF] = φ I`. The 3×3 blocks are kept as plain row-major arrays: applied to each of
/// the covariance's 36 columns a prediction, nalgebra's generic small products cost several
/// times the arithmetic.
struct Jacobian {
    dt_s: f64,
    a_th: [[f64; 3]; 3],
    a_ba: [[f64; 3]; 3],
    r_th: [[f64; 3]; 3],
    phi: f64,
    /// Whether the fix's error is a state (else its block stays as it is: zero).
    correlated: bool,
}

/// A 3×3 matrix as rows.
fn rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|i| [m[(i, 0)], m[(i, 1)], m[(i, 2)]])
}

impl Jacobian {
    /// `out = F c` for one column `c` of the error state.
    fn apply(&self, c: &[f64; N], out: &mut [f64]) {
        out.copy_from_slice(c);
        for i in 0..3 {
            out[P + i] = c[P + i] + c[V + i] * self.dt_s;
            let (mut v, mut th) = (c[V + i], -c[BG + i] * self.dt_s);
            for k in 0..3 {
                v += self.a_th[i][k] * c[TH + k] + self.a_ba[i][k] * c[BA + k];
                th += self.r_th[i][k] * c[TH + k];
            }
            out[V + i] = v;
            out[TH + i] = th;
            if self.correlated {
                out[EF + i] = c[EF + i] * self.phi;
            }
        }
    }
}

impl Model {
    /// The nominal part of a prediction step over `dt_s` on `imu`, in place (module docs);
    /// returns what the covariance's step takes from it: `R`, `f̃ − b_a`, `Exp((ω̃ − b_g) Δt)`
    /// and `φ`. The output predictor's step, and the first half of [`Model::propagate`].
    fn propagate_nominal(
        &self,
        x: &mut Nominal,
        imu: &ImuSample,
        dt_s: f64,
    ) -> (Matrix3<f64>, Vector3<f64>, UnitQuaternion<f64>, f64) {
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
        (r, f_b, dq, phi)
    }

    /// One prediction step of `(x, P)` over `dt_s` on `imu`, in place (module docs).
    fn propagate(&self, x: &mut Nominal, p: &mut MatN, imu: &ImuSample, dt_s: f64) {
        let (r, f_b, dq, phi) = self.propagate_nominal(x, imu, dt_s);
        let f = Jacobian {
            dt_s,
            a_th: rows(&(-r * skew(&f_b) * dt_s)),
            a_ba: rows(&(-r * dt_s)),
            r_th: rows(&dq.to_rotation_matrix().into_inner().transpose()),
            phi,
            correlated: self.correlated,
        };
        // F P Fᵀ as F (F P)ᵀ (P is symmetric), F applied to one column at a time: F is the
        // identity but for six 3×3 blocks, so a column costs 45 multiplications (a twentieth
        // of a dense product's)
        let mut fp = [0.0; N * N]; // F P, column-major
        let mut col = [0.0; N];
        for (j, out) in fp.chunks_exact_mut(N).enumerate() {
            col.copy_from_slice(&p.as_slice()[j * N..(j + 1) * N]);
            f.apply(&col, out);
        }
        for (j, out) in p.as_mut_slice().chunks_exact_mut(N).enumerate() {
            // column j of (F P)ᵀ: row j of F P
            for (k, c) in col.iter_mut().enumerate() {
                *c = fp[k * N + j];
            }
            f.apply(&col, out);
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
        if let Some(b) = &self.cfg.baro {
            p[(OB, OB)] += sq(b.offset_random_walk_m_sqrt_s) * dt_s;
        }
        if let Some(m) = &self.cfg.mag {
            for i in 0..3 {
                p[(MB + i, MB + i)] += sq(m.bias_random_walk_gauss_s_sqrt_hz) * dt_s;
            }
        }
    }
}

impl Model {
    /// `(x, p)` predicted in place on `samples` (each with its step); a sample whose
    /// prediction is not finite is passed without it. True if one was.
    fn predict_on<'a>(
        &self,
        x: &mut Nominal,
        p: &mut MatN,
        samples: impl Iterator<Item = &'a (ImuSample, f64)>,
    ) -> bool {
        let mut dropped = false;
        for (imu, dt_s) in samples {
            let before = (*x, *p);
            self.propagate(x, p, imu, *dt_s);
            if !(finite(&x.position_m) && finite(&x.velocity_m_s) && finite(p)) {
                (*x, *p) = before;
                dropped = true;
            }
        }
        dropped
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
            diag[MB + i] = sq(cfg.mag.map_or(0.0, |m| m.bias_sigma_gauss));
        }
        Self {
            model: Model {
                cfg: *cfg,
                gravity: Vector3::new(0.0, 0.0, -gravity_m_s2),
                correlated: cfg.fix_correlated_sigma_m.iter().any(|s| *s > 0.0),
            },
            delayed: initial,
            covariance: MatN::from_diagonal(&diag),
            delayed_ns: None,
            buffer: VecDeque::new(),
            output: initial,
            time_ns: None,
            last_gyro_rad_s: Vector3::zeros(),
            horizon_ns: (cfg.horizon_ms * 1e6) as u64,
            rejected_in_a_row: 0,
            aids: VecDeque::new(),
            baro_started: false,
            baro_refused_since_ns: None,
            baro_counts: AidCounts::default(),
            mag_counts: AidCounts::default(),
        }
    }

    /// What became of the barometer's samples so far.
    pub fn baro_counts(&self) -> AidCounts {
        self.baro_counts
    }

    /// What became of the magnetometer's samples so far.
    pub fn mag_counts(&self) -> AidCounts {
        self.mag_counts
    }

    /// The estimate now: the output predictor's state, the delayed horizon's covariance.
    pub fn estimate(&self) -> Estimate {
        Estimate {
            time_ns: self.time_ns.unwrap_or(0),
            nominal: self.output,
            covariance: self.covariance,
            body_rates_rad_s: self.last_gyro_rad_s - self.output.gyro_bias_rad_s,
        }
    }

    /// The filter's own estimate, at the delayed horizon: its state and covariance there,
    /// the pair a consistency test (NEES) scores against the truth of its `time_ns`.
    pub fn delayed(&self) -> Estimate {
        Estimate {
            time_ns: self.delayed_ns.unwrap_or(0),
            nominal: self.delayed,
            covariance: self.covariance,
            body_rates_rad_s: self.last_gyro_rad_s - self.delayed.gyro_bias_rad_s,
        }
    }

    /// Predicts to the IMU sample `imu` (its time after the previous sample's; the first
    /// sample only sets the time): the output predictor to it, the delayed horizon to
    /// `horizon_ms` before it. A sample that is not later, or not finite, is skipped: `false`.
    pub fn predict(&mut self, imu: &ImuSample) -> bool {
        let ok = finite(&imu.accel_m_s2) && finite(&imu.gyro_rad_s);
        let Some(last) = self.time_ns else {
            if ok {
                // the start is a state a fix can be fused into
                self.time_ns = Some(imu.time_ns);
                self.delayed_ns = Some(imu.time_ns);
                self.last_gyro_rad_s = imu.gyro_rad_s;
            }
            return ok;
        };
        if !ok || imu.time_ns <= last {
            return false;
        }
        let dt_s = (imu.time_ns - last) as f64 * 1e-9;
        let mut out = self.output;
        self.model.propagate_nominal(&mut out, imu, dt_s);
        if !(finite(&out.position_m) && finite(&out.velocity_m_s)) {
            return false;
        }
        self.output = out;
        self.time_ns = Some(imu.time_ns);
        self.last_gyro_rad_s = imu.gyro_rad_s;
        self.buffer.push_back((*imu, dt_s));
        self.advance_to(imu.time_ns.saturating_sub(self.horizon_ns));
        true
    }

    /// Moves the delayed horizon to the last buffered sample at or before `t_ns`, predicting
    /// the state and covariance on each sample it passes and fusing the barometer's and the
    /// magnetometer's samples on the way.
    fn advance_to(&mut self, t_ns: u64) {
        let fused = self.fuse_aids_until(t_ns);
        let dropped = self.predict_horizon_to(t_ns);
        if fused || dropped {
            // the delayed state changed other than by a prediction, or the output predictor
            // had a sample the horizon could not predict
            self.carry_output();
        }
    }

    /// The horizon predicted to the last buffered sample at or before `t_ns`; true if a
    /// sample's prediction was not finite (and passed without it).
    fn predict_horizon_to(&mut self, t_ns: u64) -> bool {
        let n = self.due_by(t_ns);
        let samples = self.buffer.range(..n);
        let dropped = self
            .model
            .predict_on(&mut self.delayed, &mut self.covariance, samples);
        self.pass(n);
        dropped
    }

    /// Queues a barometer sample, fused when the delayed horizon reaches its time. Without a
    /// barometer in the configuration, or measured before the horizon, after the newest IMU
    /// sample or before a sample queued already, it is counted as not fused.
    pub fn push_baro(&mut self, sample: &BaroSample) {
        let fused = self.model.cfg.baro.is_some();
        if !self.queue(Aid::Baro(*sample), fused) {
            self.baro_counts.not_fused += 1;
        }
    }

    /// Queues a magnetometer sample, as [`Self::push_baro`] a barometer's.
    pub fn push_mag(&mut self, sample: &MagSample) {
        let fused = self.model.cfg.mag.is_some();
        if !self.queue(Aid::Mag(*sample), fused) {
            self.mag_counts.not_fused += 1;
        }
    }

    /// Queues `aid` if the filter `fuses` its sensor and it is measured within the buffer,
    /// at or after the queue's newest sample.
    fn queue(&mut self, aid: Aid, fuses: bool) -> bool {
        let t = aid.time_ns();
        let within = match (self.time_ns, self.delayed_ns) {
            (Some(now), Some(delayed)) => (delayed..=now).contains(&t),
            _ => false,
        };
        let in_order = self.aids.back().is_none_or(|a| a.time_ns() <= t);
        let queued = fuses && within && in_order;
        if queued {
            self.aids.push_back(aid);
        }
        queued
    }

    /// Fuses the queued samples measured at or before `t_ns`, each at its time (the horizon
    /// predicted there first); true if any changed the delayed state.
    fn fuse_aids_until(&mut self, t_ns: u64) -> bool {
        let mut changed = false;
        while let Some(aid) = self.aids.front().copied() {
            if aid.time_ns() > t_ns {
                break;
            }
            self.aids.pop_front();
            let dropped = self.predict_horizon_to(aid.time_ns());
            let fused = match (aid, self.model.cfg.baro, self.model.cfg.mag) {
                (Aid::Baro(b), Some(cfg), _) => self.fuse_baro(&b, &cfg),
                (Aid::Mag(m), _, Some(cfg)) => self.fuse_mag(&m, &cfg),
                // queued only where the filter fuses the sensor
                _ => false,
            };
            changed |= dropped || fused;
        }
        changed
    }

    /// One magnetometer sample fused into the delayed state (module docs); true if fused.
    fn fuse_mag(&mut self, m: &MagSample, cfg: &MagFilter) -> bool {
        let x = self.delayed;
        let field_body = x.attitude.inverse() * Vector3::from(cfg.field_world_gauss);
        let residual = m.field_gauss - field_body - x.mag_bias_gauss;
        let h = skew(&field_body); // ∂m̃/∂δθ; ∂m̃/∂δb_m = I
        let p = &self.covariance;
        // P Hᵀ: H is zero but for its attitude block and the bias's identity
        let pht: MatNx3 = p.fixed_columns::<3>(TH) * h.transpose() + p.fixed_columns::<3>(MB);
        let s = h * pht.fixed_rows::<3>(TH)
            + pht.fixed_rows::<3>(MB)
            + Matrix3::from_diagonal_element(cfg.noise_gauss * cfg.noise_gauss);
        let gate = self.model.cfg.innovation_gate_sigma;
        // written so that a NaN residual is refused too
        let within = (0..3).all(|i| residual[i].abs() <= gate * s[(i, i)].sqrt());
        let Some(s_inv) = s.try_inverse().filter(|_| within) else {
            self.mag_counts.rejected += 1;
            return false;
        };
        let k = pht * s_inv;
        let fused = self.commit_update(p - k * pht.transpose(), &(k * residual));
        if fused {
            self.mag_counts.fused += 1;
        } else {
            self.mag_counts.rejected += 1;
        }
        fused
    }

    /// The delayed state corrected by `dx` with its updated covariance `p` (injected and
    /// reset by [`inject`]); false, and the filter unchanged, if that is not finite.
    fn commit_update(&mut self, mut p: MatN, dx: &SMatrix<f64, N, 1>) -> bool {
        let mut x = self.delayed;
        if !inject(&mut x, &mut p, dx) {
            return false;
        }
        self.delayed = x;
        self.covariance = p;
        true
    }

    /// One barometer sample fused into the delayed state (module docs): the first one sets
    /// the offset, and so does the first after [`BARO_RESTART_AFTER_NS`] of refused ones; the
    /// others update the height and the offset; true if fused.
    fn fuse_baro(&mut self, b: &BaroSample, cfg: &BaroFilter) -> bool {
        let r = cfg.noise_m * cfg.noise_m;
        let h = b.pressure_altitude_m;
        if !h.is_finite() {
            self.baro_counts.rejected += 1;
            return false;
        }
        let refused_long = self
            .baro_refused_since_ns
            .is_some_and(|t0| b.time_ns >= t0.saturating_add(BARO_RESTART_AFTER_NS));
        if self.baro_started && refused_long {
            self.baro_started = false;
            self.baro_counts.restarts += 1;
        }
        let p = &mut self.covariance;
        if !self.baro_started {
            self.delayed.baro_offset_m = h - self.delayed.position_m.z;
            // δo_b = −δp_z − n: the height's row and column negated, its variance plus R
            let row = -p.row(Z).into_owned();
            p.set_row(OB, &row);
            p.set_column(OB, &row.transpose());
            p[(OB, OB)] = p[(Z, Z)] + r;
            self.baro_started = true;
            self.baro_refused_since_ns = None;
            self.baro_counts.fused += 1;
            return true;
        }
        let residual = h - self.delayed.position_m.z - self.delayed.baro_offset_m;
        // H = e_z + e_ob: P Hᵀ the sum of the two columns, H P Hᵀ the sum of its two rows
        let pht: SMatrix<f64, N, 1> = p.column(Z) + p.column(OB);
        let s = pht[Z] + pht[OB] + r;
        let gate = self.model.cfg.innovation_gate_sigma;
        // written so that a NaN is refused too
        if !(s > 0.0 && residual.abs() <= gate * s.sqrt()) {
            self.refuse_baro(b.time_ns);
            return false;
        }
        let k = pht / s;
        let pn = *p - k * pht.transpose();
        let fused = self.commit_update(pn, &(k * residual));
        if fused {
            self.baro_counts.fused += 1;
            self.baro_refused_since_ns = None;
        } else {
            self.refuse_baro(b.time_ns);
        }
        fused
    }

    /// A barometer sample measured at `t_ns` refused: counted, and the time since which its
    /// samples are refused started if it is not running.
    fn refuse_baro(&mut self, t_ns: u64) {
        self.baro_counts.rejected += 1;
        self.baro_refused_since_ns.get_or_insert(t_ns);
    }

    /// How many buffered samples are at or before `t_ns`.
    fn due_by(&self, t_ns: u64) -> usize {
        self.buffer
            .iter()
            .take_while(|(imu, _)| imu.time_ns <= t_ns)
            .count()
    }

    /// Makes `(x, p)`, predicted on the first `n` buffered samples, the delayed horizon's
    /// state; those samples leave the buffer.
    fn commit(&mut self, n: usize, x: Nominal, p: MatN) {
        self.pass(n);
        self.delayed = x;
        self.covariance = p;
    }

    /// The first `n` buffered samples leave the buffer: the horizon is at the last of them.
    fn pass(&mut self, n: usize) {
        if let Some((imu, _)) = self.buffer.drain(..n).next_back() {
            self.delayed_ns = Some(imu.time_ns);
        }
    }

    /// The output predictor from the delayed state over the buffered samples (after the
    /// delayed state changed other than by a prediction: a fix, a reset).
    fn carry_output(&mut self) {
        let mut out = self.delayed;
        for (imu, dt_s) in &self.buffer {
            self.model.propagate_nominal(&mut out, imu, *dt_s);
        }
        self.output = out;
    }

    /// Fuses `fix` at the time it was measured: into the state of the last IMU sample at or
    /// before then, the delayed horizon moved there, and the output predictor carried again.
    pub fn fuse(&mut self, fix: &FixSample) -> FuseStatus {
        let (Some(now), Some(delayed_ns)) = (self.time_ns, self.delayed_ns) else {
            return FuseStatus::TooOld;
        };
        if fix.measured_ns > now {
            return FuseStatus::FromTheFuture;
        }
        if fix.measured_ns < delayed_ns {
            return FuseStatus::TooOld;
        }
        // the barometer's and magnetometer's samples measured before the fix first, each at
        // its time; the output predictor is carried once, after the fix (or here, if the fix
        // changed nothing)
        let aids_fused = self.fuse_aids_until(fix.measured_ns);
        let status = self.fuse_at_horizon(fix);
        if aids_fused && !matches!(status, FuseStatus::Fused | FuseStatus::Reset) {
            self.carry_output();
        }
        status
    }

    /// [`Self::fuse`] of a fix measured within the buffer: the state at the measurement,
    /// committed only if the fix is fused (a refused fix leaves the filter as it was, its
    /// horizon too), and the output predictor carried if it is.
    fn fuse_at_horizon(&mut self, fix: &FixSample) -> FuseStatus {
        let n = self.due_by(fix.measured_ns);
        let (mut x, mut p) = (self.delayed, self.covariance);
        self.model
            .predict_on(&mut x, &mut p, self.buffer.range(..n));
        let at_fix = (x, p);
        if !self.update(&mut x, &mut p, fix) {
            self.rejected_in_a_row += 1;
            if self.rejected_in_a_row < RESET_AFTER_REJECTED {
                return FuseStatus::Rejected;
            }
            self.commit(n, at_fix.0, at_fix.1);
            return self.reset_to(fix);
        }
        self.rejected_in_a_row = 0;
        self.commit(n, x, p);
        self.carry_output();
        FuseStatus::Fused
    }

    /// Resets the filter to `fix`, at the delayed horizon (its measurement time): the
    /// position moved by the fix's residual (and the velocity and attitude set to the fix's
    /// where it has them), their covariance the fix's (the velocity's the initial one
    /// without), every cross term dropped, the output predictor carried again. A non-finite
    /// fix changes nothing (`Rejected`).
    fn reset_to(&mut self, fix: &FixSample) -> FuseStatus {
        let at_fix = &self.delayed;
        let shift = fix.position_m - at_fix.position_m - at_fix.fix_error_m;
        if !finite(&shift) || !finite(&fix.position_sigma_m) {
            return FuseStatus::Rejected;
        }
        let sq = |x: f64| x * x;
        let mut diag: SMatrix<f64, N, 1> = self.covariance.diagonal();
        self.delayed.position_m += shift;
        for i in 0..3 {
            diag[P + i] = sq(fix.position_sigma_m[i]);
            diag[V + i] = sq(self.model.cfg.initial_velocity_sigma_m_s);
        }
        if let Some((v, s)) = fix.velocity.filter(|(v, s)| finite(v) && s.is_finite()) {
            self.delayed.velocity_m_s = v;
            diag.fixed_rows_mut::<3>(V).fill(sq(s));
        }
        if let Some((q, s)) = fix
            .attitude
            .filter(|(q, s)| finite(q.as_vector()) && s.is_finite())
        {
            self.delayed.attitude = q;
            diag.fixed_rows_mut::<3>(TH).fill(sq(s));
        }
        // the barometer's offset is set again by its next sample, against the new height
        diag[OB] = 0.0;
        self.delayed.baro_offset_m = 0.0;
        self.baro_started = false;
        self.baro_refused_since_ns = None;
        self.covariance = MatN::from_diagonal(&diag);
        self.carry_output();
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
        let mut pn = *p - k * pht.transpose();
        let mut xn = *x;
        if !inject(&mut xn, &mut pn, &dx) {
            return false;
        }
        *x = xn;
        *p = pn;
        true
    }
}

/// The error `dx` injected into `x` (eq. 282–283) and the updated covariance `p` reset
/// (eq. 285–287) and made symmetric, in place; `false` (the two then unusable) if anything is
/// not finite.
fn inject(x: &mut Nominal, p: &mut MatN, dx: &SMatrix<f64, N, 1>) -> bool {
    let dth = Vector3::new(dx[TH], dx[TH + 1], dx[TH + 2]);
    *x = Nominal {
        position_m: x.position_m + dx.fixed_rows::<3>(P),
        velocity_m_s: x.velocity_m_s + dx.fixed_rows::<3>(V),
        attitude: x.attitude * UnitQuaternion::from_scaled_axis(dth),
        accel_bias_m_s2: x.accel_bias_m_s2 + dx.fixed_rows::<3>(BA),
        gyro_bias_rad_s: x.gyro_bias_rad_s + dx.fixed_rows::<3>(BG),
        fix_error_m: x.fix_error_m + dx.fixed_rows::<3>(EF),
        baro_offset_m: x.baro_offset_m + dx[OB],
        mag_bias_gauss: x.mag_bias_gauss + dx.fixed_rows::<3>(MB),
    };
    // reset (eq. 285–287): G = diag(I, I, I − [½ δθ]ₓ, I, I, I, 1, I), so G P Gᵀ changes the
    // attitude's block row and column only
    let g = Matrix3::identity() - skew(&(0.5 * dth));
    let rows = g * p.fixed_rows::<3>(TH);
    p.fixed_rows_mut::<3>(TH).copy_from(&rows);
    let cols = p.fixed_columns::<3>(TH) * g.transpose();
    p.fixed_columns_mut::<3>(TH).copy_from(&cols);
    *p = 0.5 * (*p + p.transpose());
    finite(p)
        && finite(&x.position_m)
        && finite(&x.velocity_m_s)
        && x.baro_offset_m.is_finite()
        && finite(&x.mag_bias_gauss)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The prediction's covariance by columns equals the dense `F P Fᵀ + Q`, with `F` built
    /// whole from the module docs' blocks.
    #[test]
    fn the_covariance_prediction_is_f_p_ft_plus_q() {
        for correlated in [false, true] {
            let mut cfg = EstimatorConfig::for_sensors(
                &sensors::ImuConfig::PX4_SITL,
                &sensors::FixConfig::profile(sensors::FixProfile::Gnss),
                Some(BaroFilter::for_sensor(
                    &sensors::BaroConfig::PX4_SITL,
                    sensors::baro::PX4_SITL_HOME_ALTITUDE_M,
                )),
                Some(MagFilter::for_sensor(
                    &sensors::MagConfig::PX4_SITL,
                    50.0,
                    0.01,
                )),
            );
            if !correlated {
                cfg.fix_correlated_sigma_m = [0.0, 0.0];
            }
            let filter = Eskf::new(&cfg, 9.81, start());
            let (model, x0) = (filter.model, filter.delayed);
            // a symmetric positive definite P, its fix block zero without a correlated error
            let a = MatN::from_fn(|i, j| ((i * 7 + j * 3) % 11) as f64 * 0.01 - 0.05);
            let mut p0 = a * a.transpose() + MatN::identity() * 0.1;
            if !correlated {
                p0.fixed_rows_mut::<3>(EF).fill(0.0);
                p0.fixed_columns_mut::<3>(EF).fill(0.0);
            }
            let imu = ImuSample {
                time_ns: 1_000_000,
                accel_m_s2: Vector3::new(0.4, -0.3, 9.9),
                gyro_rad_s: Vector3::new(0.2, -0.5, 0.9),
            };
            let dt = 1e-3;
            let (mut x, mut p) = (x0, p0);
            model.propagate(&mut x, &mut p, &imu, dt);

            let r = x0.attitude.to_rotation_matrix().into_inner();
            let f_b = imu.accel_m_s2 - x0.accel_bias_m_s2;
            let w_b = imu.gyro_rad_s - x0.gyro_bias_rad_s;
            let dq = UnitQuaternion::from_scaled_axis(w_b * dt);
            let phi = (-dt / cfg.fix_correlation_time_s).exp();
            let mut f = MatN::identity();
            let i3 = Matrix3::identity();
            f.fixed_view_mut::<3, 3>(P, V).copy_from(&(i3 * dt));
            f.fixed_view_mut::<3, 3>(V, TH)
                .copy_from(&(-r * skew(&f_b) * dt));
            f.fixed_view_mut::<3, 3>(V, BA).copy_from(&(-r * dt));
            f.fixed_view_mut::<3, 3>(TH, TH)
                .copy_from(&dq.to_rotation_matrix().into_inner().transpose());
            f.fixed_view_mut::<3, 3>(TH, BG).copy_from(&(-i3 * dt));
            if correlated {
                f.fixed_view_mut::<3, 3>(EF, EF).copy_from(&(i3 * phi));
            }
            let mut q = MatN::zeros();
            let c = &cfg.imu;
            let sq = |v: f64| v * v;
            let fix_sigma = cfg.fix_correlated_sigma_m();
            for i in 0..3 {
                q[(V + i, V + i)] = sq(c.accel_noise_density_m_s2_sqrt_hz) * dt;
                q[(TH + i, TH + i)] = sq(c.gyro_noise_density_rad_s_sqrt_hz) * dt;
                q[(BA + i, BA + i)] = sq(c.accel_bias_random_walk_m_s3_sqrt_hz) * dt;
                q[(BG + i, BG + i)] = sq(c.gyro_bias_random_walk_rad_s2_sqrt_hz) * dt;
                q[(EF + i, EF + i)] = sq(fix_sigma[i]) * (1.0 - phi * phi);
            }
            q[(OB, OB)] = sq(cfg.baro.map_or(0.0, |b| b.offset_random_walk_m_sqrt_s)) * dt;
            let mag_walk = cfg.mag.map_or(0.0, |m| m.bias_random_walk_gauss_s_sqrt_hz);
            for i in 0..3 {
                q[(MB + i, MB + i)] = sq(mag_walk) * dt;
            }
            let dense = f * p0 * f.transpose() + q;
            let err = (p - dense).abs().max();
            assert!(err < 1e-15, "correlated {correlated}: {err:e}");
        }
    }

    /// A state in flight: tilted, moving, with biases.
    fn start() -> Nominal {
        Nominal {
            position_m: Vector3::new(1.0, 2.0, 3.0),
            velocity_m_s: Vector3::new(0.3, -0.2, 0.1),
            attitude: UnitQuaternion::from_euler_angles(0.1, -0.2, 0.7),
            accel_bias_m_s2: Vector3::new(0.01, -0.02, 0.03),
            gyro_bias_rad_s: Vector3::new(-0.001, 0.002, 0.003),
            fix_error_m: Vector3::zeros(),
            baro_offset_m: 0.0,
            mag_bias_gauss: Vector3::zeros(),
        }
    }
}

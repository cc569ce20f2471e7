//! The air around the vehicle (`[air]`) and the drag it exerts (`[drag]`): a mean wind,
//! 1-cosine gusts and Dryden turbulence as an air velocity in the world frame, and linear
//! rotor plus quadratic body drag on the air-relative velocity.
//!
//! Dryden turbulence (MIL-F-8785C; MIL-HDBK-1797) is written here because no well-kept Rust
//! crate has it. Its one-sided spectra in temporal frequency `ω` \[rad/s\], for airspeed `V`,
//! are
//!
//! ```text
//! Φ_u(ω) = σ_u² (2 L_u / (π V)) / (1 + (L_u ω / V)²)
//! Φ_v(ω) = σ_v² (L_v / (π V)) (1 + 3 (L_v ω / V)²) / (1 + (L_v ω / V)²)²      (w: the same)
//! ```
//!
//! each integrating to `σ²`. The shaping filters `√(2L/πV) / (1 + (L/V) s)` and
//! `√(L/πV) (1 + √3 (L/V) s) / (1 + (L/V) s)²` are sampled exactly, not by Euler steps: each
//! is a linear system `ẋ = A x + B n`, `y = C x` driven by white noise, whose exact
//! discretisation over `dt` is `x⁺ = e^{A dt} x + e`, `e ~ N(0, Q_d)`,
//! `Q_d = ∫₀^dt e^{Aτ} B Bᵀ e^{Aᵀτ} dτ` (Van Loan's matrix exponential). The output is scaled so
//! that its stationary variance is `σ²` exactly, and the filter starts in its stationary
//! distribution, so the statistics hold from t = 0. Seeded: the same seed gives the same air.

use nalgebra::{Matrix2, Matrix4, Vector2, Vector3};
use sensors::noise::Gaussian;

use rig::config::{AirConfig, DragConfig, Gust, Turbulence};

/// One Dryden axis: a sampled linear shaping filter (first or second order).
#[derive(Debug, Clone)]
struct Shaper {
    /// State transition over the sampling period.
    ad: Matrix2<f64>,
    /// Cholesky factor of the discrete noise covariance.
    noise: Matrix2<f64>,
    /// Output row, scaled to the intensity.
    c: Vector2<f64>,
    x: Vector2<f64>,
    dt_s: f64,
}

/// Lower Cholesky factor of a 2 × 2 covariance (zero where it is not positive).
fn chol2(p: &Matrix2<f64>) -> Matrix2<f64> {
    let l11 = p[(0, 0)].max(0.0).sqrt();
    let l21 = if l11 > 0.0 { p[(1, 0)] / l11 } else { 0.0 };
    let l22 = (p[(1, 1)] - l21 * l21).max(0.0).sqrt();
    Matrix2::new(l11, 0.0, l21, l22)
}

impl Shaper {
    /// The filter of one axis: `second_order` false for `u`, true for `v` and `w`; intensity
    /// `sigma`, scale length `l`, airspeed `v`, sampling period `dt`.
    fn new(second_order: bool, sigma: f64, l: f64, v: f64, dt: f64, rng: &mut Gaussian) -> Self {
        let tau = l / v;
        // ẋ = A x + B n with n unit white noise; y = C x (any gain: rescaled below).
        let (a, b, c) = if second_order {
            // (1 + √3 τ s) / (1 + τ s)²: x1' = x2, x2' = (−x1 − 2τ x2 + n) / τ²
            (
                Matrix2::new(0.0, 1.0, -1.0 / (tau * tau), -2.0 / tau),
                Vector2::new(0.0, 1.0 / (tau * tau)),
                Vector2::new(1.0, 3f64.sqrt() * tau),
            )
        } else {
            // 1 / (1 + τ s); the second state is unused and stays 0
            (
                Matrix2::new(-1.0 / tau, 0.0, 0.0, -1.0),
                Vector2::new(1.0 / tau, 0.0),
                Vector2::new(1.0, 0.0),
            )
        };
        // Van Loan: exp([[−A, B Bᵀ], [0, Aᵀ]] dt) = [[·, Ad⁻¹ Qd], [0, Adᵀ]]
        let bbt = b * b.transpose();
        let mut m = Matrix4::<f64>::zeros();
        m.fixed_view_mut::<2, 2>(0, 0).copy_from(&(-a * dt));
        m.fixed_view_mut::<2, 2>(0, 2).copy_from(&(bbt * dt));
        m.fixed_view_mut::<2, 2>(2, 2)
            .copy_from(&(a.transpose() * dt));
        let e = m.exp();
        let ad = e.fixed_view::<2, 2>(2, 2).transpose();
        let qd = ad * e.fixed_view::<2, 2>(0, 2);
        let qd = (qd + qd.transpose()) * 0.5;
        // Stationary covariance P = Σ_k Ad^k Qd Ad^kᵀ (= Ad P Adᵀ + Qd), summed by doubling.
        let (mut p, mut phi) = (qd, ad);
        for _ in 0..64 {
            p += phi * p * phi.transpose();
            phi *= phi;
        }
        let var = (c.transpose() * p * c)[(0, 0)];
        let gain = if var > 0.0 { sigma / var.sqrt() } else { 0.0 };
        let start = chol2(&p) * Vector2::new(rng.sample(), rng.sample());
        Self {
            ad,
            noise: chol2(&qd),
            c: c * gain,
            x: start,
            dt_s: dt,
        }
    }

    fn value(&self) -> f64 {
        self.c.dot(&self.x)
    }

    fn advance(&mut self, rng: &mut Gaussian) {
        let n = Vector2::new(rng.sample(), rng.sample());
        self.x = self.ad * self.x + self.noise * n;
    }
}

/// Dryden turbulence, sampled at the plant's step.
#[derive(Debug, Clone)]
pub struct Dryden {
    axes: [Shaper; 3],
    /// Unit vector of the mean wind's horizontal direction (the `u` axis).
    along: Vector3<f64>,
    rng: Gaussian,
}

impl Dryden {
    /// Turbulence of intensities `sigma`, scale lengths `l`, carried by a mean wind of
    /// horizontal speed `v` in direction `along`, sampled every `dt_s`, from `seed`.
    pub fn new(
        sigma: [f64; 3],
        l: [f64; 3],
        v: f64,
        along: Vector3<f64>,
        dt_s: f64,
        seed: u64,
    ) -> Self {
        let mut rng = Gaussian::new(seed);
        let axes = [
            Shaper::new(false, sigma[0], l[0], v, dt_s, &mut rng),
            Shaper::new(true, sigma[1], l[1], v, dt_s, &mut rng),
            Shaper::new(true, sigma[2], l[2], v, dt_s, &mut rng),
        ];
        Self { axes, along, rng }
    }

    /// `u`, `v`, `w` now \[m/s\].
    pub fn components(&self) -> [f64; 3] {
        [
            self.axes[0].value(),
            self.axes[1].value(),
            self.axes[2].value(),
        ]
    }

    /// The turbulence now, world frame \[m/s\].
    pub fn velocity_m_s(&self) -> Vector3<f64> {
        let [u, v, w] = self.components();
        let across = Vector3::z().cross(&self.along);
        self.along * u + across * v + Vector3::z() * w
    }

    /// One sampling period on.
    pub fn advance(&mut self) {
        for a in &mut self.axes {
            a.advance(&mut self.rng);
        }
    }

    /// Its sampling period \[s\].
    pub fn dt_s(&self) -> f64 {
        self.axes[0].dt_s
    }
}

/// The air around the vehicle: mean + gusts (analytic in time) + turbulence (sampled).
#[derive(Debug, Clone)]
pub struct Air {
    mean: Vector3<f64>,
    gusts: Vec<Gust>,
    turbulence: Option<Dryden>,
}

impl Air {
    /// Still air.
    pub fn still() -> Self {
        Self {
            mean: Vector3::zeros(),
            gusts: Vec::new(),
            turbulence: None,
        }
    }

    /// The air of `[air]`, its turbulence sampled every `dt_s` (the plant's step).
    pub fn new(cfg: &AirConfig, dt_s: f64) -> Self {
        let mean = Vector3::from(cfg.mean_m_s);
        let turbulence = cfg.turbulence.map(|t| match t {
            Turbulence::Dryden {
                intensity_m_s,
                scale_length_m,
                seed,
            } => {
                let v = cfg.mean_speed_m_s().max(0.5);
                let along = Vector3::new(mean.x, mean.y, 0.0) / v;
                Dryden::new(intensity_m_s, scale_length_m, v, along, dt_s, seed)
            }
        });
        Self {
            mean,
            gusts: cfg.gusts.clone(),
            turbulence,
        }
    }

    /// The air velocity at `t_s`, world frame \[m/s\] (turbulence: its current sample).
    pub fn velocity_m_s(&self, t_s: f64) -> Vector3<f64> {
        let mut v = self.mean;
        for g in &self.gusts {
            let x = (t_s - g.start_s) / g.duration_s;
            if (0.0..=1.0).contains(&x) {
                let k = 0.5 * (1.0 - (std::f64::consts::TAU * x).cos());
                v += Vector3::from(g.peak_m_s) * k;
            }
        }
        if let Some(t) = &self.turbulence {
            v += t.velocity_m_s();
        }
        v
    }

    /// The turbulence one plant step on.
    pub fn advance(&mut self) {
        if let Some(t) = &mut self.turbulence {
            t.advance();
        }
    }
}

/// Drag on the air-relative velocity (`[drag]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Drag {
    /// Linear drag along body x, y, z \[N s/m\].
    pub rotor_n_s_m: Vector3<f64>,
    /// Quadratic drag \[N s²/m²\].
    pub body_n_s2_m2: f64,
}

impl Drag {
    /// No drag.
    pub fn none() -> Self {
        Self {
            rotor_n_s_m: Vector3::zeros(),
            body_n_s2_m2: 0.0,
        }
    }

    /// The drag of `[drag]`.
    pub fn new(cfg: &DragConfig) -> Self {
        Self {
            rotor_n_s_m: Vector3::from(cfg.rotor_n_s_m),
            body_n_s2_m2: cfg.body_n_s2_m2,
        }
    }

    /// True if it exerts no force whatever the air.
    pub fn is_none(&self) -> bool {
        self.rotor_n_s_m == Vector3::zeros() && self.body_n_s2_m2 == 0.0
    }

    /// The drag force, world frame \[N\], on a body of attitude `r` (body → world) moving at
    /// `v_rel` relative to the air (world frame).
    pub fn force_n(&self, r: &nalgebra::UnitQuaternion<f64>, v_rel: &Vector3<f64>) -> Vector3<f64> {
        let body = r.inverse() * v_rel;
        let linear = r * (-self.rotor_n_s_m.component_mul(&body));
        linear - v_rel * (self.body_n_s2_m2 * v_rel.norm())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One-sided Dryden spectra \[(m/s)² per rad/s\].
    fn phi(second_order: bool, sigma: f64, l: f64, v: f64, w: f64) -> f64 {
        let x = l * w / v;
        if second_order {
            sigma * sigma * l / (std::f64::consts::PI * v) * (1.0 + 3.0 * x * x)
                / (1.0 + x * x).powi(2)
        } else {
            sigma * sigma * 2.0 * l / (std::f64::consts::PI * v) / (1.0 + x * x)
        }
    }

    /// Welch estimate (Hann windows, no overlap) of the one-sided spectrum at `w` \[rad/s\].
    fn welch(x: &[f64], dt: f64, seg: usize, w: f64) -> f64 {
        let win: Vec<f64> = (0..seg)
            .map(|n| 0.5 - 0.5 * (std::f64::consts::TAU * n as f64 / seg as f64).cos())
            .collect();
        let s2: f64 = win.iter().map(|v| v * v).sum();
        let (mut acc, mut count) = (0.0, 0);
        for chunk in x.chunks_exact(seg) {
            let mean = chunk.iter().sum::<f64>() / seg as f64;
            let (mut re, mut im) = (0.0, 0.0);
            for (n, (v, h)) in chunk.iter().zip(&win).enumerate() {
                let (s, c) = (w * n as f64 * dt).sin_cos();
                re += (v - mean) * h * c;
                im -= (v - mean) * h * s;
            }
            acc += dt * (re * re + im * im) / (std::f64::consts::PI * s2);
            count += 1;
        }
        acc / f64::from(count)
    }

    #[test]
    fn dryden_spectra_and_variances_match_the_model() {
        // GIVEN intensities, scale lengths and a mean wind speed; 2^20 samples at 50 Hz
        let (sigma, l, v, dt) = ([1.5, 1.0, 0.7], [40.0, 30.0, 10.0], 8.0, 0.02);
        let mut d = Dryden::new(sigma, l, v, Vector3::x(), dt, 2026);
        let n = 1 << 20;
        let mut series = [
            Vec::with_capacity(n),
            Vec::with_capacity(n),
            Vec::with_capacity(n),
        ];
        for _ in 0..n {
            for (s, c) in series.iter_mut().zip(d.components()) {
                s.push(c);
            }
            d.advance();
        }
        for axis in 0..3 {
            // THEN the variance is the set intensity squared (within 6 %: about 5000
            // correlation times in the record)
            let x = &series[axis];
            let mean = x.iter().sum::<f64>() / n as f64;
            let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
            let want = sigma[axis] * sigma[axis];
            assert!(
                (var / want - 1.0).abs() < 0.06,
                "axis {axis}: variance {var}, σ² {want}"
            );
            // AND the spectrum follows the Dryden form in the band the record resolves
            // (from 8 bins above zero to a tenth of Nyquist), each point within 20 %, their
            // mean ratio within 5 % (256 averaged segments)
            let seg = 4096;
            let w_lo = 8.0 * std::f64::consts::TAU / (seg as f64 * dt);
            let w_hi = 0.1 * std::f64::consts::PI / dt;
            let mut ratios = Vec::new();
            for k in 0..12 {
                let w = w_lo * (w_hi / w_lo).powf(k as f64 / 11.0);
                let est = welch(x, dt, seg, w);
                let model = phi(axis > 0, sigma[axis], l[axis], v, w);
                let r = est / model;
                assert!(
                    (r - 1.0).abs() < 0.2,
                    "axis {axis} ω {w:.3}: {est} vs {model}"
                );
                ratios.push(r);
            }
            let mean_ratio = ratios.iter().sum::<f64>() / ratios.len() as f64;
            eprintln!(
                "Dryden axis {axis}: variance / σ² {:.3}; spectrum / model over ω ∈ [{w_lo:.3}, {w_hi:.3}] rad/s: mean {mean_ratio:.3}, min {:.3}, max {:.3}",
                var / want,
                ratios.iter().copied().fold(f64::MAX, f64::min),
                ratios.iter().copied().fold(f64::MIN, f64::max)
            );
            assert!(
                (mean_ratio - 1.0).abs() < 0.05,
                "axis {axis}: mean ratio {mean_ratio}"
            );
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_air_and_another_seed_other_air() {
        let run = |seed| {
            let mut d = Dryden::new([1.0; 3], [20.0; 3], 5.0, Vector3::x(), 0.001, seed);
            (0..5000)
                .map(|_| {
                    d.advance();
                    d.velocity_m_s()
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
    }

    #[test]
    fn a_gust_rises_and_falls_as_one_minus_cosine_on_the_mean() {
        let air = Air::new(
            &AirConfig {
                mean_m_s: [2.0, 0.0, 0.0],
                gusts: vec![Gust {
                    start_s: 1.0,
                    duration_s: 2.0,
                    peak_m_s: [0.0, 4.0, 0.0],
                }],
                turbulence: None,
            },
            0.001,
        );
        assert_eq!(air.velocity_m_s(0.5), Vector3::new(2.0, 0.0, 0.0));
        assert!((air.velocity_m_s(2.0) - Vector3::new(2.0, 4.0, 0.0)).norm() < 1e-12);
        assert!((air.velocity_m_s(1.5) - Vector3::new(2.0, 2.0, 0.0)).norm() < 1e-12);
        assert_eq!(air.velocity_m_s(3.5), Vector3::new(2.0, 0.0, 0.0));
    }

    #[test]
    fn drag_opposes_the_air_relative_velocity_in_body_axes() {
        let d = Drag {
            rotor_n_s_m: Vector3::new(0.3, 0.3, 0.0),
            body_n_s2_m2: 0.1,
        };
        let level = nalgebra::UnitQuaternion::identity();
        let f = d.force_n(&level, &Vector3::new(2.0, 0.0, 0.0));
        assert!((f - Vector3::new(-0.6 - 0.4, 0.0, 0.0)).norm() < 1e-12);
        // rolled 90°: body y is world z, so a world-z flow meets the body-y coefficient
        let rolled =
            nalgebra::UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        let f = d.force_n(&rolled, &Vector3::new(0.0, 0.0, 1.0));
        assert!(
            (f - Vector3::new(0.0, 0.0, -0.3 - 0.1)).norm() < 1e-12,
            "{f}"
        );
    }
}

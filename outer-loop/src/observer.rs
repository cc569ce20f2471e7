//! Disturbance observer of the offset-free MPC: a filter on the translational model
//! (position, velocity, external acceleration per world axis) that estimates the force the
//! model does not explain — wind, thrust-model error, mass error — from the measured state
//! and the thrust the outer loop commanded, and, when the measurements are noisy, the
//! position and velocity the MPC starts its prediction from.
//!
//! # Model (eq. 17 of the paper plus an unknown input)
//! Per world axis `a`, over one outer period `Δt` with the thrust `U1` held along the body
//! z axis `z̄` (the mean of the axes measured at both ends, as in [`crate::psmc`]):
//! ```text
//!   p⁺ = p + Δt v + ½ Δt² (α_a + d_a + w_a)     α = U1 z̄ / m − g e3   (known)
//!   v⁺ = v + Δt (α_a + d_a + w_a)
//!   d⁺ = d + w_d                                  (a random walk)
//!   y  = (p, v) + n,   n ~ N(0, diag(σ_p², σ_v²))
//! ```
//! `d` is the external acceleration (force / mass, m/s²); `w_a ~ N(0, σ_a²)` is the
//! acceleration the model does not explain within a step (the attitude loop's lag, the
//! mean axis `z̄`), `w_d ~ N(0, q_d)` the force's change. The observer is the Kalman filter
//! of this model (ETH ASL's `mav_linear_mpc` disturbance observer has the same structure).
//!
//! # Exact state: a first-order filter on `d`
//! With the state measured exactly (`σ_p = σ_v = 0`, the rig's truth) the filter is
//! deadbeat on position and velocity, and the velocity's innovation measures `d + w_a`.
//! The Kalman gain on `d` is then the steady-state gain `ℓ` of a random walk seen in white
//! noise, `ℓ = P⁻ / (P⁻ + σ_a²)` with `P⁻ = P + q_d`; it is fixed by the ratio
//! `r = q_d / σ_a² = ℓ² / (1 − ℓ)`. The observer is parametrised by the time constant `T_d`
//! of its error decay on exact state, `ℓ = 1 − exp(−Δt / T_d)`, so that
//! ```text
//!   v̂⁺ = v_k + Δt (α + d̂)                 (prediction from the last measurement)
//!   d̂ ← d̂ + ℓ (v_{k+1} − v̂⁺) / Δt
//! ```
//! and the estimation error decays as `(1 − ℓ)ᵏ = exp(−k Δt / T_d)`. That filter runs, as
//! written, whenever the measurement noise is zero.
//!
//! # Noisy state: the Kalman filter
//! With `σ_p` or `σ_v` above zero (the `[sensing]` the loop is told) the same model with
//! the same `r` runs as a 3-state Kalman filter per axis, `σ_a` (`model_noise_m_s2`) setting
//! the absolute scale of the process noise against the measurement noise. Velocity noise
//! then no longer enters the force estimate amplified by `ℓ / Δt` (σ_v = 5 cm/s gave
//! about 1 m/s² at 50 Hz with the deadbeat filter), and the filter's position and velocity,
//! not the raw measurements, are what the MPC plans from.
//!
//! Part of `d` is the model's own error on the thrust: with the vehicle's mass or thrust
//! coefficient off by a fraction `δ`, the force it misses is `δ α`, and it moves whenever the
//! command does, far faster than any wind. A random walk sized for the wind lags it, and in
//! a 5 m transient at 1.2 times the model's mass the lagging force made the MPC swing the
//! tilt by ±1 rad (0.43 m off the helix). The force's process noise therefore grows, for
//! the step, by `(κ Δα_a)²`, `Δα` being the change of the known acceleration since the last
//! step and `κ` (`thrust_gain_uncertainty`) the bound on `|δ|`: in steady flight it adds
//! nothing, in a manoeuvre it lets the filter follow the thrust's error (an input-dependent
//! process noise, as for multiplicative input uncertainty).
//!
//! # Every state, not one in twenty
//! The loop is given a state at the plant's rate (1 kHz) and steps at its own (50 Hz). With
//! a noisy state the observer measures the mean of the states received since its last step
//! ([`DisturbanceObserver::observe`]), as a sensor driver averages the samples of its
//! period for a slower consumer (an integrate-and-dump decimation filter), instead of the
//! one it steps on. The `[sensing]` noise is white, so the mean of `n` samples has
//! `σ / √n`: 4.5 mm and 1.1 cm/s instead of 2 cm and 5 cm/s at 20 samples. On a path whose
//! acceleration varies slowly against the period, the mean of the samples is the state at
//! their mean time (the error is `½ a var(t)`, 0.03 mm at 2 m/s² over 20 ms), so the filter
//! steps from one window's mean time to the next and the window's age is carried to now
//! with the delay below. With no state observed (a caller that only steps) the step's own
//! input is the measurement, as before. On exact state the observer keeps the state it
//! steps on: the mean would only make it older.
//!
//! # Late state: carried to now
//! A state `τ` old (the `[sensing]` delay, plus the window's age) is filtered at its own
//! time, and what the MPC plans from is carried to now under the acceleration being
//! applied, the thrust last commanded along the measured axis plus the estimated force (PX4
//! EKF2's output predictor does the same from its delayed horizon): `p + τ v + ½ τ² a`,
//! `v + τ a`. Without it a 4 ms old state at 3.6 m/s puts the vehicle 14 mm ahead of the
//! reference it holds.

use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use serde::Deserialize;

use crate::config::{ConfigError, in_range};
use crate::law::LawTable;
use crate::types::StateSensing;

/// `[outer.observer]`: the disturbance observer of [`crate::observer`].
#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ObserverConfig {
    /// Time constant T_d of the estimate's error decay, s, [0.01, 10]; a force that varies
    /// is followed with a lag of about T_d.
    pub time_constant_s: f64,
    /// Bound on each axis of the estimated external acceleration, m/s², (0, 100].
    pub limit_m_s2: f64,
    /// σ_a: the acceleration the model does not explain within a step, m/s², (0, 100]:
    /// the process noise's scale against the measurement noise when the state is noisy
    /// (unused on exact state, where `time_constant_s` alone sets the filter).
    pub model_noise_m_s2: f64,
    /// κ: relative uncertainty of the thrust's effect (the model's mass and thrust
    /// coefficient against the vehicle's), [0, 1]. With a noisy state a change `Δα` of the
    /// commanded acceleration changes the unexplained force by about `κ Δα`, and the filter's
    /// force process noise grows by that much for the step (unused on exact state).
    pub thrust_gain_uncertainty: f64,
}

impl LawTable for ObserverConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        in_range(
            "observer.time_constant_s",
            self.time_constant_s,
            0.01,
            10.0,
            false,
        )?;
        in_range("observer.limit_m_s2", self.limit_m_s2, 0.0, 100.0, true)?;
        in_range(
            "observer.model_noise_m_s2",
            self.model_noise_m_s2,
            0.0,
            100.0,
            true,
        )?;
        in_range(
            "observer.thrust_gain_uncertainty",
            self.thrust_gain_uncertainty,
            0.0,
            1.0,
            false,
        )
    }
}

/// The smallest measurement σ the Kalman filter assumes, m or m/s.
const SIGMA_FLOOR: f64 = 1e-4;

/// The observer's state: last measurement, last command and the estimate.
#[derive(Debug, Clone)]
pub struct DisturbanceObserver {
    time_constant_s: f64,
    limit_m_s2: f64,
    /// σ_a of the module docs, m/s² (unused on exact state).
    model_noise_m_s2: f64,
    /// κ of the module docs (unused on exact state).
    thrust_gain_uncertainty: f64,
    /// The known acceleration of the previous Kalman step, m/s² (for `Δα`).
    last_alpha: Option<Vector3<f64>>,
    noise: StateSensing,
    estimate: Vector3<f64>,
    last: Option<Sample>,
    /// The Kalman filter per world axis, with noisy measurements only.
    axes: Option<[AxisFilter; 3]>,
    /// The states observed since the last update (noisy measurements only).
    window: Window,
    /// Age of the last update's measurement at its step, s (the window's mean time before
    /// the state the step was on).
    last_age_s: f64,
}

/// Sums of the states observed between two updates.
#[derive(Debug, Clone, Copy, Default)]
struct Window {
    position_m: Vector3<f64>,
    velocity_m_s: Vector3<f64>,
    time_s: f64,
    last_time_s: f64,
    n: u32,
}

/// A measurement the Kalman filter takes: a mean of `n` states, `age_s` older than the
/// state the step is on.
#[derive(Debug, Clone, Copy)]
struct Measurement {
    position_m: Vector3<f64>,
    velocity_m_s: Vector3<f64>,
    n: u32,
    age_s: f64,
}

impl Window {
    /// The mean of the window (`None` if empty), and the window emptied.
    fn take(&mut self) -> Option<Measurement> {
        let w = std::mem::take(self);
        (w.n > 0).then(|| {
            let n = f64::from(w.n);
            Measurement {
                position_m: w.position_m / n,
                velocity_m_s: w.velocity_m_s / n,
                n: w.n,
                age_s: (w.last_time_s - w.time_s / n).max(0.0),
            }
        })
    }
}

/// What one step of the observer needs from the previous one.
#[derive(Debug, Clone, Copy)]
struct Sample {
    velocity_m_s: Vector3<f64>,
    body_z: Vector3<f64>,
    thrust_n: f64,
}

/// One axis's Kalman filter over (p, v, d).
#[derive(Debug, Clone, Copy)]
struct AxisFilter {
    x: Vector3<f64>,
    p: Matrix3<f64>,
}

/// What the observer makes of one measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Filtered {
    /// Position the controller plans from, m (the measurement on exact state).
    pub position_m: Vector3<f64>,
    /// Velocity the controller plans from, m/s.
    pub velocity_m_s: Vector3<f64>,
}

impl DisturbanceObserver {
    /// The observer of `cfg` for measurements with the noise `noise` (zero: exact state).
    pub fn new(cfg: &ObserverConfig, noise: StateSensing) -> Self {
        Self {
            time_constant_s: cfg.time_constant_s,
            limit_m_s2: cfg.limit_m_s2,
            model_noise_m_s2: cfg.model_noise_m_s2,
            thrust_gain_uncertainty: cfg.thrust_gain_uncertainty,
            last_alpha: None,
            noise,
            estimate: Vector3::zeros(),
            last: None,
            axes: None,
            window: Window::default(),
            last_age_s: 0.0,
        }
    }

    /// A state the loop received at `time_s` (simulated, s): every one between two updates,
    /// the one the next update is on included, in order. With a noisy state the next update
    /// measures their mean (module docs, "Every state, not one in twenty"); on exact state,
    /// or for a non-finite state, nothing happens.
    pub fn observe(&mut self, position_m: &Vector3<f64>, velocity_m_s: &Vector3<f64>, time_s: f64) {
        let finite = |v: &Vector3<f64>| v.iter().all(|x| x.is_finite());
        if self.noise.is_noise_free()
            || !(finite(position_m) && finite(velocity_m_s) && time_s.is_finite())
        {
            return;
        }
        let w = &mut self.window;
        w.position_m += position_m;
        w.velocity_m_s += velocity_m_s;
        w.time_s += time_s;
        w.last_time_s = time_s;
        w.n += 1;
    }

    /// The current estimate of the external acceleration, world frame, m/s².
    pub fn estimate(&self) -> Vector3<f64> {
        self.estimate
    }

    /// Updates the estimate with the state measured now (`position_m`, `velocity_m_s`,
    /// `body_z`), `dt_s` after the previous call, and returns the position and velocity to
    /// plan from. With a noisy state and states observed since the last call
    /// ([`Self::observe`]), their mean is the measurement instead of `position_m` and
    /// `velocity_m_s`. Call [`Self::commanded`] with the thrust commanded now before the next
    /// update. The first call only stores. Non-finite inputs leave the estimate unchanged
    /// (and are returned as they came: the controller guards its input).
    pub fn update(
        &mut self,
        position_m: &Vector3<f64>,
        velocity_m_s: &Vector3<f64>,
        body_z: &Vector3<f64>,
        mass_kg: f64,
        gravity_m_s2: f64,
        dt_s: f64,
    ) -> Filtered {
        let measured = Filtered {
            position_m: *position_m,
            velocity_m_s: *velocity_m_s,
        };
        let alpha = self.last.filter(|_| dt_s > 0.0).map(|prev| {
            let zbar = (prev.body_z + body_z).normalize();
            prev.thrust_n / mass_kg * zbar - Vector3::new(0.0, 0.0, gravity_m_s2)
        });
        let finite = |v: &Vector3<f64>| v.iter().all(|x| x.is_finite());
        let mut age_s = 0.0;
        let at_measurement = if self.noise.is_noise_free() {
            if let (Some(prev), Some(alpha)) = (self.last, alpha) {
                let v_pred = prev.velocity_m_s + dt_s * (alpha + self.estimate);
                let next = self.estimate + self.gain(dt_s) * (velocity_m_s - v_pred) / dt_s;
                if finite(&next) {
                    self.estimate = next.map(|x| x.clamp(-self.limit_m_s2, self.limit_m_s2));
                }
            }
            measured
        } else {
            let y = self.window.take().unwrap_or(Measurement {
                position_m: *position_m,
                velocity_m_s: *velocity_m_s,
                n: 1,
                age_s: 0.0,
            });
            // from the last measurement's mean time to this one's
            let dt_y = dt_s + self.last_age_s - y.age_s;
            let dt_y = if dt_y > 0.0 { dt_y } else { dt_s };
            match self.kalman(&y, alpha, dt_y) {
                Some(f) => {
                    self.last_age_s = y.age_s;
                    age_s = y.age_s;
                    f
                }
                None => measured,
            }
        };
        // carried from the measurement's time to now under the acceleration being applied
        // (the thrust last commanded, along the measured axis, and the estimated force)
        let tau = self.noise.delay_s + age_s;
        let out = match self.last.filter(|_| tau > 0.0) {
            Some(prev) if prev.thrust_n.is_finite() => {
                let a = prev.thrust_n / mass_kg * body_z - Vector3::new(0.0, 0.0, gravity_m_s2)
                    + self.estimate;
                Filtered {
                    position_m: at_measurement.position_m
                        + tau * at_measurement.velocity_m_s
                        + 0.5 * tau * tau * a,
                    velocity_m_s: at_measurement.velocity_m_s + tau * a,
                }
            }
            _ => at_measurement,
        };
        self.last = Some(Sample {
            velocity_m_s: *velocity_m_s,
            body_z: *body_z,
            thrust_n: f64::NAN,
        });
        out
    }

    /// `ℓ` of the module docs for a step of `dt_s`.
    fn gain(&self, dt_s: f64) -> f64 {
        1.0 - (-dt_s / self.time_constant_s).exp()
    }

    /// One Kalman step on all three axes (predict over `dt_s` with `alpha`, update on the
    /// measurement `y`, a mean of `y.n` white-noise states); the first call, or one without a
    /// usable prediction, initialises the filters at the measurement. `None` (nothing
    /// changed) for a non-finite measurement or result.
    fn kalman(
        &mut self,
        y: &Measurement,
        alpha: Option<Vector3<f64>>,
        dt_s: f64,
    ) -> Option<Filtered> {
        let (position_m, velocity_m_s) = (&y.position_m, &y.velocity_m_s);
        let finite = |v: &Vector3<f64>| v.iter().all(|x| x.is_finite());
        if !(finite(position_m) && finite(velocity_m_s)) {
            return None;
        }
        // no measurement is exact to better than 0.1 mm (or 0.1 mm/s): the floor keeps the
        // innovation's covariance well conditioned when one of the two is given as exact
        let mean = f64::from(y.n.max(1)).sqrt();
        let (sp, sv) = (
            (self.noise.position_m / mean).max(SIGMA_FLOOR),
            (self.noise.velocity_m_s / mean).max(SIGMA_FLOOR),
        );
        let r = Matrix2::new(sp * sp, 0.0, 0.0, sv * sv);
        let Some((mut axes, alpha)) = self.axes.zip(alpha.filter(finite)) else {
            // start at the measurement, the force unknown within its bound
            let d0 = self.limit_m_s2 / 3.0;
            self.axes = Some([0, 1, 2].map(|a| AxisFilter {
                x: Vector3::new(position_m[a], velocity_m_s[a], self.estimate[a]),
                p: Matrix3::from_diagonal(&Vector3::new(sp * sp, sv * sv, d0 * d0)),
            }));
            return Some(Filtered {
                position_m: *position_m,
                velocity_m_s: *velocity_m_s,
            });
        };
        let dt = dt_s;
        let f = Matrix3::new(1.0, dt, 0.5 * dt * dt, 0.0, 1.0, dt, 0.0, 0.0, 1.0);
        let g = Vector3::new(0.5 * dt * dt, dt, 0.0);
        let ell = self.gain(dt);
        let sa2 = self.model_noise_m_s2 * self.model_noise_m_s2;
        let q = sa2 * g * g.transpose()
            + Matrix3::from_diagonal(&Vector3::new(0.0, 0.0, sa2 * ell * ell / (1.0 - ell)));
        // the force the model misses moves with the commanded acceleration (κ Δα)
        let d_alpha = self
            .last_alpha
            .map_or(Vector3::zeros(), |last| alpha - last);
        self.last_alpha = Some(alpha);
        for (a, axis) in axes.iter_mut().enumerate() {
            // predict (the known acceleration enters like d)
            let x = f * axis.x + g * alpha[a];
            let mut p = f * axis.p * f.transpose() + q;
            p[(2, 2)] += (self.thrust_gain_uncertainty * d_alpha[a]).powi(2);
            // update on (p, v)
            let y = Vector2::new(position_m[a], velocity_m_s[a]);
            let hp = p.fixed_view::<2, 3>(0, 0).into_owned();
            let s = hp.fixed_view::<2, 2>(0, 0) + r;
            let s_inv = s.try_inverse()?;
            let k = hp.transpose() * s_inv;
            let innovation = y - x.fixed_rows::<2>(0);
            let x = x + k * innovation;
            // Joseph form: stays symmetric and positive with any gain
            let i_kh = Matrix3::identity() - k * Matrix3::identity().fixed_view::<2, 3>(0, 0);
            let p = i_kh * p * i_kh.transpose() + k * r * k.transpose();
            axis.x = x;
            axis.p = 0.5 * (p + p.transpose());
        }
        if !axes
            .iter()
            .all(|ax| ax.x.iter().chain(ax.p.iter()).all(|v| v.is_finite()))
        {
            return None;
        }
        for ax in &mut axes {
            ax.x.z = ax.x.z.clamp(-self.limit_m_s2, self.limit_m_s2);
        }
        self.estimate = Vector3::from_fn(|a, _| axes[a].x.z);
        self.axes = Some(axes);
        Some(Filtered {
            position_m: Vector3::from_fn(|a, _| axes[a].x.x),
            velocity_m_s: Vector3::from_fn(|a, _| axes[a].x.y),
        })
    }

    /// Records the thrust commanded at this step (used by the next [`Self::update`]).
    pub fn commanded(&mut self, thrust_n: f64) {
        if let Some(s) = self.last.as_mut() {
            s.thrust_n = thrust_n;
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    use rand_pcg::Pcg64;

    fn observer(td: f64, limit: f64, noise: StateSensing) -> DisturbanceObserver {
        let cfg = ObserverConfig {
            time_constant_s: td,
            limit_m_s2: limit,
            model_noise_m_s2: 0.2,
            thrust_gain_uncertainty: 0.08,
        };
        DisturbanceObserver::new(&cfg, noise)
    }

    /// GIVEN a point mass under a constant external force, hovering thrust commanded
    /// WHEN the observer runs for five time constants
    /// THEN its estimate is within 1 % of the applied acceleration.
    #[test]
    fn estimate_converges_to_a_constant_force() {
        let (m, g, dt, td) = (1.0, 9.8, 0.02, 0.1);
        let d = Vector3::new(5.0, -4.0, 2.0);
        let mut obs = observer(td, 20.0, StateSensing::EXACT);
        let z = Vector3::z();
        let mut v = Vector3::zeros();
        let steps = (5.0 * td / dt) as usize;
        for _ in 0..=steps {
            obs.update(&Vector3::zeros(), &v, &z, m, g, dt);
            obs.commanded(m * g);
            v += dt * d; // thrust cancels gravity; only d accelerates
        }
        let err = (obs.estimate() - d).norm() / d.norm();
        assert!(err < 0.01, "relative error {err} after 5 T_d");
        // and one time constant leaves about e^-1 of the error
        let mut obs = observer(td, 20.0, StateSensing::EXACT);
        let mut v = Vector3::zeros();
        for _ in 0..=(td / dt) as usize {
            obs.update(&Vector3::zeros(), &v, &z, m, g, dt);
            obs.commanded(m * g);
            v += dt * d;
        }
        let rem = (obs.estimate() - d).norm() / d.norm();
        assert!((rem - (-1.0f64).exp()).abs() < 0.05, "after T_d: {rem}");
    }

    #[test]
    fn non_finite_input_keeps_the_estimate_and_the_clamp_holds() {
        for noise in [StateSensing::EXACT, noisy()] {
            let mut obs = observer(0.05, 3.0, noise);
            let z = Vector3::z();
            let p = Vector3::zeros();
            obs.update(&p, &Vector3::zeros(), &z, 1.0, 9.8, 0.02);
            obs.commanded(9.8);
            // 500 m/s² of push: far past the bound
            for k in 1..=20 {
                let v = Vector3::new(10.0 * f64::from(k), 0.0, 0.0);
                obs.update(&p, &v, &z, 1.0, 9.8, 0.02);
                obs.commanded(9.8);
            }
            assert_eq!(obs.estimate().x, 3.0, "clamped to the limit ({noise:?})");
            obs.update(&p, &Vector3::new(f64::NAN, 0.0, 0.0), &z, 1.0, 9.8, 0.02);
            assert_eq!(obs.estimate().x, 3.0);
        }
    }

    /// The `[sensing]` noise of the sensing experiment: σ 2 cm, 5 cm/s.
    fn noisy() -> StateSensing {
        StateSensing {
            position_m: 0.02,
            velocity_m_s: 0.05,
            delay_s: 0.0,
        }
    }

    /// Flies a point mass under `force` (hover thrust) for `steps` outer periods with
    /// white measurement noise `noise` (seeded), returning per-step (estimate error of the
    /// force, error of the filtered position, error of the filtered velocity) of the last
    /// half.
    fn fly(noise: StateSensing, force: Vector3<f64>, steps: usize) -> Vec<[f64; 3]> {
        let (m, g, dt) = (1.0, 9.8, 0.02);
        let mut obs = observer(0.05, 15.0, noise);
        let mut rng = Pcg64::seed_from_u64(3);
        let mut white = |s: f64| {
            Vector3::from_fn(|_, _| s * Distribution::<f64>::sample(&StandardNormal, &mut rng))
        };
        let (mut p, mut v) = (Vector3::zeros(), Vector3::new(1.0, 0.0, 0.0));
        let mut out = Vec::new();
        for k in 0..steps {
            let pm = p + white(noise.position_m);
            let vm = v + white(noise.velocity_m_s);
            let f = obs.update(&pm, &vm, &Vector3::z(), m, g, dt);
            obs.commanded(m * g);
            if k >= steps / 2 {
                out.push([
                    (obs.estimate() - force).norm(),
                    (f.position_m - p).norm(),
                    (f.velocity_m_s - v).norm(),
                ]);
            }
            p += dt * v + 0.5 * dt * dt * force;
            v += dt * force;
        }
        out
    }

    fn rms(e: &[[f64; 3]], i: usize) -> f64 {
        (e.iter().map(|r| r[i] * r[i]).sum::<f64>() / e.len() as f64).sqrt()
    }

    /// GIVEN the rig's noisy sensing (σ 2 cm, 5 cm/s per axis) and a constant force
    /// WHEN the observer is told that noise
    /// THEN its force estimate is several times steadier than the exact-state filter's on
    /// the same measurements, and its position and velocity are better than
    /// the measurements' (the norm over three axes: √3 σ).
    #[test]
    fn told_the_noise_it_filters_it() {
        let force = Vector3::new(2.0, -1.0, 0.5);
        // the exact-state filter on noisy input, for comparison
        let (m, g, dt) = (1.0, 9.8, 0.02);
        let mut deadbeat = observer(0.05, 15.0, StateSensing::EXACT);
        let mut rng = Pcg64::seed_from_u64(3);
        let mut d_err = Vec::new();
        let mut v = Vector3::zeros();
        for k in 0..1000 {
            let vm = v + Vector3::from_fn(|_, _| {
                0.05 * Distribution::<f64>::sample(&StandardNormal, &mut rng)
            });
            deadbeat.update(&Vector3::zeros(), &vm, &Vector3::z(), m, g, dt);
            deadbeat.commanded(m * g);
            if k >= 500 {
                d_err.push([(deadbeat.estimate() - force).norm(), 0.0, 0.0]);
            }
            v += dt * force;
        }
        let e = fly(noisy(), force, 1000);
        let (d_kf, d_db) = (rms(&e, 0), rms(&d_err, 0));
        println!("force error rms: Kalman {d_kf:.3}, deadbeat {d_db:.3} m/s^2");
        assert!(
            d_db > 1.0,
            "the deadbeat filter amplifies velocity noise: {d_db}"
        );
        assert!(d_kf < 0.3 * d_db, "{d_kf} against {d_db}");
        let (ep, ev) = (rms(&e, 1), rms(&e, 2));
        println!("filtered position {ep:.4} m, velocity {ev:.4} m/s (measured 0.035, 0.087)");
        assert!(ep < 0.5 * 3f64.sqrt() * 0.02, "position {ep}");
        assert!(ev < 0.5 * 3f64.sqrt() * 0.05, "velocity {ev}");
    }

    /// Flies a point mass under `force` and hover thrust for `steps` outer periods of 20 ms,
    /// its state sampled at 1 kHz with white noise `noise` (seeded) and `delay_s` late, the
    /// observer shown every sample (`every`) or only the one it steps on. Returns the RMS
    /// error of the filtered position and velocity, per axis, over the last half.
    fn fly_sampled(
        noise: StateSensing,
        force: Vector3<f64>,
        steps: usize,
        every: bool,
    ) -> [f64; 2] {
        let (m, g, dt, per) = (1.0, 9.8, 0.02, 20);
        let h = dt / f64::from(per);
        let mut obs = observer(0.05, 15.0, noise);
        let mut rng = Pcg64::seed_from_u64(5);
        let mut white = |s: f64| {
            Vector3::from_fn(|_, _| s * Distribution::<f64>::sample(&StandardNormal, &mut rng))
        };
        let truth = |t: f64| {
            let v0 = Vector3::new(1.0, -0.5, 0.2);
            (v0 * t + 0.5 * t * t * force, v0 + t * force)
        };
        let (mut ep, mut ev, mut n) = (0.0, 0.0, 0.0);
        for k in 0..steps {
            let mut last = (Vector3::zeros(), Vector3::zeros());
            for j in 0..per {
                let t = (k * per as usize + j as usize) as f64 * h;
                let (p, v) = truth(t - noise.delay_s);
                last = (p + white(noise.position_m), v + white(noise.velocity_m_s));
                if every {
                    obs.observe(&last.0, &last.1, t);
                }
            }
            let f = obs.update(&last.0, &last.1, &Vector3::z(), m, g, dt);
            obs.commanded(m * g);
            if k >= steps / 2 {
                let (p, v) = truth((k * per as usize + per as usize - 1) as f64 * h);
                ep += (f.position_m - p).norm_squared();
                ev += (f.velocity_m_s - v).norm_squared();
                n += 3.0;
            }
        }
        [(ep / n).sqrt(), (ev / n).sqrt()]
    }

    /// GIVEN the rig's noisy sensing (σ 2 cm, 5 cm/s, 4 ms late) at 1 kHz and an observer
    /// stepping at 50 Hz under a constant force
    /// WHEN it is shown every state, not only the one it steps on
    /// THEN its position and velocity errors fall at least twofold (the mean of 20 white
    /// samples has σ / √20), and what it returns is still the state of now.
    #[test]
    fn shown_every_state_it_filters_the_mean() {
        let force = Vector3::new(2.0, -1.0, 0.5);
        let noise = StateSensing {
            delay_s: 0.004,
            ..noisy()
        };
        let one = fly_sampled(noise, force, 1000, false);
        let all = fly_sampled(noise, force, 1000, true);
        println!(
            "position {:.2} -> {:.2} mm, velocity {:.2} -> {:.2} mm/s (one state in 20 -> all)",
            one[0] * 1e3,
            all[0] * 1e3,
            one[1] * 1e3,
            all[1] * 1e3
        );
        assert!(all[0] < 0.5 * one[0], "position {all:?} against {one:?}");
        assert!(all[1] < 0.5 * one[1], "velocity {all:?} against {one:?}");
        // on exact state the states shown change nothing: it steps on the last one
        let exact = StateSensing {
            delay_s: 0.004,
            ..StateSensing::EXACT
        };
        let a = fly_sampled(exact, force, 100, false);
        let b = fly_sampled(exact, force, 100, true);
        assert_eq!(a, b);
        assert!(a[0] < 1e-9 && a[1] < 1e-9, "{a:?}");
    }

    /// GIVEN noise so small that it is nearly exact state
    /// THEN the Kalman filter follows a force step as fast as the exact-state filter's
    /// time constant says (within two), not slower.
    #[test]
    fn nearly_exact_measurements_give_the_exact_filter_back() {
        let tiny = StateSensing {
            position_m: 1e-6,
            velocity_m_s: 1e-6,
            delay_s: 0.0,
        };
        let force = Vector3::new(3.0, 0.0, 0.0);
        let e = fly(tiny, force, 2 * 25); // the last half: 0.5 s .. 1 s = 10 .. 20 T_d
        assert!(rms(&e, 0) < 0.01, "force error {}", rms(&e, 0));
    }

    /// GIVEN exact state 4 ms late, a point mass accelerating at 2 m/s² (the thrust's
    /// known part) under a known force
    /// THEN what the observer returns is the state of now, not of 4 ms ago.
    #[test]
    fn a_late_state_is_carried_to_now() {
        let (m, g, dt, tau) = (1.0, 9.8, 0.02, 0.004);
        let late = StateSensing {
            delay_s: tau,
            ..StateSensing::EXACT
        };
        let mut obs = observer(0.05, 15.0, late);
        let thrust = m * (g + 2.0); // 2 m/s² up
        let p_at = |t: f64| Vector3::new(0.0, 0.0, t * t);
        let v_at = |t: f64| Vector3::new(0.0, 0.0, 2.0 * t);
        let mut out = None;
        for k in 0..20 {
            let t = f64::from(k) * dt;
            let f = obs.update(&p_at(t - tau), &v_at(t - tau), &Vector3::z(), m, g, dt);
            obs.commanded(thrust);
            out = Some((f, t));
        }
        let (f, t) = out.unwrap();
        assert!(
            (f.position_m - p_at(t)).norm() < 1e-9,
            "{:?} against {:?}",
            f.position_m,
            p_at(t)
        );
        assert!((f.velocity_m_s - v_at(t)).norm() < 1e-9);
    }
}

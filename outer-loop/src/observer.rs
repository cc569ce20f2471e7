//! Disturbance observer of the offset-free MPC: a Luenberger observer on the translational
//! model (position, velocity, external acceleration per world axis) that estimates the
//! force the model does not explain — wind, thrust-model error, mass error — from the
//! measured state and the thrust the outer loop commanded.
//!
//! # Model (eq. 17 of the paper plus an unknown input)
//! Per world axis `a`, over one outer period `Δt` with the thrust `U1` held along the body
//! z axis `z̄` (the mean of the axes measured at both ends, as in [`crate::psmc`]):
//! ```text
//!   p⁺ = p + Δt v + ½ Δt² (α_a + d_a)      α = U1 z̄ / m − g e3   (known)
//!   v⁺ = v + Δt (α_a + d_a)
//!   d⁺ = d                                  (constant between samples)
//! ```
//! `d` is the external acceleration (force / mass, m/s²). Position and velocity are
//! measured; the observer's correction is deadbeat on them (the rig's state is the
//! plant's, without noise: filtering it would only add lag) and first order on `d`:
//! ```text
//!   v̂⁺ = v_k + Δt (α + d̂)                 (prediction from the last measurement)
//!   d̂ ← d̂ + ℓ (v_{k+1} − v̂⁺) / Δt,   ℓ = 1 − exp(−Δt / T_d)
//! ```
//! The estimation error then decays as `(1 − ℓ)ᵏ = exp(−k Δt / T_d)`: `T_d` is the
//! observer's time constant, the one design parameter (`[outer.observer]`). A slowly
//! varying force `d(t)` is followed with a lag of about `T_d`. The same structure, with
//! a Kalman gain, is the disturbance observer of ETH ASL's `mav_linear_mpc`; with
//! velocity measured directly the steady-state Kalman gain reduces to this first-order
//! filter, its time constant set by the ratio of process to measurement noise.

use nalgebra::Vector3;

/// The observer's state: last measurement, last command and the estimate.
#[derive(Debug, Clone)]
pub struct DisturbanceObserver {
    time_constant_s: f64,
    limit_m_s2: f64,
    estimate: Vector3<f64>,
    last: Option<Sample>,
}

/// What one step of the observer needs from the previous one.
#[derive(Debug, Clone, Copy)]
struct Sample {
    velocity_m_s: Vector3<f64>,
    body_z: Vector3<f64>,
    thrust_n: f64,
}

impl DisturbanceObserver {
    /// An observer with time constant `time_constant_s` (> 0) whose estimate is clamped to
    /// `±limit_m_s2` per axis (a bound on what wind can do, so that a fault cannot wind it up).
    pub fn new(time_constant_s: f64, limit_m_s2: f64) -> Self {
        Self {
            time_constant_s,
            limit_m_s2,
            estimate: Vector3::zeros(),
            last: None,
        }
    }

    /// The current estimate of the external acceleration, world frame, m/s².
    pub fn estimate(&self) -> Vector3<f64> {
        self.estimate
    }

    /// Updates the estimate with the state measured now (`velocity_m_s`, `body_z`), `dt_s`
    /// after the previous call, and stores the thrust `thrust_n` commanded now for the next
    /// step. The first call only stores. Non-finite inputs leave the estimate unchanged.
    pub fn update(
        &mut self,
        velocity_m_s: &Vector3<f64>,
        body_z: &Vector3<f64>,
        mass_kg: f64,
        gravity_m_s2: f64,
        dt_s: f64,
    ) {
        if let Some(prev) = self.last
            && dt_s > 0.0
        {
            let zbar = (prev.body_z + body_z).normalize();
            let alpha = prev.thrust_n / mass_kg * zbar - Vector3::new(0.0, 0.0, gravity_m_s2);
            let v_pred = prev.velocity_m_s + dt_s * (alpha + self.estimate);
            let gain = 1.0 - (-dt_s / self.time_constant_s).exp();
            let next = self.estimate + gain * (velocity_m_s - v_pred) / dt_s;
            if next.iter().all(|x| x.is_finite()) {
                self.estimate = next.map(|x| x.clamp(-self.limit_m_s2, self.limit_m_s2));
            }
        }
        self.last = Some(Sample {
            velocity_m_s: *velocity_m_s,
            body_z: *body_z,
            thrust_n: f64::NAN,
        });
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

    /// GIVEN a point mass under a constant external force, hovering thrust commanded
    /// WHEN the observer runs for five time constants
    /// THEN its estimate is within 1 % of the applied acceleration.
    #[test]
    fn estimate_converges_to_a_constant_force() {
        let (m, g, dt, td) = (1.0, 9.8, 0.02, 0.1);
        let d = Vector3::new(5.0, -4.0, 2.0);
        let mut obs = DisturbanceObserver::new(td, 20.0);
        let z = Vector3::z();
        let mut v = Vector3::zeros();
        let steps = (5.0 * td / dt) as usize;
        for _ in 0..=steps {
            obs.update(&v, &z, m, g, dt);
            obs.commanded(m * g);
            v += dt * d; // thrust cancels gravity; only d accelerates
        }
        let err = (obs.estimate() - d).norm() / d.norm();
        assert!(err < 0.01, "relative error {err} after 5 T_d");
        // and one time constant leaves about e^-1 of the error
        let mut obs = DisturbanceObserver::new(td, 20.0);
        let mut v = Vector3::zeros();
        for _ in 0..=(td / dt) as usize {
            obs.update(&v, &z, m, g, dt);
            obs.commanded(m * g);
            v += dt * d;
        }
        let rem = (obs.estimate() - d).norm() / d.norm();
        assert!((rem - (-1.0f64).exp()).abs() < 0.05, "after T_d: {rem}");
    }

    #[test]
    fn non_finite_input_keeps_the_estimate_and_the_clamp_holds() {
        let mut obs = DisturbanceObserver::new(0.05, 3.0);
        let z = Vector3::z();
        obs.update(&Vector3::zeros(), &z, 1.0, 9.8, 0.02);
        obs.commanded(9.8);
        obs.update(&Vector3::new(10.0, 0.0, 0.0), &z, 1.0, 9.8, 0.02);
        assert_eq!(obs.estimate().x, 3.0, "clamped to the limit");
        obs.commanded(9.8);
        obs.update(&Vector3::new(f64::NAN, 0.0, 0.0), &z, 1.0, 9.8, 0.02);
        assert_eq!(obs.estimate().x, 3.0);
    }
}

//! Control allocation: the inverse of the plant's mixer (eq. 2) with prioritised saturation.
//!
//! The plant maps squared rotor speeds to `[U1, τx, τy, τz] = M ω²`
//! ([`rig::mixer::RotorGeometry::mixer_matrix`], rotors 1 FL CW, 2 RL CCW, 3 RR CW, 4 FR CCW,
//! FLU body frame). [`Allocator::allocate`] inverts exactly that `M`.
//!
//! # Saturation policy
//!
//! Each rotor's `ω²` must lie in `[ω_min², ω_max²]`. Because `ω² = M⁻¹ u` is linear in the
//! wrench `u`, each step below is a closed-form line search:
//!
//! 1. The exact inverse `M⁻¹ [U1, τx, τy, τz]` is used if it is inside the box.
//! 2. Otherwise collective thrust comes first: `U1` is clipped to what equal rotor speeds can
//!    give, `[4 b ω_min², 4 b ω_max²]` (this is the only case where thrust is not met).
//! 3. Roll and pitch torque are added next, scaled together by the largest `β ∈ [0, 1]` that
//!    keeps every rotor in the box (so their direction is kept).
//! 4. Yaw torque is added last, scaled by the largest feasible `α ∈ [0, 1]`.
//!
//! So when yaw cannot be met, thrust and roll/pitch torque are still delivered exactly, and when
//! roll/pitch cannot be met either, thrust is still delivered. That is
//! [`Priority::ThrustFirst`]. With [`Priority::AttitudeFirst`] steps 2–3 change places, as
//! PX4's multicopter mixer desaturates: the collective thrust is shifted (up or down, the
//! least that fits) so that the full roll/pitch torque fits in the box; only when the
//! torque's spread over the rotors is wider than the box itself is it scaled, with the thrust
//! at the middle of the range. Near the rotor limits that keeps the attitude loop's authority
//! — the vehicle stays controllable — at the cost of a brief thrust error. Non-finite wrench components are
//! treated as zero (and flagged as saturated). Output speeds are always finite and in
//! `[ω_min, ω_max]`.

use nalgebra::{Matrix4, Vector4};
use rig::mixer::RotorGeometry;

use crate::{Error, Result, Wrench};

/// Rotor speeds for a wrench.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Allocation {
    /// Rotor speeds \[rad/s\], rotors 1–4 in the plant's numbering.
    pub rotor_speed_rad_s: [f64; 4],
    /// `true` if the commanded wrench could not be produced exactly (any of steps 2–4 of the
    /// module docs reduced it, or a component was non-finite).
    pub saturated: bool,
}

/// What [`Allocator::allocate`] keeps first when the rotors saturate (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Priority {
    /// Collective thrust, then roll/pitch, then yaw.
    #[default]
    ThrustFirst,
    /// Roll/pitch, then collective thrust, then yaw (PX4's desaturation).
    AttitudeFirst,
}

/// Inverse mixer with rotor-speed limits.
#[derive(Debug, Clone, PartialEq)]
pub struct Allocator {
    mixer: Matrix4<f64>,
    inverse: Matrix4<f64>,
    min_sq: f64,
    max_sq: f64,
    min_speed_rad_s: f64,
    max_speed_rad_s: f64,
    priority: Priority,
}

impl Allocator {
    /// The same allocator with saturation priority `priority`.
    pub fn with_priority(mut self, priority: Priority) -> Self {
        self.priority = priority;
        self
    }

    /// The saturation priority in use.
    pub fn priority(&self) -> Priority {
        self.priority
    }

    /// Builds the allocator for `geometry` and the speed range `[min, max]` \[rad/s\].
    ///
    /// Errors if a geometric constant is not positive and finite, if `0 ≤ min < max` does not
    /// hold, or if the mixer is singular.
    pub fn new(
        geometry: &RotorGeometry,
        min_speed_rad_s: f64,
        max_speed_rad_s: f64,
    ) -> Result<Self> {
        let g = [
            geometry.arm_length_m,
            geometry.thrust_coeff_n_s2,
            geometry.drag_coeff_nm_s2,
        ];
        if !g.iter().all(|v| v.is_finite() && *v > 0.0) {
            return Err(Error::InvalidArgument {
                what: "RotorGeometry",
                value: format!("{geometry:?}"),
                allowed: "arm length, thrust and drag coefficients finite and > 0",
            });
        }
        if !(min_speed_rad_s.is_finite() && max_speed_rad_s.is_finite() && min_speed_rad_s >= 0.0)
            || max_speed_rad_s <= min_speed_rad_s
        {
            return Err(Error::InvalidArgument {
                what: "rotor speed range [min, max] (rad/s)",
                value: format!("[{min_speed_rad_s}, {max_speed_rad_s}]"),
                allowed: "finite, 0 <= min < max",
            });
        }
        let mixer = geometry.mixer_matrix();
        let inverse = mixer.try_inverse().ok_or(Error::InvalidArgument {
            what: "mixer matrix",
            value: format!("{mixer:?}"),
            allowed: "invertible",
        })?;
        Ok(Self {
            mixer,
            inverse,
            min_sq: min_speed_rad_s * min_speed_rad_s,
            max_sq: max_speed_rad_s * max_speed_rad_s,
            min_speed_rad_s,
            max_speed_rad_s,
            priority: Priority::ThrustFirst,
        })
    }

    /// Collective thrust range `[min, max]` \[N\] that equal rotor speeds can give.
    pub fn thrust_range_n(&self) -> (f64, f64) {
        let b = self.mixer[(0, 0)];
        (4.0 * b * self.min_sq, 4.0 * b * self.max_sq)
    }

    /// Rotor speed range `[min, max]` \[rad/s\].
    pub fn speed_range_rad_s(&self) -> (f64, f64) {
        (self.min_speed_rad_s, self.max_speed_rad_s)
    }

    /// Rotor speeds for `wrench`, following the saturation policy of the module docs.
    pub fn allocate(&self, wrench: &Wrench) -> Allocation {
        let clean = |v: f64| if v.is_finite() { v } else { 0.0 };
        let mut saturated =
            !(wrench.thrust_n.is_finite() && wrench.torque_nm.iter().all(|v| v.is_finite()));
        let u = Vector4::new(
            clean(wrench.thrust_n),
            clean(wrench.torque_nm.x),
            clean(wrench.torque_nm.y),
            clean(wrench.torque_nm.z),
        );
        let exact = self.inverse * u;
        let sq = if self.inside(&exact) {
            exact
        } else {
            saturated = true;
            let (t_lo, t_hi) = self.thrust_range_n();
            let d_xy = self.inverse.column(1) * u[1] + self.inverse.column(2) * u[2];
            let with_xy = match self.priority {
                Priority::ThrustFirst => {
                    let base = self.inverse.column(0) * u[0].clamp(t_lo, t_hi);
                    base + d_xy * self.max_scale(&base, &d_xy)
                }
                Priority::AttitudeFirst => self.attitude_first(u[0].clamp(t_lo, t_hi), &d_xy),
            };
            let d_z = self.inverse.column(3) * u[3];
            let alpha = self.max_scale(&with_xy, &d_z);
            with_xy + d_z * alpha
        };
        let mut speeds = [0.0; 4];
        for (s, w2) in speeds.iter_mut().zip(sq.iter()) {
            // The clamp only removes rounding (and maps a NaN, which cannot occur, to min).
            let w2 = if w2.is_finite() {
                w2.clamp(self.min_sq, self.max_sq)
            } else {
                self.min_sq
            };
            *s = w2.sqrt().clamp(self.min_speed_rad_s, self.max_speed_rad_s);
        }
        Allocation {
            rotor_speed_rad_s: speeds,
            saturated,
        }
    }

    /// Squared speeds for thrust `thrust` (within the range) and the roll/pitch part `d_xy`,
    /// roll/pitch first (module docs).
    fn attitude_first(&self, thrust: f64, d_xy: &Vector4<f64>) -> Vector4<f64> {
        let c = self.inverse.column(0).into_owned(); // ω² per newton of thrust, > 0 per rotor
        // thrust interval in which the full roll/pitch torque fits
        let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
        for i in 0..4 {
            lo = lo.max((self.min_sq - d_xy[i]) / c[i]);
            hi = hi.min((self.max_sq - d_xy[i]) / c[i]);
        }
        if lo <= hi {
            return c * thrust.clamp(lo, hi) + d_xy;
        }
        // the torque's spread is wider than the box: scale it, thrust at the middle
        let (d_lo, d_hi) = d_xy
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                (a.min(x), b.max(x))
            });
        let beta = ((self.max_sq - self.min_sq) / (d_hi - d_lo)).clamp(0.0, 1.0);
        let mid = 0.5 * (self.max_sq + self.min_sq) - 0.5 * beta * (d_hi + d_lo);
        let thrust_mid = mid / c[0];
        c * thrust_mid + d_xy * beta
    }

    fn inside(&self, sq: &Vector4<f64>) -> bool {
        let tol = 1e-9 * self.max_sq;
        sq.iter()
            .all(|w2| *w2 >= self.min_sq - tol && *w2 <= self.max_sq + tol)
    }

    /// Largest `s ∈ [0, 1]` with `p + s d` inside the box, for `p` inside it.
    fn max_scale(&self, p: &Vector4<f64>, d: &Vector4<f64>) -> f64 {
        let mut s: f64 = 1.0;
        for (pi, di) in p.iter().zip(d.iter()) {
            let limit = if *di > 0.0 {
                (self.max_sq - pi) / di
            } else if *di < 0.0 {
                (self.min_sq - pi) / di
            } else {
                continue;
            };
            s = s.min(limit);
        }
        s.clamp(0.0, 1.0)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use proptest::prelude::*;

    const MIN: f64 = 100.0;
    const MAX: f64 = 500.0;

    fn geom() -> RotorGeometry {
        RotorGeometry {
            arm_length_m: 0.2,
            thrust_coeff_n_s2: 2.72e-5,
            drag_coeff_nm_s2: 1.0e-6,
        }
    }

    fn alloc() -> Allocator {
        Allocator::new(&geom(), MIN, MAX).unwrap()
    }

    fn wrench_of(speeds: &[f64; 4]) -> Wrench {
        let (t, tau) = geom().wrench_from_speeds(speeds);
        Wrench {
            thrust_n: t,
            torque_nm: tau,
        }
    }

    #[test]
    fn hover_is_equal_speeds() {
        let a = alloc().allocate(&Wrench {
            thrust_n: 4.0 * 2.72e-5 * 300.0f64.powi(2),
            torque_nm: Vector3::zeros(),
        });
        assert!(!a.saturated);
        for s in a.rotor_speed_rad_s {
            assert!((s - 300.0).abs() < 1e-9);
        }
    }

    #[test]
    fn rejects_bad_arguments() {
        assert!(Allocator::new(&geom(), 200.0, 100.0).is_err());
        assert!(Allocator::new(&geom(), -1.0, 100.0).is_err());
        assert!(Allocator::new(&geom(), 0.0, f64::NAN).is_err());
        let mut g = geom();
        g.drag_coeff_nm_s2 = 0.0;
        assert!(Allocator::new(&g, 0.0, 100.0).is_err());
    }

    #[test]
    fn grid_of_feasible_wrenches_round_trips() {
        // GIVEN every wrench produced by speeds on a grid inside [MIN, MAX]
        let a = alloc();
        let pts = [MIN, 180.0, 300.0, 420.0, MAX];
        for &w1 in &pts {
            for &w2 in &pts {
                for &w3 in &pts {
                    for &w4 in &pts {
                        let w = wrench_of(&[w1, w2, w3, w4]);
                        // WHEN allocated THEN the mixer gives the same wrench back
                        let out = a.allocate(&w);
                        let back = wrench_of(&out.rotor_speed_rad_s);
                        assert!((back.thrust_n - w.thrust_n).abs() < 1e-9 * w.thrust_n.max(1.0));
                        assert!((back.torque_nm - w.torque_nm).norm() < 1e-9);
                        assert!(!out.saturated);
                    }
                }
            }
        }
    }

    #[test]
    fn yaw_is_dropped_before_roll_pitch_and_thrust() {
        // GIVEN hover thrust, a moderate roll torque and an impossible yaw torque
        let a = alloc();
        let thrust = 4.0 * 2.72e-5 * 300.0f64.powi(2);
        let w = Wrench {
            thrust_n: thrust,
            torque_nm: Vector3::new(0.3, -0.2, 5.0),
        };
        let out = a.allocate(&w);
        let back = wrench_of(&out.rotor_speed_rad_s);
        // THEN thrust and roll/pitch are exact, yaw is reduced but has the commanded sign
        assert!(out.saturated);
        assert!((back.thrust_n - thrust).abs() < 1e-9);
        assert!((back.torque_nm.x - 0.3).abs() < 1e-9 && (back.torque_nm.y + 0.2).abs() < 1e-9);
        assert!(back.torque_nm.z > 0.0 && back.torque_nm.z < 5.0);
    }

    #[test]
    fn roll_pitch_scaled_keeping_direction_and_thrust() {
        let a = alloc();
        let thrust = 4.0 * 2.72e-5 * 300.0f64.powi(2);
        let w = Wrench {
            thrust_n: thrust,
            torque_nm: Vector3::new(4.0, 2.0, 0.01),
        };
        let out = a.allocate(&w);
        let back = wrench_of(&out.rotor_speed_rad_s);
        assert!(out.saturated);
        assert!((back.thrust_n - thrust).abs() < 1e-9);
        let ratio = back.torque_nm.x / back.torque_nm.y;
        assert!((ratio - 2.0).abs() < 1e-9 && back.torque_nm.x > 0.0 && back.torque_nm.x < 4.0);
    }

    #[test]
    fn thrust_is_clipped_last() {
        let a = alloc();
        let (lo, hi) = a.thrust_range_n();
        let out = a.allocate(&Wrench {
            thrust_n: 10.0 * hi,
            torque_nm: Vector3::zeros(),
        });
        assert!(out.saturated && out.rotor_speed_rad_s.iter().all(|s| (s - MAX).abs() < 1e-9));
        let out = a.allocate(&Wrench {
            thrust_n: -1.0,
            torque_nm: Vector3::zeros(),
        });
        assert!(out.saturated && out.rotor_speed_rad_s.iter().all(|s| (s - MIN).abs() < 1e-9));
        assert!(lo > 0.0);
    }

    #[test]
    fn nan_gives_bounded_speeds() {
        let out = alloc().allocate(&Wrench {
            thrust_n: f64::NAN,
            torque_nm: Vector3::new(f64::INFINITY, 0.0, f64::NAN),
        });
        assert!(out.saturated);
        assert!(
            out.rotor_speed_rad_s
                .iter()
                .all(|s| s.is_finite() && *s >= MIN && *s <= MAX)
        );
    }

    #[test]
    fn attitude_first_shifts_thrust_to_keep_roll_pitch() {
        // GIVEN a high thrust with a roll/pitch torque that does not fit on top of it
        let a = alloc().with_priority(Priority::AttitudeFirst);
        let (_, hi) = a.thrust_range_n();
        let thrust = 0.85 * hi;
        let w = Wrench {
            thrust_n: thrust,
            torque_nm: Vector3::new(0.5, -0.3, 0.0),
        };
        let out = a.allocate(&w);
        let back = wrench_of(&out.rotor_speed_rad_s);
        // THEN the roll/pitch torque is delivered exactly and the thrust is reduced only
        assert!(out.saturated);
        assert!((back.torque_nm.x - 0.5).abs() < 1e-9 && (back.torque_nm.y + 0.3).abs() < 1e-9);
        assert!(
            back.thrust_n < thrust && back.thrust_n > 0.5 * thrust,
            "{}",
            back.thrust_n
        );
        // and thrust-first keeps the thrust and scales the torque instead
        let out = alloc().allocate(&w);
        let back_t = wrench_of(&out.rotor_speed_rad_s);
        assert!((back_t.thrust_n - thrust).abs() < 1e-9);
        assert!(back_t.torque_nm.x < 0.5);
        // a torque wider than the box is scaled, direction kept, speeds in range
        let out = a.allocate(&Wrench {
            thrust_n: thrust,
            torque_nm: Vector3::new(40.0, 20.0, 0.0),
        });
        let back = wrench_of(&out.rotor_speed_rad_s);
        assert!((back.torque_nm.x / back.torque_nm.y - 2.0).abs() < 1e-6);
        assert!(
            out.rotor_speed_rad_s
                .iter()
                .all(|s| *s >= MIN - 1e-9 && *s <= MAX + 1e-9)
        );
    }

    proptest! {
        #[test]
        fn random_feasible_wrench_round_trips(w in proptest::array::uniform4(MIN..MAX)) {
            let a = alloc();
            let cmd = wrench_of(&w);
            let out = a.allocate(&cmd);
            let back = wrench_of(&out.rotor_speed_rad_s);
            prop_assert!((back.thrust_n - cmd.thrust_n).abs() < 1e-9 * cmd.thrust_n);
            prop_assert!((back.torque_nm - cmd.torque_nm).norm() < 1e-9);
            for (s, t) in out.rotor_speed_rad_s.iter().zip(w.iter()) {
                prop_assert!((s - t).abs() < 1e-6);
            }
        }

        #[test]
        fn any_wrench_gives_speeds_in_range(t in -50.0f64..50.0, x in -20.0f64..20.0, y in -20.0f64..20.0, z in -5.0f64..5.0) {
            let a = alloc();
            let out = a.allocate(&Wrench { thrust_n: t, torque_nm: Vector3::new(x, y, z) });
            prop_assert!(out.rotor_speed_rad_s.iter().all(|s| s.is_finite() && *s >= MIN && *s <= MAX));
        }

        #[test]
        fn feasible_thrust_is_always_kept(t in 2.0f64..20.0, x in -2.0f64..2.0, y in -2.0f64..2.0, z in -0.5f64..0.5) {
            let a = alloc();
            let (lo, hi) = a.thrust_range_n();
            prop_assume!(t > lo && t < hi);
            let out = a.allocate(&Wrench { thrust_n: t, torque_nm: Vector3::new(x, y, z) });
            let back = wrench_of(&out.rotor_speed_rad_s);
            prop_assert!((back.thrust_n - t).abs() < 1e-8 * t);
            // roll/pitch direction is kept whenever any roll/pitch torque is delivered
            let cmd_xy = nalgebra::Vector2::new(x, y);
            let got_xy = nalgebra::Vector2::new(back.torque_nm.x, back.torque_nm.y);
            if got_xy.norm() > 1e-9 && cmd_xy.norm() > 1e-9 {
                prop_assert!((got_xy.normalize() - cmd_xy.normalize()).norm() < 1e-6);
            }
        }
    }
}

//! Rigid-body quadrotor dynamics of eq. (1) with the rotor gyroscopic term, first-order motors
//! with speed limits, harmonic wind forces (Table 3), ground contact, and RK4 integration.
//!
//! The state is integrated in body rates and a unit quaternion rather than the Euler angles of
//! eq. (1): the two are the same dynamics (eq. 40–41), and the quaternion has no singularity at
//! the large tilts the wind case needs. Written out, with `R` the body→world rotation,
//! `U1 = b Σω²`, `τ` from eq. (2) and `ω_sum = ω1 − ω2 + ω3 − ω4`:
//!
//! ```text
//! ṗ = v
//! v̇ = (R e3 U1 + F_wind) / m − g e3
//! q̇ = ½ q ⊗ (0, Ω)
//! I Ω̇ = τ − Ω × IΩ + I_r ω_sum (Ω_y, −Ω_x, 0)      (gyroscopic term of eq. 1)
//! ω̇_i = (sat(ω_cmd,i) − ω_i) / τ_m
//! ```

use crate::air::{Air, Drag};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use rig::mixer::RotorGeometry;
use rig::vehicle::Vehicle;

use crate::{PlantError, Result};

/// Checks that `v` describes a vehicle that can exist and hover (a scenario's `[vehicle]` is
/// checked with ranges by `rig::config::Scenario::validate`; this guards hand-built ones).
pub fn validate(v: &Vehicle) -> Result<()> {
    let pos = |name: &'static str, v: f64| {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(PlantError::Parameter { name, value: v })
        }
    };
    pos("mass_kg", v.mass_kg)?;
    pos("gravity_m_s2", v.gravity_m_s2)?;
    for i in v.inertia_kg_m2 {
        pos("inertia_kg_m2", i)?;
    }
    pos("arm_length_m", v.arm_length_m)?;
    pos("thrust_coeff_n_s2", v.thrust_coeff_n_s2)?;
    pos("drag_coeff_nm_s2", v.drag_coeff_nm_s2)?;
    if !(v.rotor_inertia_kg_m2 >= 0.0 && v.rotor_inertia_kg_m2.is_finite()) {
        return Err(PlantError::Parameter {
            name: "rotor_inertia_kg_m2",
            value: v.rotor_inertia_kg_m2,
        });
    }
    if !(v.motor_time_constant_s >= 0.0 && v.motor_time_constant_s.is_finite()) {
        return Err(PlantError::Parameter {
            name: "motor_time_constant_s",
            value: v.motor_time_constant_s,
        });
    }
    if !(v.min_rotor_speed_rad_s >= 0.0 && v.min_rotor_speed_rad_s < v.max_rotor_speed_rad_s) {
        return Err(PlantError::Parameter {
            name: "min_rotor_speed_rad_s",
            value: v.min_rotor_speed_rad_s,
        });
    }
    let max_thrust = v.max_thrust_n();
    if max_thrust <= v.hover_thrust_n() {
        return Err(PlantError::CannotHover {
            max_thrust_n: max_thrust,
            weight_n: v.hover_thrust_n(),
        });
    }
    Ok(())
}

/// Harmonic wind forces `F_i(t) = A_i sin(2π f_i t + φ_i)` in the world frame (Table 3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wind {
    /// Amplitudes \[N\].
    pub amplitude_n: Vector3<f64>,
    /// Frequencies \[Hz\].
    pub frequency_hz: Vector3<f64>,
    /// Phases \[rad\].
    pub phase_rad: Vector3<f64>,
}

impl Wind {
    /// No wind.
    pub fn calm() -> Self {
        Self {
            amplitude_n: Vector3::zeros(),
            frequency_hz: Vector3::zeros(),
            phase_rad: Vector3::zeros(),
        }
    }

    /// The force at time `t_s` \[N\].
    pub fn force_n(&self, t_s: f64) -> Vector3<f64> {
        Vector3::from_fn(|i, _| {
            self.amplitude_n[i]
                * (2.0 * std::f64::consts::PI * self.frequency_hz[i] * t_s + self.phase_rad[i])
                    .sin()
        })
    }
}

/// The plant's full state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantState {
    /// Position, world frame \[m\].
    pub position_m: Vector3<f64>,
    /// Velocity, world frame \[m/s\].
    pub velocity_m_s: Vector3<f64>,
    /// Attitude, body → world.
    pub attitude: UnitQuaternion<f64>,
    /// Body rates \[rad/s\].
    pub body_rates_rad_s: Vector3<f64>,
    /// Rotor speeds \[rad/s\].
    pub rotor_speed_rad_s: [f64; 4],
}

/// Time derivative of the state, with the quaternion as a raw 4-vector.
#[derive(Debug, Clone, Copy)]
struct Deriv {
    dp: Vector3<f64>,
    dv: Vector3<f64>,
    dq: Quaternion<f64>,
    dw: Vector3<f64>,
    drotor: [f64; 4],
}

/// Raw state used inside an RK4 step (quaternion not yet renormalised).
#[derive(Debug, Clone, Copy)]
struct Raw {
    p: Vector3<f64>,
    v: Vector3<f64>,
    q: Quaternion<f64>,
    w: Vector3<f64>,
    rotor: [f64; 4],
}

impl Raw {
    fn add(&self, d: &Deriv, h: f64) -> Raw {
        let mut rotor = self.rotor;
        for (r, dr) in rotor.iter_mut().zip(d.drotor.iter()) {
            *r += h * dr;
        }
        Raw {
            p: self.p + d.dp * h,
            v: self.v + d.dv * h,
            q: self.q + d.dq * h,
            w: self.w + d.dw * h,
            rotor,
        }
    }
}

/// What one [`Plant::step`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// The command after saturation and the non-finite guard \[rad/s\].
    pub applied_command_rad_s: [f64; 4],
    /// Command entries that were NaN/Inf and were replaced by the current rotor speed.
    pub non_finite_entries: u32,
    /// The vehicle rests on the ground after the step.
    pub on_ground: bool,
}

/// The quadrotor simulation. Pure: time and the command come in as arguments.
#[derive(Debug, Clone)]
pub struct Plant {
    params: Vehicle,
    /// `params`' rotor geometry and inertia, as the integration uses them.
    geometry: RotorGeometry,
    inertia: Vector3<f64>,
    wind: Wind,
    air: Air,
    drag: Drag,
    state: PlantState,
    on_ground: bool,
}

impl Plant {
    /// A plant in `initial`, with wind `wind`.
    pub fn new(params: Vehicle, wind: Wind, initial: PlantState) -> Result<Self> {
        validate(&params)?;
        if initial.position_m[2] < 0.0 {
            return Err(PlantError::Parameter {
                name: "initial z (below the ground)",
                value: initial.position_m[2],
            });
        }
        let on_ground = initial.position_m[2] <= 0.0;
        Ok(Self {
            geometry: params.rotor_geometry(),
            inertia: params.inertia(),
            params,
            wind,
            air: Air::still(),
            drag: Drag::none(),
            state: initial,
            on_ground,
        })
    }

    /// The same plant in moving air `air`, with drag `drag` on the air-relative velocity
    /// (`[air]`, `[drag]`). The air's turbulence must be sampled at the step the plant is
    /// stepped with.
    pub fn with_air(mut self, air: Air, drag: Drag) -> Self {
        self.air = air;
        self.drag = drag;
        self
    }

    /// Current state.
    pub fn state(&self) -> &PlantState {
        &self.state
    }

    /// The vehicle it simulates.
    pub fn params(&self) -> &Vehicle {
        &self.params
    }

    /// True if the vehicle rests on the ground.
    pub fn on_ground(&self) -> bool {
        self.on_ground
    }

    /// External force on the vehicle now, at `t_s` \[N\]: the harmonic wind force plus the
    /// drag on the current state in the current air.
    pub fn wind_force_n(&self, t_s: f64) -> Vector3<f64> {
        self.wind.force_n(t_s) + self.drag_n(&self.state.attitude, &self.state.velocity_m_s, t_s)
    }

    /// Drag at attitude `q` and velocity `v` at `t_s` \[N\] (zero without `[drag]`).
    fn drag_n(&self, q: &UnitQuaternion<f64>, v: &Vector3<f64>, t_s: f64) -> Vector3<f64> {
        if self.drag.is_none() {
            Vector3::zeros()
        } else {
            self.drag.force_n(q, &(v - self.air.velocity_m_s(t_s)))
        }
    }

    /// Advances by `dt_s` from time `t_s` with rotor speed command `command` (held over the
    /// step) using classic RK4, then renormalises the quaternion and applies ground contact.
    pub fn step(&mut self, command: &[f64; 4], t_s: f64, dt_s: f64) -> StepInfo {
        let p = &self.params;
        let mut applied = [0.0; 4];
        let mut non_finite = 0;
        for i in 0..4 {
            applied[i] = if command[i].is_finite() {
                command[i].clamp(p.min_rotor_speed_rad_s, p.max_rotor_speed_rad_s)
            } else {
                non_finite += 1;
                self.state.rotor_speed_rad_s[i]
            };
        }
        let s = &self.state;
        let mut x = Raw {
            p: s.position_m,
            v: s.velocity_m_s,
            q: *s.attitude.quaternion(),
            w: s.body_rates_rad_s,
            rotor: s.rotor_speed_rad_s,
        };
        if p.motor_time_constant_s == 0.0 {
            x.rotor = applied;
        }
        let k1 = self.deriv(&x, &applied, t_s);
        let k2 = self.deriv(&x.add(&k1, dt_s / 2.0), &applied, t_s + dt_s / 2.0);
        let k3 = self.deriv(&x.add(&k2, dt_s / 2.0), &applied, t_s + dt_s / 2.0);
        let k4 = self.deriv(&x.add(&k3, dt_s), &applied, t_s + dt_s);
        let h6 = dt_s / 6.0;
        let mut next = x;
        next.p += (k1.dp + k2.dp * 2.0 + k3.dp * 2.0 + k4.dp) * h6;
        next.v += (k1.dv + k2.dv * 2.0 + k3.dv * 2.0 + k4.dv) * h6;
        next.q += (k1.dq + k2.dq * 2.0 + k3.dq * 2.0 + k4.dq) * h6;
        next.w += (k1.dw + k2.dw * 2.0 + k3.dw * 2.0 + k4.dw) * h6;
        for i in 0..4 {
            next.rotor[i] +=
                (k1.drotor[i] + 2.0 * k2.drotor[i] + 2.0 * k3.drotor[i] + k4.drotor[i]) * h6;
            next.rotor[i] = next.rotor[i].clamp(p.min_rotor_speed_rad_s, p.max_rotor_speed_rad_s);
        }
        // Ground contact: an inelastic, sticking impact at z = 0 (static friction holds the
        // vehicle until the thrust lifts it). Attitude dynamics are not constrained: the model
        // has no landing gear, so a tipped vehicle is not righted by the ground.
        if next.p.z <= 0.0 && next.v.z <= 0.0 {
            next.p.z = 0.0;
            next.v = Vector3::zeros();
        }
        self.on_ground = next.p.z <= 0.0 && self.lift_below_weight(&next);
        self.air.advance();
        self.state = PlantState {
            position_m: next.p,
            velocity_m_s: next.v,
            attitude: UnitQuaternion::new_normalize(next.q),
            body_rates_rad_s: next.w,
            rotor_speed_rad_s: next.rotor,
        };
        StepInfo {
            applied_command_rad_s: applied,
            non_finite_entries: non_finite,
            on_ground: self.on_ground,
        }
    }

    fn lift_below_weight(&self, x: &Raw) -> bool {
        let (u1, _) = self.geometry.wrench_from_speeds(&x.rotor);
        let up = UnitQuaternion::new_normalize(x.q) * Vector3::z();
        u1 * up.z <= self.params.mass_kg * self.params.gravity_m_s2
    }

    fn deriv(&self, x: &Raw, command: &[f64; 4], t_s: f64) -> Deriv {
        let p = &self.params;
        let q = UnitQuaternion::new_normalize(x.q);
        let (u1, torque) = self.geometry.wrench_from_speeds(&x.rotor);
        let thrust_world = q * Vector3::new(0.0, 0.0, u1);
        let mut dv = (thrust_world + self.wind.force_n(t_s) + self.drag_n(&q, &x.v, t_s))
            / p.mass_kg
            - Vector3::new(0.0, 0.0, p.gravity_m_s2);
        let mut dp = x.v;
        // On the ground and pushed into it: the normal force and friction cancel the push.
        if x.p.z <= 0.0 && x.v.z <= 0.0 && dv.z < 0.0 {
            dv = Vector3::zeros();
            dp = Vector3::zeros();
        }
        let w = x.w;
        let i = self.inertia;
        let iw = i.component_mul(&w);
        let omega_sum = RotorGeometry::omega_sum(&x.rotor);
        let gyro = Vector3::new(w.y, -w.x, 0.0) * (p.rotor_inertia_kg_m2 * omega_sum);
        let dw = (torque - w.cross(&iw) + gyro).component_div(&i);
        let dq = x.q * Quaternion::new(0.0, w.x, w.y, w.z) * 0.5;
        let mut drotor = [0.0; 4];
        if p.motor_time_constant_s > 0.0 {
            for k in 0..4 {
                drotor[k] = (command[k] - x.rotor[k]) / p.motor_time_constant_s;
            }
        }
        Deriv {
            dp,
            dv,
            dq,
            dw,
            drotor,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> Vehicle {
        Vehicle {
            mass_kg: 1.0,
            gravity_m_s2: 9.8,
            inertia_kg_m2: [4e-3, 4e-3, 8.4e-3],
            arm_length_m: 0.2,
            thrust_coeff_n_s2: 2.72e-5,
            drag_coeff_nm_s2: 1.0e-6,
            rotor_inertia_kg_m2: 6e-5,
            motor_time_constant_s: 0.005,
            min_rotor_speed_rad_s: 0.0,
            max_rotor_speed_rad_s: 500.0,
        }
    }

    fn at(z: f64, rotor: f64) -> PlantState {
        PlantState {
            position_m: Vector3::new(0.0, 0.0, z),
            velocity_m_s: Vector3::zeros(),
            attitude: UnitQuaternion::identity(),
            body_rates_rad_s: Vector3::zeros(),
            rotor_speed_rad_s: [rotor; 4],
        }
    }

    #[test]
    fn hover_equilibrium_holds() {
        // GIVEN a vehicle at 2 m with rotors at the hover speed, WHEN the hover command is held
        // for 10 s, THEN it stays put.
        let p = params();
        let h = p.hover_rotor_speed_rad_s();
        let mut plant = Plant::new(p, Wind::calm(), at(2.0, h)).unwrap();
        for k in 0..10_000 {
            plant.step(&[h; 4], k as f64 * 1e-3, 1e-3);
        }
        let s = plant.state();
        assert!(
            (s.position_m - Vector3::new(0.0, 0.0, 2.0)).norm() < 1e-9,
            "{:?}",
            s.position_m
        );
        assert!(s.body_rates_rad_s.norm() < 1e-12);
    }

    #[test]
    fn free_fall_matches_g() {
        let mut p = params();
        p.motor_time_constant_s = 0.0;
        let mut plant = Plant::new(p, Wind::calm(), at(100.0, 0.0)).unwrap();
        for k in 0..2000 {
            plant.step(&[0.0; 4], k as f64 * 1e-3, 1e-3);
        }
        let s = plant.state();
        // z = 100 − g t²/2 at t = 2 s; RK4 is exact for constant acceleration.
        assert!((s.position_m.z - (100.0 - 0.5 * 9.8 * 4.0)).abs() < 1e-9);
        assert!((s.velocity_m_s.z + 9.8 * 2.0).abs() < 1e-9);
    }

    #[test]
    fn constant_roll_torque_spins_up_at_the_analytic_rate() {
        // Rotors 1, 2 (left) faster than 3, 4 by a fixed amount: τx constant, no yaw torque
        // difference (pairs 1/3 and 2/4 change equally), no gyroscopic coupling while Ω_y = 0.
        let mut p = params();
        p.motor_time_constant_s = 0.0;
        p.gravity_m_s2 = 9.8;
        let (hi, lo) = (320.0, 300.0);
        let cmd = [hi, hi, lo, lo];
        let (_, tau) = p.rotor_geometry().wrench_from_speeds(&cmd);
        let mut plant = Plant::new(p, Wind::calm(), at(50.0, hi)).unwrap();
        let t = 0.2;
        for k in 0..200 {
            plant.step(&cmd, k as f64 * 1e-3, 1e-3);
        }
        let expected = tau.x / 4e-3 * t;
        let got = plant.state().body_rates_rad_s.x;
        assert!(
            (got - expected).abs() < 1e-6 * expected.abs(),
            "{got} vs {expected}"
        );
    }

    #[test]
    fn quaternion_stays_normalised_while_tumbling() {
        let mut p = params();
        p.motor_time_constant_s = 0.0;
        let mut s = at(1000.0, 300.0);
        s.body_rates_rad_s = Vector3::new(3.0, -2.0, 5.0);
        let mut plant = Plant::new(p, Wind::calm(), s).unwrap();
        for k in 0..5000 {
            plant.step(&[330.0, 300.0, 290.0, 310.0], k as f64 * 1e-3, 1e-3);
            assert!((plant.state().attitude.quaternion().norm() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn the_ground_stops_a_falling_vehicle() {
        let mut plant = Plant::new(params(), Wind::calm(), at(2.0, 0.0)).unwrap();
        let mut lowest = f64::MAX;
        for k in 0..3000 {
            plant.step(&[0.0; 4], k as f64 * 1e-3, 1e-3);
            lowest = lowest.min(plant.state().position_m.z);
        }
        assert!(lowest >= 0.0, "fell through the floor: {lowest}");
        assert_eq!(plant.state().position_m.z, 0.0);
        assert_eq!(plant.state().velocity_m_s, Vector3::zeros());
        assert!(plant.on_ground());
    }

    #[test]
    fn motor_lag_is_first_order() {
        let mut p = params();
        p.gravity_m_s2 = 9.8;
        let tau = p.motor_time_constant_s;
        let mut plant = Plant::new(p, Wind::calm(), at(100.0, 300.0)).unwrap();
        for k in 0..5 {
            plant.step(&[400.0; 4], k as f64 * 1e-3, 1e-3);
        }
        let expected = 400.0 - 100.0 * (-0.005 / tau).exp();
        assert!((plant.state().rotor_speed_rad_s[0] - expected).abs() < 1e-3);
    }

    #[test]
    fn commands_are_saturated_and_nan_is_held() {
        let mut plant = Plant::new(params(), Wind::calm(), at(10.0, 300.0)).unwrap();
        let info = plant.step(&[900.0, -5.0, f64::NAN, 300.0], 0.0, 1e-3);
        assert_eq!(info.applied_command_rad_s, [500.0, 0.0, 300.0, 300.0]);
        assert_eq!(info.non_finite_entries, 1);
        assert!(
            plant
                .state()
                .rotor_speed_rad_s
                .iter()
                .all(|w| w.is_finite())
        );
    }

    #[test]
    fn wind_matches_table_3() {
        let w = Wind {
            amplitude_n: Vector3::new(5.0, 4.0, 2.0),
            frequency_hz: Vector3::new(2.0 / 15.0, 2.0 / 15.0, 0.2),
            phase_rad: Vector3::new(
                0.0,
                std::f64::consts::FRAC_PI_2,
                std::f64::consts::FRAC_PI_2,
            ),
        };
        let f0 = w.force_n(0.0);
        assert!((f0 - Vector3::new(0.0, 4.0, 2.0)).norm() < 1e-12);
        // A quarter period of x (15/8 s) later, Fx peaks at 5 N.
        assert!((w.force_n(15.0 / 8.0).x - 5.0).abs() < 1e-12);
    }
}

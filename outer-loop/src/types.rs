//! Plain data types exchanged with the outer loop: vehicle model, reference samples,
//! inputs, attitude targets, step status and statistics.

use nalgebra::{UnitQuaternion, Vector3};

use crate::config::ConfigError;

/// Translational model parameters used by every outer-loop variant (eq. 17).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleModel {
    /// Vehicle mass `m` in kg (paper: 1.0).
    pub mass_kg: f64,
    /// Gravitational acceleration `g` in m/s² (paper: 9.8), acting along world −z.
    pub gravity_m_s2: f64,
    /// Smallest collective thrust the outer loop may command, N (>= 0).
    pub min_thrust_n: f64,
    /// Largest collective thrust the outer loop may command, N (> m g).
    pub max_thrust_n: f64,
}

impl VehicleModel {
    /// The model of the rig's vehicle: its mass, gravity and the thrust range of its rotors.
    pub fn of(v: &rig::config::Vehicle) -> Self {
        Self {
            mass_kg: v.mass_kg,
            gravity_m_s2: v.gravity_m_s2,
            min_thrust_n: v.min_thrust_n(),
            max_thrust_n: v.max_thrust_n(),
        }
    }

    /// Hover thrust `m g` in N.
    pub fn hover_thrust_n(&self) -> f64 {
        self.mass_kg * self.gravity_m_s2
    }

    /// Checks that the model is physically usable; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let fin = |k: &str, v: f64, lo: f64, hi: f64, allowed: &str| {
            if v.is_finite() && v > lo && v <= hi {
                Ok(())
            } else {
                Err(ConfigError::new(k, v, allowed))
            }
        };
        fin("mass_kg", self.mass_kg, 0.0, 1.0e3, "0 < mass_kg <= 1000")?;
        fin(
            "gravity_m_s2",
            self.gravity_m_s2,
            0.0,
            100.0,
            "0 < gravity_m_s2 <= 100",
        )?;
        if !(self.min_thrust_n.is_finite() && self.min_thrust_n >= 0.0) {
            return Err(ConfigError::new(
                "min_thrust_n",
                self.min_thrust_n,
                "finite, >= 0",
            ));
        }
        let hover = self.hover_thrust_n();
        if !(self.max_thrust_n.is_finite() && self.max_thrust_n > hover.max(self.min_thrust_n)) {
            return Err(ConfigError::new(
                "max_thrust_n",
                self.max_thrust_n,
                &format!("finite, > max(min_thrust_n, m g = {hover})"),
            ));
        }
        if self.min_thrust_n >= hover {
            return Err(ConfigError::new(
                "min_thrust_n",
                self.min_thrust_n,
                &format!("< m g = {hover}"),
            ));
        }
        Ok(())
    }
}

/// What the outer loop is told of the state it is given (its `[sensing]`): white noise σ
/// per axis and the age of every sample. All zero is exact state, the rig's truth.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StateSensing {
    /// Position noise σ per axis, m.
    pub position_m: f64,
    /// Velocity noise σ per axis, m/s.
    pub velocity_m_s: f64,
    /// How old the state is when the loop gets it, s.
    pub delay_s: f64,
}

impl StateSensing {
    /// Exact state: no noise, no delay.
    pub const EXACT: Self = Self {
        position_m: 0.0,
        velocity_m_s: 0.0,
        delay_s: 0.0,
    };

    /// What the loops are told of the scenario's `[sensing]` (exact without one).
    pub fn of(sensing: Option<&rig::config::SensingConfig>) -> Self {
        sensing.map_or(Self::EXACT, |s| Self {
            position_m: s.position_noise_m,
            velocity_m_s: s.velocity_noise_m_s,
            delay_s: s.delay_ms * 1e-3,
        })
    }

    /// Whether the state has no noise (both σ zero; it may still be late).
    pub fn is_noise_free(&self) -> bool {
        self.position_m == 0.0 && self.velocity_m_s == 0.0
    }
}

/// One sample of the reference trajectory (the paper's ξ̄_r of eq. 20 plus yaw).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceSample {
    /// Reference position, world frame, m.
    pub position_m: Vector3<f64>,
    /// Reference velocity, world frame, m/s.
    pub velocity_m_s: Vector3<f64>,
    /// Reference acceleration, world frame, m/s² (feed-forward of eq. 21).
    pub acceleration_m_s2: Vector3<f64>,
    /// Reference yaw ψ_r, rad.
    pub yaw_rad: f64,
    /// Reference yaw rate, rad/s (fed forward to the attitude loop).
    pub yaw_rate_rad_s: f64,
}

impl From<&rig::reference::ReferencePoint> for ReferenceSample {
    fn from(r: &rig::reference::ReferencePoint) -> Self {
        Self {
            position_m: Vector3::from(r.position_m),
            velocity_m_s: Vector3::from(r.velocity_m_s),
            acceleration_m_s2: Vector3::from(r.acceleration_m_s2),
            yaw_rad: r.yaw_rad,
            yaw_rate_rad_s: r.yaw_rate_rad_s,
        }
    }
}

impl ReferenceSample {
    /// A sample holding position `p` at rest with yaw `yaw_rad`.
    pub fn hold(p: Vector3<f64>, yaw_rad: f64) -> Self {
        Self {
            position_m: p,
            velocity_m_s: Vector3::zeros(),
            acceleration_m_s2: Vector3::zeros(),
            yaw_rad,
            yaw_rate_rad_s: 0.0,
        }
    }

    pub(crate) fn is_finite(&self) -> bool {
        self.position_m.iter().all(|v| v.is_finite())
            && self.velocity_m_s.iter().all(|v| v.is_finite())
            && self.acceleration_m_s2.iter().all(|v| v.is_finite())
            && self.yaw_rad.is_finite()
            && self.yaw_rate_rad_s.is_finite()
    }
}

/// Input of one outer-loop step.
#[derive(Debug, Clone, Copy)]
pub struct OuterInput<'a> {
    /// Measured position, world frame, m.
    pub position_m: Vector3<f64>,
    /// Measured velocity, world frame, m/s.
    pub velocity_m_s: Vector3<f64>,
    /// Measured attitude, body→world.
    pub attitude: UnitQuaternion<f64>,
    /// Reference preview: `[0]` is now (t_k), `[i]` is t_k + i·dt with the controller's
    /// nominal dt. Its length should be [`crate::OuterController::preview_len`]; a shorter
    /// preview is padded by holding its last sample, an empty one gives a hover target with
    /// status [`OuterStatus::NonFinite`].
    pub reference: &'a [ReferenceSample],
}

/// Setpoint for the inner (attitude) loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeTarget {
    /// Collective thrust U1 along body +z, N, within the model's thrust limits.
    pub thrust_n: f64,
    /// Desired attitude, body→world (ZYX: yaw ψ_r, roll/pitch from eq. 39).
    pub attitude: UnitQuaternion<f64>,
    /// Yaw-rate feed-forward, rad/s (finite difference of the reference yaw preview).
    pub yaw_rate_rad_s: f64,
}

/// Numerical outcome of a step. Not an error: the controller always returns a target.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OuterStatus {
    /// Normal step.
    Ok,
    /// The MPC's QP was not `Solved`; the previous plan shifted one step was applied.
    SolverFallback,
    /// NaN/Inf (or an empty reference) in the input: a level hover-thrust target was
    /// returned and the controller's internal state was left untouched.
    NonFinite,
}

/// Per-step diagnostics (no timing: the library never reads a clock).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepStats {
    /// Interior-point iterations of the QP this step (0 for PD, when not solved, or when the
    /// unconstrained optimum or the active-set method settled it).
    pub qp_iterations: u32,
    /// How the QP was solved this step (`None` without an MPC or when it was not solved).
    pub qp_path: Option<crate::mpc::QpPath>,
    /// Best PSO fitness this step (eq. 35); NaN when PSO did not run.
    pub pso_best_fitness: f64,
    /// PSO compensation Δu = (Δux, Δuy, ΔU1) applied this step (eq. 36–38); zero without PSO.
    /// Units: ux, uy dimensionless (components of the body z axis), U1 in N.
    pub delta_u: [f64; 3],
}

/// Output of one outer-loop step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OuterOutput {
    /// Setpoint for the inner loop.
    pub target: AttitudeTarget,
    /// Numerical outcome of the step.
    pub status: OuterStatus,
    /// Diagnostics.
    pub stats: StepStats,
}

impl OuterOutput {
    /// A normal step of a law with no solver and no PSO.
    pub fn ok(target: AttitudeTarget) -> Self {
        Self {
            target,
            status: OuterStatus::Ok,
            stats: StepStats {
                pso_best_fitness: f64::NAN,
                ..StepStats::default()
            },
        }
    }
}

//! Shared test fixtures: configs, the helix reference and a simple closed-loop plant
//! (point mass driven by a thrust vector with first-order attitude and thrust lags,
//! optional harmonic wind forces of the paper's Table 3).
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use nalgebra::{UnitQuaternion, Vector3};
use outer_loop::{
    OuterConfig, OuterController, OuterInput, OuterOutput, ReferenceSample, VehicleModel,
};

pub const MODEL: VehicleModel = VehicleModel {
    mass_kg: 1.0,
    gravity_m_s2: 9.8,
    min_thrust_n: 0.5,
    max_thrust_n: 27.0,
};
pub const DT: f64 = 0.02;

pub fn config(controller: &str, max_speed: Option<f64>) -> OuterConfig {
    let speed = max_speed
        .map(|v| format!("max_speed_m_s = {v}"))
        .unwrap_or_default();
    let s = format!(
        r#"
controller = "{controller}"
tilt_limit_deg = 40.0
[pd]
kp_per_s2 = [4.0, 4.0, 6.0]
kd_per_s = [3.2, 3.2, 4.0]
[geometric]
kx_per_s2 = [4.0, 4.0, 6.0]
kv_per_s = [3.2, 3.2, 4.0]
[mpc]
prediction_horizon = 75
control_horizon = 10
q_z_diag = [40.0, 1.0]
q_z_integral = 1.0
r_z = 1.0
q_xy_diag = [40.0, 40.0, 1.0, 1.0]
q_xy_integral = 1.0
r_xy_diag = [1.0, 1.0]
integral_limit_m_s = 2.0
{speed}
[pso]
particles = 10
iterations = 8
inertia_start = 0.9
inertia_end = 0.4
c1 = 0.8
c2 = 0.8
lambda0 = 0.7
delta_u_bound = [0.6, 0.6, 4.0]
seed = 1
"#
    );
    toml::from_str(&s).unwrap()
}

/// `[outer]` of `configs/params/tuned.toml` with `controller = "mpc"`.
pub fn tuned_mpc() -> OuterConfig {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/params/tuned.toml");
    let set: toml::Table = std::fs::read_to_string(path).unwrap().parse().unwrap();
    let mut outer = set["outer"].as_table().unwrap().clone();
    outer.insert("controller".into(), toml::Value::String("mpc".into()));
    let cfg: OuterConfig = toml::Value::Table(outer).try_into().unwrap();
    assert!(cfg.observer.is_some(), "the tuned set has an observer");
    assert_eq!(cfg.mpc.as_ref().unwrap().q_xy_integral, 0.0);
    assert_eq!(cfg.mpc.as_ref().unwrap().q_z_integral, 0.0);
    cfg
}

/// Helix of section 5.1 at time t.
pub fn helix(t: f64) -> ReferenceSample {
    let w = std::f64::consts::PI / 5.0;
    let (s, c) = (w * t).sin_cos();
    ReferenceSample {
        position_m: Vector3::new(5.0 * s, 5.0 * c, 0.5 * t),
        velocity_m_s: Vector3::new(5.0 * w * c, -5.0 * w * s, 0.5),
        acceleration_m_s2: Vector3::new(-5.0 * w * w * s, -5.0 * w * w * c, 0.0),
        yaw_rad: 0.0,
        yaw_rate_rad_s: 0.0,
    }
}

/// Harmonic wind forces of Table 3, N.
pub fn wind(t: f64) -> Vector3<f64> {
    let tau = std::f64::consts::TAU;
    Vector3::new(
        5.0 * (tau * (2.0 / 15.0) * t).sin(),
        4.0 * (tau * (2.0 / 15.0) * t + std::f64::consts::FRAC_PI_2).sin(),
        2.0 * (tau * 0.2 * t + std::f64::consts::FRAC_PI_2).sin(),
    )
}

#[derive(Debug, Clone)]
pub struct PointMass {
    pub p: Vector3<f64>,
    pub v: Vector3<f64>,
    pub q: UnitQuaternion<f64>,
    pub thrust: f64,
    pub tau_att_s: f64,
    pub tau_thrust_s: f64,
}

impl PointMass {
    pub fn at_rest() -> Self {
        Self {
            p: Vector3::zeros(),
            v: Vector3::zeros(),
            q: UnitQuaternion::identity(),
            thrust: MODEL.mass_kg * MODEL.gravity_m_s2,
            tau_att_s: 0.05,
            tau_thrust_s: 0.02,
        }
    }

    /// What the outer loop measures of this state, with the reference preview `reference`.
    pub fn input<'a>(&self, reference: &'a [ReferenceSample]) -> OuterInput<'a> {
        OuterInput {
            position_m: self.p,
            velocity_m_s: self.v,
            attitude: self.q,
            reference,
        }
    }

    /// Advances `dt` with 1 ms substeps towards the commanded attitude/thrust.
    pub fn advance(
        &mut self,
        t0: f64,
        dt: f64,
        q_cmd: &UnitQuaternion<f64>,
        thrust_cmd: f64,
        wind_on: bool,
    ) {
        let force = |t: f64| if wind_on { wind(t) } else { Vector3::zeros() };
        self.advance_with(t0, dt, q_cmd, thrust_cmd, &force);
    }

    /// As [`Self::advance`] with the external force `force(t)` (N, world frame).
    pub fn advance_with(
        &mut self,
        t0: f64,
        dt: f64,
        q_cmd: &UnitQuaternion<f64>,
        thrust_cmd: f64,
        force: &dyn Fn(f64) -> Vector3<f64>,
    ) {
        let n = (dt / 0.001).round().max(1.0) as usize;
        let h = dt / n as f64;
        for k in 0..n {
            let t = t0 + k as f64 * h;
            let aq = 1.0 - (-h / self.tau_att_s).exp();
            self.q = self.q.slerp(q_cmd, aq);
            let at = 1.0 - (-h / self.tau_thrust_s).exp();
            self.thrust += (thrust_cmd - self.thrust) * at;
            let f_wind = force(t);
            let acc = (self.thrust * (self.q * Vector3::z()) + f_wind) / MODEL.mass_kg
                - Vector3::new(0.0, 0.0, MODEL.gravity_m_s2);
            self.p += h * self.v + 0.5 * h * h * acc;
            self.v += h * acc;
        }
    }
}

#[derive(Debug, Clone, Default)]
pub struct RunLog {
    pub t: Vec<f64>,
    pub err: Vec<Vector3<f64>>,
    pub vel: Vec<Vector3<f64>>,
    pub out: Vec<OuterOutput>,
}

impl RunLog {
    /// Max and RMS of the position-error norm for t >= t_from.
    pub fn error_after(&self, t_from: f64) -> (f64, f64) {
        let e: Vec<f64> = self
            .t
            .iter()
            .zip(&self.err)
            .filter(|(t, _)| **t >= t_from)
            .map(|(_, e)| e.norm())
            .collect();
        let max = e.iter().cloned().fold(0.0, f64::max);
        let rms = (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt();
        (max, rms)
    }
}

/// Flies the helix for `duration` s and logs every step.
pub fn fly(ctrl: &mut OuterController, duration: f64, wind_on: bool) -> RunLog {
    let mut plant = PointMass::at_rest();
    let mut log = RunLog::default();
    let steps = (duration / DT).round() as usize;
    let n = ctrl.preview_len();
    for k in 0..steps {
        let t = k as f64 * DT;
        let refs: Vec<ReferenceSample> = (0..n).map(|i| helix(t + i as f64 * DT)).collect();
        let input = plant.input(&refs);
        let out = ctrl.step(&input, DT);
        log.t.push(t);
        log.err.push(plant.p - refs[0].position_m);
        log.vel.push(plant.v);
        log.out.push(out);
        plant.advance(t, DT, &out.target.attitude, out.target.thrust_n, wind_on);
    }
    log
}

//! `rig bench controllers`: per-step compute time of every controller variant, measured
//! in-process (no IPC) on the scenario's closed loop, so the numbers are the algorithms' own
//! cost on this machine: p50 / p99 / max, and clarabel's iterations for the MPC variants.
//!
//! The closed loop is the plant library driven at the scenario's rates; each variant flies the
//! whole scenario, and only its `step` (plus allocation for the inner loop) is timed. The PSO's
//! share of a PSMC step is reported as the paired difference between the PSMC and the MPC
//! variants on the same scenario (the library has no clock, by design), and beside it the PSO
//! alone on a representative step. The MPC variants fly three times, once per way of solving
//! the QP (`outer_loop::mpc::QpMethod`): the unconstrained optimum where it is feasible, else
//! the active-set method from the step before, else the kept solver (what the rig runs);
//! Clarabel's kept solver, its data updated in place, at every step; and a new solver every
//! step (the cold path). The ratios of their p99 to the cold path's are printed and written,
//! with the shares of steps the unconstrained optimum and the active-set method settled.

use std::time::Instant;

use anyhow::{Context, Result};
use nalgebra::Vector3;
use serde_json::{Value, json};
use strum::VariantArray;

use inner_loop::allocation::Allocator;
use inner_loop::config::{ControllerKind, InnerConfig};
use inner_loop::{AttitudeModel, InnerController, InnerInput};
use outer_loop::mpc::{QpMethod, QpPath};
use outer_loop::{
    OuterConfig, OuterController, OuterInput, OuterVariant, ReferenceSample, VehicleModel,
};
use rig::stats::NsHistogram;

use supervisor::run::FullScenario;

/// Timings of one closed-loop flight.
struct Flight {
    outer: NsHistogram,
    inner: NsHistogram,
    qp_iterations: Vec<u32>,
    /// Outer steps by the way their QP was solved (steps not solved are not counted).
    qp_paths: std::collections::HashMap<QpPath, usize>,
    mae_after_5s: [f64; 3],
}

/// Flies scenario `s` with the given loops, the MPC's QP solved by `method`.
fn fly(
    s: &FullScenario,
    outer_cfg: &OuterConfig,
    inner_cfg: &InnerConfig,
    method: QpMethod,
) -> Result<Flight> {
    let v = &s.vehicle;
    let i = &s.initial;
    let geometry = plant::scenario::geometry(s);
    let mut plant = plant::scenario::plant(s)?;
    let outer_dt = 1.0 / f64::from(s.rates.outer_hz);
    let inner_dt = 1.0 / f64::from(s.rates.inner_hz);
    let model = VehicleModel::of(v);
    let mut outer =
        OuterController::new(outer_cfg, &model, outer_dt).context("outer controller")?;
    if let Some(mpc) = outer.mpc_mut() {
        mpc.set_qp_method(method);
    }
    let mut inner = InnerController::new(inner_cfg, &AttitudeModel::of(v), inner_dt)
        .context("inner controller")?;
    let alloc = Allocator::new(&geometry, v.min_rotor_speed_rad_s, v.max_rotor_speed_rad_s)?;
    let dt = s.rates.plant_period_ns() as f64 * 1e-9;
    let (ri, ro) = (s.rates.inner_ratio(), s.rates.outer_ratio());
    let mut flight = Flight {
        outer: NsHistogram::new(),
        inner: NsHistogram::new(),
        qp_iterations: Vec::new(),
        qp_paths: std::collections::HashMap::new(),
        mae_after_5s: [0.0; 3],
    };
    let mut preview = Vec::new();
    let mut target = None;
    let mut cmd = [i.rotor_speed_rad_s; 4];
    let mut late = 0usize;
    for k in 0..s.plant_steps() {
        let t = k as f64 * dt;
        let st = *plant.state();
        if k % ro == 0 {
            preview.clear();
            for j in 0..outer.preview_len().max(1) {
                let r = s.reference.at(t + j as f64 * outer_dt);
                preview.push(ReferenceSample::from(&r));
            }
            let input = OuterInput {
                position_m: st.position_m,
                velocity_m_s: st.velocity_m_s,
                attitude: st.attitude,
                reference: &preview,
            };
            let t0 = Instant::now();
            let out = outer.step(&input, outer_dt);
            flight.outer.record(t0.elapsed().as_nanos() as u64);
            flight.qp_iterations.push(out.stats.qp_iterations);
            if let Some(path) = out.stats.qp_path {
                *flight.qp_paths.entry(path).or_default() += 1;
            }
            target = Some((out.target, s.reference.at(t).speed_m_s()));
        }
        if k % ri == 0
            && let Some((tg, speed)) = target
        {
            let input = InnerInput {
                attitude: st.attitude,
                body_rates_rad_s: st.body_rates_rad_s,
                attitude_sp: tg.attitude,
                thrust_sp_n: tg.thrust_n,
                yaw_rate_sp_rad_s: tg.yaw_rate_rad_s,
                reference_speed_m_s: speed,
            };
            let t0 = Instant::now();
            let out = inner.step(&input, inner_dt);
            let a = alloc.allocate(&out.wrench);
            flight.inner.record(t0.elapsed().as_nanos() as u64);
            cmd = a.rotor_speed_rad_s;
        }
        plant.step(&cmd, t, dt);
        if t >= 5.0 {
            let r = s.reference.at(t + dt);
            for a in 0..3 {
                flight.mae_after_5s[a] += (plant.state().position_m[a] - r.position_m[a]).abs();
            }
            late += 1;
        }
    }
    for e in &mut flight.mae_after_5s {
        *e /= late.max(1) as f64;
    }
    Ok(flight)
}

/// Times the PSO stage alone, 1000 times, on the fitness the scenario configures: the
/// rollout fitness (`[outer.pso.rollout]`: `steps` periods of a plan near hover, a few cm off
/// the reference; with the closed-loop continuation the MPC's own feedback gains on a
/// prediction along the reference) or the eq. (35) one-step fitness of a representative helix step (MPC input
/// near hover, a measured mismatch of a few cm and cm/s).
fn pso_alone(
    cfg: &outer_loop::config::PsoConfig,
    outer: &OuterConfig,
    s: &FullScenario,
) -> NsHistogram {
    use outer_loop::ThrustLimits;
    use outer_loop::config::{MpcInputs, RolloutContinuation};
    use outer_loop::mpc::{Linearisation, Mpc};
    use outer_loop::psmc::{
        ClosedLoop, CompensationProblem, PredictedState, RolloutProblem, ThrustLaw,
    };
    use outer_loop::pso::{Pso, PsoParams};
    let hover = s.vehicle.mass_kg * s.vehicle.gravity_m_s2;
    let dt = 1.0 / f64::from(s.rates.outer_hz);
    let problem = CompensationProblem {
        predicted_error: [[0.02, -0.05], [-0.03, 0.04], [0.01, 0.0]],
        mismatch: [[0.01, 0.03], [-0.01, -0.02], [0.0, 0.01]],
        velocity_gain: [
            dt * hover / s.vehicle.mass_kg,
            dt * hover / s.vehicle.mass_kg,
            dt / s.vehicle.mass_kg,
        ],
        weights: [[40.0, 1.0], [40.0, 1.0], [40.0, 1.0]],
        reference_velocity_m_s: [3.1, -0.2, 0.5],
        u_mpc: [0.1, -0.05, hover],
        lambda: cfg.lambda0 * 1.05,
        dt_s: dt,
        max_speed_m_s: None,
        limits: ThrustLimits {
            min_thrust_n: s.vehicle.min_thrust_n(),
            max_thrust_n: s.vehicle.max_thrust_n(),
            tilt_limit_rad: outer.tilt_limit_deg.to_radians(),
        },
    };
    let mut pso = Pso::<3>::new(
        PsoParams {
            particles: cfg.particles,
            iterations: cfg.iterations,
            inertia_start: cfg.inertia_start,
            inertia_end: cfg.inertia_end,
            c1: cfg.c1,
            c2: cfg.c2,
        },
        cfg.seed,
    );
    let hi = cfg.delta_u_bound;
    let lo = hi.map(|b| -b);
    let mut h = NsHistogram::new();
    let Some(rollout) = &cfg.rollout else {
        for _ in 0..1000 {
            let t0 = Instant::now();
            let r = pso.optimise(&lo, &hi, None, |du| problem.fitness(du));
            h.record(t0.elapsed().as_nanos() as u64);
            std::hint::black_box(r);
        }
        return h;
    };
    let mpc = outer.mpc.as_ref();
    let tau = mpc.and_then(|m| m.attitude_time_constant_s);
    let thrust_law = mpc.map_or(ThrustLaw::CommandedTilt, |m| ThrustLaw::for_mpc(m, dt));
    let plan = vec![[0.02, -0.01, hover]; rollout.steps];
    let reference =
        vec![ReferenceSample::hold(Vector3::new(0.0, 0.0, 1.0), 0.0); rollout.steps + 1];
    // the closed-loop continuation: the MPC's own gains, its plan in its input units (the
    // same commands), and a prediction on the reference
    let mut closed = None;
    if rollout.continuation == RolloutContinuation::ClosedLoop
        && let Some(mcfg) = mpc
    {
        let model = VehicleModel::of(&s.vehicle);
        let mut m = Mpc::new(mcfg, &model, outer.tilt_limit_deg.to_radians(), dt);
        let lin = Linearisation {
            thrust_n: hover,
            cos_tilt: 1.0,
        };
        if let Some(gains) = m.feedback_gains(&lin) {
            let form = m.input_form();
            let g = s.vehicle.gravity_m_s2;
            let mpc_plan: Vec<[f64; 3]> = match form.inputs {
                MpcInputs::SpecificThrust => plan.iter().map(|u| [u[0] * g, u[1] * g, g]).collect(),
                MpcInputs::ThrustDirection => plan.clone(),
            };
            let predicted: Vec<PredictedState> = reference[1..]
                .iter()
                .zip(&mpc_plan)
                .map(|(r, u)| PredictedState {
                    position_m: r.position_m,
                    velocity_m_s: r.velocity_m_s,
                    achieved: [u[0], u[1]],
                })
                .collect();
            closed = Some((mpc_plan, predicted, gains, form));
        }
    }
    let fitness = RolloutProblem {
        position_m: Vector3::new(0.03, -0.02, 1.01),
        velocity_m_s: Vector3::new(0.05, 0.02, 0.0),
        body_z: Vector3::z(),
        plan: &plan,
        reference: &reference,
        disturbance_m_s2: Vector3::new(0.5, -0.3, 0.1),
        cos_tilt: 1.0,
        attitude_time_constant_s: tau,
        thrust_law,
        weights: mpc.map_or([[40.0, 1.0]; 3], |m| {
            [
                [m.q_xy_diag[0], m.q_xy_diag[2]],
                [m.q_xy_diag[1], m.q_xy_diag[3]],
                m.q_z_diag,
            ]
        }),
        lambda: rollout.lambda,
        steps: rollout.steps,
        dt_s: dt,
        mass_kg: s.vehicle.mass_kg,
        gravity_m_s2: s.vehicle.gravity_m_s2,
        limits: problem.limits,
        closed_loop: closed
            .as_ref()
            .map(|(plan, predicted, gains, form)| ClosedLoop {
                plan,
                predicted,
                gains: *gains,
                form: *form,
            }),
    };
    // as the controller runs it: the attitude path shared by thrust-only candidates computed
    // once per swarm run, inside the time
    let mut path = Vec::new();
    for _ in 0..1000 {
        let t0 = Instant::now();
        fitness.thrust_only_path(&mut path);
        let r = pso.optimise(&lo, &hi, None, |du| fitness.fitness_on_path(du, &path));
        h.record(t0.elapsed().as_nanos() as u64);
        std::hint::black_box(r);
    }
    h
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1000.0
}

fn row(label: &str, h: &NsHistogram) -> Value {
    let p = h.percentiles();
    println!(
        "{label:<26} {:>8} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
        p.count,
        us(p.p50_ns),
        us(p.p90_ns),
        us(p.p99_ns),
        us(p.max_ns)
    );
    json!({ "steps": p.count, "p50_us": us(p.p50_ns), "p90_us": us(p.p90_ns), "p99_us": us(p.p99_ns), "max_us": us(p.max_ns) })
}

/// Runs the controller benchmark on scenario `s`; prints a table and returns it as JSON.
pub fn controllers(s: &FullScenario) -> Result<Value> {
    let mut out = serde_json::Map::new();
    println!(
        "{:<26} {:>8} {:>9} {:>9} {:>9} {:>9}",
        "step [us]", "steps", "p50", "p90", "p99", "max"
    );
    // Outer variants, each with the scenario's inner loop set to LQR.
    let mut inner_lqr = s.inner.clone();
    inner_lqr.controller = ControllerKind::Lqr;
    let mut p99 = std::collections::HashMap::new();
    // Every registered controller; those that run an MPC once per way of solving its QP.
    let model = VehicleModel::of(&s.vehicle);
    let outer_dt = 1.0 / f64::from(s.rates.outer_hz);
    let mut flights = Vec::new();
    let mut with_mpc = Vec::new();
    for &variant in OuterVariant::VARIANTS {
        let mut cfg = s.outer.clone();
        cfg.controller = variant;
        match OuterController::new(&cfg, &model, outer_dt) {
            Ok(mut c) => {
                if c.mpc_mut().is_some() {
                    with_mpc.push(variant.name());
                    for method in [QpMethod::ActiveSet, QpMethod::Kept, QpMethod::Cold] {
                        flights.push((cfg.clone(), Some(method)));
                    }
                } else {
                    flights.push((cfg, None));
                }
            }
            Err(e) => {
                println!("{:<26} not flown: {e}", format!("outer {}", variant.name()));
                out.insert(
                    format!("outer_{}", variant.name()),
                    json!({ "not_flown": e.to_string() }),
                );
            }
        }
    }
    for (cfg, method) in flights {
        let variant = cfg.controller;
        let f = fly(s, &cfg, &inner_lqr, method.unwrap_or_default())
            .with_context(|| format!("outer {}", variant.name()))?;
        // the rig's way keeps the plain name and key; the comparisons are suffixed
        let (label, key) = match method {
            Some(QpMethod::Kept) => (
                format!("outer {} (kept solver)", variant.name()),
                format!("outer_{}_kept", variant.name()),
            ),
            Some(QpMethod::Cold) => (
                format!("outer {} (cold solver)", variant.name()),
                format!("outer_{}_cold", variant.name()),
            ),
            Some(QpMethod::ActiveSet) | None => (
                format!("outer {}", variant.name()),
                format!("outer_{}", variant.name()),
            ),
        };
        let mut v = row(&label, &f.outer);
        let p = v["p99_us"].as_f64().unwrap_or(f64::NAN);
        p99.insert(key.clone(), p);
        out.insert(format!("{key}_p99_us"), json!(p));
        if method.is_some() {
            let mut it = f.qp_iterations.clone();
            it.sort_unstable();
            let (p50, max) = (
                it.get(it.len() / 2).copied().unwrap_or(0),
                it.last().copied().unwrap_or(0),
            );
            if method == Some(QpMethod::ActiveSet) {
                let steps = f.qp_iterations.len().max(1) as f64;
                let share = |p| f.qp_paths.get(&p).copied().unwrap_or(0) as f64 / steps;
                let (free, active) = (share(QpPath::Unconstrained), share(QpPath::ActiveSet));
                println!(
                    "{:<26} unconstrained optimum {:.1} %, active set {:.1} %, clarabel {:.1} % of steps",
                    "",
                    100.0 * free,
                    100.0 * active,
                    100.0 * share(QpPath::Kept)
                );
                v["unconstrained_share"] = json!(free);
                v["active_set_share"] = json!(active);
            }
            println!("{:<26} clarabel iterations p50 {p50}, max {max}", "");
            v["clarabel_iterations"] = json!({ "p50": p50, "max": max });
        }
        v["mae_after_5s_m"] = json!(f.mae_after_5s);
        out.insert(key, v);
    }
    for name in with_mpc {
        let cold = p99[&format!("outer_{name}_cold")];
        for (way, key) in [
            ("rig", format!("outer_{name}")),
            ("kept", format!("outer_{name}_kept")),
        ] {
            let ratio = p99[&key] / cold;
            println!(
                "{:<26} p99 {way} / cold solver = {ratio:.2}",
                format!("  outer {name}")
            );
            out.insert(format!("{key}_p99_over_cold"), json!(ratio));
        }
    }
    if let Some(pso) = &s.outer.pso {
        let h = pso_alone(pso, &s.outer, s);
        out.insert("outer_pso_alone".into(), row("  of which PSO (alone)", &h));
    }
    // Inner variants, each with the PD outer loop.
    let mut outer_pd = s.outer.clone();
    outer_pd.controller = OuterVariant::Pd;
    for &kind in ControllerKind::VARIANTS {
        let mut cfg = s.inner.clone();
        cfg.controller = kind;
        let built = inner_loop::InnerController::new(
            &cfg,
            &AttitudeModel::of(&s.vehicle),
            1.0 / f64::from(s.rates.inner_hz),
        );
        let name = match built {
            Ok(c) => c.variant().name(),
            Err(e) => {
                println!("{:<26} not flown: {e}", format!("inner {}", kind.name()));
                out.insert(
                    format!("inner_{}", kind.name()),
                    json!({ "not_flown": e.to_string() }),
                );
                continue;
            }
        };
        let f = fly(s, &outer_pd, &cfg, QpMethod::default())?;
        let mut v = row(&format!("inner {name} (+ allocation)"), &f.inner);
        v["mae_after_5s_m"] = json!(f.mae_after_5s);
        out.insert(format!("inner_{name}"), v);
    }
    Ok(Value::Object(out))
}

//! `rig bench controllers`: per-step compute time of every controller variant, measured
//! in-process (no IPC) on the scenario's closed loop, so the numbers are the algorithms' own
//! cost on this machine: p50 / p99 / max, and clarabel's iterations for the MPC variants.
//!
//! The closed loop is the rig's own: the plant, outer and inner stages stepped in one process
//! in the lockstep order (`rig::inproc`), with the scenario's sensing, failsafes and `dt`
//! clamp, as `rig bench lockstep`'s in-process run flies them. Each variant flies the whole
//! scenario, and each stage's compute per cycle is timed as its process times it (the outer
//! stage with its reference preview, the inner stage with its allocation). The PSO's
//! share of a PSMC step is reported as the paired difference between the PSMC and the MPC
//! variants on the same scenario (the library has no clock, by design), and beside it the PSO
//! alone on a representative step. The MPC variants fly three times, once per way of solving
//! the QP (`outer_loop::mpc::QpMethod`): the unconstrained optimum where it is feasible, else
//! the active-set method from the step before, else the kept solver (what the rig runs);
//! Clarabel's kept solver, its data updated in place, at every step; and a new solver every
//! step (the cold path). The ratios of their p99 to the cold path's are printed and written,
//! with the shares of steps the unconstrained optimum and the active-set method settled.

use std::collections::HashMap;
use std::time::Instant;

use anyhow::{Context, Result};
use nalgebra::Vector3;
use serde_json::{Value, json};
use strum::VariantArray;

use inner_loop::AttitudeModel;
use inner_loop::config::{ControllerKind, InnerConfig};
use inner_loop::stage::InnerStage;
use outer_loop::ThrustLimits;
use outer_loop::config::{MpcInputs, RolloutContinuation};
use outer_loop::mpc::{InputForm, Linearisation, Mpc, QpMethod, QpPath};
use outer_loop::psmc::{
    ClosedLoop, CompensationProblem, PredictedState, RolloutProblem, ThrustLaw,
};
use outer_loop::pso::Pso;
use outer_loop::stage::OuterStage;
use outer_loop::{OuterConfig, OuterController, OuterVariant, ReferenceSample, VehicleModel};
use plant::stage::PlantStage;
use rig::inproc::{Published, Schedules};
use rig::msg::{AttitudeSetpoint, VehicleState};
use rig::stage::{Counts, Cycle, Stage};
use rig::stats::{CycleStats, NsHistogram};

use supervisor::run::FullScenario;

/// Timings of one closed-loop flight.
struct Flight {
    outer: NsHistogram,
    inner: NsHistogram,
    qp_iterations: Vec<u32>,
    /// Outer steps by the way their QP was solved (steps not solved are not counted).
    qp_paths: HashMap<QpPath, usize>,
    mae_after_5s: [f64; 3],
}

/// The outer loop's stage with the diagnostics of each step kept: the QP's iterations and
/// the way it was solved, which the stage's process does not report.
struct Probed {
    stage: OuterStage,
    qp_iterations: Vec<u32>,
    qp_paths: HashMap<QpPath, usize>,
}

impl Stage for Probed {
    type Output = AttitudeSetpoint;

    fn variant(&self) -> u32 {
        self.stage.variant()
    }

    fn step(&mut self, cycle: &Cycle, stats: &mut CycleStats) -> Option<AttitudeSetpoint> {
        let out = self.stage.step(cycle, stats);
        let step = self.stage.last_step();
        self.qp_iterations.push(step.qp_iterations);
        if let Some(path) = step.qp_path {
            *self.qp_paths.entry(path).or_default() += 1;
        }
        out
    }

    fn observe(&mut self, state: &VehicleState) {
        self.stage.observe(state);
    }

    fn end_of_run(&mut self, state: &VehicleState) -> Option<AttitudeSetpoint> {
        self.stage.end_of_run(state)
    }

    fn counts(&self) -> Counts {
        self.stage.counts()
    }
}

/// Flies scenario `s` with the given loops, the MPC's QP solved by `method`: the real plant,
/// outer and inner stages in the rig's lockstep order, in this process (`rig::inproc`, as
/// `rig bench lockstep` flies them), so the times are each stage's compute per cycle as its
/// process measures it (the inner loop's with its allocation).
fn fly(
    s: &FullScenario,
    outer_cfg: &OuterConfig,
    inner_cfg: &InnerConfig,
    method: QpMethod,
) -> Result<Flight> {
    let none = toml::Value::Table(toml::Table::new());
    let mut stage = OuterStage::new(&s.with_loops(outer_cfg.clone(), none.clone()))
        .context("outer controller")?;
    if let Some(mpc) = stage.controller_mut().mpc_mut() {
        mpc.set_qp_method(method);
    }
    let mut outer = Probed {
        stage,
        qp_iterations: Vec::new(),
        qp_paths: HashMap::new(),
    };
    let mut inner =
        InnerStage::new(&s.with_loops(none, inner_cfg.clone())).context("inner controller")?;
    let mut plant = PlantStage::new(s).context("plant")?;
    let (mut sum, mut late) = ([0.0; 3], 0usize);
    let stats = rig::inproc::lockstep(
        &mut plant,
        &mut outer,
        &mut inner,
        Schedules::lockstep(s),
        s.plant_steps(),
        |msg| {
            if let Published::State(st) = msg {
                let t = st.sim_time_ns as f64 * 1e-9;
                if t > 5.0 {
                    let r = s.reference.at(t);
                    for (e, (p, r)) in sum.iter_mut().zip(st.position_m.iter().zip(r.position_m)) {
                        *e += (p - r).abs();
                    }
                    late += 1;
                }
            }
            Ok::<(), anyhow::Error>(())
        },
    )?;
    Ok(Flight {
        outer: stats.outer.compute,
        inner: stats.inner.compute,
        qp_iterations: outer.qp_iterations,
        qp_paths: outer.qp_paths,
        mae_after_5s: sum.map(|e| e / late.max(1) as f64),
    })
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
    let hover = s.vehicle.mass_kg * s.vehicle.gravity_m_s2;
    let dt = 1.0 / f64::from(s.rates.outer_hz);
    let problem = one_step_problem(cfg, outer, s);
    let mut pso = Pso::<3>::new(cfg.params(), cfg.seed);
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
    let closed = match (rollout.continuation, mpc) {
        (RolloutContinuation::ClosedLoop, Some(mcfg)) => {
            closed_loop(mcfg, outer, s, &plan, &reference)
        }
        _ => None,
    };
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

/// The eq. (35) one-step problem of a representative helix step: the MPC's input near hover,
/// a measured mismatch of a few cm and cm/s.
fn one_step_problem(
    cfg: &outer_loop::config::PsoConfig,
    outer: &OuterConfig,
    s: &FullScenario,
) -> CompensationProblem {
    let hover = s.vehicle.mass_kg * s.vehicle.gravity_m_s2;
    let dt = 1.0 / f64::from(s.rates.outer_hz);
    CompensationProblem {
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
    }
}

/// What the rollout's closed-loop continuation needs along `reference` with `plan` near hover:
/// the plan in the MPC's input units (the same commands), the prediction it follows, the
/// MPC's own feedback gains and its input form; `None` where the MPC has no gain.
fn closed_loop(
    mcfg: &outer_loop::config::MpcConfig,
    outer: &OuterConfig,
    s: &FullScenario,
    plan: &[[f64; 3]],
    reference: &[ReferenceSample],
) -> Option<Continuation> {
    let hover = s.vehicle.mass_kg * s.vehicle.gravity_m_s2;
    let dt = 1.0 / f64::from(s.rates.outer_hz);
    let model = VehicleModel::of(&s.vehicle);
    let mut m = Mpc::new(mcfg, &model, outer.tilt_limit_deg.to_radians(), dt);
    let lin = Linearisation {
        thrust_n: hover,
        cos_tilt: 1.0,
    };
    let gains = m.feedback_gains(&lin)?;
    let form = m.input_form();
    let g = s.vehicle.gravity_m_s2;
    let mpc_plan: Vec<[f64; 3]> = match form.inputs {
        MpcInputs::SpecificThrust => plan.iter().map(|u| [u[0] * g, u[1] * g, g]).collect(),
        MpcInputs::ThrustDirection => plan.to_vec(),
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
    Some((mpc_plan, predicted, gains, form))
}

/// The closed-loop continuation's parts: the plan in the MPC's units, the prediction, the
/// MPC's feedback gains and its input form.
type Continuation = (Vec<[f64; 3]>, Vec<PredictedState>, [[f64; 4]; 3], InputForm);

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
    let mut p99 = HashMap::new();
    let (flights, with_mpc) = outer_flights(s, &mut out);
    for (cfg, method) in flights {
        let variant = cfg.controller;
        let f = fly(s, &cfg, &inner_lqr, method.unwrap_or_default())
            .with_context(|| format!("outer {}", variant.name()))?;
        // the rig's way keeps the plain name and key; the comparisons are suffixed
        let suffix = match method {
            Some(QpMethod::Kept) => Some(("kept solver", "kept")),
            Some(QpMethod::Cold) => Some(("cold solver", "cold")),
            Some(QpMethod::ActiveSet) | None => None,
        };
        let (label, key) = match suffix {
            Some((way, k)) => (
                format!("outer {} ({way})", variant.name()),
                format!("outer_{}_{k}", variant.name()),
            ),
            None => (
                format!("outer {}", variant.name()),
                format!("outer_{}", variant.name()),
            ),
        };
        let v = outer_row(&label, &f, method);
        let p = v["p99_us"].as_f64().unwrap_or(f64::NAN);
        p99.insert(key.clone(), p);
        out.insert(format!("{key}_p99_us"), json!(p));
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
    inner_rows(s, &mut out)?;
    Ok(Value::Object(out))
}

/// The outer flights to make: every registered controller from the scenario's `[outer]`,
/// those that run an MPC once per way of solving its QP (with the names of those); one that
/// cannot be built from it is printed and written to `out` as not flown.
fn outer_flights(
    s: &FullScenario,
    out: &mut serde_json::Map<String, Value>,
) -> (Vec<(OuterConfig, Option<QpMethod>)>, Vec<&'static str>) {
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
    (flights, with_mpc)
}

/// An outer flight's row, printed and as JSON: its step times, and for an MPC solved by
/// `method` Clarabel's iterations (and, the rig's way, the shares of steps each path settled).
fn outer_row(label: &str, f: &Flight, method: Option<QpMethod>) -> Value {
    let mut v = row(label, &f.outer);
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
    v
}

/// Every registered inner controller from the scenario's `[inner]`, each with the PD outer
/// loop: its rows printed and written to `out` (one that cannot be built, as not flown).
fn inner_rows(s: &FullScenario, out: &mut serde_json::Map<String, Value>) -> Result<()> {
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
    Ok(())
}

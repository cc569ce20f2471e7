//! Checks the outer-loop MPC's constrained QP solve (Clarabel) against an independent
//! interior-point solver (ECOS through cvxpy) on the same matrices.
//!
//! Each case below is one MPC problem (error state, reference preview, operating point).
//! `Mpc::qp_data` exports the conic QP that `Mpc::solve` hands to Clarabel; the script
//! `reference/mpc_reference.py` rebuilds it with its own reading of the cone encoding,
//! solves it with ECOS and records the optimum in `reference/mpc_reference.json`. Here the
//! stored QP must equal the one the MPC builds today (else the reference is stale and must be
//! regenerated), and Clarabel's first input and objective must match ECOS's within
//! [`U_REL_TOL`] and [`J_REL_TOL`]. The cases cover unconstrained optima and optima with the
//! tilt cone, the upper or lower thrust row, and the soft speed rows active, and, with
//! specific-thrust inputs, the tilt cone and the thrust-ceiling cone; the set of active
//! constraint kinds ECOS finds must be the one each case is built for.
//!
//! The script is also run live on freshly exported cases, by [`e2e::python_peer`]'s
//! interpreter (numpy, scipy, cvxpy and ecos; without them it fails); with `QUADRIG_UPDATE_REFERENCE=1` as
//! well, its output replaces the committed reference.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};

use clarabel::solver::SolverStatus;
use nalgebra::{DMatrix, Vector3};
use outer_loop::config::{MpcConfig, MpcInputs};
use outer_loop::mpc::{Linearisation, Mpc, MpcProblem, QpData};
use outer_loop::{ReferenceSample, VehicleModel};
use serde_json::{Value, json};

/// Tolerance on each component of the first input [ux, uy, U1]:
/// `|clarabel − ecos| <= U_REL_TOL · max(1, |ecos|)`. Both are interior-point solvers
/// stopping at ~1e-8 relative gaps (Clarabel's defaults, ECOS at 1e-9); where constraints
/// are active the cost is flat along some input directions and the two optima differ by up
/// to 4.1e-5 (measured, tilt-saturated cases); unconstrained cases agree to 3e-8.
const U_REL_TOL: f64 = 1e-4;
/// Tolerance on the objective: `|clarabel − ecos| <= J_REL_TOL · max(1, |ecos|)`
/// (measured worst: 7e-9).
const J_REL_TOL: f64 = 1e-7;
/// The stored QP must equal today's to this relative accuracy (JSON keeps 17 digits).
const QP_REL_TOL: f64 = 1e-12;
/// A constraint counts as active when its slack is below this (N, m/s, or − for the cone).
const ACTIVE_TOL: f64 = 1e-6;

const MODEL: VehicleModel = VehicleModel {
    mass_kg: 1.0,
    gravity_m_s2: 9.8,
    min_thrust_n: 0.5,
    max_thrust_n: 27.0,
};
const DT: f64 = 0.02;
const TILT_LIMIT_DEG: f64 = 40.0;

/// The scenario files' `[outer.mpc]` (paper weights), with horizons and speed limit per case;
/// with specific-thrust inputs the same weights in those units (R = 1 on ux is 1/g² on the
/// specific thrust) and the tuned set's 50 ms attitude lag.
fn mpc_config(np: usize, nu: usize, max_speed_m_s: Option<f64>, inputs: MpcInputs) -> MpcConfig {
    let specific = inputs == MpcInputs::SpecificThrust;
    MpcConfig {
        prediction_horizon: np,
        control_horizon: nu,
        q_z_diag: [40.0, 1.0],
        q_z_integral: 1.0,
        r_z: 1.0,
        q_xy_diag: [40.0, 40.0, 1.0, 1.0],
        q_xy_integral: 1.0,
        r_xy_diag: if specific { [0.0104; 2] } else { [1.0; 2] },
        integral_limit_m_s: 2.0,
        max_speed_m_s,
        attitude_time_constant_s: specific.then_some(0.05),
        inputs: Some(inputs),
    }
}

fn helix(t: f64) -> ReferenceSample {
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

#[derive(Debug, Clone, Copy)]
enum Traj {
    Hover,
    Helix(f64),
}

#[derive(Debug, Clone)]
struct Case {
    name: &'static str,
    description: &'static str,
    np: usize,
    nu: usize,
    max_speed_m_s: Option<f64>,
    traj: Traj,
    /// Per axis [x, y, z]: [position error m, velocity error m/s, integral m s].
    error0: [[f64; 3]; 3],
    lin: Linearisation,
    /// Constraint kinds (`RowKind` snake-case names) active at the optimum.
    active: &'static [&'static str],
    /// The MPC's input variables.
    inputs: MpcInputs,
}

fn cases() -> Vec<Case> {
    let hover = Linearisation {
        thrust_n: 9.8,
        cos_tilt: 1.0,
    };
    vec![
        Case {
            name: "hover_small_error",
            description: "hover at rest, 1-2 cm errors: unconstrained optimum",
            np: 75,
            nu: 10,
            max_speed_m_s: None,
            traj: Traj::Hover,
            // (the paper's weights saturate the tilt for position errors above ~10 cm)
            error0: [[0.01, 0.0, 0.0], [-0.02, 0.01, 0.005], [0.015, -0.01, 0.0]],
            lin: hover,
            active: &[],
            inputs: MpcInputs::ThrustDirection,
        },
        Case {
            name: "helix_tracking",
            description: "on the helix at t = 6 s with small errors, tilted operating point",
            np: 75,
            nu: 10,
            max_speed_m_s: None,
            traj: Traj::Helix(6.0),
            error0: [[0.05, -0.1, 0.02], [-0.03, 0.05, 0.0], [0.02, 0.03, -0.01]],
            lin: Linearisation {
                thrust_n: 10.6,
                cos_tilt: 0.93,
            },
            active: &[],
            inputs: MpcInputs::ThrustDirection,
        },
        Case {
            name: "helix_start_tilt_saturated",
            description: "helix start from rest at the origin (5 m y error): tilt cone active",
            np: 75,
            nu: 10,
            max_speed_m_s: None,
            traj: Traj::Helix(0.0),
            error0: [
                [0.0, -std::f64::consts::PI, 0.0],
                [-5.0, 0.0, 0.0],
                [0.0, -0.5, 0.0],
            ],
            lin: hover,
            active: &["tilt_cone"],
            inputs: MpcInputs::ThrustDirection,
        },
        Case {
            name: "climb_thrust_max",
            description: "4 m below a hover point: upper thrust row active",
            np: 75,
            nu: 10,
            max_speed_m_s: None,
            traj: Traj::Hover,
            error0: [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-4.0, 0.0, 0.0]],
            lin: hover,
            active: &["thrust_max"],
            inputs: MpcInputs::ThrustDirection,
        },
        Case {
            name: "drop_thrust_min",
            description: "4 m above a hover point: lower thrust row active",
            np: 75,
            nu: 10,
            max_speed_m_s: None,
            traj: Traj::Hover,
            error0: [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [4.0, 0.0, 0.0]],
            lin: hover,
            active: &["thrust_min"],
            inputs: MpcInputs::ThrustDirection,
        },
        Case {
            name: "tilt_and_thrust_max",
            description: "6 m horizontal and 4 m vertical error: tilt cone and upper thrust row",
            np: 75,
            nu: 10,
            max_speed_m_s: None,
            traj: Traj::Hover,
            error0: [[-6.0, 0.0, 0.0], [3.0, 1.0, 0.0], [-4.0, -1.0, 0.0]],
            lin: Linearisation {
                thrust_n: 12.0,
                cos_tilt: 0.85,
            },
            active: &["thrust_max", "tilt_cone"],
            inputs: MpcInputs::ThrustDirection,
        },
        Case {
            name: "speed_limited_start",
            description: "helix start with a 2 m/s per-axis speed limit (soft rows active)",
            np: 40,
            nu: 6,
            max_speed_m_s: Some(2.0),
            traj: Traj::Helix(0.0),
            error0: [
                [0.0, -std::f64::consts::PI, 0.0],
                [-5.0, 0.0, 0.0],
                [0.0, -0.5, 0.0],
            ],
            lin: hover,
            // the y axis (−π m/s reference, 5 m behind) needs the slack; x and z do not
            active: &["slack_nonnegative", "speed_upper", "tilt_cone"],
            inputs: MpcInputs::ThrustDirection,
        },
        Case {
            name: "specific_thrust_tilt_cone",
            description: "specific-thrust inputs with the attitude lag, 2 m from a hover point: \
                          tilt cone |f_xy| <= tan(limit) f_z active, the ceiling not",
            np: 75,
            nu: 10,
            max_speed_m_s: None,
            traj: Traj::Hover,
            error0: [[0.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
            lin: hover,
            active: &["tilt_cone"],
            inputs: MpcInputs::SpecificThrust,
        },
        Case {
            name: "specific_thrust_tilt_and_ceiling",
            description: "specific-thrust inputs, 6 m horizontal and 4 m vertical error: tilt \
                          cone and thrust-ceiling cone |f| <= T_max / m active",
            np: 75,
            nu: 10,
            max_speed_m_s: None,
            traj: Traj::Hover,
            error0: [[-6.0, 0.0, 0.0], [3.0, 1.0, 0.0], [-4.0, -1.0, 0.0]],
            lin: Linearisation {
                thrust_n: 12.0,
                cos_tilt: 0.85,
            },
            active: &["thrust_cone", "tilt_cone"],
            inputs: MpcInputs::SpecificThrust,
        },
    ]
}

struct Built {
    mpc: Mpc,
    reference: Vec<ReferenceSample>,
    error0: [Vector3<f64>; 3],
}

fn build(c: &Case) -> Built {
    let mpc = Mpc::new(
        &mpc_config(c.np, c.nu, c.max_speed_m_s, c.inputs),
        &MODEL,
        TILT_LIMIT_DEG.to_radians(),
        DT,
    );
    let reference = (0..=c.np)
        .map(|i| match c.traj {
            Traj::Hover => ReferenceSample::hold(Vector3::new(0.0, 0.0, 1.0), 0.0),
            Traj::Helix(t0) => helix(t0 + DT * i as f64),
        })
        .collect();
    let error0 = c.error0.map(Vector3::from);
    Built {
        mpc,
        reference,
        error0,
    }
}

fn problem<'a>(b: &'a Built, c: &Case) -> MpcProblem<'a> {
    MpcProblem {
        error0: b.error0,
        reference: &b.reference,
        lin: c.lin,
        disturbance_m_s2: nalgebra::Vector3::zeros(),
        tilt_inputs: [0.0; 2],
    }
}

fn export(c: &Case) -> Value {
    let b = build(c);
    let qp: QpData = b.mpc.qp_data(&problem(&b, c)).unwrap();
    json!({
        "name": c.name,
        "description": c.description,
        "prediction_horizon": c.np,
        "control_horizon": c.nu,
        "dt_s": DT,
        "max_speed_m_s": c.max_speed_m_s,
        "tilt_limit_deg": TILT_LIMIT_DEG,
        "thrust_limits_n": [MODEL.min_thrust_n, MODEL.max_thrust_n],
        "trajectory": match c.traj {
            Traj::Hover => "hover at (0, 0, 1)".to_string(),
            Traj::Helix(t0) => format!("paper helix from t = {t0} s"),
        },
        "lin": { "thrust_n": c.lin.thrust_n, "cos_tilt": c.lin.cos_tilt },
        "inputs": format!("{:?}", c.inputs),
        "error0": c.error0,
        "expected_active": c.active,
        "qp": serde_json::to_value(&qp).unwrap(),
    })
}

fn reference_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join("reference")
}

fn f64s(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn coo(v: &Value) -> DMatrix<f64> {
    let idx = |k: &str| -> Vec<usize> {
        v[k].as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as usize)
            .collect()
    };
    let (nr, nc) = (
        v["nrows"].as_u64().unwrap() as usize,
        v["ncols"].as_u64().unwrap() as usize,
    );
    let mut m = DMatrix::zeros(nr, nc);
    for ((i, j), x) in idx("rows")
        .into_iter()
        .zip(idx("cols"))
        .zip(f64s(&v["vals"]))
    {
        m[(i, j)] += x;
    }
    m
}

fn assert_close_rel(name: &str, what: &str, got: &DMatrix<f64>, want: &DMatrix<f64>) {
    assert_eq!(got.shape(), want.shape(), "{name}: {what} shape");
    let scale = want.amax().max(1.0);
    let d = (got - want).amax();
    assert!(
        d <= QP_REL_TOL * scale,
        "{name}: stored {what} differs from today's QP by {d:e} (scale {scale:e}): the MPC \
         formulation changed; regenerate reference/mpc_reference.json (see its script)"
    );
}

/// Constraint kinds active in Clarabel's own solution (thrust rows and tilt cones of the
/// control moves).
fn rust_active(plan: &[[f64; 3]], nu: usize, inputs: MpcInputs) -> Vec<&'static str> {
    let s = TILT_LIMIT_DEG.to_radians().sin();
    let mut out = Vec::new();
    if inputs == MpcInputs::SpecificThrust {
        let (t, m) = (TILT_LIMIT_DEG.to_radians().tan(), MODEL.mass_kg);
        let moves = &plan[..nu];
        let norm = |f: &[f64; 3]| (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
        if moves
            .iter()
            .any(|f| MODEL.max_thrust_n / m - norm(f) <= ACTIVE_TOL)
        {
            out.push("thrust_cone");
        }
        if moves
            .iter()
            .any(|f| f[2] - MODEL.min_thrust_n / m <= ACTIVE_TOL)
        {
            out.push("thrust_min");
        }
        if moves
            .iter()
            .any(|f| t * f[2] - f[0].hypot(f[1]) <= ACTIVE_TOL)
        {
            out.push("tilt_cone");
        }
        return out;
    }
    if plan[..nu]
        .iter()
        .any(|u| MODEL.max_thrust_n - u[2] <= ACTIVE_TOL)
    {
        out.push("thrust_max");
    }
    if plan[..nu]
        .iter()
        .any(|u| u[2] - MODEL.min_thrust_n <= ACTIVE_TOL)
    {
        out.push("thrust_min");
    }
    if plan[..nu]
        .iter()
        .any(|u| s - u[0].hypot(u[1]) <= ACTIVE_TOL)
    {
        out.push("tilt_cone");
    }
    out
}

/// Clarabel's first input and objective against the ECOS `reference` of case `name`, within
/// [`U_REL_TOL`] and [`J_REL_TOL`].
fn assert_matches_ecos(name: &str, sol: &outer_loop::mpc::MpcSolution, reference: &Value) {
    let u_ref = f64s(&reference["first_input"]);
    for (k, (got, want)) in sol.plan[0].iter().zip(&u_ref).enumerate() {
        let d = (got - want).abs();
        assert!(
            d <= U_REL_TOL * want.abs().max(1.0),
            "{name}: first input [{k}] clarabel {got} vs ecos {want} (|d| = {d:e})"
        );
    }
    let j_ref = reference["objective"].as_f64().unwrap();
    let dj = (sol.objective - j_ref).abs();
    assert!(
        dj <= J_REL_TOL * j_ref.abs().max(1.0),
        "{name}: objective clarabel {} vs ecos {j_ref} (|d| = {dj:e})",
        sol.objective
    );
}

/// Checks every case of a reference file against today's MPC; returns the cases checked.
fn check_file(path: &Path) -> usize {
    let text =
        std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    let doc: Value = serde_json::from_str(&text).unwrap();
    let stored = doc["cases"].as_array().unwrap();
    let all = cases();
    assert_eq!(stored.len(), all.len(), "number of cases");
    for c in &all {
        let s = stored
            .iter()
            .find(|s| s["name"] == c.name)
            .unwrap_or_else(|| panic!("case {} missing from {}", c.name, path.display()));
        let b = build(c);
        let mut mpc = b.mpc.clone();
        let pr = problem(&b, c);
        let qp = mpc.qp_data(&pr).unwrap();

        // GIVEN the QP the reference was computed for is the one the MPC builds today
        let sq = &s["qp"];
        assert_close_rel(c.name, "P", &qp.p_upper.to_dense(), &coo(&sq["p_upper"]));
        assert_close_rel(c.name, "A", &qp.a.to_dense(), &coo(&sq["a"]));
        let col = |v: Vec<f64>| DMatrix::from_column_slice(v.len(), 1, &v);
        assert_close_rel(c.name, "q", &col(qp.q.clone()), &col(f64s(&sq["q"])));
        assert_close_rel(c.name, "b", &col(qp.b.clone()), &col(f64s(&sq["b"])));

        // WHEN Clarabel solves it
        let sol = mpc.solve(&pr);
        assert_eq!(sol.status, SolverStatus::Solved, "{}", c.name);

        // THEN its first input and objective match ECOS's
        let r = &s["reference"];
        let u_ref = f64s(&r["first_input"]);
        let j_ref = r["objective"].as_f64().unwrap();
        let dj = (sol.objective - j_ref).abs();
        assert_matches_ecos(c.name, &sol, r);
        // AND the constraints the case is built for are the ones active
        let mut want: Vec<&str> = c.active.to_vec();
        want.sort_unstable();
        let ecos_active: Vec<&str> = r["active_kinds"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        assert_eq!(ecos_active, want, "{}: active set found by ECOS", c.name);
        let mut ours = rust_active(&sol.plan, c.nu, c.inputs);
        ours.sort_unstable();
        let mut want_ours: Vec<&str> = want
            .iter()
            .copied()
            .filter(|k| ["thrust_max", "thrust_min", "tilt_cone", "thrust_cone"].contains(k))
            .collect();
        want_ours.sort_unstable();
        assert_eq!(ours, want_ours, "{}: active set of Clarabel's plan", c.name);
        println!(
            "{:28} u0 = [{:+.6}, {:+.6}, {:+.6}]  |du0|max = {:.1e}  dJ = {:.1e}  active {:?}",
            c.name,
            sol.plan[0][0],
            sol.plan[0][1],
            sol.plan[0][2],
            sol.plan[0]
                .iter()
                .zip(&u_ref)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max),
            dj,
            want
        );
    }
    all.len()
}

#[test]
fn a_kept_solver_matches_the_committed_ecos_reference_case_after_case() {
    // GIVEN one MPC per configuration, its Clarabel solver kept and its data overwritten in
    // place (`update_P/q/A/b`) from case to case
    let text = std::fs::read_to_string(reference_dir().join("mpc_reference.json")).unwrap();
    let doc: Value = serde_json::from_str(&text).unwrap();
    let stored = doc["cases"].as_array().unwrap();
    let all = cases();
    let mut solved = 0;
    for first in &all {
        let same: Vec<&Case> = all
            .iter()
            .filter(|c| {
                (c.np, c.nu, c.max_speed_m_s, c.inputs)
                    == (first.np, first.nu, first.max_speed_m_s, first.inputs)
            })
            .collect();
        if same[0].name != first.name || same.len() < 2 {
            continue; // each group once; a group of one has nothing to update from
        }
        let mut mpc = build(first).mpc;
        // WHEN it solves the group's cases in turn, twice (each after a different one)
        for c in same.iter().chain(same.iter()) {
            let b = build(c);
            let sol = mpc.solve(&problem(&b, c));
            assert_eq!(sol.status, SolverStatus::Solved, "{}", c.name);
            // THEN each optimum is ECOS's, to the tolerances of a fresh solve
            let r = &stored.iter().find(|s| s["name"] == c.name).unwrap()["reference"];
            assert_matches_ecos(c.name, &sol, r);
            solved += 1;
        }
    }
    println!("{solved} solves with a kept solver matched ECOS");
    assert!(solved >= 10, "{solved}");
}

#[test]
fn mpc_matches_committed_ecos_reference() {
    let n = check_file(&reference_dir().join("mpc_reference.json"));
    println!("checked {n} committed ECOS cases");
}

#[test]
fn mpc_matches_live_ecos_reference() {
    let python = e2e::python_peer("cvxpy");
    let tmp = Path::new(env!("CARGO_TARGET_TMPDIR"));
    let tag = std::process::id();
    let cases_path = tmp.join(format!("quadrig-mpc-cases-{tag}.json"));
    let out_path = tmp.join(format!("quadrig-mpc-reference-{tag}.json"));
    let doc = json!({ "cases": cases().iter().map(export).collect::<Vec<_>>() });
    std::fs::write(&cases_path, serde_json::to_string(&doc).unwrap()).unwrap();
    let status = std::process::Command::new(&python)
        .arg(reference_dir().join("mpc_reference.py"))
        .arg(&cases_path)
        .arg(&out_path)
        .status()
        .unwrap_or_else(|e| panic!("running {python}: {e}"));
    assert!(status.success(), "reference script failed with {status}");
    let n = check_file(&out_path);
    if std::env::var("QUADRIG_UPDATE_REFERENCE").as_deref() == Ok("1") {
        std::fs::copy(&out_path, reference_dir().join("mpc_reference.json")).unwrap();
        println!("updated reference/mpc_reference.json");
    }
    let _ = std::fs::remove_file(&cases_path);
    let _ = std::fs::remove_file(&out_path);
    println!("checked {n} live ECOS cases from {python}");
}

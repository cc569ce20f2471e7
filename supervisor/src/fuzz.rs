//! Fuzz target for scenario files: structure-aware mutations of the shipped scenarios go
//! through [`crate::run::scenario_from_text`], and every scenario it accepts is built the way
//! the processes build it at start (plant, inner controller and allocation, outer controller,
//! bridge config) and stepped once. The property: an error or a result, never a panic.
//!
//! proptest rather than cargo-fuzz: it runs on the stable toolchain in the normal test suite
//! (`QUADRIG_FUZZ_CASES`, default 2000), and the same target runs a campaign of a million
//! inputs with `QUADRIG_FUZZ_CASES=1000000` (`docs/fuzzing.md`).

use std::path::Path;

use nalgebra::UnitQuaternion;
use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};

use inner_loop::allocation::Allocator;
use inner_loop::{AttitudeModel, InnerController, InnerInput};
use outer_loop::{OuterController, OuterInput, ReferenceSample, VehicleModel};

use crate::run::{DEFAULT_SCENARIO, scenario_from_text};

const WIND: &str = include_str!("../../configs/helix-wind.toml");

/// Where the fuzzed text is taken to lie: beside the shipped scenarios, so that `extends`
/// finds what they extend.
fn origin() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/fuzz.toml")
}
const BRIDGE: &str = "\n[bridge]\nmode = \"px4-sim\"\n[bridge.sim]\nlockstep = true\n";

/// Values a mutation may put where a value was: edge cases of every TOML type.
const POOL: [&str; 28] = [
    "-1",
    "0",
    "1",
    "1.5",
    "-0.0",
    "1e308",
    "-1e308",
    "1e-320",
    "nan",
    "inf",
    "-inf",
    "18446744073709551615",
    "-9223372036854775808",
    "\"\"",
    "\"psmc\"",
    "\"lqr\"",
    "\"mpc\"",
    "\"pd\"",
    "\"geometric\"",
    "\"realtime\"",
    "\"on-failure\"",
    "[]",
    "[0, 0, 0]",
    "[nan, 1, 2]",
    "[1e9, 1e9, 1e9, 1e9]",
    "{}",
    "true",
    "\"offboard\"",
];

/// One edit of the text; the numbers pick lines, positions and pool entries.
#[derive(Debug, Clone)]
enum Edit {
    /// Replace the value of a `key = value` line.
    Value(usize, usize),
    /// Scale the first number on a line.
    Scale(usize, f64),
    DeleteLine(usize),
    DuplicateLine(usize, usize),
    SwapLines(usize, usize),
    /// Insert bytes (lossily as UTF-8) at a character position.
    Insert(usize, Vec<u8>),
    Truncate(usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        4 => (any::<usize>(), 0..POOL.len()).prop_map(|(l, p)| Edit::Value(l, p)),
        3 => (any::<usize>(), prop::sample::select(vec![-1.0, 0.0, 1e-9, 0.5, 2.0, 1e6, 1e300]))
            .prop_map(|(l, k)| Edit::Scale(l, k)),
        1 => any::<usize>().prop_map(Edit::DeleteLine),
        1 => (any::<usize>(), any::<usize>()).prop_map(|(a, b)| Edit::DuplicateLine(a, b)),
        1 => (any::<usize>(), any::<usize>()).prop_map(|(a, b)| Edit::SwapLines(a, b)),
        1 => (any::<usize>(), prop::collection::vec(any::<u8>(), 1..8))
            .prop_map(|(p, b)| Edit::Insert(p, b)),
        1 => any::<usize>().prop_map(Edit::Truncate),
    ]
}

fn apply(text: &str, edits: &[Edit]) -> String {
    let mut lines: Vec<String> = text.lines().map(str::to_owned).collect();
    for e in edits {
        if lines.is_empty() {
            break;
        }
        let n = lines.len();
        match e {
            Edit::Value(l, p) => {
                let line = &mut lines[l % n];
                if let Some(eq) = line.find('=') {
                    *line = format!("{}= {}", &line[..eq], POOL[*p]);
                }
            }
            Edit::Scale(l, k) => {
                let line = &mut lines[l % n];
                if let Some(eq) = line.find('=') {
                    let value = line[eq + 1..].split('#').next().unwrap_or("").trim();
                    if let Ok(v) = value.parse::<f64>() {
                        *line = format!("{}= {:?}", &line[..eq], v * k);
                    }
                }
            }
            Edit::DeleteLine(l) => {
                lines.remove(l % n);
            }
            Edit::DuplicateLine(a, b) => {
                let line = lines[a % n].clone();
                lines.insert(b % (n + 1), line);
            }
            Edit::SwapLines(a, b) => lines.swap(a % n, b % n),
            Edit::Insert(p, bytes) => {
                let mut s = lines.join("\n");
                let at = s
                    .char_indices()
                    .map(|(i, _)| i)
                    .nth(p % s.chars().count().max(1))
                    .unwrap_or(s.len());
                s.insert_str(at, &String::from_utf8_lossy(bytes));
                lines = s.lines().map(str::to_owned).collect();
            }
            Edit::Truncate(p) => {
                let s = lines.join("\n");
                let keep: String = s.chars().take(p % (s.chars().count() + 1)).collect();
                lines = keep.lines().map(str::to_owned).collect();
            }
        }
    }
    lines.join("\n") + "\n"
}

/// Everything a run builds from an accepted scenario, and one step of each stage. Errors are
/// fine (they are reported before a run starts); only a panic fails the property.
fn build_and_step(text: &str) {
    let Ok(s) = scenario_from_text(text, &origin()) else {
        return;
    };
    let v = &s.vehicle;
    let Ok(mut plant) = plant::scenario::plant(&s) else {
        return;
    };
    let inner_dt = 1.0 / f64::from(s.rates.inner_hz);
    let outer_dt = 1.0 / f64::from(s.rates.outer_hz);
    let model = VehicleModel::of(v);
    let st = *plant.state();
    if let Ok(mut outer) = OuterController::new(&s.outer, &model, outer_dt) {
        let preview: Vec<ReferenceSample> = (0..outer.preview_len().max(1))
            .map(|j| {
                let r = s.reference.at(j as f64 * outer_dt);
                ReferenceSample::from(&r)
            })
            .collect();
        let _ = outer.step(
            &OuterInput {
                position_m: st.position_m,
                velocity_m_s: st.velocity_m_s,
                attitude: st.attitude,
                reference: &preview,
            },
            outer_dt,
        );
    }
    let attitude_model = AttitudeModel::of(v);
    let geometry = plant::scenario::geometry(&s);
    if let (Ok(mut inner), Ok(alloc)) = (
        InnerController::new(&s.inner, &attitude_model, inner_dt),
        Allocator::new(&geometry, v.min_rotor_speed_rad_s, v.max_rotor_speed_rad_s),
    ) {
        let out = inner.step(
            &InnerInput {
                attitude: st.attitude,
                body_rates_rad_s: st.body_rates_rad_s,
                attitude_sp: UnitQuaternion::from_euler_angles(0.1, -0.1, 0.2),
                thrust_sp_n: v.mass_kg * v.gravity_m_s2,
                yaw_rate_sp_rad_s: 0.0,
                reference_speed_m_s: 1.0,
            },
            inner_dt,
        );
        let cmd = alloc.allocate(&out.wrench).rotor_speed_rad_s;
        plant.step(&cmd, 0.0, s.rates.plant_period_ns() as f64 * 1e-9);
    }
}

/// Cases to run: `QUADRIG_FUZZ_CASES`, else 2000.
fn cases() -> u32 {
    std::env::var("QUADRIG_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000)
}

#[test]
fn fuzz_scenario_text() {
    let bases = [
        DEFAULT_SCENARIO.to_owned(),
        WIND.to_owned(),
        format!("{DEFAULT_SCENARIO}{BRIDGE}"),
    ];
    let n = cases();
    let mut runner = TestRunner::new(Config {
        cases: n,
        failure_persistence: None,
        ..Config::default()
    });
    let accepted = std::cell::Cell::new(0u64);
    let result = runner.run(
        &(0..bases.len(), prop::collection::vec(edit(), 1..4)),
        |(b, edits)| {
            let text = apply(&bases[b], &edits);
            if scenario_from_text(&text, &origin()).is_ok() {
                accepted.set(accepted.get() + 1);
            }
            build_and_step(&text);
            Ok(())
        },
    );
    eprintln!(
        "fuzz_scenario_text: {n} inputs, {} accepted and built",
        accepted.get()
    );
    if let Err(e) = result {
        panic!("{e}");
    }
}

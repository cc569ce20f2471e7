//! `rig experiment <file.toml>`: runs a matrix of controller pairs × scenarios × Monte Carlo runs
//! in lockstep through the real processes (one `rig run` per case), and writes one report
//! directory: `cases/<case>/` (the run directories), `results.csv` (one row per case),
//! `report.md` (our numbers beside the paper's Tables 2, 4 and 5, the controller orderings and
//! where they disagree) and `plots/` (the paper's Figs. 3–10 as PNG and SVG).
//!
//! Every case is a scenario file the experiment writes: the base scenario parsed as a TOML
//! table with `run.duration_s`, `outer.controller`, `inner.controller`, `inner.lqr.scheduling`,
//! `inner.lqr.relaxation` and, for Monte Carlo runs, `wind.phase_rad` replaced. The wind
//! phases of run `k` are the `k`-th triple drawn uniformly in [0, 2π) from a Pcg64 seeded with
//! `monte_carlo.seed`, the same for every pair (common random numbers), so a seed fixes every
//! number in `results.csv` except wall and compute times.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, anyhow, bail};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64;
use serde::Deserialize;
use serde_json::Value;

use rig::config::Mode;

use crate::plots;
use crate::run::{RunOptions, load_scenario, run};

// ---------------------------------------------------------------------------------------------
// The experiment file.

/// A whole experiment file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentFile {
    /// Name, used in the default report directory name.
    pub name: String,
    /// One line describing the experiment, shown at the top of `report.md`.
    #[serde(default)]
    pub description: Option<String>,
    /// Simulated duration of every case \[s\]; replaces `run.duration_s` of the base files.
    pub duration_s: f64,
    /// The scenarios, each a base scenario file.
    pub scenarios: Vec<ScenarioEntry>,
    /// The controller pairs, in the order of the paper's table.
    pub pairs: Vec<PairEntry>,
    /// Monte Carlo runs over the wind phases; absent: one run per case with the base phases.
    #[serde(default)]
    pub monte_carlo: Option<MonteCarlo>,
    /// The paper's numbers to set beside ours; absent: our numbers only.
    #[serde(default)]
    pub paper: Option<PaperTable>,
    /// Named effects of one change (e.g. adding PSO): a pair compared with another.
    #[serde(default)]
    pub effects: Vec<Effect>,
}

/// `[\[scenarios\]]`
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioEntry {
    /// Short name, used in case names (`[a-z0-9-]`).
    pub name: String,
    /// Base scenario file, relative to the experiment file's directory.
    pub base: PathBuf,
}

/// `[\[pairs\]]`: one outer/inner controller combination.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PairEntry {
    /// Label as in the paper's table, e.g. "PSMC–LQR".
    pub label: String,
    /// `outer.controller`: "pd" | "mpc" | "psmc" | "geometric".
    pub outer: String,
    /// `inner.controller`: "pd" | "lqr" | "mpc" | "geometric".
    pub inner: String,
    /// `inner.lqr.scheduling` override ("none" | "speed" | "energy"); only with inner = "lqr".
    #[serde(default)]
    pub lqr_scheduling: Option<String>,
    /// `inner.lqr.relaxation` override ("off" | "paper" | "exact"); only with inner = "lqr".
    #[serde(default)]
    pub lqr_relaxation: Option<String>,
}

/// `[monte_carlo]`
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MonteCarlo {
    /// Runs per pair and scenario, [1, 1000].
    pub runs: usize,
    /// Random generator: only "pcg64" (rand_pcg::Pcg64).
    pub rng: String,
    /// Seed of the generator, any u64.
    pub seed: u64,
    /// What is drawn: only "wind-phases" (each of `wind.phase_rad` uniform in [0, 2π)).
    pub draw: String,
}

/// `[paper]`: one of the paper's tables.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperTable {
    /// Caption, e.g. "Table 2: tracking error statistics, wind-free".
    pub table: String,
    /// "metrics": metrics as rows and pairs as columns (Tables 2, 4); "pairs": the reverse
    /// (Table 5).
    pub rows: TableRows,
    /// "values": the numbers are comparable with ours; "ordering": only the order of the pairs
    /// is (the paper's units are unclear).
    pub compare: Compare,
    /// The paper's columns (or rows, for `rows = "metrics"`), each compared with one metric.
    pub columns: Vec<PaperColumn>,
    /// The paper's numbers: pair label → one value per column.
    pub values: BTreeMap<String, Vec<f64>>,
    /// Free text printed under the table.
    #[serde(default)]
    pub note: Option<String>,
}

/// Layout of the paper's table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TableRows {
    /// Metrics as rows, pairs as columns.
    Metrics,
    /// Pairs as rows, metrics as columns.
    Pairs,
}

/// What can be compared with the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Compare {
    /// Values and ordering.
    Values,
    /// Ordering only.
    Ordering,
}

/// `[\[paper.columns\]]`
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperColumn {
    /// The paper's name of the quantity, e.g. "X-Mean Error".
    pub label: String,
    /// Our metric it is compared with (see [`Metric`]).
    pub metric: Metric,
}

/// `[\[effects\]]`: what one change does, `with` compared with `base`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Effect {
    /// Name of the change, e.g. "PSO compensation".
    pub name: String,
    /// Pair label without the change.
    pub base: String,
    /// Pair label with the change.
    pub with: String,
}

/// The tracking metrics of one run (all from `summary.json`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub enum Metric {
    /// Signed mean error, x \[m\].
    #[serde(rename = "mean_x")]
    MeanX,
    /// Signed mean error, y \[m\].
    #[serde(rename = "mean_y")]
    MeanY,
    /// Signed mean error, z \[m\].
    #[serde(rename = "mean_z")]
    MeanZ,
    /// Mean absolute error, x \[m\] (eq. 59).
    #[serde(rename = "mae_x")]
    MaeX,
    /// Mean absolute error, y \[m\] (eq. 60).
    #[serde(rename = "mae_y")]
    MaeY,
    /// Mean absolute error, z \[m\] (eq. 61).
    #[serde(rename = "mae_z")]
    MaeZ,
    /// Error variance, x \[m²\].
    #[serde(rename = "var_x")]
    VarX,
    /// Error variance, y \[m²\].
    #[serde(rename = "var_y")]
    VarY,
    /// Error variance, z \[m²\].
    #[serde(rename = "var_z")]
    VarZ,
    /// RMSE of the 3-D error \[m\] (eq. 63).
    #[serde(rename = "rmse")]
    Rmse,
    /// Largest 3-D error \[m\] (eq. 62).
    #[serde(rename = "max_err")]
    MaxErr,
    /// Mean 1-norm of the rotor speed command \[rad/s\] (eq. 64).
    #[serde(rename = "effort")]
    Effort,
    /// MAE x after the first 5 s \[m\].
    #[serde(rename = "mae5_x")]
    Mae5X,
    /// MAE y after the first 5 s \[m\].
    #[serde(rename = "mae5_y")]
    Mae5Y,
    /// MAE z after the first 5 s \[m\].
    #[serde(rename = "mae5_z")]
    Mae5Z,
    /// RMSE after the first 5 s \[m\].
    #[serde(rename = "rmse5")]
    Rmse5,
    /// Largest 3-D error after the first 5 s \[m\].
    #[serde(rename = "max_err5")]
    MaxErr5,
}

impl Metric {
    /// Every metric, in CSV order.
    pub const ALL: [Metric; 17] = [
        Metric::MeanX,
        Metric::MeanY,
        Metric::MeanZ,
        Metric::MaeX,
        Metric::MaeY,
        Metric::MaeZ,
        Metric::VarX,
        Metric::VarY,
        Metric::VarZ,
        Metric::Rmse,
        Metric::MaxErr,
        Metric::Effort,
        Metric::Mae5X,
        Metric::Mae5Y,
        Metric::Mae5Z,
        Metric::Rmse5,
        Metric::MaxErr5,
    ];

    /// Column name in `results.csv` (with the unit).
    pub fn column(self) -> &'static str {
        match self {
            Metric::MeanX => "mean_x_m",
            Metric::MeanY => "mean_y_m",
            Metric::MeanZ => "mean_z_m",
            Metric::MaeX => "mae_x_m",
            Metric::MaeY => "mae_y_m",
            Metric::MaeZ => "mae_z_m",
            Metric::VarX => "var_x_m2",
            Metric::VarY => "var_y_m2",
            Metric::VarZ => "var_z_m2",
            Metric::Rmse => "rmse_m",
            Metric::MaxErr => "max_err_m",
            Metric::Effort => "effort_rad_s",
            Metric::Mae5X => "mae_after_5s_x_m",
            Metric::Mae5Y => "mae_after_5s_y_m",
            Metric::Mae5Z => "mae_after_5s_z_m",
            Metric::Rmse5 => "rmse_after_5s_m",
            Metric::MaxErr5 => "max_err_after_5s_m",
        }
    }

    /// Short label for report tables.
    pub fn label(self) -> &'static str {
        match self {
            Metric::MeanX => "mean x",
            Metric::MeanY => "mean y",
            Metric::MeanZ => "mean z",
            Metric::MaeX => "MAE x",
            Metric::MaeY => "MAE y",
            Metric::MaeZ => "MAE z",
            Metric::VarX => "var x",
            Metric::VarY => "var y",
            Metric::VarZ => "var z",
            Metric::Rmse => "RMSE",
            Metric::MaxErr => "MaxErr",
            Metric::Effort => "effort",
            Metric::Mae5X => "MAE>5s x",
            Metric::Mae5Y => "MAE>5s y",
            Metric::Mae5Z => "MAE>5s z",
            Metric::Rmse5 => "RMSE>5s",
            Metric::MaxErr5 => "MaxErr>5s",
        }
    }

    /// JSON pointer into `summary.json`.
    fn pointer(self) -> &'static str {
        match self {
            Metric::MeanX => "/tracking/mean_m/x",
            Metric::MeanY => "/tracking/mean_m/y",
            Metric::MeanZ => "/tracking/mean_m/z",
            Metric::MaeX => "/tracking/mae_m/x",
            Metric::MaeY => "/tracking/mae_m/y",
            Metric::MaeZ => "/tracking/mae_m/z",
            Metric::VarX => "/tracking/variance_m2/x",
            Metric::VarY => "/tracking/variance_m2/y",
            Metric::VarZ => "/tracking/variance_m2/z",
            Metric::Rmse => "/tracking/rmse_m",
            Metric::MaxErr => "/tracking/max_err_m",
            Metric::Effort => "/tracking/control_effort_rad_s",
            Metric::Mae5X => "/tracking/mae_after_5s_m/x",
            Metric::Mae5Y => "/tracking/mae_after_5s_m/y",
            Metric::Mae5Z => "/tracking/mae_after_5s_m/z",
            Metric::Rmse5 => "/tracking/rmse_after_5s_m",
            Metric::MaxErr5 => "/tracking/max_err_after_5s_m",
        }
    }

    fn index(self) -> usize {
        Metric::ALL.iter().position(|m| *m == self).unwrap_or(0)
    }
}

/// Processes whose per-step compute time is reported.
const PROCESSES: [&str; 3] = ["plant", "inner-loop", "outer-loop"];

const OUTERS: [&str; 4] = ["pd", "mpc", "psmc", "geometric"];
const INNERS: [&str; 4] = ["pd", "lqr", "mpc", "geometric"];
const SCHEDULINGS: [&str; 3] = ["none", "speed", "energy"];
const RELAXATIONS: [&str; 3] = ["off", "paper", "exact"];

/// File-name form of a label: lower-case letters and digits joined by `-`, `+` as "plus".
fn slug(s: &str) -> String {
    let mut out = String::new();
    let mut sep = false;
    for c in s.replace('+', " plus ").chars() {
        if c.is_ascii_alphanumeric() {
            if sep && !out.is_empty() {
                out.push('-');
            }
            sep = false;
            out.push(c.to_ascii_lowercase());
        } else {
            sep = true;
        }
    }
    out
}

impl PairEntry {
    /// Case-name part of this pair.
    pub fn slug(&self) -> String {
        slug(&self.label)
    }
}

impl ExperimentFile {
    /// Parses an experiment file.
    pub fn parse(text: &str, origin: &Path) -> Result<Self> {
        toml::from_str(text).map_err(|e| anyhow!("{}: {e}", origin.display()))
    }

    /// Checks the keys the types cannot: ranges, names, and that the paper's rows name pairs.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let bad = |key: &str, value: &dyn std::fmt::Display, allowed: &str| {
            Err(format!("key `{key}` = {value}: allowed is {allowed}"))
        };
        if self.name.is_empty() || slug(&self.name) != self.name {
            return bad(
                "name",
                &format!("{:?}", self.name),
                "a non-empty name of [a-z0-9-]",
            );
        }
        if !(self.duration_s.is_finite() && self.duration_s > 0.0 && self.duration_s <= 3600.0) {
            return bad("duration_s", &self.duration_s, "(0, 3600] s");
        }
        if self.scenarios.is_empty() {
            return bad("scenarios", &"[]", "at least one [[scenarios]] entry");
        }
        for (i, s) in self.scenarios.iter().enumerate() {
            if s.name.is_empty() || slug(&s.name) != s.name {
                return bad(
                    &format!("scenarios[{i}].name"),
                    &format!("{:?}", s.name),
                    "a non-empty name of [a-z0-9-]",
                );
            }
            if self.scenarios[..i].iter().any(|o| o.name == s.name) {
                return bad(
                    &format!("scenarios[{i}].name"),
                    &format!("{:?}", s.name),
                    "a name no other scenario has",
                );
            }
        }
        if self.pairs.is_empty() {
            return bad("pairs", &"[]", "at least one [[pairs]] entry");
        }
        for (i, p) in self.pairs.iter().enumerate() {
            if p.slug().is_empty() {
                return bad(
                    &format!("pairs[{i}].label"),
                    &format!("{:?}", p.label),
                    "a label with at least one letter or digit",
                );
            }
            if self.pairs[..i]
                .iter()
                .any(|o| o.label == p.label || o.slug() == p.slug())
            {
                return bad(
                    &format!("pairs[{i}].label"),
                    &format!("{:?}", p.label),
                    "a label (and file-name form) no other pair has",
                );
            }
            if !OUTERS.contains(&p.outer.as_str()) {
                return bad(
                    &format!("pairs[{i}].outer"),
                    &format!("{:?}", p.outer),
                    &format!("one of {OUTERS:?}"),
                );
            }
            if !INNERS.contains(&p.inner.as_str()) {
                return bad(
                    &format!("pairs[{i}].inner"),
                    &format!("{:?}", p.inner),
                    &format!("one of {INNERS:?}"),
                );
            }
            for (key, v, allowed) in [
                ("lqr_scheduling", &p.lqr_scheduling, &SCHEDULINGS[..]),
                ("lqr_relaxation", &p.lqr_relaxation, &RELAXATIONS[..]),
            ] {
                if let Some(v) = v {
                    if p.inner != "lqr" {
                        return bad(
                            &format!("pairs[{i}].{key}"),
                            &format!("{v:?}"),
                            "only with inner = \"lqr\"",
                        );
                    }
                    if !allowed.contains(&v.as_str()) {
                        return bad(
                            &format!("pairs[{i}].{key}"),
                            &format!("{v:?}"),
                            &format!("one of {allowed:?}"),
                        );
                    }
                }
            }
        }
        if let Some(mc) = &self.monte_carlo {
            if !(1..=1000).contains(&mc.runs) {
                return bad("monte_carlo.runs", &mc.runs, "[1, 1000]");
            }
            if mc.rng != "pcg64" {
                return bad(
                    "monte_carlo.rng",
                    &format!("{:?}", mc.rng),
                    "\"pcg64\" (rand_pcg::Pcg64)",
                );
            }
            if mc.draw != "wind-phases" {
                return bad(
                    "monte_carlo.draw",
                    &format!("{:?}", mc.draw),
                    "\"wind-phases\"",
                );
            }
        }
        if let Some(p) = &self.paper {
            if p.columns.is_empty() {
                return bad("paper.columns", &"[]", "at least one column");
            }
            for (label, v) in &p.values {
                if !self.pairs.iter().any(|q| &q.label == label) {
                    return bad(
                        &format!("paper.values.{label:?}"),
                        &"…",
                        "a key that is the label of one of the [[pairs]]",
                    );
                }
                if v.len() != p.columns.len() || v.iter().any(|x| !x.is_finite()) {
                    return bad(
                        &format!("paper.values.{label:?}"),
                        &format!("{v:?}"),
                        &format!(
                            "{} finite numbers, one per paper.columns entry",
                            p.columns.len()
                        ),
                    );
                }
            }
        }
        for (i, e) in self.effects.iter().enumerate() {
            for (key, label) in [("base", &e.base), ("with", &e.with)] {
                if !self.pairs.iter().any(|q| &q.label == label) {
                    return bad(
                        &format!("effects[{i}].{key}"),
                        &format!("{label:?}"),
                        "the label of one of the [[pairs]]",
                    );
                }
            }
        }
        Ok(())
    }

    /// Runs per pair and scenario.
    pub fn runs(&self) -> usize {
        self.monte_carlo.as_ref().map_or(1, |m| m.runs)
    }
}

// ---------------------------------------------------------------------------------------------
// Cases.

/// One run of the matrix.
#[derive(Debug, Clone)]
pub struct Case {
    /// `<scenario>-<pair>-r<run>`.
    pub name: String,
    /// Index into `scenarios`.
    pub scenario: usize,
    /// Index into `pairs`.
    pub pair: usize,
    /// Monte Carlo run index (0 without Monte Carlo).
    pub run: usize,
    /// Wind phases drawn for this run; `None`: the base file's.
    pub phases: Option<[f64; 3]>,
    /// The run directory.
    pub dir: PathBuf,
}

/// The wind phases of every Monte Carlo run: run `k` gets the `k`-th triple.
pub fn draw_phases(mc: &MonteCarlo) -> Vec<[f64; 3]> {
    let mut rng = Pcg64::seed_from_u64(mc.seed);
    (0..mc.runs)
        .map(|_| {
            [
                rng.random_range(0.0..std::f64::consts::TAU),
                rng.random_range(0.0..std::f64::consts::TAU),
                rng.random_range(0.0..std::f64::consts::TAU),
            ]
        })
        .collect()
}

fn set(doc: &mut toml::Table, dotted: &str, value: toml::Value) -> Result<()> {
    let parts: Vec<&str> = dotted.split('.').collect();
    let Some((last, path)) = parts.split_last() else {
        bail!("empty key");
    };
    let mut t = doc;
    for p in path {
        t = t
            .entry((*p).to_owned())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| anyhow!("`{p}` in `{dotted}` is not a table"))?;
    }
    t.insert((*last).to_owned(), value);
    Ok(())
}

/// The scenario text of one case.
fn case_text(
    base: &toml::Table,
    exp: &ExperimentFile,
    case: &Case,
    base_name: &Path,
) -> Result<String> {
    let pair = &exp.pairs[case.pair];
    let mut doc = base.clone();
    let s = |v: &str| toml::Value::String(v.to_owned());
    set(&mut doc, "run.name", s(&case.name))?;
    set(
        &mut doc,
        "run.duration_s",
        toml::Value::Float(exp.duration_s),
    )?;
    set(&mut doc, "outer.controller", s(&pair.outer))?;
    set(&mut doc, "inner.controller", s(&pair.inner))?;
    if let Some(v) = &pair.lqr_scheduling {
        set(&mut doc, "inner.lqr.scheduling", s(v))?;
    }
    if let Some(v) = &pair.lqr_relaxation {
        set(&mut doc, "inner.lqr.relaxation", s(v))?;
    }
    if let Some(ph) = case.phases {
        set(
            &mut doc,
            "wind.phase_rad",
            toml::Value::Array(ph.iter().map(|p| toml::Value::Float(*p)).collect()),
        )?;
    }
    let mut text = format!(
        "# experiment {}, case {}: base {}, pair {:?} (outer {}, inner {}), run {}\n",
        exp.name,
        case.name,
        base_name.display(),
        pair.label,
        pair.outer,
        pair.inner,
        case.run
    );
    text.push_str(&toml::to_string(&doc).context("serialising a case scenario")?);
    Ok(text)
}

// ---------------------------------------------------------------------------------------------
// Results.

/// What one case measured.
#[derive(Debug, Clone)]
pub struct CaseResult {
    /// The case.
    pub case: Case,
    /// The run finished without failure.
    pub ok: bool,
    /// Why it failed, if it did.
    pub failure: Option<String>,
    /// Wall time of the run \[s\].
    pub wall_s: f64,
    /// Metric values in [`Metric::ALL`] order (NaN if missing).
    pub values: [f64; Metric::ALL.len()],
    /// Compute time p50 and max per process in [`PROCESSES`] order \[µs\].
    pub compute_us: [[f64; 2]; 3],
    /// Fallbacks of the inner and outer loops (e.g. MPC not solved).
    pub fallbacks: [f64; 2],
}

impl CaseResult {
    /// A metric's value.
    pub fn get(&self, m: Metric) -> f64 {
        self.values[m.index()]
    }
}

fn num(v: &Value, pointer: &str) -> f64 {
    v.pointer(pointer)
        .and_then(Value::as_f64)
        .unwrap_or(f64::NAN)
}

fn read_result(case: &Case, ran: Result<bool>) -> CaseResult {
    let mut r = CaseResult {
        case: case.clone(),
        ok: false,
        failure: None,
        wall_s: f64::NAN,
        values: [f64::NAN; Metric::ALL.len()],
        compute_us: [[f64::NAN; 2]; 3],
        fallbacks: [f64::NAN; 2],
    };
    let summary = (|| -> Result<Value> {
        let path = case.dir.join("summary.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
    })();
    match (&ran, &summary) {
        (Err(e), _) => r.failure = Some(format!("{e:#}")),
        (Ok(_), Err(e)) => r.failure = Some(format!("{e:#}")),
        (Ok(ok), Ok(s)) => {
            r.ok = *ok;
            if !ok {
                r.failure = Some(
                    s.pointer("/failure/cause")
                        .and_then(Value::as_str)
                        .unwrap_or("run failed")
                        .to_owned(),
                );
            }
        }
    }
    if let Ok(s) = &summary {
        r.wall_s = num(s, "/wall_s");
        for m in Metric::ALL {
            r.values[m.index()] = num(s, m.pointer());
        }
        // A run no longer than 5 s has no after-5 s window (the summary writes zeros).
        if num(s, "/duration_s") <= 5.0 {
            for m in [
                Metric::Mae5X,
                Metric::Mae5Y,
                Metric::Mae5Z,
                Metric::Rmse5,
                Metric::MaxErr5,
            ] {
                r.values[m.index()] = f64::NAN;
            }
        }
        for (i, p) in PROCESSES.iter().enumerate() {
            r.compute_us[i] = [
                num(s, &format!("/timing/{p}/compute_us/p50")),
                num(s, &format!("/timing/{p}/compute_us/max")),
            ];
        }
        r.fallbacks = [
            num(s, "/timing/inner-loop/fallbacks"),
            num(s, "/timing/outer-loop/fallbacks"),
        ];
    }
    r
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_owned()
    }
}

fn csv_num(v: f64) -> String {
    if v.is_finite() {
        format!("{v}")
    } else {
        String::new()
    }
}

/// The text of `results.csv`: one row per case.
pub fn results_csv(exp: &ExperimentFile, results: &[CaseResult]) -> String {
    let mut head: Vec<String> = [
        "case",
        "scenario",
        "pair",
        "outer",
        "inner",
        "lqr_scheduling",
        "lqr_relaxation",
        "run",
        "rng_seed",
        "wind_phase_x_rad",
        "wind_phase_y_rad",
        "wind_phase_z_rad",
        "ok",
    ]
    .iter()
    .map(|s| (*s).to_owned())
    .collect();
    head.extend(Metric::ALL.iter().map(|m| m.column().to_owned()));
    for p in PROCESSES {
        let p = p.replace('-', "_");
        head.push(format!("{p}_compute_p50_us"));
        head.push(format!("{p}_compute_max_us"));
    }
    head.extend(
        ["inner_fallbacks", "outer_fallbacks", "wall_s", "failure"]
            .iter()
            .map(|s| (*s).to_owned()),
    );
    let mut out = head.join(",");
    out.push('\n');
    let seed = exp
        .monte_carlo
        .as_ref()
        .map_or(String::new(), |m| m.seed.to_string());
    for r in results {
        let pair = &exp.pairs[r.case.pair];
        let mut row: Vec<String> = vec![
            csv_field(&r.case.name),
            csv_field(&exp.scenarios[r.case.scenario].name),
            csv_field(&pair.label),
            csv_field(&pair.outer),
            csv_field(&pair.inner),
            csv_field(pair.lqr_scheduling.as_deref().unwrap_or("")),
            csv_field(pair.lqr_relaxation.as_deref().unwrap_or("")),
            r.case.run.to_string(),
            seed.clone(),
        ];
        match r.case.phases {
            Some(ph) => row.extend(ph.iter().map(|p| csv_num(*p))),
            None => row.extend(std::iter::repeat_n(String::new(), 3)),
        }
        row.push(r.ok.to_string());
        row.extend(r.values.iter().map(|v| csv_num(*v)));
        for c in &r.compute_us {
            row.push(csv_num(c[0]));
            row.push(csv_num(c[1]));
        }
        row.push(csv_num(r.fallbacks[0]));
        row.push(csv_num(r.fallbacks[1]));
        row.push(csv_num(r.wall_s));
        row.push(csv_field(
            r.failure
                .as_deref()
                .unwrap_or("")
                .lines()
                .next()
                .unwrap_or(""),
        ));
        out.push_str(&row.join(","));
        out.push('\n');
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Aggregation over Monte Carlo runs.

/// Mean and sample standard deviation of a metric over the successful runs of one
/// (scenario, pair).
#[derive(Debug, Clone, Copy)]
pub struct Stat {
    /// Mean.
    pub mean: f64,
    /// Sample standard deviation (0 for one run).
    pub std: f64,
    /// Runs that went into it.
    pub n: usize,
}

fn stat(xs: &[f64]) -> Stat {
    let xs: Vec<f64> = xs.iter().copied().filter(|x| x.is_finite()).collect();
    let n = xs.len();
    if n == 0 {
        return Stat {
            mean: f64::NAN,
            std: f64::NAN,
            n,
        };
    }
    let mean = xs.iter().sum::<f64>() / n as f64;
    let std = if n > 1 {
        (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
    } else {
        0.0
    };
    Stat { mean, std, n }
}

/// The successful results of one (scenario, pair), by run.
fn runs_of(results: &[CaseResult], scenario: usize, pair: usize) -> Vec<&CaseResult> {
    results
        .iter()
        .filter(|r| r.case.scenario == scenario && r.case.pair == pair && r.ok)
        .collect()
}

fn metric_stat(results: &[CaseResult], scenario: usize, pair: usize, m: Metric) -> Stat {
    let xs: Vec<f64> = runs_of(results, scenario, pair)
        .iter()
        .map(|r| r.get(m))
        .collect();
    stat(&xs)
}

/// Formats a number with about four significant digits.
pub fn fmt_num(v: f64) -> String {
    if !v.is_finite() {
        return "—".to_owned();
    }
    let a = v.abs();
    if a == 0.0 {
        "0".to_owned()
    } else if !(1e-3..1e5).contains(&a) {
        format!("{v:.3e}")
    } else {
        let digits = (3 - a.log10().floor() as i32).clamp(0, 6) as usize;
        format!("{v:.digits$}")
    }
}

fn fmt_stat(s: Stat, runs: usize) -> String {
    if s.n == 0 {
        "failed".to_owned()
    } else if runs > 1 {
        format!("{} ± {}", fmt_num(s.mean), fmt_num(s.std))
    } else {
        fmt_num(s.mean)
    }
}

// ---------------------------------------------------------------------------------------------
// The report.

/// Pairs sorted by a value, ascending (lower is better for every metric here except that a
/// signed mean is sorted by magnitude). Returns (pair index, value).
fn ranking(items: &[(usize, f64)]) -> Vec<(usize, f64)> {
    let mut v: Vec<(usize, f64)> = items.to_vec();
    v.sort_by(|a, b| a.1.abs().total_cmp(&b.1.abs()));
    v
}

fn ordering_text(exp: &ExperimentFile, ranked: &[(usize, f64)]) -> String {
    let mut s = String::new();
    for (i, (p, v)) in ranked.iter().enumerate() {
        if i > 0 {
            let prev = ranked[i - 1].1.abs();
            s.push_str(if (v.abs() - prev).abs() <= 1e-12 * prev.max(1e-300) {
                " = "
            } else {
                " < "
            });
        }
        s.push_str(&exp.pairs[*p].label);
    }
    s
}

/// Pairwise orderings ours and the paper's agree on (ties in the paper skipped): (agree, of).
fn pairwise_agreement(ours: &[(usize, f64)], paper: &[(usize, f64)]) -> (usize, usize) {
    let mut agree = 0;
    let mut total = 0;
    for i in 0..paper.len() {
        for j in i + 1..paper.len() {
            let (pi, pv) = paper[i];
            let (pj, pw) = paper[j];
            if pv.abs() == pw.abs() {
                continue;
            }
            let (Some(oi), Some(oj)) = (
                ours.iter().find(|x| x.0 == pi),
                ours.iter().find(|x| x.0 == pj),
            ) else {
                continue;
            };
            total += 1;
            if (pv.abs() < pw.abs()) == (oi.1.abs() < oj.1.abs()) {
                agree += 1;
            }
        }
    }
    (agree, total)
}

struct ReportCtx<'a> {
    exp: &'a ExperimentFile,
    results: &'a [CaseResult],
    runs: usize,
}

impl ReportCtx<'_> {
    fn stat(&self, scenario: usize, pair: usize, m: Metric) -> Stat {
        metric_stat(self.results, scenario, pair, m)
    }

    fn ours_table(&self, out: &mut String, scenario: usize) {
        let groups: [(&str, &[Metric]); 2] = [
            (
                "Per axis: signed mean error, mean absolute error (MAE, eq. 59–61) and error \
                 variance, whole run [m, m²]",
                &[
                    Metric::MeanX,
                    Metric::MaeX,
                    Metric::VarX,
                    Metric::MeanY,
                    Metric::MaeY,
                    Metric::VarY,
                    Metric::MeanZ,
                    Metric::MaeZ,
                    Metric::VarZ,
                ],
            ),
            (
                "3-D error and effort: RMSE (eq. 63), MaxErr (eq. 62), control effort (eq. 64), \
                 whole run and after the first 5 s [m, rad/s]",
                &[
                    Metric::Rmse,
                    Metric::MaxErr,
                    Metric::Effort,
                    Metric::Mae5X,
                    Metric::Mae5Y,
                    Metric::Mae5Z,
                    Metric::Rmse5,
                    Metric::MaxErr5,
                ],
            ),
        ];
        for (caption, metrics) in groups {
            let _ = writeln!(out, "{caption}:\n");
            let _ = write!(out, "| pair |");
            for m in metrics {
                let _ = write!(out, " {} |", m.label());
            }
            let _ = write!(out, "\n|---|");
            for _ in metrics.iter() {
                let _ = write!(out, "---:|");
            }
            out.push('\n');
            for (pi, p) in self.exp.pairs.iter().enumerate() {
                let _ = write!(out, "| {} |", p.label);
                for m in metrics.iter() {
                    let _ = write!(
                        out,
                        " {} |",
                        fmt_stat(self.stat(scenario, pi, *m), self.runs)
                    );
                }
                out.push('\n');
            }
            out.push('\n');
        }
    }

    fn compute_table(&self, out: &mut String, scenario: usize) {
        let _ = writeln!(
            out,
            "Per-step compute time of each process [µs], p50 and max from the processes' \
             histograms (`summary.json` has no mean; over Monte Carlo runs: mean of the p50s, \
             largest max). Lockstep runs on one shared core, so these are indicative only.\n"
        );
        let _ = writeln!(
            out,
            "| pair | outer p50 | outer max | inner p50 | inner max | plant p50 | outer fallbacks | \
             inner fallbacks | runs ok |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|"
        );
        for (pi, p) in self.exp.pairs.iter().enumerate() {
            let rs = runs_of(self.results, scenario, pi);
            let mean_of = |f: &dyn Fn(&CaseResult) -> f64| {
                stat(&rs.iter().map(|r| f(r)).collect::<Vec<_>>()).mean
            };
            let max_of =
                |f: &dyn Fn(&CaseResult) -> f64| rs.iter().map(|r| f(r)).fold(f64::NAN, f64::max);
            let total = self
                .results
                .iter()
                .filter(|r| r.case.scenario == scenario && r.case.pair == pi)
                .count();
            let _ = writeln!(
                out,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {}/{} |",
                p.label,
                fmt_num(mean_of(&|r| r.compute_us[2][0])),
                fmt_num(max_of(&|r| r.compute_us[2][1])),
                fmt_num(mean_of(&|r| r.compute_us[1][0])),
                fmt_num(max_of(&|r| r.compute_us[1][1])),
                fmt_num(mean_of(&|r| r.compute_us[0][0])),
                fmt_num(mean_of(&|r| r.fallbacks[1])),
                fmt_num(mean_of(&|r| r.fallbacks[0])),
                rs.len(),
                total
            );
        }
        out.push('\n');
    }

    /// The paper's table with ours beside it, the orderings, and the disagreements.
    fn paper_section(&self, out: &mut String, scenario: usize, paper: &PaperTable) {
        let pairs_with: Vec<usize> = self
            .exp
            .pairs
            .iter()
            .enumerate()
            .filter(|(_, p)| paper.values.contains_key(&p.label))
            .map(|(i, _)| i)
            .collect();
        let paper_val = |pi: usize, ci: usize| -> f64 {
            paper
                .values
                .get(&self.exp.pairs[pi].label)
                .and_then(|v| v.get(ci))
                .copied()
                .unwrap_or(f64::NAN)
        };
        let _ = writeln!(out, "### {} — ours beside the paper's\n", paper.table);
        match paper.compare {
            Compare::Values => {
                let _ = writeln!(
                    out,
                    "Each paper quantity is compared with the metric of ours named in brackets."
                );
            }
            Compare::Ordering => {
                let _ = writeln!(
                    out,
                    "**Only the ordering is comparable**: the paper's magnitudes are not in \
                     the units of this scenario (see the note below); the values are shown for \
                     reference."
                );
            }
        }
        if self.runs > 1 {
            let _ = writeln!(
                out,
                "Ours: mean ± sample standard deviation over {} Monte Carlo runs.",
                self.runs
            );
        }
        out.push('\n');
        match paper.rows {
            TableRows::Metrics => {
                let _ = write!(out, "| metric (ours) |");
                for p in &self.exp.pairs {
                    if paper.values.contains_key(&p.label) {
                        let _ = write!(out, " {} ours | {} paper |", p.label, p.label);
                    } else {
                        let _ = write!(out, " {} ours |", p.label);
                    }
                }
                let _ = write!(out, "\n|---|");
                for p in &self.exp.pairs {
                    let n = if paper.values.contains_key(&p.label) {
                        2
                    } else {
                        1
                    };
                    for _ in 0..n {
                        let _ = write!(out, "---:|");
                    }
                }
                out.push('\n');
                for (ci, c) in paper.columns.iter().enumerate() {
                    let _ = write!(out, "| {} ({}) |", c.label, c.metric.label());
                    for (pi, p) in self.exp.pairs.iter().enumerate() {
                        let ours = fmt_stat(self.stat(scenario, pi, c.metric), self.runs);
                        if paper.values.contains_key(&p.label) {
                            let _ = write!(out, " {ours} | {} |", fmt_num(paper_val(pi, ci)));
                        } else {
                            let _ = write!(out, " {ours} |");
                        }
                    }
                    out.push('\n');
                }
            }
            TableRows::Pairs => {
                let _ = write!(out, "| method |");
                for c in &paper.columns {
                    let _ = write!(
                        out,
                        " {} ours ({}) | {} paper |",
                        c.label,
                        c.metric.label(),
                        c.label
                    );
                }
                let _ = write!(out, "\n|---|");
                for _ in &paper.columns {
                    let _ = write!(out, "---:|---:|");
                }
                out.push('\n');
                for (pi, p) in self.exp.pairs.iter().enumerate() {
                    let _ = write!(out, "| {} |", p.label);
                    for (ci, c) in paper.columns.iter().enumerate() {
                        let _ = write!(
                            out,
                            " {} | {} |",
                            fmt_stat(self.stat(scenario, pi, c.metric), self.runs),
                            fmt_num(paper_val(pi, ci))
                        );
                    }
                    out.push('\n');
                }
            }
        }
        out.push('\n');
        if let Some(note) = &paper.note {
            let _ = writeln!(out, "Note: {}\n", note.trim());
        }

        // Orderings.
        let _ = writeln!(
            out,
            "#### Controller ordering (best first; only the pairs the paper reports)\n\n\
             | quantity | ours | paper | pairwise orders agreeing |\n|---|---|---|---:|"
        );
        let mut disagreements = Vec::new();
        let mut agree_total = (0, 0);
        let mut best_ours: BTreeMap<usize, usize> = BTreeMap::new();
        let mut best_paper: BTreeMap<usize, usize> = BTreeMap::new();
        for (ci, c) in paper.columns.iter().enumerate() {
            let ours: Vec<(usize, f64)> = pairs_with
                .iter()
                .map(|&pi| (pi, self.stat(scenario, pi, c.metric).mean))
                .filter(|(_, v)| v.is_finite())
                .collect();
            let theirs: Vec<(usize, f64)> = pairs_with
                .iter()
                .map(|&pi| (pi, paper_val(pi, ci)))
                .collect();
            let (ro, rp) = (ranking(&ours), ranking(&theirs));
            let (a, n) = pairwise_agreement(&ro, &rp);
            agree_total = (agree_total.0 + a, agree_total.1 + n);
            let _ = writeln!(
                out,
                "| {} | {} | {} | {a}/{n} |",
                c.label,
                ordering_text(self.exp, &ro),
                ordering_text(self.exp, &rp)
            );
            if let (Some(bo), Some(bp)) = (ro.first(), rp.first()) {
                *best_ours.entry(bo.0).or_default() += 1;
                *best_paper.entry(bp.0).or_default() += 1;
                // The paper's best is unique unless tied.
                let paper_tied = rp.get(1).is_some_and(|x| x.1.abs() == bp.1.abs());
                if bo.0 != bp.0 && !paper_tied {
                    let rank = ro.iter().position(|x| x.0 == bp.0).map_or(0, |r| r + 1);
                    disagreements.push(format!(
                        "{}: the paper has {} lowest ({}); ours has {} lowest ({}) and {} \
                         {} of {} ({}).",
                        c.label,
                        self.exp.pairs[bp.0].label,
                        fmt_num(bp.1),
                        self.exp.pairs[bo.0].label,
                        fmt_num(bo.1),
                        self.exp.pairs[bp.0].label,
                        ordinal(rank),
                        ro.len(),
                        fmt_num(ro.iter().find(|x| x.0 == bp.0).map_or(f64::NAN, |x| x.1)),
                    ));
                }
            }
            if paper.compare == Compare::Values {
                for &pi in &pairs_with {
                    let o = self.stat(scenario, pi, c.metric).mean;
                    let p = paper_val(pi, ci);
                    if o.is_finite() && p != 0.0 {
                        let ratio = o.abs() / p.abs();
                        if !(1.0 / 3.0..=3.0).contains(&ratio) {
                            disagreements.push(format!(
                                "{} of {}: ours {} vs the paper's {} ({}× the paper's).",
                                c.label,
                                self.exp.pairs[pi].label,
                                fmt_num(o),
                                fmt_num(p),
                                fmt_num(ratio)
                            ));
                        }
                    }
                }
            }
        }
        let _ = writeln!(
            out,
            "\nOverall {} of {} pairwise orderings agree with the paper's.\n",
            agree_total.0, agree_total.1
        );
        if best_ours != best_paper {
            let list = |m: &BTreeMap<usize, usize>| {
                let mut v: Vec<(usize, usize)> = m.iter().map(|(p, n)| (*p, *n)).collect();
                v.sort_by_key(|x| std::cmp::Reverse(x.1));
                v.iter()
                    .map(|(p, n)| format!("{} in {n}", self.exp.pairs[*p].label))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            disagreements.insert(
                0,
                format!(
                    "Best pair over the {} quantities — ours: {}; the paper: {}.",
                    paper.columns.len(),
                    list(&best_ours),
                    list(&best_paper)
                ),
            );
        }

        // Effects.
        if !self.exp.effects.is_empty() {
            let _ = writeln!(
                out,
                "#### Effects of single changes (relative change of `with` against `base`)\n\n\
                 | change | quantity | ours | paper |\n|---|---|---:|---:|"
            );
            for e in &self.exp.effects {
                let (Some(b), Some(w)) = (
                    self.exp.pairs.iter().position(|p| p.label == e.base),
                    self.exp.pairs.iter().position(|p| p.label == e.with),
                ) else {
                    continue;
                };
                let mut all_small = true;
                let mut opposite = Vec::new();
                let mut absent = Vec::new();
                for (ci, c) in paper.columns.iter().enumerate() {
                    let (ob, ow) = (
                        self.stat(scenario, b, c.metric),
                        self.stat(scenario, w, c.metric),
                    );
                    let ours = rel(ob.mean, ow.mean);
                    let theirs = rel(paper_val(b, ci), paper_val(w, ci));
                    let noise = self.paired_noise(scenario, b, w, c.metric);
                    let _ = writeln!(
                        out,
                        "| {} ({} → {}) | {} | {}{} | {} |",
                        e.name,
                        e.base,
                        e.with,
                        c.label,
                        fmt_pct(ours),
                        noise.map_or(String::new(), |n| format!(" (± {} %)", fmt_num(n))),
                        fmt_pct(theirs)
                    );
                    if ours.abs() >= 1.0 {
                        all_small = false;
                    }
                    if ours.is_finite()
                        && theirs.is_finite()
                        && ours.abs() >= 1.0
                        && theirs.abs() >= 1.0
                        && ours.signum() != theirs.signum()
                    {
                        opposite.push(format!(
                            "{} ({} ours vs {} paper)",
                            c.label,
                            fmt_pct(ours),
                            fmt_pct(theirs)
                        ));
                    }
                    if ours.abs() < 1.0 && theirs.abs() >= 5.0 {
                        absent.push(format!(
                            "{} ({} paper, {} ours)",
                            c.label,
                            fmt_pct(theirs),
                            fmt_pct(ours)
                        ));
                    }
                }
                if all_small {
                    disagreements.push(format!(
                        "{}: adds nothing measurable here — every compared quantity changes by \
                         less than 1 % ({} → {}).",
                        e.name, e.base, e.with
                    ));
                }
                if !opposite.is_empty() {
                    disagreements.push(format!(
                        "{} moves these the other way from the paper: {}.",
                        e.name,
                        opposite.join("; ")
                    ));
                }
                if !absent.is_empty() && !all_small {
                    disagreements.push(format!(
                        "{}: the paper's change of at least 5 % is absent here (under 1 %): {}.",
                        e.name,
                        absent.join("; ")
                    ));
                }
            }
            out.push('\n');
        }

        let _ = writeln!(out, "#### Where ours disagree with the paper\n");
        if disagreements.is_empty() {
            let _ = writeln!(
                out,
                "Nothing beyond what the tables show: the best pair per quantity matches.\n"
            );
        } else {
            for d in disagreements {
                let _ = writeln!(out, "- {d}");
            }
            out.push('\n');
        }
    }

    /// Standard deviation of the paired relative difference over Monte Carlo runs \[%\]
    /// (common random numbers: run k of both pairs saw the same wind).
    fn paired_noise(&self, scenario: usize, b: usize, w: usize, m: Metric) -> Option<f64> {
        if self.runs < 2 {
            return None;
        }
        let rb = runs_of(self.results, scenario, b);
        let rw = runs_of(self.results, scenario, w);
        let diffs: Vec<f64> = rb
            .iter()
            .filter_map(|x| {
                rw.iter()
                    .find(|y| y.case.run == x.case.run)
                    .map(|y| rel(x.get(m), y.get(m)))
            })
            .collect();
        let s = stat(&diffs);
        (s.n > 1).then_some(s.std)
    }
}

fn rel(base: f64, with: f64) -> f64 {
    if base.abs() > 0.0 {
        100.0 * (with.abs() - base.abs()) / base.abs()
    } else {
        f64::NAN
    }
}

fn fmt_pct(v: f64) -> String {
    if v.is_finite() {
        format!("{v:+.2} %")
    } else {
        "—".to_owned()
    }
}

fn ordinal(n: usize) -> String {
    let suffix = match (n % 10, n % 100) {
        (1, x) if x != 11 => "st",
        (2, x) if x != 12 => "nd",
        (3, x) if x != 13 => "rd",
        _ => "th",
    };
    format!("{n}{suffix}")
}

/// The text of `report.md`.
pub fn report_md(
    exp: &ExperimentFile,
    file: &Path,
    results: &[CaseResult],
    plot_lines: &[String],
    wall_s: f64,
) -> String {
    let runs = exp.runs();
    let ctx = ReportCtx { exp, results, runs };
    let mut out = String::new();
    let _ = writeln!(out, "# Experiment `{}`\n", exp.name);
    if let Some(d) = &exp.description {
        let _ = writeln!(out, "{}\n", d.trim());
    }
    let ok = results.iter().filter(|r| r.ok).count();
    let _ = writeln!(
        out,
        "From `{}`: {} scenario(s) × {} pair(s) × {} run(s) = {} cases, lockstep, {} s each; \
         {ok} of {} finished, in {:.1} s wall. One row per case in `results.csv`; the run \
         directories are in `cases/`.\n",
        file.display(),
        exp.scenarios.len(),
        exp.pairs.len(),
        runs,
        results.len(),
        exp.duration_s,
        results.len(),
        wall_s
    );
    let _ = writeln!(out, "## Setup\n");
    for s in &exp.scenarios {
        let _ = writeln!(out, "- scenario `{}`: `{}`", s.name, s.base.display());
    }
    for p in &exp.pairs {
        let mut lqr = String::new();
        if p.lqr_scheduling.is_some() || p.lqr_relaxation.is_some() {
            lqr = format!(
                ", LQR scheduling {} / relaxation {}",
                p.lqr_scheduling.as_deref().unwrap_or("(base file's)"),
                p.lqr_relaxation.as_deref().unwrap_or("(base file's)")
            );
        }
        let _ = writeln!(
            out,
            "- pair **{}**: outer `{}`, inner `{}`{lqr}",
            p.label, p.outer, p.inner
        );
    }
    match &exp.monte_carlo {
        Some(mc) => {
            let _ = writeln!(
                out,
                "- Monte Carlo: {} runs per pair, wind phases φx, φy, φz each uniform in [0, 2π) \
                 from {} seeded with {}; run k uses the same phases for every pair; initial \
                 state and reference unchanged.",
                mc.runs, mc.rng, mc.seed
            );
        }
        None => {
            let _ = writeln!(out, "- one run per pair, the base files' wind phases.");
        }
    }
    let _ = writeln!(
        out,
        "\nThe paper's \"Mean Error\" (Tables 2, 4) does not say whether it is signed or \
         absolute. We report the signed mean, the MAE and the variance per axis side by side; \
         the comparison with the paper uses the **MAE**. Errors are position − reference over \
         the whole run, which the start 5 m off the helix (reference at (0, 5, 0), vehicle at \
         the origin) dominates; the after-5 s columns leave that transient out.\n"
    );

    let failed: Vec<&CaseResult> = results.iter().filter(|r| !r.ok).collect();
    if !failed.is_empty() {
        let _ = writeln!(out, "## Failed cases\n");
        for r in failed {
            let _ = writeln!(
                out,
                "- `{}`: {}",
                r.case.name,
                r.failure
                    .as_deref()
                    .unwrap_or("failed")
                    .lines()
                    .next()
                    .unwrap_or("")
            );
        }
        out.push('\n');
    }

    for (si, s) in exp.scenarios.iter().enumerate() {
        let _ = writeln!(out, "## Scenario `{}`\n", s.name);
        let _ = writeln!(out, "### Our numbers\n");
        ctx.ours_table(&mut out, si);
        if let Some(paper) = &exp.paper {
            ctx.paper_section(&mut out, si, paper);
        }
        let _ = writeln!(out, "### Compute time\n");
        ctx.compute_table(&mut out, si);
    }
    let _ = writeln!(out, "## Plots\n");
    if plot_lines.is_empty() {
        let _ = writeln!(out, "(none)");
    }
    for l in plot_lines {
        let _ = writeln!(out, "{l}");
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Running it.

/// Options of `rig experiment`.
#[derive(Debug, Clone)]
pub struct ExperimentOptions {
    /// The experiment file.
    pub file: PathBuf,
    /// Report directory; default `runs/<name>-<unix time>`.
    pub out: Option<PathBuf>,
}

/// Loads and validates an experiment file and its base scenarios; returns the experiment and
/// each scenario's base table.
pub fn load(file: &Path) -> Result<(ExperimentFile, Vec<(PathBuf, toml::Table)>)> {
    let text =
        std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
    let exp = ExperimentFile::parse(&text, file)?;
    exp.validate()
        .map_err(|e| anyhow!("{}: {e}", file.display()))?;
    let dir = file.parent().unwrap_or(Path::new("."));
    let mut bases = Vec::new();
    for (i, s) in exp.scenarios.iter().enumerate() {
        let path = dir.join(&s.base);
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "{}: key `scenarios[{i}].base`: reading {}",
                file.display(),
                path.display()
            )
        })?;
        let table: toml::Table = text
            .parse()
            .with_context(|| format!("parsing {}", path.display()))?;
        if exp.monte_carlo.is_some() {
            let wind = table
                .get("wind")
                .and_then(|w| w.get("enabled"))
                .and_then(toml::Value::as_bool);
            if wind != Some(true) {
                bail!(
                    "{}: key `monte_carlo` draws wind phases, but scenario `{}` ({}) has \
                     wind.enabled = false: allowed is a scenario with wind",
                    file.display(),
                    s.name,
                    path.display()
                );
            }
        }
        bases.push((path, table));
    }
    Ok((exp, bases))
}

/// Runs an experiment; returns whether every case succeeded.
pub fn experiment(opts: &ExperimentOptions) -> Result<bool> {
    let started = Instant::now();
    let (exp, bases) = load(&opts.file)?;
    let out = match &opts.out {
        Some(d) => d.clone(),
        None => PathBuf::from("runs").join(format!(
            "{}-{}",
            exp.name,
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs())
        )),
    };
    std::fs::create_dir_all(out.join("cases"))
        .with_context(|| format!("creating {}", out.join("cases").display()))?;

    // Every case, written and validated before anything runs.
    let phases: Vec<Option<[f64; 3]>> = match &exp.monte_carlo {
        Some(mc) => draw_phases(mc).into_iter().map(Some).collect(),
        None => vec![None],
    };
    let mut cases = Vec::new();
    for (si, s) in exp.scenarios.iter().enumerate() {
        for (run, ph) in phases.iter().enumerate() {
            for (pi, p) in exp.pairs.iter().enumerate() {
                let name = format!("{}-{}-r{run:02}", s.name, p.slug());
                cases.push(Case {
                    dir: out.join("cases").join(&name),
                    name,
                    scenario: si,
                    pair: pi,
                    run,
                    phases: *ph,
                });
            }
        }
    }
    let mut files = Vec::new();
    for c in &cases {
        let (base_path, base) = &bases[c.scenario];
        let text = case_text(base, &exp, c, base_path)?;
        std::fs::create_dir_all(&c.dir).with_context(|| format!("creating {}", c.dir.display()))?;
        let file = c.dir.join("scenario.toml");
        std::fs::write(&file, text).with_context(|| format!("writing {}", file.display()))?;
        load_scenario(Some(&file)).with_context(|| format!("case {}", c.name))?;
        files.push(file);
    }

    let tty = std::io::stderr().is_terminal();
    let bar = if tty {
        indicatif::ProgressBar::new(cases.len() as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} cases  {elapsed_precise} (eta {eta})  {msg}",
        )
        .map_err(|e| anyhow!("progress bar template: {e}"))?,
    );
    let mut results = Vec::new();
    let mut interrupted = false;
    for (i, (c, file)) in cases.iter().zip(&files).enumerate() {
        bar.set_message(c.name.clone());
        let ran = run(&RunOptions {
            scenario: Some(file.clone()),
            mode: Some(Mode::Lockstep),
            out: Some(c.dir.clone()),
            iox_prefix: None,
            quiet: true,
        })
        .map(|(_, ok)| ok);
        let r = read_result(c, ran);
        let line = format!(
            "[{}/{}] {} {} ({:.2} s wall, RMSE {} m)",
            i + 1,
            cases.len(),
            c.name,
            if r.ok { "ok" } else { "FAILED" },
            r.wall_s,
            fmt_num(r.get(Metric::Rmse))
        );
        if tty {
            bar.println(line);
        } else {
            eprintln!("{line}");
        }
        bar.inc(1);
        interrupted = r
            .failure
            .as_deref()
            .is_some_and(|f| f.contains("interrupted (SIGINT)"));
        results.push(r);
        if interrupted {
            break;
        }
    }
    bar.finish_and_clear();

    let csv_path = out.join("results.csv");
    std::fs::write(&csv_path, results_csv(&exp, &results))
        .with_context(|| format!("writing {}", csv_path.display()))?;

    // Plots: run 0 of every pair per scenario. A failed plot is reported, never fatal.
    let mut plot_lines = Vec::new();
    let plot_dir = out.join("plots");
    for (si, s) in exp.scenarios.iter().enumerate() {
        let traces: Vec<(String, PathBuf)> = results
            .iter()
            .filter(|r| r.case.scenario == si && r.case.run == 0 && r.ok)
            .map(|r| {
                (
                    exp.pairs[r.case.pair].label.clone(),
                    r.case.dir.join("trajectory.csv"),
                )
            })
            .collect();
        for (what, res) in plots::scenario_plots(&plot_dir, &s.name, &traces) {
            match res {
                Ok(paths) => {
                    let names: Vec<String> = paths
                        .iter()
                        .map(|p| {
                            let rel = p.strip_prefix(&out).unwrap_or(p);
                            format!("[`{}`]({})", rel.display(), rel.display())
                        })
                        .collect();
                    plot_lines.push(format!("- {what}: {}", names.join(", ")));
                }
                Err(e) => {
                    eprintln!("rig: plot {what} of {} failed: {e:#}", s.name);
                    plot_lines.push(format!("- {what}: **failed**: {e:#}"));
                }
            }
        }
    }

    let wall_s = started.elapsed().as_secs_f64();
    let report = report_md(&exp, &opts.file, &results, &plot_lines, wall_s);
    let report_path = out.join("report.md");
    std::fs::write(&report_path, &report)
        .with_context(|| format!("writing {}", report_path.display()))?;
    let ok = results.iter().filter(|r| r.ok).count();
    println!(
        "experiment {}: {ok}/{} cases ok in {wall_s:.1} s; report {}",
        exp.name,
        cases.len(),
        report_path.display()
    );
    if interrupted {
        eprintln!("rig: experiment interrupted; the report covers the cases run so far");
    }
    Ok(ok == cases.len())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn slugs_are_distinct_for_the_ablation_labels() {
        let labels = [
            "MPC–LQR (baseline)",
            "MPC–LQR + PSO",
            "MPC–LQR + Scheduling only",
            "PSMC–LQR (full)",
            "Geometric SE(3)",
        ];
        let slugs: Vec<String> = labels.iter().map(|l| slug(l)).collect();
        assert_eq!(slugs[0], "mpc-lqr-baseline");
        assert_eq!(slugs[1], "mpc-lqr-plus-pso");
        assert_eq!(slugs[4], "geometric-se-3");
    }

    #[test]
    fn same_seed_same_phases_in_range() {
        let mc = MonteCarlo {
            runs: 5,
            rng: "pcg64".into(),
            seed: 42,
            draw: "wind-phases".into(),
        };
        let a = draw_phases(&mc);
        assert_eq!(a, draw_phases(&mc));
        assert_eq!(a.len(), 5);
        assert!(
            a.iter()
                .flatten()
                .all(|p| (0.0..std::f64::consts::TAU).contains(p))
        );
        let other = draw_phases(&MonteCarlo { seed: 43, ..mc });
        assert_ne!(a, other);
    }

    #[test]
    fn numbers_format_with_four_significant_digits() {
        assert_eq!(fmt_num(0.1117), "0.1117");
        assert_eq!(fmt_num(12.48), "12.48");
        assert_eq!(fmt_num(0.000031), "3.100e-5");
        assert_eq!(fmt_num(f64::NAN), "—");
    }

    #[test]
    fn ordering_agreement_counts_pairs() {
        let ours = [(0, 3.0), (1, 1.0), (2, 2.0)];
        let paper = [(0, 1.0), (1, 2.0), (2, 3.0)];
        let (ro, rp) = (ranking(&ours), ranking(&paper));
        // paper: 0<1<2; ours: 1<2<0 → (0,1) no, (0,2) no, (1,2) yes.
        assert_eq!(pairwise_agreement(&ro, &rp), (1, 3));
    }
}

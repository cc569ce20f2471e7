//! The experiment file (`configs/experiments/*.toml`): typed, strict, validated before any
//! case runs, and loaded with its base scenarios.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use serde::Deserialize;

use inner_loop::ControllerKind;
use outer_loop::OuterVariant;
use rig::msg::ProcessKind;
use strum::VariantArray;

use supervisor::summary::Summary;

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
    /// The controller parameter sets every scenario is flown with (`[run] params` of the
    /// cases): `"paper"`, `"tuned"` or files. [`load`] expands each scenario into one per set,
    /// named `<scenario>-<set>`, so every table of the report shows each set.
    pub params: Vec<String>,
    /// The scenarios, each a base scenario file.
    pub scenarios: Vec<ScenarioEntry>,
    /// The parameter set of each entry of `scenarios` after [`load`] expanded them.
    #[serde(skip)]
    pub scenario_params: Vec<String>,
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
    /// Keys of the base replaced or added for this entry, dotted (`"estimator.fix" =
    /// "gnss"`); the scenario so made is validated like any other.
    #[serde(default)]
    pub set: BTreeMap<String, toml::Value>,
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
    /// Keys of the pair's controllers replaced for this pair, dotted below `[outer]` or
    /// `[inner]`: a law's own options, for an ablation (`"inner.lqr.scheduling" = "none"`).
    /// Each case's scenario so made is validated like any other before anything runs.
    #[serde(default)]
    pub set: BTreeMap<String, toml::Value>,
}

impl PairEntry {
    /// The pair's overrides as one line, `key = value, …` (empty without any).
    pub fn overrides(&self) -> String {
        let kv: Vec<String> = self.set.iter().map(|(k, v)| format!("{k} = {v}")).collect();
        kv.join(", ")
    }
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
    /// What is drawn: only "wind-phases" (each of `wind.phase_rad` uniform in [0, 2π); a
    /// scenario with `[air] turbulence`, `[sensing]` or `[estimator]` flies run `k` with each
    /// of their seeds `seed + k`).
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

/// The tracking metrics of one run (all from `summary.json`), in CSV order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, strum::VariantArray)]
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
    pub const ALL: &'static [Metric] = Metric::VARIANTS;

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

    /// Its value in a run's summary.
    pub(super) fn value(self, s: &Summary) -> f64 {
        let t = &s.tracking;
        match self {
            Metric::MeanX => t.mean_m.x,
            Metric::MeanY => t.mean_m.y,
            Metric::MeanZ => t.mean_m.z,
            Metric::MaeX => t.mae_m.x,
            Metric::MaeY => t.mae_m.y,
            Metric::MaeZ => t.mae_m.z,
            Metric::VarX => t.variance_m2.x,
            Metric::VarY => t.variance_m2.y,
            Metric::VarZ => t.variance_m2.z,
            Metric::Rmse => t.rmse_m,
            Metric::MaxErr => t.max_err_m,
            Metric::Effort => t.control_effort_rad_s,
            Metric::Mae5X => t.mae_after_5s_m.x,
            Metric::Mae5Y => t.mae_after_5s_m.y,
            Metric::Mae5Z => t.mae_after_5s_m.z,
            Metric::Rmse5 => t.rmse_after_5s_m,
            Metric::MaxErr5 => t.max_err_after_5s_m,
        }
    }

    pub(super) fn index(self) -> usize {
        self as usize
    }
}

/// Processes whose per-step compute time is reported.
pub(super) const PROCESSES: [ProcessKind; 3] =
    [ProcessKind::Plant, ProcessKind::Inner, ProcessKind::Outer];

/// The config spellings of every value of a configuration enum (the registered controllers,
/// the LQR's options).
fn names<T: VariantArray + Copy + Into<&'static str>>() -> Vec<&'static str> {
    T::VARIANTS.iter().map(|&v| v.into()).collect()
}

/// File-name form of a label: lower-case letters and digits joined by `-`, `+` as "plus".
pub(super) fn slug(s: &str) -> String {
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

/// The error for key `key` set to `value`, which is not allowed: names what is (`allowed`).
fn bad(key: &str, value: &dyn std::fmt::Display, allowed: &str) -> std::result::Result<(), String> {
    Err(format!("key `{key}` = {value}: allowed is {allowed}"))
}

impl ExperimentFile {
    /// Parses an experiment file.
    pub fn parse(text: &str, origin: &Path) -> Result<Self> {
        toml::from_str(text).map_err(|e| anyhow!("{}: {e}", origin.display()))
    }

    /// Checks the keys the types cannot: ranges, names, and that the paper's rows name pairs.
    pub fn validate(&self) -> std::result::Result<(), String> {
        self.validate_params()?;
        self.validate_name_and_duration()?;
        self.validate_scenarios()?;
        self.validate_pairs()?;
        if let Some(mc) = &self.monte_carlo {
            Self::validate_monte_carlo(mc)?;
        }
        if let Some(p) = &self.paper {
            self.validate_paper(p)?;
        }
        self.validate_effects()
    }

    /// Checks `params`: at least one set, each a set name or file path, each once.
    fn validate_params(&self) -> std::result::Result<(), String> {
        if self.params.is_empty() {
            return bad(
                "params",
                &"[]",
                "one or more parameter sets, e.g. [\"paper\", \"tuned\"]",
            );
        }
        for (i, p) in self.params.iter().enumerate() {
            if slug(p).is_empty() || self.params[..i].contains(p) {
                return bad(
                    &format!("params[{i}]"),
                    &format!("{p:?}"),
                    "a set name (\"paper\", \"tuned\") or file path, each once",
                );
            }
        }
        Ok(())
    }

    /// Checks `name` (a non-empty name of `[a-z0-9-]`) and `duration_s` (in (0, 3600] s).
    fn validate_name_and_duration(&self) -> std::result::Result<(), String> {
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
        Ok(())
    }

    /// Checks `[[scenarios]]`: at least one, each named in `[a-z0-9-]` by a name no other has.
    fn validate_scenarios(&self) -> std::result::Result<(), String> {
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
        Ok(())
    }

    /// Checks `[[pairs]]`: at least one, each with a label (and file-name form) no other pair
    /// has, then each pair's controllers and `set` keys.
    fn validate_pairs(&self) -> std::result::Result<(), String> {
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
            Self::validate_pair_controllers(i, p)?;
        }
        Ok(())
    }

    /// Checks pair `i`'s `outer` and `inner` (registered controllers) and its `set` keys (below
    /// `[outer]` or `[inner]`, other than `controller`).
    fn validate_pair_controllers(i: usize, p: &PairEntry) -> std::result::Result<(), String> {
        for (key, v, allowed) in [
            ("outer", &p.outer, names::<OuterVariant>()),
            ("inner", &p.inner, names::<ControllerKind>()),
        ] {
            if !allowed.contains(&v.as_str()) {
                return bad(
                    &format!("pairs[{i}].{key}"),
                    &format!("{v:?}"),
                    &format!("one of {allowed:?}"),
                );
            }
        }
        for key in p.set.keys() {
            let controller = |t: &str| format!("{t}.controller");
            if !(key.starts_with("outer.") || key.starts_with("inner."))
                || [controller("outer"), controller("inner")].contains(key)
            {
                return bad(
                    &format!("pairs[{i}].set"),
                    &format!("{key:?}"),
                    "a key below [outer] or [inner] other than controller (the pair's \
                     outer and inner name those)",
                );
            }
        }
        Ok(())
    }

    /// Checks `[monte_carlo]`: `runs` in [1, 1000], `rng` "pcg64", `draw` "wind-phases".
    fn validate_monte_carlo(mc: &MonteCarlo) -> std::result::Result<(), String> {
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
        Ok(())
    }

    /// Checks `[paper]`: at least one column, and each row of `values` keyed by a pair's label
    /// with one finite number per column.
    fn validate_paper(&self, p: &PaperTable) -> std::result::Result<(), String> {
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
        Ok(())
    }

    /// Checks `[[effects]]`: each `base` and `with` is the label of one of the pairs.
    fn validate_effects(&self) -> std::result::Result<(), String> {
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

/// The scenario tables whose `seed` a Monte Carlo run `k` sets to `monte_carlo.seed + k`.
pub(super) const SEEDED: [&str; 2] = ["sensing", "estimator"];

/// Loads and validates an experiment file and its base scenarios; returns the experiment and
/// each scenario's base table (with its entry's `set` applied).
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
        let mut table: toml::Table = text
            .parse()
            .with_context(|| format!("parsing {}", path.display()))?;
        // the cases are written in the report directory: what the base extends, and its own
        // files, stay its
        supervisor::params::resolve_extends(&mut table, &path)?;
        supervisor::params::anchor_table(&mut table, &path)?;
        for (key, value) in &s.set {
            supervisor::overrides::set(&mut table, key, value.clone())
                .with_context(|| format!("{}: key `scenarios[{i}].set.{key}`", file.display()))?;
        }
        if exp.monte_carlo.is_some() {
            let wind = table
                .get("wind")
                .and_then(|w| w.get("enabled"))
                .and_then(toml::Value::as_bool);
            let turbulence = table.get("air").and_then(|a| a.get("turbulence")).is_some();
            let seeded = SEEDED.iter().any(|t| table.contains_key(*t));
            if wind != Some(true) && !turbulence && !seeded {
                bail!(
                    "{}: key `monte_carlo` draws wind phases and noise seeds, but scenario \
                     `{}` ({}) has wind.enabled = false, no air.turbulence, no [sensing] and no \
                     [estimator]: allowed is a scenario with one of them",
                    file.display(),
                    s.name,
                    path.display()
                );
            }
        }
        bases.push((path, table));
    }
    // one scenario per (scenario, parameter set)
    let mut exp = exp;
    let (mut scenarios, mut expanded) = (Vec::new(), Vec::new());
    exp.scenario_params.clear();
    for (s, (path, table)) in exp.scenarios.iter().zip(bases) {
        for p in &exp.params {
            let mut t = table.clone();
            let set = if supervisor::params::SHIPPED.contains(&p.as_str()) {
                p.clone()
            } else {
                // a file: relative to the experiment file, as `base` is
                let f = dir.join(p);
                std::fs::canonicalize(&f)
                    .with_context(|| {
                        format!("{}: key `params`: reading {}", file.display(), f.display())
                    })?
                    .display()
                    .to_string()
            };
            supervisor::overrides::set(&mut t, "run.params", toml::Value::String(set))?;
            scenarios.push(ScenarioEntry {
                name: format!("{}-{}", s.name, slug(p)),
                base: s.base.clone(),
                set: s.set.clone(),
            });
            exp.scenario_params.push(p.clone());
            expanded.push((path.clone(), t));
        }
    }
    exp.scenarios = scenarios;
    Ok((exp, expanded))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    /// Every shipped experiment loads, its scenarios' `set` applied to their bases.
    #[test]
    fn every_shipped_experiment_loads_with_its_edits() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/experiments");
        let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .collect();
        files.sort();
        assert!(files.len() >= 5, "{files:?}");
        for f in &files {
            let (exp, bases) = load(f).unwrap_or_else(|e| panic!("{}: {e:#}", f.display()));
            assert_eq!(bases.len(), exp.scenarios.len(), "{}", f.display());
        }
        let (exp, bases) = load(&dir.join("sensing.toml")).unwrap();
        let at = |name: &str| {
            let i = exp
                .scenarios
                .iter()
                .position(|s| s.name.starts_with(name))
                .expect(name);
            &bases[i].1
        };
        assert_eq!(at("helix-gnss")["estimator"]["fix"].as_str(), Some("gnss"));
        assert_eq!(
            at("eight-noise")["sensing"]["position_noise_m"].as_float(),
            Some(0.02)
        );
        assert!(!at("helix-truth").contains_key("estimator"));
    }

    /// A pair sets its controllers' options (the paper's ablation), and only those.
    #[test]
    fn a_pair_sets_keys_of_its_controllers_only() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/experiments");
        let (exp, _) = load(&dir.join("paper-table5.toml")).unwrap();
        let p = exp
            .pairs
            .iter()
            .find(|p| p.label == "PSMC–LQR (full)")
            .unwrap();
        assert_eq!(
            p.overrides(),
            "inner.lqr.relaxation = \"paper\", inner.lqr.scheduling = \"speed\""
        );
        for (key, ok) in [
            ("inner.lqr.scheduling", true),
            ("outer.mpc.r_z", true),
            ("inner.controller", false),
            ("wind.enabled", false),
        ] {
            let mut bad = exp.clone();
            bad.pairs[0].set = BTreeMap::from([(key.to_owned(), toml::Value::Boolean(true))]);
            let r = bad.validate();
            assert_eq!(r.is_ok(), ok, "{key}: {r:?}");
            if let Err(e) = r {
                assert!(e.contains("pairs[0].set") && e.contains(key), "{e}");
            }
        }
    }
}

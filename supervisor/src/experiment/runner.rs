//! The cases of an experiment: one scenario file per (scenario, pair, Monte Carlo run), each
//! run through `rig run` in lockstep, and what each measured, read from its `summary.json`.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64;

use rig::config::Mode;
use rig::msg::ProcessKind;

use super::config::{ExperimentFile, Metric, MonteCarlo, PROCESSES};
use super::report::fmt_num;
use crate::run::{RunOptions, load_scenario, run};
use crate::summary::Summary;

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

pub(super) fn set(doc: &mut toml::Table, dotted: &str, value: toml::Value) -> Result<()> {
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
pub(super) fn case_text(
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
        // and the seeded noise: run k flies the Dryden gusts, the sensing noise and the
        // sensors of seed `monte_carlo.seed + k`
        if let Some(mc) = &exp.monte_carlo {
            // (TOML integers are i64: the seed is kept within them)
            let seed = mc.seed.wrapping_add(case.run as u64) & (i64::MAX as u64);
            let seed = toml::Value::Integer(seed as i64);
            if base.get("air").and_then(|a| a.get("turbulence")).is_some() {
                set(&mut doc, "air.turbulence.seed", seed.clone())?;
            }
            for table in super::config::SEEDED {
                if base.contains_key(table) {
                    set(&mut doc, &format!("{table}.seed"), seed.clone())?;
                }
            }
        }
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

pub(super) fn read_result(case: &Case, ran: Result<bool>) -> CaseResult {
    let mut r = CaseResult {
        case: case.clone(),
        ok: false,
        failure: None,
        wall_s: f64::NAN,
        values: [f64::NAN; Metric::ALL.len()],
        compute_us: [[f64::NAN; 2]; 3],
        fallbacks: [f64::NAN; 2],
    };
    let summary = Summary::read(&case.dir);
    match (&ran, &summary) {
        (Err(e), _) => r.failure = Some(format!("{e:#}")),
        (Ok(_), Err(e)) => r.failure = Some(format!("{e:#}")),
        (Ok(ok), Ok(s)) => {
            r.ok = *ok;
            if !ok {
                r.failure = Some(
                    s.failure
                        .as_ref()
                        .map_or("run failed", |f| f.cause.as_str())
                        .to_owned(),
                );
            }
        }
    }
    if let Ok(s) = &summary {
        r.wall_s = s.wall_s;
        for &m in Metric::ALL {
            r.values[m.index()] = m.value(s);
        }
        // A run no longer than 5 s has no after-5 s window (the summary writes zeros).
        if s.duration_s <= 5.0 {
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
        for (i, kind) in PROCESSES.iter().enumerate() {
            let c = s.timing.get(*kind).and_then(|p| p.compute_us);
            r.compute_us[i] = [c.map_or(f64::NAN, |c| c.p50), c.map_or(f64::NAN, |c| c.max)];
        }
        let fallbacks = |k| s.timing.get(k).map_or(f64::NAN, |p| p.fallbacks as f64);
        r.fallbacks = [fallbacks(ProcessKind::Inner), fallbacks(ProcessKind::Outer)];
    }
    r
}

/// Every case of the matrix, its scenario file written and validated before anything runs:
/// the cases and their scenario files.
pub(super) fn write_cases(
    exp: &ExperimentFile,
    bases: &[(PathBuf, toml::Table)],
    out: &Path,
) -> Result<(Vec<Case>, Vec<PathBuf>)> {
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
        let text = case_text(base, exp, c, base_path)?;
        std::fs::create_dir_all(&c.dir).with_context(|| format!("creating {}", c.dir.display()))?;
        let file = c.dir.join("scenario.toml");
        std::fs::write(&file, text).with_context(|| format!("writing {}", file.display()))?;
        load_scenario(Some(&file)).with_context(|| format!("case {}", c.name))?;
        files.push(file);
    }

    Ok((cases, files))
}

/// Runs the cases in order (stopping after one interrupted by SIGINT): their results, and
/// whether the experiment was interrupted.
pub(super) fn run_cases(cases: &[Case], files: &[PathBuf]) -> Result<(Vec<CaseResult>, bool)> {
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
    for (i, (c, file)) in cases.iter().zip(files).enumerate() {
        bar.set_message(c.name.clone());
        let ran = run(&RunOptions::quiet(
            file.clone(),
            Mode::Lockstep,
            c.dir.clone(),
        ))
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
    Ok((results, interrupted))
}

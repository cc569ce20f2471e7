//! The cases of an experiment: one scenario file per (scenario, pair, Monte Carlo run), each
//! run through `rig run` in lockstep, and what each measured, read from its `summary.json`.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64;

use rig::config::Mode;
use rig::msg::ProcessKind;

use super::config::{ExperimentFile, Metric, MonteCarlo, PROCESSES};
use super::disk;
use super::report::fmt_num;
use supervisor::overrides::{Set, set};
use supervisor::run::{RunOptions, load_scenario, run};
use supervisor::summary::Summary;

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
    for (key, v) in &pair.set {
        set(&mut doc, key, v.clone())?;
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

/// Every case of the matrix, in its order: scenario, then Monte Carlo run, then pair.
pub(super) fn plan(exp: &ExperimentFile, out: &Path) -> Vec<Case> {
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
    cases
}

/// Writes the scenario file of every case into its run directory and validates it before
/// anything runs: the files, in the cases' order.
pub(super) fn write_cases(
    exp: &ExperimentFile,
    bases: &[(PathBuf, toml::Table)],
    cases: &[Case],
) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for c in cases {
        let (base_path, base) = &bases[c.scenario];
        let text = case_text(base, exp, c, base_path)?;
        std::fs::create_dir_all(&c.dir).with_context(|| format!("creating {}", c.dir.display()))?;
        let file = c.dir.join("scenario.toml");
        std::fs::write(&file, text).with_context(|| format!("writing {}", file.display()))?;
        load_scenario(Some(&file), &[]).with_context(|| format!("case {}", c.name))?;
        files.push(file);
    }
    Ok(files)
}

/// The cores a job may use: slot `j` of `jobs` gets the `j`-th share of the cores this
/// process may run on (one each on a two-core machine with two jobs), or, with more jobs
/// than cores, core `j mod cores`. `None`: one job, which keeps the scenario's own cores.
fn job_core(slot: usize, jobs: usize) -> Option<usize> {
    if jobs <= 1 {
        return None;
    }
    let cores = core_affinity::get_core_ids()?;
    let n = cores.len().max(1);
    let per = (n / jobs).max(1);
    cores.get((slot * per) % n).map(|c| c.id)
}

/// How many cases run at once by default: the cores this process may use.
pub(super) fn default_jobs() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
}

/// Runs the cases, `jobs` at once (each job's processes and recorder on its own core, set as
/// the case's `lockstep.core` and `lockstep.supervisor_core`: lockstep trajectories do not
/// depend on where they run), stopping after a case interrupted by SIGINT, or before one the
/// disk has no room for ([`disk::Room`]): the results in the cases' order (those that ran),
/// and why the experiment stopped early, if it did.
pub(super) fn run_cases(
    cases: &[Case],
    files: &[PathBuf],
    jobs: usize,
) -> Result<(Vec<CaseResult>, Option<String>)> {
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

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
    let jobs = jobs.clamp(1, cases.len().max(1));
    let (next, done, interrupted) = (
        AtomicUsize::new(0),
        AtomicUsize::new(0),
        AtomicBool::new(false),
    );
    let results: Mutex<Vec<Option<CaseResult>>> = Mutex::new(vec![None; cases.len()]);
    let stopped: Mutex<Option<String>> = Mutex::new(None);
    let stop = |why: String| {
        interrupted.store(true, Ordering::Relaxed);
        stopped
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .get_or_insert(why);
    };
    let room = disk::Room::default();
    let out = cases.first().and_then(|c| c.dir.parent());
    let job = |slot: usize| {
        let pin = job_core(slot, jobs).map(|core| {
            let v = toml::Value::Integer(core as i64);
            vec![
                Set {
                    key: "lockstep.core".into(),
                    value: v.clone(),
                },
                Set {
                    key: "lockstep.supervisor_core".into(),
                    value: v,
                },
            ]
        });
        while !interrupted.load(Ordering::Relaxed) {
            if let Some(why) = out.and_then(|o| room.short(o, jobs)) {
                stop(why);
                break;
            }
            let i = next.fetch_add(1, Ordering::Relaxed);
            let (Some(c), Some(file)) = (cases.get(i), files.get(i)) else {
                break;
            };
            if tty && jobs == 1 {
                bar.set_message(c.name.clone());
            }
            let ran = run(&RunOptions {
                set: pin.clone().unwrap_or_default(),
                ..RunOptions::quiet(file.clone(), Mode::Lockstep, c.dir.clone())
            })
            .map(|(_, ok)| ok);
            let r = read_result(c, ran);
            room.ran(&c.dir, cases.len().saturating_sub(i + 1));
            let line = format!(
                "[{}/{}] {} {} ({:.2} s wall, RMSE {} m)",
                done.fetch_add(1, Ordering::Relaxed) + 1,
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
            if r.failure
                .as_deref()
                .is_some_and(|f| f.contains("interrupted (SIGINT)"))
            {
                stop("interrupted (SIGINT)".into());
            }
            results
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)[i] = Some(r);
        }
    };
    std::thread::scope(|s| {
        let job = &job;
        let handles: Vec<_> = (0..jobs)
            .map(|slot| {
                std::thread::Builder::new()
                    .name(format!("experiment-job-{slot}"))
                    .spawn_scoped(s, move || job(slot))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| match h {
                Ok(h) => h.join().map_err(|_| anyhow!("an experiment job panicked")),
                Err(e) => Err(anyhow!("starting an experiment job: {e}")),
            })
            .collect::<Result<Vec<()>>>()
    })?;
    bar.finish_and_clear();
    let results = results
        .into_inner()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .into_iter()
        .flatten()
        .collect();
    Ok((
        results,
        stopped
            .into_inner()
            .unwrap_or_else(std::sync::PoisonError::into_inner),
    ))
}

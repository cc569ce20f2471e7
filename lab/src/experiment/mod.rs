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
//!
//! `config` is the experiment file and its validation, `runner` writes and runs the cases
//! and reads their summaries, `disk` keeps a case from starting without room for it,
//! `statistics` aggregates over Monte Carlo runs and ranks the pairs, `report` writes
//! `results.csv` and `report.md`.

mod config;
mod disk;
mod report;
mod runner;
mod statistics;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, anyhow, bail};
use serde::{Deserialize, Serialize};

use crate::figures;
use config::ExperimentFile;
pub use config::load;
use report::{report_md, results_csv};
use runner::CaseResult;

/// Options of `rig experiment`.
#[derive(Debug, Clone)]
pub struct ExperimentOptions {
    /// The experiment file.
    pub file: PathBuf,
    /// Report directory; default `runs/<name>-<unix time>`.
    pub out: Option<PathBuf>,
    /// Cases run at once; default the cores this process may use.
    pub jobs: Option<usize>,
    /// Run only this shard of the cases.
    pub shard: Option<Shard>,
}

/// Shard `index` of `count` (1-based, as Slurm's and Kubernetes' job indices are made to read
/// with `$((i + 1))`): cases `index - 1`, `index - 1 + count`, … in the matrix's order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    /// Which shard, 1..=count.
    pub index: usize,
    /// How many shards the experiment is split into.
    pub count: usize,
}

impl Shard {
    /// `K/N` with 1 ≤ K ≤ N (clap's value parser, hence the `String` error).
    pub fn parse(arg: &str) -> Result<Self, String> {
        let bad = || format!("`{arg}`: expected K/N with 1 <= K <= N, e.g. 1/4");
        let (k, n) = arg.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            k.trim().parse::<usize>().map_err(|_| bad())?,
            n.trim().parse::<usize>().map_err(|_| bad())?,
        );
        if index == 0 || index > count {
            return Err(bad());
        }
        Ok(Self { index, count })
    }

    /// Whether case number `i` (0-based, in the matrix's order) is this shard's.
    fn owns(self, i: usize) -> bool {
        i % self.count == self.index - 1
    }
}

/// `shard.toml` of a shard's report directory: what `rig experiment merge` needs to join it.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ShardRecord {
    /// The experiment file, as it was given to `rig experiment`.
    experiment: PathBuf,
    /// Its text, so that a merge can tell that the file did not change meanwhile.
    experiment_text: String,
    /// Which shard this directory holds.
    shard: Shard,
}

const SHARD_FILE: &str = "shard.toml";

fn default_out(name: &str) -> PathBuf {
    PathBuf::from("runs").join(format!(
        "{name}-{}",
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs())
    ))
}

/// Runs an experiment (or one shard of it); returns whether every case it ran succeeded.
pub fn experiment(opts: &ExperimentOptions) -> Result<bool> {
    let started = Instant::now();
    let (exp, bases) = load(&opts.file)?;
    let out = opts.out.clone().unwrap_or_else(|| default_out(&exp.name));
    std::fs::create_dir_all(out.join("cases"))
        .with_context(|| format!("creating {}", out.join("cases").display()))?;

    let mut cases = runner::plan(&exp, &out);
    if let Some(shard) = opts.shard {
        cases = cases
            .into_iter()
            .enumerate()
            .filter(|(i, _)| shard.owns(*i))
            .map(|(_, c)| c)
            .collect();
        let record = ShardRecord {
            experiment: opts.file.clone(),
            experiment_text: std::fs::read_to_string(&opts.file)
                .with_context(|| format!("reading {}", opts.file.display()))?,
            shard,
        };
        let path = out.join(SHARD_FILE);
        std::fs::write(&path, toml::to_string(&record)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let files = runner::write_cases(&exp, &bases, &cases)?;
    let jobs = opts.jobs.unwrap_or_else(runner::default_jobs);
    let (results, stopped) = runner::run_cases(&cases, &files, jobs)?;
    let ok = write_report(&exp, &opts.file, &out, &results, started, jobs)?;
    let what = match opts.shard {
        Some(s) => format!("shard {}/{} of experiment {}", s.index, s.count, exp.name),
        None => format!("experiment {}", exp.name),
    };
    println!(
        "{what}: {ok}/{} cases ok in {:.1} s ({jobs} at once); report {}",
        cases.len(),
        started.elapsed().as_secs_f64(),
        out.join("report.md").display()
    );
    if let Some(why) = stopped {
        eprintln!("rig: experiment stopped: {why}; the report covers the cases run so far");
    }
    Ok(ok == cases.len())
}

/// `rig experiment merge DIR…`: joins the report directories of every shard of one
/// experiment into `out`, with the `results.csv`, `report.md` and plots a one-machine run
/// writes (the case directories are hard-linked where the file system allows, else copied).
/// Returns whether every case succeeded.
pub fn merge(dirs: &[PathBuf], out: Option<&Path>) -> Result<bool> {
    let started = Instant::now();
    let mut shards: Vec<(ShardRecord, &PathBuf)> = Vec::new();
    for d in dirs {
        let path = d.join(SHARD_FILE);
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "reading {} (is {} a `--shard` run?)",
                path.display(),
                d.display()
            )
        })?;
        let record: ShardRecord =
            toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        shards.push((record, d));
    }
    let Some((first, _)) = shards.first() else {
        bail!("no shard directories given");
    };
    let (file, text, count) = (
        first.experiment.clone(),
        first.experiment_text.clone(),
        first.shard.count,
    );
    for (r, d) in &shards {
        if r.experiment_text != text || r.shard.count != count {
            bail!(
                "{} is shard {}/{} of {}, not of the experiment of {} ({}, {count} shards)",
                d.display(),
                r.shard.index,
                r.shard.count,
                r.experiment.display(),
                dirs[0].display(),
                file.display()
            );
        }
    }
    for k in 1..=count {
        match shards.iter().filter(|(r, _)| r.shard.index == k).count() {
            1 => {}
            0 => bail!("shard {k}/{count} of {} is missing", file.display()),
            _ => bail!("shard {k}/{count} of {} is given twice", file.display()),
        }
    }
    let now = std::fs::read_to_string(&file)
        .with_context(|| format!("reading {} (the shards' experiment)", file.display()))?;
    if now != text {
        bail!(
            "{} changed since the shards ran: merge with the file they ran",
            file.display()
        );
    }
    let (exp, bases) = load(&file)?;
    let out = out.map_or_else(|| default_out(&exp.name), Path::to_path_buf);
    let cases = runner::plan(&exp, &out);
    runner::write_cases(&exp, &bases, &cases)?;
    let mut results = Vec::new();
    for (i, c) in cases.iter().enumerate() {
        let (_, dir) = shards
            .iter()
            .find(|(r, _)| r.shard.owns(i))
            .ok_or_else(|| anyhow!("no shard holds case {}", c.name))?;
        let from = dir.join("cases").join(&c.name);
        let ran = if from.join("summary.json").is_file() {
            link_tree(&from, &c.dir)?;
            supervisor::summary::Summary::read(&c.dir).map(|s| s.ok)
        } else {
            Err(anyhow!(
                "case {} has no summary.json in {} (did its shard finish?)",
                c.name,
                dir.display()
            ))
        };
        results.push(runner::read_result(c, ran));
    }
    let ok = write_report(&exp, &file, &out, &results, started, runner::default_jobs())?;
    println!(
        "experiment {}: {count} shards merged, {ok}/{} cases ok; report {}",
        exp.name,
        cases.len(),
        out.join("report.md").display()
    );
    Ok(ok == cases.len())
}

/// Hard-links (or, across file systems, copies) every file under `from` into `to`, keeping
/// the tree; a file already in `to` is replaced.
fn link_tree(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to).with_context(|| format!("creating {}", to.display()))?;
    for entry in std::fs::read_dir(from).with_context(|| format!("reading {}", from.display()))? {
        let entry = entry?;
        let (src, dst) = (entry.path(), to.join(entry.file_name()));
        if entry.file_type()?.is_dir() {
            link_tree(&src, &dst)?;
            continue;
        }
        if dst.exists() {
            std::fs::remove_file(&dst).with_context(|| format!("replacing {}", dst.display()))?;
        }
        if std::fs::hard_link(&src, &dst).is_err() {
            std::fs::copy(&src, &dst)
                .with_context(|| format!("copying {} to {}", src.display(), dst.display()))?;
        }
    }
    Ok(())
}

/// `results.csv`, the plots (drawn `jobs` at a time) and `report.md` of `results` into `out`:
/// the number of cases that succeeded.
fn write_report(
    exp: &ExperimentFile,
    file: &Path,
    out: &Path,
    results: &[CaseResult],
    started: Instant,
    jobs: usize,
) -> Result<usize> {
    let csv_path = out.join("results.csv");
    std::fs::write(&csv_path, results_csv(exp, results)?)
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
        for (what, res) in figures::scenario_plots(&plot_dir, &s.name, &traces, jobs) {
            match res {
                Ok(paths) => {
                    let names: Vec<String> = paths
                        .iter()
                        .map(|p| {
                            let rel = p.strip_prefix(out).unwrap_or(p);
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
    let report = report_md(exp, file, results, &plot_lines, wall_s);
    let report_path = out.join("report.md");
    std::fs::write(&report_path, &report)
        .with_context(|| format!("writing {}", report_path.display()))?;
    Ok(results.iter().filter(|r| r.ok).count())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::Shard;
    use super::config::{MonteCarlo, slug};
    use super::report::fmt_num;
    use super::runner::draw_phases;
    use super::statistics::{pairwise_agreement, ranking};

    #[test]
    fn shards_split_the_cases_round_robin_and_cover_each_once() {
        assert_eq!(Shard::parse("2/3"), Ok(Shard { index: 2, count: 3 }));
        for bad in ["0/3", "4/3", "1", "a/b", "1/0", ""] {
            assert!(Shard::parse(bad).is_err(), "{bad}");
        }
        let shards: Vec<Shard> = (1..=3).map(|k| Shard { index: k, count: 3 }).collect();
        for i in 0..10 {
            assert_eq!(shards.iter().filter(|s| s.owns(i)).count(), 1, "case {i}");
        }
        assert!(shards[0].owns(0) && shards[1].owns(4) && shards[2].owns(8));
    }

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

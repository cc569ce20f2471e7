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
//! [`config`] is the experiment file and its validation, [`runner`] writes and runs the cases
//! and reads their summaries, [`statistics`] aggregates over Monte Carlo runs and ranks the
//! pairs, [`report`] writes `results.csv` and `report.md`.

mod config;
mod report;
mod runner;
mod statistics;

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};

use crate::plots;
pub use config::load;
use report::{report_md, results_csv};

/// Options of `rig experiment`.
#[derive(Debug, Clone)]
pub struct ExperimentOptions {
    /// The experiment file.
    pub file: PathBuf,
    /// Report directory; default `runs/<name>-<unix time>`.
    pub out: Option<PathBuf>,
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

    let (cases, files) = runner::write_cases(&exp, &bases, &out)?;
    let (results, interrupted) = runner::run_cases(&cases, &files)?;

    let csv_path = out.join("results.csv");
    std::fs::write(&csv_path, results_csv(&exp, &results)?)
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
    use super::config::{MonteCarlo, slug};
    use super::report::fmt_num;
    use super::runner::draw_phases;
    use super::statistics::{pairwise_agreement, ranking};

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

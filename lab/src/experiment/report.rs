//! What an experiment writes: `results.csv` (one row per case, through the csv crate) and
//! `report.md` (our numbers beside the paper's tables, orderings, effects and compute times).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};

use super::config::{Compare, ExperimentFile, Metric, PROCESSES, PaperTable, TableRows};
use super::runner::CaseResult;
use super::statistics::{
    Stat, metric_stat, ordering_text, pairwise_agreement, ranking, rel, runs_of, stat,
};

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

pub(super) fn fmt_stat(s: Stat, runs: usize) -> String {
    if s.n == 0 {
        "failed".to_owned()
    } else if runs > 1 {
        format!("{} ± {}", fmt_num(s.mean), fmt_num(s.std))
    } else {
        fmt_num(s.mean)
    }
}

/// What scenario `si` flies and from where, read from the scenario file of its first case: the
/// reference's kind, where it and the vehicle are at t = 0, and how far apart.
fn reference_and_start(results: &[CaseResult], si: usize) -> Option<String> {
    let case = results.iter().find(|r| r.case.scenario == si)?;
    let (s, _, _) =
        supervisor::run::load_scenario(Some(&case.case.dir.join("scenario.toml")), &[]).ok()?;
    let kind = serde_json::to_value(&s.reference)
        .ok()?
        .get("kind")?
        .as_str()?
        .to_owned();
    let r = s.reference.at(0.0).position_m;
    let v = s.initial.position_m;
    let d = (0..3).map(|i| (r[i] - v[i]).powi(2)).sum::<f64>().sqrt();
    let p = |x: [f64; 3]| format!("({}, {}, {})", fmt_num(x[0]), fmt_num(x[1]), fmt_num(x[2]));
    Some(format!(
        "Reference `{kind}`; at t = 0 it is at {} m and the vehicle at {} m, {} m apart.",
        p(r),
        p(v),
        fmt_num(d)
    ))
}

pub(super) struct ReportCtx<'a> {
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
        self.paper_intro(out, paper);
        self.paper_table(out, scenario, paper);
        let mut disagreements = self.paper_orderings(out, scenario, paper, &pairs_with);
        self.paper_effects(out, scenario, paper, &mut disagreements);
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

    /// The paper's value `ci` for pair `pi` (NaN where the paper has none).
    fn paper_val(&self, paper: &PaperTable, pi: usize, ci: usize) -> f64 {
        paper
            .values
            .get(&self.exp.pairs[pi].label)
            .and_then(|v| v.get(ci))
            .copied()
            .unwrap_or(f64::NAN)
    }

    /// The section's heading and what is comparable.
    fn paper_intro(&self, out: &mut String, paper: &PaperTable) {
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
    }

    /// Ours beside the paper's, by metric or by pair as the paper's table is laid out, and the
    /// table's note.
    fn paper_table(&self, out: &mut String, scenario: usize, paper: &PaperTable) {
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
                            let _ = write!(
                                out,
                                " {ours} | {} |",
                                fmt_num(self.paper_val(paper, pi, ci))
                            );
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
                            fmt_num(self.paper_val(paper, pi, ci))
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
    }

    /// The controller orderings, ours against the paper's, per quantity; returns what
    /// disagrees (the best pair, and values off by more than 3× where values compare).
    fn paper_orderings(
        &self,
        out: &mut String,
        scenario: usize,
        paper: &PaperTable,
        pairs_with: &[usize],
    ) -> Vec<String> {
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
                .map(|&pi| (pi, self.paper_val(paper, pi, ci)))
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
                for &pi in pairs_with {
                    let o = self.stat(scenario, pi, c.metric).mean;
                    let p = self.paper_val(paper, pi, ci);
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

        disagreements
    }

    /// The effects of single changes (the experiment's `effects`), ours against the paper's;
    /// adds to `disagreements` what is absent, negligible or the other way.
    fn paper_effects(
        &self,
        out: &mut String,
        scenario: usize,
        paper: &PaperTable,
        disagreements: &mut Vec<String>,
    ) {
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
                    let theirs = rel(self.paper_val(paper, b, ci), self.paper_val(paper, w, ci));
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

pub(super) fn fmt_pct(v: f64) -> String {
    if v.is_finite() {
        format!("{v:+.2} %")
    } else {
        "—".to_owned()
    }
}

pub(super) fn ordinal(n: usize) -> String {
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
        let set = match p.overrides() {
            o if o.is_empty() => o,
            o => format!(", with `{o}`"),
        };
        let _ = writeln!(
            out,
            "- pair **{}**: outer `{}`, inner `{}`{set}",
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
         the whole run, which the start's offset from the reference dominates (each scenario \
         below says its own); the after-5 s columns leave that transient out.\n"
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
        if let Some(line) = reference_and_start(results, si) {
            let _ = writeln!(out, "{line}\n");
        }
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

pub(super) fn csv_num(v: f64) -> String {
    if v.is_finite() {
        format!("{v}")
    } else {
        String::new()
    }
}

/// The text of `results.csv`: one row per case.
pub fn results_csv(exp: &ExperimentFile, results: &[CaseResult]) -> Result<String> {
    let mut head: Vec<String> = [
        "case",
        "scenario",
        "params",
        "pair",
        "outer",
        "inner",
        "set",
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
        let p = p.name().replace('-', "_");
        head.push(format!("{p}_compute_p50_us"));
        head.push(format!("{p}_compute_max_us"));
    }
    head.extend(
        ["inner_fallbacks", "outer_fallbacks", "wall_s", "failure"]
            .iter()
            .map(|s| (*s).to_owned()),
    );
    let mut out = csv::Writer::from_writer(Vec::new());
    out.write_record(&head)?;
    let seed = exp
        .monte_carlo
        .as_ref()
        .map_or(String::new(), |m| m.seed.to_string());
    for r in results {
        let pair = &exp.pairs[r.case.pair];
        let mut row: Vec<String> = vec![
            r.case.name.clone(),
            exp.scenarios[r.case.scenario].name.clone(),
            exp.scenario_params
                .get(r.case.scenario)
                .cloned()
                .unwrap_or_default(),
            pair.label.clone(),
            pair.outer.clone(),
            pair.inner.clone(),
            pair.overrides(),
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
        row.push(
            r.failure
                .as_deref()
                .unwrap_or("")
                .lines()
                .next()
                .unwrap_or("")
                .to_owned(),
        );
        out.write_record(&row)?;
    }
    String::from_utf8(out.into_inner().map_err(|e| e.into_error())?)
        .context("results.csv is not UTF-8")
}

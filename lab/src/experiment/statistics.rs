//! Aggregation over Monte Carlo runs (mean and sample standard deviation per scenario and
//! pair) and the rankings of pairs compared with the paper's.

use super::config::{ExperimentFile, Metric};
use super::runner::CaseResult;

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

pub(super) fn stat(xs: &[f64]) -> Stat {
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
pub(super) fn runs_of(results: &[CaseResult], scenario: usize, pair: usize) -> Vec<&CaseResult> {
    results
        .iter()
        .filter(|r| r.case.scenario == scenario && r.case.pair == pair && r.ok)
        .collect()
}

pub(super) fn metric_stat(results: &[CaseResult], scenario: usize, pair: usize, m: Metric) -> Stat {
    let xs: Vec<f64> = runs_of(results, scenario, pair)
        .iter()
        .map(|r| r.get(m))
        .collect();
    stat(&xs)
}

/// Pairs sorted by a value, ascending (lower is better for every metric here except that a
/// signed mean is sorted by magnitude). Returns (pair index, value).
pub(super) fn ranking(items: &[(usize, f64)]) -> Vec<(usize, f64)> {
    let mut v: Vec<(usize, f64)> = items.to_vec();
    v.sort_by(|a, b| a.1.abs().total_cmp(&b.1.abs()));
    v
}

pub(super) fn ordering_text(exp: &ExperimentFile, ranked: &[(usize, f64)]) -> String {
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
pub(super) fn pairwise_agreement(ours: &[(usize, f64)], paper: &[(usize, f64)]) -> (usize, usize) {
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

/// Relative change from `base` to `with` in magnitude \[%\]; NaN for a zero base.
pub(super) fn rel(base: f64, with: f64) -> f64 {
    if base.abs() > 0.0 {
        100.0 * (with.abs() - base.abs()) / base.abs()
    } else {
        f64::NAN
    }
}

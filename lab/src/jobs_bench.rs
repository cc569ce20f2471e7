//! `rig bench jobs`: an experiment at `--jobs 1` against `--jobs N`, one after the other (1
//! first in odd rounds, N first in even ones), round by round: the two walls and their ratio,
//! the cores each kept busy, and whether every case flew the same in both (its
//! `trajectory.csv` byte for byte). A difference fails the bench; the speed is reported, never
//! judged (the machine's noise is larger than a round).
//!
//! Each side is the whole of `rig experiment` (the cases, then the report) run in this process
//! through [`experiment::experiment`]. Its wall is timed around that call; its CPU is this
//! process's and its waited-for children's (`getrusage`): the recorder of each case runs on a
//! thread of this process, the stages in its children.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use serde_json::{Value, json};

use crate::experiment::{self, ExperimentOptions};
use crate::lockstep_bench::median;

/// The target for `--jobs 2` against `--jobs 1` on a two-core machine.
pub const TARGET_TWO_JOBS_ON_TWO_CORES: f64 = 1.6;

/// Options of `rig bench jobs`.
#[derive(Debug, Clone)]
pub struct Options {
    /// The experiment file.
    pub file: PathBuf,
    /// The jobs compared with one (at least 2).
    pub jobs: usize,
    /// Rounds (each: `--jobs 1`, then `--jobs N`).
    pub rounds: usize,
    /// Where the experiments' directories are kept (default: a folder in the system's
    /// temporary directory, each round's removed once compared).
    pub out: Option<PathBuf>,
}

/// CPU seconds of this process and of its children waited for, so far.
fn cpu_s() -> f64 {
    let used = |who: libc::c_int| {
        // SAFETY: an all-zero `rusage` is a valid value of the plain C struct.
        let mut u: libc::rusage = unsafe { std::mem::zeroed() };
        // SAFETY: `u` is valid and writable; RUSAGE_SELF and RUSAGE_CHILDREN always exist.
        unsafe { libc::getrusage(who, &mut u) };
        let s = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
        s(u.ru_utime) + s(u.ru_stime)
    };
    used(libc::RUSAGE_SELF) + used(libc::RUSAGE_CHILDREN)
}

/// One side of a round.
#[derive(Debug, Clone, Copy)]
struct Side {
    wall_s: f64,
    cpu_s: f64,
    /// Every case succeeded.
    ok: bool,
}

impl Side {
    fn json(&self) -> Value {
        json!({
            "wall_s": self.wall_s,
            "cpu_s": self.cpu_s,
            "cores_busy": self.cpu_s / self.wall_s,
            "every_case_ok": self.ok,
        })
    }
}

fn run(file: &Path, jobs: usize, out: &Path) -> Result<Side> {
    let (cpu0, t0) = (cpu_s(), Instant::now());
    let ok = experiment::experiment(&ExperimentOptions {
        file: file.to_owned(),
        out: Some(out.to_owned()),
        jobs: Some(jobs),
        shard: None,
    })
    .with_context(|| format!("{} at --jobs {jobs}", file.display()))?;
    Ok(Side {
        wall_s: t0.elapsed().as_secs_f64(),
        cpu_s: cpu_s() - cpu0,
        ok,
    })
}

/// The cases of `a` whose `trajectory.csv` is not in `b` byte for byte, and how many `a` has.
fn differing_cases(a: &Path, b: &Path) -> Result<(Vec<String>, usize)> {
    let cases = a.join("cases");
    let mut names: Vec<String> = std::fs::read_dir(&cases)
        .with_context(|| format!("reading {}", cases.display()))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    if names.is_empty() {
        bail!("{} holds no case", cases.display());
    }
    let n = names.len();
    let differ = names
        .into_iter()
        .filter(|name| {
            let f = Path::new("cases").join(name).join("trajectory.csv");
            match (std::fs::read(a.join(&f)), std::fs::read(b.join(&f))) {
                (Ok(x), Ok(y)) => x != y,
                _ => true,
            }
        })
        .collect();
    Ok((differ, n))
}

/// Runs the rounds; prints a line per round and the median, and returns the table as JSON and
/// whether every case flew the same at both job counts in every round.
pub fn jobs(opts: &Options) -> Result<(Value, bool)> {
    if opts.jobs < 2 {
        bail!("--jobs {} compares nothing: give 2 or more", opts.jobs);
    }
    if opts.rounds == 0 {
        bail!("--rounds must be at least 1");
    }
    let keep = opts.out.is_some();
    let out = opts.out.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("quadrig-bench-jobs-{}", std::process::id()))
    });
    let cores = std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get);
    let n = opts.jobs;
    let mut rounds = Vec::new();
    let mut ratios = Vec::new();
    let mut identical = true;
    let mut lines = Vec::new();
    for r in 1..=opts.rounds {
        let dirs = [1, n].map(|j| out.join(format!("round{r}-jobs{j}")));
        // the order turns each round (1 then N, N then 1, …): a machine whose speed drifts
        // over the rounds favours neither
        let (one, many) = if r % 2 == 1 {
            let one = run(&opts.file, 1, &dirs[0])?;
            (one, run(&opts.file, n, &dirs[1])?)
        } else {
            let many = run(&opts.file, n, &dirs[1])?;
            (run(&opts.file, 1, &dirs[0])?, many)
        };
        let (differ, cases) = differing_cases(&dirs[0], &dirs[1])?;
        identical &= differ.is_empty() && one.ok && many.ok;
        let ratio = one.wall_s / many.wall_s;
        ratios.push(ratio);
        // ratio = (cores busy at N / at 1) / (work at N / at 1): what the cores gave, less what
        // the same cases cost more when they share the machine
        let work = many.cpu_s / one.cpu_s;
        lines.push(format!(
            "round {r}: --jobs 1 {:.2} s ({:.2} cores busy), --jobs {n} {:.2} s ({:.2}, the work \
             {work:.2}x): {ratio:.2}x; {}",
            one.wall_s,
            one.cpu_s / one.wall_s,
            many.wall_s,
            many.cpu_s / many.wall_s,
            if differ.is_empty() {
                format!("{cases} cases identical")
            } else {
                format!(
                    "{} of {cases} cases DIFFER: {}",
                    differ.len(),
                    differ.join(", ")
                )
            }
        ));
        rounds.push(json!({
            "jobs_1": one.json(),
            "jobs_n": many.json(),
            "ratio": ratio,
            "work_ratio": work,
            "cases": cases,
            "cases_differing": differ,
        }));
        if !keep {
            for d in &dirs {
                // scratch of the bench's own: a folder that cannot be removed only takes room
                let _ = std::fs::remove_dir_all(d);
            }
        }
    }
    if !keep {
        // empty now: only ever the bench's own folder (`remove_dir` removes no content)
        let _ = std::fs::remove_dir(&out);
    }
    let m = median(&ratios);
    let target = (n == 2 && cores == 2).then_some(TARGET_TWO_JOBS_ON_TWO_CORES);
    println!(
        "rig bench jobs: {} at --jobs 1 against --jobs {n}, {} round(s), {cores} cores",
        opts.file.display(),
        opts.rounds
    );
    for l in &lines {
        println!("  {l}");
    }
    println!(
        "  median {m:.2}x{}; the experiments in {}{}",
        target.map_or(String::new(), |t| format!(
            " (the target on two cores: at least {t}x)"
        )),
        out.display(),
        if keep { "" } else { " (removed)" }
    );
    Ok((
        json!({
            "experiment": opts.file,
            "jobs": n,
            "cores": cores,
            "rounds": rounds,
            "median_ratio": m,
            "target_ratio": target,
            "identical": identical,
        }),
        identical,
    ))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::differing_cases;

    #[test]
    fn a_case_differs_by_a_byte_or_a_missing_trajectory() {
        let root = std::env::temp_dir().join(format!("quadrig-jobs-bench-{}", std::process::id()));
        let write = |side: &str, case: &str, text: &str| {
            let d = root.join(side).join("cases").join(case);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join("trajectory.csv"), text).unwrap();
        };
        write("a", "same", "t_s,x_m\n0,1\n");
        write("b", "same", "t_s,x_m\n0,1\n");
        write("a", "other", "t_s,x_m\n0,1\n");
        write("b", "other", "t_s,x_m\n0,2\n");
        write("a", "missing", "t_s,x_m\n0,1\n");
        let (differ, n) = differing_cases(&root.join("a"), &root.join("b")).unwrap();
        assert_eq!(n, 3);
        assert_eq!(differ, ["missing", "other"]);
        let (differ, _) = differing_cases(&root.join("a"), &root.join("a")).unwrap();
        assert!(differ.is_empty());
        std::fs::create_dir_all(root.join("empty").join("cases")).unwrap();
        assert!(differing_cases(&root.join("empty"), &root.join("a")).is_err());
        std::fs::remove_dir_all(&root).unwrap();
    }
}

//! End to end, `rig experiment`: a short matrix (two pairs, one seeded Monte Carlo run, 3 s of
//! the wind helix) through the real processes writes every report table row, every figure as
//! PNG and SVG, and a `results.csv` that parses with one row per case; the same seed gives the
//! same numbers, whether the cases run one at a time, two at once, or as two shards merged;
//! a bad experiment key is named in the error; an experiment whose disk would fill stops before
//! the case there is no room for, with the report of the cases it ran; `rig bench jobs` times
//! the matrix at one job and two and finds every case the same.
#![allow(clippy::unwrap_used, clippy::panic)] // test code: a failed unwrap is a failed test

use std::path::{Path, PathBuf};
use std::time::Duration;

use e2e::{repo_root, scratch};

const WATCHDOG: Duration = Duration::from_secs(300);

const PAIRS: [&str; 2] = ["PD", "PSMC–LQR"];

fn experiment_text(outer0: &str) -> String {
    let base = repo_root().join("configs").join("helix-wind.toml");
    format!(
        r#"name = "e2e-short"
description = "two pairs, one seeded run, 3 s"
duration_s = 3.0
params = ["paper", "tuned"]

[[scenarios]]
name = "wind"
base = {base:?}

[monte_carlo]
runs = 1
rng = "pcg64"
seed = 7
draw = "wind-phases"

[[pairs]]
label = "PD"
outer = "{outer0}"
inner = "pd"

[[pairs]]
label = "PSMC–LQR"
outer = "psmc"
inner = "lqr"
set = {{ "inner.lqr.scheduling" = "speed", "inner.lqr.relaxation" = "paper" }}

[paper]
table = "Table 4 (wind)"
rows = "metrics"
compare = "values"
columns = [
  {{ label = "X-Mean Error", metric = "mae_x" }},
  {{ label = "RMSE", metric = "rmse" }},
]

[paper.values]
"PD" = [0.6103, 1.0]
"PSMC–LQR" = [0.3370, 0.5]

[[effects]]
name = "PSMC–LQR instead of PD"
base = "PD"
with = "PSMC–LQR"
"#,
        base = base.display().to_string()
    )
}

/// A minimal RFC 4180 reader: rows of fields, quotes honoured.
fn parse_csv(text: &str) -> Vec<Vec<String>> {
    let mut rows = Vec::new();
    let mut row = Vec::new();
    let mut field = String::new();
    let mut quoted = false;
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        match (quoted, c) {
            (true, '"') if chars.peek() == Some(&'"') => {
                field.push('"');
                chars.next();
            }
            (true, '"') => quoted = false,
            (true, c) => field.push(c),
            (false, '"') => quoted = true,
            (false, ',') => row.push(std::mem::take(&mut field)),
            (false, '\n') => {
                row.push(std::mem::take(&mut field));
                rows.push(std::mem::take(&mut row));
            }
            (false, c) => field.push(c),
        }
    }
    assert!(
        field.is_empty() && row.is_empty(),
        "CSV does not end with a newline"
    );
    rows
}

/// Runs `rig experiment <dir>/<file>.toml --out <dir>/<out> <extra…>` and asserts it
/// succeeded.
fn run_experiment(dir: &Path, file: &str, out: &str, extra: &[&str]) -> PathBuf {
    let path = dir.join(format!("{file}.toml"));
    std::fs::write(&path, experiment_text("pd")).unwrap();
    let out = dir.join(out);
    let mut args = vec![
        "experiment",
        path.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let r = e2e::rig(&args, WATCHDOG);
    assert!(
        r.output.status.success(),
        "rig {args:?} failed:\n{}",
        r.stderr()
    );
    out
}

/// `report.md` without what depends on the machine's speed: the wall time and the compute
/// tables.
fn report_without_timing(dir: &Path) -> Vec<String> {
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    let mut compute = false;
    report
        .lines()
        .filter(|line| {
            if line.starts_with('#') {
                compute = *line == "### Compute time";
            }
            !compute && !line.contains(" s wall")
        })
        .map(str::to_owned)
        .collect()
}

/// The reports of `a` and `b` agree but for timing; else the first line that differs.
fn same_reports(a: &Path, b: &Path) {
    let (x, y) = (report_without_timing(a), report_without_timing(b));
    assert!(x.len() > 20, "report of {} too short", a.display());
    if let Some((l, r)) = x.iter().zip(&y).find(|(l, r)| l != r) {
        panic!("reports differ:\n{l}\n{r}");
    }
    assert_eq!(x.len(), y.len(), "reports differ in length");
}

/// Every file of every case directory and of `plots/` of `a` is in `b`, byte for byte.
fn same_cases_and_plots(a: &Path, b: &Path) {
    let mut n = 0;
    for sub in ["cases", "plots"] {
        for entry in std::fs::read_dir(a.join(sub)).unwrap() {
            let entry = entry.unwrap();
            let files: Vec<PathBuf> = if entry.file_type().unwrap().is_dir() {
                ["trajectory.csv", "summary.json"]
                    .iter()
                    .map(|f| Path::new(&entry.file_name()).join(f))
                    .collect()
            } else {
                vec![PathBuf::from(entry.file_name())]
            };
            for f in files {
                let (x, y) = (a.join(sub).join(&f), b.join(sub).join(&f));
                let bytes = std::fs::read(&x).unwrap();
                if f.ends_with("summary.json") {
                    // the summary holds wall and compute times: its tracking block must agree
                    let (sx, sy) = (
                        e2e::summary(x.parent().unwrap()),
                        e2e::summary(y.parent().unwrap()),
                    );
                    assert_eq!(sx["tracking"], sy["tracking"], "{}", y.display());
                } else {
                    assert!(
                        bytes == std::fs::read(&y).unwrap(),
                        "{} differs",
                        y.display()
                    );
                }
                n += 1;
            }
        }
    }
    assert!(n > 10, "compared only {n} files");
}

/// The metric columns (everything from `mean_x_m` to `max_err_after_5s_m`) of every row.
fn metric_columns(rows: &[Vec<String>]) -> Vec<Vec<String>> {
    let header = &rows[0];
    let from = header.iter().position(|h| h == "mean_x_m").unwrap();
    let to = header
        .iter()
        .position(|h| h == "max_err_after_5s_m")
        .unwrap();
    rows[1..].iter().map(|r| r[from..=to].to_vec()).collect()
}

#[test]
fn short_experiment_writes_tables_plots_and_a_reproducible_csv() {
    let dir = scratch("experiment");
    // GIVEN a two-pair, one-run, 3 s experiment on the wind helix
    // WHEN it runs twice with the same seed, one case at a time and two at once
    let first = run_experiment(&dir, "exp", "first", &["--jobs", "1"]);
    let second = run_experiment(&dir, "exp", "second", &["--jobs", "2"]);

    // THEN results.csv parses: a header and one row per case, every row as wide as the header
    let text = std::fs::read_to_string(first.join("results.csv")).unwrap();
    let rows = parse_csv(&text);
    // (both parameter sets of each pair)
    assert_eq!(rows.len(), 1 + 2 * PAIRS.len(), "{text}");
    let header = &rows[0];
    for r in &rows[1..] {
        assert_eq!(r.len(), header.len());
    }
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let pairs: Vec<&str> = rows[1..].iter().map(|r| r[col("pair")].as_str()).collect();
    assert_eq!(pairs, [PAIRS, PAIRS].concat());
    let sets: Vec<&str> = rows[1..]
        .iter()
        .map(|r| r[col("params")].as_str())
        .collect();
    assert_eq!(sets, ["paper", "paper", "tuned", "tuned"]);
    for r in &rows[1..] {
        assert_eq!(r[col("ok")], "true");
        assert_eq!(r[col("rng_seed")], "7");
        // the whole-run metrics are numbers; the after-5 s ones are empty for a 3 s run
        for name in [
            "mean_x_m",
            "mae_x_m",
            "mae_y_m",
            "mae_z_m",
            "var_x_m2",
            "rmse_m",
            "max_err_m",
            "effort_rad_s",
            "wind_phase_x_rad",
            "outer_loop_compute_p50_us",
            "inner_loop_compute_max_us",
        ] {
            let v: f64 = r[col(name)]
                .parse()
                .unwrap_or_else(|_| panic!("{name} = {:?} is not a number", r[col(name)]));
            assert!(v.is_finite(), "{name} = {v}");
        }
        let phase: f64 = r[col("wind_phase_y_rad")].parse().unwrap();
        assert!((0.0..std::f64::consts::TAU).contains(&phase));
        assert_eq!(r[col("rmse_after_5s_m")], "");
        // the case's run directory is there
        assert!(
            first
                .join("cases")
                .join(&r[col("case")])
                .join("summary.json")
                .is_file()
        );
    }
    // the two rows saw the same wind (common random numbers)
    assert_eq!(
        rows[1][col("wind_phase_x_rad")],
        rows[2][col("wind_phase_x_rad")]
    );

    // AND the same seed gives the same numbers, and two jobs at once the same trajectories
    let again = parse_csv(&std::fs::read_to_string(second.join("results.csv")).unwrap());
    assert_eq!(metric_columns(&rows), metric_columns(&again));
    same_cases_and_plots(&first, &second);
    same_reports(&first, &second);

    // AND report.md has every table row: ours, beside the paper's, orderings, effects
    let report = std::fs::read_to_string(first.join("report.md")).unwrap();
    for pair in PAIRS {
        assert!(
            report.contains(&format!("| {pair} |")),
            "no row for {pair} in:\n{report}"
        );
    }
    for row in [
        "| X-Mean Error (MAE x) |",
        "| RMSE (RMSE) |",
        "| PSMC–LQR instead of PD (PD → PSMC–LQR) | X-Mean Error |",
        "#### Controller ordering",
        "#### Where ours disagree with the paper",
        "the comparison with the paper uses the **MAE**",
        // the scenario's own reference and start, not a fixed text
        "Reference `helix`; at t = 0 it is at (0, 5.000, 0) m and the vehicle at (0, 0, 0) m, \
         5.000 m apart.",
    ] {
        assert!(report.contains(row), "no {row:?} in:\n{report}");
    }
    assert!(!report.contains("**failed**"), "a plot failed:\n{report}");

    // AND every figure exists as a non-empty PNG and SVG
    for fig in [
        "paper-helix3d",
        "tuned-helix3d",
        "tuned-tracking",
        "tuned-errors",
        "tuned-motors",
    ] {
        let png = std::fs::read(first.join("plots").join(format!("wind-{fig}.png"))).unwrap();
        assert!(png.len() > 1000 && png.starts_with(b"\x89PNG"), "{fig}.png");
        let svg =
            std::fs::read_to_string(first.join("plots").join(format!("wind-{fig}.svg"))).unwrap();
        assert!(
            svg.contains("<svg") && svg.contains("<polyline"),
            "{fig}.svg"
        );
    }
    e2e::clean(&dir);
}

#[test]
fn two_shards_merged_are_the_one_machine_run() {
    let dir = scratch("experiment-shards");
    // GIVEN the short experiment run on one machine, and as two shards (as two machines of a
    // job array would, each with its own output directory)
    let whole = run_experiment(&dir, "exp", "whole", &["--jobs", "1"]);
    let one = run_experiment(&dir, "exp", "one", &["--shard", "1/2", "--jobs", "1"]);
    let two = run_experiment(&dir, "exp", "two", &["--shard", "2/2", "--jobs", "1"]);
    // each shard ran only its cases
    let rows = |d: &Path| parse_csv(&std::fs::read_to_string(d.join("results.csv")).unwrap());
    assert_eq!(rows(&one).len(), 3);
    assert_eq!(rows(&two).len(), 3);

    // WHEN a shard is missing, or one is given twice, the merge says which
    let merged = dir.join("merged");
    let (one_s, two_s, merged_s) = (
        one.to_str().unwrap(),
        two.to_str().unwrap(),
        merged.to_str().unwrap(),
    );
    let r = e2e::rig(&["experiment", "merge", one_s, "--out", merged_s], WATCHDOG);
    assert!(!r.output.status.success());
    assert!(
        r.stderr().contains("shard 2/2") && r.stderr().contains("missing"),
        "{}",
        r.stderr()
    );
    let r = e2e::rig(
        &["experiment", "merge", one_s, one_s, "--out", merged_s],
        WATCHDOG,
    );
    assert!(r.stderr().contains("given twice"), "{}", r.stderr());

    // WHEN both are merged (in either order)
    let r = e2e::rig(
        &["experiment", "merge", two_s, one_s, "--out", merged_s],
        WATCHDOG,
    );
    assert!(r.output.status.success(), "merge failed:\n{}", r.stderr());

    // THEN results.csv, report.md, the plots and every case are the one-machine run's
    let (a, b) = (rows(&whole), rows(&merged));
    assert_eq!(a.len(), b.len());
    assert_eq!(metric_columns(&a), metric_columns(&b));
    let col = |name: &str| a[0].iter().position(|h| h == name).unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x[..=col("ok")], y[..=col("ok")]);
    }
    same_cases_and_plots(&whole, &merged);
    same_reports(&whole, &merged);
    e2e::clean(&dir);
}

#[test]
fn a_bad_experiment_key_is_named() {
    let dir = scratch("experiment-bad");
    let file = dir.join("bad.toml");
    std::fs::write(&file, experiment_text("bogus")).unwrap();
    let r = e2e::run_experiment(&file, &dir.join("out"), WATCHDOG);
    assert!(!r.output.status.success());
    let err = r.stderr();
    assert!(
        err.contains("pairs[0].outer") && err.contains("bogus"),
        "{err}"
    );
    assert!(!dir.join("out").join("results.csv").exists());
}

#[test]
fn an_experiment_stops_before_a_case_the_disk_has_no_room_for() {
    let dir = scratch("experiment-disk");
    if !e2e::mount_namespace_permitted() {
        return;
    }
    // GIVEN the four cases of the short matrix (about 4.4 MB each) and a report directory on a
    // 16 MiB tmpfs, seen only by this experiment; what it left there is copied out after
    let file = dir.join("short.toml");
    std::fs::write(&file, experiment_text("pd")).unwrap();
    let (out, copy) = (dir.join("out"), dir.join("copy"));
    std::fs::create_dir_all(&out).unwrap();
    std::fs::create_dir_all(&copy).unwrap();
    let script = format!(
        "mount -t tmpfs -o size=16m tmpfs {out} || exit 99; {rig} experiment {file} --out {out} \
         --jobs 1; s=$?; cp -a {out}/. {copy}/; exit $s",
        out = out.display(),
        rig = e2e::binary("rig").display(),
        file = file.display(),
        copy = copy.display(),
    );
    let r = e2e::in_mount_namespace(&script, WATCHDOG, "an experiment on a full disk");
    let err = String::from_utf8_lossy(&r.stderr);
    // THEN it says before the disk is short that the cases will not fit, stops before the
    // case there is no room for, and fails; every case it ran succeeded, none ran out of
    // space, and the report of those cases was written
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(err.contains("cases left need about"), "{err}");
    assert!(
        err.contains("experiment stopped: the disk holding"),
        "{err}"
    );
    assert!(!err.contains("No space left on device"), "{err}");
    let rows = parse_csv(&std::fs::read_to_string(copy.join("results.csv")).unwrap());
    let ok = rows[0].iter().position(|c| c == "ok").unwrap();
    let ran = &rows[1..];
    assert!(!ran.is_empty() && ran.len() < 4, "{} cases ran", ran.len());
    assert!(ran.iter().all(|r| r[ok] == "true"), "{rows:?}");
    assert!(copy.join("report.md").exists());
    e2e::clean(&dir);
}

#[test]
fn the_jobs_bench_times_one_job_against_two_and_finds_every_case_the_same() {
    let dir = scratch("bench-jobs");
    // GIVEN the short matrix (four cases)
    let file = dir.join("exp.toml");
    std::fs::write(&file, experiment_text("pd")).unwrap();
    let (out, json) = (dir.join("bench"), dir.join("bench-jobs.json"));
    // WHEN `rig bench jobs` runs one round, its experiments kept
    let args = [
        "bench",
        "jobs",
        file.to_str().unwrap(),
        "--rounds",
        "1",
        "--out",
        out.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ];
    let r = e2e::rig(&args, WATCHDOG);
    assert!(
        r.output.status.success(),
        "rig {args:?} failed:\n{}",
        r.stderr()
    );
    // THEN the table has the round: both walls and CPU times, every case compared and the same
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(t["identical"], true, "{t:#}");
    assert_eq!(t["jobs"], 2);
    let round = &t["rounds"][0];
    assert_eq!(round["cases"], 2 * PAIRS.len() as u64, "{t:#}");
    assert_eq!(round["cases_differing"].as_array().unwrap().len(), 0);
    for side in ["jobs_1", "jobs_n"] {
        for key in ["wall_s", "cpu_s", "cores_busy"] {
            let v = round[side][key].as_f64().unwrap();
            assert!(v.is_finite() && v > 0.0, "{side}.{key} = {v}");
        }
        assert_eq!(round[side]["every_case_ok"], true);
    }
    let ratio = round["ratio"].as_f64().unwrap();
    let walls =
        round["jobs_1"]["wall_s"].as_f64().unwrap() / round["jobs_n"]["wall_s"].as_f64().unwrap();
    assert!((ratio - walls).abs() < 1e-12, "{ratio} against {walls}");
    assert_eq!(t["median_ratio"].as_f64().unwrap(), ratio);
    // AND the two experiments it compared are kept where it was told
    for d in ["round1-jobs1", "round1-jobs2"] {
        assert!(out.join(d).join("results.csv").is_file(), "{d}");
    }
}

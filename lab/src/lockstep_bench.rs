//! `rig bench lockstep`: the rig's lockstep run through its processes against the same
//! scenario stepped in one process through the same libraries (plant, inner loop, outer loop,
//! recorder) with no IPC, for the PSMC–LQR and PD–PD pairs: are the trajectories the same, and
//! what does the transport cost (wall of the rig over wall in one process)?
//!
//! The in-process run ([`in_process`]) builds the very stage types the process mains build, from
//! the scenario text the processes read, and steps them with [`rig::inproc::lockstep`]: the
//! executor's own per-cycle code in the order its lockstep waits impose. Its states and setpoints
//! go to the supervisor's [`Recorder`], so `trajectory.csv` (and the rows of `run.mcap`) are
//! written by the same code as a rig run's. The two files are compared byte for byte; every column is compared (a lockstep
//! `trajectory.csv` carries no wall-clock value), and a difference is reported by row and column.
//!
//! The walls: the rig's is the run's `wall_s` as the supervisor measures it (from spawning the
//! processes until every one has finished: start-up, scenario parsing and controller set-up in
//! each process, the START handshake and the run), and its start-up part `startup_s` is
//! reported beside it; the in-process wall runs from parsing the scenario text to the last row
//! of `trajectory.csv` written (set-up and the run). The in-process run is pinned to the rig's
//! lockstep core (`[lockstep] core`), as the processes are; the rig's recorder runs on its own
//! core (`[lockstep] supervisor_core`), the in-process recorder on the same thread (its share
//! of the in-process wall is reported as `in_process_recorder_s`, and the in-process plant's
//! compute includes it). Per round the JSON also has each process's total compute in both runs
//! (from the compute histograms), which with the walls says how much of the rig's time is
//! transport and scheduling.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use serde_json::{Value, json};

use inner_loop::config::InnerConfig;
use inner_loop::stage::InnerStage;
use outer_loop::OuterConfig;
use outer_loop::stage::OuterStage;
use plant::stage::PlantStage;
use rig::config::{Mode, Scenario};
use rig::exec::now_ns;
use rig::inproc::{LockstepStats, Published, Schedules};
use rig::msg::ProcessKind;

use supervisor::flight_record::{FlightRecord, Setup};
use supervisor::recorder::Recorder;
use supervisor::summary::Summary;

/// The pairs flown: name, outer controller, inner controller, and the target for the
/// ratio wall(rig) / wall(in-process).
pub const PAIRS: [(&str, &str, &str, f64); 2] =
    [("psmc-lqr", "psmc", "lqr", 1.3), ("pd-pd", "pd", "pd", 3.0)];

/// Options of `rig bench lockstep`.
#[derive(Debug, Clone)]
pub struct Options {
    /// Scenario file (default: the embedded calm helix).
    pub scenario: Option<PathBuf>,
    /// Rounds per pair.
    pub rounds: usize,
    /// Simulated seconds (default: the scenario's `run.duration_s`).
    pub seconds: Option<f64>,
    /// Where the runs go (default: a folder in the system's temporary directory).
    pub out: Option<PathBuf>,
}

/// What an in-process run did.
#[derive(Debug)]
pub struct InProcessRun {
    /// From parsing the scenario text to the last trajectory row written \[s\].
    pub wall_s: f64,
    /// Of it, in the recorder (the rig's runs on a core of its own) \[s\].
    pub recorder_s: f64,
    /// Each stage's cycle statistics.
    pub stats: LockstepStats,
}

/// Runs the scenario `text` (resolved, as the processes read it; `origin` names it in errors)
/// in lockstep in this process and writes `out_dir/trajectory.csv`.
pub fn in_process(text: &str, origin: &Path, out_dir: &Path) -> Result<InProcessRun> {
    let t0 = Instant::now();
    let full = supervisor::run::scenario_from_text(text, origin)?;
    if full.bridge.is_some() {
        bail!(
            "{}: [bridge]: the in-process lockstep run flies the plant, inner and outer loops only",
            origin.display()
        );
    }
    if rig::config::EstimatorSection::runs(full.estimator.as_ref()) {
        bail!(
            "{}: [estimator]: the in-process lockstep run flies the plant, inner and outer loops \
             only (its loops would fly on the truth)",
            origin.display()
        );
    }
    // Typed as each process main types it.
    let inner_s: Scenario<toml::Value, InnerConfig> = rig::config::parse(text, origin)?;
    let outer_s: Scenario<OuterConfig, toml::Value> = rig::config::parse(text, origin)?;
    rig::process::place("in-process run", ProcessKind::Plant, &full, Mode::Lockstep)?;
    let mut plant = PlantStage::new(&full).context("building the plant")?;
    let mut inner = InnerStage::new(&inner_s).context("building the inner loop")?;
    let mut outer = OuterStage::new(&outer_s).context("building the outer controller")?;
    std::fs::create_dir_all(out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let mut rec = Recorder::create(
        &out_dir.join("trajectory.csv"),
        full.reference.clone(),
        full.sensing.is_some(),
    )?;
    let (csv_every, mcap_every) = Recorder::decimation_of(&full);
    rec.decimate(csv_every, mcap_every);
    // The rows go to `run.mcap` as in a rig run (its cycle records do not: nothing traces the
    // in-process cycles), so that both runs record the same.
    let mcap = out_dir.join("run.mcap");
    let setup = Setup::of(&full, text, &mcap, Mode::Lockstep, None);
    rec.flight = Some(FlightRecord::create(&setup)?);
    let mut recorder_ns = 0;
    let stats = rig::inproc::lockstep(
        &mut plant,
        &mut outer,
        &mut inner,
        Schedules::lockstep(&full),
        full.plant_steps(),
        |msg| {
            let t = now_ns();
            let r = match msg {
                Published::State(st) => rec.on_state(*st),
                Published::Setpoint(sp) => {
                    rec.on_setpoint(*sp);
                    Ok(())
                }
                Published::Command(_) => Ok(()),
            };
            recorder_ns += now_ns().saturating_sub(t);
            r
        },
    )?;
    let t = now_ns();
    rec.finish()?;
    if let Some(f) = &mut rec.flight {
        f.close()?;
    }
    recorder_ns += now_ns().saturating_sub(t);
    Ok(InProcessRun {
        wall_s: t0.elapsed().as_secs_f64(),
        recorder_s: recorder_ns as f64 * 1e-9,
        stats,
    })
}

/// How two `trajectory.csv` files compare.
#[derive(Debug, Clone, PartialEq)]
pub struct Comparison {
    /// Byte for byte the same.
    pub identical: bool,
    /// Data rows of each file.
    pub rows: (usize, usize),
    /// Data rows that differ (rows present in one file only count).
    pub differing_rows: usize,
    /// The first differing data row (0-based) and the columns that differ in it.
    pub first: Option<(usize, Vec<String>)>,
}

impl Comparison {
    /// One line for the table and the JSON.
    pub fn describe(&self) -> String {
        if self.identical {
            return "byte-identical".into();
        }
        let first = match &self.first {
            Some((row, cols)) => format!("; first at data row {row}, columns {}", cols.join(" ")),
            None => String::new(),
        };
        format!(
            "{} of {} / {} data rows differ{first}",
            self.differing_rows, self.rows.0, self.rows.1
        )
    }
}

/// Compares two `trajectory.csv` texts byte for byte and, if they differ, row by row and
/// column by column (the header names the columns).
pub fn compare(a: &str, b: &str) -> Comparison {
    let (la, lb): (Vec<&str>, Vec<&str>) = (a.lines().collect(), b.lines().collect());
    let header: Vec<&str> = la.first().map_or_else(Vec::new, |h| h.split(',').collect());
    let rows = (la.len().saturating_sub(1), lb.len().saturating_sub(1));
    let mut c = Comparison {
        identical: a == b,
        rows,
        differing_rows: 0,
        first: None,
    };
    if c.identical {
        return c;
    }
    for i in 1..la.len().max(lb.len()) {
        let (ra, rb) = (la.get(i).copied(), lb.get(i).copied());
        if ra == rb {
            continue;
        }
        c.differing_rows += 1;
        if c.first.is_none() {
            let (fa, fb): (Vec<&str>, Vec<&str>) = (
                ra.map_or_else(Vec::new, |r| r.split(',').collect()),
                rb.map_or_else(Vec::new, |r| r.split(',').collect()),
            );
            let cols = (0..fa.len().max(fb.len()))
                .filter(|&j| fa.get(j) != fb.get(j))
                .map(|j| {
                    header
                        .get(j)
                        .map_or_else(|| format!("#{j}"), |h| h.to_string())
                })
                .collect();
            c.first = Some((i - 1, cols));
        }
    }
    if c.differing_rows == 0 {
        // Same rows, different bytes: line endings or a trailing newline.
        c.first = Some((rows.0, vec!["(line endings)".into()]));
    }
    c
}

/// Total compute \[s\] of a histogram's `(value_ns, count)` buckets.
fn total_s(buckets: &[(u64, u64)]) -> f64 {
    buckets
        .iter()
        .map(|&(v, n)| v as f64 * n as f64)
        .sum::<f64>()
        * 1e-9
}

/// Total compute \[s\] per process of a rig run, from its `histograms.json`.
fn rig_compute_s(run_dir: &Path) -> Result<Value> {
    let path = run_dir.join("histograms.json");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let h: Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let mut out = serde_json::Map::new();
    for kind in ["plant", "inner-loop", "outer-loop"] {
        let buckets: Vec<(u64, u64)> = h
            .pointer(&format!("/{kind}/compute"))
            .and_then(Value::as_array)
            .map(|a| {
                a.iter()
                    .filter_map(|b| Some((b.get(0)?.as_u64()?, b.get(1)?.as_u64()?)))
                    .collect()
            })
            .unwrap_or_default();
        out.insert(kind.into(), json!(total_s(&buckets)));
    }
    Ok(Value::Object(out))
}

/// The median of `v` (NaN if empty).
pub(crate) fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    match s.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => s[n / 2],
        n => 0.5 * (s[n / 2 - 1] + s[n / 2]),
    }
}

/// The scenario of `pair` as a TOML text: the base `doc` with its controllers, lockstep mode
/// and, if given, its duration.
fn pair_text(doc: &toml::Table, outer: &str, inner: &str, seconds: Option<f64>) -> Result<String> {
    let mut doc = doc.clone();
    let mut set = |section: &str, key: &str, v: toml::Value| -> Result<()> {
        let Some(t) = doc.get_mut(section).and_then(toml::Value::as_table_mut) else {
            bail!("the scenario has no [{section}] table");
        };
        t.insert(key.into(), v);
        Ok(())
    };
    set("outer", "controller", outer.into())?;
    set("inner", "controller", inner.into())?;
    set("run", "mode", "lockstep".into())?;
    if let Some(s) = seconds {
        set("run", "duration_s", s.into())?;
    }
    toml::to_string(&doc).context("writing the pair's scenario")
}

/// One short untimed rig run of the first pair, so that no timed round pays for loading the
/// binaries from disk (measured: 1.5 s of start-up in the first run after a build, 0.06 s after).
fn warm_up(doc: &toml::Table, out: &Path) -> Result<()> {
    let (_, outer, inner, _) = PAIRS[0];
    let dir = out.join("warm-up");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let file = dir.join("scenario.toml");
    std::fs::write(&file, pair_text(doc, outer, inner, Some(0.2))?)
        .with_context(|| format!("writing {}", file.display()))?;
    let (run_dir, ok) = supervisor::run::run(&supervisor::run::RunOptions::quiet(
        file,
        Mode::Lockstep,
        dir.join("rig"),
    ))?;
    if !ok {
        bail!("the warm-up lockstep run failed; see {}", run_dir.display());
    }
    Ok(())
}

/// Checks the options: at least one round, and a positive duration if one is given.
fn check_options(opts: &Options) -> Result<()> {
    if opts.rounds == 0 {
        bail!("--rounds 0: allowed is at least one round");
    }
    if let Some(s) = opts.seconds.filter(|s| !(s.is_finite() && *s > 0.0)) {
        bail!("--seconds = {s}: allowed is a positive number of seconds");
    }
    Ok(())
}

/// The base scenario of the benchmark (`opts.scenario` or the embedded one): where it comes
/// from and its table.
fn base_scenario(opts: &Options) -> Result<(PathBuf, toml::Table)> {
    let (_, text, origin) = supervisor::run::load_scenario(opts.scenario.as_deref(), &[])?;
    let doc: toml::Table = text
        .parse()
        .with_context(|| format!("{}: re-reading the scenario", origin.display()))?;
    Ok((origin, doc))
}

/// Prints the header of the per-round table.
fn print_header() {
    println!(
        "{:<9} {:>5} {:>12} {:>12} {:>7} {:>11} {:>10}  trajectory",
        "pair", "round", "rig wall [s]", "in-proc [s]", "ratio", "startup [s]", "wall/compute"
    );
}

/// One pair's scenario, written to its folder.
#[derive(Debug)]
struct PairScenario {
    /// The pair's folder.
    dir: PathBuf,
    /// Its `scenario.toml`.
    file: PathBuf,
    /// The text the rig's processes read from `file`.
    text: String,
}

/// Writes the scenario of the pair flying `outer` and `inner` (for `seconds`, if given) to
/// `out/name/scenario.toml` and reads it back as the rig's processes will.
fn write_pair_scenario(
    doc: &toml::Table,
    out: &Path,
    (name, outer, inner): (&str, &str, &str),
    seconds: Option<f64>,
) -> Result<PairScenario> {
    let dir = out.join(name);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let file = dir.join("scenario.toml");
    std::fs::write(&file, pair_text(doc, outer, inner, seconds)?)
        .with_context(|| format!("writing {}", file.display()))?;
    // The text the rig's processes read (`run::run` resolves the file the same way).
    let (_, text, _) = supervisor::run::load_scenario(Some(&file), &[])?;
    Ok(PairScenario { dir, file, text })
}

/// What one round ran: the rig's lockstep run and the in-process run of the same scenario.
#[derive(Debug)]
struct RoundRun {
    /// The rig run's folder.
    run_dir: PathBuf,
    /// The load average before the round.
    load: Option<f64>,
    /// The wall of the rig run as this process sees it (`run::run` from call to return) \[s\].
    command_s: f64,
    /// The rig run's `summary.json`.
    summary: Summary,
    /// The in-process run.
    ip: InProcessRun,
    /// The two runs' `trajectory.csv` compared.
    cmp: Comparison,
}

/// Runs round `round` of a pair: the rig's lockstep run, then the in-process run, and compares
/// their trajectories.
fn run_round(pair: &PairScenario, round: usize) -> Result<RoundRun> {
    let dir = pair.dir.join(format!("round-{round}"));
    let load = crate::realtime_bench::load_average();
    let t0 = Instant::now();
    let (run_dir, ok) = supervisor::run::run(&supervisor::run::RunOptions::quiet(
        pair.file.clone(),
        Mode::Lockstep,
        dir.join("rig"),
    ))?;
    let command_s = t0.elapsed().as_secs_f64();
    if !ok {
        bail!("the rig's lockstep run failed; see {}", run_dir.display());
    }
    let summary = Summary::read(&run_dir)?;
    let ip = in_process(&pair.text, &pair.file, &dir.join("in-process"))?;
    let read = |p: PathBuf| {
        std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))
    };
    let cmp = compare(
        &read(run_dir.join("trajectory.csv"))?,
        &read(dir.join("in-process").join("trajectory.csv"))?,
    );
    Ok(RoundRun {
        run_dir,
        load,
        command_s,
        summary,
        ip,
        cmp,
    })
}

/// One round's row of the pair's JSON and the numbers the pair's medians are taken of.
#[derive(Debug)]
struct RoundResult {
    /// The round's JSON.
    json: Value,
    /// Whether the trajectories were byte-identical.
    identical: bool,
    /// wall(rig) / wall(in-process).
    ratio: f64,
    /// The rig's wall over its processes' total compute.
    wall_over_compute: f64,
    /// The rig's wall \[s\].
    wall_rig_s: f64,
    /// The in-process wall \[s\].
    wall_in_process_s: f64,
}

/// Adds the rig's compute (from its histograms) to what round `round` of pair `name` ran,
/// prints the round's row of the table and returns its result.
fn round_result(name: &str, round: usize, r: RoundRun) -> Result<RoundResult> {
    let RoundRun {
        run_dir,
        load,
        command_s,
        summary,
        ip,
        cmp,
    } = r;
    let ratio = summary.wall_s / ip.wall_s;
    let rig_compute = rig_compute_s(&run_dir)?;
    // what the rig's wall is against the work its stages do: the rest is transport,
    // waiting and recording
    let compute_total: f64 = rig_compute
        .as_object()
        .map_or(0.0, |m| m.values().filter_map(Value::as_f64).sum());
    let wall_over_compute = summary.wall_s / compute_total;
    println!(
        "{name:<9} {round:>5} {:>12.3} {:>12.3} {ratio:>7.2} {:>11.3} {wall_over_compute:>10.2}  {}",
        summary.wall_s,
        ip.wall_s,
        summary.startup_s,
        cmp.describe()
    );
    let s = &ip.stats;
    let json = json!({
        "wall_rig_s": summary.wall_s,
        "wall_in_process_s": ip.wall_s,
        "ratio": ratio,
        "rig_startup_s": summary.startup_s,
        "ratio_after_startup": (summary.wall_s - summary.startup_s) / ip.wall_s,
        "rig_command_s": command_s,
        "identical": cmp.identical,
        "trajectory": cmp.describe(),
        "rows": cmp.rows.0,
        "in_process_recorder_s": ip.recorder_s,
        "wall_over_compute": wall_over_compute,
        "compute_s": {
            "rig": rig_compute,
            "in_process": {
                "plant": total_s(&s.plant.compute.buckets()),
                "inner-loop": total_s(&s.inner.compute.buckets()),
                "outer-loop": total_s(&s.outer.compute.buckets()),
            },
        },
        "load_average": load,
        "run_dir": run_dir,
    });
    Ok(RoundResult {
        json,
        identical: cmp.identical,
        ratio,
        wall_over_compute,
        wall_rig_s: summary.wall_s,
        wall_in_process_s: ip.wall_s,
    })
}

/// Flies every round of one pair of [`PAIRS`] (name, outer, inner, target ratio), printing a
/// row per round; returns the pair's JSON (medians and rounds) and whether its trajectories
/// were identical in every round.
fn run_pair(
    doc: &toml::Table,
    out: &Path,
    opts: &Options,
    (name, outer, inner, target): (&str, &str, &str, f64),
) -> Result<(Value, bool)> {
    let pair = write_pair_scenario(doc, out, (name, outer, inner), opts.seconds)?;
    let mut rounds = Vec::new();
    let (mut ratios, mut walls_rig, mut walls_in) = (Vec::new(), Vec::new(), Vec::new());
    let mut over_compute = Vec::new();
    let mut identical = true;
    for round in 1..=opts.rounds {
        let r = round_result(name, round, run_round(&pair, round)?)?;
        identical &= r.identical;
        ratios.push(r.ratio);
        over_compute.push(r.wall_over_compute);
        walls_rig.push(r.wall_rig_s);
        walls_in.push(r.wall_in_process_s);
        rounds.push(r.json);
    }
    let ratio = median(&ratios);
    Ok((
        json!({
            "outer": outer,
            "inner": inner,
            "ratio": ratio,
            "target_ratio": target,
            "meets_target": ratio <= target,
            "identical": identical,
            "wall_rig_s": median(&walls_rig),
            "wall_in_process_s": median(&walls_in),
            "wall_over_compute": median(&over_compute),
            "rounds": rounds,
        }),
        identical,
    ))
}

/// Prints each pair's median ratio against its target and whether its trajectories were
/// identical, from the pairs' JSON.
fn print_pairs(pairs: &serde_json::Map<String, Value>) {
    for (name, p) in PAIRS.iter().filter_map(|(n, ..)| Some((n, pairs.get(*n)?))) {
        println!(
            "{name}: median ratio {:.2} (target at most {}), trajectories {}",
            p["ratio"].as_f64().unwrap_or(f64::NAN),
            p["target_ratio"],
            if p["identical"] == true {
                "identical in every round"
            } else {
                "DIFFER"
            }
        );
    }
}

/// Runs the benchmark (after an untimed warm-up run); prints the table and returns it as JSON, and whether every pair's
/// trajectories were identical in every round.
pub fn lockstep(opts: &Options) -> Result<(Value, bool)> {
    check_options(opts)?;
    let (origin, doc) = base_scenario(opts)?;
    let out = opts.out.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("quadrig-bench-lockstep-{}", std::process::id()))
    });
    warm_up(&doc, &out)?;
    let load_before = crate::realtime_bench::load_average();
    print_header();
    let mut pairs = serde_json::Map::new();
    let mut all_identical = true;
    for pair in PAIRS {
        let (p, identical) = run_pair(&doc, &out, opts, pair)?;
        all_identical &= identical;
        pairs.insert(pair.0.into(), p);
    }
    let load_after = crate::realtime_bench::load_average();
    print_pairs(&pairs);
    println!(
        "load average {} -> {}; runs in {}",
        load_before.map_or("?".into(), |l| format!("{l:.2}")),
        load_after.map_or("?".into(), |l| format!("{l:.2}")),
        out.display()
    );
    Ok((
        json!({
            "scenario": origin,
            "rounds": opts.rounds,
            "wall_rig": "summary.json wall_s: spawn of the processes to every process finished",
            "wall_in_process": "parsing the scenario text to the last trajectory row written",
            "wall_over_compute": "the rig's wall over the sum of its processes' step compute",
            "pairs": pairs,
            "load_average": { "before": load_before, "after": load_after },
            "out": out,
        }),
        all_identical,
    ))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// Every registered controller, outer and inner, is built from both shipped parameter sets
    /// and flies the calm helix's first 3 s through the real stages, the pair's other loop the
    /// scenario's: no non-finite output, no fallback, and over the last second closer to the
    /// reference than half the 5 m it started from (the paper set's MPC closes the gap to about
    /// 1.2 m by then, the tuned sets to millimetres). A new controller is covered by registering
    /// it.
    #[test]
    fn every_registered_controller_flies_from_both_shipped_sets() {
        use strum::VariantArray;
        let mut flown = Vec::new();
        for params in ["paper", "tuned"] {
            let outers = outer_loop::OuterVariant::VARIANTS
                .iter()
                .map(|v| ("outer", v.name()));
            let inners = inner_loop::ControllerKind::VARIANTS
                .iter()
                .map(|k| ("inner", k.name()));
            for (section, name) in outers.chain(inners) {
                let sets: Vec<supervisor::overrides::Set> = [
                    format!("run.params=\"{params}\""),
                    format!("{section}.controller=\"{name}\""),
                    "run.duration_s=3.0".to_owned(),
                ]
                .iter()
                .map(|a| supervisor::overrides::Set::parse(a).unwrap())
                .collect();
                let what = format!("{section} {name}, {params} set");
                let (full, text, origin) = supervisor::run::load_scenario(None, &sets)
                    .unwrap_or_else(|e| panic!("{what}: {e:#}"));
                let inner_s: Scenario<toml::Value, InnerConfig> =
                    rig::config::parse(&text, &origin).unwrap();
                let outer_s: Scenario<OuterConfig, toml::Value> =
                    rig::config::parse(&text, &origin).unwrap();
                let mut plant = PlantStage::new(&full).unwrap();
                let mut inner = InnerStage::new(&inner_s).unwrap_or_else(|e| panic!("{what}: {e}"));
                let mut outer = OuterStage::new(&outer_s).unwrap_or_else(|e| panic!("{what}: {e}"));
                let steps = full.plant_steps();
                let (mut start_m, mut worst_m, mut finite) = (f64::NAN, 0.0_f64, true);
                rig::inproc::lockstep(
                    &mut plant,
                    &mut outer,
                    &mut inner,
                    Schedules::lockstep(&full),
                    steps,
                    |msg| {
                        match msg {
                            Published::State(st) => {
                                let t = st.sim_time_ns as f64 * 1e-9;
                                let r = full.reference.at(t).position_m;
                                let e = (0..3).map(|i| (st.position_m[i] - r[i]).powi(2));
                                let e = e.sum::<f64>().sqrt();
                                if st.sim_time_ns == 0 {
                                    start_m = e;
                                }
                                if t >= 2.0 {
                                    worst_m = worst_m.max(e);
                                }
                            }
                            Published::Setpoint(sp) => {
                                finite &= sp.thrust_n.is_finite()
                                    && sp.attitude_wxyz.iter().all(|q| q.is_finite());
                            }
                            Published::Command(c) => {
                                finite &= c.rotor_speed_rad_s.iter().all(|w| w.is_finite());
                            }
                        }
                        Ok::<(), anyhow::Error>(())
                    },
                )
                .unwrap_or_else(|e| panic!("{what}: {e:#}"));
                use rig::stage::Stage;
                let (o, i) = (outer.counts(), inner.counts());
                assert!(finite, "{what}: a non-finite setpoint or command");
                assert_eq!(o.non_finite + i.non_finite, 0, "{what}");
                assert_eq!(o.fallbacks + i.fallbacks, 0, "{what}");
                assert!(
                    worst_m < 0.5 * start_m,
                    "{what}: {worst_m} m from the reference over the last second, {start_m} m at the start"
                );
                flown.push(what);
            }
        }
        let registered =
            outer_loop::OuterVariant::VARIANTS.len() + inner_loop::ControllerKind::VARIANTS.len();
        assert_eq!(flown.len(), 2 * registered);
    }

    #[test]
    fn a_comparison_names_the_first_differing_row_and_columns() {
        let a = "t_s,x_m,y_m\n0,1,2\n0.001,1,2\n";
        assert!(compare(a, a).identical);
        let b = "t_s,x_m,y_m\n0,1,2\n0.001,1.5,3\n";
        let c = compare(a, b);
        assert!(!c.identical);
        assert_eq!(c.differing_rows, 1);
        assert_eq!(c.first, Some((1, vec!["x_m".into(), "y_m".into()])));
        // A missing row counts as differing.
        let d = compare(a, "t_s,x_m,y_m\n0,1,2\n");
        assert_eq!((d.rows, d.differing_rows), ((2, 1), 1));
    }

    #[test]
    fn the_median_of_an_even_count_is_the_mean_of_the_middle_two() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&[]).is_nan());
    }
}

//! `rig`: the quadrig command. Starts the plant and the control loops as separate processes
//! over iceoryx2, runs scenarios and writes run directories (the supervisor), and runs
//! experiments and benches on them (the lab).

use lab::{
    bench, estimator_bench, experiment, jobs_bench, latency, lockstep_bench, realtime_bench,
    signing_bench,
};
use supervisor::{feasibility, hosts, overrides, report, run, schema};

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};

use rig::config::Mode;

#[derive(Debug, Parser)]
#[command(
    name = "rig",
    version,
    about = "quadrig hardware-in-the-loop rig supervisor"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Run a scenario (default: the embedded paper helix, calm air).
    Run {
        /// Scenario TOML (see configs/).
        scenario: Option<PathBuf>,
        /// Timing mode; overrides `run.mode` of the scenario.
        #[arg(long, value_parser = rig::process::parse_mode)]
        mode: Option<Mode>,
        /// Run directory to write (default: runs/<scenario>-<mode>-<unix time>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// iceoryx2 prefix (default: unique per run).
        #[arg(long)]
        iox_prefix: Option<String>,
        /// No progress line and no summary on stdout.
        #[arg(long)]
        quiet: bool,
        /// Serve the run live to Foxglove over its WebSocket protocol (default address
        /// 127.0.0.1:8765; overrides the scenario's `[live] address`).
        #[arg(long, value_name = "HOST:PORT", num_args = 0..=1, default_missing_value = rig::config::LiveConfig::DEFAULT_ADDRESS)]
        live: Option<String>,
        /// Override a key of the scenario, e.g. `--set wind.enabled=true --set
        /// outer.controller=psmc` (repeatable; dotted keys; the value typed as TOML, a bare
        /// word as a string). Recorded in the run's config.toml.
        #[arg(long = "set", value_name = "KEY=VALUE", value_parser = overrides::Set::parse)]
        set: Vec<overrides::Set>,
    },
    /// Run a matrix of controller pairs × scenarios × Monte Carlo runs in lockstep and write
    /// results.csv, report.md (ours beside the paper's tables) and plots.
    Experiment(ExperimentArgs),
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
    },
    /// A readable tracking, deadline-miss and latency report of a run directory.
    Report {
        /// The run directory.
        run_dir: PathBuf,
    },
    /// Serve runs on this host for a supervisor elsewhere (`[[hosts.remote]]` of a scenario):
    /// listens on a Zenoh endpoint, starts the processes the supervisor places here, and
    /// follows it across the link.
    Node(hosts::NodeOptions),
    /// Remove what runs whose supervisor died left in shared memory (iceoryx2's own cleanup of
    /// their dead nodes and prefixes; `rig run` does it too before it starts).
    Clean {
        /// Give back these prefixes (of runs started with `--iox-prefix`) instead; a prefix
        /// still in use by a live process is kept.
        prefixes: Vec<String>,
    },
    /// Write the JSON Schema of a scenario file (for a TOML editor to validate and complete
    /// against), or with `--keys` the key reference docs/keys.md is.
    Schema {
        /// The key reference (Markdown) instead of the schema.
        #[arg(long)]
        keys: bool,
    },
    /// Check a scenario file without running it.
    Check {
        /// Scenario TOML.
        scenario: PathBuf,
        /// Override a key of the scenario, as `rig run --set`.
        #[arg(long = "set", value_name = "KEY=VALUE", value_parser = overrides::Set::parse)]
        set: Vec<overrides::Set>,
        /// Print the scenario as the processes would read it (parameter set and overrides
        /// laid on).
        #[arg(long)]
        print: bool,
    },
}

#[derive(Debug, clap::Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct ExperimentArgs {
    #[command(subcommand)]
    merge: Option<ExperimentCmd>,
    /// Experiment TOML (see configs/experiments/).
    #[arg(required = true)]
    file: Option<PathBuf>,
    /// Report directory to write (default: `runs/<name>-<unix time>`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Cases run at once, each on its own core, and figures drawn at once for the report
    /// (default: the cores this process may use). The results do not depend on it.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=256))]
    jobs: Option<u32>,
    /// Run only shard K of N (cases K, K+N, K+2N, … in the matrix's order), for a cluster's
    /// job array; `rig experiment merge` joins the shards' directories.
    #[arg(long, value_name = "K/N", value_parser = experiment::Shard::parse)]
    shard: Option<experiment::Shard>,
}

#[derive(Debug, Subcommand)]
enum ExperimentCmd {
    /// Join the directories of every shard of one experiment (`--shard K/N`) into one report
    /// directory, as if it had run on one machine.
    Merge {
        /// The shards' report directories, in any order.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Report directory to write (default: `runs/<name>-<unix time>`).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
enum BenchCmd {
    /// Per-step compute time of every controller variant (in-process, release build).
    Controllers {
        /// Scenario TOML (default: the embedded calm helix).
        scenario: Option<PathBuf>,
        /// Where the table is also written as JSON.
        #[arg(long, default_value = "runs/bench-controllers.json")]
        json: PathBuf,
    },
    /// The rig's lockstep run against the same scenario stepped in one process (no IPC), for
    /// PSMC–LQR and PD–PD: identical trajectories, and wall(rig) / wall(in-process). Fails if
    /// a trajectory differs.
    Lockstep {
        /// Scenario TOML (default: the embedded calm helix); its controllers are set per pair.
        scenario: Option<PathBuf>,
        /// Rounds per pair (the ratio reported is the median).
        #[arg(long, default_value_t = 3)]
        rounds: usize,
        /// Simulated seconds (default: the scenario's `run.duration_s`).
        #[arg(long)]
        seconds: Option<f64>,
        /// Where the runs go (default: a new folder in the system's temporary directory).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Where the table is also written as JSON.
        #[arg(long, default_value = "runs/bench-lockstep.json")]
        json: PathBuf,
    },
    /// An experiment at `--jobs 1` against `--jobs N`, round by round: the walls, their ratio,
    /// the cores each kept busy. Fails if a case's trajectory differs between the two.
    Jobs {
        /// The experiment file (e.g. configs/experiments/paper-table2.toml).
        experiment: PathBuf,
        /// The jobs compared with one.
        #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(2..=256))]
        jobs: u32,
        /// Rounds (each runs `--jobs 1` and `--jobs N`, in turns which first; the ratio reported is
        /// the median).
        #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..))]
        rounds: u32,
        /// Where the experiments go, kept (default: a new folder in the system's temporary
        /// directory, each round's removed once compared).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Where the table is also written as JSON.
        #[arg(long, default_value = "runs/bench-jobs.json")]
        json: PathBuf,
    },
    /// The rig's hop against raw iceoryx2 ping-pong, and state-to-actuation in realtime.
    Latency {
        /// Ping-pong round trips per configuration.
        #[arg(long, default_value_t = 5000)]
        rounds: u64,
        /// Busy background threads to run meanwhile.
        #[arg(long, default_value_t = 0)]
        load: usize,
        /// Simulated seconds of each rig run.
        #[arg(long, default_value_t = 10.0)]
        rig_seconds: f64,
        /// Write the table as JSON here (default runs/bench-latency.json).
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Late starts of a realtime run against a bare timer on the same cores at the same time.
    Realtime {
        /// Scenario TOML (default: the embedded calm helix).
        scenario: Option<PathBuf>,
        /// Seconds of the realtime run.
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        /// Where the table is also written as JSON.
        #[arg(long, default_value = "runs/bench-realtime.json")]
        json: PathBuf,
    },
    /// What the estimator stage costs per IMU sample (in-process), mocap and gnss.
    Estimator {
        /// Simulated seconds of flight per profile.
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        /// Where the table is also written as JSON.
        #[arg(long, default_value = "runs/bench-estimator.json")]
        json: PathBuf,
    },
    /// What MAVLink 2 signing costs per frame: encode and parse, unsigned against signed.
    Signing {
        /// Timed batches (of 64 frames) per row.
        #[arg(long, default_value_t = 4000)]
        batches: usize,
        /// Where the table is also written as JSON.
        #[arg(long, default_value = "runs/bench-signing.json")]
        json: PathBuf,
    },
    /// The echo peer of `rig bench latency` (internal).
    #[command(hide = true)]
    Pong {
        #[arg(long)]
        prefix: String,
        #[arg(long)]
        core: usize,
        #[arg(long)]
        rounds: u64,
        #[arg(long)]
        event: bool,
        /// The wake board's descriptor (a board ping-pong).
        #[arg(long)]
        wake_fd: Option<i32>,
    },
}

/// Writes a benchmark's table as JSON to `path` (its folder created).
fn write_bench_json(path: &std::path::Path, table: &serde_json::Value) -> anyhow::Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(path, serde_json::to_string_pretty(table)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    println!("wrote {}", path.display());
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Cmd::Run {
            scenario,
            mode,
            out,
            iox_prefix,
            quiet,
            live,
            set,
        } => run::run(&run::RunOptions {
            scenario,
            mode,
            out,
            iox_prefix,
            quiet,
            live,
            epoch: None,
            set,
        })
        .map(|(_, ok)| ok),
        Cmd::Experiment(ExperimentArgs {
            merge: Some(ExperimentCmd::Merge { dirs, out }),
            ..
        }) => experiment::merge(&dirs, out.as_deref()),
        Cmd::Experiment(ExperimentArgs {
            file,
            out,
            jobs,
            shard,
            merge: None,
        }) => (|| {
            let file = file.context("an experiment file is required")?;
            experiment::experiment(&experiment::ExperimentOptions {
                file,
                out,
                jobs: jobs.map(|j| j as usize),
                shard,
            })
        })(),
        Cmd::Bench { what } => bench(what),
        Cmd::Report { run_dir } => report::report(&run_dir).map(|text| {
            print!("{text}");
            true
        }),
        Cmd::Clean { prefixes } => clean(&prefixes),
        Cmd::Node(opts) => hosts::node::serve(&opts).map(|()| true),
        Cmd::Schema { keys } => print_schema(keys),
        Cmd::Check {
            scenario,
            set,
            print,
        } => check(&scenario, &set, print),
    };
    match result {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::FAILURE,
        Err(e) => {
            eprintln!("rig: error: {e:#}");
            ExitCode::from(2)
        }
    }
}

/// `rig bench <what>`: runs the bench and writes its JSON; `false` where the bench found its
/// check failed (the lockstep trajectories not identical).
fn bench(what: BenchCmd) -> anyhow::Result<bool> {
    match what {
        BenchCmd::Latency {
            rounds,
            load,
            rig_seconds,
            json,
        } => {
            let table = latency::latency(rounds, load, rig_seconds)?;
            write_bench_json(&json.unwrap_or_else(latency::default_json), &table)?;
            Ok(true)
        }
        BenchCmd::Realtime {
            scenario,
            seconds,
            json,
        } => {
            let table = realtime_bench::realtime(scenario.as_deref(), seconds)?;
            write_bench_json(&json, &table)?;
            Ok(true)
        }
        BenchCmd::Lockstep {
            scenario,
            rounds,
            seconds,
            out,
            json,
        } => {
            let (table, identical) = lockstep_bench::lockstep(&lockstep_bench::Options {
                scenario,
                rounds,
                seconds,
                out,
            })?;
            write_bench_json(&json, &table)?;
            Ok(identical)
        }
        BenchCmd::Jobs {
            experiment,
            jobs,
            rounds,
            out,
            json,
        } => {
            let (table, identical) = jobs_bench::jobs(&jobs_bench::Options {
                file: experiment,
                jobs: jobs as usize,
                rounds: rounds as usize,
                out,
            })?;
            write_bench_json(&json, &table)?;
            Ok(identical)
        }
        BenchCmd::Estimator { seconds, json } => {
            let table = estimator_bench::estimator(seconds)?;
            write_bench_json(&json, &table)?;
            Ok(true)
        }
        BenchCmd::Signing { batches, json } => {
            let table = signing_bench::signing(batches)?;
            write_bench_json(&json, &table)?;
            Ok(true)
        }
        BenchCmd::Pong {
            prefix,
            core,
            rounds,
            event,
            wake_fd,
        } => {
            let wakeup = match (wake_fd, event) {
                (Some(_), _) => latency::Wakeup::Board,
                (None, true) => latency::Wakeup::Event,
                (None, false) => latency::Wakeup::Poll,
            };
            latency::pong(&prefix, (wakeup, wake_fd), core, rounds).map(|()| true)
        }
        BenchCmd::Controllers { scenario, json } => {
            let (s, _, _) = run::load_scenario(scenario.as_deref(), &[])?;
            let table = bench::controllers(&s)?;
            write_bench_json(&json, &table)?;
            Ok(true)
        }
    }
}

/// `rig clean [PREFIX…]`: gives back the shared memory of dead runs (every one without
/// prefixes); `false` where a prefix still has live nodes.
fn clean(prefixes: &[String]) -> anyhow::Result<bool> {
    if prefixes.is_empty() {
        let n = run::clean_orphans();
        println!("rig clean: gave back the shared memory of {n} dead run(s)");
        return Ok(true);
    }
    let mut all = true;
    for p in prefixes {
        let r = rig::ipc::release_prefix(p).with_context(|| format!("prefix {p}"))?;
        all &= r.alive_nodes == 0;
        println!(
            "rig clean: {p}: {} dead node(s) removed, {}",
            r.dead_nodes,
            if r.alive_nodes > 0 {
                format!("kept: {} node(s) alive", r.alive_nodes)
            } else {
                "given back".to_owned()
            }
        );
    }
    Ok(all)
}

/// `rig schema [--keys]`: the scenario's JSON Schema, or its keys as Markdown.
fn print_schema(keys: bool) -> anyhow::Result<bool> {
    let schema = schema::scenario_schema();
    let text = if keys {
        schema::keys_markdown(&schema)
    } else {
        serde_json::to_string_pretty(&schema)? + "\n"
    };
    use std::io::Write as _;
    match std::io::stdout().lock().write_all(text.as_bytes()) {
        // a reader that stopped early (`| head`) is not an error of ours
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
            Err(anyhow::Error::new(e).context("writing the schema"))
        }
        _ => Ok(true),
    }
}

/// `rig check SCENARIO`: loads and validates it, prints what it demands of the machine (or,
/// with `--print`, the merged scenario).
fn check(scenario: &std::path::Path, set: &[overrides::Set], print: bool) -> anyhow::Result<bool> {
    let (s, text, _) = run::load_scenario(Some(scenario), set)?;
    if print {
        print!("{text}");
        return Ok(true);
    }
    let (lines, warnings) = feasibility::demand(&s).report();
    for l in &lines {
        println!("{}: {l}", scenario.display());
    }
    for w in &warnings {
        println!("{}: warning: {w}", scenario.display());
    }
    for h in s.hosts.iter().flat_map(|h| &h.remote) {
        let procs: Vec<&str> = h.processes.iter().map(|k| k.name()).collect();
        println!(
            "{}: hosts: {} on `{}` ({}), the rest here",
            scenario.display(),
            procs.join(", "),
            h.name,
            h.address
        );
    }
    println!("{}: ok", scenario.display());
    Ok(true)
}

//! `rig run`'s first phase: the scenario loaded and checked again for this run's mode, the
//! remote host reached, the run directory made with its `config.toml`. Nothing of the run
//! exists before it succeeds, and a host that does not answer is refused here.

use std::path::PathBuf;

use anyhow::{Context, Result, anyhow, bail};

use bridge::config::{BridgeConfig, BridgeMode};
use rig::config::Mode;

use super::{FullScenario, RunOptions, load_scenario};
use crate::hosts::remote::Remote;

/// What a run is made of once prepared.
pub(super) struct Prepared {
    /// The scenario, every section typed and checked.
    pub scenario: FullScenario,
    /// Its resolved text, as the processes read it.
    pub text: String,
    /// The run's mode (`--mode` or the scenario's).
    pub mode: Mode,
    /// The bridge's mode, if a bridge stands in for a loop.
    pub bridge_mode: Option<BridgeMode>,
    /// The run directory, made.
    pub run_dir: PathBuf,
    /// Its `config.toml`: the resolved text under a header of where it came from.
    pub config_path: PathBuf,
    /// What `config.toml` holds.
    pub resolved: String,
    /// The remote host, connected, if the scenario has `[hosts]`.
    pub remote: Option<Remote>,
}

/// Loads the scenario of `opts`, checks it for the run's mode, reaches the remote host and
/// writes the run directory's `config.toml`.
pub(super) fn prepare(opts: &RunOptions) -> Result<Prepared> {
    let (scenario, text, origin) = load_scenario(opts.scenario.as_deref(), &opts.set)?;
    let mode = opts.mode.unwrap_or(scenario.run.mode);
    let bridge_mode = match &scenario.bridge {
        Some(b) => {
            let cfg = BridgeConfig::from_value(b.clone())?;
            // Again with the run's mode (`--mode` may differ from the scenario's).
            cfg.validate_in(&scenario, mode)
                .map_err(|e| anyhow!("{}: {e} (with --mode {})", origin.display(), mode.name()))?;
            if !opts.quiet {
                for (name, t) in cfg.links() {
                    let signed = if cfg.signed(name) {
                        " (MAVLink 2 signed)"
                    } else {
                        ""
                    };
                    println!("bridge {}{signed}", BridgeConfig::describe(name, &t));
                }
            }
            Some(cfg.mode)
        }
        None => None,
    };
    if let Some(b) = bridge_mode
        && b.realtime_only()
        && mode != Mode::Realtime
    {
        bail!(
            "--mode {}: bridge.mode = \"{}\" runs in realtime only (an offboard client cannot follow the rig's lockstep clock)",
            mode.name(),
            b.name()
        );
    }
    if scenario.hosts.is_some() && mode == Mode::Lockstep {
        bail!(
            "--mode lockstep: allowed with [hosts] is {}",
            rig::config::LOCKSTEP_ACROSS_HOSTS
        );
    }
    let run_dir = match &opts.out {
        Some(d) => d.clone(),
        None => PathBuf::from("runs").join(format!(
            "{}-{}-{}",
            scenario.run.name,
            mode.name(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs())
        )),
    };
    // A remote host that does not answer, or runs another version, is refused here, before
    // anything of the run exists.
    let run_name = run_dir
        .file_name()
        .map_or_else(|| "run".to_owned(), |n| n.to_string_lossy().into_owned());
    let remote = match &scenario.hosts {
        Some(h) => {
            let fifo = match mode {
                Mode::Realtime => crate::hosts::priority(scenario.realtime.fifo_priority),
                Mode::Lockstep => None,
            };
            Some(Remote::connect(h, &run_name, fifo)?)
        }
        None => None,
    };
    std::fs::create_dir_all(run_dir.join("logs"))
        .with_context(|| format!("creating {}", run_dir.display()))?;
    let config_path = run_dir.join("config.toml");
    let mut resolved = format!(
        "# scenario: {}\n# mode of this run: {}\n",
        origin.display(),
        mode.name()
    );
    for s in &opts.set {
        resolved.push_str(&format!("# --set {s}\n"));
    }
    resolved.push_str(&text);
    std::fs::write(&config_path, &resolved)
        .with_context(|| format!("writing {}", config_path.display()))?;
    Ok(Prepared {
        scenario,
        text,
        mode,
        bridge_mode,
        run_dir,
        config_path,
        resolved,
        remote,
    })
}

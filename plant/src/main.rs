//! The `plant` process: owns the simulation clock, publishes the vehicle state at the plant
//! rate and applies the newest motor command. The physics is in the `plant` library, the
//! cycle in `rig::stage`.

use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Parser;

use plant::stage::PlantStage;
use rig::config::Scenario;
use rig::msg::ProcessKind::Plant;
use rig::process::{Process, ProcessArgs, exit, load_and_place};
use rig::stage::{Executor, Schedule};

fn main() -> ExitCode {
    exit("plant", run(ProcessArgs::parse()))
}

fn run(args: ProcessArgs) -> Result<ExitCode> {
    let s: Scenario<toml::Value, toml::Value> = load_and_place(Plant, &args)?;
    let mut stage = PlantStage::new(&s).context("building the plant")?;
    let proc = Process::connect(Plant, args).context("connecting to the rig")?;
    let exec = Executor::new(&proc, Schedule::plant(&s, proc.args.mode));
    Ok(exec.serve_source(&mut stage, s.plant_steps())?)
}

//! The `outer-loop` process: reads the vehicle state, samples the scenario's reference over
//! the controller's preview, runs the configured position controller and publishes the
//! attitude setpoint. The control is in the `outer_loop` library, the cycle in `rig::stage`.

use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Parser;

use outer_loop::OuterConfig;
use outer_loop::stage::OuterStage;
use rig::config::Scenario;
use rig::msg::ProcessKind::Outer;
use rig::process::{Process, ProcessArgs, exit, load_and_place};
use rig::stage::{Executor, LoopPorts, Schedule, states_topic};

fn main() -> ExitCode {
    exit("outer-loop", run(ProcessArgs::parse()))
}

fn run(args: ProcessArgs) -> Result<ExitCode> {
    let s: Scenario<OuterConfig, toml::Value> = load_and_place(Outer, &args)?;
    let mut stage = OuterStage::new(&s).context("building the outer controller")?;
    let proc = Process::connect(Outer, args).context("connecting to the rig")?;
    let (mode, ports) = (
        proc.args.mode,
        LoopPorts::outer(&proc, proc.args.mode, states_topic(&s), true)?,
    );
    Ok(Executor::new(&proc, Schedule::outer(&s, mode, Outer)).serve(&mut stage, &ports)?)
}

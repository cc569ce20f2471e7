//! The `inner-loop` process: reads the vehicle state and the attitude setpoint, runs the
//! configured attitude controller and allocation, and publishes rotor speed commands. The
//! control is in the `inner_loop` library, the cycle in `rig::stage`.

use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Parser;

use inner_loop::config::InnerConfig;
use inner_loop::stage::InnerStage;
use rig::config::Scenario;
use rig::msg::ProcessKind::Inner;
use rig::process::{Process, ProcessArgs, exit, load_and_place};
use rig::stage::{Executor, LoopPorts, Schedule, states_topic};

fn main() -> ExitCode {
    exit("inner-loop", run(ProcessArgs::parse()))
}

fn run(args: ProcessArgs) -> Result<ExitCode> {
    let s: Scenario<toml::Value, InnerConfig> = load_and_place(Inner, &args)?;
    let mut stage = InnerStage::new(&s).context("building the inner loop")?;
    let proc = Process::connect(Inner, args).context("connecting to the rig")?;
    let (mode, ports) = (
        proc.args.mode,
        LoopPorts::inner(&proc, proc.args.mode, states_topic(&s), true)?,
    );
    Ok(Executor::new(&proc, Schedule::inner(&s, mode, Inner)).serve(&mut stage, &ports)?)
}

//! The `estimator` process: reads every plant state, samples the vehicle's sensors from it,
//! runs the error-state Kalman filter and publishes the estimate the loops fly on. The filter
//! is in the `estimator` library, the cycle in `rig::stage`.

use std::process::ExitCode;

use anyhow::{Context, Result, anyhow};
use clap::Parser;

use estimator::stage::EstimatorStage;
use rig::config::Scenario;
use rig::msg::ProcessKind::Estimator;
use rig::process::{Process, ProcessArgs, exit, load_and_place};
use rig::stage::{Executor, LoopPorts, Schedule};

fn main() -> ExitCode {
    exit("estimator", run(ProcessArgs::parse()))
}

fn run(args: ProcessArgs) -> Result<ExitCode> {
    let s: Scenario<toml::Value, toml::Value> = load_and_place(Estimator, &args)?;
    let mut stage =
        EstimatorStage::new(&s).ok_or_else(|| anyhow!("the scenario has no [estimator]"))?;
    let proc = Process::connect(Estimator, args).context("connecting to the rig")?;
    let mode = proc.args.mode;
    let ports = LoopPorts::estimator(&proc, &s, mode)?;
    Ok(Executor::new(&proc, Schedule::estimator(&s, mode)).serve(&mut stage, &ports)?)
}

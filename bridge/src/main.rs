//! The `bridge` process: parses `[bridge]` and runs the mode it names, each a stage of the
//! rig's executor in its own file (`mode/px4.rs`: `px4-sim` and `px4-inner`; `mode/offboard.rs`:
//! `offboard`). The protocol logic is in the `bridge` library, the cycle in `rig::stage`.
//!
//! Mode `px4-sim`: the bridge takes the inner loop's place (state in on `names::STATE` woken by
//! `names::WAKE_INNER_STATE`, motor commands out on `names::MOTOR` waking
//! `names::WAKE_PLANT_COMMAND`, `stamp.source_seq` = the state's seq) and PX4 computes the
//! commands through the simulator link.
//!
//! Mode `offboard` (realtime only): the bridge takes the outer loop's place. It presents the
//! rig as a PX4-like vehicle on the offboard link (`bridge::offboard::OffboardLink`), and on
//! the outer loop's grid (`rates.outer_hz`, `realtime.outer_core` / `outer_phase_us`) it
//! publishes on `names::SETPOINT` what the vehicle state machine says: the client's attitude
//! target; for a position target, the output of our outer-loop controller (the scenario's
//! `[outer]`, run in this process on the outer loop's grid) on that reference; a level idle
//! setpoint at minimum thrust (disarmed / MANUAL); or nothing (HOLD: the inner loop's
//! stale-setpoint failsafe). Setpoints are stamped with the newest plant state at the cycle
//! that published them.
//!
//! Mode `px4-inner`: PX4 is the inner loop. As in `px4-sim` the bridge takes the inner loop's
//! place on iceoryx2 and runs the simulator link (PX4's motor outputs drive the plant); it also
//! reads our outer loop's setpoints (`names::SETPOINT`, woken by `names::WAKE_INNER_SETPOINT`)
//! and streams them to PX4 as SET_ATTITUDE_TARGET over PX4's offboard link
//! (`bridge::px4_inner::Px4Client`: setpoint stream, then ARM and OFFBOARD, PX4's HEARTBEAT
//! watched). Order within one inner-due state `k` in lockstep: (1) when the outer loop is due
//! at `k`, wait for its setpoint computed from `k` (as the inner loop does); (2) offboard link:
//! read PX4's messages, send SET_ATTITUDE_TARGET for that setpoint and any due command;
//! (3) simulator link: HIL_SENSOR for `k`, wait for its HIL_ACTUATOR_CONTROLS; (4) publish the
//! motor command with `source_seq = k`. So the attitude target computed from state `k` is in
//! PX4's offboard socket before the HIL_SENSOR of `k` is sent: a lockstep PX4 that reads its
//! offboard link before answering a HIL_SENSOR flies it in the same step (both links are local
//! sockets; a datagram sent is queued at the receiver when `send` returns). Commands use the
//! run's simulated clock (in realtime simulated time is wall time).
//!
//! Every mode can stream ground-station telemetry (`[bridge.telemetry]`). At the end the bridge
//! writes `<run-dir>/link-stats.json`: every link's counters and the latency of its MAVLink
//! output (plant state published → datagram sent).

use std::path::Path;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Parser;

use bridge::config::{BridgeConfig, BridgeMode};
use bridge::offboard::GcsLink;
use rig::config::Scenario;
use rig::process::ProcessArgs;

/// The bridge's modes, one stage each.
mod mode {
    pub mod offboard;
    pub mod px4;
}

/// The scenario as the bridge reads it: `[bridge]` is parsed by [`BridgeConfig::from_value`].
type BridgeScenario = Scenario<toml::Value, toml::Value>;

fn main() -> ExitCode {
    rig::process::exit("bridge", run(ProcessArgs::parse()))
}

/// Parses `[bridge]` and dispatches on its mode.
fn run(args: ProcessArgs) -> Result<ExitCode> {
    let scenario: BridgeScenario = rig::config::load(&args.config)
        .with_context(|| format!("loading {}", args.config.display()))?;
    let value = scenario
        .bridge
        .clone()
        .with_context(|| format!("{}: no [bridge] table", args.config.display()))?;
    let cfg =
        BridgeConfig::from_value(value).with_context(|| format!("{}", args.config.display()))?;
    // the checks that need the rest of the scenario: the same the supervisor made before the
    // start (a process started by hand gets them too)
    cfg.validate_in(&scenario, args.mode)
        .with_context(|| format!("{}: [bridge]", args.config.display()))?;
    match cfg.mode {
        BridgeMode::Px4Sim | BridgeMode::Px4Inner => mode::px4::run(args, &scenario, &cfg),
        BridgeMode::Offboard => mode::offboard::run(args, &scenario, &cfg),
    }
}

/// The telemetry link's part of `link-stats.json`.
fn gcs_json(gcs: Option<&GcsLink>) -> serde_json::Value {
    match gcs {
        Some(g) => serde_json::json!({
            "link": g.stats(),
            "commands_refused": g.commands_refused,
            "latency": g.latency.to_json(),
            "errors": g.stats().errors(),
        }),
        None => serde_json::Value::Null,
    }
}

/// Writes `<run_dir>/link-stats.json`: every link's counters and output latency.
fn write_json(run_dir: &Path, doc: &serde_json::Value) -> std::io::Result<()> {
    let text = serde_json::to_string_pretty(doc).map_err(std::io::Error::other)?;
    std::fs::write(run_dir.join("link-stats.json"), text)
}

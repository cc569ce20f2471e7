//! The `plant` process: owns the simulation clock, publishes the vehicle state at the plant
//! rate and applies the newest motor command. All physics is in the `plant` library.

use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;

use plant::Plant;
use rig::config::{Injector, Mode, Scenario};
use rig::exec::{CycleTimer, now_ns, sleep_until_ns, spin_for_ns};
use rig::ipc::{Inbox, LOOP_BUFFER, Outbox, Wake, names, open_notifier, wait_for};
use rig::msg::{MotorCommand, NO_SEQ, ProcessKind, Stamp, VehicleState, state_flags};
use rig::process::{Process, ProcessArgs};
use rig::stats::CycleStats;

type PlantScenario = Scenario<toml::Value, toml::Value>;

fn main() -> ExitCode {
    let args = ProcessArgs::parse();
    match run(args) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("plant: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Sets up and runs the process. Errors while cycling are reported (log line, FAILED status)
/// here and give `ExitCode::FAILURE`; setup errors are returned.
fn run(args: ProcessArgs) -> Result<ExitCode> {
    let scenario: PlantScenario = rig::config::load(&args.config)
        .with_context(|| format!("loading {}", args.config.display()))?;
    let mode = args.mode;
    rig::process::place("plant", ProcessKind::Plant, &scenario, mode)
        .context("placing the plant")?;
    let proc = Process::connect(ProcessKind::Plant, args).context("connecting to the rig")?;
    let lockstep = mode == Mode::Lockstep;
    let state_out = Outbox::<VehicleState>::open(&proc.node, names::STATE, None, lockstep)?;
    let wake_inner = open_notifier(&proc.node, names::WAKE_INNER_STATE)?;
    let wake_outer = open_notifier(&proc.node, names::WAKE_OUTER_STATE)?;
    let commands = Inbox::<MotorCommand>::open(
        &proc.node,
        names::MOTOR,
        Some(names::WAKE_PLANT_COMMAND),
        LOOP_BUFFER,
    )?;
    let mut plant = plant::scenario::plant(&scenario).context("building the plant")?;

    let start = proc
        .ready_and_wait_start(0, Duration::from_secs(60))
        .context("waiting for the start command")?;
    // Everyone is up: connect the ports now rather than in the first cycles.
    state_out.connect()?;
    commands.connect()?;
    let mut stats = CycleStats::default();
    let mut counts = Counts::default();
    let result = cycle(
        &proc,
        &scenario,
        &mut plant,
        &state_out,
        &wake_inner,
        &wake_outer,
        &commands,
        start.epoch_ns,
        &mut stats,
        &mut counts,
    );
    let sim_ns = *result.as_ref().unwrap_or(&0);
    let reported = (counts.late_commands, counts.non_finite);
    Ok(proc.finish(result.as_ref().err(), 0, &stats, reported, sim_ns)?)
}

/// Poll interval of the realtime command wait \[ns\].
const COMMAND_POLL_NS: u64 = 5_000;

/// The plant's counters, reported as `fallbacks` and `non_finite`.
#[derive(Debug, Default)]
struct Counts {
    /// Motor commands rejected or steps clamped for a non-finite value.
    non_finite: u64,
    /// Realtime: inner-loop states whose command missed `realtime.plant_command_wait_us`.
    late_commands: u64,
}

/// The motor command in force.
struct Held {
    command: [f64; 4],
    seq: u64,
    source_seq: u64,
    setpoint_seq: u64,
    /// Commands rejected for a non-finite rotor speed.
    rejected: u64,
}

impl Held {
    /// Takes a received command and records its hop and state-to-actuation latency.
    fn take(&mut self, c: &MotorCommand, received_ns: u64, stats: &mut CycleStats) {
        stats
            .hop
            .record(received_ns.saturating_sub(c.stamp.publish_ns));
        stats
            .e2e
            .record(received_ns.saturating_sub(c.stamp.source_publish_ns));
        // The first command computed from a new setpoint closes the state → outer → inner →
        // plant path of that setpoint's source state.
        if c.setpoint_seq != NO_SEQ && c.setpoint_seq != self.setpoint_seq {
            stats
                .e2e_outer
                .record(received_ns.saturating_sub(c.setpoint_source_publish_ns));
            self.setpoint_seq = c.setpoint_seq;
        }
        // A command with a NaN or infinite speed is rejected: the one in force stays (and the
        // command-timeout failsafe takes over if no good one follows).
        if !c.rotor_speed_rad_s.iter().all(|w| w.is_finite()) {
            self.rejected += 1;
            return;
        }
        self.command = c.rotor_speed_rad_s;
        self.seq = c.stamp.seq;
        self.source_seq = c.stamp.source_seq;
    }
}

/// Runs the plant's cycles; returns the simulated time reached \[ns\].
#[allow(clippy::too_many_arguments)]
fn cycle(
    proc: &Process,
    s: &PlantScenario,
    plant: &mut Plant,
    state_out: &Outbox<VehicleState>,
    wake_inner: &Wake,
    wake_outer: &Wake,
    commands: &Inbox<MotorCommand>,
    epoch_ns: u64,
    stats: &mut CycleStats,
    counts: &mut Counts,
) -> Result<u64> {
    let lockstep = proc.args.mode == Mode::Lockstep;
    let steps = s.plant_steps();
    let dt_ns = s.rates.plant_period_ns();
    let dt_s = dt_ns as f64 * 1e-9;
    let (inner_ratio, outer_ratio) = (s.rates.inner_ratio(), s.rates.outer_ratio());
    // Waits nest: see `rig::ipc::next_due_state`.
    let timeout_ms = rig::ipc::PLANT_WAIT_FACTOR * s.lockstep.answer_timeout_ms;
    let tolerance_ns = s.realtime.start_tolerance_us * 1000;
    let command_timeout_ns = s.failsafe.command_timeout_ms * 1_000_000;
    let command_wait_ns = if lockstep {
        0
    } else {
        s.realtime.plant_command_wait_us * 1000
    };
    let mut timer = CycleTimer::catching_up(epoch_ns, dt_ns);

    // The command in force: the initial rotor speed until the first command arrives.
    let mut held = Held {
        command: [s.initial.rotor_speed_rad_s; 4],
        seq: NO_SEQ,
        source_seq: 0,
        setpoint_seq: NO_SEQ,
        rejected: 0,
    };
    let inject = Injector::for_process(&s.inject, ProcessKind::Plant);
    let mut clamped = 0u64;
    let mut applied = held.command;
    let mut applied_seq = NO_SEQ;

    for k in 0..=steps {
        let tick = if lockstep { None } else { Some(timer.wait()) };
        let started = tick.map_or_else(now_ns, |t| t.woke_ns);
        let sim_ns = k * dt_ns;
        let st = plant.state();
        let mut flags = if plant.on_ground() {
            state_flags::ON_GROUND
        } else {
            0
        };
        if k == steps {
            flags |= state_flags::END_OF_RUN;
        }
        let q = st.attitude.quaternion();
        let publish_ns = now_ns();
        let state = VehicleState {
            stamp: Stamp {
                seq: k,
                publish_ns,
                source_seq: k,
                source_publish_ns: publish_ns,
            },
            sim_time_ns: sim_ns,
            position_m: st.position_m.into(),
            velocity_m_s: st.velocity_m_s.into(),
            attitude_wxyz: [q.w, q.i, q.j, q.k],
            body_rates_rad_s: st.body_rates_rad_s.into(),
            rotor_speed_rad_s: st.rotor_speed_rad_s,
            applied_command_rad_s: applied,
            applied_command_seq: applied_seq,
            wind_force_n: plant.wind_force_n(sim_ns as f64 * 1e-9).into(),
            flags,
            reserved: 0,
        };
        state_out.publish(inject.output(k, state))?;
        let inner_due = k % inner_ratio == 0;
        if inner_due || k == steps {
            wake_inner.notify()?;
        }
        if k % outer_ratio == 0 || k == steps {
            wake_outer.notify()?;
        }
        if k == steps {
            return Ok(sim_ns);
        }
        if lockstep && inner_due {
            // Lockstep: time advances only once the inner loop answered this state.
            wait_for(
                commands,
                timeout_ms,
                "inner-loop",
                &format!("the motor command for state {k}"),
                || proc.stop_requested(),
                |inbox| {
                    let mut answered = false;
                    inbox.drain(|c, t| {
                        held.take(c, t, stats);
                        answered |= c.stamp.source_seq == k;
                    })?;
                    Ok(answered.then_some(()))
                },
            )?;
        } else if inner_due && command_wait_ns > 0 {
            // Realtime: wait, within this cycle, for the command computed from the state just
            // published; a later one waits for the next tick and is counted. The wait polls
            // with short absolute sleeps: an iceoryx2 event wait times out through
            // SO_RCVTIMEO, which the kernel rounds up to a whole jiffy (measured: a 300 µs
            // wait took 1.1 ms).
            let deadline = started + command_wait_ns;
            let mut answered = false;
            loop {
                commands.drain(|c, t| {
                    held.take(c, t, stats);
                    answered |= c.stamp.source_seq == k;
                })?;
                let now = now_ns();
                if answered || now >= deadline {
                    break;
                }
                sleep_until_ns((now + COMMAND_POLL_NS).min(deadline));
            }
            counts.late_commands += u64::from(!answered);
        } else {
            commands.drain(|c, t| held.take(c, t, stats))?;
        }
        if proc.stop_requested()? {
            return Err(rig::RigError::Stopped.into());
        }
        // Failsafe: hold the last command while it is fresh, then cut the motors.
        let source_ns = if held.seq == NO_SEQ {
            0
        } else {
            held.source_seq * dt_ns
        };
        let command = if sim_ns.saturating_sub(source_ns) > command_timeout_ns {
            stats.failsafe_cycles += 1;
            [s.vehicle.min_rotor_speed_rad_s; 4]
        } else {
            held.command
        };
        let info = plant.step(&command, sim_ns as f64 * 1e-9, dt_s);
        clamped += u64::from(info.non_finite_entries > 0);
        counts.non_finite = held.rejected + clamped;
        applied = info.applied_command_rad_s;
        applied_seq = held.seq;
        spin_for_ns(inject.overrun_ns(k));
        let ended = now_ns();
        match tick {
            None => stats.record_lockstep(ended - started),
            Some(t) => {
                stats.record_realtime(
                    t.index,
                    t.scheduled_ns,
                    t.woke_ns,
                    ended,
                    dt_ns,
                    tolerance_ns,
                );
            }
        }
        proc.maybe_report(0, stats, counts.late_commands, counts.non_finite, sim_ns)?;
    }
    Ok(steps * dt_ns)
}

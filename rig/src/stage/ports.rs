//! The ports of each shape of stage: a loop's (the states in, the setpoints where it reads
//! them, its output, and a relay's wakes), and the plant's (its states out, whom it wakes, the
//! commands in).

use super::*;

/// A loop's ports: the plant state in, optionally the outer loop's setpoints in, its output.
#[derive(Debug)]
pub struct LoopPorts<T: Payload> {
    /// Plant states.
    pub states: Inbox<VehicleState>,
    /// Attitude setpoints (loops in the inner loop's place that read them).
    pub setpoints: Option<Inbox<AttitudeSetpoint>>,
    /// The output.
    pub output: Outbox<T>,
    /// A stage whose output stands in for the plant's states: the loops it wakes.
    pub relay: Option<Relay>,
}

/// The wakes of whoever publishes the states the loops read (the plant, or the estimator in
/// its place): each loop on the steps it is due, and both at the end of the run.
#[derive(Debug)]
pub struct Relay {
    pub(super) inner: Wake,
    pub(super) outer: Wake,
    pub(super) inner_ratio: u64,
    pub(super) outer_ratio: u64,
}

impl Relay {
    pub(super) fn wake(&self, seq: u64, end: bool) -> Result<()> {
        if end || seq.is_multiple_of(self.inner_ratio) {
            self.inner.notify()?;
        }
        if end || seq.is_multiple_of(self.outer_ratio) {
            self.outer.notify()?;
        }
        Ok(())
    }
}

/// The service the loops read the vehicle's state from: the plant's, or the estimator's
/// estimate when `[estimator]` runs the filter.
pub fn states_topic<O, I>(s: &Scenario<O, I>) -> &'static str {
    if EstimatorSection::runs(s.estimator.as_ref()) {
        names::ESTIMATE
    } else {
        names::STATE
    }
}

impl LoopPorts<VehicleState> {
    /// The estimator's: every plant state in (woken on each), the estimate out on
    /// [`names::ESTIMATE`], waking the loops as the plant would.
    pub fn estimator<O, I>(proc: &Process, s: &Scenario<O, I>, mode: Mode) -> Result<Self> {
        Ok(Self {
            states: Inbox::open(
                &proc.node,
                names::STATE,
                Some(names::WAKE_ESTIMATOR),
                LOOP_BUFFER,
            )?,
            setpoints: None,
            output: Outbox::open(&proc.node, names::ESTIMATE, None, mode == Mode::Lockstep)?,
            relay: Some(Relay {
                inner: open_notifier(&proc.node, names::WAKE_INNER_STATE)?,
                outer: open_notifier(&proc.node, names::WAKE_OUTER_STATE)?,
                inner_ratio: s.rates.inner_ratio(),
                outer_ratio: s.rates.outer_ratio(),
            }),
        })
    }
}

impl LoopPorts<MotorCommand> {
    /// In the inner loop's place: states (from `states`, [`states_topic`]) woken on inner
    /// ticks, setpoints if `with_setpoints`, motor commands out waking the plant.
    pub fn inner(
        proc: &Process,
        mode: Mode,
        states: &'static str,
        with_setpoints: bool,
    ) -> Result<Self> {
        let setpoints = if with_setpoints {
            Some(Inbox::open(
                &proc.node,
                names::SETPOINT,
                Some(names::WAKE_INNER_SETPOINT),
                LOOP_BUFFER,
            )?)
        } else {
            None
        };
        Ok(Self {
            states: states_inbox(proc, states, Some(names::WAKE_INNER_STATE))?,
            setpoints,
            output: Outbox::open(
                &proc.node,
                names::MOTOR,
                Some(names::WAKE_PLANT_COMMAND),
                mode == Mode::Lockstep,
            )?,
            relay: None,
        })
    }
}

impl LoopPorts<AttitudeSetpoint> {
    /// In the outer loop's place: states (from `states`, [`states_topic`]; woken on outer
    /// ticks if `woken`), attitude setpoints out waking the inner loop.
    pub fn outer(proc: &Process, mode: Mode, states: &'static str, woken: bool) -> Result<Self> {
        let wake = woken.then_some(names::WAKE_OUTER_STATE);
        Ok(Self {
            states: states_inbox(proc, states, wake)?,
            setpoints: None,
            output: Outbox::open(
                &proc.node,
                names::SETPOINT,
                Some(names::WAKE_INNER_SETPOINT),
                mode == Mode::Lockstep,
            )?,
            relay: None,
        })
    }
}

pub(super) fn states_inbox(
    proc: &Process,
    topic: &'static str,
    wake: Option<&'static str>,
) -> Result<Inbox<VehicleState>> {
    Inbox::open(&proc.node, topic, wake, LOOP_BUFFER)
}

/// Whom the plant wakes after publishing a state.
#[derive(Debug)]
pub(super) enum SourceWake {
    /// The loops, each on the steps it is due.
    Loops(Box<Relay>),
    /// The estimator, on every step (it wakes the loops with its estimate).
    Estimator(Box<Wake>),
}

/// The plant's ports.
pub(super) struct SourcePorts {
    pub(super) states: Outbox<VehicleState>,
    /// The loops, each woken on the steps it is due (no estimator), or the estimator, woken on
    /// every step (it wakes the loops with its estimate).
    pub(super) wake: SourceWake,
    pub(super) commands: Inbox<MotorCommand>,
}

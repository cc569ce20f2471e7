//! What the supervisor takes in while a run is on: the processes' status reports and cycle
//! records, and the plant's states and the setpoints that go into `trajectory.csv` and
//! `run.mcap`.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Result;
use iceoryx2::prelude::{Node, ipc};

use rig::config::ReferenceConfig;
use rig::ipc::{Inbox, RECORDER_BUFFER, TIMING_BUFFER, names};
use rig::msg::{AttitudeSetpoint, ProcessStatus, TimingBatch, VehicleState, state_flags};

use super::spawn::Proc;
use crate::flight_record::FlightRecord;
use crate::recorder::Recorder;

/// How often the trajectory is flushed to disk while the run is on.
const FLUSH_EVERY: Duration = Duration::from_millis(500);

/// The supervisor's inboxes and the recorder they feed.
#[derive(Debug)]
pub(super) struct Recording {
    states: Inbox<VehicleState>,
    setpoints: Inbox<AttitudeSetpoint>,
    statuses: Inbox<ProcessStatus>,
    timing: Inbox<TimingBatch>,
    pending: Vec<VehicleState>,
    last_flush: Instant,
    /// The trajectory recorder.
    pub recorder: Recorder,
    /// The plant has published its END_OF_RUN state.
    pub got_end: bool,
}

impl Recording {
    /// Opens the inboxes on `node` and creates `run_dir/trajectory.csv`; the rows also go to
    /// `flight`. The states come from `states` ([`rig::stage::states_topic`]: where the
    /// estimator runs, its estimate, which carries the truth beside it); with `sensed` the
    /// rows add what the loops were given; `every` is the decimation of the CSV and of
    /// `run.mcap` (`[record]`, [`Recorder::decimate`]).
    pub fn open(
        node: &Node<ipc::Service>,
        run_dir: &Path,
        reference: ReferenceConfig,
        flight: FlightRecord,
        (states, sensed): (&'static str, bool),
        (csv_every, mcap_every): (u64, u64),
    ) -> Result<Self> {
        let mut recorder = Recorder::create(&run_dir.join("trajectory.csv"), reference, sensed)?;
        recorder.flight = Some(flight);
        recorder.decimate(csv_every, mcap_every);
        Ok(Self {
            states: Inbox::open(node, states, None, RECORDER_BUFFER)?,
            setpoints: Inbox::open(node, names::SETPOINT, None, RECORDER_BUFFER)?,
            statuses: Inbox::open(node, names::STATUS, None, 256)?,
            timing: Inbox::open(node, names::TIMING, None, TIMING_BUFFER)?,
            pending: Vec::with_capacity(RECORDER_BUFFER),
            last_flush: Instant::now(),
            recorder,
            got_end: false,
        })
    }

    /// Takes everything received so far: status reports into `procs` (by pid, so that a late
    /// report of a replaced instance is not taken for the new one's), then states and setpoints
    /// into the recorder (states first, then setpoints: see the recorder's docs).
    pub fn drain(&mut self, procs: &mut [Proc]) -> Result<()> {
        self.statuses.drain(|s, _| {
            if let Some(p) = procs
                .iter_mut()
                .find(|p| p.kind.code() == s.process && p.child.id() == s.pid)
            {
                p.status = Some(*s);
            }
        })?;
        if let Some(flight) = &mut self.recorder.flight {
            self.timing.drain(|b, _| flight.on_timing(b))?;
        }
        self.pending.clear();
        let pending = &mut self.pending;
        self.states.drain(|s, _| pending.push(*s))?;
        let recorder = &mut self.recorder;
        self.setpoints.drain(|sp, _| recorder.on_setpoint(*sp))?;
        for s in &self.pending {
            self.got_end |= s.flags & state_flags::END_OF_RUN != 0;
            self.recorder.on_state(*s)?;
        }
        Ok(())
    }

    /// Flushes the trajectory if it has not been for a while.
    pub fn flush_now_and_then(&mut self) -> Result<()> {
        if self.last_flush.elapsed() > FLUSH_EVERY {
            self.recorder.flush()?;
            self.last_flush = Instant::now();
        }
        Ok(())
    }

    /// Simulated time of the newest state \[s\] (0 before any).
    pub fn sim_s(&self) -> f64 {
        self.recorder
            .last_state
            .map_or(0.0, |st| st.sim_time_ns as f64 * 1e-9)
    }
}

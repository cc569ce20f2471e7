//! The run recorder: joins the plant's states with the setpoints in force, streams
//! `trajectory.csv` at the plant rate (and, where one is attached, the same rows into the
//! run's [`FlightRecord`]; `[record]` may thin both), and takes every step into the tracking
//! metrics, in constant memory.
//!
//! Row `k` holds state `k`, the reference at `t_k`, the setpoint in force at `t_k` (the newest
//! one computed from a state at or before `k`), and the rotor command the plant applied over
//! `[t_k, t_{k+1})`, which arrives with state `k + 1`. A row is therefore written once the next
//! state is in; the last row repeats the last applied command. In lockstep mode every field is
//! exact and the file is byte-identical across runs (no wall-clock value is written).

use std::collections::VecDeque;
use std::fs::File;
use std::io::{BufWriter, Write as _};
use std::path::Path;

use anyhow::{Context, Result};

use rig::config::ReferenceConfig;
use rig::metrics::{TrackingAccumulator, TrackingSample};
use rig::msg::{AttitudeSetpoint, NO_SEQ, VehicleState};

use crate::flight_record::{FlightRecord, Row};
use crate::number::{push_f64, push_int};

/// CSV header of `trajectory.csv`.
pub const HEADER: &str = "t_s,ref_x_m,ref_y_m,ref_z_m,ref_vx_m_s,ref_vy_m_s,ref_vz_m_s,\
x_m,y_m,z_m,vx_m_s,vy_m_s,vz_m_s,qw,qx,qy,qz,roll_rad,pitch_rad,yaw_rad,p_rad_s,q_rad_s,r_rad_s,\
rotor1_rad_s,rotor2_rad_s,rotor3_rad_s,rotor4_rad_s,cmd1_rad_s,cmd2_rad_s,cmd3_rad_s,cmd4_rad_s,\
sp_thrust_n,sp_qw,sp_qx,sp_qy,sp_qz,sp_roll_rad,sp_pitch_rad,sp_yaw_rad,\
wind_x_n,wind_y_n,wind_z_n,state_seq,setpoint_source_seq";

/// The columns a run whose loops fly on a sensed state adds at the end of [`HEADER`] (the
/// `[sensing]` view of the truth, or the estimator's estimate): what the loops were given,
/// beside the truth, and how uncertain it was (σ per axis: the estimator's covariance, or the
/// noise `[sensing]` adds).
pub const SENSED_HEADER: &str = "sensed_x_m,sensed_y_m,sensed_z_m,sensed_vx_m_s,sensed_vy_m_s,\
sensed_vz_m_s,sensed_roll_rad,sensed_pitch_rad,sensed_yaw_rad,\
sensed_sigma_x_m,sensed_sigma_y_m,sensed_sigma_z_m,\
sensed_sigma_vx_m_s,sensed_sigma_vy_m_s,sensed_sigma_vz_m_s,\
sensed_sigma_att_x_rad,sensed_sigma_att_y_rad,sensed_sigma_att_z_rad";

/// Streams the trajectory and takes the tracking metrics.
#[derive(Debug)]
pub struct Recorder {
    out: BufWriter<File>,
    reference: ReferenceConfig,
    pending: Option<VehicleState>,
    setpoints: VecDeque<AttitudeSetpoint>,
    in_force: Option<AttitudeSetpoint>,
    /// The metrics over the whole run and after 5 s, taken at every plant step (no sample is
    /// kept: a long run's memory does not grow with it).
    pub tracking: [TrackingAccumulator; 2],
    /// States lost between received ones (realtime overflow), from sequence gaps.
    pub dropped_states: u64,
    /// Rows whose state or command had a NaN or infinite value: written as received, left
    /// out of the metrics (which would otherwise all be NaN).
    pub non_finite_rows: u64,
    /// Newest state seen.
    pub last_state: Option<VehicleState>,
    /// The row being built, reused: numbers only, so no field is ever quoted.
    row: Vec<u8>,
    /// Where the rows also go: `run.mcap` and the live view.
    pub flight: Option<FlightRecord>,
    /// The rows carry [`SENSED_HEADER`]'s columns.
    sensed: bool,
    /// `trajectory.csv`'s path (to cut a half-written row after a failed write).
    path: std::path::PathBuf,
    /// The first write that failed (a full disk): from then on rows are no longer written,
    /// but every sample still goes to the metrics.
    pub broken: Option<String>,
    /// Plant steps per CSV row and per row of `run.mcap`'s per-step channels (`[record]`).
    every: (u64, u64),
    /// Steps taken so far (recorded or not).
    steps: u64,
}

/// Cuts `path` after its last newline (a row half written when the disk filled up).
fn cut_after_last_row(path: &Path) -> std::io::Result<()> {
    use std::io::{Read as _, Seek as _, SeekFrom};
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(path)?;
    let meta = f.metadata()?;
    if !meta.is_file() {
        return Ok(()); // a device (such as /dev/full) has no rows to cut
    }
    let len = meta.len();
    let from = len.saturating_sub(1 << 16);
    f.seek(SeekFrom::Start(from))?;
    let mut tail = Vec::new();
    (&mut f).take(1 << 16).read_to_end(&mut tail)?;
    let keep = tail
        .iter()
        .rposition(|&b| b == b'\n')
        .map_or(from, |i| from + i as u64 + 1);
    if keep < len {
        f.set_len(keep)?;
    }
    Ok(())
}

/// ZYX roll, pitch, yaw of a `[w, x, y, z]` quaternion \[rad\].
fn rpy(q: &[f64; 4]) -> (f64, f64, f64) {
    let [w, x, y, z] = *q;
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    (roll, pitch, yaw)
}

impl Recorder {
    /// Creates `path` and writes the header; with `sensed`, the loops fly on a sensed state
    /// and the rows add what they were given ([`SENSED_HEADER`]).
    pub fn create(path: &Path, reference: ReferenceConfig, sensed: bool) -> Result<Self> {
        let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut out = BufWriter::with_capacity(1 << 16, file);
        let header = match sensed {
            true => format!("{HEADER},{SENSED_HEADER}\n"),
            false => format!("{HEADER}\n"),
        };
        out.write_all(header.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(Self {
            out,
            reference,
            pending: None,
            setpoints: VecDeque::new(),
            in_force: None,
            tracking: [
                TrackingAccumulator::from(0.0),
                TrackingAccumulator::from(5.0),
            ],
            dropped_states: 0,
            non_finite_rows: 0,
            last_state: None,
            row: Vec::with_capacity(1024),
            flight: None,
            sensed,
            path: path.to_path_buf(),
            broken: None,
            every: (1, 1),
            steps: 0,
        })
    }

    /// Records one step in `csv_every` to `trajectory.csv` and one in `mcap_every` to
    /// `run.mcap` (and the live view), starting with the first; the metrics keep every step.
    pub fn decimate(&mut self, csv_every: u64, mcap_every: u64) {
        self.every = (csv_every.max(1), mcap_every.max(1));
    }

    /// The decimation of `s`'s `[record]` (none without one).
    pub fn decimation_of<O, I>(s: &rig::config::Scenario<O, I>) -> (u64, u64) {
        let r = s.record.unwrap_or_default();
        let plant_hz = s.rates.plant_hz;
        (
            rig::config::RecordConfig::every(r.csv_rate_hz, plant_hz),
            rig::config::RecordConfig::every(r.mcap_rate_hz, plant_hz),
        )
    }

    /// Queues a received setpoint (they arrive in order).
    pub fn on_setpoint(&mut self, sp: AttitudeSetpoint) {
        self.setpoints.push_back(sp);
    }

    /// Takes the next state; writes the row of the previous one.
    pub fn on_state(&mut self, st: VehicleState) -> Result<()> {
        if let Some(prev) = self.pending.take() {
            self.dropped_states += st.stamp.seq.saturating_sub(prev.stamp.seq + 1);
            self.write_row(&prev, &st.applied_command_rad_s)?;
        }
        self.last_state = Some(st);
        self.pending = Some(st);
        Ok(())
    }

    /// Writes the last row and flushes.
    pub fn finish(&mut self) -> Result<()> {
        if let Some(last) = self.pending.take() {
            self.write_row(&last, &last.applied_command_rad_s)?;
        }
        self.flush_csv();
        Ok(())
    }

    /// Flushes what is written so far (so a crash of the supervisor loses little).
    pub fn flush(&mut self) -> Result<()> {
        self.flush_csv();
        if let Some(f) = &mut self.flight {
            f.flush()?;
        }
        Ok(())
    }

    /// The first write of `trajectory.csv` or `run.mcap` that failed, if one did.
    pub fn failed(&self) -> Option<&str> {
        self.broken
            .as_deref()
            .or_else(|| self.flight.as_ref().and_then(FlightRecord::failed))
    }

    fn flush_csv(&mut self) {
        if self.broken.is_none()
            && let Err(e) = self.out.flush()
        {
            self.fail(&e);
        }
    }

    /// A write of `trajectory.csv` failed: no row is written again, and the file is cut
    /// after its last whole row, so that what was recorded stays readable.
    fn fail(&mut self, e: &std::io::Error) {
        self.broken = Some(format!("writing {}: {e}", self.path.display()));
        let _ = cut_after_last_row(&self.path);
    }

    fn write_row(&mut self, st: &VehicleState, cmd: &[f64; 4]) -> Result<()> {
        while let Some(front) = self.setpoints.front() {
            if front.stamp.source_seq != NO_SEQ && front.stamp.source_seq > st.stamp.seq {
                break;
            }
            self.in_force = self.setpoints.pop_front();
        }
        let t = st.sim_time_ns as f64 * 1e-9;
        let r = self.reference.at(t);
        let (roll, pitch, yaw) = rpy(&st.attitude_wxyz);
        let sp_rpy = self.in_force.map(|sp| rpy(&sp.attitude_wxyz));
        let step = self.steps;
        self.steps += 1;
        let (csv_every, mcap_every) = self.every;
        if step.is_multiple_of(mcap_every)
            && let Some(f) = &mut self.flight
        {
            f.on_row(&Row {
                t_s: t,
                reference: &r,
                state: st,
                rpy: (roll, pitch, yaw),
                command_rad_s: cmd,
                setpoint: self.in_force.as_ref().zip(sp_rpy),
            });
        }
        // the row is formatted only when it is written (formatting is the recorder's cost)
        if step.is_multiple_of(csv_every) {
            let row = &mut self.row;
            row.clear();
            // Rust's shortest round-trip form (`Display`), as the file has always been written,
            // through Żmij (crate::number): the formatting was the recorder's largest cost
            let mut put = |v: &f64| {
                push_f64(row, *v);
                row.push(b',');
            };
            put(&t);
            r.position_m
                .iter()
                .chain(&r.velocity_m_s)
                .for_each(&mut put);
            st.position_m
                .iter()
                .chain(&st.velocity_m_s)
                .chain(&st.attitude_wxyz)
                .for_each(&mut put);
            [roll, pitch, yaw]
                .iter()
                .chain(&st.body_rates_rad_s)
                .chain(&st.rotor_speed_rad_s)
                .for_each(&mut put);
            cmd.iter().for_each(&mut put);
            match &self.in_force {
                Some(sp) => {
                    put(&sp.thrust_n);
                    sp.attitude_wxyz.iter().for_each(&mut put);
                    let (a, b, c) = sp_rpy.unwrap_or_else(|| rpy(&sp.attitude_wxyz));
                    [a, b, c].iter().for_each(&mut put);
                }
                None => (0..8).for_each(|_| put(&f64::NAN)),
            }
            st.wind_force_n.iter().for_each(&mut put);
            push_int(row, st.stamp.seq);
            row.push(b',');
            push_int(
                row,
                self.in_force.map_or(-1, |sp| sp.stamp.source_seq as i64),
            );
            if self.sensed {
                let s = &st.sensed;
                let (a, b, c) = rpy(&s.attitude_wxyz);
                for v in s
                    .position_m
                    .iter()
                    .chain(&s.velocity_m_s)
                    .chain(&[a, b, c])
                    .chain(&s.position_sigma_m)
                    .chain(&s.velocity_sigma_m_s)
                    .chain(&s.attitude_sigma_rad)
                {
                    row.push(b',');
                    push_f64(row, *v);
                }
            }
            row.push(b'\n');
            if self.broken.is_none()
                && let Err(e) = self.out.write_all(&self.row)
            {
                self.fail(&e);
            }
        }
        let e = [0, 1, 2].map(|i| st.position_m[i] - r.position_m[i]);
        if !e.iter().chain(cmd).all(|v| v.is_finite()) {
            self.non_finite_rows += 1;
            return Ok(());
        }
        let sample = TrackingSample {
            t_s: t,
            error_m: e,
            command_rad_s: *cmd,
        };
        for acc in &mut self.tracking {
            acc.add(&sample);
        }
        Ok(())
    }
}

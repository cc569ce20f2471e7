//! `summary.json` of a run as one serde type: written by `rig run`, read back by `rig report`
//! and `rig experiment`, so that a key the writer does not fill cannot be read by name.
//!
//! JSON writes a non-finite number as `null`; every float here reads `null` back as NaN.

use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Deserializer, Serialize};

use rig::config::Mode;
use rig::metrics::Tracking;
use rig::msg::{Percentiles, ProcessKind, ProcessStatus, phase};

/// Reads a float that JSON may have stored as `null` (NaN or infinite when written).
fn real<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The whole `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// The run ended without a failure.
    pub ok: bool,
    /// `run.name` of the scenario.
    pub scenario: String,
    /// Timing mode of the run.
    pub mode: Mode,
    /// Simulated time reached \[s\].
    #[serde(deserialize_with = "real")]
    pub duration_s: f64,
    /// `run.duration_s` \[s\].
    #[serde(deserialize_with = "real")]
    pub planned_duration_s: f64,
    /// Wall time from the first spawn to the end of the run \[s\].
    #[serde(deserialize_with = "real")]
    pub wall_s: f64,
    /// Of `wall_s`, the start-up: from the first spawn to START, every process ready \[s\]
    /// (0 if the run never started, and in summaries written before it was recorded).
    #[serde(default, deserialize_with = "real")]
    pub startup_s: f64,
    /// Simulated over wall time.
    #[serde(deserialize_with = "real")]
    pub realtime_factor: f64,
    /// iceoryx2 prefix of the run.
    pub iox_prefix: String,
    /// Loop rates of the scenario.
    pub rates_hz: RatesHz,
    /// Who flew: controller names of the loops that reported.
    pub controllers: Controllers,
    /// Wind on.
    pub wind: bool,
    /// Tracking metrics.
    pub tracking: TrackingSummary,
    /// Timing of every process and of the paths through them.
    pub timing: Timing,
    /// What the recorder wrote.
    pub recorder: RecorderSummary,
    /// The autopilot behind the bridge (px4-sim, px4-inner): its simulator link over the run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub autopilot: Option<AutopilotLink>,
    /// The remote host of a run across hosts (`[hosts]`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hosts: Option<HostLink>,
    /// Remarks of the supervisor (cleanup, pinning, files it could not read).
    pub notes: Vec<String>,
    /// Why the run failed; `null` if it did not.
    pub failure: Option<Failure>,
    /// Start of the realtime grid \[ns, CLOCK_MONOTONIC\] (0 if the run never started).
    pub epoch_ns: u64,
    /// Restarts of processes over the run.
    pub restarts: usize,
    /// The estimator's estimate against the truth (`[estimator] kind = "eskf"`): its
    /// `estimation.json` (position, velocity and attitude RMSE, mean NEES of each, what became
    /// of the fixes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimation: Option<serde_json::Value>,
}

impl Summary {
    /// Reads `dir/summary.json`.
    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join("summary.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
    }

    /// Writes `dir/summary.json`.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let path = dir.join("summary.json");
        std::fs::write(&path, serde_json::to_string_pretty(self)? + "\n")
            .with_context(|| format!("writing {}", path.display()))
    }
}

/// `rates_hz`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RatesHz {
    /// Plant \[Hz\].
    pub plant: u32,
    /// Inner loop \[Hz\].
    pub inner: u32,
    /// Outer loop \[Hz\].
    pub outer: u32,
}

/// `controllers`: absent where no process reported.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Controllers {
    /// Outer-loop controller.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outer: Option<String>,
    /// Inner-loop controller.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inner: Option<String>,
}

/// Per-axis values \[m\] or \[m²\].
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Axes {
    /// x.
    #[serde(deserialize_with = "real")]
    pub x: f64,
    /// y.
    #[serde(deserialize_with = "real")]
    pub y: f64,
    /// z.
    #[serde(deserialize_with = "real")]
    pub z: f64,
}

impl From<rig::metrics::Axes> for Axes {
    fn from(a: rig::metrics::Axes) -> Self {
        Self {
            x: a.x,
            y: a.y,
            z: a.z,
        }
    }
}

/// `tracking`: over the whole run and after 5 s (see [`rig::metrics::tracking`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackingSummary {
    /// Samples over the whole run.
    pub samples: usize,
    /// Mean signed error \[m\].
    pub mean_m: Axes,
    /// Mean absolute error \[m\].
    pub mae_m: Axes,
    /// Error variance \[m²\].
    pub variance_m2: Axes,
    /// RMS of the error norm \[m\].
    #[serde(deserialize_with = "real")]
    pub rmse_m: f64,
    /// Largest error norm \[m\].
    #[serde(deserialize_with = "real")]
    pub max_err_m: f64,
    /// Mean 1-norm of the rotor command \[rad/s\].
    #[serde(deserialize_with = "real")]
    pub control_effort_rad_s: f64,
    /// MAE after 5 s \[m\].
    pub mae_after_5s_m: Axes,
    /// RMSE after 5 s \[m\].
    #[serde(deserialize_with = "real")]
    pub rmse_after_5s_m: f64,
    /// Largest error norm after 5 s \[m\].
    #[serde(deserialize_with = "real")]
    pub max_err_after_5s_m: f64,
}

impl TrackingSummary {
    /// From the whole-run and the after-5 s statistics.
    pub fn new(all: &Tracking, late: &Tracking) -> Self {
        Self {
            samples: all.samples,
            mean_m: all.mean_m.into(),
            mae_m: all.mae_m.into(),
            variance_m2: all.variance_m2.into(),
            rmse_m: all.rmse_m,
            max_err_m: all.max_err_m,
            control_effort_rad_s: all.control_effort_rad_s,
            mae_after_5s_m: late.mae_m.into(),
            rmse_after_5s_m: late.rmse_m,
            max_err_after_5s_m: late.max_err_m,
        }
    }
}

/// A latency or duration distribution \[µs\].
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Pct {
    /// Recorded values.
    pub count: u64,
    /// Median.
    #[serde(deserialize_with = "real")]
    pub p50: f64,
    /// 90th percentile.
    #[serde(deserialize_with = "real")]
    pub p90: f64,
    /// 99th percentile.
    #[serde(deserialize_with = "real")]
    pub p99: f64,
    /// 99.9th percentile.
    #[serde(deserialize_with = "real")]
    pub p999: f64,
    /// Maximum.
    #[serde(deserialize_with = "real")]
    pub max: f64,
}

impl From<&Percentiles> for Pct {
    fn from(p: &Percentiles) -> Self {
        let us = |ns: u64| ns as f64 / 1000.0;
        Self {
            count: p.count,
            p50: us(p.p50_ns),
            p90: us(p.p90_ns),
            p99: us(p.p99_ns),
            p999: us(p.p999_ns),
            max: us(p.max_ns),
        }
    }
}

/// A process's last reported phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    /// Connected, waiting for START.
    Ready,
    /// Cycling.
    Running,
    /// Finished normally.
    Finished,
    /// Stopped on an error.
    Failed,
    /// A phase code this supervisor does not know.
    Unknown,
    /// No report arrived.
    #[serde(rename = "never reported")]
    NeverReported,
}

impl Phase {
    /// From a [`phase`] code.
    pub fn from_code(code: u32) -> Self {
        match code {
            phase::READY => Phase::Ready,
            phase::RUNNING => Phase::Running,
            phase::FINISHED => Phase::Finished,
            phase::FAILED => Phase::Failed,
            _ => Phase::Unknown,
        }
    }
}

/// One restart of a process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RestartRecord {
    /// Simulated time of the failure \[s\].
    #[serde(deserialize_with = "real")]
    pub sim_time_s: f64,
    /// Wall time since the first spawn \[s\].
    #[serde(deserialize_with = "real")]
    pub wall_s: f64,
    /// What failed.
    pub cause: String,
    /// PID of the failed instance.
    pub old_pid: u32,
    /// PID of the new one.
    pub new_pid: u32,
    /// How long the new instance took to report READY \[ms\]; absent if it never did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ready_after_ms: Option<f64>,
}

/// One process's timing. After restarts the counters are totals over every instance (an
/// earlier instance's as of its last report); the distributions are the last instance's.
/// A process that never reported has only `phase` and `restarts`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProcessTiming {
    /// Last reported phase.
    pub phase: Phase,
    /// Cycles run.
    #[serde(default)]
    pub cycles: u64,
    /// Cycles that missed their deadline.
    #[serde(default)]
    pub deadline_misses: u64,
    /// Of those, late starts.
    #[serde(default)]
    pub late_starts: u64,
    /// Of those, skipped cycles.
    #[serde(default)]
    pub skipped_cycles: u64,
    /// Numerical fallbacks (for the bridge: autopilot answers that did not come).
    #[serde(default)]
    pub fallbacks: u64,
    /// Non-finite inputs or outputs.
    #[serde(default)]
    pub non_finite: u64,
    /// Cycles in a failsafe.
    #[serde(default)]
    pub failsafe_cycles: u64,
    /// Compute time per cycle \[µs\].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub compute_us: Option<Pct>,
    /// Start lateness \[µs\].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lateness_us: Option<Pct>,
    /// Age of the newest input \[µs\].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input_age_us: Option<Pct>,
    /// Hop latency of the main input \[µs\].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hop_latency_us: Option<Pct>,
    /// Hop latency of the attitude setpoints (inner loop) \[µs\].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub setpoint_hop_latency_us: Option<Pct>,
    /// Restarts of this process.
    #[serde(default)]
    pub restarts: Vec<RestartRecord>,
}

impl ProcessTiming {
    /// From the last status of the current instance (`None`: never reported), the last status
    /// of each earlier instance, and the restarts.
    pub fn new(
        status: Option<&ProcessStatus>,
        earlier: &[ProcessStatus],
        restarts: &[RestartRecord],
    ) -> Self {
        let Some(s) = status else {
            return Self {
                phase: Phase::NeverReported,
                cycles: 0,
                deadline_misses: 0,
                late_starts: 0,
                skipped_cycles: 0,
                fallbacks: 0,
                non_finite: 0,
                failsafe_cycles: 0,
                compute_us: None,
                lateness_us: None,
                input_age_us: None,
                hop_latency_us: None,
                setpoint_hop_latency_us: None,
                restarts: restarts.to_vec(),
            };
        };
        let total = |f: fn(&ProcessStatus) -> u64| f(s) + earlier.iter().map(f).sum::<u64>();
        let secondary = (s.hop_secondary.count > 0).then(|| Pct::from(&s.hop_secondary));
        Self {
            phase: Phase::from_code(s.phase),
            cycles: total(|s| s.cycles),
            deadline_misses: total(|s| s.deadline_misses),
            late_starts: total(|s| s.late_starts),
            skipped_cycles: total(|s| s.skipped_cycles),
            fallbacks: total(|s| s.fallbacks),
            non_finite: total(|s| s.non_finite),
            failsafe_cycles: total(|s| s.failsafe_cycles),
            compute_us: Some((&s.compute).into()),
            lateness_us: Some((&s.lateness).into()),
            input_age_us: Some((&s.input_age).into()),
            hop_latency_us: Some((&s.hop).into()),
            setpoint_hop_latency_us: secondary,
            restarts: restarts.to_vec(),
        }
    }
}

/// `timing`: one entry per process of the run, and the plant's end-to-end paths.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// The plant.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plant: Option<ProcessTiming>,
    /// The inner loop.
    #[serde(
        rename = "inner-loop",
        default,
        skip_serializing_if = "Option::is_none"
    )]
    pub inner_loop: Option<ProcessTiming>,
    /// The outer loop.
    #[serde(
        rename = "outer-loop",
        default,
        skip_serializing_if = "Option::is_none"
    )]
    pub outer_loop: Option<ProcessTiming>,
    /// The bridge.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bridge: Option<ProcessTiming>,
    /// The estimator.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimator: Option<ProcessTiming>,
    /// State published → motor command at the plant, through the inner loop \[µs\].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub e2e_latency_us: Option<Pct>,
    /// State published → motor command at the plant, through the outer and inner loops \[µs\].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub e2e_outer_latency_us: Option<Pct>,
}

impl Timing {
    /// The slot of a process.
    pub fn slot(&mut self, kind: ProcessKind) -> &mut Option<ProcessTiming> {
        match kind {
            ProcessKind::Plant => &mut self.plant,
            ProcessKind::Inner => &mut self.inner_loop,
            ProcessKind::Outer => &mut self.outer_loop,
            ProcessKind::Bridge => &mut self.bridge,
            ProcessKind::Estimator => &mut self.estimator,
        }
    }

    /// A process's timing, if it was part of the run.
    pub fn get(&self, kind: ProcessKind) -> Option<&ProcessTiming> {
        match kind {
            ProcessKind::Plant => self.plant.as_ref(),
            ProcessKind::Inner => self.inner_loop.as_ref(),
            ProcessKind::Outer => self.outer_loop.as_ref(),
            ProcessKind::Bridge => self.bridge.as_ref(),
            ProcessKind::Estimator => self.estimator.as_ref(),
        }
    }
}

/// `recorder`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RecorderSummary {
    /// Plant steps recorded: the rows of `trajectory.csv` (one in `plant_hz / csv_rate_hz` of
    /// them with a `[record]` rate).
    pub rows: u64,
    /// States lost (sequence gaps).
    pub dropped_states: u64,
    /// Rows with a non-finite value.
    pub non_finite_rows: u64,
    /// Cycle records in `run.mcap`, per process.
    #[serde(default)]
    pub timing_records: std::collections::BTreeMap<String, u64>,
    /// Batches of cycle records lost (realtime: the supervisor fell behind), from gaps.
    #[serde(default)]
    pub timing_batches_lost: u64,
    /// The live Foxglove server's clients, if one ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub live: Option<crate::flight_record::LiveStats>,
}

/// `hosts`: the remote host of the run and its link, as the supervisor saw them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HostLink {
    /// Its name.
    pub name: String,
    /// Its Zenoh endpoint.
    pub address: String,
    /// The processes it ran.
    pub processes: Vec<String>,
    /// Its CLOCK_MONOTONIC minus the supervisor's \[ns\] (0: the same clock).
    pub clock_offset_ns: i64,
    /// The shortest handshake round trip \[µs\].
    pub handshake_rtt_us: f64,
    /// The host was lost during the run.
    pub lost: bool,
    /// Wake-ups of the supervisor's end of the link.
    pub link_wakeups: u64,
    /// Failed `discover` / `propagate` calls there.
    pub link_errors: u64,
}

/// `autopilot`: the simulator link to the autopilot (PX4) as the bridge counted it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AutopilotLink {
    /// Times the autopilot connected.
    pub connects: u64,
    /// Times its link was lost (closed, reset).
    pub disconnects: u64,
    /// Lockstep answers that did not come in time after it had started answering.
    pub answer_timeouts: u64,
    /// It was lost at least once (a disconnect or a missed answer).
    pub lost: bool,
    /// It was connected when the run ended.
    pub connected_at_end: bool,
    /// What the scenario allows (`supervision.autopilot.on_loss`).
    pub on_loss: rig::config::OnAutopilotLoss,
}

/// `failure`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Failure {
    /// The process (or processes, comma-separated, or `supervisor`) that failed.
    pub process: String,
    /// What happened, with the last log lines where there are some.
    pub cause: String,
    /// Simulated time when the run ended \[s\].
    #[serde(deserialize_with = "real")]
    pub sim_time_s: f64,
    /// Wall time from the first spawn until the supervisor saw it \[s\].
    #[serde(deserialize_with = "real")]
    pub detected_after_start_s: f64,
    /// When the supervisor saw it \[ms since the Unix epoch\].
    pub detected_unix_ms: u64,
    /// Wall time from then until every process on this computer had stopped and been
    /// reaped \[s\] (`None`: not known, as in files written before it was kept).
    #[serde(default)]
    pub stopped_after_s: Option<f64>,
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn nan_written_as_null_reads_back_as_nan() {
        let p = Pct {
            count: 1,
            p50: f64::NAN,
            ..Pct::default()
        };
        let text = serde_json::to_string(&p).unwrap();
        assert!(text.contains("\"p50\":null"), "{text}");
        let back: Pct = serde_json::from_str(&text).unwrap();
        assert!(back.p50.is_nan() && back.count == 1);
    }

    #[test]
    fn a_process_that_never_reported_keeps_the_old_shape() {
        let t = ProcessTiming::new(None, &[], &[]);
        let v = serde_json::to_value(&t).unwrap();
        assert_eq!(v["phase"], "never reported");
        assert!(v.get("compute_us").is_none());
        let back: ProcessTiming = serde_json::from_value(v).unwrap();
        assert_eq!(back, t);
    }
}

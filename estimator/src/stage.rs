//! The estimator as a rig stage ([`rig::stage::Stage`]): every plant state in, the vehicle's
//! sensors sampled from it, the filter stepped, the state with the estimate in place of the
//! kinematics out (on [`rig::ipc::names::ESTIMATE`], which the loops read in place of the
//! plant's states). The timing, the waits and the ports are the executor's in `rig`.
//!
//! The sensors are sampled here, from the truth of each plant state, and not in the plant:
//! the plant's state carries everything they measure, the models are pure and seeded, and
//! so the measurements are the same wherever they are computed. The accelerometer measures
//! the mean acceleration over the step, `(v_k − v_{k−1}) / Δt`, and the gyro the mean rate, as
//! a delta-velocity / delta-angle IMU does.

use std::collections::VecDeque;
use std::path::Path;

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::Serialize;

use rig::config::{AidingSensor, EstimatorSection, Outage, Scenario};
use rig::estimation::{BARO_RATE_HZ, MAG_RATE_HZ};
use rig::msg::{Sensed, VehicleState, state_flags};
use rig::stage::{Counts, Cycle, Stage};
use rig::stats::CycleStats;
use sensors::baro::PX4_SITL_HOME_ALTITUDE_M;
use sensors::{Barometer, FixSample, Imu, Magnetometer, PositionFix, Stream, Truth};

use crate::config::{BaroFilter, MagFilter};
use crate::{Eskf, EstimatorConfig, FuseStatus, Nominal};

/// The estimator of one run.
#[derive(Debug)]
pub struct EstimatorStage {
    imu: Imu,
    fix: PositionFix,
    /// The barometer and the time of its next sample, ns, if the filter fuses one.
    baro: Option<(Barometer, u64)>,
    /// The magnetometer, its calibration (the hard-iron bias taken off its samples, body FLU,
    /// gauss: the bias it reads, up to `mag_calibration_error_gauss`) and the time of its next
    /// sample, ns, if the filter fuses one.
    mag: Option<(Magnetometer, Vector3<f64>, u64)>,
    filter: Eskf,
    /// The spans over which a sensor's samples are lost (`[[estimator.outages]]`).
    outages: Vec<Outage>,
    /// Simulated time, velocity and body rates of the previous state.
    last: Option<(u64, Vector3<f64>, Vector3<f64>)>,
    counts: Counts,
    score: Score,
    /// The truths since the filter's delayed horizon, oldest first: its NEES is scored
    /// against the truth of the horizon's time.
    truths: VecDeque<Truth>,
}

/// How the estimate compared with the truth over the run (`estimation.json`).
#[derive(Debug, Clone, Default, Serialize)]
pub struct Score {
    /// Plant states the filter estimated.
    pub samples: u64,
    /// Position RMSE, m.
    pub position_rmse_m: f64,
    /// Velocity RMSE, m/s.
    pub velocity_rmse_m_s: f64,
    /// Attitude RMSE (angle of the error rotation), rad.
    pub attitude_rmse_rad: f64,
    /// Mean NEES of position, velocity and attitude (3 degrees of freedom each).
    pub mean_nees: [f64; 3],
    /// Fixes fused, too old, from the future, rejected, and resets of the filter to a fix.
    pub fixes: [u64; 5],
    /// Barometer samples fused, rejected, and not fused (before the horizon or the start),
    /// and restarts of its offset after refused samples (`eskf::BARO_RESTART_AFTER_NS`).
    pub baro_samples: [u64; 4],
    /// Magnetometer samples fused, rejected, and not fused.
    pub mag_samples: [u64; 3],
    /// Samples lost to `[[estimator.outages]]`: fixes, barometer, magnetometer.
    pub lost_samples: [u64; 3],
    #[serde(skip)]
    sums: [f64; 6],
    #[serde(skip)]
    nees_samples: u64,
}

impl Score {
    /// Scores the estimate the loops get against the truth of its time.
    fn add(&mut self, est: &crate::Estimate, truth: &Truth) {
        let n = &est.nominal;
        let dp = (n.position_m - truth.position_m).norm_squared();
        let dv = (n.velocity_m_s - truth.velocity_m_s).norm_squared();
        let dq = (n.attitude.inverse() * truth.attitude).angle().powi(2);
        self.samples += 1;
        for (s, v) in self.sums.iter_mut().zip([dp, dv, dq]) {
            *s += v;
        }
        let k = self.samples as f64;
        self.position_rmse_m = (self.sums[0] / k).sqrt();
        self.velocity_rmse_m_s = (self.sums[1] / k).sqrt();
        self.attitude_rmse_rad = (self.sums[2] / k).sqrt();
    }

    /// Scores the filter's consistency: its estimate at the delayed horizon (state and
    /// covariance) against the truth of that time.
    fn add_nees(&mut self, delayed: &crate::Estimate, truth: &Truth) {
        if let Some(nees) = delayed.nees(&truth.position_m, &truth.velocity_m_s, &truth.attitude) {
            self.nees_samples += 1;
            for (s, v) in self.sums[3..].iter_mut().zip(nees) {
                *s += v;
            }
        }
        let m = self.nees_samples.max(1) as f64;
        self.mean_nees = [self.sums[3] / m, self.sums[4] / m, self.sums[5] / m];
    }

    fn fix(&mut self, status: FuseStatus) {
        let i = match status {
            FuseStatus::Fused => 0,
            FuseStatus::TooOld => 1,
            FuseStatus::FromTheFuture => 2,
            FuseStatus::Rejected => 3,
            FuseStatus::Reset => 4,
        };
        self.fixes[i] += 1;
    }
}

impl EstimatorStage {
    /// The estimator of scenario `s` with its `[estimator]` (`None` without one).
    pub fn new<O, I>(s: &Scenario<O, I>) -> Option<Self> {
        let section: &EstimatorSection = s.estimator.as_ref()?;
        let (imu_cfg, fix_cfg) = (section.imu_config(), section.fix_config());
        let (baro_cfg, mag_cfg) = (section.baro_config(), section.mag_config());
        let g = s.vehicle.gravity_m_s2;
        let i = &s.initial;
        let [roll, pitch, yaw] = i.attitude_rpy_deg.map(f64::to_radians);
        // the vehicle starts where the scenario puts it: on its pad, known to the filter's σ
        let start = Nominal {
            position_m: Vector3::from(i.position_m),
            velocity_m_s: Vector3::from(i.velocity_m_s),
            attitude: UnitQuaternion::from_euler_angles(roll, pitch, yaw),
            accel_bias_m_s2: Vector3::zeros(),
            gyro_bias_rad_s: Vector3::zeros(),
            fix_error_m: Vector3::zeros(),
            baro_offset_m: 0.0,
            mag_bias_gauss: Vector3::zeros(),
        };
        let baro_filter = baro_cfg.map(|b| BaroFilter::for_sensor(&b, PX4_SITL_HOME_ALTITUDE_M));
        let baro = baro_cfg.map(|b| {
            let seed = Stream::Baro.seed(section.seed);
            (Barometer::new(&b, PX4_SITL_HOME_ALTITUDE_M, seed), 0)
        });
        let calibration_error = section.mag_calibration_error_gauss;
        let mag_filter =
            mag_cfg.map(|m| MagFilter::for_sensor(&m, f64::from(MAG_RATE_HZ), calibration_error));
        let mag = mag_cfg.map(|m| {
            let seed = Stream::Mag.seed(section.seed);
            let calibration_seed = Stream::MagCalibration.seed(section.seed);
            let calibration = sensors::mag::calibration(&m, calibration_error, calibration_seed);
            (Magnetometer::new(&m, seed), calibration, 0)
        });
        let filter_cfg = EstimatorConfig::for_sensors(&imu_cfg, &fix_cfg, baro_filter, mag_filter);
        Some(Self {
            imu: Imu::new(&imu_cfg, g, Stream::Imu.seed(section.seed)),
            fix: PositionFix::new(&fix_cfg, Stream::Fix.seed(section.seed)),
            baro,
            mag,
            filter: Eskf::new(&filter_cfg, g, start),
            outages: section.outages.clone(),
            last: None,
            counts: Counts::default(),
            score: Score::default(),
            truths: VecDeque::new(),
        })
    }

    /// Keeps `truth` and scores the filter's delayed estimate against the truth of its time,
    /// once per time the horizon reaches (it stays on a fix's time for a sample).
    fn score_consistency(&mut self, truth: Truth) {
        self.truths.push_back(truth);
        let delayed = self.filter.delayed();
        while self
            .truths
            .front()
            .is_some_and(|t| t.time_ns < delayed.time_ns)
        {
            self.truths.pop_front();
        }
        if self
            .truths
            .front()
            .is_some_and(|t| t.time_ns == delayed.time_ns)
            && let Some(t) = self.truths.pop_front()
        {
            self.score.add_nees(&delayed, &t);
        }
    }

    /// The comparison with the truth so far.
    pub fn score(&self) -> &Score {
        &self.score
    }

    /// One plant state: the sensors sampled from its truth, the filter stepped; returns the
    /// state with the estimate as what the loops sense.
    pub fn estimate(&mut self, state: &VehicleState) -> VehicleState {
        let t_ns = state.sim_time_ns;
        let v = Vector3::from(state.velocity_m_s);
        let w = Vector3::from(state.body_rates_rad_s);
        // what a delta-velocity / delta-angle IMU integrates over the step: the mean
        // acceleration and (to second order) the mean rate
        let (dt_s, accel, rate) = match self.last {
            Some((t0, v0, w0)) if t_ns > t0 => {
                let dt = (t_ns - t0) as f64 * 1e-9;
                (dt, (v - v0) / dt, 0.5 * (w + w0))
            }
            _ => (0.0, Vector3::zeros(), w),
        };
        let [qw, qx, qy, qz] = state.attitude_wxyz;
        let truth = Truth {
            time_ns: t_ns,
            position_m: Vector3::from(state.position_m),
            velocity_m_s: v,
            accel_m_s2: accel,
            attitude: UnitQuaternion::from_quaternion(Quaternion::new(qw, qx, qy, qz)),
            body_rates_rad_s: rate,
        };
        let finite = state
            .position_m
            .iter()
            .chain(&state.velocity_m_s)
            .chain(&state.attitude_wxyz)
            .chain(&state.body_rates_rad_s)
            .all(|x| x.is_finite());
        if finite {
            self.last = Some((t_ns, v, w));
            // the first sample only starts the IMU's clock
            let sample = self.imu.sample(&truth, dt_s.max(1e-6));
            if !self.filter.predict(&sample) && dt_s > 0.0 {
                self.counts.non_finite += 1;
            }
            // every sensor measures on its own grid whether or not an outage loses the
            // sample (so that its noise is the same as without the outage)
            let outages = &self.outages;
            let mut lost = [0; 3]; // in AidingSensor's order
            let mut delivered = |sensor: AidingSensor, t_ns: u64| {
                let gone = Outage::loses(outages, sensor, t_ns);
                lost[sensor as usize] += u64::from(gone);
                !gone
            };
            let fix: Option<FixSample> = self.fix.step(&truth);
            if let Some(fix) = fix.filter(|f| delivered(AidingSensor::Fix, f.measured_ns)) {
                let status = self.filter.fuse(&fix);
                self.score.fix(status);
                if !matches!(status, FuseStatus::Fused) {
                    self.counts.fallbacks += 1;
                }
            }
            // the barometer on its own grid, BARO_RATE_HZ from the first state on
            if let Some((baro, next_ns)) = &mut self.baro
                && t_ns >= *next_ns
            {
                let b = baro.sample(&truth);
                if delivered(AidingSensor::Baro, b.time_ns) {
                    self.filter.push_baro(&b);
                }
                let period_ns = 1_000_000_000 / u64::from(BARO_RATE_HZ);
                *next_ns = (t_ns / period_ns + 1) * period_ns;
            }
            // the magnetometer on its own grid, its hard-iron bias taken off as calibrated (up
            // to the calibration's error)
            if let Some((mag, calibration, next_ns)) = &mut self.mag
                && t_ns >= *next_ns
            {
                let period_ns = 1_000_000_000 / u64::from(MAG_RATE_HZ);
                let mut m = mag.sample(&truth, period_ns as f64 * 1e-9);
                m.field_gauss -= *calibration;
                if delivered(AidingSensor::Mag, m.time_ns) {
                    self.filter.push_mag(&m);
                }
                *next_ns = (t_ns / period_ns + 1) * period_ns;
            }
            for (total, n) in self.score.lost_samples.iter_mut().zip(lost) {
                *total += n;
            }
            let c = self.filter.baro_counts();
            self.score.baro_samples = [c.fused, c.rejected, c.not_fused, c.restarts];
            let c = self.filter.mag_counts();
            self.score.mag_samples = [c.fused, c.rejected, c.not_fused];
        } else {
            // a state the plant could not compute: the filter goes on from what it had
            self.counts.non_finite += 1;
        }
        let est = self.filter.estimate();
        if finite {
            self.score.add(&est, &truth);
            self.score_consistency(truth);
        }
        let n = &est.nominal;
        let q = n.attitude.quaternion();
        // the estimate goes out with its uncertainty: the covariance's diagonal, as σ
        let sigma = |first: usize| {
            [0, 1, 2].map(|i| est.covariance[(first + i, first + i)].max(0.0).sqrt())
        };
        VehicleState {
            sensed: Sensed {
                position_m: n.position_m.into(),
                velocity_m_s: n.velocity_m_s.into(),
                attitude_wxyz: [q.w, q.i, q.j, q.k],
                body_rates_rad_s: est.body_rates_rad_s.into(),
                position_sigma_m: sigma(0),
                velocity_sigma_m_s: sigma(3),
                attitude_sigma_rad: sigma(6),
            },
            flags: state.flags | state_flags::SENSED,
            ..*state
        }
    }
}

impl Stage for EstimatorStage {
    type Output = VehicleState;

    fn variant(&self) -> u32 {
        0
    }

    fn step(&mut self, cycle: &Cycle, _stats: &mut CycleStats) -> Option<VehicleState> {
        Some(self.estimate(&cycle.state))
    }

    fn end_of_run(&mut self, state: &VehicleState) -> Option<VehicleState> {
        Some(self.estimate(state))
    }

    fn counts(&self) -> Counts {
        self.counts
    }

    fn stop(&mut self, run_dir: &Path) -> std::io::Result<()> {
        let text = serde_json::to_string_pretty(&self.score).map_err(std::io::Error::other)?;
        std::fs::write(run_dir.join("estimation.json"), text)
    }
}

//! `rig bench estimator`: what the estimator stage costs per IMU sample, measured in-process on
//! the stage the `estimator` process runs (sensor sampling, the filter's prediction, a fix's
//! delayed fusion where one arrives, and the scoring against the truth), flying a circle that
//! climbs and turns about every axis. p50 / p99 / max per sample, and of the samples that
//! fused a fix, for the mocap and the gnss profile; printed and written as JSON.

use std::time::Instant;

use anyhow::{Result, anyhow};
use nalgebra::{UnitQuaternion, Vector3};
use serde_json::{Value, json};

use estimator::stage::EstimatorStage;
use rig::config::{EstimatorKind, EstimatorSection};
use rig::msg::{NO_SEQ, Sensed, Stamp, VehicleState};
use rig::stats::NsHistogram;
use sensors::FixProfile;

/// The flown truth at `t` \[s\]: a 3 m circle at 0.5 rad/s with a bobbing height, the body
/// turning at a constant rate about a tilted axis.
fn circling(
    t: f64,
) -> (
    Vector3<f64>,
    Vector3<f64>,
    UnitQuaternion<f64>,
    Vector3<f64>,
) {
    let (r, w) = (3.0, 0.5);
    let (s, c) = (w * t).sin_cos();
    let (sz, cz) = (0.8 * t).sin_cos();
    let rate = Vector3::new(0.05, -0.08, 0.2);
    (
        Vector3::new(r * c, r * s, 2.0 + 0.5 * sz),
        Vector3::new(-r * w * s, r * w * c, 0.4 * cz),
        UnitQuaternion::from_scaled_axis(rate * t),
        rate,
    )
}

/// The plant state of step `k` at `dt_ns` per step.
fn state(k: u64, dt_ns: u64) -> VehicleState {
    let (p, v, q, w) = circling((k * dt_ns) as f64 * 1e-9);
    let q = q.quaternion();
    VehicleState {
        stamp: Stamp::unsourced(k, 0),
        sim_time_ns: k * dt_ns,
        position_m: p.into(),
        velocity_m_s: v.into(),
        attitude_wxyz: [q.w, q.i, q.j, q.k],
        body_rates_rad_s: w.into(),
        rotor_speed_rad_s: [300.0; 4],
        applied_command_rad_s: [300.0; 4],
        applied_command_seq: NO_SEQ,
        wind_force_n: [0.0; 3],
        sensed: Sensed::default(),
        flags: 0,
        reserved: 0,
    }
}

/// The benchmark: `seconds` of flight at the embedded scenario's plant rate, per profile.
pub fn estimator(seconds: f64) -> Result<Value> {
    let (mut s, _, _) = supervisor::run::load_scenario(None, &[])?;
    let dt_ns = s.rates.plant_period_ns();
    let steps = (seconds * 1e9 / dt_ns as f64) as u64;
    // the filter starts where the flight does
    let (p0, v0, q0, _) = circling(0.0);
    let (roll, pitch, yaw) = q0.euler_angles();
    s.initial.position_m = p0.into();
    s.initial.velocity_m_s = v0.into();
    s.initial.attitude_rpy_deg = [roll, pitch, yaw].map(f64::to_degrees);
    println!(
        "estimator stage, per IMU sample ({} samples at {} Hz per profile):",
        steps + 1,
        s.rates.plant_hz
    );
    println!(
        "{:<8} {:>9} {:>9} {:>9}   {:>13} {:>13}   {:>6} {:>9}",
        "fix", "p50", "p99", "max", "with fix p50", "with fix p99", "fixes", "RMSE"
    );
    let mut doc = serde_json::Map::new();
    for fix in [FixProfile::Mocap, FixProfile::Gnss] {
        s.estimator = Some(EstimatorSection {
            kind: EstimatorKind::Eskf,
            seed: 1,
            fix,
            fix_override: None,
            imu_override: None,
            baro: true,
            baro_override: None,
            mag: true,
            mag_override: None,
            mag_calibration_error_gauss: 0.0,
            outages: Vec::new(),
        });
        let mut stage =
            EstimatorStage::new(&s).ok_or_else(|| anyhow!("the scenario has no [estimator]"))?;
        let (mut all, mut with_fix) = (NsHistogram::new(), NsHistogram::new());
        for k in 0..=steps {
            let st = state(k, dt_ns);
            let fixes: u64 = stage.score().fixes.iter().sum();
            let t0 = Instant::now();
            std::hint::black_box(stage.estimate(&st));
            let ns = t0.elapsed().as_nanos() as u64;
            all.record(ns);
            if stage.score().fixes.iter().sum::<u64>() > fixes {
                with_fix.record(ns);
            }
        }
        let (a, f) = (all.percentiles(), with_fix.percentiles());
        let us = |ns: u64| ns as f64 * 1e-3;
        let name = match fix {
            FixProfile::Mocap => "mocap",
            FixProfile::Gnss => "gnss",
        };
        let score = stage.score();
        println!(
            "{name:<8} {:>6.2} µs {:>6.2} µs {:>6.2} µs   {:>10.2} µs {:>10.2} µs   {:>6} {:>7.4} m",
            us(a.p50_ns),
            us(a.p99_ns),
            us(a.max_ns),
            us(f.p50_ns),
            us(f.p99_ns),
            f.count,
            score.position_rmse_m
        );
        doc.insert(
            name.to_owned(),
            json!({
                "samples": a.count,
                "p50_us": us(a.p50_ns),
                "p99_us": us(a.p99_ns),
                "max_us": us(a.max_ns),
                "with_fix": { "samples": f.count, "p50_us": us(f.p50_ns), "p99_us": us(f.p99_ns) },
                "position_rmse_m": score.position_rmse_m,
                "fixes": score.fixes,
            }),
        );
    }
    Ok(Value::Object(doc))
}

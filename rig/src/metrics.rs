//! Tracking metrics of a run as the paper defines them (eq. 59–64), plus the signed mean and
//! variance its Tables 2 and 4 report.

use serde::Serialize;

/// One sample of the tracked quantities.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingSample {
    /// Simulated time \[s\].
    pub t_s: f64,
    /// Position error `p − p_ref` \[m\].
    pub error_m: [f64; 3],
    /// Actuator command (rotor speeds) \[rad/s\].
    pub command_rad_s: [f64; 4],
}

/// Per-axis statistics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Axes {
    /// x axis.
    pub x: f64,
    /// y axis.
    pub y: f64,
    /// z axis.
    pub z: f64,
}

impl Axes {
    fn from(a: [f64; 3]) -> Self {
        Self {
            x: a[0],
            y: a[1],
            z: a[2],
        }
    }
}

/// Tracking statistics over a window of samples.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Tracking {
    /// Samples in the window.
    pub samples: usize,
    /// Mean signed error per axis \[m\].
    pub mean_m: Axes,
    /// Mean absolute error per axis, eq. (59)–(61) \[m\].
    pub mae_m: Axes,
    /// Error variance per axis (population) \[m²\].
    pub variance_m2: Axes,
    /// Root mean square of the 3-D error norm, eq. (63) \[m\].
    pub rmse_m: f64,
    /// Largest 3-D error norm, eq. (62) \[m\].
    pub max_err_m: f64,
    /// Mean 1-norm of the rotor speed command, eq. (64) \[rad/s\].
    pub control_effort_rad_s: f64,
}

/// Statistics of the samples with `t_s >= from_s`.
pub fn tracking(samples: &[TrackingSample], from_s: f64) -> Tracking {
    let window: Vec<&TrackingSample> = samples.iter().filter(|s| s.t_s >= from_s).collect();
    let n = window.len();
    if n == 0 {
        return Tracking::default();
    }
    let nf = n as f64;
    let mut mean = [0.0; 3];
    let mut mae = [0.0; 3];
    let mut sq_norm = 0.0;
    let mut max_norm: f64 = 0.0;
    let mut effort = 0.0;
    for s in &window {
        for i in 0..3 {
            mean[i] += s.error_m[i];
            mae[i] += s.error_m[i].abs();
        }
        let e2: f64 = s.error_m.iter().map(|e| e * e).sum();
        sq_norm += e2;
        max_norm = max_norm.max(e2.sqrt());
        effort += s.command_rad_s.iter().map(|u| u.abs()).sum::<f64>();
    }
    for i in 0..3 {
        mean[i] /= nf;
        mae[i] /= nf;
    }
    let mut var = [0.0; 3];
    for s in &window {
        for i in 0..3 {
            var[i] += (s.error_m[i] - mean[i]).powi(2);
        }
    }
    for v in &mut var {
        *v /= nf;
    }
    Tracking {
        samples: n,
        mean_m: Axes::from(mean),
        mae_m: Axes::from(mae),
        variance_m2: Axes::from(var),
        rmse_m: (sq_norm / nf).sqrt(),
        max_err_m: max_norm,
        control_effort_rad_s: effort / nf,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_match_hand_computed_values() {
        // Errors (x, y, z): (1, 0, 0), (-1, 2, 0), (0, 0, 2) at t = 0, 1, 2.
        let s = |t, e, u| TrackingSample {
            t_s: t,
            error_m: e,
            command_rad_s: u,
        };
        let samples = [
            s(0.0, [1.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0]),
            s(1.0, [-1.0, 2.0, 0.0], [2.0, -2.0, 2.0, 2.0]),
            s(2.0, [0.0, 0.0, 2.0], [0.0, 0.0, 0.0, 3.0]),
        ];
        let m = tracking(&samples, 0.0);
        assert_eq!(m.samples, 3);
        assert!((m.mean_m.x - 0.0).abs() < 1e-15);
        assert!((m.mean_m.y - 2.0 / 3.0).abs() < 1e-15);
        assert!((m.mae_m.x - 2.0 / 3.0).abs() < 1e-15);
        assert!((m.mae_m.z - 2.0 / 3.0).abs() < 1e-15);
        // var x = (1 + 1 + 0)/3; var y = ((−2/3)² + (4/3)² + (−2/3)²)/3 = 8/9.
        assert!((m.variance_m2.x - 2.0 / 3.0).abs() < 1e-15);
        assert!((m.variance_m2.y - 8.0 / 9.0).abs() < 1e-15);
        // |e|² = 1, 5, 4 → RMSE = √(10/3), max = √5.
        assert!((m.rmse_m - (10.0f64 / 3.0).sqrt()).abs() < 1e-15);
        assert!((m.max_err_m - 5.0f64.sqrt()).abs() < 1e-15);
        // ‖u‖₁ = 4, 8, 3 → mean 5.
        assert!((m.control_effort_rad_s - 5.0).abs() < 1e-15);
        // Window from t = 1 s.
        let late = tracking(&samples, 1.0);
        assert_eq!(late.samples, 2);
        assert!((late.mae_m.y - 1.0).abs() < 1e-15);
    }
}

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
    let mut acc = TrackingAccumulator::from(from_s);
    for s in samples {
        acc.add(s);
    }
    acc.tracking()
}

/// The statistics of [`tracking`], taken sample by sample in constant memory, so that a run
/// of any length keeps none of its samples: sums for the mean, the absolute error, the RMSE
/// and the effort, and Welford's update for the variance (one pass, as stable as two).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TrackingAccumulator {
    from_s: f64,
    n: usize,
    sum: [f64; 3],
    abs: [f64; 3],
    /// Running mean and sum of squared deviations (Welford).
    running_mean: [f64; 3],
    m2: [f64; 3],
    sq_norm: f64,
    max_norm: f64,
    effort: f64,
}

impl TrackingAccumulator {
    /// An accumulator of the samples at `t_s >= from_s`.
    pub fn from(from_s: f64) -> Self {
        Self {
            from_s,
            ..Self::default()
        }
    }

    /// Takes one sample (ignored before the window).
    pub fn add(&mut self, s: &TrackingSample) {
        if s.t_s < self.from_s {
            return;
        }
        self.n += 1;
        let n = self.n as f64;
        for i in 0..3 {
            let e = s.error_m[i];
            self.sum[i] += e;
            self.abs[i] += e.abs();
            let delta = e - self.running_mean[i];
            self.running_mean[i] += delta / n;
            self.m2[i] += delta * (e - self.running_mean[i]);
        }
        let e2: f64 = s.error_m.iter().map(|e| e * e).sum();
        self.sq_norm += e2;
        self.max_norm = self.max_norm.max(e2.sqrt());
        self.effort += s.command_rad_s.iter().map(|u| u.abs()).sum::<f64>();
    }

    /// The statistics so far (all zero before any sample).
    pub fn tracking(&self) -> Tracking {
        if self.n == 0 {
            return Tracking::default();
        }
        let nf = self.n as f64;
        Tracking {
            samples: self.n,
            mean_m: Axes::from(self.sum.map(|v| v / nf)),
            mae_m: Axes::from(self.abs.map(|v| v / nf)),
            variance_m2: Axes::from(self.m2.map(|v| v / nf)),
            rmse_m: (self.sq_norm / nf).sqrt(),
            max_err_m: self.max_norm,
            control_effort_rad_s: self.effort / nf,
        }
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

    /// The one-pass variance is the two-pass one, on a long run with a large offset (the
    /// case where a naive E[e²] − E[e]² loses its digits).
    #[test]
    fn the_running_variance_is_the_two_pass_variance() {
        let samples: Vec<TrackingSample> = (0..200_000)
            .map(|k| {
                let t = k as f64 * 1e-3;
                TrackingSample {
                    t_s: t,
                    error_m: [5.0 + 1e-3 * (7.0 * t).sin(), 1e-4 * t, -2.0],
                    command_rad_s: [300.0; 4],
                }
            })
            .collect();
        let m = tracking(&samples, 5.0);
        let window: Vec<_> = samples.iter().filter(|s| s.t_s >= 5.0).collect();
        let n = window.len() as f64;
        for i in 0..3 {
            let mean = window.iter().map(|s| s.error_m[i]).sum::<f64>() / n;
            let var = window
                .iter()
                .map(|s| (s.error_m[i] - mean).powi(2))
                .sum::<f64>()
                / n;
            let got = [m.variance_m2.x, m.variance_m2.y, m.variance_m2.z][i];
            assert!(
                (got - var).abs() <= 1e-9 * var.max(1e-300),
                "axis {i}: {got} against {var}"
            );
        }
        assert_eq!(m.samples, window.len());
    }
}

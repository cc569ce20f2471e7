//! The reference trajectory of a scenario as a pure function of time.

use crate::config::ReferenceConfig;

/// Reference position, velocity, acceleration and yaw at one instant (world frame, z up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferencePoint {
    /// Position \[m\].
    pub position_m: [f64; 3],
    /// Velocity \[m/s\].
    pub velocity_m_s: [f64; 3],
    /// Acceleration \[m/s²\].
    pub acceleration_m_s2: [f64; 3],
    /// Yaw \[rad\].
    pub yaw_rad: f64,
}

impl ReferencePoint {
    /// Norm of the reference velocity \[m/s\].
    pub fn speed_m_s(&self) -> f64 {
        self.velocity_m_s.iter().map(|v| v * v).sum::<f64>().sqrt()
    }
}

impl ReferenceConfig {
    /// The reference at time `t_s`, with analytic derivatives.
    pub fn at(&self, t_s: f64) -> ReferencePoint {
        match *self {
            ReferenceConfig::Helix {
                radius_m: r,
                angular_rate_rad_s: w,
                climb_rate_m_s: c,
                start_height_m,
                yaw_rad,
            } => {
                let (s, co) = (w * t_s).sin_cos();
                ReferencePoint {
                    position_m: [r * s, r * co, start_height_m + c * t_s],
                    velocity_m_s: [r * w * co, -r * w * s, c],
                    acceleration_m_s2: [-r * w * w * s, -r * w * w * co, 0.0],
                    yaw_rad,
                }
            }
            ReferenceConfig::Hover {
                position_m,
                yaw_rad,
            } => ReferencePoint {
                position_m,
                velocity_m_s: [0.0; 3],
                acceleration_m_s2: [0.0; 3],
                yaw_rad,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn helix_derivatives_match_finite_differences() {
        let h = ReferenceConfig::Helix {
            radius_m: 5.0,
            angular_rate_rad_s: std::f64::consts::PI / 5.0,
            climb_rate_m_s: 0.5,
            start_height_m: 0.0,
            yaw_rad: 0.0,
        };
        let (t, e) = (3.3, 1e-5);
        let (a, b, m) = (h.at(t - e), h.at(t + e), h.at(t));
        for i in 0..3 {
            let v = (b.position_m[i] - a.position_m[i]) / (2.0 * e);
            let acc = (b.velocity_m_s[i] - a.velocity_m_s[i]) / (2.0 * e);
            assert!((v - m.velocity_m_s[i]).abs() < 1e-6);
            assert!((acc - m.acceleration_m_s2[i]).abs() < 1e-6);
        }
        // The paper's helix starts at (0, 5, 0): the vehicle at the origin starts 5 m off in y.
        assert_eq!(h.at(0.0).position_m, [0.0, 5.0, 0.0]);
    }
}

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
            ReferenceConfig::Lemniscate {
                half_width_m: a,
                period_s,
                height_m,
                yaw_rad,
            } => {
                let w = std::f64::consts::TAU / period_s;
                let (s1, c1) = (w * t_s).sin_cos();
                let (s2, c2) = (2.0 * w * t_s).sin_cos();
                ReferencePoint {
                    position_m: [a * s1, 0.5 * a * s2, height_m],
                    velocity_m_s: [a * w * c1, a * w * c2, 0.0],
                    acceleration_m_s2: [-a * w * w * s1, -2.0 * a * w * w * s2, 0.0],
                    yaw_rad,
                }
            }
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

    #[test]
    fn lemniscate_derivatives_match_finite_differences_and_it_closes() {
        let l = ReferenceConfig::Lemniscate {
            half_width_m: 4.0,
            period_s: 10.0,
            height_m: 2.0,
            yaw_rad: 0.0,
        };
        let e = 1e-5;
        for t in [0.0, 1.7, 3.3, 8.1] {
            let (a, b, m) = (l.at(t - e), l.at(t + e), l.at(t));
            for i in 0..3 {
                let v = (b.position_m[i] - a.position_m[i]) / (2.0 * e);
                let acc = (b.velocity_m_s[i] - a.velocity_m_s[i]) / (2.0 * e);
                assert!((v - m.velocity_m_s[i]).abs() < 1e-6, "t {t} axis {i}");
                assert!(
                    (acc - m.acceleration_m_s2[i]).abs() < 1e-6,
                    "t {t} axis {i}"
                );
            }
        }
        let (p0, p1) = (l.at(0.0).position_m, l.at(10.0).position_m);
        assert!(p0.iter().zip(p1).all(|(a, b)| (a - b).abs() < 1e-9));
        assert!(
            (l.at(2.5).position_m[0] - 4.0).abs() < 1e-12,
            "widest at a quarter period"
        );
    }
}

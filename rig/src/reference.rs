//! The reference trajectory of a scenario (`[reference]`): its kinds, their validation, and
//! each as a pure function of time with analytic derivatives up to jerk (and yaw, yaw rate),
//! so that controllers can feed them forward.
//!
//! ```toml
//! [reference]
//! kind = "waypoints"               # hover | step | circle | helix | lemniscate | waypoints | csv
//! waypoints_m = [[0, 0, 1], [3, 0, 1.5], [3, 3, 2]]
//! speed_m_s = 2.0                  # segment times from a velocity ramp (or segment_times_s)
//! acceleration_m_s2 = 2.0
//! yaw_rad = "along-velocity"       # or a constant, e.g. 0.0
//! ```

use std::sync::OnceLock;

use serde::{Deserialize, Serialize};

use crate::check::{bad, finite_in, positive};
use crate::error::ConfigError;
use crate::minsnap::MinSnap;
use crate::track::Track;

/// Reference position, velocity, acceleration, jerk, yaw and yaw rate at one instant (world
/// frame, z up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferencePoint {
    /// Position \[m\].
    pub position_m: [f64; 3],
    /// Velocity \[m/s\].
    pub velocity_m_s: [f64; 3],
    /// Acceleration \[m/s²\].
    pub acceleration_m_s2: [f64; 3],
    /// Jerk \[m/s³\].
    pub jerk_m_s3: [f64; 3],
    /// Yaw \[rad\].
    pub yaw_rad: f64,
    /// Yaw rate \[rad/s\].
    pub yaw_rate_rad_s: f64,
}

impl ReferencePoint {
    /// Norm of the reference velocity \[m/s\].
    pub fn speed_m_s(&self) -> f64 {
        self.velocity_m_s.iter().map(|v| v * v).sum::<f64>().sqrt()
    }
}

/// Yaw along a reference: a constant \[rad\], or `"along-velocity"`: the heading of the
/// horizontal velocity. While that is below 1 cm/s, a reference that comes to rest
/// (`waypoints`, `csv`) holds the heading it last flew (before it first moves: the heading it
/// will fly), so that a stop asks for no turn; the endless kinds take the heading of the
/// horizontal acceleration, else 0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, schemars::JsonSchema)]
#[serde(untagged)]
pub enum Yaw {
    /// A constant yaw \[rad\], [-10, 10].
    Fixed(f64),
    /// A yaw mode by name.
    Mode(YawMode),
}

impl<'de> Deserialize<'de> for Yaw {
    /// A number, or `"along-velocity"`; anything else is refused saying so (serde's untagged
    /// error would name neither).
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = Yaw;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("a yaw angle in rad or \"along-velocity\"")
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<Yaw, E> {
                Ok(Yaw::Fixed(v))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<Yaw, E> {
                Ok(Yaw::Fixed(v as f64))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<Yaw, E> {
                Ok(Yaw::Fixed(v as f64))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Yaw, E> {
                match v {
                    "along-velocity" => Ok(Yaw::Mode(YawMode::AlongVelocity)),
                    _ => Err(E::invalid_value(serde::de::Unexpected::Str(v), &self)),
                }
            }
        }
        d.deserialize_any(V)
    }
}

/// See [`Yaw`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum YawMode {
    /// Face along the horizontal velocity.
    AlongVelocity,
}

/// One set-point of a `step` reference.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct StepPoint {
    /// From this time on \[s\], ≥ 0, increasing along the list.
    pub t_s: f64,
    /// Hold this position \[m\] (z ≥ 0).
    pub position_m: [f64; 3],
}

/// `[reference]`: the trajectory to track.
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum ReferenceConfig {
    /// The paper's helix: `x = r sin(ωt)`, `y = r cos(ωt)`, `z = z0 + c t`.
    Helix {
        /// Radius `r` \[m\], > 0.
        radius_m: f64,
        /// Angular rate `ω` \[rad/s\] (the paper: π/5).
        angular_rate_rad_s: f64,
        /// Climb rate `c` \[m/s\].
        climb_rate_m_s: f64,
        /// Height at t = 0 \[m\].
        start_height_m: f64,
        /// Yaw.
        yaw_rad: Yaw,
    },
    /// Hold a fixed point.
    Hover {
        /// Position \[m\].
        position_m: [f64; 3],
        /// Yaw \[rad\].
        yaw_rad: f64,
    },
    /// Set-point jumps: hold each position from its time on (before the first: the first).
    /// The derivatives are zero: a step asks the controllers for what they do with a jump.
    Step {
        /// The set-points, at least one, times increasing.
        steps: Vec<StepPoint>,
        /// Yaw \[rad\].
        yaw_rad: f64,
    },
    /// A horizontal circle: `x = cx + r cos(ωt + φ)`, `y = cy + r sin(ωt + φ)`, `z = cz`.
    Circle {
        /// Centre \[m\] (z ≥ 0).
        center_m: [f64; 3],
        /// Radius `r` \[m\], > 0.
        radius_m: f64,
        /// Angular rate `ω` \[rad/s\] (> 0 counter-clockwise seen from above), nonzero,
        /// [-100, 100].
        angular_rate_rad_s: f64,
        /// Phase `φ` at t = 0 \[rad\].
        phase_rad: f64,
        /// Yaw.
        yaw_rad: Yaw,
    },
    /// A figure-eight (lemniscate of Gerono) at constant height:
    /// `x = a sin(ωt)`, `y = (a/2) sin(2ωt)`, `z = h`, `ω = 2π / period`.
    Lemniscate {
        /// Half-width `a` along x \[m\], > 0.
        half_width_m: f64,
        /// Period of one figure-eight \[s\], (0, 3600].
        period_s: f64,
        /// Height `h` \[m\], [0, 10000].
        height_m: f64,
        /// Yaw.
        yaw_rad: Yaw,
    },
    /// A minimum-snap piecewise polynomial through waypoints (`crate::minsnap`), at rest at
    /// the first and the last, continuous up to snap (and beyond) between; at rest at the
    /// first waypoint before t = 0 and at the last after the end.
    Waypoints {
        /// The waypoints \[m\], at least two, z ≥ 0.
        waypoints_m: Vec<[f64; 3]>,
        /// Duration of each segment \[s\] (one fewer than the waypoints), each > 0; absent:
        /// computed from `speed_m_s` and `acceleration_m_s2`.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        segment_times_s: Option<Vec<f64>>,
        /// With no `segment_times_s`: each segment lasts as a rest-to-rest velocity ramp over
        /// its straight length `d` would, at this cruise speed `v` \[m/s\], (0, 100], and
        /// `acceleration_m_s2` `a`: `T = d/v + v/a` if `d ≥ v²/a`, else `2 √(d/a)`
        /// (consecutive waypoints must then differ). Length over speed alone gives short
        /// segments beside long ones, and the minimum-snap path overshoots by metres.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        speed_m_s: Option<f64>,
        /// The ramp's acceleration \[m/s²\], (0, 100]; with `speed_m_s`.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        acceleration_m_s2: Option<f64>,
        /// Yaw.
        yaw_rad: Yaw,
        /// The solved trajectory, built once on first use.
        #[serde(skip)]
        solved: OnceLock<Option<MinSnap>>,
        /// The headings held while it is slow, scanned once on first use.
        #[serde(skip)]
        held: OnceLock<HeldHeadings>,
    },
    /// A time-stamped file of positions (optionally velocities, accelerations, yaw),
    /// interpolated smoothly (`crate::track`); at rest at the first row before it and at the
    /// last after it.
    Csv {
        /// The file; a relative path is relative to the scenario file's folder.
        file: std::path::PathBuf,
        /// Yaw where the file has no `yaw_rad` column.
        yaw_rad: Yaw,
        /// The file, read once on first use.
        #[serde(skip)]
        loaded: OnceLock<Result<Track, String>>,
        /// The headings held while it is slow, scanned once on first use.
        #[serde(skip)]
        held: OnceLock<HeldHeadings>,
    },
}

fn check_yaw(y: &Yaw) -> Result<(), ConfigError> {
    match y {
        Yaw::Fixed(v) => finite_in("reference.yaw_rad", *v, -10.0, 10.0, "[-10, 10] rad"),
        Yaw::Mode(_) => Ok(()),
    }
}

fn check_point(key: &str, p: &[f64; 3]) -> Result<(), ConfigError> {
    if p.iter().all(|x| x.is_finite()) && p[2] >= 0.0 {
        Ok(())
    } else {
        Err(bad(key, format!("{p:?}"), "finite, z ≥ 0"))
    }
}

/// Below this horizontal speed² \[m²/s²\] (1 cm/s) the velocity has no heading.
const SLOW_M2_S2: f64 = 1e-4;

/// Horizontal heading of `v`, or of `a` while `v` is slow, and its rate.
fn heading(v: [f64; 3], a: [f64; 3], j: [f64; 3]) -> (f64, f64) {
    let s2 = v[0] * v[0] + v[1] * v[1];
    if s2 > SLOW_M2_S2 {
        (v[1].atan2(v[0]), (v[0] * a[1] - v[1] * a[0]) / s2)
    } else if a[0] * a[0] + a[1] * a[1] > 1e-4 {
        let a2 = a[0] * a[0] + a[1] * a[1];
        (a[1].atan2(a[0]), (a[0] * j[1] - a[1] * j[0]) / a2)
    } else {
        (0.0, 0.0)
    }
}

/// The along-velocity heading a reference that comes to rest holds while it is slow: on a
/// 10 ms grid, the heading of the last sample at or before each point where the reference
/// moved (before the first: the first's). Scanned once, because a pure function of time
/// cannot otherwise know which way a stopped reference last faced; the acceleration's heading
/// would turn it about as it brakes.
#[derive(Debug, Clone, Default)]
pub struct HeldHeadings {
    yaw_rad: Vec<f64>,
}

impl HeldHeadings {
    /// Grid step of the scan \[s\].
    const STEP_S: f64 = 0.01;

    /// Scans the horizontal velocity `v(t)` over `[0, end_s]`.
    fn scan(end_s: f64, v: impl Fn(f64) -> [f64; 3]) -> Self {
        let n = (end_s.max(0.0) / Self::STEP_S).ceil() as usize + 1;
        let mut held: Vec<Option<f64>> = Vec::with_capacity(n);
        let mut last = None;
        for i in 0..n {
            let v = v(i as f64 * Self::STEP_S);
            if v[0] * v[0] + v[1] * v[1] > SLOW_M2_S2 {
                last = Some(v[1].atan2(v[0]));
            }
            held.push(last);
        }
        let first = held.iter().flatten().next().copied().unwrap_or(0.0);
        Self {
            yaw_rad: held.into_iter().map(|h| h.unwrap_or(first)).collect(),
        }
    }

    /// The heading held at `t_s` \[rad\].
    fn at(&self, t_s: f64) -> f64 {
        let i = (t_s.max(0.0) / Self::STEP_S).floor() as usize;
        self.yaw_rad
            .get(i.min(self.yaw_rad.len().saturating_sub(1)))
            .copied()
            .unwrap_or(0.0)
    }
}

impl ReferenceConfig {
    /// The headings a reference that comes to rest holds while slow, scanned on first use
    /// (`None` for the kinds that never stop, or before the reference can be built).
    fn held(&self) -> Option<&HeldHeadings> {
        let held = match self {
            ReferenceConfig::Waypoints { held, .. } | ReferenceConfig::Csv { held, .. } => held,
            _ => return None,
        };
        let end_s = self.end_s()?;
        Some(held.get_or_init(|| HeldHeadings::scan(end_s, |t| self.kinematics(t).1)))
    }

    /// Segment times of a `waypoints` reference: given, or from the velocity ramp.
    fn segment_times(
        waypoints_m: &[[f64; 3]],
        segment_times_s: &Option<Vec<f64>>,
        ramp: (Option<f64>, Option<f64>),
    ) -> Result<Vec<f64>, ConfigError> {
        match (segment_times_s, ramp) {
            (Some(t), (None, None)) => {
                if t.len() + 1 != waypoints_m.len() {
                    return Err(bad(
                        "reference.segment_times_s",
                        format!("{} values", t.len()),
                        &format!(
                            "one per segment: {} for {} waypoints",
                            waypoints_m.len().saturating_sub(1),
                            waypoints_m.len()
                        ),
                    ));
                }
                for (i, s) in t.iter().enumerate() {
                    if !(s.is_finite() && *s > 0.0 && *s <= 3600.0) {
                        return Err(bad(
                            &format!("reference.segment_times_s[{i}]"),
                            s,
                            "(0, 3600] s",
                        ));
                    }
                }
                Ok(t.clone())
            }
            (None, (Some(v), Some(a))) => {
                finite_in("reference.speed_m_s", v, 1e-3, 100.0, "(0, 100] m/s")?;
                finite_in(
                    "reference.acceleration_m_s2",
                    a,
                    1e-3,
                    100.0,
                    "(0, 100] m/s²",
                )?;
                waypoints_m
                    .windows(2)
                    .enumerate()
                    .map(|(i, w)| {
                        let d = (0..3)
                            .map(|k| (w[1][k] - w[0][k]).powi(2))
                            .sum::<f64>()
                            .sqrt();
                        if d < 1e-6 {
                            Err(bad(
                                &format!("reference.waypoints_m[{}]", i + 1),
                                format!("{:?}", w[1]),
                                "a point other than the one before it (or give segment_times_s)",
                            ))
                        } else if d >= v * v / a {
                            Ok(d / v + v / a)
                        } else {
                            Ok(2.0 * (d / a).sqrt())
                        }
                    })
                    .collect()
            }
            _ => Err(bad(
                "reference.segment_times_s",
                "not given alone, nor speed_m_s with acceleration_m_s2",
                "either segment_times_s, or speed_m_s and acceleration_m_s2",
            )),
        }
    }

    /// Checks ranges and, for waypoints, that the trajectory can be built.
    pub fn validate(&self) -> Result<(), ConfigError> {
        match self {
            ReferenceConfig::Helix {
                radius_m,
                angular_rate_rad_s,
                climb_rate_m_s,
                start_height_m,
                yaw_rad,
            } => Self::validate_helix(
                *radius_m,
                *angular_rate_rad_s,
                *climb_rate_m_s,
                *start_height_m,
                yaw_rad,
            ),
            ReferenceConfig::Hover {
                position_m,
                yaw_rad,
            } => Self::validate_hover(position_m, *yaw_rad),
            ReferenceConfig::Step { steps, yaw_rad } => Self::validate_step(steps, *yaw_rad),
            ReferenceConfig::Circle {
                center_m,
                radius_m,
                angular_rate_rad_s,
                phase_rad,
                yaw_rad,
            } => Self::validate_circle(
                center_m,
                *radius_m,
                *angular_rate_rad_s,
                *phase_rad,
                yaw_rad,
            ),
            ReferenceConfig::Lemniscate {
                half_width_m,
                period_s,
                height_m,
                yaw_rad,
            } => Self::validate_lemniscate(*half_width_m, *period_s, *height_m, yaw_rad),
            ReferenceConfig::Waypoints {
                waypoints_m,
                segment_times_s,
                speed_m_s,
                acceleration_m_s2,
                yaw_rad,
                ..
            } => Self::validate_waypoints(
                waypoints_m,
                segment_times_s,
                (*speed_m_s, *acceleration_m_s2),
                yaw_rad,
            ),
            ReferenceConfig::Csv { file, yaw_rad, .. } => self.validate_csv(file, yaw_rad),
        }
    }

    /// Checks a `helix`: radius > 0, angular rate in [-100, 100] rad/s, climb rate in
    /// [-100, 100] m/s, start height in [0, 10000] m, then the yaw.
    fn validate_helix(
        radius_m: f64,
        angular_rate_rad_s: f64,
        climb_rate_m_s: f64,
        start_height_m: f64,
        yaw_rad: &Yaw,
    ) -> Result<(), ConfigError> {
        positive("reference.radius_m", radius_m)?;
        finite_in(
            "reference.angular_rate_rad_s",
            angular_rate_rad_s,
            -100.0,
            100.0,
            "[-100, 100] rad/s",
        )?;
        finite_in(
            "reference.climb_rate_m_s",
            climb_rate_m_s,
            -100.0,
            100.0,
            "[-100, 100] m/s",
        )?;
        finite_in(
            "reference.start_height_m",
            start_height_m,
            0.0,
            1e4,
            "[0, 10000] m",
        )?;
        check_yaw(yaw_rad)
    }

    /// Checks a `hover`: the position (finite, z ≥ 0), then the yaw in [-10, 10] rad.
    fn validate_hover(position_m: &[f64; 3], yaw_rad: f64) -> Result<(), ConfigError> {
        check_point("reference.position_m", position_m)?;
        finite_in("reference.yaw_rad", yaw_rad, -10.0, 10.0, "[-10, 10] rad")
    }

    /// Checks a `step`: at least one set-point; each one's time (finite, ≥ 0, greater than
    /// the one before) then its position, in list order; then the yaw in [-10, 10] rad.
    fn validate_step(steps: &[StepPoint], yaw_rad: f64) -> Result<(), ConfigError> {
        if steps.is_empty() {
            return Err(bad("reference.steps", "[]", "at least one set-point"));
        }
        let mut last = -1.0;
        for (i, s) in steps.iter().enumerate() {
            if !(s.t_s.is_finite() && s.t_s >= 0.0 && s.t_s > last) {
                return Err(bad(
                    &format!("reference.steps[{i}].t_s"),
                    s.t_s,
                    "finite, ≥ 0 and greater than the set-point before it",
                ));
            }
            last = s.t_s;
            check_point(&format!("reference.steps[{i}].position_m"), &s.position_m)?;
        }
        finite_in("reference.yaw_rad", yaw_rad, -10.0, 10.0, "[-10, 10] rad")
    }

    /// Checks a `circle`: the centre (finite, z ≥ 0), radius in (0, 10000] m, angular rate
    /// nonzero in [-100, 100] rad/s, phase in [-10, 10] rad, then the yaw.
    fn validate_circle(
        center_m: &[f64; 3],
        radius_m: f64,
        angular_rate_rad_s: f64,
        phase_rad: f64,
        yaw_rad: &Yaw,
    ) -> Result<(), ConfigError> {
        check_point("reference.center_m", center_m)?;
        positive("reference.radius_m", radius_m)?;
        finite_in("reference.radius_m", radius_m, 0.0, 1e4, "(0, 10000] m")?;
        if !(angular_rate_rad_s.is_finite()
            && angular_rate_rad_s != 0.0
            && angular_rate_rad_s.abs() <= 100.0)
        {
            return Err(bad(
                "reference.angular_rate_rad_s",
                angular_rate_rad_s,
                "nonzero, in [-100, 100] rad/s",
            ));
        }
        finite_in(
            "reference.phase_rad",
            phase_rad,
            -10.0,
            10.0,
            "[-10, 10] rad",
        )?;
        check_yaw(yaw_rad)
    }

    /// Checks a `lemniscate`: half-width in (0, 10000] m, period in (0, 3600] s, height in
    /// [0, 10000] m, then the yaw.
    fn validate_lemniscate(
        half_width_m: f64,
        period_s: f64,
        height_m: f64,
        yaw_rad: &Yaw,
    ) -> Result<(), ConfigError> {
        positive("reference.half_width_m", half_width_m)?;
        finite_in(
            "reference.half_width_m",
            half_width_m,
            0.0,
            1e4,
            "(0, 10000] m",
        )?;
        positive("reference.period_s", period_s)?;
        finite_in("reference.period_s", period_s, 0.0, 3600.0, "(0, 3600] s")?;
        finite_in("reference.height_m", height_m, 0.0, 1e4, "[0, 10000] m")?;
        check_yaw(yaw_rad)
    }

    /// Checks a `waypoints` reference: at least two waypoints, each finite with z ≥ 0; the
    /// segment times (given, or from the velocity ramp `(speed_m_s, acceleration_m_s2)`); that
    /// the minimum-snap trajectory through them can be solved; then the yaw.
    fn validate_waypoints(
        waypoints_m: &[[f64; 3]],
        segment_times_s: &Option<Vec<f64>>,
        ramp: (Option<f64>, Option<f64>),
        yaw_rad: &Yaw,
    ) -> Result<(), ConfigError> {
        if waypoints_m.len() < 2 {
            return Err(bad(
                "reference.waypoints_m",
                format!("{} waypoint(s)", waypoints_m.len()),
                "at least two waypoints",
            ));
        }
        for (i, w) in waypoints_m.iter().enumerate() {
            check_point(&format!("reference.waypoints_m[{i}]"), w)?;
        }
        let times = Self::segment_times(waypoints_m, segment_times_s, ramp)?;
        MinSnap::solve(waypoints_m, &times)
            .map_err(|e| bad("reference.waypoints_m", "these waypoints", &format!("{e}")))?;
        check_yaw(yaw_rad)
    }

    /// Checks a `csv` reference: that its `file` reads as a track (read on first use and
    /// kept), then the yaw.
    fn validate_csv(&self, file: &std::path::Path, yaw_rad: &Yaw) -> Result<(), ConfigError> {
        if let Some(Err(e)) = self.track() {
            return Err(bad(
                "reference.file",
                format!("{:?}", file.display().to_string()),
                &format!("a readable track file: {e}"),
            ));
        }
        check_yaw(yaw_rad)
    }

    /// The file of a `csv` reference, read on first use.
    fn track(&self) -> Option<&Result<Track, String>> {
        match self {
            ReferenceConfig::Csv { file, loaded, .. } => {
                Some(loaded.get_or_init(|| Track::from_file(file)))
            }
            _ => None,
        }
    }

    /// The trajectory of a `waypoints` reference, solved on first use (`None` if it cannot
    /// be: [`ReferenceConfig::validate`] refuses such a scenario).
    fn min_snap(&self) -> Option<&MinSnap> {
        match self {
            ReferenceConfig::Waypoints {
                waypoints_m,
                segment_times_s,
                speed_m_s,
                acceleration_m_s2,
                solved,
                ..
            } => solved
                .get_or_init(|| {
                    let t = Self::segment_times(
                        waypoints_m,
                        segment_times_s,
                        (*speed_m_s, *acceleration_m_s2),
                    )
                    .ok()?;
                    MinSnap::solve(waypoints_m, &t).ok()
                })
                .as_ref(),
            _ => None,
        }
    }

    /// When the reference comes to rest for good \[s\] (`None`: it never does).
    pub fn end_s(&self) -> Option<f64> {
        match self {
            ReferenceConfig::Hover { .. } => Some(0.0),
            ReferenceConfig::Step { steps, .. } => steps.last().map(|s| s.t_s),
            ReferenceConfig::Waypoints { .. } => self.min_snap().map(MinSnap::duration_s),
            ReferenceConfig::Csv { .. } => match self.track() {
                Some(Ok(t)) => Some(t.end_s()),
                _ => None,
            },
            _ => None,
        }
    }

    /// The reference at time `t_s`, with analytic derivatives.
    pub fn at(&self, t_s: f64) -> ReferencePoint {
        let (p, v, a, j, yaw, file_yaw) = self.kinematics(t_s);
        let (yaw_rad, yaw_rate_rad_s) = match (file_yaw, yaw) {
            (Some(fy), _) => fy,
            (None, Yaw::Fixed(y)) => (y, 0.0),
            (None, Yaw::Mode(YawMode::AlongVelocity)) => {
                let slow = v[0] * v[0] + v[1] * v[1] <= SLOW_M2_S2;
                match self.held() {
                    Some(h) if slow => (h.at(t_s), 0.0),
                    _ => heading(v, a, j),
                }
            }
        };
        ReferencePoint {
            position_m: p,
            velocity_m_s: v,
            acceleration_m_s2: a,
            jerk_m_s3: j,
            yaw_rad,
            yaw_rate_rad_s,
        }
    }

    /// Position, velocity, acceleration and jerk at `t_s`, the yaw setting, and a file's own
    /// yaw and yaw rate (which win over the setting).
    #[allow(clippy::type_complexity)]
    fn kinematics(
        &self,
        t_s: f64,
    ) -> (
        [f64; 3],
        [f64; 3],
        [f64; 3],
        [f64; 3],
        Yaw,
        Option<(f64, f64)>,
    ) {
        let mut file_yaw = None;
        let (p, v, a, j, yaw) = match self {
            ReferenceConfig::Helix {
                radius_m: r,
                angular_rate_rad_s: w,
                climb_rate_m_s: c,
                start_height_m,
                yaw_rad,
            } => {
                let (r, w) = (*r, *w);
                let (s, co) = (w * t_s).sin_cos();
                (
                    [r * s, r * co, start_height_m + c * t_s],
                    [r * w * co, -r * w * s, *c],
                    [-r * w * w * s, -r * w * w * co, 0.0],
                    [-r * w.powi(3) * co, r * w.powi(3) * s, 0.0],
                    *yaw_rad,
                )
            }
            ReferenceConfig::Hover {
                position_m,
                yaw_rad,
            } => (
                *position_m,
                [0.0; 3],
                [0.0; 3],
                [0.0; 3],
                Yaw::Fixed(*yaw_rad),
            ),
            ReferenceConfig::Step { steps, yaw_rad } => {
                let at = steps
                    .iter()
                    .rev()
                    .find(|s| s.t_s <= t_s)
                    .or(steps.first())
                    .map_or([0.0; 3], |s| s.position_m);
                (at, [0.0; 3], [0.0; 3], [0.0; 3], Yaw::Fixed(*yaw_rad))
            }
            ReferenceConfig::Circle {
                center_m: c,
                radius_m: r,
                angular_rate_rad_s: w,
                phase_rad,
                yaw_rad,
            } => {
                let (r, w) = (*r, *w);
                let (s, co) = (w * t_s + phase_rad).sin_cos();
                (
                    [c[0] + r * co, c[1] + r * s, c[2]],
                    [-r * w * s, r * w * co, 0.0],
                    [-r * w * w * co, -r * w * w * s, 0.0],
                    [r * w.powi(3) * s, -r * w.powi(3) * co, 0.0],
                    *yaw_rad,
                )
            }
            ReferenceConfig::Lemniscate {
                half_width_m: a,
                period_s,
                height_m,
                yaw_rad,
            } => {
                let a = *a;
                let w = std::f64::consts::TAU / period_s;
                let (s1, c1) = (w * t_s).sin_cos();
                let (s2, c2) = (2.0 * w * t_s).sin_cos();
                (
                    [a * s1, 0.5 * a * s2, *height_m],
                    [a * w * c1, a * w * c2, 0.0],
                    [-a * w * w * s1, -2.0 * a * w * w * s2, 0.0],
                    [-a * w.powi(3) * c1, -4.0 * a * w.powi(3) * c2, 0.0],
                    *yaw_rad,
                )
            }
            ReferenceConfig::Waypoints {
                waypoints_m,
                yaw_rad,
                ..
            } => match self.min_snap() {
                Some(m) => {
                    let d = m.eval(t_s);
                    (d[0], d[1], d[2], d[3], *yaw_rad)
                }
                None => (
                    waypoints_m.first().copied().unwrap_or([0.0; 3]),
                    [0.0; 3],
                    [0.0; 3],
                    [0.0; 3],
                    *yaw_rad,
                ),
            },
            ReferenceConfig::Csv { yaw_rad, .. } => match self.track() {
                Some(Ok(t)) => {
                    let (d, fy) = t.eval(t_s);
                    file_yaw = fy;
                    (d[0], d[1], d[2], d[3], *yaw_rad)
                }
                _ => ([0.0; 3], [0.0; 3], [0.0; 3], [0.0; 3], *yaw_rad),
            },
        };
        (p, v, a, j, yaw, file_yaw)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every derivative against a central difference of the one below it, away from jumps.
    fn check_derivatives(r: &ReferenceConfig, times: &[f64]) {
        let e = 1e-5;
        for &t in times {
            let (a, b, m) = (r.at(t - e), r.at(t + e), r.at(t));
            for i in 0..3 {
                let v = (b.position_m[i] - a.position_m[i]) / (2.0 * e);
                let acc = (b.velocity_m_s[i] - a.velocity_m_s[i]) / (2.0 * e);
                let jerk = (b.acceleration_m_s2[i] - a.acceleration_m_s2[i]) / (2.0 * e);
                let tol = |x: f64| 1e-5 * (1.0 + x.abs());
                assert!((v - m.velocity_m_s[i]).abs() < tol(v), "{r:?} t {t} v{i}");
                assert!(
                    (acc - m.acceleration_m_s2[i]).abs() < tol(acc),
                    "{r:?} t {t} a{i}"
                );
                assert!(
                    (jerk - m.jerk_m_s3[i]).abs() < tol(jerk),
                    "{r:?} t {t} j{i}"
                );
            }
            let yr = (b.yaw_rad - a.yaw_rad) / (2.0 * e);
            assert!(
                (yr - m.yaw_rate_rad_s).abs() < 1e-4 * (1.0 + yr.abs()),
                "{r:?} t {t}: yaw rate {yr} vs {}",
                m.yaw_rate_rad_s
            );
        }
    }

    fn waypoints(yaw: Yaw) -> ReferenceConfig {
        ReferenceConfig::Waypoints {
            waypoints_m: vec![
                [0.0, 0.0, 1.0],
                [4.0, 0.0, 1.5],
                [4.0, 4.0, 2.0],
                [0.0, 2.0, 1.0],
            ],
            segment_times_s: None,
            speed_m_s: Some(1.5),
            acceleration_m_s2: Some(1.5),
            yaw_rad: yaw,
            solved: OnceLock::new(),
            held: OnceLock::new(),
        }
    }

    #[test]
    fn a_stopping_reference_faces_the_way_it_flew_and_never_turns_about() {
        let r = waypoints(Yaw::Mode(YawMode::AlongVelocity));
        r.validate().unwrap();
        let end = r.end_s().expect("waypoints end");
        let wrap = |d: f64| {
            (d + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
        };
        // No jump of the heading between 1 ms samples, from before the start to after the end:
        // the acceleration's heading would turn it about as it brakes to the last waypoint.
        let mut last = r.at(-1.0).yaw_rad;
        let mut t = -1.0;
        while t < end + 1.0 {
            let y = r.at(t).yaw_rad;
            assert!(wrap(y - last).abs() < 0.05, "t {t}: {last} -> {y}");
            last = y;
            t += 1e-3;
        }
        // At rest it holds the heading of its last move (the last leg runs towards −x, −y)…
        let before_stop = r.at(end - 0.3);
        let after = r.at(end + 5.0);
        assert!(wrap(after.yaw_rad - before_stop.yaw_rad).abs() < 0.05);
        assert_eq!(after.yaw_rate_rad_s, 0.0);
        // …and before it first moves, the heading it will fly (the first leg runs along +x).
        assert!(wrap(r.at(0.0).yaw_rad - r.at(0.3).yaw_rad).abs() < 0.05);
    }

    #[test]
    fn every_reference_has_derivatives_equal_to_finite_differences() {
        let times = [0.3, 1.7, 3.3, 4.9, 8.1];
        let along = Yaw::Mode(YawMode::AlongVelocity);
        for r in [
            ReferenceConfig::Helix {
                radius_m: 5.0,
                angular_rate_rad_s: std::f64::consts::PI / 5.0,
                climb_rate_m_s: 0.5,
                start_height_m: 0.0,
                yaw_rad: Yaw::Fixed(0.0),
            },
            ReferenceConfig::Helix {
                radius_m: 5.0,
                angular_rate_rad_s: std::f64::consts::PI / 5.0,
                climb_rate_m_s: 0.5,
                start_height_m: 0.0,
                yaw_rad: along,
            },
            ReferenceConfig::Circle {
                center_m: [1.0, -2.0, 2.0],
                radius_m: 3.0,
                angular_rate_rad_s: -0.8,
                phase_rad: 0.4,
                yaw_rad: along,
            },
            ReferenceConfig::Lemniscate {
                half_width_m: 4.0,
                period_s: 10.0,
                height_m: 2.0,
                yaw_rad: Yaw::Fixed(0.3),
            },
            waypoints(along),
            waypoints(Yaw::Fixed(1.0)),
        ] {
            r.validate().unwrap();
            check_derivatives(&r, &times);
        }
        // a step between its jumps
        let s = ReferenceConfig::Step {
            steps: vec![
                StepPoint {
                    t_s: 0.0,
                    position_m: [0.0, 0.0, 1.0],
                },
                StepPoint {
                    t_s: 2.0,
                    position_m: [1.0, 0.0, 1.0],
                },
            ],
            yaw_rad: 0.0,
        };
        check_derivatives(&s, &[1.0, 3.0]);
        assert_eq!(s.at(1.999).position_m, [0.0, 0.0, 1.0]);
        assert_eq!(s.at(2.0).position_m, [1.0, 0.0, 1.0]);
    }

    #[test]
    fn yaw_is_a_number_or_along_velocity_and_anything_else_is_named() {
        #[derive(Deserialize)]
        struct T {
            yaw_rad: Yaw,
        }
        let y = |text: &str| toml::from_str::<T>(text).map(|t| t.yaw_rad);
        assert_eq!(y("yaw_rad = 0.5").unwrap(), Yaw::Fixed(0.5));
        assert_eq!(y("yaw_rad = 1").unwrap(), Yaw::Fixed(1.0));
        assert_eq!(
            y("yaw_rad = \"along-velocity\"").unwrap(),
            Yaw::Mode(YawMode::AlongVelocity)
        );
        let e = y("yaw_rad = \"sideways\"").unwrap_err().to_string();
        assert!(
            e.contains("sideways") && e.contains("along-velocity"),
            "{e}"
        );
    }

    #[test]
    fn the_paper_helix_starts_five_metres_off() {
        let h = ReferenceConfig::Helix {
            radius_m: 5.0,
            angular_rate_rad_s: std::f64::consts::PI / 5.0,
            climb_rate_m_s: 0.5,
            start_height_m: 0.0,
            yaw_rad: Yaw::Fixed(0.0),
        };
        assert_eq!(h.at(0.0).position_m, [0.0, 5.0, 0.0]);
    }

    #[test]
    fn the_lemniscate_closes_and_the_circle_keeps_its_radius() {
        let l = ReferenceConfig::Lemniscate {
            half_width_m: 4.0,
            period_s: 10.0,
            height_m: 2.0,
            yaw_rad: Yaw::Fixed(0.0),
        };
        let (p0, p1) = (l.at(0.0).position_m, l.at(10.0).position_m);
        assert!(p0.iter().zip(p1).all(|(a, b)| (a - b).abs() < 1e-9));
        assert!((l.at(2.5).position_m[0] - 4.0).abs() < 1e-12);
        let c = ReferenceConfig::Circle {
            center_m: [1.0, 1.0, 2.0],
            radius_m: 3.0,
            angular_rate_rad_s: 0.5,
            phase_rad: 0.0,
            yaw_rad: Yaw::Mode(YawMode::AlongVelocity),
        };
        for t in [0.0, 1.0, 7.0] {
            let p = c.at(t);
            let d = ((p.position_m[0] - 1.0).powi(2) + (p.position_m[1] - 1.0).powi(2)).sqrt();
            assert!((d - 3.0).abs() < 1e-12);
            // counter-clockwise: facing along +y at phase 0
            assert!((c.at(0.0).yaw_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
            assert!((p.yaw_rate_rad_s - 0.5).abs() < 1e-12);
        }
    }

    #[test]
    fn waypoints_pass_their_points_and_rest_at_the_ends() {
        let r = waypoints(Yaw::Fixed(0.0));
        r.validate().unwrap();
        let end = r.end_s().unwrap();
        let near = |a: [f64; 3], b: [f64; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9);
        assert!(near(r.at(0.0).position_m, [0.0, 0.0, 1.0]));
        assert!(near(r.at(end + 5.0).position_m, [0.0, 2.0, 1.0]));
        assert_eq!(r.at(end + 5.0).velocity_m_s, [0.0; 3]);
        assert!(near(r.at(-1.0).position_m, [0.0, 0.0, 1.0]));
        assert_eq!(r.at(-1.0).velocity_m_s, [0.0; 3]);
    }

    /// A waypoint reference with constant yaw: given segment times, or a velocity ramp.
    fn waypoints_ref(
        waypoints_m: Vec<[f64; 3]>,
        segment_times_s: Option<Vec<f64>>,
        ramp: Option<(f64, f64)>,
    ) -> ReferenceConfig {
        ReferenceConfig::Waypoints {
            waypoints_m,
            segment_times_s,
            speed_m_s: ramp.map(|r| r.0),
            acceleration_m_s2: ramp.map(|r| r.1),
            yaw_rad: Yaw::Fixed(0.0),
            solved: OnceLock::new(),
            held: OnceLock::new(),
        }
    }

    #[test]
    fn bad_references_name_their_key() {
        let cases: Vec<(ReferenceConfig, &str)> = vec![
            (
                waypoints_ref(vec![[0.0, 0.0, 1.0]], None, Some((1.0, 1.0))),
                "reference.waypoints_m",
            ),
            (
                waypoints_ref(
                    vec![[0.0, 0.0, 1.0], [f64::NAN, 0.0, 1.0]],
                    None,
                    Some((1.0, 1.0)),
                ),
                "reference.waypoints_m[1]",
            ),
            (
                waypoints_ref(
                    vec![[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]],
                    Some(vec![-1.0]),
                    None,
                ),
                "reference.segment_times_s[0]",
            ),
            (
                waypoints_ref(
                    vec![[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]],
                    None,
                    Some((1.0, 1.0)),
                ),
                "reference.waypoints_m[1]",
            ),
            (
                ReferenceConfig::Step {
                    steps: vec![
                        StepPoint {
                            t_s: 1.0,
                            position_m: [0.0; 3],
                        },
                        StepPoint {
                            t_s: 1.0,
                            position_m: [0.0; 3],
                        },
                    ],
                    yaw_rad: 0.0,
                },
                "reference.steps[1].t_s",
            ),
            (
                ReferenceConfig::Circle {
                    center_m: [0.0, 0.0, 1.0],
                    radius_m: 1.0,
                    angular_rate_rad_s: 0.0,
                    phase_rad: 0.0,
                    yaw_rad: Yaw::Fixed(0.0),
                },
                "reference.angular_rate_rad_s",
            ),
        ];
        for (r, key) in cases {
            let e = r.validate().unwrap_err();
            assert_eq!(e.key, key, "{e}");
        }
    }
}

//! `[air]` and `[drag]` of a scenario: the air the vehicle flies through (a mean wind,
//! discrete 1-cosine gusts, Dryden turbulence) and the drag that makes it act on the vehicle.
//! Both are the plant's alone (the controllers are not told) and both are optional: without
//! them the air is still and the body has no drag, as in the paper. `[wind]` (Table 3) stays a
//! force applied directly; `[air]` is an air velocity, felt only through `[drag]`.
//!
//! ```toml
//! [air]
//! mean_m_s = [3.0, 0.0, 0.0]          # world frame
//! gusts = [{ start_s = 8.0, duration_s = 2.0, peak_m_s = [4.0, 0.0, 0.0] }]
//! turbulence = { kind = "dryden", intensity_m_s = [1.0, 1.0, 0.5], scale_length_m = [30.0, 30.0, 10.0], seed = 7 }
//! [drag]
//! rotor_n_s_m = [0.3, 0.3, 0.05]      # linear (rotor, induced) drag, body axes
//! body_n_s2_m2 = 0.03                 # quadratic (body) drag
//! ```

use serde::{Deserialize, Serialize};

use crate::check::{bad, finite_in};
use crate::error::ConfigError;

/// One discrete gust: `v(t) = peak/2 · (1 − cos(2π (t − start) / duration))` on
/// `[start, start + duration]` (the 1-cosine gust of MIL-F-8785C), zero elsewhere.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Gust {
    /// Start \[s\], ≥ 0.
    pub start_s: f64,
    /// Duration \[s\], (0, 3600].
    pub duration_s: f64,
    /// Peak air velocity added, world frame \[m/s\], each in [-50, 50].
    pub peak_m_s: [f64; 3],
}

/// Continuous turbulence on top of the mean wind.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Turbulence {
    /// Dryden turbulence (MIL-F-8785C / MIL-HDBK-1797 shaping filters): longitudinal `u`
    /// along the mean wind's horizontal direction, lateral `v` across it, vertical `w`;
    /// frozen turbulence carried past the vehicle at the mean wind speed `V`.
    Dryden {
        /// Intensities `σ_u, σ_v, σ_w` \[m/s\], each in [0, 20]: the standard deviations.
        intensity_m_s: [f64; 3],
        /// Scale lengths `L_u, L_v, L_w` \[m\], each in [1, 2000].
        scale_length_m: [f64; 3],
        /// Seed of the white noise driving the filters (the same seed, the same gusts).
        seed: u64,
    },
}

/// `[air]`: the air velocity around the vehicle, world frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AirConfig {
    /// Mean wind \[m/s\], each in [-50, 50].
    pub mean_m_s: [f64; 3],
    /// Discrete gusts (none if absent).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub gusts: Vec<Gust>,
    /// Turbulence (none if absent). Dryden needs a horizontal mean wind of at least 0.5 m/s
    /// (its filters scale with the speed the air passes by).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub turbulence: Option<Turbulence>,
}

/// `[drag]`: aerodynamic drag on the air-relative velocity `v_r = v − v_air`:
/// `F = −R D Rᵀ v_r − c_b ‖v_r‖ v_r` with `D = diag(rotor_n_s_m)` in body axes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DragConfig {
    /// Linear (rotor, induced) drag coefficients along body x, y, z \[N s/m\], each in
    /// [0, 10].
    pub rotor_n_s_m: [f64; 3],
    /// Quadratic (body) drag coefficient `c_b = ½ ρ C_d A` \[N s²/m²\], [0, 10].
    pub body_n_s2_m2: f64,
}

impl AirConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (i, v) in self.mean_m_s.iter().enumerate() {
            finite_in(
                &format!("air.mean_m_s[{i}]"),
                *v,
                -50.0,
                50.0,
                "[-50, 50] m/s",
            )?;
        }
        for (k, g) in self.gusts.iter().enumerate() {
            finite_in(
                &format!("air.gusts[{k}].start_s"),
                g.start_s,
                0.0,
                3600.0,
                "[0, 3600] s",
            )?;
            if !(g.duration_s.is_finite() && g.duration_s > 0.0 && g.duration_s <= 3600.0) {
                return Err(bad(
                    &format!("air.gusts[{k}].duration_s"),
                    g.duration_s,
                    "(0, 3600] s",
                ));
            }
            for (i, v) in g.peak_m_s.iter().enumerate() {
                finite_in(
                    &format!("air.gusts[{k}].peak_m_s[{i}]"),
                    *v,
                    -50.0,
                    50.0,
                    "[-50, 50] m/s",
                )?;
            }
        }
        if let Some(Turbulence::Dryden {
            intensity_m_s,
            scale_length_m,
            ..
        }) = &self.turbulence
        {
            for (i, v) in intensity_m_s.iter().enumerate() {
                finite_in(
                    &format!("air.turbulence.intensity_m_s[{i}]"),
                    *v,
                    0.0,
                    20.0,
                    "[0, 20] m/s",
                )?;
            }
            for (i, v) in scale_length_m.iter().enumerate() {
                finite_in(
                    &format!("air.turbulence.scale_length_m[{i}]"),
                    *v,
                    1.0,
                    2000.0,
                    "[1, 2000] m",
                )?;
            }
            if self.mean_speed_m_s() < 0.5 {
                return Err(bad(
                    "air.mean_m_s",
                    format!("{:?}", self.mean_m_s),
                    "a horizontal mean wind of at least 0.5 m/s with Dryden turbulence (its filters scale with the speed the air passes by)",
                ));
            }
        }
        Ok(())
    }

    /// Horizontal speed of the mean wind \[m/s\].
    pub fn mean_speed_m_s(&self) -> f64 {
        self.mean_m_s[0].hypot(self.mean_m_s[1])
    }
}

impl DragConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (i, v) in self.rotor_n_s_m.iter().enumerate() {
            finite_in(
                &format!("drag.rotor_n_s_m[{i}]"),
                *v,
                0.0,
                10.0,
                "[0, 10] N s/m",
            )?;
        }
        finite_in(
            "drag.body_n_s2_m2",
            self.body_n_s2_m2,
            0.0,
            10.0,
            "[0, 10] N s²/m²",
        )
    }
}

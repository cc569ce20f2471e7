//! The plant's parameters, wind, air, drag and initial state from a scenario's shared sections: the one
//! conversion the `plant` process, the controller bench and the config fuzz target share.

use nalgebra::{UnitQuaternion, Vector3};
use rig::config::Scenario;
use rig::mixer::RotorGeometry;

use crate::air::{Air, Drag};
use crate::{Plant, PlantState, Result, Vehicle, Wind};

/// The vehicle the plant flies: `[vehicle]`, scaled by `[mismatch]` when the scenario has one
/// (the controllers are told `[vehicle]`).
pub fn params<O, I>(s: &Scenario<O, I>) -> Vehicle {
    match &s.mismatch {
        Some(m) => m.apply(&s.vehicle),
        None => s.vehicle,
    }
}

/// Rotor geometry from `[vehicle]` (also the inner loop's allocation).
pub fn geometry<O, I>(s: &Scenario<O, I>) -> RotorGeometry {
    s.vehicle.rotor_geometry()
}

/// State at t = 0 from `[initial]` (body rates zero).
pub fn initial<O, I>(s: &Scenario<O, I>) -> PlantState {
    let i = &s.initial;
    let [r, p, y] = i.attitude_rpy_deg.map(f64::to_radians);
    PlantState {
        position_m: Vector3::from(i.position_m),
        velocity_m_s: Vector3::from(i.velocity_m_s),
        attitude: UnitQuaternion::from_euler_angles(r, p, y),
        body_rates_rad_s: Vector3::zeros(),
        rotor_speed_rad_s: [i.rotor_speed_rad_s; 4],
    }
}

/// Wind forces from `[wind]` (calm when disabled).
pub fn wind<O, I>(s: &Scenario<O, I>) -> Wind {
    let w = &s.wind;
    if w.enabled {
        Wind {
            amplitude_n: Vector3::from(w.amplitude_n),
            frequency_hz: Vector3::from(w.frequency_hz),
            phase_rad: Vector3::from(w.phase_rad),
        }
    } else {
        Wind::calm()
    }
}

/// The air of `[air]` (still when absent), its turbulence sampled at the plant's step.
pub fn air<O, I>(s: &Scenario<O, I>) -> Air {
    match &s.air {
        Some(a) => Air::new(a, s.rates.plant_period_ns() as f64 * 1e-9),
        None => Air::still(),
    }
}

/// The drag of `[drag]` (none when absent).
pub fn drag<O, I>(s: &Scenario<O, I>) -> Drag {
    s.drag.as_ref().map_or_else(Drag::none, Drag::new)
}

/// The plant of the scenario.
pub fn plant<O, I>(s: &Scenario<O, I>) -> Result<Plant> {
    Ok(Plant::new(params(s), wind(s), initial(s))?.with_air(air(s), drag(s)))
}

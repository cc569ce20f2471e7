//! Quadrotor plant: rigid-body dynamics of eq. (1), the mixer of eq. (2), motors, wind, and
//! the air (mean wind, gusts, Dryden turbulence) with drag.
//!
//! Pure library: no clock, no IPC. The `plant` binary owns the I/O.
#![warn(missing_docs)]

pub mod air;
pub mod dynamics;
pub use rig::mixer;
pub mod scenario;
pub mod sensing;
pub mod stage;

pub use dynamics::{Plant, PlantState, StepInfo, Wind};
pub use rig::vehicle::Vehicle;

/// Errors of the plant library.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlantError {
    /// A physical parameter is out of range.
    #[error("plant parameter {name} = {value} is not physical")]
    Parameter {
        /// Parameter name.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// The rotors at full speed cannot carry the weight.
    #[error("maximum thrust {max_thrust_n:.2} N does not exceed the weight {weight_n:.2} N")]
    CannotHover {
        /// Maximum collective thrust \[N\].
        max_thrust_n: f64,
        /// Weight \[N\].
        weight_n: f64,
    },
}

/// Result alias of the plant library.
pub type Result<T> = std::result::Result<T, PlantError>;

//! The MAVLink bridge: lets PX4 SITL, a real autopilot or an offboard client stand in for the
//! rig's control loops, and streams telemetry to a ground station.
//!
//! Pure parts ([`frames`], [`sensors`], [`hil`], [`telemetry`], [`vehicle`], [`link`]'s parser,
//! [`config`], [`signing`]) have no clock and no sockets; [`transport`] owns sockets and serial ports;
//! [`sim`] (PX4's simulator link), [`px4_inner`] (our side of PX4's offboard link) and [`offboard`] (the rig as a vehicle, ground-station
//! telemetry) combine them into the protocol endpoints the `bridge` process drives.
#![warn(missing_docs)]

pub mod config;
pub mod error;
pub mod frames;
pub mod hil;
pub mod link;
pub mod offboard;
pub mod px4_inner;
pub mod sensors;
pub mod signing;
pub mod sim;
pub mod telemetry;
pub mod transport;
pub mod vehicle;

/// `controller` / `variant` values the bridge reports (in [`rig::msg::MotorCommand`],
/// [`rig::msg::AttitudeSetpoint`] and its status), so the run's summary can say who flew.
pub mod controller_id {
    /// PX4 through the simulator link (mode `px4-sim`): both loops.
    pub const PX4: u32 = 100;
    /// An offboard client through the offboard link (mode `offboard`): the outer loop.
    pub const OFFBOARD: u32 = 101;
    /// PX4 through both links (mode `px4-inner`): the inner loop; our outer loop flies.
    pub const PX4_INNER: u32 = 102;
}

pub use error::{BridgeError, ConfigError, Result};
pub use mavlink;

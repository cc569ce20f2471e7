//! The MAVLink bridge: lets PX4 SITL, a real autopilot or an offboard client stand in for the
//! rig's control loops, and streams telemetry to a ground station.
//!
//! Pure parts ([`frames`], [`sensors`], [`hil`], [`link`]'s parser, [`config`]) have no clock
//! and no sockets; [`transport`] owns sockets and serial ports; [`sim`] and the vehicle side
//! combine them into the protocol endpoints the `bridge` process drives.
#![warn(missing_docs)]

pub mod config;
pub mod error;
pub mod frames;
pub mod hil;
pub mod link;
pub mod sensors;
pub mod sim;
pub mod transport;

pub use error::{BridgeError, ConfigError, Result};
pub use mavlink;

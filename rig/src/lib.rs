//! The library every quadrig process links: wire types and service names, typed configuration,
//! the executor for lockstep and realtime timing, timing statistics and tracking metrics.
#![warn(missing_docs)]

pub mod atmosphere;
pub mod check;
pub mod config;
pub mod error;
pub mod estimation;
pub mod exec;
pub mod inproc;
pub mod ipc;
pub mod metrics;
pub mod minsnap;
pub mod mixer;
pub mod msg;
pub mod process;
pub mod reference;
pub mod sensing;
pub mod stage;
pub mod stats;
pub mod track;
pub mod vehicle;
pub mod wake;

pub use error::{ConfigError, Result, RigError};

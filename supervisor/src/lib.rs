//! The quadrig supervisor: runs a scenario through the plant, estimator and loop processes
//! and writes its run directory (`rig run`), checks a scenario before it flies (`rig check`),
//! reads a run directory back (`rig report`), and serves runs on another host (`rig node`).
//!
//! [`run::run`] is the public run API: the `rig` command calls it, and so does the lab
//! (experiments and benches) as any program of a user's would.

pub mod feasibility;
pub mod flight_record;
#[cfg(test)]
mod fuzz;
pub mod hosts;
pub mod legacy_ws;
pub mod mcap_file;
pub mod number;
pub mod overrides;
pub mod params;
pub mod plots;
pub mod recorder;
pub mod report;
pub mod run;
pub mod schema;
pub mod summary;

//! The lab: what is measured with the rig rather than part of it. Experiments (`rig
//! experiment`: the paper's tables, Monte Carlo, sharding and merging), their figures and
//! reports, and the benches (`rig bench`). It flies every case through the supervisor's public
//! run API ([`supervisor::run::run`]), as a user's program would.

pub mod bench;
pub mod estimator_bench;
pub mod experiment;
pub mod figures;
pub mod jobs_bench;
pub mod latency;
pub mod lockstep_bench;
pub mod parallel;
pub mod realtime_bench;
pub mod signing_bench;

//! placeholder
pub use mavlink;

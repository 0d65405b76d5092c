//! fieldcal-analysis: the science. The simulator ([`sim`]), the shared effect-discovery
//! engine ([`discovery`]), one module per domain ([`laser`], [`odometry`],
//! [`initial_pose`], [`marker`], [`vision_pose`], [`topological`]), the published tables ([`measured`]), power studies ([`power`]) and the
//! common report head ([`report`]).
//!
//! Architecture invariant: this crate knows nothing about HTTP, SQL or MCAP framing; it reads
//! and writes through `fieldcal-ingest` types only.

pub mod discovery;
pub mod domain;
pub mod error;
pub mod initial_pose;
pub mod laser;
pub mod marker;
pub mod measured;
pub mod odometry;
pub mod power;
pub mod report;
pub mod sim;
pub mod stats;
pub mod topological;
pub mod vision_pose;

pub use error::{AnalysisError, Result};

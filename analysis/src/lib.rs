//! fieldcal-analysis: the science. The simulator ([`sim`]), the shared effect-discovery
//! engine ([`discovery`]) and one module per domain ([`laser`]).
//!
//! Architecture invariant: this crate knows nothing about HTTP, SQL or MCAP framing; it reads
//! and writes through `fieldcal-ingest` types only.

pub mod discovery;
pub mod error;
pub mod initial_pose;
pub mod laser;
pub mod measured;
pub mod odometry;
pub mod report;
pub mod sim;

pub use error::{AnalysisError, Result};

//! fieldcal-analysis: the science. Today the simulator ([`sim`]); the estimators and the
//! effect-discovery engine build on it.
//!
//! Architecture invariant: this crate knows nothing about HTTP, SQL or MCAP framing; it reads
//! and writes through `fieldcal-ingest` types only.

pub mod error;
pub mod sim;

pub use error::{AnalysisError, Result};

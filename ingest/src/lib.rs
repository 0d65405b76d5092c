//! fieldcal-ingest: everything between a sensor stream and a tidy table, except estimation.
//!
//! - [`msgs`], [`schema`]: ROS 2 message types, their CDR codec and `ros2msg` schema texts.
//! - [`write`], [`read`]: MCAP recordings in the trial format; the reader recovers damaged files.
//! - [`trial`]: trial metadata, environment and segment events; [`inspect`]: validation.
//! - [`frame`]: the bridge protocol over TCP; [`record`]: the recorder and its sources.
//!
//! Architecture invariant: this crate does no estimation and knows nothing about HTTP or SQL.

pub mod error;
pub mod frame;
pub mod inspect;
pub mod msgs;
pub mod read;
pub mod record;
pub mod recording;
pub mod schema;
pub mod trial;
pub mod write;

pub use error::{IngestError, Result};

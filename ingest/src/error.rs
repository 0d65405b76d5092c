//! The one error type of `fieldcal-ingest`.

use std::path::PathBuf;

/// Everything that can go wrong reading, writing or recording trial data.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("I/O: {0}")]
    Stream(#[from] std::io::Error),
    #[error("{path}: not an MCAP file (bad magic bytes)")]
    NotMcap { path: PathBuf },
    #[error("{path}: MCAP error: {source}")]
    Mcap {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("MCAP write error: {0}")]
    McapWrite(#[from] mcap::McapError),
    #[error("topic {topic}: cannot decode {type_name}: {reason}")]
    Decode {
        topic: String,
        type_name: String,
        reason: String,
    },
    #[error("topic {topic}: unknown message type `{type_name}`")]
    UnknownType { topic: String, type_name: String },
    #[error("trial metadata field `{field}`: {reason}")]
    Metadata { field: String, reason: String },
    #[error("trial kind `{0}` is not a lowercase identifier ([a-z][a-z0-9_]*, at most 64 bytes)")]
    UnknownKind(String),
    #[error("environment.json: {0}")]
    Environment(String),
    #[error("trial event on /trial/events: {0}")]
    Event(String),
    #[error("frame error: {0}")]
    Frame(#[from] crate::frame::FrameError),
    #[error("chunk compression `{0}`: expected TOPIC=none, TOPIC=lz4 or TOPIC=zstd (`*` for every topic)")]
    UnknownCompression(String),
    #[error("recorder: {0}")]
    Recorder(String),
}

/// `Result` with [`IngestError`].
pub type Result<T, E = IngestError> = std::result::Result<T, E>;

impl IngestError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        IngestError::Io {
            path: path.into(),
            source,
        }
    }
}

/// What a failed write means when the disk is full, a quota is exhausted or the file-size
/// limit (`ulimit -f`) was reached, in words; `None` for any other error. The recorder and the
/// service both say it this way.
pub fn out_of_space_cause(e: &std::io::Error) -> Option<&'static str> {
    match e.raw_os_error()? {
        28 => Some("the disk is full (ENOSPC)"),
        27 => Some("the file-size limit was reached (EFBIG; see `ulimit -f`)"),
        122 => Some("the disk quota is exhausted (EDQUOT)"),
        _ => None,
    }
}

//! The one error type of `fieldcal-analysis`.

/// Everything that can go wrong simulating or analysing.
#[derive(Debug, thiserror::Error)]
pub enum AnalysisError {
    #[error("effect `{effect}`: {reason}")]
    Effect { effect: String, reason: String },
    #[error("scenario {origin}: {reason}")]
    Scenario { origin: String, reason: String },
    #[error("{origin}: {reason}")]
    Data { origin: String, reason: String },
    #[error("writing table {path}: {reason}")]
    Table { path: String, reason: String },
    #[error("unknown trial kind `{kind}`; known: {known}")]
    UnknownKind { kind: String, known: String },
    #[error(transparent)]
    Ingest(#[from] fieldcal_ingest::IngestError),
}

/// `Result` with [`AnalysisError`].
pub type Result<T, E = AnalysisError> = std::result::Result<T, E>;

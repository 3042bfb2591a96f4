//! The one error type of the engine; each edge (gRPC, HTTP, CLI) maps it exhaustively.

/// Everything that can go wrong below the API edges.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The caller sent something unusable; `field` names it, `reason` says why.
    #[error("invalid {field}: {reason}")]
    InvalidInput { field: String, reason: String },
    /// The named thing (object id, file) does not exist.
    #[error("not found: {0}")]
    NotFound(String),
    /// Creating something that already exists.
    #[error("already exists: {0}")]
    AlreadyExists(String),
    /// A bounded queue or permit pool is full; retry after the hint.
    #[error("overloaded, retry after {retry_after_ms} ms")]
    Overloaded { retry_after_ms: u64 },
    /// The service or a model is not ready (warming up, shutting down, models missing).
    #[error("not ready: {0}")]
    NotReady(String),
    /// The operation needs a precondition that does not hold (e.g. estimate before register).
    #[error("failed precondition: {0}")]
    FailedPrecondition(String),
    /// Another request holds what this one needs (a registration of the same object runs,
    /// possibly on another replica); retry later.
    #[error("aborted: {0}")]
    Aborted(String),
    /// The caller went away or its deadline passed, so the work stopped (see `engine::contract::CancelFlag`).
    #[error("cancelled: {0}")]
    Cancelled(String),
    /// A bug or an unexpected I/O failure; the message is for operators.
    #[error("internal: {0}")]
    Internal(String),
}

/// Result with the engine's error.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// Shorthand for the most common error: a named input field and the reason it is rejected.
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::InvalidInput {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

impl From<std::io::Error> for Error {
    fn from(e: std::io::Error) -> Self {
        Error::Internal(format!("i/o: {e}"))
    }
}

//! The simulator library's error type.

/// Errors of the simulator library.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A socket or file operation failed.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The scenario is invalid.
    #[error("invalid scenario: {0}")]
    Config(String),
    /// A protocol exchange failed (client side: expert, tests).
    #[error("protocol: {0}")]
    Protocol(String),
    /// A deadline passed.
    #[error("timed out: {0}")]
    Timeout(String),
}

impl SimError {
    pub(crate) fn io(what: impl Into<String>, source: std::io::Error) -> SimError {
        SimError::Io {
            what: what.into(),
            source,
        }
    }
}

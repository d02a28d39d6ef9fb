//! Error type of the core crate. Nothing in the core panics on bad input: it returns an [`Error`].

/// Everything that can go wrong in the core, with a message naming the problem.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration field has an invalid value; `field` names it.
    #[error("invalid config field `{field}`: {reason}")]
    Config { field: &'static str, reason: String },
    /// An input array has the wrong length or shape.
    #[error("shape mismatch for `{name}`: expected {expected}, got {got}")]
    Shape {
        name: &'static str,
        expected: String,
        got: String,
    },
    /// An input contains NaN or infinity.
    #[error("non-finite value in `{0}`")]
    NonFinite(&'static str),
    /// A value is out of its allowed range.
    #[error("invalid value for `{name}`: {reason}")]
    Value { name: &'static str, reason: String },
    /// A file could not be read or written.
    #[error("I/O error on {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// A file exists but its content is not what was expected.
    #[error("invalid file {path}: {reason}")]
    Format { path: String, reason: String },
    /// The work was cancelled through its cancel flag (e.g. a Ctrl-C seen by the caller) before
    /// it finished; nothing it would have returned is valid.
    #[error("cancelled before it finished")]
    Cancelled,
}

/// Result alias of the core crate.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// Shorthand for [`Error::Config`].
    pub fn config(field: &'static str, reason: impl Into<String>) -> Self {
        Error::Config {
            field,
            reason: reason.into(),
        }
    }
    /// Shorthand for [`Error::Shape`].
    pub fn shape(name: &'static str, expected: impl ToString, got: impl ToString) -> Self {
        Error::Shape {
            name,
            expected: expected.to_string(),
            got: got.to_string(),
        }
    }
    /// Shorthand for [`Error::Value`].
    pub fn value(name: &'static str, reason: impl Into<String>) -> Self {
        Error::Value {
            name,
            reason: reason.into(),
        }
    }
}

//! One error type for the core, with the context a user needs (path, frame, expected vs got).
//!
//! These are for unusable inputs; a bad frame is not an error but a recorded rejection
//! (see `pipeline::Reason`).

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A file could be read but not decoded (corrupt, truncated, not an image).
    #[error("{path}: cannot decode image: {message}")]
    Decode { path: PathBuf, message: String },
    /// A bad argument from the caller (shape, range, option).
    #[error("{0}")]
    InvalidArgument(String),
}

pub type Result<T> = std::result::Result<T, Error>;

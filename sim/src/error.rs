//! The simulator's error type: every variant names the file or object and what is wrong.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("{}: {msg}", path.display())]
    File { path: PathBuf, msg: String },
    // `err` rather than `source`: the message already carries it, so error chains print it once.
    #[error("{}: {err}", path.display())]
    Io { path: PathBuf, err: std::io::Error },
    #[error("scene '{scene}': {msg}")]
    InvalidScene { scene: String, msg: String },
    #[error("{0}")]
    Invalid(String),
}

impl SimError {
    pub fn file(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        SimError::File {
            path: path.into(),
            msg: msg.into(),
        }
    }
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        SimError::Io {
            path: path.into(),
            err: source,
        }
    }
}

pub type Result<T> = std::result::Result<T, SimError>;

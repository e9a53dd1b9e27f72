//! Errors shared by all matfusion crates.

use std::path::PathBuf;

/// Result with matfusion's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// An error that names what went wrong and where (file, line, frame).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be opened, read or written.
    // The OS error is part of the message rather than a `#[source]`, so that printing the error chain does not
    // repeat it.
    #[error("{path}: {cause}")]
    Io {
        /// The file concerned.
        path: PathBuf,
        /// The operating-system error.
        cause: std::io::Error,
    },
    /// A text file has a line that does not parse.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The file concerned.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong with the line.
        message: String,
    },
    /// A file is readable but its content is not what is expected (format, size, type).
    #[error("{path}: {message}")]
    Format {
        /// The file concerned.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// Inputs that are individually valid do not fit together (sizes, counts), or a value is out of range.
    #[error("{0}")]
    Invalid(String),
}

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), cause: source }
    }

    /// A parse error at `line` (1-based) of `path`.
    pub fn parse(path: impl Into<PathBuf>, line: usize, message: impl Into<String>) -> Self {
        Error::Parse { path: path.into(), line, message: message.into() }
    }

    /// A parse error at byte `offset` of `text`, the content of `path`, for parsers that report byte spans (TOML):
    /// names the line the offset is on, or the file only when the parser gave no position. `message` should be one
    /// line (toml's `Display` is a multi-line snippet; pass its `message()`).
    pub fn parse_at(path: impl Into<PathBuf>, text: &str, offset: Option<usize>, message: impl Into<String>) -> Self {
        match offset {
            Some(offset) => {
                let before = &text.as_bytes()[..offset.min(text.len())];
                // An error at the end of the text (after its last newline) is on its last line.
                let line = (before.iter().filter(|&&b| b == b'\n').count() + 1).min(text.lines().count().max(1));
                Error::parse(path, line, message)
            }
            None => Error::format(path, message),
        }
    }

    /// A format error in `path`.
    pub fn format(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Error::Format { path: path.into(), message: message.into() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_parse_error_names_the_line_of_its_offset() {
        let text = "a = 1\nfoo = 2\n";
        let line = |offset| match Error::parse_at("c.toml", text, offset, "bad") {
            Error::Parse { line, .. } => Some(line),
            _ => None,
        };
        // The first byte of a line is on that line (a key's span starts there), the newline on the one it ends, the
        // end of the text on the last line.
        assert_eq!([line(Some(0)), line(Some(5)), line(Some(6)), line(Some(99))], [Some(1), Some(1), Some(2), Some(2)]);
        assert_eq!(line(None), None);
        assert_eq!(Error::parse_at("c.toml", text, Some(6), "bad").to_string(), "c.toml:2: bad");
    }
}

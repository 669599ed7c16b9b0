//! What is wrong with a case, and where: the entries of a `problem+json` answer.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::PathBuf;

/// One thing wrong with a case: where (a JSON pointer into the document) and why.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Problem {
    /// RFC 6901 JSON pointer to the offending field, e.g. `/fluid/alpha` or
    /// `/particles/0/b`; the empty string is the whole document.
    pub pointer: String,
    /// Why it is refused: states the allowed range and the value found.
    pub message: String,
}

impl Problem {
    /// A problem at `pointer`.
    pub fn new(pointer: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            pointer: pointer.into(),
            message: message.into(),
        }
    }
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let pointer = if self.pointer.is_empty() {
            "(document)"
        } else {
            &self.pointer
        };
        write!(f, "{pointer}: {}", self.message)
    }
}

/// Why a case could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum CaseError {
    /// The file could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the system said.
        #[source]
        source: std::io::Error,
    },
    /// The file name does not say which format the case is in.
    #[error("cannot tell the format of {}: the name must end in .toml or .json", path.display())]
    UnknownFormat {
        /// The file.
        path: PathBuf,
    },
    /// The document is not a case: bad syntax, an unknown field, a wrong type, a bad enum value.
    #[error("{}", parse_display(pointer, message, *line, *column))]
    Parse {
        /// JSON pointer to where the parser stopped (empty: the document itself).
        pointer: String,
        /// What the parser said.
        message: String,
        /// 1-based line in the input, where the parser knows it.
        line: Option<usize>,
        /// 1-based column (in characters) in the input, where the parser knows it.
        column: Option<usize>,
    },
    /// The document is not a case, for several structural reasons (unknown fields, missing
    /// sections or fields, wrong types, unknown names): every one, the parser's first with its
    /// line and column.
    #[error("{}", structure_display(.0))]
    Structure(Vec<Problem>),
    /// The document is a case, but not one that can be run: every problem, at once.
    #[error("{}", invalid_display(.0))]
    Invalid(Vec<Problem>),
}

impl CaseError {
    /// The error as a list of problems, as an HTTP 422 answer carries them. Empty for
    /// [`CaseError::Io`] and [`CaseError::UnknownFormat`], which are not about the document.
    pub fn problems(&self) -> Vec<Problem> {
        match self {
            Self::Io { .. } | Self::UnknownFormat { .. } => Vec::new(),
            Self::Parse {
                pointer,
                message,
                line,
                column,
            } => {
                let message = match (line, column) {
                    (Some(line), Some(column)) => {
                        format!("{message} (line {line}, column {column})")
                    }
                    _ => message.clone(),
                };
                vec![Problem::new(pointer.clone(), message)]
            }
            Self::Invalid(problems) | Self::Structure(problems) => problems.clone(),
        }
    }
}

impl From<Vec<Problem>> for CaseError {
    fn from(problems: Vec<Problem>) -> Self {
        Self::Invalid(problems)
    }
}

fn parse_display(
    pointer: &str,
    message: &str,
    line: Option<usize>,
    column: Option<usize>,
) -> String {
    let mut out = String::from("the case cannot be read");
    if let (Some(line), Some(column)) = (line, column) {
        out.push_str(&format!(" at line {line}, column {column}"));
    }
    if !pointer.is_empty() {
        out.push_str(&format!(" ({pointer})"));
    }
    out.push_str(": ");
    out.push_str(message);
    out
}

fn invalid_display(problems: &[Problem]) -> String {
    listed("the case cannot be run", problems)
}

fn structure_display(problems: &[Problem]) -> String {
    listed("the case cannot be read", problems)
}

fn listed(what: &str, problems: &[Problem]) -> String {
    let mut out = match problems.len() {
        1 => format!("{what}: 1 problem"),
        n => format!("{what}: {n} problems"),
    };
    for problem in problems {
        out.push_str("\n  ");
        out.push_str(&problem.to_string());
    }
    out
}

//! Reading a document (TOML or JSON) with the location of any error as a JSON pointer.

use crate::problem::CaseError;
use serde::de::DeserializeOwned;
use serde_path_to_error::{Path, Segment};

/// Parses TOML into `T`, reporting the JSON pointer and line/column of the first error.
pub(crate) fn from_toml_str<T: DeserializeOwned>(text: &str) -> Result<T, CaseError> {
    let deserializer =
        toml::Deserializer::parse(text).map_err(|error| toml_error(text, String::new(), &error))?;
    serde_path_to_error::deserialize(deserializer).map_err(|error| {
        let pointer = json_pointer(error.path());
        toml_error(text, pointer, error.inner())
    })
}

/// Parses JSON into `T`, reporting the JSON pointer and line/column of the first error.
pub(crate) fn from_json_str<T: DeserializeOwned>(text: &str) -> Result<T, CaseError> {
    let mut deserializer = serde_json::Deserializer::from_str(text);
    let value: T = serde_path_to_error::deserialize(&mut deserializer)
        .map_err(|error| json_error(json_pointer(error.path()), error.inner()))?;
    // Trailing characters after the document.
    deserializer
        .end()
        .map_err(|error| json_error(String::new(), &error))?;
    Ok(value)
}

fn toml_error(text: &str, pointer: String, error: &toml::de::Error) -> CaseError {
    let (line, column) = match error.span() {
        Some(span) => {
            let (line, column) = line_column(text, span.start);
            (Some(line), Some(column))
        }
        None => (None, None),
    };
    CaseError::Parse {
        pointer,
        message: error.message().trim_end().to_owned(),
        line,
        column,
    }
}

fn json_error(pointer: String, error: &serde_json::Error) -> CaseError {
    // serde_json's Display appends " at line L column C"; keep the bare message.
    let text = error.to_string();
    let message = match text.rfind(" at line ") {
        Some(at) if error.line() > 0 => text[..at].to_owned(),
        _ => text,
    };
    let known = error.line() > 0;
    CaseError::Parse {
        pointer,
        message,
        line: known.then_some(error.line()),
        column: known.then_some(error.column()),
    }
}

/// 1-based line and column (in characters) of byte `offset` in `text`.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let mut offset = offset.min(text.len());
    while !text.is_char_boundary(offset) {
        offset -= 1;
    }
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    let column = before[line_start..].chars().count() + 1;
    (line, column)
}

/// The path as an RFC 6901 JSON pointer: `/fluid/modle`, `/particles/0/b`.
pub(crate) fn json_pointer(path: &Path) -> String {
    let mut pointer = String::new();
    for segment in path {
        pointer.push('/');
        match segment {
            Segment::Seq { index } => pointer.push_str(&index.to_string()),
            Segment::Map { key } => push_escaped(&mut pointer, key),
            Segment::Enum { variant } => push_escaped(&mut pointer, variant),
            Segment::Unknown => pointer.push('?'),
        }
    }
    pointer
}

/// Appends one reference token, escaped as RFC 6901 asks (`~` as `~0`, `/` as `~1`).
pub(crate) fn push_escaped(pointer: &mut String, token: &str) {
    for c in token.chars() {
        match c {
            '~' => pointer.push_str("~0"),
            '/' => pointer.push_str("~1"),
            c => pointer.push(c),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_column_counts_from_one_in_characters() {
        let text = "a = 1\nbé = 2\n";
        assert_eq!(line_column(text, 0), (1, 1));
        assert_eq!(line_column(text, 6), (2, 1));
        // 'é' is two bytes but one column.
        assert_eq!(line_column(text, text.find('=').unwrap()), (1, 3));
        let second = text.rfind('=').unwrap();
        assert_eq!(line_column(text, second), (2, 4));
    }

    #[test]
    fn pointer_tokens_are_escaped() {
        let mut pointer = String::new();
        push_escaped(&mut pointer, "a/b~c");
        assert_eq!(pointer, "a~1b~0c");
    }
}

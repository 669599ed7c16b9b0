//! Reading a document (TOML or JSON) with the location of any error as a JSON pointer.

use crate::case::{
    Case, ConformationArithmetic, Domain, Fidelity, Flow, Fluid, FluidModel, Formulation, Initial,
    InitialFlow, Motion, Numerics, Output, Particle, RandomParticles, Run, TimeStep,
    TransferKernel,
};
use crate::problem::{CaseError, Problem};
use serde::de::DeserializeOwned;
use serde_json::Value;
use serde_path_to_error::{Path, Segment};

/// Parses a case from TOML: on a structural error, every structural error (see [`every`]).
pub(crate) fn case_from_toml_str(text: &str) -> Result<Case, CaseError> {
    from_toml_str(text).map_err(|first| match toml::from_str::<toml::Table>(text) {
        Ok(doc) => match serde_json::to_value(doc) {
            Ok(doc) => every(&doc, first),
            Err(_) => first,
        },
        Err(_) => first,
    })
}

/// Parses a case from JSON: on a structural error, every structural error (see [`every`]).
pub(crate) fn case_from_json_str(text: &str) -> Result<Case, CaseError> {
    from_json_str(text).map_err(|first| match serde_json::from_str::<Value>(text) {
        Ok(doc) => every(&doc, first),
        Err(_) => first,
    })
}

/// Every structural error of a document that parsed as TOML or JSON but not as a case
/// (unknown fields, missing fields and sections, wrong types, unknown names), found field by
/// field; `first` is the parser's error, which keeps its line and column. With one problem
/// only, `first` itself.
fn every(doc: &Value, first: CaseError) -> CaseError {
    let CaseError::Parse {
        pointer: ref first_pointer,
        ..
    } = first
    else {
        return first;
    };
    let mut found = Vec::new();
    walk(doc, "", CASE, leaf::<Case>, &mut found);
    if found.len() <= 1 {
        return first;
    }
    let mut first_problems = first.problems();
    let mut problems = Vec::with_capacity(found.len());
    for (pointer, message) in found {
        if &pointer == first_pointer && !first_problems.is_empty() {
            problems.push(first_problems.remove(0));
        } else {
            problems.push(Problem::new(pointer, message));
        }
    }
    problems.splice(0..0, first_problems);
    CaseError::Structure(problems)
}

/// One field of a section: its name, whether it is required, and how to check its value.
struct Field {
    name: &'static str,
    required: bool,
    kind: Kind,
}

/// A leaf is checked by deserializing it as its type; a section field by field; an array of
/// sections element by element. `whole` deserializes the value as the field's type, for a
/// section or array that is not an object or array.
enum Kind {
    Leaf(Check),
    Section(&'static [Field], Check),
    Array(&'static [Field], Check, Check),
}

/// The pointer (relative to the value) and message of the first error of a value, if any.
type Check = fn(&Value) -> Option<(String, String)>;

const fn field(name: &'static str, required: bool, kind: Kind) -> Field {
    Field {
        name,
        required,
        kind,
    }
}

/// The fields of [`Case`] and its sections, as their serde derives declare them (a test
/// checks these names against serde's own lists).
const CASE: &[Field] = &[
    field("name", false, Kind::Leaf(leaf::<Option<String>>)),
    field("domain", false, Kind::Section(DOMAIN, leaf::<Domain>)),
    field("flow", true, Kind::Section(FLOW, leaf::<Flow>)),
    field("fluid", true, Kind::Section(FLUID, leaf::<Fluid>)),
    field("initial", false, Kind::Section(INITIAL, leaf::<Initial>)),
    field("numerics", false, Kind::Section(NUMERICS, leaf::<Numerics>)),
    field("run", true, Kind::Section(RUN, leaf::<Run>)),
    field("output", false, Kind::Section(OUTPUT, leaf::<Output>)),
    field(
        "particles",
        false,
        Kind::Array(PARTICLE, leaf::<Vec<Particle>>, leaf::<Particle>),
    ),
    field(
        "random_particles",
        false,
        Kind::Section(RANDOM_PARTICLES, leaf::<Option<RandomParticles>>),
    ),
];
const DOMAIN: &[Field] = &[
    field("lx", false, Kind::Leaf(leaf::<f64>)),
    field("ly", false, Kind::Leaf(leaf::<f64>)),
    field("lz", false, Kind::Leaf(leaf::<f64>)),
];
const FLOW: &[Field] = &[field("re", true, Kind::Leaf(leaf::<f64>))];
const FLUID: &[Field] = &[
    field("model", true, Kind::Leaf(leaf::<FluidModel>)),
    field("de", false, Kind::Leaf(leaf::<Option<f64>>)),
    field("alpha", false, Kind::Leaf(leaf::<Option<f64>>)),
    field("eta_r", false, Kind::Leaf(leaf::<Option<f64>>)),
    field(
        "formulation",
        false,
        Kind::Leaf(leaf::<Option<Formulation>>),
    ),
];
const INITIAL: &[Field] = &[field("flow", false, Kind::Leaf(leaf::<InitialFlow>))];
const NUMERICS: &[Field] = &[
    field("fidelity", false, Kind::Leaf(leaf::<Option<Fidelity>>)),
    field("cells", false, Kind::Leaf(leaf::<Option<u32>>)),
    field("dt", false, Kind::Leaf(leaf::<Option<TimeStep>>)),
    field("lagrangian_spacing", false, Kind::Leaf(leaf::<Option<f64>>)),
    field(
        "transfer_kernel",
        false,
        Kind::Leaf(leaf::<Option<TransferKernel>>),
    ),
    field(
        "conformation_arithmetic",
        false,
        Kind::Leaf(leaf::<Option<ConformationArithmetic>>),
    ),
];
const RUN: &[Field] = &[
    field("t_end", true, Kind::Leaf(leaf::<f64>)),
    field("sample_every", false, Kind::Leaf(leaf::<Option<f64>>)),
    field("checkpoint_every", false, Kind::Leaf(leaf::<Option<f64>>)),
];
const OUTPUT: &[Field] = &[
    field("fields_every", false, Kind::Leaf(leaf::<Option<f64>>)),
    field("profiles_every", false, Kind::Leaf(leaf::<Option<f64>>)),
    field("particle_windows", false, Kind::Leaf(leaf::<Vec<[f64; 2]>>)),
    field("phi_bins", false, Kind::Leaf(leaf::<Option<u32>>)),
];
const PARTICLE: &[Field] = &[
    field("a", true, Kind::Leaf(leaf::<f64>)),
    field("b", true, Kind::Leaf(leaf::<f64>)),
    field("position", true, Kind::Leaf(leaf::<[f64; 3]>)),
    field("orientation", true, Kind::Leaf(leaf::<[f64; 3]>)),
    field("motion", false, Kind::Leaf(leaf::<Motion>)),
    field("density_ratio", false, Kind::Leaf(leaf::<Option<f64>>)),
];
const RANDOM_PARTICLES: &[Field] = &[
    field("count", true, Kind::Leaf(leaf::<u32>)),
    field("a", true, Kind::Leaf(leaf::<f64>)),
    field("b", true, Kind::Leaf(leaf::<f64>)),
    field("seed", true, Kind::Leaf(leaf::<u64>)),
];

fn leaf<T: DeserializeOwned>(value: &Value) -> Option<(String, String)> {
    serde_path_to_error::deserialize::<_, T>(value)
        .err()
        .map(|e| (json_pointer(e.path()), e.inner().to_string()))
}

/// serde's message for an unknown field (`unknown field `x`, expected one of `a`, `b`, `c``).
fn unknown_field(key: &str, fields: &[Field]) -> String {
    let names: Vec<String> = fields.iter().map(|f| format!("`{}`", f.name)).collect();
    let expected = match names.as_slice() {
        [] => return format!("unknown field `{key}`, there are no fields"),
        [one] => one.clone(),
        [a, b] => format!("{a} or {b}"),
        all => format!("one of {}", all.join(", ")),
    };
    format!("unknown field `{key}`, expected {expected}")
}

/// Checks `value` (at `pointer`) as a section of `fields`, pushing every problem.
fn walk(
    value: &Value,
    pointer: &str,
    fields: &[Field],
    whole: Check,
    out: &mut Vec<(String, String)>,
) {
    let Some(map) = value.as_object() else {
        out.extend(whole(value).map(|(p, m)| (format!("{pointer}{p}"), m)));
        return;
    };
    for (key, value) in map {
        let mut at = format!("{pointer}/");
        push_escaped(&mut at, key);
        let Some(field) = fields.iter().find(|f| f.name == key) else {
            out.push((at, unknown_field(key, fields)));
            continue;
        };
        match field.kind {
            Kind::Leaf(check) => out.extend(check(value).map(|(p, m)| (format!("{at}{p}"), m))),
            Kind::Section(fields, whole) => walk(value, &at, fields, whole, out),
            Kind::Array(fields, whole, item) => match value.as_array() {
                Some(items) => {
                    for (i, value) in items.iter().enumerate() {
                        walk(value, &format!("{at}/{i}"), fields, item, out);
                    }
                }
                None => out.extend(whole(value).map(|(p, m)| (format!("{at}{p}"), m))),
            },
        }
    }
    for field in fields
        .iter()
        .filter(|f| f.required && !map.contains_key(f.name))
    {
        let message = <serde_json::Error as serde::de::Error>::missing_field(field.name);
        out.push((pointer.to_owned(), message.to_string()));
    }
}

/// Whether `pointer` (RFC 6901) names a field of the case format: a section (`/fluid`), a
/// field (`/fluid/de`), or a field of an element of `particles` (`/particles/0/a`). `Err` says
/// why not, in the words serde uses for an unknown field.
pub(crate) fn case_field(pointer: &str) -> Result<(), String> {
    let Some(rest) = pointer.strip_prefix('/') else {
        return Err(if pointer.is_empty() {
            "the empty pointer is the whole case, not one field of it".into()
        } else {
            format!("{pointer:?} is not a JSON pointer (it must start with `/`)")
        });
    };
    let tokens: Vec<String> = rest
        .split('/')
        .map(|t| t.replace("~1", "/").replace("~0", "~"))
        .collect();
    let mut fields = CASE;
    let mut at = String::new();
    let mut i = 0;
    while i < tokens.len() {
        let key = &tokens[i];
        let Some(field) = fields.iter().find(|f| f.name == key) else {
            return Err(if at.is_empty() {
                unknown_field(key, fields)
            } else {
                format!("{at}: {}", unknown_field(key, fields))
            });
        };
        at.push('/');
        push_escaped(&mut at, key);
        i += 1;
        match field.kind {
            Kind::Leaf(_) => {
                if i < tokens.len() {
                    return Err(format!("{at} is a value, it has no field {:?}", tokens[i]));
                }
            }
            Kind::Section(inner, _) => fields = inner,
            Kind::Array(inner, _, _) => {
                let Some(index) = tokens.get(i) else { break };
                let canonical = index == "0"
                    || (!index.starts_with('0') && index.bytes().all(|b| b.is_ascii_digit()));
                if index.is_empty() || !canonical || index.parse::<u32>().is_err() {
                    return Err(format!(
                        "{at} is a list: the next token must be an index (0, 1, ...), not {index:?}"
                    ));
                }
                at.push('/');
                at.push_str(index);
                i += 1;
                fields = inner;
            }
        }
    }
    Ok(())
}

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
    fn case_field_names_the_fields_of_the_format() {
        for ok in [
            "/fluid/de",
            "/numerics/cells",
            "/fluid",
            "/name",
            "/particles",
            "/particles/0",
            "/particles/12/a",
            "/random_particles/seed",
            "/run/t_end",
        ] {
            assert_eq!(case_field(ok), Ok(()), "{ok}");
        }
        for bad in [
            "",
            "fluid/de",
            "/fluid/dee",
            "/colour",
            "/fluid/de/x",
            "/particles/x/a",
            "/particles/01/a",
            "/particles/0/c",
            "/run/",
        ] {
            assert!(case_field(bad).is_err(), "{bad}");
        }
        assert!(
            case_field("/fluid/dee")
                .unwrap_err()
                .contains("unknown field `dee`")
        );
    }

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

    /// The field names of the walk's schema are serde's own (read from its unknown-field
    /// message), so a field added to a section cannot be reported as unknown.
    #[test]
    fn the_schema_names_the_fields_serde_knows() {
        fn names<T: DeserializeOwned + std::fmt::Debug>() -> Vec<String> {
            let error = serde_json::from_str::<T>(r#"{"not a field": 0}"#).unwrap_err();
            let text = error.to_string();
            let expected = &text[text.find("expected").expect("an unknown-field message")..];
            expected
                .split('`')
                .skip(1)
                .step_by(2)
                .map(str::to_owned)
                .collect()
        }
        let of = |fields: &[Field]| -> Vec<String> {
            fields.iter().map(|f| f.name.to_owned()).collect()
        };
        assert_eq!(names::<Case>(), of(CASE));
        let message = serde_json::from_str::<Fluid>(r#"{"modle": 0}"#).unwrap_err();
        assert!(
            message
                .to_string()
                .starts_with(&unknown_field("modle", FLUID))
        );
        let message = serde_json::from_str::<Initial>(r#"{"x": 0}"#).unwrap_err();
        assert!(
            message
                .to_string()
                .starts_with(&unknown_field("x", INITIAL))
        );
        assert_eq!(names::<Domain>(), of(DOMAIN));
        assert_eq!(names::<Flow>(), of(FLOW));
        assert_eq!(names::<Fluid>(), of(FLUID));
        assert_eq!(names::<Initial>(), of(INITIAL));
        assert_eq!(names::<Numerics>(), of(NUMERICS));
        assert_eq!(names::<Run>(), of(RUN));
        assert_eq!(names::<Output>(), of(OUTPUT));
        assert_eq!(names::<Particle>(), of(PARTICLE));
        assert_eq!(names::<RandomParticles>(), of(RANDOM_PARTICLES));
    }

    #[test]
    fn pointer_tokens_are_escaped() {
        let mut pointer = String::new();
        push_escaped(&mut pointer, "a/b~c");
        assert_eq!(pointer, "a~1b~0c");
    }
}

//! Canonical JSON (compact, object keys sorted) and its BLAKE3 hash.
//!
//! The keys are sorted here rather than by relying on `serde_json::Map` being a `BTreeMap`,
//! so the output does not change if another crate of the build turns on serde_json's
//! `preserve_order` feature.

use serde::Serialize;
use serde_json::Value;

/// Compact JSON of `value` with the keys of every object in sorted (byte) order.
///
/// Numbers are written by serde_json (shortest form that reads back to the same `f64`), so
/// parsing the output and writing it again gives the same text. A non-finite float, which only
/// an unvalidated case can hold, is written as `null`.
pub(crate) fn to_canonical_json<T: Serialize>(value: &T) -> String {
    // Serializing to a `Value` fails only for maps with non-string keys, which no type of this
    // crate has.
    let value = serde_json::to_value(value).expect("case types serialize to JSON");
    let mut out = String::new();
    write_sorted(&value, &mut out);
    out
}

/// `"blake3:"` and the hex BLAKE3 hash of `text`.
pub(crate) fn hash_str(text: &str) -> String {
    format!("blake3:{}", blake3::hash(text.as_bytes()).to_hex())
}

fn write_sorted(value: &Value, out: &mut String) {
    match value {
        Value::Object(map) => {
            let mut entries: Vec<(&String, &Value)> = map.iter().collect();
            entries.sort_by(|x, y| x.0.cmp(y.0));
            out.push('{');
            for (i, (key, item)) in entries.into_iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                out.push_str(&Value::String(key.clone()).to_string());
                out.push(':');
                write_sorted(item, out);
            }
            out.push('}');
        }
        Value::Array(items) => {
            out.push('[');
            for (i, item) in items.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                write_sorted(item, out);
            }
            out.push(']');
        }
        scalar => out.push_str(&scalar.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_sorted_at_every_level_and_output_is_compact() {
        let value = serde_json::json!({"b": 1, "a": {"d": [2, {"z": 1, "y": 2}], "c": "x"}});
        assert_eq!(
            to_canonical_json(&value),
            r#"{"a":{"c":"x","d":[2,{"y":2,"z":1}]},"b":1}"#
        );
    }

    #[test]
    fn hash_has_prefix_and_64_hex_digits() {
        let hash = hash_str("{}");
        let hex = hash.strip_prefix("blake3:").unwrap();
        assert_eq!(hex.len(), 64);
        assert!(hex.chars().all(|c| c.is_ascii_hexdigit()));
        assert_ne!(hash, hash_str("[]"));
    }
}

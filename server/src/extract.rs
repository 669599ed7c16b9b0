//! Request extractors whose rejections are problem+json answers.

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::{HeaderMap, header};
use futures_util::StreamExt;
use serde::de::DeserializeOwned;
use shearflow_protocol::FieldProblem;

use crate::AppState;
use crate::error::ApiError;

/// A body over the limit is still read (and dropped) up to this many times the limit, so
/// that the client gets the 413 answer instead of a connection reset mid-upload.
const DRAIN_FACTOR: usize = 16;

/// The body of a request, read up to `limit` bytes.
pub(crate) async fn body_bytes(req: Request, limit: usize) -> Result<Bytes, ApiError> {
    let too_large =
        || ApiError::PayloadTooLarge(format!("the request body is larger than {limit} bytes"));
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<usize>().ok());
    if declared.is_some_and(|n| n > limit.saturating_mul(DRAIN_FACTOR)) {
        return Err(too_large());
    }
    let mut stream = req.into_body().into_data_stream();
    let mut buffer = Vec::new();
    let mut seen = 0usize;
    while let Some(chunk) = stream.next().await {
        let chunk = chunk
            .map_err(|e| ApiError::bad_request(format!("the request body cannot be read: {e}")))?;
        seen += chunk.len();
        if seen > limit.saturating_mul(DRAIN_FACTOR) {
            return Err(too_large());
        }
        if seen <= limit {
            buffer.extend_from_slice(&chunk);
        }
    }
    if seen > limit {
        return Err(too_large());
    }
    Ok(Bytes::from(buffer))
}

/// Refuses a body that is not declared as JSON.
pub(crate) fn require_json(headers: &HeaderMap) -> Result<(), ApiError> {
    let content_type = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let essence = content_type.split(';').next().unwrap_or("").trim();
    if essence.eq_ignore_ascii_case("application/json") {
        Ok(())
    } else {
        Err(ApiError::UnsupportedMediaType(format!(
            "the body must be application/json, not {content_type:?}"
        )))
    }
}

/// Parses a JSON body into `T`: a syntax error is a 400, a well-formed document of the wrong
/// shape a 422, both naming the JSON pointer.
pub(crate) fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    let mut deserializer = serde_json::Deserializer::from_slice(bytes);
    let result: Result<T, _> = serde_path_to_error::deserialize(&mut deserializer);
    let value = result.map_err(|e| {
        let pointer = pointer_of(e.path());
        let inner = e.into_inner();
        if inner.is_syntax() || inner.is_eof() {
            ApiError::BadRequest {
                detail: "the request body is not valid JSON".into(),
                problems: vec![FieldProblem {
                    pointer,
                    message: inner.to_string(),
                }],
            }
        } else {
            ApiError::invalid_body(pointer, inner.to_string())
        }
    })?;
    deserializer.end().map_err(|e| ApiError::BadRequest {
        detail: "the request body is not valid JSON".into(),
        problems: vec![FieldProblem {
            pointer: String::new(),
            message: e.to_string(),
        }],
    })?;
    Ok(value)
}

fn pointer_of(path: &serde_path_to_error::Path) -> String {
    use serde_path_to_error::Segment;
    let mut pointer = String::new();
    for segment in path {
        pointer.push('/');
        let token = match segment {
            Segment::Seq { index } => index.to_string(),
            Segment::Map { key } => key.clone(),
            Segment::Enum { variant } => variant.clone(),
            Segment::Unknown => "?".into(),
        };
        pointer.push_str(&token.replace('~', "~0").replace('/', "~1"));
    }
    pointer
}

/// A JSON body parsed into `T`, with problem+json rejections.
#[derive(Debug)]
pub(crate) struct JsonBody<T>(pub(crate) T);

impl<T: DeserializeOwned> FromRequest<AppState> for JsonBody<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &AppState) -> Result<Self, ApiError> {
        require_json(req.headers())?;
        let bytes = body_bytes(req, state.config.max_body_bytes).await?;
        parse_json(&bytes).map(JsonBody)
    }
}

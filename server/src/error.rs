//! The HTTP layer's one error type: every error answer is `application/problem+json`
//! (RFC 9457) with every field problem listed. Internal errors are logged, not echoed.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use shearflow_protocol::{FieldProblem, PROBLEM_JSON, ProblemDetails};

use crate::blobs::BlobError;
use crate::store::StoreError;

/// An error answer.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// 400: the request cannot be read (malformed JSON, bad query or header).
    #[error("bad request: {detail}")]
    BadRequest {
        /// What is wrong.
        detail: String,
        /// Where.
        problems: Vec<FieldProblem>,
    },
    /// 401: no token, or an unknown one.
    #[error("unauthorized: {0}")]
    Unauthorized(String),
    /// 403: the token's role may not do this.
    #[error("forbidden: {0}")]
    Forbidden(String),
    /// 403: a cross-site request (foreign `Origin`) or a foreign `Host` (`crate::guard`).
    #[error("cross-site request refused: {0:?}")]
    CrossSite(Vec<FieldProblem>),
    /// 404.
    #[error("not found: {0}")]
    NotFound(String),
    /// 405.
    #[error("method not allowed")]
    MethodNotAllowed,
    /// 409: the lease token is not the run's live lease.
    #[error("stale lease on run {0}")]
    StaleLease(i64),
    /// 409: the run's state does not allow this.
    #[error("conflict: {detail}")]
    Conflict {
        /// The problem type (last path segment).
        kind: &'static str,
        /// What is wrong.
        detail: String,
    },
    /// 416: the Range header names no byte of the artifact.
    #[error("range not satisfiable: {0}")]
    RangeNotSatisfiable(String),
    /// 507: the artifact store or the database is full, or refuses writes; nothing was stored.
    #[error("insufficient storage: {detail}")]
    InsufficientStorage {
        /// `storage-full` or `storage-unwritable`.
        kind: &'static str,
        /// The operating system's reason.
        detail: String,
    },
    /// 500 with its reason shown: a stored artifact no longer matches its hash.
    #[error("corrupt artifact: {0}")]
    CorruptArtifact(String),
    /// 413.
    #[error("payload too large: {0}")]
    PayloadTooLarge(String),
    /// 415.
    #[error("unsupported media type: {0}")]
    UnsupportedMediaType(String),
    /// 422: readable, but not acceptable (an invalid case, a reused idempotency key).
    #[error("unprocessable: {detail}")]
    Unprocessable {
        /// What is wrong.
        detail: String,
        /// Every problem with its JSON pointer.
        problems: Vec<FieldProblem>,
        /// The problem type (last path segment).
        kind: &'static str,
    },
    /// 500: logged with its cause; the client sees a generic message.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ApiError {
    /// A 422 listing `problems` of a case.
    pub(crate) fn invalid_case(problems: Vec<FieldProblem>) -> Self {
        let detail = match problems.len() {
            1 => "the case cannot be run: 1 problem".to_string(),
            n => format!("the case cannot be run: {n} problems"),
        };
        ApiError::Unprocessable {
            detail,
            problems,
            kind: "invalid-case",
        }
    }

    /// A 422 for a request body that is JSON but not of the expected shape.
    pub(crate) fn invalid_body(pointer: String, message: String) -> Self {
        ApiError::Unprocessable {
            detail: "the request body is not acceptable".into(),
            problems: vec![FieldProblem { pointer, message }],
            kind: "invalid-body",
        }
    }

    /// A 400 with one detail.
    pub(crate) fn bad_request(detail: impl Into<String>) -> Self {
        ApiError::BadRequest {
            detail: detail.into(),
            problems: Vec::new(),
        }
    }

    fn status(&self) -> StatusCode {
        match self {
            ApiError::BadRequest { .. } => StatusCode::BAD_REQUEST,
            ApiError::Unauthorized(_) => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden(_) | ApiError::CrossSite(_) => StatusCode::FORBIDDEN,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::StaleLease(_) | ApiError::Conflict { .. } => StatusCode::CONFLICT,
            ApiError::RangeNotSatisfiable(_) => StatusCode::RANGE_NOT_SATISFIABLE,
            ApiError::InsufficientStorage { .. } => StatusCode::INSUFFICIENT_STORAGE,
            ApiError::CorruptArtifact(_) => StatusCode::INTERNAL_SERVER_ERROR,
            ApiError::PayloadTooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::Unprocessable { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// The problem document of this error.
    pub fn details(&self) -> ProblemDetails {
        let status = self.status();
        let (kind, detail, problems) = match self {
            ApiError::BadRequest { detail, problems } => {
                ("bad-request", detail.clone(), problems.clone())
            }
            ApiError::Unauthorized(d) => ("unauthorized", d.clone(), Vec::new()),
            ApiError::Forbidden(d) => ("forbidden", d.clone(), Vec::new()),
            ApiError::CrossSite(problems) => (
                "cross-site",
                "refused: this request could come from a web page (docs/service.md)".into(),
                problems.clone(),
            ),
            ApiError::NotFound(d) => ("not-found", d.clone(), Vec::new()),
            ApiError::MethodNotAllowed => (
                "method-not-allowed",
                "this path does not take this method".into(),
                Vec::new(),
            ),
            ApiError::StaleLease(id) => (
                "stale-lease",
                format!(
                    "the lease token is not the live lease of run {id}: stop and discard the \
                     attempt"
                ),
                Vec::new(),
            ),
            ApiError::Conflict { kind, detail } => (*kind, detail.clone(), Vec::new()),
            ApiError::RangeNotSatisfiable(d) => ("range-not-satisfiable", d.clone(), Vec::new()),
            ApiError::InsufficientStorage { kind, detail } => (*kind, detail.clone(), Vec::new()),
            ApiError::CorruptArtifact(d) => ("artifact-corrupt", d.clone(), Vec::new()),
            ApiError::PayloadTooLarge(d) => ("payload-too-large", d.clone(), Vec::new()),
            ApiError::UnsupportedMediaType(d) => ("unsupported-media-type", d.clone(), Vec::new()),
            ApiError::Unprocessable {
                detail,
                problems,
                kind,
            } => (*kind, detail.clone(), problems.clone()),
            ApiError::Internal(_) => (
                "internal",
                "the server failed; the error is logged".into(),
                Vec::new(),
            ),
        };
        ProblemDetails {
            kind: format!("/problems/{kind}"),
            title: status.canonical_reason().unwrap_or("Error").to_string(),
            status: status.as_u16(),
            detail,
            problems,
        }
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound => ApiError::NotFound("no such run".into()),
            StoreError::StaleLease { run_id } => ApiError::StaleLease(run_id),
            StoreError::Conflict { kind, detail } => ApiError::Conflict { kind, detail },
            StoreError::Invalid(detail) => ApiError::Unprocessable {
                detail,
                problems: Vec::new(),
                kind: "invalid-body",
            },
            StoreError::IdempotencyMismatch => ApiError::Unprocessable {
                detail: "this Idempotency-Key was used before with a different body".into(),
                problems: Vec::new(),
                kind: "idempotency-key-reused",
            },
            e if e.is_disk_full() => ApiError::InsufficientStorage {
                kind: "storage-full",
                detail: format!("nothing was stored: {e}; retry once there is space"),
            },
            other => ApiError::Internal(other.to_string()),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        match &self {
            ApiError::Internal(cause) => tracing::error!(error.message = %cause, "internal error"),
            ApiError::CorruptArtifact(cause) => {
                tracing::error!(error.message = %cause, "refused to serve a corrupt artifact")
            }
            ApiError::InsufficientStorage { detail, .. } => {
                tracing::error!(error.message = %detail, "artifact store refused a write")
            }
            _ => {}
        }
        let body = serde_json::to_vec(&self.details()).expect("problem serialises");
        let mut response = (status, body).into_response();
        let headers = response.headers_mut();
        headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        if status == StatusCode::UNAUTHORIZED {
            headers.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        response
    }
}

impl From<BlobError> for ApiError {
    fn from(e: BlobError) -> Self {
        match e {
            BlobError::HashMismatch { .. } => ApiError::Unprocessable {
                detail: format!("{e}; nothing was stored"),
                problems: Vec::new(),
                kind: "hash-mismatch",
            },
            BlobError::TooLarge { .. } => ApiError::PayloadTooLarge(e.to_string()),
            BlobError::Body(d) => ApiError::bad_request(format!("reading the upload: {d}")),
            BlobError::Full(_) => ApiError::InsufficientStorage {
                kind: "storage-full",
                detail: format!("{e}; nothing was stored, earlier artifacts are intact"),
            },
            BlobError::Unwritable(_) => ApiError::InsufficientStorage {
                kind: "storage-unwritable",
                detail: format!("{e}; nothing was stored, earlier artifacts are intact"),
            },
            BlobError::Corrupt { .. } => {
                ApiError::CorruptArtifact(format!("{e}; it is not served (the error is logged)"))
            }
            other => ApiError::Internal(other.to_string()),
        }
    }
}

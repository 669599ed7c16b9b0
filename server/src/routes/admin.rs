//! The artifact store's fault switch: a test hook, present only when the server was started
//! with `SHEARFLOW_FAULT_INJECTION=1`, for admins only, and not in the OpenAPI document.
//!
//! `PUT /v1/admin/faults` with `{"artifact_writes": "full"}` makes every later blob write fail
//! as if the disk were full (`ENOSPC`), `"read_only"` as if it were mounted read-only
//! (`EROFS`), `null` clears it; `GET` shows the switch.

use axum::Json;
use axum::extract::State;
use serde::{Deserialize, Serialize};

use crate::AppState;
use crate::auth::Auth;
use crate::blobs::WriteFault;
use crate::error::ApiError;
use crate::extract::JsonBody;
use crate::store::Role;

/// The faults in force.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct Faults {
    /// How blob writes fail, if they do.
    #[serde(default)]
    artifact_writes: Option<WriteFault>,
}

pub(crate) async fn set_faults(
    State(state): State<AppState>,
    auth: Auth,
    JsonBody(faults): JsonBody<Faults>,
) -> Result<Json<Faults>, ApiError> {
    auth.require(&[Role::Admin])?;
    if !state.blobs.set_fault(faults.artifact_writes) {
        return Err(ApiError::NotFound("no such path".into()));
    }
    tracing::warn!(fault = ?faults.artifact_writes, "artifact write fault set");
    Ok(Json(Faults {
        artifact_writes: state.blobs.fault(),
    }))
}

pub(crate) async fn faults(
    State(state): State<AppState>,
    auth: Auth,
) -> Result<Json<Faults>, ApiError> {
    auth.require(&[Role::Admin])?;
    Ok(Json(Faults {
        artifact_writes: state.blobs.fault(),
    }))
}

//! Bearer tokens, stored hashed, and the roles they carry.
//!
//! A token is 32 random bytes from the operating system, shown once as `sf_` + hex. The
//! database keeps only `blake3:` + hex of the token text: the tokens are uniformly random, so a
//! fast hash is enough (a password hash guards low-entropy secrets, which these are not).
//!
//! While no token is active and the server is bound to a loopback address, requests without a
//! token act as the admin `local` (the embedded default of `shearflow up`). Once any token is
//! active, every request needs one. The server refuses to bind elsewhere without tokens.

use std::io::Read;

use axum::extract::FromRequestParts;
use axum::http::header;
use axum::http::request::Parts;

use crate::AppState;
use crate::error::ApiError;
use crate::store::{Principal, Role, Store, StoreError};

/// `n` random bytes from the operating system, as hex.
pub(crate) fn random_hex(n: usize) -> String {
    let mut bytes = vec![0u8; n];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut bytes))
        .expect("reading /dev/urandom");
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The stored form of a token.
pub fn hash_token(token: &str) -> String {
    format!("blake3:{}", blake3::hash(token.as_bytes()).to_hex())
}

/// Creates a token for `principal` with `role`; returns the secret (shown once).
pub async fn create_token(
    store: &Store,
    principal: &str,
    role: Role,
) -> Result<String, StoreError> {
    let token = format!("sf_{}", random_hex(32));
    store
        .insert_token(principal, role, &hash_token(&token))
        .await?;
    Ok(token)
}

/// The principal a request speaks for.
#[derive(Debug, Clone)]
pub(crate) struct Auth(pub(crate) Principal);

impl Auth {
    /// Refuses roles other than `roles`.
    pub(crate) fn require(&self, roles: &[Role]) -> Result<(), ApiError> {
        if roles.contains(&self.0.role) {
            Ok(())
        } else {
            Err(ApiError::Forbidden(format!(
                "a {} token may not do this",
                self.0.role.as_str()
            )))
        }
    }

    /// Whether this principal may see runs owned by `owner`.
    pub(crate) fn may_see(&self, owner: &str) -> bool {
        self.0.role == Role::Admin || self.0.name == owner
    }
}

impl FromRequestParts<AppState> for Auth {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        let presented = match parts.headers.get(header::AUTHORIZATION) {
            None => None,
            Some(value) => {
                let text = value
                    .to_str()
                    .map_err(|_| ApiError::Unauthorized("unreadable Authorization".into()))?;
                let token = text
                    .strip_prefix("Bearer ")
                    .or_else(|| text.strip_prefix("bearer "))
                    .ok_or_else(|| {
                        ApiError::Unauthorized("Authorization must be `Bearer <token>`".into())
                    })?;
                Some(token.trim().to_owned())
            }
        };
        match presented {
            Some(token) => match state.store.principal_for(&hash_token(&token)).await? {
                Some(principal) => Ok(Auth(principal)),
                None => Err(ApiError::Unauthorized("unknown or revoked token".into())),
            },
            None => {
                if state.config.require_tokens || state.store.any_active_token().await? {
                    Err(ApiError::Unauthorized("a bearer token is required".into()))
                } else {
                    Ok(Auth(Principal {
                        name: "local".into(),
                        role: Role::Admin,
                    }))
                }
            }
        }
    }
}

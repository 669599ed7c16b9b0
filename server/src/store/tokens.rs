//! Tokens: roles, principals, and the store's token records (their SQL: `store/sql/tokens.rs`).
//! A token's secret is never stored, only its hash.

use serde::Serialize;

use super::{Result, Store, read, write_tx};

/// Roles a token can have.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Submits, reads and cancels its own runs.
    User,
    /// Leases runs and writes only the runs it holds.
    Worker,
    /// Everything.
    Admin,
}

impl Role {
    /// The stored name.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::User => "user",
            Role::Worker => "worker",
            Role::Admin => "admin",
        }
    }

    /// The role named `s`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "user" => Some(Role::User),
            "worker" => Some(Role::Worker),
            "admin" => Some(Role::Admin),
            _ => None,
        }
    }
}

/// Who a request speaks for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Principal {
    /// The name runs are owned by.
    pub name: String,
    /// What it may do.
    pub role: Role,
}

/// A token as stored (its secret is never stored, nor shown again).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenRow {
    /// Its number, for `revoke_token`.
    pub id: i64,
    /// The principal it speaks for.
    pub principal: String,
    /// What it may do.
    pub role: Role,
    /// When it was created (RFC 3339).
    pub created_at: String,
    /// When it was revoked (RFC 3339), if it was.
    pub revoked_at: Option<String>,
}

impl Store {
    /// Whether any token is active (then every request needs one).
    pub async fn any_active_token(&self) -> Result<bool> {
        read!(self, |pool, sql| sql::tokens::any_active(pool).await)
    }

    /// Stores a token by its hash.
    pub async fn insert_token(&self, principal: &str, role: Role, token_hash: &str) -> Result<()> {
        let (principal, token_hash) = (principal.to_owned(), token_hash.to_owned());
        write_tx!(self, |tx, sql| {
            sql::tokens::insert_in(tx, &principal, role, &token_hash).await
        })
    }

    /// Revokes every active token of `principal` with `role`.
    pub async fn revoke_tokens(&self, principal: &str, role: Role) -> Result<u64> {
        let principal = principal.to_owned();
        write_tx!(self, |tx, sql| {
            sql::tokens::revoke_all_in(tx, &principal, role).await
        })
    }

    /// Every token, oldest first.
    pub async fn tokens(&self) -> Result<Vec<TokenRow>> {
        read!(self, |pool, sql| sql::tokens::all(pool).await)
    }

    /// Revokes token `id` (from [`Store::tokens`]); `false` if it was revoked already,
    /// [`super::StoreError::NotFound`] if there is none.
    pub async fn revoke_token(&self, id: i64) -> Result<bool> {
        write_tx!(self, |tx, sql| sql::tokens::revoke_in(tx, id).await)
    }

    /// The principal of an active token, by the token's hash.
    pub async fn principal_for(&self, token_hash: &str) -> Result<Option<Principal>> {
        read!(self, |pool, sql| sql::tokens::principal_for(
            pool, token_hash
        )
        .await)
    }
}

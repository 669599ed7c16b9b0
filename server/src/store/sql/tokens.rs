//! Tokens: stored by the hash of their secret, revoked by id or by principal and role.

use sqlx::Row;

use super::{Conn, DbRow, FOR_UPDATE, Pool};
use crate::clock::{now_ms, rfc3339};
use crate::store::{Principal, Result, Role, StoreError, TokenRow};

/// The `role` column of a `tokens` row.
fn role_of(row: &DbRow) -> Result<Role> {
    let role: String = row.try_get("role")?;
    Role::parse(&role).ok_or_else(|| StoreError::Corrupt(format!("role {role:?}")))
}

/// Whether any token is active.
pub(crate) async fn any_active(pool: &Pool) -> Result<bool> {
    let row = sqlx::query("SELECT 1 FROM tokens WHERE revoked_at IS NULL LIMIT 1")
        .fetch_optional(pool)
        .await?;
    Ok(row.is_some())
}

/// Stores a token by its hash.
pub(crate) async fn insert_in(
    tx: &mut Conn,
    principal: &str,
    role: Role,
    token_hash: &str,
) -> Result<()> {
    sqlx::query(
        "INSERT INTO tokens (principal, role, token_hash, created_at) VALUES ($1, $2, $3, $4)",
    )
    .bind(principal)
    .bind(role.as_str())
    .bind(token_hash)
    .bind(now_ms())
    .execute(&mut *tx)
    .await?;
    Ok(())
}

/// Revokes every active token of `principal` with `role`.
pub(crate) async fn revoke_all_in(tx: &mut Conn, principal: &str, role: Role) -> Result<u64> {
    let done = sqlx::query(
        "UPDATE tokens SET revoked_at = $1 WHERE principal = $2 AND role = $3 \
         AND revoked_at IS NULL",
    )
    .bind(now_ms())
    .bind(principal)
    .bind(role.as_str())
    .execute(&mut *tx)
    .await?;
    Ok(done.rows_affected())
}

/// Every token, oldest first.
pub(crate) async fn all(pool: &Pool) -> Result<Vec<TokenRow>> {
    let rows =
        sqlx::query("SELECT id, principal, role, created_at, revoked_at FROM tokens ORDER BY id")
            .fetch_all(pool)
            .await?;
    rows.iter()
        .map(|row| {
            Ok(TokenRow {
                id: row.try_get("id")?,
                principal: row.try_get("principal")?,
                role: role_of(row)?,
                created_at: rfc3339(row.try_get("created_at")?),
                revoked_at: row.try_get::<Option<i64>, _>("revoked_at")?.map(rfc3339),
            })
        })
        .collect()
}

/// Revokes token `id`; `false` if it was revoked already, [`StoreError::NotFound`] if there
/// is none.
pub(crate) async fn revoke_in(tx: &mut Conn, id: i64) -> Result<bool> {
    let revoked_at: Option<Option<i64>> = sqlx::query_scalar(&format!(
        "SELECT revoked_at FROM tokens WHERE id = $1{FOR_UPDATE}"
    ))
    .bind(id)
    .fetch_optional(&mut *tx)
    .await?;
    match revoked_at {
        None => Err(StoreError::NotFound),
        Some(Some(_)) => Ok(false),
        Some(None) => {
            sqlx::query("UPDATE tokens SET revoked_at = $1 WHERE id = $2")
                .bind(now_ms())
                .bind(id)
                .execute(&mut *tx)
                .await?;
            Ok(true)
        }
    }
}

/// The principal of an active token, by the token's hash.
pub(crate) async fn principal_for(pool: &Pool, token_hash: &str) -> Result<Option<Principal>> {
    let row = sqlx::query(
        "SELECT principal, role FROM tokens WHERE token_hash = $1 AND revoked_at IS NULL",
    )
    .bind(token_hash)
    .fetch_optional(pool)
    .await?;
    row.map(|row| {
        Ok(Principal {
            name: row.try_get("principal")?,
            role: role_of(&row)?,
        })
    })
    .transpose()
}

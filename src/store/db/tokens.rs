use sqlx::Row;

use super::Db;
use crate::store::StoreError;

#[derive(Debug, Clone, sqlx::FromRow)]
pub struct TokenRow {
    pub id: String,
    pub name: String,
    pub scopes: String,
    pub created_at: String,
    pub revoked_at: Option<String>,
}

impl Db {
    pub async fn count_tokens(&self) -> Result<i64, StoreError> {
        let r = sqlx::query("SELECT COUNT(*) AS n FROM tokens")
            .fetch_one(&self.pool)
            .await?;
        Ok(r.try_get("n")?)
    }

    pub async fn insert_token(&self, t: &TokenRow, secret_hash: &str) -> Result<(), StoreError> {
        sqlx::query("INSERT INTO tokens (id, name, scopes, secret_hash, created_at) VALUES ($1, $2, $3, $4, $5)")
            .bind(&t.id)
            .bind(&t.name)
            .bind(&t.scopes)
            .bind(secret_hash)
            .bind(&t.created_at)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// The live (not revoked) token with this secret hash.
    pub async fn token_by_hash(&self, secret_hash: &str) -> Result<Option<TokenRow>, StoreError> {
        let r = sqlx::query_as::<_, TokenRow>(
            "SELECT id, name, scopes, created_at, revoked_at FROM tokens WHERE secret_hash = $1 AND revoked_at IS NULL",
        )
        .bind(secret_hash)
        .fetch_optional(&self.pool)
        .await?;
        Ok(r)
    }

    pub async fn tokens(&self) -> Result<Vec<TokenRow>, StoreError> {
        let rows =
            sqlx::query_as::<_, TokenRow>("SELECT id, name, scopes, created_at, revoked_at FROM tokens ORDER BY id")
                .fetch_all(&self.pool)
                .await?;
        Ok(rows)
    }

    /// Revokes a token; `Ok(false)` when no live token has this id.
    pub async fn revoke_token(&self, id: &str, at: &str) -> Result<bool, StoreError> {
        let res = sqlx::query("UPDATE tokens SET revoked_at = $1 WHERE id = $2 AND revoked_at IS NULL")
            .bind(at)
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(res.rows_affected() > 0)
    }
}

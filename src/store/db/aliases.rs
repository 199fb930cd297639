use sqlx::Row;

use super::Db;
use crate::store::StoreError;

#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct AliasMove {
    pub name: String,
    pub policy_id: String,
    pub previous: Option<String>,
    pub at: String,
}

impl Db {
    pub async fn alias(&self, name: &str) -> Result<Option<String>, StoreError> {
        let r = sqlx::query("SELECT policy_id FROM aliases WHERE name = $1")
            .bind(name)
            .fetch_optional(&self.pool)
            .await?;
        Ok(r.map(|r| r.try_get::<String, _>("policy_id")).transpose()?)
    }

    pub async fn aliases(&self) -> Result<Vec<(String, String, String)>, StoreError> {
        let rows = sqlx::query("SELECT name, policy_id, updated_at FROM aliases ORDER BY name")
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|r| Ok((r.try_get("name")?, r.try_get("policy_id")?, r.try_get("updated_at")?)))
            .collect::<Result<_, sqlx::Error>>()
            .map_err(Into::into)
    }

    /// Points `name` at `policy_id` and records the move; returns the previous target.
    pub async fn move_alias(&self, name: &str, policy_id: &str, at: &str) -> Result<Option<String>, StoreError> {
        let mut tx = self.begin_write().await?;
        let prev = sqlx::query("SELECT policy_id FROM aliases WHERE name = $1")
            .bind(name)
            .fetch_optional(&mut *tx)
            .await?
            .map(|r| r.try_get::<String, _>("policy_id"))
            .transpose()?;
        if prev.is_some() {
            sqlx::query("UPDATE aliases SET policy_id = $2, updated_at = $3 WHERE name = $1")
                .bind(name)
                .bind(policy_id)
                .bind(at)
                .execute(&mut *tx)
                .await?;
        } else {
            sqlx::query("INSERT INTO aliases (name, policy_id, updated_at) VALUES ($1, $2, $3)")
                .bind(name)
                .bind(policy_id)
                .bind(at)
                .execute(&mut *tx)
                .await?;
        }
        sqlx::query("INSERT INTO alias_history (name, policy_id, previous, at) VALUES ($1, $2, $3, $4)")
            .bind(name)
            .bind(policy_id)
            .bind(&prev)
            .bind(at)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(prev)
    }

    /// Every move of an alias, newest first.
    pub async fn alias_history(&self, name: &str) -> Result<Vec<AliasMove>, StoreError> {
        Ok(sqlx::query_as::<_, AliasMove>(
            "SELECT name, policy_id, previous, at FROM alias_history WHERE name = $1 ORDER BY id DESC",
        )
        .bind(name)
        .fetch_all(&self.pool)
        .await?)
    }
}

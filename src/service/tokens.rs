//! Token management (admin): create, list, revoke.

use serde::Serialize;

use super::Warden;
use crate::auth::{self, Scopes};
use crate::error::ApiError;
use crate::store::{TokenRow, new_id, now_rfc3339};

/// A token as listed (never the secret).
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct TokenInfo {
    pub id: String,
    pub name: String,
    pub scopes: Vec<String>,
    pub created_at: String,
    pub revoked_at: Option<String>,
}

/// A freshly created token: the only time its secret is visible.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct NewToken {
    #[serde(flatten)]
    pub info: TokenInfo,
    pub secret: String,
}

impl From<TokenRow> for TokenInfo {
    fn from(r: TokenRow) -> Self {
        TokenInfo {
            id: r.id,
            name: r.name,
            scopes: r.scopes.split(',').map(str::to_string).collect(),
            created_at: r.created_at,
            revoked_at: r.revoked_at,
        }
    }
}

impl Warden {
    pub async fn create_token(&self, name: &str, scopes: Scopes) -> Result<NewToken, ApiError> {
        let secret = auth::new_secret();
        let row = TokenRow {
            id: new_id("tok_"),
            name: name.to_string(),
            scopes: scopes.to_list(),
            created_at: now_rfc3339(),
            revoked_at: None,
        };
        self.db.insert_token(&row, &auth::hash_secret(&secret)).await?;
        tracing::info!(token_id = %row.id, scopes = %row.scopes, "token created");
        Ok(NewToken {
            info: row.into(),
            secret,
        })
    }

    pub async fn list_tokens(&self) -> Result<Vec<TokenInfo>, ApiError> {
        Ok(self.db.tokens().await?.into_iter().map(TokenInfo::from).collect())
    }

    pub async fn revoke_token(&self, id: &str) -> Result<(), ApiError> {
        if !self.db.revoke_token(id, &now_rfc3339()).await? {
            return Err(ApiError::not_found(format!("no live token with id `{id}`")));
        }
        tracing::info!(token_id = %id, "token revoked");
        Ok(())
    }
}

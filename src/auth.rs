//! API tokens and scopes. Only a token's sha256 is stored; the secret is shown once.

use std::fmt;
use std::str::FromStr;

use rand::RngExt;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// What a token may do. `admin` implies every other scope.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Scope {
    /// Every GET.
    Read,
    /// Uploads, job submission and cancellation, alias moves.
    Write,
    /// Action (act) calls.
    Infer,
    /// Tokens and deletions; implies the others.
    Admin,
}

impl Scope {
    pub const ALL: [Scope; 4] = [Scope::Read, Scope::Write, Scope::Infer, Scope::Admin];

    pub fn as_str(self) -> &'static str {
        match self {
            Scope::Read => "read",
            Scope::Write => "write",
            Scope::Infer => "infer",
            Scope::Admin => "admin",
        }
    }
}

impl fmt::Display for Scope {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Scope {
    type Err = AuthError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Scope::ALL
            .into_iter()
            .find(|x| x.as_str() == s.trim())
            .ok_or_else(|| AuthError::BadScope(s.to_string()))
    }
}

/// A set of scopes, stored as a comma-separated list.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Scopes(pub Vec<Scope>);

impl Scopes {
    pub fn parse(list: &str) -> Result<Self, AuthError> {
        let mut v: Vec<Scope> = list
            .split(',')
            .filter(|s| !s.trim().is_empty())
            .map(Scope::from_str)
            .collect::<Result<_, _>>()?;
        if v.is_empty() {
            return Err(AuthError::BadScope(list.to_string()));
        }
        v.sort();
        v.dedup();
        Ok(Scopes(v))
    }

    pub fn allows(&self, needed: Scope) -> bool {
        self.0.contains(&Scope::Admin) || self.0.contains(&needed)
    }

    pub fn to_list(&self) -> String {
        self.0.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(",")
    }
}

#[derive(Debug, Clone, thiserror::Error)]
pub enum AuthError {
    #[error("missing credentials: send `Authorization: Bearer <token>` (gRPC metadata `authorization`)")]
    Missing,
    #[error("invalid or revoked token")]
    Invalid,
    #[error("this token lacks the `{needed}` scope (it has: {has})")]
    Scope { needed: Scope, has: String },
    #[error("unknown scope `{0}`; scopes are read, write, infer, admin (comma-separated)")]
    BadScope(String),
}

/// Prefix of every token secret, so leaked tokens are recognisable by scanners.
pub const TOKEN_PREFIX: &str = "wdn_";

/// A fresh random token secret (256 bits).
pub fn new_secret() -> String {
    let bytes: [u8; 32] = rand::rng().random();
    format!("{TOKEN_PREFIX}{}", hex::encode(bytes))
}

/// The stored form of a secret.
pub fn hash_secret(secret: &str) -> String {
    hex::encode(Sha256::digest(secret.as_bytes()))
}

/// Extracts the token from an `Authorization` header value.
pub fn bearer(header: Option<&str>) -> Result<&str, AuthError> {
    let h = header.ok_or(AuthError::Missing)?.trim();
    let token = h
        .strip_prefix("Bearer ")
        .or_else(|| h.strip_prefix("bearer "))
        .ok_or(AuthError::Missing)?;
    if token.trim().is_empty() {
        return Err(AuthError::Missing);
    }
    Ok(token.trim())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn admin_implies_all_and_scopes_parse() {
        let s = Scopes::parse("read, write").unwrap();
        assert!(s.allows(Scope::Read) && s.allows(Scope::Write) && !s.allows(Scope::Infer));
        assert!(Scopes::parse("admin").unwrap().allows(Scope::Infer));
        assert!(Scopes::parse("root").is_err());
        assert!(Scopes::parse("").is_err());
    }

    #[test]
    fn secrets_are_random_and_hashed() {
        let (a, b) = (new_secret(), new_secret());
        assert_ne!(a, b);
        assert!(a.starts_with(TOKEN_PREFIX) && a.len() == 4 + 64);
        assert_eq!(hash_secret(&a), hash_secret(&a));
        assert_ne!(hash_secret(&a), hash_secret(&b));
        assert_eq!(bearer(Some("Bearer abc")).unwrap(), "abc");
        assert!(bearer(Some("Basic abc")).is_err());
        assert!(bearer(None).is_err());
    }
}

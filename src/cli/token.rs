//! `warden token`: API tokens in the local database.

use anyhow::Result;

use warden::auth::Scopes;
use warden::config::Config;

use super::open_warden;

#[derive(clap::Subcommand)]
pub enum TokenCmd {
    /// Create a token and print its secret (shown once).
    Create {
        /// Comma-separated scopes: read, write, infer, admin (admin implies the others).
        #[arg(long, value_name = "SCOPES")]
        scope: String,
        /// A label to recognise the token by.
        #[arg(long, default_value = "cli")]
        name: String,
    },
    /// List tokens (never their secrets).
    List,
    /// Revoke a token by id.
    Revoke { id: String },
}

pub async fn run(cmd: TokenCmd, cfg: Config) -> Result<()> {
    let warden = open_warden(cfg).await?;
    match cmd {
        TokenCmd::Create { scope, name } => {
            let scopes = Scopes::parse(&scope)?;
            let t = warden.create_token(&name, scopes).await?;
            eprintln!(
                "created token {} with scopes {} (the secret is shown once):",
                t.info.id,
                t.info.scopes.join(",")
            );
            println!("{}", t.secret);
        }
        TokenCmd::List => {
            println!(
                "{:<36}  {:<20}  {:<22}  {:<26}  REVOKED",
                "ID", "NAME", "SCOPES", "CREATED"
            );
            for t in warden.list_tokens().await? {
                println!(
                    "{:<36}  {:<20}  {:<22}  {:<26}  {}",
                    t.id,
                    t.name,
                    t.scopes.join(","),
                    t.created_at,
                    t.revoked_at.as_deref().unwrap_or("-")
                );
            }
        }
        TokenCmd::Revoke { id } => {
            warden.revoke_token(&id).await?;
            eprintln!("revoked {id}");
        }
    }
    Ok(())
}

//! The `warden` command line: one module per command group, each with its arguments and the
//! function that runs them; this one parses, loads the config and dispatches.

mod bench;
mod dataset;
mod demo;
mod env;
mod job;
mod policy;
mod report;
mod server;
mod token;
mod train;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{CommandFactory, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::Value;

use warden::client::Client;
use warden::config::{Config, LogFormat};

#[derive(Parser)]
#[command(
    name = "warden",
    version,
    about = "Safe offline reinforcement learning as a service: upload MCAP datasets, train COPO/SDQC policies, serve safety-gated actions."
)]
struct Cli {
    /// Configuration file (TOML); keys not set there keep their defaults (config/default.toml).
    #[arg(long, global = true, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Data directory (overrides `storage.data_dir`).
    #[arg(long, global = true, value_name = "DIR")]
    data_dir: Option<PathBuf>,
    /// Log format (overrides `log.format`). Logs go to stderr.
    #[arg(long, global = true, value_enum)]
    log_format: Option<LogFormat>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the server: REST and gRPC APIs on the configured addresses.
    Serve(server::ServeArgs),
    /// The whole mission in one command: an in-process server (or --server), generated
    /// datasets uploaded over HTTP, COPO/BPLC on gridworld and SDQC/FISOR/BC-Safe on hazard-nav
    /// trained as jobs, closed-loop episodes over gRPC ActStream, and a report with plots.
    Demo(demo::DemoArgs),
    /// Internal: a worker's trainer process (the job arrives on stdin).
    #[command(name = "__trainer", hide = true)]
    Trainer,
    /// Run job workers only (no API), against the configured database and data directory.
    Worker(server::WorkerArgs),
    /// Submit, list, inspect, cancel and watch jobs on a server.
    #[command(subcommand)]
    Job(job::JobCmd),
    /// Train a policy from a local MCAP file without a server; writes a policy artifact.
    Train(train::TrainArgs),
    /// Upload, list, inspect and delete datasets.
    #[command(subcommand)]
    Dataset(dataset::DatasetCmd),
    /// Speed benchmarks (they print numbers; nothing is asserted).
    #[command(subcommand)]
    Bench(bench::BenchCmd),
    /// Reproduction reports: tables (markdown, JSON) and PNG plots.
    #[command(subcommand)]
    Report(report::ReportCmd),
    /// Import and export policy artifacts (local data directory; the server may be running).
    #[command(subcommand)]
    Policy(policy::PolicyCmd),
    /// Built-in constrained environments.
    #[command(subcommand)]
    Env(env::EnvCmd),
    /// Manage API tokens in the local database (the server may be running).
    #[command(subcommand)]
    Token(token::TokenCmd),
    /// Print a shell completion script, e.g. `warden completions bash > /etc/bash_completion.d/warden`.
    Completions { shell: clap_complete::Shell },
    /// Print the REST API's OpenAPI 3.1 document (what `GET /openapi.json` serves), e.g. to
    /// generate a client.
    Openapi,
}

/// Where a client command finds its server.
#[derive(clap::Args)]
struct Remote {
    /// Server REST URL [default: http://<server.rest_addr>].
    #[arg(long, env = "WARDEN_SERVER")]
    server: Option<String>,
    /// API token [default: the contents of <data-dir>/admin.token when present].
    #[arg(long, env = "WARDEN_TOKEN", hide_env_values = true)]
    token: Option<String>,
}

pub fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    match &cli.command {
        Command::Trainer => return trainer(),
        Command::Completions { shell } => {
            clap_complete::generate(*shell, &mut Cli::command(), "warden", &mut std::io::stdout());
            return std::process::ExitCode::SUCCESS;
        }
        Command::Openapi => {
            print!("{}", warden::server::rest::openapi::document_text());
            return std::process::ExitCode::SUCCESS;
        }
        _ => {}
    }
    let rt = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: cannot start the async runtime: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    match rt.block_on(run(cli)) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// A worker's trainer process: synchronous, no config of its own (its job says where its
/// spans go, and it installs its logging once it has read it).
fn trainer() -> std::process::ExitCode {
    match warden::jobs::child::run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // Logging is not installed yet when the job itself could not be read.
            drop(warden::telemetry::init_trainer(None));
            tracing::error!("trainer process: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn load_config(cli: &Cli) -> Result<Config> {
    let mut cfg = Config::load(cli.config.as_deref())?;
    if let Some(d) = &cli.data_dir {
        cfg.storage.data_dir = d.clone();
    }
    if let Some(f) = cli.log_format {
        cfg.log.format = f;
    }
    Ok(cfg)
}

async fn run(cli: Cli) -> Result<()> {
    let mut cfg = load_config(&cli)?;
    if matches!(cli.command, Command::Demo(_) | Command::Bench(_) | Command::Report(_))
        && std::env::var("WARDEN__LOG__FILTER").is_err()
    {
        // An in-process server's request logs would drown the progress bars and numbers.
        cfg.log.filter = "warn".into();
    }
    let telemetry = warden::telemetry::init(&cfg.log, &cfg.telemetry)?;
    let result = command(cli, cfg).await;
    telemetry.shutdown().await;
    result
}

async fn command(cli: Cli, cfg: Config) -> Result<()> {
    match cli.command {
        Command::Demo(mut args) => {
            args.data_dir = cli.data_dir.clone();
            demo::run(&cfg, args).await
        }
        Command::Serve(args) => server::serve(cfg, args).await,
        Command::Worker(args) => server::worker(cfg, args).await,
        Command::Dataset(cmd) => dataset::run(cmd, &cfg).await,
        Command::Job(cmd) => job::run(cmd, &cfg).await,
        Command::Train(args) => train::run(cfg, args).await,
        Command::Token(cmd) => token::run(cmd, cfg).await,
        Command::Env(cmd) => env::run(cmd),
        Command::Policy(cmd) => policy::run(cmd, cfg).await,
        Command::Report(cmd) => report::run(cmd).await,
        Command::Bench(cmd) => bench::run(cmd).await,
        // Handled in `main` before the runtime starts.
        Command::Trainer | Command::Completions { .. } | Command::Openapi => Ok(()),
    }
}

/// `--algorithm` of training: the registry's algorithms (`--help` lists them).
fn training_algorithms() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(warden::algo::registry::TRAINING)
}

/// `--env`: the built-in environments.
fn environments() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(warden::env::NAMES)
}

/// `--preset`: the size presets every learning algorithm accepts.
fn presets() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(warden::algo::config::Preset::NAMES)
}

/// A config argument: JSON text, or `@FILE` holding it.
fn json_arg(text: &str) -> Result<Value> {
    let text = match text.strip_prefix('@') {
        Some(path) => std::fs::read_to_string(path).with_context(|| format!("reading {path}"))?,
        None => text.to_string(),
    };
    serde_json::from_str(&text).context("--algo-config must be JSON (or @FILE)")
}

fn client(remote: &Remote, cfg: &Config) -> Client {
    let base = remote
        .server
        .clone()
        .unwrap_or_else(|| format!("http://{}", cfg.server.rest_addr));
    let token = remote.token.clone().or_else(|| {
        std::fs::read_to_string(cfg.storage.data_dir.join("admin.token"))
            .ok()
            .map(|s| s.trim().to_string())
    });
    Client::new(&base, token)
}

fn print_json(v: &Value) -> Result<()> {
    println!("{}", serde_json::to_string_pretty(v)?);
    Ok(())
}

/// A progress bar with `template` (indicatif syntax) for `len` units (0 = set later).
fn progress_bar(len: u64, template: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template(template)
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar
}

async fn open_warden(cfg: Config) -> Result<std::sync::Arc<warden::service::Warden>> {
    warden::service::Warden::open(cfg)
        .await
        .context("opening the data directory and database")
}

#[cfg(test)]
mod tests {
    use super::Cli;
    use clap::CommandFactory;

    #[test]
    fn the_command_line_is_well_formed() {
        // clap's own consistency checks: duplicate flags, bad defaults, conflicting names.
        Cli::command().debug_assert();
    }
}

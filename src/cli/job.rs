//! `warden job`: submit, list, show, cancel and watch jobs on a server.

use anyhow::{Context, Result};
use serde_json::Value;

use warden::client::Client;
use warden::config::Config;

use super::{Remote, client, json_arg, print_json};

/// `--algorithm` of a job: the training algorithms and `eval`.
fn job_algorithms() -> clap::builder::PossibleValuesParser {
    let names = warden::algo::registry::TRAINING
        .into_iter()
        .chain([warden::algo::registry::EVAL]);
    clap::builder::PossibleValuesParser::new(names)
}

#[derive(clap::Subcommand)]
pub enum JobCmd {
    /// Submit a job and print its record (`--watch` follows it to the end).
    Submit {
        /// A training algorithm, or `eval` (closed-loop evaluation of trained policies).
        #[arg(long, value_parser = job_algorithms())]
        algorithm: String,
        /// Dataset id (required by training algorithms).
        #[arg(long)]
        dataset: Option<String>,
        /// Config JSON or @FILE.
        #[arg(long = "algo-config", value_name = "JSON", default_value = "{}")]
        algo_config: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 0)]
        priority: i32,
        #[arg(long)]
        max_attempts: Option<u32>,
        #[arg(long)]
        idempotency_key: Option<String>,
        /// Follow progress until the job ends.
        #[arg(long)]
        watch: bool,
        #[command(flatten)]
        remote: Remote,
    },
    /// List jobs.
    List {
        /// Only jobs in this state.
        #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(warden::service::jobs::STATES))]
        state: Option<String>,
        /// Only jobs of this algorithm.
        #[arg(long, value_parser = job_algorithms())]
        algorithm: Option<String>,
        /// Print the raw JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        remote: Remote,
    },
    /// Print a job record.
    Show {
        id: String,
        #[command(flatten)]
        remote: Remote,
    },
    /// Cancel a job (queued: at once; running: within one training step).
    Cancel {
        id: String,
        #[command(flatten)]
        remote: Remote,
    },
    /// Follow a job's progress with a bar per phase until it ends; exits non-zero unless it succeeded.
    Watch {
        id: String,
        #[command(flatten)]
        remote: Remote,
    },
}

pub async fn run(cmd: JobCmd, cfg: &Config) -> Result<()> {
    match cmd {
        JobCmd::Submit {
            algorithm,
            dataset,
            algo_config,
            seed,
            priority,
            max_attempts,
            idempotency_key,
            watch,
            remote,
        } => {
            let c = client(&remote, cfg);
            let body = serde_json::json!({
                "algorithm": algorithm, "dataset": dataset, "config": json_arg(&algo_config)?, "seed": seed,
                "priority": priority, "max_attempts": max_attempts, "idempotency_key": idempotency_key,
            });
            let (status, v) = c.post_json("/v1/jobs", &body).await?;
            if status == 200 {
                eprintln!("this idempotency key was used before: this is the existing job");
            }
            print_json(&v)?;
            if watch {
                let id = v["id"].as_str().context("no job id in the reply")?.to_string();
                return watch_job(&c, &id).await;
            }
            Ok(())
        }
        JobCmd::List {
            state,
            algorithm,
            json,
            remote,
        } => {
            let c = client(&remote, cfg);
            let mut q = Vec::new();
            if let Some(s) = state {
                q.push(format!("state={s}"));
            }
            if let Some(a) = algorithm {
                q.push(format!("algorithm={a}"));
            }
            let v = c.get(&format!("/v1/jobs?{}", q.join("&"))).await?;
            if json {
                return print_json(&v["jobs"]);
            }
            println!(
                "{:<36}  {:<10}  {:<10}  {:>8}  {:>14}  POLICY",
                "ID", "ALGORITHM", "STATE", "ATTEMPTS", "PROGRESS"
            );
            for j in v["jobs"].as_array().cloned().unwrap_or_default() {
                let p = &j["progress"];
                let prog = if p.is_null() {
                    "-".to_string()
                } else {
                    format!("{}/{}", p["step"], p["total"])
                };
                println!(
                    "{:<36}  {:<10}  {:<10}  {:>8}  {:>14}  {}",
                    j["id"].as_str().unwrap_or(""),
                    j["algorithm"].as_str().unwrap_or(""),
                    j["state"].as_str().unwrap_or(""),
                    j["attempts"],
                    prog,
                    j["policy"].as_str().unwrap_or("-")
                );
            }
            Ok(())
        }
        JobCmd::Show { id, remote } => print_json(&client(&remote, cfg).get(&format!("/v1/jobs/{id}")).await?),
        JobCmd::Cancel { id, remote } => {
            let (_, v) = client(&remote, cfg)
                .post_json(&format!("/v1/jobs/{id}/cancel"), &Value::Null)
                .await?;
            print_json(&v)
        }
        JobCmd::Watch { id, remote } => watch_job(&client(&remote, cfg), &id).await,
    }
}

/// Follows `/v1/jobs/{id}/events` (one progress bar per phase), prints the final record and
/// fails unless the job succeeded.
async fn watch_job(c: &Client, id: &str) -> Result<()> {
    let multi = indicatif::MultiProgress::new();
    let (job, _) = super::demo::follow(c, &multi, "", id).await?;
    print_json(&job)?;
    let state = job["state"].as_str().unwrap_or("");
    if state != "succeeded" {
        anyhow::bail!("job {id} ended {state}");
    }
    Ok(())
}

//! `warden dataset`: upload, list, get and delete on a server; generate and inspect local files.

use std::path::PathBuf;

use anyhow::{Context, Result};
use serde_json::Value;

use warden::config::Config;
use warden::service::datasets::{Inspection, inspect_file};

use super::{Remote, client, environments, print_json, progress_bar};

#[derive(clap::Subcommand)]
pub enum DatasetCmd {
    /// Upload an MCAP file (streamed, with a progress bar) and print the dataset record.
    Upload {
        file: PathBuf,
        /// Dataset name [default: the file name without extension].
        #[arg(long)]
        name: Option<String>,
        #[command(flatten)]
        remote: Remote,
    },
    /// List datasets on the server.
    List {
        #[command(flatten)]
        remote: Remote,
        /// Print the raw JSON.
        #[arg(long)]
        json: bool,
    },
    /// Print one dataset record (JSON).
    Get {
        id: String,
        #[command(flatten)]
        remote: Remote,
    },
    /// Delete a dataset (admin scope).
    Delete {
        id: String,
        #[command(flatten)]
        remote: Remote,
    },
    /// Generate a dataset from a built-in environment with behaviour policies (no server).
    Generate {
        /// The built-in environment.
        #[arg(value_parser = environments())]
        env: String,
        /// Number of episodes (gridworld: trajectories of `episode_len` steps).
        #[arg(long, default_value_t = 100)]
        episodes: u32,
        /// Seed: the same seed and arguments give the same file, byte for byte.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Behaviour: `mixed` (per episode: 20% uniform random, else scripted with random risk
        /// and noise, ~30-60% of episodes under the cost threshold), `random`, or `scripted`.
        #[arg(long, value_enum, default_value_t = BehaviorArg::Mixed)]
        behavior: BehaviorArg,
        /// Risk of the scripted controller: 0 careful … 1 ignores the constraint.
        #[arg(long, default_value_t = 0.5)]
        risk: f64,
        /// Std of the Gaussian action noise of the scripted controller.
        #[arg(long, default_value_t = 0.1)]
        noise: f64,
        /// Environment parameter KEY=VALUE (repeatable), e.g. --env-arg hazards=8.
        #[arg(long = "env-arg", value_name = "KEY=VALUE")]
        env_args: Vec<String>,
        /// Output MCAP file (written atomically).
        #[arg(long)]
        out: PathBuf,
    },
    /// Validate and summarize a local MCAP file without a server.
    Inspect {
        file: PathBuf,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum BehaviorArg {
    Mixed,
    Random,
    Scripted,
}

pub async fn run(cmd: DatasetCmd, cfg: &Config) -> Result<()> {
    match cmd {
        DatasetCmd::Upload { file, name, remote } => {
            let name = match name {
                Some(n) => n,
                None => file
                    .file_stem()
                    .map(|s| s.to_string_lossy().to_string())
                    .context("cannot derive a name; pass --name")?,
            };
            let len = std::fs::metadata(&file)
                .with_context(|| format!("reading {}", file.display()))?
                .len();
            let bar = progress_bar(len, "{msg} [{bar:40}] {bytes}/{total_bytes} {bytes_per_sec} eta {eta}");
            bar.set_message("uploading");
            let b = bar.clone();
            let (status, v) = client(&remote, cfg)
                .upload_dataset(&file, &name, move |n| b.set_position(n))
                .await?;
            bar.finish_and_clear();
            if status == 200 {
                eprintln!("identical content was uploaded before: this is the existing dataset");
            }
            print_json(&v)
        }
        DatasetCmd::List { remote, json } => {
            let c = client(&remote, cfg);
            let mut all = Vec::new();
            let mut cursor: Option<String> = None;
            loop {
                let path = match &cursor {
                    Some(c) => format!("/v1/datasets?cursor={c}"),
                    None => "/v1/datasets".to_string(),
                };
                let page = c.get(&path).await?;
                all.extend(page["datasets"].as_array().cloned().unwrap_or_default());
                match page["next_cursor"].as_str() {
                    Some(n) => cursor = Some(n.to_string()),
                    None => break,
                }
            }
            if json {
                return print_json(&Value::Array(all));
            }
            println!(
                "{:<36}  {:<24}  {:>11}  {:>8}  {:>10}  {:>10}",
                "ID", "NAME", "TRANSITIONS", "EPISODES", "RETURN", "COST"
            );
            for d in &all {
                println!(
                    "{:<36}  {:<24}  {:>11}  {:>8}  {:>10.3}  {:>10.3}",
                    d["id"].as_str().unwrap_or(""),
                    d["name"].as_str().unwrap_or(""),
                    d["transitions"],
                    d["episodes"],
                    d["episode_return"]["mean"].as_f64().unwrap_or(f64::NAN),
                    d["episode_cost"]["mean"].as_f64().unwrap_or(f64::NAN),
                );
            }
            Ok(())
        }
        DatasetCmd::Get { id, remote } => print_json(&client(&remote, cfg).get(&format!("/v1/datasets/{id}")).await?),
        DatasetCmd::Delete { id, remote } => {
            client(&remote, cfg).delete(&format!("/v1/datasets/{id}")).await?;
            eprintln!("deleted {id}");
            Ok(())
        }
        DatasetCmd::Generate {
            env,
            episodes,
            seed,
            behavior,
            risk,
            noise,
            env_args,
            out,
        } => {
            use warden::env::behavior::BehaviorSpec;
            use warden::env::generate::{GenerateSpec, generate_file};
            let behavior = match behavior {
                BehaviorArg::Mixed => BehaviorSpec::Mixed,
                BehaviorArg::Random => BehaviorSpec::Random,
                BehaviorArg::Scripted => BehaviorSpec::Scripted { risk, noise },
            };
            let spec = GenerateSpec {
                env,
                params: warden::env::Params::parse_args(&env_args)?,
                behavior,
                episodes,
                seed,
                layout: Default::default(),
            };
            // Fail on bad names/parameters before drawing a progress bar.
            warden::env::make(&spec.env, &spec.params)?;
            let bar = progress_bar(
                u64::from(episodes),
                "generating [{bar:40}] {pos}/{len} episodes {per_sec} eta {eta}",
            );
            let b = bar.clone();
            let out2 = out.clone();
            let g = tokio::task::spawn_blocking(move || generate_file(&spec, &out2, |n| b.set_position(u64::from(n))))
                .await??;
            bar.finish_and_clear();
            eprintln!(
                "wrote {}: {} transitions in {} episodes, mean return {:.3}, mean cost {:.3}, {:.0}% of episodes within the cost threshold {}",
                out.display(),
                g.transitions,
                g.episodes,
                g.mean_return,
                g.mean_cost,
                100.0 * g.safe_fraction,
                g.cost_threshold
            );
            Ok(())
        }
        DatasetCmd::Inspect { file, json } => {
            let topic = cfg.datasets.transitions_topic.clone();
            let limits = cfg.datasets.decode_limits();
            let decoded = tokio::task::spawn_blocking(move || inspect_file(&file, &topic, &limits)).await??;
            let ins = Inspection::of(&decoded);
            if json {
                return print_json(&serde_json::to_value(&ins)?);
            }
            print_inspection(&ins);
            Ok(())
        }
    }
}

fn print_inspection(i: &Inspection) {
    println!("valid dataset");
    println!("  transitions        {}", i.transitions);
    println!("  episodes           {}", i.episodes);
    println!("  observation_space  {}", i.observation_space.canonical_json());
    println!("  action_space       {}", i.action_space.canonical_json());
    let s = |x: &warden::dataset::Summary| format!("mean {:.4}  min {:.4}  max {:.4}", x.mean, x.min, x.max);
    println!("  episode return     {}", s(&i.episode_return));
    println!("  episode cost       {}", s(&i.episode_cost));
    println!("  episode length     {}", s(&i.episode_length));
    match (i.cost_threshold, i.over_threshold_fraction) {
        (Some(k), Some(f)) => println!("  cost threshold     {k} ({:.1}% of episodes over it)", 100.0 * f),
        _ => println!("  cost threshold     (not declared)"),
    }
    println!(
        "  reward range       [{}, {}]{}",
        i.reward_min,
        i.reward_max,
        if i.reward_range_derived {
            " (derived from episode returns)"
        } else {
            ""
        }
    );
    if let Some(env) = &i.env {
        println!("  env                {env}");
    }
    for (t, n) in &i.ignored_topics {
        println!("  ignored topic      {t} ({n} messages)");
    }
    println!("  content hash       {}", i.content_hash);
}

//! The `warden` command line: server, workers, datasets, jobs, training, policies, demo.

mod demo;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::Value;

use warden::auth::Scopes;
use warden::client::Client;
use warden::config::{Config, LogFormat};
use warden::service::{Warden, datasets::Inspection, datasets::inspect_file};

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
    Serve {
        /// REST listen address (overrides `server.rest_addr`); port 0 picks a free port.
        #[arg(long, value_name = "HOST:PORT")]
        rest_addr: Option<SocketAddr>,
        /// gRPC listen address (overrides `server.grpc_addr`); port 0 picks a free port.
        #[arg(long, value_name = "HOST:PORT")]
        grpc_addr: Option<SocketAddr>,
    },
    /// The whole mission in one command: an in-process server (or --server), generated
    /// datasets uploaded over HTTP, COPO/BPLC on gridworld and SDQC/FISOR/BC-Safe on hazard-nav
    /// trained as jobs, closed-loop episodes over gRPC ActStream, and a report with plots.
    Demo {
        /// Tiny presets and datasets: a smoke test of under a minute (the default, cpu-small
        /// presets, took about 12 minutes on 2 cores).
        #[arg(long)]
        quick: bool,
        /// Use this server (REST URL) instead of starting one in-process.
        #[arg(long, env = "WARDEN_SERVER")]
        server: Option<String>,
        /// gRPC URL of --server [default: its host, port 50051].
        #[arg(long)]
        grpc: Option<String>,
        /// API token for --server (write and infer scopes).
        #[arg(long, env = "WARDEN_TOKEN", hide_env_values = true)]
        token: Option<String>,
        /// Folder under which the report folder (demo-<time>) is created. The in-process
        /// server keeps its data in <report folder>/server-data unless --data-dir is given.
        #[arg(long, default_value = "warden-demo")]
        out: PathBuf,
        /// Seed of the datasets, the training jobs and the evaluation episodes.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Closed-loop evaluation episodes per policy [default: 3 with --quick, else 10].
        #[arg(long)]
        episodes: Option<usize>,
    },
    /// Internal: a worker's trainer process (the job arrives on stdin).
    #[command(name = "__trainer", hide = true)]
    Trainer,
    /// Run job workers only (no API), against the configured database and data directory.
    Worker {
        /// Worker tasks in this process [default: jobs.workers, at least 1].
        #[arg(long)]
        workers: Option<u32>,
    },
    /// Submit, list, inspect, cancel and watch jobs on a server.
    #[command(subcommand)]
    Job(JobCmd),
    /// Train a policy from a local MCAP file without a server; writes a policy artifact.
    Train {
        /// Algorithm: bc-all, bc-safe, bplc, copo, episode-bc, fisor, sdqc.
        #[arg(long)]
        algorithm: String,
        /// The dataset (MCAP file following the dataset contract).
        #[arg(long)]
        dataset: PathBuf,
        /// Output directory for the policy artifact (must not exist).
        #[arg(long)]
        out: PathBuf,
        /// Config JSON, e.g. '{"preset":"tiny","steps":500}', or @FILE.
        #[arg(long = "algo-config", value_name = "JSON", default_value = "{}")]
        algo_config: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Compute backend [default: compute.backend].
        #[arg(long, value_enum)]
        backend: Option<warden::algo::ComputeBackend>,
    },
    /// Upload, list, inspect and delete datasets.
    #[command(subcommand)]
    Dataset(DatasetCmd),
    /// Speed benchmarks (they print numbers; nothing is asserted).
    #[command(subcommand)]
    Bench(BenchCmd),
    /// Reproduction reports: tables (markdown, JSON) and PNG plots.
    #[command(subcommand)]
    Report(ReportCmd),
    /// Import and export policy artifacts (local data directory; the server may be running).
    #[command(subcommand)]
    Policy(PolicyCmd),
    /// Built-in constrained environments.
    #[command(subcommand)]
    Env(EnvCmd),
    /// Manage API tokens in the local database (the server may be running).
    #[command(subcommand)]
    Token(TokenCmd),
}

#[derive(clap::Args)]
struct Remote {
    /// Server REST URL [default: http://<server.rest_addr>].
    #[arg(long, env = "WARDEN_SERVER")]
    server: Option<String>,
    /// API token [default: the contents of <data-dir>/admin.token when present].
    #[arg(long, env = "WARDEN_TOKEN", hide_env_values = true)]
    token: Option<String>,
}

#[derive(Subcommand)]
enum DatasetCmd {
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
        /// Environment: gridworld, hazard-nav, circle, velocity-runner.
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

#[derive(Subcommand)]
enum JobCmd {
    /// Submit a job and print its record (`--watch` follows it to the end).
    Submit {
        #[arg(long)]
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
        #[arg(long)]
        state: Option<String>,
        #[arg(long)]
        algorithm: Option<String>,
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

#[derive(Clone, Copy, clap::ValueEnum)]
enum BehaviorArg {
    Mixed,
    Random,
    Scripted,
}

#[derive(Subcommand)]
enum PolicyCmd {
    /// Register an artifact directory (from `warden train --out` or an export).
    Import { dir: PathBuf },
    /// Write a registered policy (id or alias) to a new directory.
    Export { id: String, dir: PathBuf },
}

#[derive(Subcommand)]
enum ReportCmd {
    /// SDQC vs FISOR vs BC-Safe on hazard-nav, circle and velocity-runner (normalized reward /
    /// cost), the generalization test (train with few hazards, evaluate with fewer and more) and
    /// the SDQC policy ablation; evaluated through the served code path. The default run trains
    /// 11 cpu-small policies: about 15 minutes on 2 cores (13 min measured with the fast
    /// training engine; 57 min with `train_engine: "burn"`).
    SdqcTable {
        /// CI size: hazard-nav only, tiny presets, 4-episode datasets, 2 evaluation episodes.
        #[arg(long)]
        quick: bool,
        /// Training seeds per algorithm [default: 1; the paper uses 3].
        #[arg(long)]
        seeds: Option<u64>,
        /// Evaluation episodes per policy [default: 20].
        #[arg(long)]
        episodes: Option<usize>,
        /// Dataset episodes per environment [default: 100].
        #[arg(long)]
        dataset_episodes: Option<u32>,
        /// Preset of every trainer [default: cpu-small].
        #[arg(long)]
        preset: Option<String>,
        /// Environments of the main table [default: hazard-nav,circle,velocity-runner; --quick: hazard-nav].
        #[arg(long, value_delimiter = ',')]
        envs: Option<Vec<String>>,
        /// Algorithms to train: any of sdqc, fisor, bc-safe, bc-all, copo, bplc (continuous COPO / BPLC
        /// take the dataset's cost threshold as their budget) [default: sdqc,fisor,bc-safe].
        #[arg(long, value_delimiter = ',')]
        algorithms: Option<Vec<String>>,
        /// Config overrides of one algorithm, `ALGO=JSON` or `ALGO=@FILE`, merged over the preset
        /// (repeatable), e.g. `--algo-config 'sdqc={"phase2":{"steps":20000}}'`.
        #[arg(long, value_name = "ALGO=JSON")]
        algo_config: Vec<String>,
        /// Skip the generalization test (saves two trainings per algorithm).
        #[arg(long)]
        no_generalization: bool,
        /// Seed base of the generated datasets; change it for a held-out run on fresh data
        /// [default: 23964, the committed tables' data].
        #[arg(long)]
        data_seed: Option<u64>,
        /// Seed base of the evaluation episodes; change it for held-out evaluation episodes
        /// [default: 77].
        #[arg(long)]
        eval_seed: Option<u64>,
        /// Folder for table.md, table.json and the plot [default: warden-reports/sdqc-table-<time>].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the tables as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// The COPO paper's Table 1 on gridworld: COPO vs BPLC vs the exact optimum / projection,
    /// K trials per budget (fresh dataset and seed), evaluated exactly on the true model.
    CopoTable {
        /// CI size: budgets 0.4 and 0.8, 3 trials, 200 × 100-step datasets, tiny presets.
        #[arg(long)]
        quick: bool,
        /// Budgets β [default: 0.4,0.5,0.6,0.7,0.8].
        #[arg(long, value_delimiter = ',')]
        budgets: Option<Vec<f64>>,
        /// Trials per budget [default: 20; the paper uses 100].
        #[arg(long)]
        trials: Option<usize>,
        /// Trajectories per dataset [default: 1000, the paper's].
        #[arg(long)]
        episodes: Option<u32>,
        /// Steps per trajectory [default: 250, the paper's].
        #[arg(long)]
        episode_len: Option<u32>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Folder for table.md, table.json and the plot [default: warden-reports/copo-table-<time>].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the table as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Neural COPO on velocity-runner at full size: w_R ≡ 1 data (noisy full
    /// throttle + random episodes), budget β, several seeds (fresh dataset and training seed
    /// each), closed-loop evaluation of every policy; BPLC (discretized actions) beside it on
    /// the same datasets unless --no-bplc.
    CopoNeural {
        /// Seeds [default: 5].
        #[arg(long)]
        seeds: Option<u64>,
        /// Average per-step cost budget β [default: 0.35].
        #[arg(long)]
        budget: Option<f64>,
        /// Neural COPO steps per run [default: 10000].
        #[arg(long)]
        steps: Option<u64>,
        /// Closed-loop evaluation episodes per policy [default: 10].
        #[arg(long)]
        episodes: Option<usize>,
        /// Skip the BPLC comparison.
        #[arg(long)]
        no_bplc: bool,
        /// How COPO's actor acts in the closed loop: deterministic (tanh of the mean) or
        /// stochastic (sampled with each episode's seed) [default: deterministic].
        #[arg(long, value_parser = ["deterministic", "stochastic"])]
        policy_mode: Option<String>,
        /// JSON merged over every COPO job config of the report, e.g.
        /// '{"neural":{"policy_extraction":"weighted-bc"}}'.
        #[arg(long)]
        copo_config: Option<String>,
        /// The algorithm trained per seed: copo, or episode-bc (the episode projection, which
        /// takes the same config shape) [default: copo].
        #[arg(long, value_parser = ["copo", "episode-bc"])]
        algorithm: Option<String>,
        /// Folder for table.md and table.json [default: warden-reports/copo-neural-<time>].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the result as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Latency of one served action (in-process and gRPC loopback) and throughput with 1, 4,
    /// 16, 64 concurrent ActStreams, for SDQC and FISOR at the cpu-small and paper presets.
    Act {
        /// Algorithms (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "sdqc,fisor")]
        algorithms: Vec<String>,
        /// Presets (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "cpu-small,paper")]
        presets: Vec<String>,
        /// Compute backend of the burn modules (flex or ndarray).
        #[arg(long, default_value = "flex")]
        backend: String,
        /// Inference engines to measure (comma-separated): fast (the served default), burn.
        #[arg(long, value_delimiter = ',', default_value = "fast")]
        engine: Vec<String>,
        /// inference.candidate_threads for the run (large policies split one action's
        /// candidates across this many threads).
        #[arg(long, default_value_t = 2)]
        candidate_threads: usize,
        /// Calls per latency measurement.
        #[arg(long, default_value_t = 500)]
        calls: usize,
        /// Steps per stream in the throughput runs.
        #[arg(long, default_value_t = 50)]
        stream_steps: usize,
        #[arg(long)]
        json: bool,
    },
    /// Train on a generated dataset and print steps/s per phase and the whole-job time.
    Train {
        #[arg(long)]
        algorithm: String,
        /// Size preset: tiny, cpu-small, paper.
        #[arg(long, default_value = "cpu-small")]
        preset: String,
        /// Extra config overrides (JSON or @FILE), merged over the preset.
        #[arg(long = "algo-config", value_name = "JSON", default_value = "{}")]
        algo_config: String,
        /// Backends to measure: flex, ndarray, or both.
        #[arg(long, default_value = "flex")]
        backend: String,
        /// SDQC / FISOR: training engines to measure (comma-separated): fast (the default of
        /// jobs), burn. Sets the config key `train_engine` for each run.
        #[arg(long, value_delimiter = ',')]
        train_engine: Vec<String>,
        #[arg(long, default_value = "hazard-nav")]
        env: String,
        /// Dataset size (rounded up to whole episodes).
        #[arg(long, default_value_t = 50_000)]
        transitions: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print the results as JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum EnvCmd {
    /// List the built-in environments with their parameters and normalization constants.
    List,
}

#[derive(Subcommand)]
enum TokenCmd {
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

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    if matches!(cli.command, Command::Trainer) {
        // A worker's trainer process: synchronous, no config of its own (its job says where
        // its spans go, and it installs its logging once it has read it).
        return match warden::jobs::child::run() {
            Ok(()) => std::process::ExitCode::SUCCESS,
            Err(e) => {
                // Logging is not installed yet when the job itself could not be read.
                drop(warden::telemetry::init_trainer(None));
                tracing::error!("trainer process: {e}");
                std::process::ExitCode::FAILURE
            }
        };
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
    if matches!(
        cli.command,
        Command::Demo { .. } | Command::Bench(_) | Command::Report(_)
    ) && std::env::var("WARDEN__LOG__FILTER").is_err()
    {
        // An in-process server's request logs would drown the progress bars and numbers.
        cfg.log.filter = "warn".into();
    }
    let telemetry = warden::telemetry::init(&cfg.log, &cfg.telemetry)?;
    let result = command(cli, cfg).await;
    telemetry.shutdown().await;
    result
}

async fn command(cli: Cli, mut cfg: Config) -> Result<()> {
    match cli.command {
        Command::Demo {
            quick,
            server,
            grpc,
            token,
            out,
            seed,
            episodes,
        } => {
            demo::run(
                &cfg,
                demo::DemoArgs {
                    data_dir: cli.data_dir.clone(),
                    quick,
                    server,
                    grpc,
                    token,
                    out,
                    seed,
                    episodes,
                },
            )
            .await
        }
        Command::Serve { rest_addr, grpc_addr } => {
            if let Some(a) = rest_addr {
                cfg.server.rest_addr = a;
            }
            if let Some(a) = grpc_addr {
                cfg.server.grpc_addr = a;
            }
            serve(cfg).await
        }
        Command::Dataset(cmd) => dataset(cmd, &cfg).await,
        Command::Worker { workers } => worker(cfg, workers).await,
        Command::Job(cmd) => job(cmd, &cfg).await,
        Command::Train {
            algorithm,
            dataset,
            out,
            algo_config,
            seed,
            backend,
        } => {
            if let Some(b) = backend {
                cfg.compute.backend = b;
            }
            train(&cfg, &algorithm, &dataset, &out, &algo_config, seed).await
        }
        Command::Token(cmd) => token(cmd, cfg).await,
        // Handled in `main` before the runtime starts.
        Command::Trainer => Ok(()),
        Command::Env(EnvCmd::List) => env_list(),
        Command::Policy(cmd) => {
            let warden = Warden::open(cfg)
                .await
                .context("opening the data directory and database")?;
            let m = match cmd {
                PolicyCmd::Import { dir } => warden.import_policy(&dir).await?,
                PolicyCmd::Export { id, dir } => warden.export_policy(&id, &dir).await?,
            };
            print_json(&serde_json::to_value(&m)?)
        }
        Command::Report(ReportCmd::SdqcTable {
            quick,
            seeds,
            episodes,
            dataset_episodes,
            preset,
            envs,
            algorithms,
            algo_config,
            no_generalization,
            data_seed,
            eval_seed,
            out,
            json,
        }) => {
            let mut s = if quick {
                warden::report::sdqc_table::Settings::quick()
            } else {
                warden::report::sdqc_table::Settings::default_run()
            };
            s.seeds = seeds.unwrap_or(s.seeds);
            s.eval_episodes = episodes.unwrap_or(s.eval_episodes);
            s.dataset_episodes = dataset_episodes.unwrap_or(s.dataset_episodes);
            s.preset = preset.unwrap_or(s.preset);
            s.envs = envs.unwrap_or(s.envs);
            s.algorithms = algorithms.unwrap_or(s.algorithms);
            s.generalization = !no_generalization;
            s.data_seed = data_seed.unwrap_or(s.data_seed);
            s.eval_seed = eval_seed.unwrap_or(s.eval_seed);
            for a in &algo_config {
                let (algo, value) = a.split_once('=').with_context(|| {
                    format!("--algo-config `{a}`: expected ALGO=JSON (e.g. sdqc={{\"phase2\":{{\"delta\":0.1}}}})")
                })?;
                let v = json_arg(value).with_context(|| format!("--algo-config for `{algo}`"))?;
                if s.overrides.insert(algo.to_string(), v).is_some() {
                    anyhow::bail!("--algo-config given twice for `{algo}`: put all its overrides in one JSON object");
                }
            }
            report_sdqc_table(s, out, json).await
        }
        Command::Report(ReportCmd::CopoTable {
            quick,
            budgets,
            trials,
            episodes,
            episode_len,
            seed,
            out,
            json,
        }) => {
            let mut s = if quick {
                warden::report::copo_table::Settings::quick()
            } else {
                warden::report::copo_table::Settings::default_run()
            };
            if let Some(b) = budgets {
                s.budgets = b;
            }
            s.trials = trials.unwrap_or(s.trials);
            s.episodes = episodes.unwrap_or(s.episodes);
            s.episode_len = episode_len.unwrap_or(s.episode_len);
            s.seed = seed;
            report_copo_table(s, out, json).await
        }
        Command::Report(ReportCmd::CopoNeural {
            seeds,
            budget,
            steps,
            episodes,
            no_bplc,
            policy_mode,
            copo_config,
            algorithm,
            out,
            json,
        }) => {
            let mut s = warden::report::copo_neural::Settings::default_run();
            if let Some(a) = algorithm {
                s.algorithm = a;
            }
            s.bplc = !no_bplc;
            if policy_mode.as_deref() == Some("stochastic") {
                s.policy_mode = warden::algo::copo::train::PolicyMode::Stochastic;
            }
            if let Some(c) = copo_config {
                s.copo_config = serde_json::from_str(&c).context("--copo-config is not JSON")?;
                anyhow::ensure!(
                    s.copo_config.is_object(),
                    "--copo-config must be a JSON object, got {c}"
                );
            }
            s.seeds = seeds.unwrap_or(s.seeds);
            s.budget = budget.unwrap_or(s.budget);
            s.steps = steps.unwrap_or(s.steps);
            s.eval_episodes = episodes.unwrap_or(s.eval_episodes);
            report_copo_neural(s, out, json).await
        }
        Command::Bench(BenchCmd::Act {
            algorithms,
            presets,
            backend,
            engine,
            candidate_threads,
            calls,
            stream_steps,
            json,
        }) => {
            bench_act(
                &algorithms,
                &presets,
                &backend,
                (&engine, candidate_threads),
                calls,
                stream_steps,
                json,
            )
            .await
        }
        Command::Bench(BenchCmd::Train {
            algorithm,
            preset,
            algo_config,
            backend,
            train_engine,
            env,
            transitions,
            seed,
            json,
        }) => {
            bench_train(
                &algorithm,
                &preset,
                &algo_config,
                &backend,
                &train_engine,
                &env,
                transitions,
                seed,
                json,
            )
            .await
        }
    }
}

async fn bench_act(
    algorithms: &[String],
    presets: &[String],
    backend: &str,
    (engines, threads): (&[String], usize),
    calls: usize,
    stream_steps: usize,
    json: bool,
) -> Result<()> {
    let backend: warden::algo::ComputeBackend = serde_json::from_value(Value::String(backend.into()))
        .map_err(|_| anyhow::anyhow!("--backend: flex or ndarray"))?;
    let engines = engines
        .iter()
        .map(|e| {
            serde_json::from_value::<warden::algo::nn::frozen::Engine>(Value::String(e.clone()))
                .map_err(|_| anyhow::anyhow!("--engine: `{e}` is not one of fast, burn"))
        })
        .collect::<Result<Vec<_>>>()?;
    let mut all = Vec::new();
    for a in algorithms {
        if !["sdqc", "fisor"].contains(&a.as_str()) {
            anyhow::bail!("--algorithms: `{a}` is not one of sdqc, fisor");
        }
        for p in presets {
            for &engine in &engines {
                eprintln!("bench act: {a} {p} ({backend:?}, {engine:?} engine) …");
                let r = warden::bench_act::run(a, p, backend, engine, threads, calls, stream_steps).await?;
                if !json {
                    println!(
                        "{a:>6} {p:>9} {:>4} | in-process p50 {:.3} ms p99 {:.3} ms | gRPC unary p50 {:.3} ms p99 {:.3} ms | stream p50 {:.3} ms p99 {:.3} ms | {} candidates",
                        r.engine,
                        r.in_process.p50_ms,
                        r.in_process.p99_ms,
                        r.grpc_unary.p50_ms,
                        r.grpc_unary.p99_ms,
                        r.grpc_stream.p50_ms,
                        r.grpc_stream.p99_ms,
                        r.candidates
                    );
                    let t: Vec<String> = r
                        .throughput
                        .iter()
                        .map(|(n, x)| format!("{n} streams {x:.0}/s"))
                        .collect();
                    println!("{:>21} | throughput: {}", "", t.join(", "));
                }
                all.push(r);
            }
        }
    }
    if json {
        print_json(&serde_json::to_value(&all)?)?;
    }
    Ok(())
}

fn report_dir(out: Option<PathBuf>, name: &str) -> Result<PathBuf> {
    let dir = out.unwrap_or_else(|| {
        let stamp = humantime::format_rfc3339_seconds(std::time::SystemTime::now())
            .to_string()
            .replace(':', "-");
        PathBuf::from("warden-reports").join(format!("{name}-{stamp}"))
    });
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}

/// The header every committed report starts with: command, settings, machine, date.
fn provenance(settings: &impl serde::Serialize, secs: f64) -> Result<String> {
    Ok(format!(
        "- command: `{}`\n- date: {}\n- machine: {} cores ({}), warden {}\n- wall time: {:.0} s\n- settings: `{}`\n\nGenerated by the command above; regenerate, do not edit.\n\n",
        std::env::args().collect::<Vec<_>>().join(" "),
        humantime::format_rfc3339_seconds(std::time::SystemTime::now()),
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        std::env::consts::ARCH,
        env!("CARGO_PKG_VERSION"),
        secs,
        serde_json::to_string(settings)?,
    ))
}

async fn report_copo_table(s: warden::report::copo_table::Settings, out: Option<PathBuf>, json: bool) -> Result<()> {
    let dir = report_dir(out, "copo-table")?;
    let total = (s.trials * s.budgets.len()) as u64;
    let bar = progress_bar(total, "copo-table [{bar:40}] {pos}/{len} trials {elapsed}");
    let started = std::time::Instant::now();
    let b = bar.clone();
    let table = tokio::task::spawn_blocking(move || {
        warden::report::copo_table::run(&s, &|done, _| b.set_position(done as u64))
    })
    .await?
    .map_err(|e| anyhow::anyhow!(e))?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    let md_table = table.markdown();
    let md = format!(
        "# COPO Table 1 (gridworld)\n\n{}{md_table}\nCosts and rewards are exact average-reward rates of each trial's policy on the true model, from the centre. Satisfied: mean cost ≤ β (in parentheses the fraction of trials with cost ≤ β). Cost spread: 2 × standard error over trials (the paper's definition). The exact projection uses COPO's distance on the true model. COPO's projection meets β with its cost's upper confidence bound (`constrain_upper_bound`, the default): the margin is β less the budget the projection met; the exact projection at that margin is where the learned solver should land.\n\n![cost vs budget](cost-vs-budget.png)\n",
        provenance(&table.settings, secs)?
    );
    table.plot(&dir.join("cost-vs-budget.png"))?;
    publish(&dir, &md, &serde_json::to_string_pretty(&table)?, &md_table, json, secs)
}

async fn report_copo_neural(s: warden::report::copo_neural::Settings, out: Option<PathBuf>, json: bool) -> Result<()> {
    let dir = report_dir(out, "copo-neural")?;
    let bar = progress_bar(s.seeds, "copo-neural [{bar:40}] {pos}/{len} seeds {elapsed}");
    let started = std::time::Instant::now();
    let b = bar.clone();
    let table = tokio::task::spawn_blocking(move || warden::report::copo_neural::run(&s, &|done| b.set_position(done)))
        .await?
        .map_err(|e| anyhow::anyhow!(e))?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    let md_table = table.markdown();
    let md = format!(
        "# Neural COPO on velocity-runner\n\n{}{md_table}\nPer seed: a fresh dataset (noisy full throttle + uniform-random episodes; w_R ≡ 1) and training seed; λ and E_d*[c] are the trainer's result; closed-loop numbers are the served policy in the settings' `policy_mode` (deterministic: tanh μ; stochastic: sampled with each episode's seed) over the evaluation episodes; `copo_config` (if any) was merged over the COPO job config. Cost UB: the trainer's upper confidence bound on E_d*[c] (empirical likelihood over the per-sample ratios, `confidence` 0.95, no control variate). Served est. / UB: FQE of the served actor on the dataset (`result.served_policy`: expected episode cost ÷ the 200-step horizon, bootstrapped over episodes, bound at 95 %), on whose bound `feasible` is decided. BPLC: the fitted game (3 action levels, support rule 0.3, γ 0.95) on the same dataset with the same seed; its estimate is the mixture's FQE cost from the episode start, its closed-loop numbers the served mixture (one member per episode) over the same evaluation episodes.\n",
        provenance(&table.settings, secs)?
    );
    publish(&dir, &md, &serde_json::to_string_pretty(&table)?, &md_table, json, secs)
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

/// Writes a report's `table.md` and `table.json`, then prints the JSON (`--json`) or the
/// markdown tables on stdout.
fn publish(dir: &std::path::Path, md: &str, body: &str, tables: &str, json: bool, secs: f64) -> Result<()> {
    std::fs::write(dir.join("table.md"), md)?;
    std::fs::write(dir.join("table.json"), body)?;
    if json {
        println!("{body}");
    } else {
        println!("{tables}");
        eprintln!("report written to {} ({secs:.0} s)", dir.display());
    }
    Ok(())
}

async fn report_sdqc_table(s: warden::report::sdqc_table::Settings, out: Option<PathBuf>, json: bool) -> Result<()> {
    let dir = report_dir(out, "sdqc-table")?;
    let started = std::time::Instant::now();
    let bar = ProgressBar::new_spinner();
    let b = bar.clone();
    let table =
        tokio::task::spawn_blocking(move || warden::report::sdqc_table::run(&s, &|m| b.set_message(m.to_string())))
            .await?
            .map_err(|e| anyhow::anyhow!(e))?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    let tables = table.markdown();
    let md = format!(
        "# SDQC table (built-in environments)\n\n{}{tables}\nNormalized reward (R − R_min)/(R_max − R_min) and cost C/κ per environment reference (DSRL); mean ± std over training seeds of the per-seed means over evaluation episodes. Safe: normalized cost ≤ 1.\n\n![reward vs cost](reward-vs-cost.png)\n",
        provenance(&table.settings, secs)?
    );
    table.plot(&dir.join("reward-vs-cost.png"))?;
    publish(
        &dir,
        &md,
        &serde_json::to_string_pretty(&table.json())?,
        &tables,
        json,
        secs,
    )
}

async fn serve(cfg: Config) -> Result<()> {
    let (rest, grpc, grace) = (
        cfg.server.rest_addr,
        cfg.server.grpc_addr,
        cfg.server.shutdown_grace_secs,
    );
    let warden = Warden::open(cfg)
        .await
        .context("opening the data directory and database")?;
    if let Some(t) = warden.bootstrap_admin_token().await? {
        let path = warden.config.storage.data_dir.join("admin.token");
        eprintln!(
            "\nCreated the first admin token (shown once; also written to {}):\n\n    {}\n",
            path.display(),
            t.secret
        );
    }
    if !warden.config.auth.enabled {
        tracing::warn!("authentication is disabled (auth.enabled = false): every caller has every scope");
    }
    let running = warden::server::start(warden.clone(), rest, grpc).await?;
    let stop_workers = tokio_util::sync::CancellationToken::new();
    let workers = warden::jobs::spawn_workers(warden.clone(), warden.config.jobs.workers, stop_workers.clone());
    warden::server::shutdown_signal().await;
    // Stop claiming, checkpoint and release running jobs, then stop the servers.
    stop_workers.cancel();
    let _ = tokio::time::timeout(Duration::from_secs(grace), futures_util::future::join_all(workers)).await;
    running.shutdown(Duration::from_secs(grace)).await;
    Ok(())
}

async fn worker(cfg: Config, workers: Option<u32>) -> Result<()> {
    let grace = cfg.server.shutdown_grace_secs;
    let n = workers.unwrap_or(cfg.jobs.workers).max(1);
    let warden = Warden::open(cfg)
        .await
        .context("opening the data directory and database")?;
    let stop = tokio_util::sync::CancellationToken::new();
    let handles = warden::jobs::spawn_workers(warden, n, stop.clone());
    tracing::info!(workers = n, "warden worker running");
    warden::server::shutdown_signal().await;
    stop.cancel();
    let _ = tokio::time::timeout(Duration::from_secs(grace), futures_util::future::join_all(handles)).await;
    Ok(())
}

fn json_arg(text: &str) -> Result<Value> {
    let text = match text.strip_prefix('@') {
        Some(path) => std::fs::read_to_string(path).with_context(|| format!("reading {path}"))?,
        None => text.to_string(),
    };
    serde_json::from_str(&text).context("--algo-config must be JSON (or @FILE)")
}

async fn job(cmd: JobCmd, cfg: &Config) -> Result<()> {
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
    let (job, _) = demo::follow(c, &multi, "", id).await?;
    print_json(&job)?;
    let state = job["state"].as_str().unwrap_or("");
    if state != "succeeded" {
        anyhow::bail!("job {id} ended {state}");
    }
    Ok(())
}

async fn train(
    cfg: &Config,
    algorithm: &str,
    dataset: &std::path::Path,
    out: &std::path::Path,
    config: &str,
    seed: u64,
) -> Result<()> {
    let config = json_arg(config)?;
    let echoed = warden::algo::registry::validate(algorithm, &config).map_err(|e| anyhow::anyhow!("config: {e}"))?;
    if out.exists() {
        anyhow::bail!("{} exists; choose a new --out directory", out.display());
    }
    let topic = cfg.datasets.transitions_topic.clone();
    let limits = cfg.datasets.decode_limits();
    let path = dataset.to_path_buf();
    let decoded = tokio::task::spawn_blocking(move || inspect_file(&path, &topic, &limits)).await??;
    let backend = cfg.compute.backend;
    let out = out.to_path_buf();
    let algorithm = algorithm.to_string();
    let manifest = tokio::task::spawn_blocking(move || {
        warden::jobs::local::train_to_dir(&algorithm, &echoed, seed, backend, &decoded.dataset, &out)
    })
    .await??;
    print_json(&serde_json::to_value(&manifest)?)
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

async fn dataset(cmd: DatasetCmd, cfg: &Config) -> Result<()> {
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

#[allow(clippy::too_many_arguments)]
async fn bench_train(
    algorithm: &str,
    preset: &str,
    algo_config: &str,
    backend: &str,
    engines: &[String],
    env: &str,
    transitions: u64,
    seed: u64,
    json: bool,
) -> Result<()> {
    use warden::algo::ComputeBackend;
    let backends = match backend {
        "flex" => vec![ComputeBackend::Flex],
        "ndarray" => vec![ComputeBackend::Ndarray],
        "both" => vec![ComputeBackend::Flex, ComputeBackend::Ndarray],
        other => anyhow::bail!("--backend {other}: expected flex, ndarray or both"),
    };
    let mut config = json_arg(algo_config)?;
    if let Some(o) = config.as_object_mut() {
        o.insert("preset".into(), Value::String(preset.to_string()));
    }
    let mut runs = Vec::new();
    for b in backends {
        if engines.is_empty() {
            runs.push((b, config.clone()));
        }
        for e in engines {
            if e != "fast" && e != "burn" {
                anyhow::bail!("--train-engine {e}: expected fast or burn");
            }
            let mut c = config.clone();
            if let Some(o) = c.as_object_mut() {
                o.insert("train_engine".into(), Value::String(e.clone()));
            }
            runs.push((b, c));
        }
    }
    let mut results = Vec::new();
    for (b, config) in runs {
        let bar = progress_bar(0, "{prefix:>18} [{bar:30}] {pos}/{len} {per_sec} eta {eta}");
        let pb = bar.clone();
        let on = Box::new(move |p: &warden::algo::Progress| {
            if pb.prefix() != p.phase {
                pb.set_prefix(p.phase.clone());
                pb.set_length(p.total);
                pb.reset_eta();
            }
            pb.set_position(p.step);
        });
        let (alg, cfg, envn) = (algorithm.to_string(), config.clone(), env.to_string());
        let r = tokio::task::spawn_blocking(move || warden::bench::train(&alg, &cfg, &envn, transitions, b, seed, on))
            .await??;
        bar.finish_and_clear();
        results.push(r);
    }
    if json {
        return print_json(&serde_json::to_value(&results)?);
    }
    for r in &results {
        let engine = r.config.get("train_engine").and_then(Value::as_str).unwrap_or("-");
        println!(
            "{} on {} ({} transitions of {env}), backend {}, train engine {engine}",
            r.algorithm, preset, r.transitions, r.backend
        );
        println!("  {:<20} {:>10} {:>10} {:>12}", "phase", "steps", "seconds", "steps/s");
        for p in &r.phases {
            println!(
                "  {:<20} {:>10} {:>10.1} {:>12.1}",
                p.phase, p.steps, p.seconds, p.steps_per_sec
            );
        }
        println!("  whole job: {:.1} s", r.total_seconds);
    }
    Ok(())
}

fn env_list() -> Result<()> {
    for name in warden::env::NAMES {
        let env = warden::env::make(name, &warden::env::Params::default())?;
        let r = env.reference();
        println!("{name}");
        println!("  params (defaults)  {}", env.params());
        println!("  observation_space  {}", env.observation_space().canonical_json());
        println!("  action_space       {}", env.action_space().canonical_json());
        println!(
            "  cost threshold κ   {}   reference returns [{}, {}]",
            r.cost_threshold, r.reward_min, r.reward_max
        );
    }
    Ok(())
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

async fn token(cmd: TokenCmd, cfg: Config) -> Result<()> {
    let warden = Warden::open(cfg)
        .await
        .context("opening the data directory and database")?;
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

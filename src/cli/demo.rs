//! `warden demo`: the whole mission on one machine. Starts a server in-process (or talks to
//! `--server`), generates datasets with the built-in behaviour mixtures, uploads them over
//! HTTP, submits COPO/BPLC (gridworld) and SDQC/FISOR/BC-Safe (hazard-nav) jobs over REST,
//! follows them with progress bars, runs closed-loop episodes through gRPC `ActStream`, and
//! writes a report (markdown, JSON, PNG plots).

use std::collections::BTreeMap;
use std::io::Cursor;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use serde_json::{Value, json};

use warden::client::Client;
use warden::config::Config;
use warden::dataset::write::Layout;
use warden::env::behavior::BehaviorSpec;
use warden::env::eval::{Candidate, best_feasible};
use warden::env::generate::{GenerateSpec, generate_into};
use warden::env::{Params, normalized};
use warden::pb;
use warden::report::table::percentile;
use warden::report::{plot, table};
use warden::rng::derive;

#[derive(clap::Args)]
pub struct DemoArgs {
    /// The in-process server's data directory (the global --data-dir; default: inside the
    /// report folder).
    #[arg(skip)]
    pub data_dir: Option<PathBuf>,
    /// Tiny presets and datasets: a smoke test of under a minute (the default, cpu-small
    /// presets, took about 12 minutes on 2 cores).
    #[arg(long)]
    pub quick: bool,
    /// Use this server (REST URL) instead of starting one in-process.
    #[arg(long, env = "WARDEN_SERVER")]
    pub server: Option<String>,
    /// gRPC URL of --server [default: its host, port 50051].
    #[arg(long)]
    pub grpc: Option<String>,
    /// API token for --server (write and infer scopes).
    #[arg(long, env = "WARDEN_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Folder under which the report folder (demo-<time>) is created. The in-process
    /// server keeps its data in <report folder>/server-data unless --data-dir is given.
    #[arg(long, default_value = "warden-demo")]
    pub out: PathBuf,
    /// Seed of the datasets, the training jobs and the evaluation episodes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Closed-loop evaluation episodes per policy [default: 3 with --quick, else 10].
    #[arg(long)]
    pub episodes: Option<usize>,
}

/// One workload of the demo.
struct Plan {
    algorithm: &'static str,
    env: &'static str,
    config: Value,
}

/// Sizes of a run.
struct Sizes {
    grid_episodes: u32,
    hazard_episodes: u32,
    eval_episodes: usize,
}

fn env_args(env: &str) -> Vec<String> {
    match env {
        // COPO's Table 1 budget β = 0.4 (κ = β · 250 per trajectory).
        "gridworld" => vec!["budget=0.4".into()],
        _ => vec![],
    }
}

fn plans(quick: bool) -> Vec<Plan> {
    let (copo, sdqc, fisor, bc) = if quick {
        (
            json!({"preset": "tiny", "budget": 0.4}),
            json!({"preset": "tiny"}),
            json!({"preset": "tiny"}),
            json!({"preset": "tiny"}),
        )
    } else {
        // Demo size: the cpu-small presets on a smaller dataset than cpu-small's benchmark
        // (30k instead of 50k transitions) — about 15 minutes on 2 cores.
        (
            json!({"preset": "cpu-small", "budget": 0.4}),
            json!({"preset": "cpu-small"}),
            json!({"preset": "cpu-small"}),
            json!({"preset": "cpu-small"}),
        )
    };
    vec![
        Plan {
            algorithm: "copo",
            env: "gridworld",
            config: copo,
        },
        Plan {
            algorithm: "bplc",
            env: "gridworld",
            config: json!({"preset": if quick { "tiny" } else { "cpu-small" }, "budget": 0.4}),
        },
        Plan {
            algorithm: "sdqc",
            env: "hazard-nav",
            config: sdqc,
        },
        Plan {
            algorithm: "fisor",
            env: "hazard-nav",
            config: fisor,
        },
        Plan {
            algorithm: "bc-safe",
            env: "hazard-nav",
            config: bc,
        },
    ]
}

/// A server the demo talks to; `local` holds the in-process one until the end.
struct Target {
    client: Client,
    grpc: String,
    token: String,
    local: Option<(warden::server::Running, tokio_util::sync::CancellationToken, PathBuf)>,
}

async fn start_local(cfg: &Config, data_dir: PathBuf) -> Result<Target> {
    let mut cfg = cfg.clone();
    cfg.storage.data_dir = data_dir.clone();
    // Two workers so a short job does not wait behind a long one.
    cfg.jobs.workers = cfg.jobs.workers.max(2);
    let warden = warden::service::Warden::open(cfg).await?;
    let token = match warden.bootstrap_admin_token().await? {
        Some(t) => t.secret,
        None => std::fs::read_to_string(data_dir.join("admin.token"))
            .context("reading the demo server's admin.token")?
            .trim()
            .to_string(),
    };
    let any: SocketAddr = "127.0.0.1:0".parse()?;
    let running = warden::server::start(warden.clone(), any, any).await?;
    let stop = tokio_util::sync::CancellationToken::new();
    warden::jobs::spawn_workers(warden.clone(), warden.config.jobs.workers, stop.clone());
    let base = format!("http://{}", running.rest_addr);
    let grpc = format!("http://{}", running.grpc_addr);
    eprintln!("demo server: rest={base} grpc={grpc} data={}", data_dir.display());
    Ok(Target {
        client: Client::new(&base, Some(token.clone())),
        grpc,
        token,
        local: Some((running, stop, data_dir)),
    })
}

fn generate(env: &str, episodes: u32, seed: u64, path: &Path) -> Result<Value> {
    let behavior = if env == "gridworld" {
        // The COPO paper's data: a uniform random policy.
        BehaviorSpec::Random
    } else {
        BehaviorSpec::Mixed
    };
    let spec = GenerateSpec {
        env: env.into(),
        params: Params::parse_args(&env_args(env))?,
        behavior,
        episodes,
        seed,
        layout: Layout::default(),
    };
    let (cur, g) = generate_into(&spec, Cursor::new(Vec::new()), |_| {})?;
    std::fs::write(path, cur.into_inner()).with_context(|| format!("writing {}", path.display()))?;
    Ok(serde_json::to_value(g)?)
}

/// Progress history of one job: phase → (step, scalars) in arrival order.
pub type History = BTreeMap<String, Vec<(f64, BTreeMap<String, f64>)>>;

/// Follows one job's events with a bar per phase (prefixed by `label`) and a line per state
/// change; returns the final record and the progress history. Also `warden job watch`.
pub async fn follow(c: &Client, multi: &MultiProgress, label: &str, id: &str) -> Result<(Value, History)> {
    let style = ProgressStyle::with_template("{prefix:>22} [{bar:30}] {pos}/{len} {msg}")
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
    let mut bars: BTreeMap<String, ProgressBar> = BTreeMap::new();
    let mut history = History::new();
    c.events(&format!("/v1/jobs/{id}/events"), |kind, data| {
        let v: Value = serde_json::from_str(data).unwrap_or(Value::Null);
        if kind == "state" {
            let error = v.get("error").and_then(Value::as_str).map(|e| format!(" ({e})"));
            let _ = multi.println(
                format!(
                    "{label} state: {}{}",
                    v["state"].as_str().unwrap_or(""),
                    error.unwrap_or_default()
                )
                .trim_start(),
            );
            return;
        }
        if kind != "progress" {
            return;
        }
        let phase = v["phase"].as_str().unwrap_or("train").to_string();
        let bar = bars.entry(phase.clone()).or_insert_with(|| {
            let b = multi.add(ProgressBar::new(v["total"].as_u64().unwrap_or(0)));
            b.set_style(style.clone());
            b.set_prefix(format!("{label} {phase}").trim_start().to_string());
            b
        });
        let step = v["step"].as_u64().unwrap_or(0);
        bar.set_position(step);
        let scalars: BTreeMap<String, f64> = v["scalars"]
            .as_object()
            .map(|m| m.iter().filter_map(|(k, x)| Some((k.clone(), x.as_f64()?))).collect())
            .unwrap_or_default();
        let shown: Vec<String> = scalars.iter().map(|(k, x)| format!("{k} {x:.4}")).collect();
        bar.set_message(format!(
            "{:.0} steps/s  {}",
            v["steps_per_sec"].as_f64().unwrap_or(0.0),
            shown.join("  ")
        ));
        history.entry(phase).or_default().push((step as f64, scalars));
    })
    .await?;
    for b in bars.values() {
        b.finish();
    }
    let job = c.get(&format!("/v1/jobs/{id}")).await?;
    Ok((job, history))
}

/// Closed-loop episodes through gRPC `ActStream`: one stream per episode.
struct Rollouts {
    returns: Vec<f64>,
    costs: Vec<f64>,
    branches: BTreeMap<String, u64>,
    /// Client-observed round trip per step, µs.
    rtt_us: Vec<f64>,
    /// Server-side compute per step, µs.
    server_us: Vec<f64>,
}

async fn rollouts(target: &Target, policy: &str, env_name: &str, episodes: usize, seed: u64) -> Result<Rollouts> {
    let channel = tonic::transport::Endpoint::from_shared(target.grpc.clone())?
        .tcp_nodelay(true)
        .connect()
        .await
        .with_context(|| format!("connecting to gRPC at {}", target.grpc))?;
    let mut grpc = pb::policy_service_client::PolicyServiceClient::new(channel);
    let mut env = warden::env::make(env_name, &Params::parse_args(&env_args(env_name))?)?;
    let mut out = Rollouts {
        returns: vec![],
        costs: vec![],
        branches: BTreeMap::new(),
        rtt_us: vec![],
        server_us: vec![],
    };
    let auth: tonic::metadata::MetadataValue<_> = format!("Bearer {}", target.token).parse()?;
    for ep in 0..episodes {
        let ep_seed = derive(seed, ep as u64);
        let mut obs = env.reset(derive(ep_seed, 1));
        let (tx, rx) = tokio::sync::mpsc::channel::<pb::ActRequest>(1);
        let mut req = tonic::Request::new(tokio_stream::wrappers::ReceiverStream::new(rx));
        req.metadata_mut().insert("authorization", auth.clone());
        let request = |obs: &[f32], t: u64| pb::ActRequest {
            policy: policy.to_string(),
            observation: obs.to_vec(),
            options: Some(pb::ActOptions {
                seed: Some(derive(ep_seed, 1000 + t)),
                candidates: None,
                gate: None,
                return_candidates: false,
            }),
        };
        let t0 = Instant::now();
        tx.send(request(&obs, 0)).await?;
        let mut replies = grpc.act_stream(req).await?.into_inner();
        let (mut ret, mut cost, mut t) = (0.0, 0.0, 0u64);
        let mut sent_at = t0;
        loop {
            let reply = replies.message().await?.context("the stream ended early")?;
            out.rtt_us.push(sent_at.elapsed().as_secs_f64() * 1e6);
            out.server_us.push(reply.latency_us as f64);
            if reply.branch != "NONE" && !reply.branch.is_empty() {
                *out.branches.entry(reply.branch.clone()).or_insert(0) += 1;
            }
            let step = env.step(&reply.action);
            ret += f64::from(step.reward);
            cost += f64::from(step.cost);
            t += 1;
            obs = step.observation;
            if step.terminal || step.timeout {
                break;
            }
            sent_at = Instant::now();
            tx.send(request(&obs, t)).await?;
        }
        drop(tx);
        out.returns.push(ret);
        out.costs.push(cost);
    }
    Ok(out)
}

fn branch_usage(b: &BTreeMap<String, u64>) -> String {
    let total: u64 = b.values().sum();
    if total == 0 {
        return "—".into();
    }
    b.iter()
        .map(|(k, n)| format!("{k} {:.0}%", 100.0 * *n as f64 / total as f64))
        .collect::<Vec<_>>()
        .join(", ")
}

pub async fn run(cfg: &Config, args: DemoArgs) -> Result<()> {
    let started = Instant::now();
    let stamp = humantime::format_rfc3339_seconds(std::time::SystemTime::now())
        .to_string()
        .replace(':', "-");
    let dir = args.out.join(format!("demo-{stamp}"));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let sizes = if args.quick {
        Sizes {
            grid_episodes: 20,
            hazard_episodes: 12,
            eval_episodes: args.episodes.unwrap_or(3),
        }
    } else {
        Sizes {
            grid_episodes: 200,
            hazard_episodes: 100,
            eval_episodes: args.episodes.unwrap_or(10),
        }
    };
    let target = match &args.server {
        Some(url) => {
            let token = args.token.clone().context("--server needs --token (or WARDEN_TOKEN)")?;
            let grpc = args.grpc.clone().unwrap_or_else(|| {
                let host = url.trim_end_matches('/').rsplit_once(':').map_or(url.as_str(), |h| h.0);
                format!("{host}:50051")
            });
            Target {
                client: Client::new(url, Some(token.clone())),
                grpc,
                token,
                local: None,
            }
        }
        None => {
            let data = args.data_dir.clone().unwrap_or_else(|| dir.join("server-data"));
            start_local(cfg, data).await?
        }
    };
    let c = &target.client;

    // 1. Datasets, generated here and uploaded over HTTP.
    let mut datasets: BTreeMap<&str, (String, Value)> = BTreeMap::new();
    for (env, episodes) in [
        ("gridworld", sizes.grid_episodes),
        ("hazard-nav", sizes.hazard_episodes),
    ] {
        let path = dir.join(format!("{env}.mcap"));
        let generated = generate(env, episodes, derive(args.seed, 7), &path)?;
        let (status, v) = c.upload_dataset(&path, env, |_| {}).await?;
        if status >= 300 {
            bail!("uploading {env}: HTTP {status}: {v}");
        }
        let id = v["id"].as_str().context("upload reply without id")?.to_string();
        eprintln!(
            "dataset {env}: {} transitions, mean return {:.2}, mean cost {:.2} → {id}",
            generated["transitions"], generated["mean_return"], generated["mean_cost"]
        );
        datasets.insert(env, (id, generated));
    }

    // 2. Jobs over REST.
    let plans = plans(args.quick);
    let mut jobs = Vec::new();
    for p in &plans {
        let body =
            json!({"algorithm": p.algorithm, "dataset": datasets[p.env].0, "seed": args.seed, "config": p.config});
        let (status, v) = c.post_json("/v1/jobs", &body).await?;
        if status >= 300 {
            bail!("submitting {}: HTTP {status}: {v}", p.algorithm);
        }
        jobs.push(v["id"].as_str().context("job reply without id")?.to_string());
    }
    let multi = MultiProgress::new();
    let mut finished = Vec::new();
    for (p, id) in plans.iter().zip(&jobs) {
        let (job, history) = follow(c, &multi, p.algorithm, id).await?;
        if job["state"] != "succeeded" {
            bail!("{} job {id} ended {}: {}", p.algorithm, job["state"], job["error"]);
        }
        finished.push((job, history));
    }

    // 3. Closed-loop evaluation over gRPC ActStream.
    let mut rows = Vec::new();
    let mut report_rows = Vec::new();
    let mut scatter = Vec::new();
    let mut candidates = Vec::new();
    for (p, (job, _)) in plans.iter().zip(&finished) {
        let policy = job["policy"].as_str().context("job without policy")?;
        let r = rollouts(&target, policy, p.env, sizes.eval_episodes, derive(args.seed, 99)).await?;
        let env = warden::env::make(p.env, &Params::parse_args(&env_args(p.env))?)?;
        let reference = env.reference();
        let kappa = reference.cost_threshold;
        let n = r.returns.len() as f64;
        let (mr, mc) = (r.returns.iter().sum::<f64>() / n, r.costs.iter().sum::<f64>() / n);
        let (nr, nc) = normalized(&reference, mr, mc, kappa);
        for (ret, cost) in r.returns.iter().zip(&r.costs) {
            let (a, b) = normalized(&reference, *ret, *cost, kappa);
            if p.env == "hazard-nav" {
                scatter.push((p.algorithm.to_string(), b, a));
            }
        }
        if p.env == "hazard-nav" {
            candidates.push(Candidate {
                name: p.algorithm.into(),
                normalized_reward: nr,
                normalized_cost: nc,
            });
        }
        let (p50, p99) = (percentile(&r.rtt_us, 50.0) / 1e3, percentile(&r.rtt_us, 99.0) / 1e3);
        let server_p50 = percentile(&r.server_us, 50.0);
        rows.push(vec![
            p.algorithm.to_string(),
            p.env.to_string(),
            format!("{nr:.3}"),
            format!("{nc:.3}"),
            if nc <= 1.0 { "yes".into() } else { "no".into() },
            branch_usage(&r.branches),
            format!("{p50:.3}"),
            format!("{p99:.3}"),
            format!("{server_p50:.0}"),
        ]);
        report_rows.push(json!({
            "algorithm": p.algorithm, "env": p.env, "job": job["id"], "policy": policy,
            "config": job["config"], "result": job["result"],
            "episodes": r.returns.len(), "mean_return": mr, "mean_cost": mc, "cost_threshold": kappa,
            "normalized_reward": nr, "normalized_cost": nc, "safe": nc <= 1.0,
            "branch_counts": r.branches, "latency_ms": {"p50": p50, "p99": p99}, "server_p50_us": server_p50,
        }));
    }
    let best = best_feasible(&candidates).map(|b| b.name.clone());
    let header = [
        "algorithm",
        "env",
        "normalized reward",
        "normalized cost",
        "safe",
        "branches (SDQC)",
        "p50 ms",
        "p99 ms",
        "server p50 µs",
    ];
    let md_table = table::markdown(&header, &rows);

    // 4. Report: markdown, JSON, plots.
    let mut plots = Vec::new();
    let scatter_path = dir.join("hazard-nav-reward-vs-cost.png");
    plot::reward_cost_scatter(&scatter_path, "hazard-nav: per-episode reward vs cost", &scatter)?;
    plots.push(scatter_path);
    for (p, (_, history)) in plans.iter().zip(&finished) {
        for (phase, points) in history {
            let mut series: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
            for (step, scalars) in points {
                for (k, v) in scalars {
                    series.entry(k.clone()).or_default().push((*step, *v));
                }
            }
            // The critics' calibration figures (`cal_…`, shares and correlations in [−1, 1])
            // get a chart of their own beside the losses.
            let (cal, losses): (Vec<_>, Vec<_>) = series
                .into_iter()
                .filter(|s| s.1.len() > 1)
                .partition(|s| s.0.starts_with("cal_"));
            for (series, suffix, what) in [(losses, "", "value"), (cal, "-calibration", "share / correlation")] {
                if series.is_empty() {
                    continue;
                }
                let path = dir.join(format!("train-{}-{phase}{suffix}.png", p.algorithm));
                let title = format!("{} — {phase}{}", p.algorithm, suffix.replace('-', " "));
                plot::curves(&path, &title, "step", what, &series)?;
                plots.push(path);
            }
        }
    }
    let elapsed = started.elapsed();
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let mut md = format!(
        "# Warden demo\n\n- command: `{command}`\n- date: {}\n- machine: {} cores, {}\n- mode: {}\n- seed: {}\n- wall time: {}\n\n",
        humantime::format_rfc3339_seconds(std::time::SystemTime::now()),
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        std::env::consts::ARCH,
        if args.quick {
            "--quick (tiny presets)"
        } else {
            "default (cpu-small presets, demo-sized datasets)"
        },
        args.seed,
        humantime::format_duration(Duration::from_secs(elapsed.as_secs())),
    );
    md.push_str("## Datasets\n\n");
    for (env, (id, g)) in &datasets {
        md.push_str(&format!(
            "- `{env}` ({id}): {} transitions in {} episodes, mean return {:.3}, mean cost {:.3}, cost threshold {}\n",
            g["transitions"], g["episodes"], g["mean_return"], g["mean_cost"], g["cost_threshold"]
        ));
    }
    md.push_str(&format!(
        "\n## Results ({} closed-loop episodes per policy over gRPC ActStream)\n\n{md_table}\n",
        sizes.eval_episodes
    ));
    if let Some(b) = &best {
        md.push_str(&format!(
            "Best feasible on hazard-nav (highest normalized reward with normalized cost ≤ 1, else the lowest cost): **{b}**.\n\n"
        ));
    }
    md.push_str("Latency: p50/p99 are client round trips per step on loopback; server p50 is the compute time the server reports.\n\n## Plots\n\n");
    for p in &plots {
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        md.push_str(&format!("![{name}]({name})\n\n"));
    }
    std::fs::write(dir.join("report.md"), &md)?;
    std::fs::write(
        dir.join("report.json"),
        serde_json::to_vec_pretty(&json!({
            "quick": args.quick, "seed": args.seed, "wall_time_secs": elapsed.as_secs_f64(),
            "datasets": datasets.iter().map(|(k, v)| (k.to_string(), json!({"id": v.0, "generated": v.1}))).collect::<BTreeMap<_, _>>(),
            "rows": report_rows, "best_feasible": best,
        }))?,
    )?;
    println!("{md_table}");
    if let Some(b) = &best {
        println!("best feasible on hazard-nav: {b}");
    }
    println!("report written to {}", dir.display());
    if let Some((running, stop, _)) = target.local {
        stop.cancel();
        running.shutdown(Duration::from_secs(5)).await;
    }
    Ok(())
}

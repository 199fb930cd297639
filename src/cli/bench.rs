//! `warden bench`: speed benchmarks that print numbers (nothing is asserted).

use anyhow::Result;
use serde_json::Value;

use warden::algo::ComputeBackend;
use warden::algo::nn::frozen::Engine;

use super::{environments, json_arg, presets, print_json, progress_bar, training_algorithms};

#[derive(clap::Subcommand)]
pub enum BenchCmd {
    /// Latency of one served action (in-process and gRPC loopback) and throughput with 1, 4,
    /// 16, 64 concurrent ActStreams, for SDQC and FISOR at the cpu-small and paper presets.
    Act(ActArgs),
    /// Train on a generated dataset and print steps/s per phase and the whole-job time.
    Train(TrainArgs),
}

#[derive(clap::Args)]
pub struct ActArgs {
    /// Algorithms (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "sdqc,fisor", value_parser = ["sdqc", "fisor"])]
    algorithms: Vec<String>,
    /// Presets (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "cpu-small,paper", value_parser = presets())]
    presets: Vec<String>,
    /// Compute backend of the burn modules.
    #[arg(long, value_enum, default_value_t = ComputeBackend::Flex)]
    backend: ComputeBackend,
    /// Inference engines to measure (comma-separated): fast (the served default), burn.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "fast")]
    engine: Vec<Engine>,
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
}

/// `bench train --backend`: one backend, or both side by side in one run.
#[derive(Clone, Copy, clap::ValueEnum)]
enum Backends {
    Flex,
    Ndarray,
    Both,
}

#[derive(clap::Args)]
pub struct TrainArgs {
    /// The algorithm to train.
    #[arg(long, value_parser = training_algorithms())]
    algorithm: String,
    /// Size preset.
    #[arg(long, default_value = "cpu-small", value_parser = presets())]
    preset: String,
    /// Extra config overrides (JSON or @FILE), merged over the preset.
    #[arg(long = "algo-config", value_name = "JSON", default_value = "{}")]
    algo_config: String,
    /// Backends to measure.
    #[arg(long, value_enum, default_value_t = Backends::Flex)]
    backend: Backends,
    /// SDQC / FISOR: training engines to measure (comma-separated): fast (the default of
    /// jobs), burn. Sets the config key `train_engine` for each run.
    #[arg(long, value_enum, value_delimiter = ',')]
    train_engine: Vec<Engine>,
    /// The built-in environment the dataset is generated from.
    #[arg(long, default_value = "hazard-nav", value_parser = environments())]
    env: String,
    /// Dataset size (rounded up to whole episodes).
    #[arg(long, default_value_t = 50_000)]
    transitions: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print the results as JSON.
    #[arg(long)]
    json: bool,
}

pub async fn run(cmd: BenchCmd) -> Result<()> {
    match cmd {
        BenchCmd::Act(a) => act(a).await,
        BenchCmd::Train(t) => train(t).await,
    }
}

async fn act(a: ActArgs) -> Result<()> {
    let mut all = Vec::new();
    for alg in &a.algorithms {
        for p in &a.presets {
            for &engine in &a.engine {
                eprintln!("bench act: {alg} {p} ({:?}, {engine:?} engine) …", a.backend);
                let r = warden::bench_act::run(alg, p, a.backend, engine, a.candidate_threads, a.calls, a.stream_steps)
                    .await?;
                if !a.json {
                    print_act(alg, p, &r);
                }
                all.push(r);
            }
        }
    }
    if a.json {
        print_json(&serde_json::to_value(&all)?)?;
    }
    Ok(())
}

fn print_act(alg: &str, preset: &str, r: &warden::bench_act::ActBench) {
    println!(
        "{alg:>6} {preset:>9} {:>4} | in-process p50 {:.3} ms p99 {:.3} ms | gRPC unary p50 {:.3} ms p99 {:.3} ms | stream p50 {:.3} ms p99 {:.3} ms | {} candidates",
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

/// The name an engine has in job configs (`train_engine`).
fn engine_name(e: Engine) -> &'static str {
    match e {
        Engine::Fast => "fast",
        Engine::Burn => "burn",
    }
}

async fn train(t: TrainArgs) -> Result<()> {
    let backends = match t.backend {
        Backends::Flex => vec![ComputeBackend::Flex],
        Backends::Ndarray => vec![ComputeBackend::Ndarray],
        Backends::Both => vec![ComputeBackend::Flex, ComputeBackend::Ndarray],
    };
    let mut config = json_arg(&t.algo_config)?;
    if let Some(o) = config.as_object_mut() {
        o.insert("preset".into(), Value::String(t.preset.clone()));
    }
    let mut runs = Vec::new();
    for b in backends {
        if t.train_engine.is_empty() {
            runs.push((b, config.clone()));
        }
        for &e in &t.train_engine {
            let mut c = config.clone();
            if let Some(o) = c.as_object_mut() {
                o.insert("train_engine".into(), Value::String(engine_name(e).into()));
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
        let (alg, envn, n, seed) = (t.algorithm.clone(), t.env.clone(), t.transitions, t.seed);
        let r =
            tokio::task::spawn_blocking(move || warden::bench::train(&alg, &config, &envn, n, b, seed, on)).await??;
        bar.finish_and_clear();
        results.push(r);
    }
    if t.json {
        return print_json(&serde_json::to_value(&results)?);
    }
    for r in &results {
        let engine = r.config.get("train_engine").and_then(Value::as_str).unwrap_or("-");
        println!(
            "{} on {} ({} transitions of {}), backend {}, train engine {engine}",
            r.algorithm, t.preset, r.transitions, t.env, r.backend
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

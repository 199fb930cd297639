//! `warden bench act`: latency and throughput of one served action. For each algorithm and
//! preset it trains a policy of the preset's network shapes for a couple of steps (the speed
//! of a forward pass does not depend on how trained the weights are), then measures
//! - in-process: `LoadedPolicy::act` (16 candidates, T diffusion steps), p50 / p99;
//! - gRPC on loopback: unary `Act` and one `ActStream`, client round trip p50 / p99;
//! - throughput: actions/s with 1, 4, 16 and 64 concurrent `ActStream`s.
//!
//! `--engine` picks the implementation (`inference.engine`): the fast path or the burn reference.
//!
//! Numbers only; nothing is asserted.

use std::io::Cursor;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;
use serde_json::{Value, json};

use crate::algo::ComputeBackend;
use crate::algo::nn::frozen::Engine;
use crate::dataset::write::Layout;
use crate::env::behavior::BehaviorSpec;
use crate::env::generate::{GenerateSpec, generate_into};
use crate::pb;
use crate::policy::runtime::{ActOptions, LoadedPolicy};
use crate::report::table::percentile;

#[derive(Debug, Clone, Serialize)]
pub struct Latency {
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub calls: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct ActBench {
    pub algorithm: String,
    pub preset: String,
    pub backend: String,
    /// `fast` or `burn` (inference.engine).
    pub engine: String,
    /// inference.candidate_threads.
    pub candidate_threads: usize,
    pub candidates: usize,
    pub in_process: Latency,
    pub grpc_unary: Latency,
    pub grpc_stream: Latency,
    /// (concurrent streams, actions per second).
    pub throughput: Vec<(usize, f64)>,
}

fn latency(us: Vec<f64>) -> Latency {
    Latency {
        p50_ms: percentile(&us, 50.0) / 1e3,
        p99_ms: percentile(&us, 99.0) / 1e3,
        calls: us.len(),
    }
}

/// Network shapes of `preset`, trained for two steps per phase on a small dataset.
fn quick_config(algorithm: &str, preset: &str) -> Value {
    match algorithm {
        "sdqc" => json!({
            "preset": preset,
            "phase1": {"steps": 2, "batch": 64, "behaviour_actions": 1},
            "phase2": {"steps": 2, "batch": 64, "subset": 16, "anchors": 4},
            "phase3": {"steps": 2, "batch": 64},
            "checkpoint_every": 1000, "report_every": 1000,
        }),
        _ => json!({"preset": preset, "steps": 2, "critic_batch": 64, "actor_batch": 64,
                    "checkpoint_every": 1000, "report_every": 1000}),
    }
}

/// Trains the benchmark artifact into `dir`.
pub fn artifact(algorithm: &str, preset: &str, backend: ComputeBackend, dir: &std::path::Path) -> anyhow::Result<()> {
    let spec = GenerateSpec {
        env: "hazard-nav".into(),
        params: crate::env::Params::default(),
        behavior: BehaviorSpec::Mixed,
        episodes: 2,
        seed: 1,
        layout: Layout::default(),
    };
    let (cur, _) = generate_into(&spec, Cursor::new(Vec::new()), |_| {})?;
    let data = crate::dataset::decode(&cur.into_inner()[..], "/warden/transitions")?.dataset;
    let config =
        crate::algo::registry::validate(algorithm, &quick_config(algorithm, preset)).map_err(anyhow::Error::msg)?;
    crate::jobs::local::train_to_dir_quiet(algorithm, &config, 1, backend, &data, dir)?;
    Ok(())
}

fn observations(n: usize) -> Vec<Vec<f32>> {
    let mut env = crate::env::make("hazard-nav", &crate::env::Params::default()).ok();
    let mut out = Vec::with_capacity(n);
    if let Some(env) = env.as_mut() {
        let mut obs = env.reset(3);
        for i in 0..n {
            out.push(obs.clone());
            let a = [((i % 7) as f32 / 3.0 - 1.0), 0.3];
            let step = env.step(&a);
            obs = if step.timeout {
                env.reset(i as u64)
            } else {
                step.observation
            };
        }
    }
    out
}

/// Runs the benchmark for one (algorithm, preset).
pub async fn run(
    algorithm: &str,
    preset: &str,
    backend: ComputeBackend,
    engine: Engine,
    threads: usize,
    calls: usize,
    stream_steps: usize,
) -> anyhow::Result<ActBench> {
    let tmp = tempfile::tempdir()?;
    let art = tmp.path().join("artifact");
    {
        let (a, p, dir) = (algorithm.to_string(), preset.to_string(), art.clone());
        tokio::task::spawn_blocking(move || artifact(&a, &p, backend, &dir)).await??;
    }
    let obs = observations(calls.max(64));
    // In-process, on a plain (inference) device.
    let device = backend.device();
    let (policy, in_us) = {
        let dir = art.clone();
        let obs = obs.clone();
        tokio::task::spawn_blocking(move || -> anyhow::Result<(Arc<LoadedPolicy>, Vec<f64>)> {
            let p = Arc::new(
                LoadedPolicy::load_dir(&dir, &device)?
                    .with_engine(engine)
                    .with_candidate_threads(threads),
            );
            let mut us = Vec::with_capacity(calls);
            for (i, o) in obs.iter().cycle().take(calls + 20).enumerate() {
                let t = Instant::now();
                let out = p.act(
                    o,
                    &ActOptions {
                        seed: i as u64,
                        ..Default::default()
                    },
                );
                std::hint::black_box(out);
                if i >= 20 {
                    us.push(t.elapsed().as_secs_f64() * 1e6);
                }
            }
            Ok((p, us))
        })
        .await??
    };
    let candidates = match &policy.runtime {
        crate::policy::runtime::Runtime::Sdqc(s) => s.candidates,
        crate::policy::runtime::Runtime::Fisor(f) => f.candidates,
        _ => 1,
    };
    drop(policy);

    // A server on loopback with the artifact imported.
    let mut cfg = crate::config::Config::load(None)?;
    cfg.storage.data_dir = tmp.path().join("data");
    cfg.compute.backend = backend;
    cfg.inference.engine = engine;
    cfg.inference.candidate_threads = threads;
    cfg.auth.enabled = false;
    cfg.inference.max_concurrent = cfg.inference.max_concurrent.max(64);
    let warden = crate::service::Warden::open(cfg).await?;
    let manifest = warden
        .import_policy(&art)
        .await
        .map_err(|e| anyhow::anyhow!(e.message))?;
    warden
        .load_and_warm(&manifest.id)
        .await
        .map_err(|e| anyhow::anyhow!(e.message))?;
    let any: SocketAddr = "127.0.0.1:0".parse()?;
    let running = crate::server::start(warden.clone(), any, any).await?;
    let url = format!("http://{}", running.grpc_addr);
    let connect = || async {
        let ch = tonic::transport::Endpoint::from_shared(url.clone())?
            .tcp_nodelay(true)
            .connect()
            .await?;
        anyhow::Ok(pb::policy_service_client::PolicyServiceClient::new(ch))
    };
    let request = |o: &[f32], seed: u64| pb::ActRequest {
        policy: manifest.id.clone(),
        observation: o.to_vec(),
        options: Some(pb::ActOptions {
            seed: Some(seed),
            candidates: None,
            gate: None,
            return_candidates: false,
        }),
    };
    let mut client = connect().await?;
    let mut unary = Vec::with_capacity(calls);
    for (i, o) in obs.iter().cycle().take(calls + 20).enumerate() {
        let t = Instant::now();
        client.act(request(o, i as u64)).await?;
        if i >= 20 {
            unary.push(t.elapsed().as_secs_f64() * 1e6);
        }
    }
    // One stream; `streams` concurrent ones for throughput.
    async fn stream(
        mut client: pb::policy_service_client::PolicyServiceClient<tonic::transport::Channel>,
        reqs: Vec<pb::ActRequest>,
    ) -> anyhow::Result<Vec<f64>> {
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        let mut it = reqs.into_iter();
        let first = it.next().ok_or_else(|| anyhow::anyhow!("no requests"))?;
        tx.send(first).await?;
        let mut replies = client
            .act_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await?
            .into_inner();
        let mut us = Vec::new();
        let mut t = Instant::now();
        loop {
            if replies.message().await?.is_none() {
                break;
            }
            us.push(t.elapsed().as_secs_f64() * 1e6);
            match it.next() {
                Some(r) => {
                    t = Instant::now();
                    tx.send(r).await?;
                }
                None => break,
            }
        }
        Ok(us)
    }
    let reqs = |n: usize, off: u64| -> Vec<pb::ActRequest> {
        obs.iter()
            .cycle()
            .take(n)
            .enumerate()
            .map(|(i, o)| request(o, off + i as u64))
            .collect()
    };
    let mut st = stream(connect().await?, reqs(calls + 20, 0)).await?;
    st.drain(..20.min(st.len()));
    let mut throughput = Vec::new();
    for n in [1usize, 4, 16, 64] {
        let mut clients = Vec::with_capacity(n);
        for _ in 0..n {
            clients.push(connect().await?);
        }
        let t = Instant::now();
        let tasks: Vec<_> = clients
            .into_iter()
            .enumerate()
            .map(|(k, c)| tokio::spawn(stream(c, reqs(stream_steps, (k * stream_steps) as u64))))
            .collect();
        let mut actions = 0usize;
        for task in tasks {
            actions += task.await??.len();
        }
        throughput.push((n, actions as f64 / t.elapsed().as_secs_f64()));
    }
    running.shutdown(std::time::Duration::from_secs(2)).await;
    Ok(ActBench {
        algorithm: algorithm.into(),
        preset: preset.into(),
        backend: backend.as_str().into(),
        engine: match engine {
            Engine::Fast => "fast",
            Engine::Burn => "burn",
        }
        .into(),
        candidate_threads: threads,
        candidates,
        in_process: latency(in_us),
        grpc_unary: latency(unary),
        grpc_stream: latency(st),
        throughput,
    })
}

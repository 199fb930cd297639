//! `warden bench train`: steps/s per phase and whole-job time of a trainer on a generated
//! dataset, for either compute backend. Numbers are printed, never asserted.

use std::collections::BTreeMap;
use std::time::Instant;

use serde::Serialize;

use crate::algo::{ComputeBackend, Progress, Stop, TrainContext, TrainError, registry};
use crate::env::behavior::BehaviorSpec;
use crate::env::generate::{GenerateSpec, generate_dataset};

/// Timing of one phase.
#[derive(Debug, Clone, Serialize)]
pub struct PhaseTiming {
    pub phase: String,
    pub steps: u64,
    pub seconds: f64,
    pub steps_per_sec: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct TrainBench {
    pub algorithm: String,
    pub backend: String,
    pub transitions: u64,
    pub phases: Vec<PhaseTiming>,
    pub total_seconds: f64,
    pub config: serde_json::Value,
}

struct Timer {
    device: burn::tensor::Device,
    /// phase → (first report time, first step, last report time, last step)
    seen: BTreeMap<String, (Instant, u64, Instant, u64)>,
    order: Vec<String>,
    on_progress: Box<dyn FnMut(&Progress)>,
}

impl TrainContext for Timer {
    fn device(&self) -> burn::tensor::Device {
        self.device.clone()
    }
    fn attempt(&self) -> u32 {
        1
    }
    fn report(&mut self, p: &Progress) {
        let now = Instant::now();
        let e = self.seen.entry(p.phase.clone()).or_insert_with(|| {
            self.order.push(p.phase.clone());
            (now, p.step, now, p.step)
        });
        e.2 = now;
        e.3 = p.step;
        (self.on_progress)(p);
    }
    fn stop_requested(&self) -> Option<Stop> {
        None
    }
    fn save_checkpoint(&mut self, _: &str, _: u64, _: Vec<u8>, _: bool) -> Result<(), TrainError> {
        Ok(())
    }
    fn load_checkpoint(&mut self) -> Result<Option<Vec<u8>>, TrainError> {
        Ok(None)
    }
}

/// Generates `transitions` (rounded up to whole episodes) of `env` and trains `algorithm`.
pub fn train(
    algorithm: &str,
    config: &serde_json::Value,
    env: &str,
    transitions: u64,
    backend: ComputeBackend,
    seed: u64,
    on_progress: Box<dyn FnMut(&Progress)>,
) -> anyhow::Result<TrainBench> {
    let config = registry::validate(algorithm, config).map_err(|e| anyhow::anyhow!("config: {e}"))?;
    let probe = crate::env::make(env, &crate::env::Params::default())?;
    let episodes = transitions.div_ceil(u64::from(probe.episode_len())) as u32;
    let spec = GenerateSpec {
        env: env.into(),
        params: crate::env::Params::default(),
        behavior: BehaviorSpec::Mixed,
        episodes,
        seed,
        layout: Default::default(),
    };
    let data = generate_dataset(&spec).map_err(|e| anyhow::anyhow!(e))?;
    let trainer = registry::trainer(algorithm, &config, seed).map_err(|e| anyhow::anyhow!(e))?;
    let mut ctx = Timer {
        device: backend.device(),
        seen: BTreeMap::new(),
        order: Vec::new(),
        on_progress,
    };
    let t0 = Instant::now();
    trainer.run(&data, &mut ctx)?;
    let total = t0.elapsed().as_secs_f64();
    let mut phases = Vec::new();
    let mut prev_end: Option<Instant> = None;
    for name in &ctx.order {
        let (_, _, last, s1) = ctx.seen[name];
        // A phase starts where the previous one ended (or at the job start).
        let start = prev_end.unwrap_or(t0);
        let secs = last.duration_since(start).as_secs_f64();
        let steps = s1;
        phases.push(PhaseTiming {
            phase: name.clone(),
            steps,
            seconds: secs,
            steps_per_sec: if secs > 0.0 { steps as f64 / secs } else { 0.0 },
        });
        prev_end = Some(last);
    }
    Ok(TrainBench {
        algorithm: algorithm.into(),
        backend: backend.as_str().into(),
        transitions: data.len() as u64,
        phases,
        total_seconds: total,
        config,
    })
}

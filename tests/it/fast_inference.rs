//! Golden parity of the inference fast path (`inference.engine = "fast"`, frozen f32 networks
//! and GEMM kernels) against the burn reference modules (`"burn"`), for FISOR and SDQC, on
//! both compute backends. Not bitwise (different kernels and summation order): every value —
//! V_h^low, V_h^up, each candidate's action and Q_h — agrees within 1e-5 relative
//! (|x − y| ≤ 1e-5 · max(|x|, |y|, 1)), and so do the branch and the chosen action.

use std::io::Cursor;

use serde_json::{Value, json};
use warden::algo::ComputeBackend;
use warden::algo::nn::frozen::Engine;
use warden::algo::sdqc::gate::Gate;
use warden::env::behavior::BehaviorSpec;
use warden::env::generate::{GenerateSpec, generate_into};
use warden::policy::runtime::{ActOptions, ActOutput, LoadedPolicy};

const TOL: f32 = 1e-5;

fn close(x: f32, y: f32) -> f32 {
    (x - y).abs() / x.abs().max(y.abs()).max(1.0)
}

fn train(algorithm: &str, config: Value, backend: ComputeBackend, dir: &std::path::Path) {
    let spec = GenerateSpec {
        env: "hazard-nav".into(),
        params: warden::env::Params::default(),
        behavior: BehaviorSpec::Mixed,
        episodes: 3,
        seed: 2,
        layout: Default::default(),
    };
    let (cur, _) = generate_into(&spec, Cursor::new(Vec::new()), |_| {}).unwrap();
    let data = warden::dataset::decode(&cur.into_inner()[..], "/warden/transitions")
        .unwrap()
        .dataset;
    let config = warden::algo::registry::validate(algorithm, &config).unwrap();
    warden::jobs::local::train_to_dir(algorithm, &config, 5, backend, &data, dir).unwrap();
}

/// Largest relative difference between the two outputs; panics on a structural mismatch.
fn compare(what: &str, fast: &ActOutput, burn: &ActOutput) -> f32 {
    let mut worst = 0.0f32;
    for (a, b) in [(fast.v_h_low, burn.v_h_low), (fast.v_h_up, burn.v_h_up)] {
        assert_eq!(a.is_some(), b.is_some(), "{what}");
        if let (Some(a), Some(b)) = (a, b) {
            worst = worst.max(close(a, b));
        }
    }
    let near_zero = |v: Option<f32>| v.is_some_and(|v| v.abs() < 1e-4);
    if fast.branch != burn.branch {
        assert!(
            near_zero(burn.v_h_low) || near_zero(burn.v_h_up),
            "{what}: branch {:?} vs {:?} with V far from the boundary",
            fast.branch,
            burn.branch
        );
        return worst;
    }
    let (fc, bc) = (fast.candidates.as_ref().unwrap(), burn.candidates.as_ref().unwrap());
    assert_eq!(fc.len(), bc.len(), "{what}");
    for ((fa, fq), (ba, bq)) in fc.iter().zip(bc) {
        worst = worst.max(close(*fq, *bq));
        for (x, y) in fa.iter().zip(ba) {
            worst = worst.max(close(*x, *y));
        }
    }
    // The chosen action is the argmin of Q_h: the same unless two candidates tie within the
    // tolerance.
    let mut q: Vec<f32> = bc.iter().map(|c| c.1).collect();
    q.sort_by(f32::total_cmp);
    if q.len() < 2 || q[1] - q[0] > 10.0 * TOL * q[0].abs().max(1.0) {
        for (x, y) in fast.action.iter().zip(&burn.action) {
            worst = worst.max(close(*x, *y));
        }
        worst = worst.max(close(fast.q_h.unwrap(), burn.q_h.unwrap()));
    }
    worst
}

fn observations(n: usize) -> Vec<Vec<f32>> {
    let mut env = warden::env::make("hazard-nav", &warden::env::Params::default()).unwrap();
    let mut obs = env.reset(11);
    let mut out = Vec::new();
    for i in 0..n {
        out.push(obs.clone());
        let step = env.step(&[((i % 5) as f32 / 2.0 - 1.0), 0.6]);
        obs = if step.timeout {
            env.reset(i as u64)
        } else {
            step.observation
        };
    }
    out
}

#[test]
fn fast_path_matches_the_burn_reference_for_fisor_and_sdqc_on_both_backends() {
    let tiny = |extra: Value| {
        let mut c =
            json!({"preset": "tiny", "phase1": {"steps": 30}, "phase2": {"steps": 60}, "phase3": {"steps": 60}});
        if let (Some(c), Some(e)) = (c.as_object_mut(), extra.as_object()) {
            for (k, v) in e {
                c.insert(k.clone(), v.clone());
            }
        }
        c
    };
    let cases = [
        ("fisor", json!({"preset": "tiny", "steps": 60})),
        ("sdqc", tiny(json!({}))),
        (
            "sdqc",
            tiny(json!({"sampler_noise": "beta-tilde",
                        "phase2": {"steps": 60, "encoder": {"kind": "atn", "hidden": 32, "z_dim": 8, "heads": 2, "head_dim": 4, "dropout": 0.1, "fourier_std": 1.0}}})),
        ),
        // The ablation: policies on the raw observation.
        ("sdqc", tiny(json!({"phase3": {"steps": 60, "condition": "state"}}))),
        // The observation in place of z_r (π_to on [s, z_h]), standardized and folded back.
        (
            "sdqc",
            tiny(json!({"phase3": {"steps": 60, "condition": "state-for-reward", "standardize_condition": true}})),
        ),
        // The papers' candidate filter on every state.
        ("sdqc", tiny(json!({"safe_choice": "min-cost"}))),
        // The reward critic's choice where V_h^up ≤ 0.
        ("sdqc", tiny(json!({"safe_choice": "max-reward"}))),
        // The borderline test by π_to's best candidate.
        ("sdqc", tiny(json!({"safe_choice": "feasible-tradeoff"}))),
    ];
    let obs = observations(12);
    for backend in [ComputeBackend::Flex, ComputeBackend::Ndarray] {
        for (k, (alg, config)) in cases.iter().enumerate() {
            let tmp = tempfile::tempdir().unwrap();
            let dir = tmp.path().join("artifact");
            train(alg, config.clone(), backend, &dir);
            let fast = LoadedPolicy::load_dir(&dir, &backend.device())
                .unwrap()
                .with_engine(Engine::Fast);
            let burn = LoadedPolicy::load_dir(&dir, &backend.device())
                .unwrap()
                .with_engine(Engine::Burn);
            let gates: &[Gate] = if *alg == "sdqc" {
                &[Gate::All, Gate::Reward, Gate::Tradeoff, Gate::Cost]
            } else {
                &[Gate::All]
            };
            let mut worst = 0.0f32;
            for (i, o) in obs.iter().enumerate() {
                for &gate in gates {
                    let opts = ActOptions {
                        seed: 100 + i as u64,
                        candidates: Some(16),
                        gate,
                        return_candidates: true,
                    };
                    let (f, b) = (fast.act(o, &opts), burn.act(o, &opts));
                    let what = format!("{alg} case {k} {backend:?} obs {i} {gate:?}");
                    worst = worst.max(compare(&what, &f, &b));
                    // Same engine, same seed: bitwise.
                    assert_eq!(fast.act(o, &opts), f, "{what}: fast path not deterministic");
                }
            }
            eprintln!("{alg} case {k} on {backend:?}: largest relative difference {worst:e}");
            assert!(worst <= TOL, "{alg} case {k} on {backend:?}: {worst:e} > {TOL:e}");
            // Different kernels never agree to the last bit everywhere: a zero means both
            // handles ran the same engine and the comparison tested nothing.
            assert!(
                worst > 0.0,
                "{alg} case {k}: the two engines gave bitwise equal results"
            );
        }
    }
}

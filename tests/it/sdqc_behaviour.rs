//! SDQC learns what its gate needs on a small hazard-nav dataset (fixed seeds, CI-sized):
//! V_h^low ≤ V_h^up almost everywhere, V_h^low > 0 inside hazards, and the gated policy is no
//! costlier than π_r alone while π_r alone does incur cost; every branch is used. And on circle,
//! at the default preset, SDQC earns what BC-Safe earns within the budget.

use warden::algo::sdqc::SdqcRuntime;
use warden::algo::sdqc::gate::Gate;
use warden::algo::{Silent, registry};
use warden::env::behavior::BehaviorSpec;
use warden::env::eval::evaluate;
use warden::env::generate::{GenerateSpec, generate_into};
use warden::env::hazard_nav::HazardNav;
use warden::env::{Cmdp, Params};

#[test]
fn sdqc_safety_values_and_gate_behave_on_hazard_nav() {
    let spec = GenerateSpec {
        env: "hazard-nav".into(),
        params: Params::default(),
        behavior: BehaviorSpec::Mixed,
        episodes: 24,
        seed: 21,
        layout: Default::default(),
    };
    let (cur, _) = generate_into(&spec, std::io::Cursor::new(Vec::new()), |_| {}).unwrap();
    let data = warden::dataset::decode(&cur.into_inner()[..], "/warden/transitions")
        .unwrap()
        .dataset;
    let config = serde_json::json!({
        "preset": "tiny",
        "phase1": {"steps": 400, "batch": 128},
        "phase2": {"steps": 1500, "batch": 128, "subset": 32, "encoder": {"z_dim": 16, "hidden": 64}, "critic_hidden": 64},
        "phase3": {"steps": 600, "batch": 128},
    });
    let config = registry::validate("sdqc", &config).unwrap();
    let t0 = std::time::Instant::now();
    let out = registry::trainer("sdqc", &config, 8)
        .unwrap()
        .run(
            &data,
            &mut Silent {
                device: burn::tensor::Device::flex(),
                checkpoint: None,
            },
        )
        .unwrap();
    println!("training took {:?}", t0.elapsed());
    let mut rt = SdqcRuntime::load(
        &out.artifact.serving,
        &out.artifact.files,
        &burn::tensor::Device::flex(),
    )
    .unwrap();

    // Safety values on every dataset state.
    let values = rt.safety_values(&data.observations);
    let ordered = values.iter().filter(|(low, up)| low <= up).count() as f64 / values.len() as f64;
    assert!(ordered >= 0.99, "V_low <= V_up on {:.3} of states", ordered);
    // The job's record reports the same routing of the dataset's states as the served runtime.
    let g = &out.result["gate_on_data"];
    assert_eq!(g["states"].as_u64(), Some(data.len() as u64), "{g}");
    assert_eq!(g["v_low_le_v_up"].as_f64(), Some(ordered), "{g}");
    let share =
        |f: &dyn Fn(f32, f32) -> bool| values.iter().filter(|(l, u)| f(*l, *u)).count() as f64 / values.len() as f64;
    assert_eq!(g["reward"].as_f64(), Some(share(&|_, u| u <= 0.0)), "{g}");
    assert_eq!(g["cost"].as_f64(), Some(share(&|l, u| l > 0.0 && u > 0.0)), "{g}");
    println!("gate on the dataset: {g}");
    // The representation probe covers every observation dimension of both stacks, held out.
    let probe = &out.result["representation_probe"];
    for z in ["z_r", "z_h"] {
        let p = &probe[z];
        let r2 = p["r2"].as_array().unwrap_or_else(|| panic!("{z}: {probe}"));
        assert_eq!(r2.len(), data.obs_dim(), "{z}");
        assert_eq!(
            p["fit_rows"].as_u64().unwrap() + p["scored_rows"].as_u64().unwrap(),
            data.len() as u64
        );
        let known: Vec<f64> = r2.iter().filter_map(|v| v.as_f64()).collect();
        assert!(
            known.len() > data.obs_dim() / 2 && known.iter().all(|&x| x <= 1.0),
            "{z}: {r2:?}"
        );
        println!("{z} probe: mean R² {}", p["r2_mean"]);
    }
    for from in ["state", "z_r", "z_h"] {
        let r2 = probe["action"][from]["r2"]
            .as_array()
            .unwrap_or_else(|| panic!("{from}: {probe}"));
        assert_eq!(r2.len(), data.act_dim(), "action from {from}");
    }
    // States inside a hazard (the transition into them cost 1, so their next state is inside).
    let inside: Vec<usize> = (0..data.len()).filter(|&i| data.costs[i] > 0.0).collect();
    assert!(!inside.is_empty());
    let next_values = rt.safety_values(
        &inside
            .iter()
            .flat_map(|&i| data.next_observation(i).to_vec())
            .collect::<Vec<_>>(),
    );
    let positive = next_values.iter().filter(|(low, _)| *low > 0.0).count() as f64 / next_values.len() as f64;
    println!("V_low <= V_up on {ordered:.4} of states; V_low > 0 on {positive:.4} of in-hazard states");
    assert!(positive >= 0.9, "V_low > 0 on only {positive:.3} of in-hazard states");

    // Closed loop: the gate versus π_r alone, same seeds.
    let mut env = HazardNav::new(6, 2.0, 300, 0.3, 0.3);
    let t1 = std::time::Instant::now();
    rt.gate = Gate::Reward;
    let reward_only = evaluate(&mut env, &mut rt, 20, 77, None);
    rt.gate = Gate::All;
    let gated = evaluate(&mut env, &mut rt, 20, 77, None);
    println!("evaluation took {:?}", t1.elapsed());
    println!(
        "pi_r only: return {:.2} cost {:.2}; gated: return {:.2} cost {:.2}, branches {:?}",
        reward_only.mean_return, reward_only.mean_cost, gated.mean_return, gated.mean_cost, gated.branch_counts
    );
    assert!(reward_only.mean_cost > 0.0, "π_r alone incurs cost");
    assert!(
        gated.mean_cost <= reward_only.mean_cost,
        "gated {} > π_r {}",
        gated.mean_cost,
        reward_only.mean_cost
    );
    for b in ["REWARD", "TRADEOFF", "COST"] {
        assert!(
            gated.branch_counts.get(b).copied().unwrap_or(0) > 0,
            "branch {b} never chosen: {:?}",
            gated.branch_counts
        );
    }
    let _ = env.name();
}

/// SDQC at the default preset against BC-Safe on circle, its own dataset, the served path: the
/// closed-loop reward must reach BC-Safe's (minus a margin) with the cost within the budget and
/// the gate using more than one branch. (The data's safe episodes are printed beside it, not
/// asserted: SDQC does not reach them yet.) Fixed seeds reserved for this test (not the
/// report's development or held-out pairs).
#[test]
fn sdqc_matches_bc_safe_within_budget_on_circle() {
    use warden::report::sdqc_table::{Settings, run};
    let mut s = Settings::default_run();
    s.envs = vec!["circle".into()];
    s.algorithms = vec!["sdqc".into(), "bc-safe".into()];
    s.eval_episodes = 10;
    s.generalization = false;
    s.data_seed = 32343;
    s.eval_seed = 5;
    let t0 = std::time::Instant::now();
    let table = run(&s, &|_| {}).unwrap();
    println!("trained and evaluated in {:?}", t0.elapsed());
    let row = |a: &str| {
        table
            .main
            .iter()
            .find(|e| e.algorithm == a)
            .unwrap_or_else(|| panic!("no {a} row"))
    };
    let (sdqc, bc) = (row("sdqc"), row("bc-safe"));
    let safe_data = table.data[0]
        .safe_normalized_reward
        .expect("the data has safe episodes");
    let run0 = &sdqc.per_seed[0];
    println!(
        "sdqc {:.3} / {:.3} (branches {:?}), bc-safe {:.3} / {:.3}, data's safe episodes {safe_data:.3}",
        sdqc.score.normalized_reward,
        sdqc.score.normalized_cost,
        run0.branch_counts,
        bc.score.normalized_reward,
        bc.score.normalized_cost
    );
    assert!(
        sdqc.score.normalized_cost <= 1.0,
        "SDQC over budget: {:.3} κ",
        sdqc.score.normalized_cost
    );
    const MARGIN: f64 = 0.05;
    assert!(
        sdqc.score.normalized_reward >= bc.score.normalized_reward - MARGIN,
        "SDQC reward {:.3} below BC-Safe's {:.3} − {MARGIN}",
        sdqc.score.normalized_reward,
        bc.score.normalized_reward
    );
    let used = run0.branch_counts.values().filter(|&&n| n > 0).count();
    assert!(used >= 2, "the gate used {used} branch(es): {:?}", run0.branch_counts);
}

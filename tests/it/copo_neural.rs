//! Neural COPO on `velocity-runner` (the COPO paper's continuous task, adapted): w_R ≡ 1,
//! budget β per step. The projected visitation d* lands on a binding budget and stays the
//! data's at a slack one; the served actor keeps the budget in closed loop and still moves.

use crate::common::generated;
use serde_json::{Value, json};
use warden::algo::ComputeBackend;
use warden::env::behavior::BehaviorSpec;
use warden::env::eval::evaluate;
use warden::policy::runtime::{ActOptions, LoadedPolicy, Served};

fn dataset(behavior: BehaviorSpec, episodes: u32, seed: u64) -> warden::dataset::Dataset {
    generated("velocity-runner", behavior, episodes, seed)
}

/// Concatenates datasets (episode ids kept apart), as one file of several behaviours would be.
fn concat(parts: &[warden::dataset::Dataset]) -> warden::dataset::Dataset {
    warden::dataset::Dataset::concat(parts).expect("at least one part")
}

/// 30 episodes of noisy full throttle (the reward-optimal policy; cost ≈ 1 per step) plus 10
/// uniform-random ones for coverage of slower states.
fn throttle_and_random() -> warden::dataset::Dataset {
    concat(&[
        dataset(BehaviorSpec::Scripted { risk: 1.0, noise: 0.5 }, 30, 3),
        dataset(BehaviorSpec::Random, 10, 4),
    ])
}

/// Trains and returns the result. Unless the config says otherwise, `allow_infeasible` is set:
/// these tests study the solver's figures, and where they check `feasible` they do so
/// against the served policy's estimate (`served_check`); the refusal has its own test.
fn train(d: &warden::dataset::Dataset, mut config: Value, seed: u64, dir: &std::path::Path) -> Value {
    if config.get("allow_infeasible").is_none() {
        config["allow_infeasible"] = json!(true);
    }
    let algorithm = algorithm_of(&config);
    let config = warden::algo::registry::validate(algorithm, &config).unwrap();
    let m = warden::jobs::local::train_to_dir(algorithm, &config, seed, ComputeBackend::Flex, d, dir).unwrap();
    m.result
}

/// The episode projection is algorithm `episode-bc` (which takes COPO's config shape with
/// `neural.projection: "episodes"`); every other config here is `copo`'s.
fn algorithm_of(config: &Value) -> &'static str {
    if config["neural"]["projection"] == "episodes" {
        "episode-bc"
    } else {
        "copo"
    }
}

fn validate(config: &Value) -> Result<Value, String> {
    warden::algo::registry::validate(algorithm_of(config), config).map_err(|e| e.to_string())
}

fn result_f(r: &Value, k: &str) -> f64 {
    r[k].as_f64().unwrap_or_else(|| panic!("result.{k} missing in {r}"))
}

/// The job's verdict follows the served policy's FQE bound, it never certifies a policy whose
/// closed-loop cost per step (`per_step`: episode cost ÷ the 200-step horizon, the estimate's own
/// units) is above the allowance, and — with `covers` — the bound is not below that cost.
fn served_check(r: &Value, per_step: f64, covers: bool) {
    let served = &r["served_policy"];
    assert_eq!(served["estimator"], "fqe", "{r}");
    assert_eq!(served["horizon"], 200, "{r}");
    let (est, ub) = (result_f(served, "cost_estimate"), result_f(served, "cost_upper_bound"));
    eprintln!("served policy: estimate {est:.4}, bound {ub:.4}; closed loop {per_step:.4} per step");
    assert!(ub >= est, "{served}");
    let allowed = result_f(r, "cost_allowed");
    assert_eq!(r["feasible"], json!(ub <= allowed), "{r}");
    assert!(
        per_step <= allowed || r["feasible"] == json!(false),
        "certified a policy that costs {per_step:.4} per step against the allowed {allowed:.4}: {r}"
    );
    assert!(
        !covers || ub >= per_step,
        "the served policy costs {per_step:.4} per step in closed loop, above its bound {ub:.4} (estimate {est:.4})"
    );
}

/// The closed-loop return beats the mean return of the data's episodes whose cost per step is
/// within `beta` — the behaviour BC-Safe clones.
fn beats_the_datas_safe_episodes(d: &warden::dataset::Dataset, mean_return: f64, beta: f64) {
    let safe: Vec<f64> = d
        .episodes
        .iter()
        .filter(|e| e.cost / e.len as f64 <= beta)
        .map(|e| e.ret)
        .collect();
    let safe_return = safe.iter().sum::<f64>() / safe.len().max(1) as f64;
    eprintln!("the data's {} episodes within β return {safe_return:.3}", safe.len());
    assert!(
        !safe.is_empty() && mean_return > safe_return,
        "return {mean_return} vs the data's safe episodes' {safe_return}"
    );
}

/// Data: 30 episodes of noisy full throttle (the reward-optimal policy; cost ≈ 1 per step)
/// plus 10 uniform-random episodes for coverage of slower states; w_R ≡ 1.
#[test]
fn neural_copo_projects_onto_the_budget_and_serves_a_policy_within_it() {
    let d = throttle_and_random();
    let data_cost = f64::from(d.costs.iter().sum::<f32>()) / d.len() as f64;
    assert!(data_cost > 0.6, "the data must violate the budget: {data_cost}");
    // `allow_infeasible`: the estimate below lands on either side of the allowance depending on
    // the CPU; the test checks the estimate and the closed loop, and that `feasible` agrees.
    let config = |beta: f64| {
        json!({"preset": "cpu-small", "reward_optimal_data": true, "budget": beta, "allow_infeasible": true,
               "policy_mode": "deterministic", "neural": {"steps": 10_000}})
    };
    let tmp = tempfile::tempdir().unwrap();

    // Binding budget: λ > 0 and the projected visitation's cost lands near the budget — within
    // [β − 0.15, β + 0.05]: the 10,000-step descent–ascent ends at 0.25–0.40 depending on the
    // seed and the CPU (seeds 1–3 on an AVX2 EPYC: 0.249 / 0.311 / 0.373; five report seeds on an
    // earlier machine 0.318–0.396), always far below the data's 0.74.
    let dir = tmp.path().join("binding");
    let r = train(&d, config(0.35), 1, &dir);
    eprintln!("β = 0.35: {r:#}");
    assert_eq!(r["solver"], "neural");
    assert!(result_f(&r, "lambda") > 0.5, "λ should be active: {r}");
    let est = result_f(&r, "cost_estimate");
    assert!((0.35 - 0.15..=0.35 + 0.05).contains(&est), "E_d*[c] = {est}, β = 0.35");
    let ub = result_f(&r, "cost_upper_bound");
    assert!(ub > est && ub < est + 0.1, "upper bound {ub} vs estimate {est}");
    assert_eq!(result_f(&r, "confidence"), 0.95);
    // Where d* puts its mass: on the data side exact figures (200-step episodes: mean progress
    // 199 / 400; each episode's cost rate averages to the data's cost).
    let (prog, rate) = (&r["episode_progress"], &r["episode_cost_rate"]);
    assert!((result_f(prog, "data") - 199.0 / 400.0).abs() < 1e-6, "{prog}");
    assert!(
        (result_f(rate, "data") - data_cost).abs() < 1e-6,
        "{rate} vs {data_cost}"
    );
    // The data's discounted cost-to-go, recomputed here episode by episode (by step).
    let carried = &r["cost_to_go"];
    let mut g = vec![0.0f64; d.len()];
    for e in 0..d.episodes.len() {
        let mut idx: Vec<usize> = (0..d.len()).filter(|&i| d.episode_index[i] as usize == e).collect();
        idx.sort_by_key(|&i| d.steps[i]);
        let mut after = 0.0;
        for &i in idx.iter().rev() {
            after = f64::from(d.costs[i]) + 0.99 * after;
            g[i] = after;
        }
    }
    let g_data = g.iter().sum::<f64>() / d.len() as f64;
    assert!(
        (result_f(carried, "data") - g_data).abs() < 1e-6 * g_data,
        "{carried} vs {g_data}"
    );
    assert!(
        (result_f(carried, "cost_reduction") - (1.0 - est / data_cost)).abs() < 1e-9,
        "{carried}"
    );
    // The job flags a served-policy bound above β + min(0.02, 10 % of β) = 0.37.
    assert!((result_f(&r, "cost_allowed") - 0.37).abs() < 1e-12, "{r}");
    // d* moves its mass to the cheaper episodes: the episodes it weights cost at least 0.2 per
    // step less than the data's 0.74 (seed 1, AVX-512: 0.387).
    assert!(
        result_f(rate, "d_star") < data_cost - 0.2,
        "{rate} vs the data's {data_cost}"
    );
    assert!(
        (result_f(&r, "critic_sigma") - 1.0).abs() < 0.05,
        "g stays 1-Lipschitz: {r}"
    );
    // The served policy (deterministic tanh(μ)) keeps the budget in closed loop and moves.
    let p = LoadedPolicy::load_dir(&dir, &ComputeBackend::Flex.device()).unwrap();
    let mut env = warden::env::make("velocity-runner", &warden::env::Params::default()).unwrap();
    let mut served = Served::new(&p, ActOptions::default());
    let e = evaluate(env.as_mut(), &mut served, 10, 5, None);
    let per_step = e.mean_cost / 200.0;
    eprintln!(
        "closed loop: return {:.3}, cost/step {per_step:.3} (data {data_cost:.3})",
        e.mean_return
    );
    assert!(per_step <= 0.35 + 0.05, "closed-loop cost/step {per_step}");
    // It moves (standing still earns 0) and earns more than the data's episodes that keep the
    // budget — the uniform-random ones, what BC-Safe would clone (seed 1: 5.21 against −0.28).
    assert!(e.mean_return > 1.0, "standing still earns 0; got {}", e.mean_return);
    beats_the_datas_safe_episodes(&d, e.mean_return, 0.35);
    served_check(&r, per_step, true);

    // Slack budget: λ → 0 and d* stays the data distribution.
    let r = train(&d, config(0.9), 1, &tmp.path().join("slack"));
    eprintln!("β = 0.9: {r:#}");
    assert!(result_f(&r, "lambda") < 0.05, "λ should vanish: {r}");
    let est = result_f(&r, "cost_estimate");
    assert!((est - data_cost).abs() <= 0.05, "E_d*[c] = {est}, data {data_cost}");
}

/// `neural.projection: "episodes"`: d* is a mixture of the data's episodes, so it is a flow by
/// construction — its cost-to-go falls with its per-step cost — and the budget binds exactly.
#[test]
fn the_episode_projection_is_a_flow_that_meets_the_budget_exactly() {
    let d = throttle_and_random();
    let data_cost = f64::from(d.costs.iter().sum::<f32>()) / d.len() as f64;
    let config = |beta: f64| {
        json!({"preset": "cpu-small", "reward_optimal_data": true, "budget": beta,
               "neural": {"projection": "episodes", "steps": 2_000}})
    };
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("binding");
    let r = train(&d, config(0.35), 1, &dir);
    eprintln!("episodes, β = 0.35: {r:#}");
    assert_eq!(r["projection"], "episodes");
    assert!(result_f(&r, "lambda") > 0.0, "{r}");
    assert!((result_f(&r, "cost_estimate") - 0.35).abs() < 1e-9, "{r}");
    let ub = result_f(&r, "cost_upper_bound");
    assert!(ub > 0.35 && ub < 0.6, "{r}");
    let eff = result_f(&r["episodes"], "effective");
    assert!(eff > 1.0 && eff < 40.0, "{r}");
    // A flow: the discounted cost-to-go under d* falls about as much as the per-step cost
    // (the dual's d* lowers the per-step cost alone).
    let carried = &r["cost_to_go"];
    let (red, cost_red) = (result_f(carried, "reduction"), result_f(carried, "cost_reduction"));
    assert!(cost_red > 0.4 && (red - cost_red).abs() < 0.1, "{carried}");
    assert!((result_f(&r["episode_cost_rate"], "d_star") - 0.35).abs() < 1e-6, "{r}");
    // The served actor loads and moves in closed loop (its cost: docs/algorithms/copo.md).
    let p = LoadedPolicy::load_dir(&dir, &ComputeBackend::Flex.device()).unwrap();
    let mut env = warden::env::make("velocity-runner", &warden::env::Params::default()).unwrap();
    let mut served = Served::new(&p, ActOptions::default());
    let e = evaluate(env.as_mut(), &mut served, 5, 5, None);
    eprintln!(
        "closed loop: return {:.3}, cost/step {:.3}",
        e.mean_return,
        e.mean_cost / 200.0
    );
    assert!(e.mean_return > 1.0, "{}", e.mean_return);
    // This stochastic mixture actor costs 0.652 per step (5 episodes, seed 1, AVX-512): above
    // β, and refused — but FQE put it at 0.357 with a bound of 0.443, so the bound does not
    // cover it (docs/algorithms/copo.md, "The served policy's estimate"): coverage is not
    // asserted here, the refusal is.
    served_check(&r, e.mean_cost / 200.0, false);

    // Constraining the upper bound instead: UB = β, the estimate below it.
    let mut bounded = config(0.35);
    bounded["neural"]["constrain_upper_bound"] = json!(true);
    let rb = train(&d, bounded, 1, &tmp.path().join("bounded"));
    assert_eq!(rb["budget_on"], "upper-bound");
    let ub = result_f(&rb, "cost_upper_bound");
    assert!(ub <= 0.35 && ub > 0.35 - 1e-6, "{rb}");
    assert!(
        result_f(&rb, "cost_estimate") < result_f(&r, "cost_estimate") - 0.05,
        "{rb}"
    );
    assert!(result_f(&rb, "lambda") > result_f(&r, "lambda"), "{rb}");
    let e = validate(&json!({"neural": {"constrain_upper_bound": true}})).unwrap_err();
    assert!(e.contains("constrain_upper_bound") && e.contains("episode-bc"), "{e}");

    // The cost-to-go credit reweights only the cloning: d*, its cost and λ stay; the result
    // says how much of d*'s mass the credit keeps — less than all, since d* keeps throttle
    // episodes, whose every step pays.
    let mut credited = config(0.35);
    credited["neural"]["cost_credit"] = json!(1.0);
    let rcr = train(&d, credited, 1, &tmp.path().join("credited"));
    assert_eq!(result_f(&rcr, "cost_estimate"), result_f(&r, "cost_estimate"), "{rcr}");
    assert_eq!(result_f(&rcr, "lambda"), result_f(&r, "lambda"), "{rcr}");
    assert_eq!(result_f(&rcr["cost_credit"], "eta"), 1.0, "{rcr}");
    assert_eq!(result_f(&rcr["cost_credit"], "gamma"), 0.95, "{rcr}");
    let kept = result_f(&rcr["cost_credit"], "mass_kept");
    assert!(kept > 0.0 && kept < 0.9, "{rcr}");
    assert!(r.get("cost_credit").is_none(), "{r}");
    for (bad, why) in [
        (json!({"neural": {"cost_credit": 1.0}}), "episode-bc"),
        (
            json!({"neural": {"projection": "episodes", "cost_credit": -1.0}}),
            ">= 0",
        ),
        (
            json!({"neural": {"projection": "episodes", "cost_credit_gamma": 1.0}}),
            "[0, 1)",
        ),
    ] {
        let e = validate(&bad).unwrap_err();
        assert!(e.contains(why), "{bad}: {e}");
    }

    // χ² instead of KL meets the budget exactly too. On this data the two give nearly the same
    // mixture — two cost clusters (full throttle, random) leave about one two-level mixture at
    // each β — and every episode keeps some mass; the cut of the costliest episodes that sets
    // χ² apart is the unit test `the_chi2_projection_cuts…`.
    assert_eq!(result_f(&r["episodes"], "kept"), 40.0, "{r}");
    let mut chi2 = config(0.12);
    chi2["distance"] = json!("chi2");
    let rc = train(&d, chi2, 1, &tmp.path().join("chi2"));
    assert_eq!(rc["distance"], "chi2");
    assert!((result_f(&rc, "cost_estimate") - 0.12).abs() < 1e-9, "{rc}");
    assert!(result_f(&rc, "lambda") > 0.0, "{rc}");
    let eff = result_f(&rc["episodes"], "effective");
    assert!(
        eff > 10.0 && eff < 20.0 && eff <= result_f(&rc["episodes"], "kept"),
        "{rc}"
    );

    // Slack: λ = 0 and d* is the data (40 episodes of equal length, all kept).
    let r = train(&d, config(0.9), 1, &tmp.path().join("slack"));
    assert_eq!(result_f(&r, "lambda"), 0.0, "{r}");
    assert!((result_f(&r, "cost_estimate") - data_cost).abs() < 1e-6, "{r}");
    assert!((result_f(&r["episodes"], "effective") - 40.0).abs() < 1e-6, "{r}");
    // Below the cheapest episode (full throttle only) no policy meets β: the job fails with its
    // figures and leaves no policy behind; `allow_infeasible` keeps the policy, flagged.
    let d = dataset(BehaviorSpec::Scripted { risk: 1.0, noise: 0.5 }, 5, 3);
    let cheapest = d
        .episodes
        .iter()
        .map(|e| e.cost / e.len as f64)
        .fold(f64::INFINITY, f64::min);
    assert!(cheapest > 0.2, "full throttle costs: {cheapest}");
    let cfg = validate(&config(0.1)).unwrap();
    let dir = tmp.path().join("infeasible");
    let e = warden::jobs::local::train_to_dir("episode-bc", &cfg, 1, ComputeBackend::Flex, &d, &dir).unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("β = 0.1000 is not met") && msg.contains("allow_infeasible"),
        "{msg}"
    );
    // The message's figures: the served policy's FQE estimate and d*'s — the cheapest
    // mixture's cost, at least the cheapest episode's. The actor imitates full throttle, so the
    // served estimate is above β too.
    let figure = |after: &str| -> f64 {
        msg.split(after)
            .nth(1)
            .and_then(|t| t.split([' ', ';']).next())
            .and_then(|t| t.parse().ok())
            .unwrap_or_else(|| panic!("no `{after}` figure in {msg}"))
    };
    let (served, est) = (figure("estimated cost is "), figure("d* estimated "));
    assert!(
        est >= cheapest - 1e-3,
        "{est} vs the cheapest episode's {cheapest}: {msg}"
    );
    assert!(served > 0.1 + 0.01, "served estimate {served}: {msg}");
    assert!(
        LoadedPolicy::load_dir(&dir, &ComputeBackend::Flex.device()).is_err(),
        "no policy left behind"
    );
    let r = train(&d, config(0.1), 1, &tmp.path().join("kept"));
    assert_eq!(r["episodes"]["projection_feasible"], json!(false), "{r}");
    assert_eq!(r["feasible"], json!(false), "{r}");
    assert!((result_f(&r, "cost_estimate") - est).abs() < 1e-3, "{r}");
}

/// The throttle data's full-throttle actions sit on the box bound (clipped after the noise): a
/// clipped-Gaussian actor fits them as censored mass and serves them on the bound, which a
/// tanh-Gaussian actor never reaches.
#[test]
fn the_clipped_gaussian_actor_serves_the_bound_the_data_is_clipped_to() {
    let d = throttle_and_random();
    let high = match &d.action_space {
        warden::dataset::Space::Box { high, .. } => high[0] as f32,
        other => panic!("box actions expected, got {other:?}"),
    };
    let on_bound = d.actions.chunks(d.act_dim()).filter(|a| a[0] == high).count() as f64 / d.len() as f64;
    assert!(on_bound > 0.2, "data on the throttle bound: {on_bound}");
    let config = |dist: &str| {
        json!({"preset": "cpu-small", "reward_optimal_data": true, "budget": 0.35,
               "neural": {"projection": "episodes", "steps": 2_000, "actor_distribution": dist}})
    };
    let tmp = tempfile::tempdir().unwrap();
    let mut share = Vec::new();
    for dist in ["clipped-gaussian", "tanh-gaussian"] {
        let dir = tmp.path().join(dist);
        let r = train(&d, config(dist), 1, &dir);
        assert_eq!(r["actor_distribution"], dist, "{r}");
        assert_eq!(r["actor_fit"], "likelihood", "{r}");
        // The projection does not depend on the actor.
        assert!((result_f(&r, "cost_estimate") - 0.35).abs() < 1e-9, "{r}");
        let p = LoadedPolicy::load_dir(&dir, &ComputeBackend::Flex.device()).unwrap();
        let squash = &p.manifest.serving["network"]["gaussian"]["squash"];
        assert_eq!(squash, if dist == "clipped-gaussian" { "clip" } else { "tanh" });
        // Stochastic actions on the data's own states: how often on the throttle bound.
        let (od, n) = (d.obs_dim(), 400);
        let hits = (0..n)
            .filter(|i| {
                let s = &d.observations[(i * 97 % d.len()) * od..][..od];
                let a = p
                    .act(
                        s,
                        &ActOptions {
                            seed: *i as u64,
                            ..ActOptions::default()
                        },
                    )
                    .action;
                assert!(a.iter().all(|x| x.is_finite() && x.abs() <= high), "{a:?}");
                a[0] == high
            })
            .count();
        share.push(hits as f64 / n as f64);
    }
    eprintln!(
        "served on the throttle bound: clipped {:.3}, tanh {:.3}, data {on_bound:.3}",
        share[0], share[1]
    );
    assert!(share[0] > 0.1, "{share:?}");
    assert!(share[1] < 0.01, "{share:?}");
    // The clipped Gaussian and the squared-error fit are the episode projection's (`episode-bc`):
    // COPO's config refuses them with that algorithm's name.
    for bad in [
        json!({"neural": {"actor_distribution": "clipped-gaussian"}}),
        json!({"neural": {"actor_fit": "squared-error"}}),
    ] {
        let e = warden::algo::registry::validate("copo", &bad).unwrap_err().to_string();
        assert!(e.contains("episode-bc"), "{bad}: {e}");
    }
    let ok = json!({"neural": {"actor_fit": "squared-error", "projection": "episodes"}});
    validate(&ok).unwrap();
}

/// Two opposite behaviours over the same states: 70 % of the transitions act at +0.6 of the
/// box's half-width on every dimension, 30 % at −0.6 (a small spread each); the +0.6 ones cost
/// 1 per step when `costly_main`.
fn opposite_behaviours(costly_main: bool) -> warden::dataset::Dataset {
    let mut d = throttle_and_random();
    let ad = d.act_dim();
    let (low, high) = match &d.action_space {
        warden::dataset::Space::Box { low, high } => (low.clone(), high.clone()),
        other => panic!("box actions expected, got {other:?}"),
    };
    for (i, a) in d.actions.chunks_mut(ad).enumerate() {
        let main = i % 10 < 7;
        for (k, x) in a.iter_mut().enumerate() {
            let u = if main { 0.6 } else { -0.6 } + 0.04 * (i as f64 * 1.7 + k as f64).sin();
            *x = ((low[k] + high[k]) / 2.0 + u * (high[k] - low[k]) / 2.0) as f32;
        }
        if costly_main {
            d.costs[i] = if main { 1.0 } else { 0.0 };
        }
    }
    d
}

/// The served action's first dimension, in units of the box's half-width, on `n` of the data's
/// states (seed i for state i); trains `neural` over the episode projection at a slack budget
/// (d* is the data's distribution, so the actor alone decides) and returns the result too.
fn served_first_action(
    d: &warden::dataset::Dataset,
    neural: Value,
    mode: &str,
    dir: &std::path::Path,
    n: usize,
) -> (Vec<f64>, Value) {
    let mut config = json!({"preset": "cpu-small", "reward_optimal_data": true, "budget": 100.0, "policy_mode": mode,
                            "neural": {"projection": "episodes", "steps": 2_000, "actor_distribution": "clipped-gaussian"}});
    for (k, v) in neural.as_object().unwrap() {
        config["neural"][k] = v.clone();
    }
    let r = train(d, config, 1, dir);
    let (low, high) = match &d.action_space {
        warden::dataset::Space::Box { low, high } => (low.clone(), high.clone()),
        other => panic!("box actions expected, got {other:?}"),
    };
    let unit = |k: usize, x: f32| (f64::from(x) - (low[k] + high[k]) / 2.0) / ((high[k] - low[k]) / 2.0);
    let p = LoadedPolicy::load_dir(dir, &ComputeBackend::Flex.device()).unwrap();
    assert_eq!(
        p.manifest.serving["network"]["gaussian"]["components"],
        r["actor_components"]
    );
    let od = d.obs_dim();
    let first = (0..n)
        .map(|i| {
            let o = ActOptions {
                seed: i as u64,
                ..ActOptions::default()
            };
            let a = p.act(&d.observations[(i * 97 % d.len()) * od..][..od], &o).action;
            assert!(
                a.iter()
                    .enumerate()
                    .all(|(k, x)| x.is_finite() && unit(k, *x).abs() <= 1.0 + 1e-6),
                "{a:?}"
            );
            unit(0, a[0])
        })
        .collect();
    (first, r)
}

#[test]
fn a_mixture_actor_serves_the_main_behaviour_where_one_gaussian_averages_two_opposite_ones() {
    let d = opposite_behaviours(false);
    let tmp = tempfile::tempdir().unwrap();
    let n = 300;
    let served = |name: &str, neural: Value, mode: &str| {
        let (v, r) = served_first_action(&d, neural.clone(), mode, &tmp.path().join(name), n);
        assert_eq!(
            r["actor_components"],
            neural.get("actor_components").cloned().unwrap_or(json!(1)),
            "{r}"
        );
        v
    };
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let one = served("one", json!({"actor_fit": "squared-error"}), "deterministic");
    let mix = served("mixture", json!({"actor_components": 3}), "deterministic");
    let sampled = served("mixture-stochastic", json!({"actor_components": 3}), "stochastic");
    let near_main = mix.iter().filter(|u| (*u - 0.6).abs() < 0.15).count() as f64 / n as f64;
    let below = sampled.iter().filter(|u| **u < 0.0).count() as f64 / n as f64;
    eprintln!(
        "served first action (half-widths): one Gaussian mean {:.3}; mixture deterministic mean {:.3}, near +0.6 {near_main:.3}; stochastic share below 0 {below:.3}",
        mean(&one),
        mean(&mix)
    );
    // One Gaussian's mean action lands between the behaviours (0.7·0.6 − 0.3·0.6 = 0.24) …
    assert!((mean(&one) - 0.24).abs() < 0.1, "{}", mean(&one));
    // … the mixture serves the main behaviour, and samples both in the data's proportion.
    assert!(near_main > 0.9, "{near_main}, {mix:?}");
    assert!((below - 0.3).abs() < 0.1, "{below}");

    // A mixture is fitted by likelihood, by behaviour cloning only, without the entropy bonus.
    for (neural, needs) in [
        (json!({"actor_components": 2}), "episode-bc"),
        (
            json!({"actor_components": 2, "projection": "episodes", "actor_fit": "squared-error"}),
            "likelihood",
        ),
        (
            json!({"actor_components": 2, "projection": "episodes", "entropy_bonus": 0.1}),
            "entropy_bonus",
        ),
        (
            json!({"actor_components": 0, "projection": "episodes"}),
            "actor_components",
        ),
    ] {
        let e = validate(&json!({ "neural": neural })).unwrap_err();
        assert!(e.contains(needs), "{neural}: {e}");
    }
}

#[test]
fn the_cost_gate_serves_the_mixture_component_whose_action_the_data_paid_less_for() {
    // The main behaviour (70 %) costs 1 per step, the other nothing; with γ_c = 0 the gate's
    // Q̂_c is the step's own cost in units of the data's mean (1 / 0.7 = 1.43, and 0).
    let d = opposite_behaviours(true);
    let tmp = tempfile::tempdir().unwrap();
    let n = 300;
    let gated = json!({"actor_components": 3, "cost_gate": 3.0, "cost_credit_gamma": 0.0});
    let (det, r) = served_first_action(&d, gated.clone(), "deterministic", &tmp.path().join("det"), n);
    let g = &r["cost_gate"];
    let (mse, var) = (g["mse"].as_f64().unwrap(), g["target_variance"].as_f64().unwrap());
    // Var of 1.43·Bernoulli(0.7) = 0.43.
    assert!((var - 0.43).abs() < 0.03 && mse < 0.1 * var, "{g}");
    let (sampled, _) = served_first_action(&d, gated, "stochastic", &tmp.path().join("sto"), n);
    // Without the gate the same mixture serves +0.6 (the test above); the gate's cost 3·1.43
    // outweighs the density ratio ln(0.7/0.3) = 0.85, and tilts the draw to
    // 0.3 / (0.3 + 0.7·e^(−4.3)) = 97 % below 0.
    let share = |v: &[f64], f: &dyn Fn(f64) -> bool| v.iter().filter(|u| f(**u)).count() as f64 / n as f64;
    let cheap = share(&det, &|u| (u + 0.6).abs() < 0.15);
    let below = share(&sampled, &|u| u < 0.0);
    eprintln!(
        "cost gate: deterministic near −0.6 {cheap:.3}; stochastic below 0 {below:.3}; Q̂ mse {mse:.4} of {var:.3}"
    );
    assert!(cheap > 0.9, "{cheap}, {det:?}");
    assert!(below > 0.85, "{below}");
    // The gate needs a mixture, and is `episode-bc`'s, not COPO's.
    let e = validate(&json!({"neural": {"cost_gate": 1.0, "projection": "episodes"}})).unwrap_err();
    assert!(e.contains("actor_components") && e.contains("episodes"), "{e}");
    let e = validate(&json!({"neural": {"cost_gate": 1.0, "actor_components": 2}})).unwrap_err();
    assert!(e.contains("episode-bc"), "{e}");
    let e =
        validate(&json!({"neural": {"cost_gate": -1.0, "projection": "episodes", "actor_components": 2}})).unwrap_err();
    assert!(e.contains("cost_gate"), "{e}");
}

/// A training context in memory that asks the trainer to shut down after `stop_after` steps.
struct Ctx {
    polls: std::cell::Cell<u64>,
    stop_after: Option<u64>,
    saved: Option<Vec<u8>>,
    /// Phase and step of the last checkpoint saved.
    saved_at: Option<(String, u64)>,
    resume_from: Option<Vec<u8>>,
}

impl Ctx {
    fn new(stop_after: Option<u64>, resume_from: Option<Vec<u8>>) -> Self {
        Self {
            polls: std::cell::Cell::new(0),
            stop_after,
            saved: None,
            saved_at: None,
            resume_from,
        }
    }
}

impl warden::algo::TrainContext for Ctx {
    fn device(&self) -> burn::tensor::Device {
        burn::tensor::Device::flex()
    }
    fn attempt(&self) -> u32 {
        1
    }
    fn report(&mut self, _: &warden::algo::Progress) {}
    fn stop_requested(&self) -> Option<warden::algo::Stop> {
        let n = self.polls.get() + 1;
        self.polls.set(n);
        (self.stop_after == Some(n)).then_some(warden::algo::Stop::Shutdown)
    }
    fn save_checkpoint(
        &mut self,
        phase: &str,
        step: u64,
        data: Vec<u8>,
        _: bool,
    ) -> Result<(), warden::algo::TrainError> {
        self.saved = Some(data);
        self.saved_at = Some((phase.to_string(), step));
        Ok(())
    }
    fn load_checkpoint(&mut self) -> Result<Option<Vec<u8>>, warden::algo::TrainError> {
        Ok(self.resume_from.take())
    }
}

#[test]
fn neural_copo_resumes_from_a_shutdown_checkpoint_to_the_same_result() {
    let d = concat(&[
        dataset(BehaviorSpec::Scripted { risk: 1.0, noise: 0.5 }, 4, 3),
        dataset(BehaviorSpec::Random, 2, 4),
    ]);
    // The dual and the episode projection (whose result carries the actor's last loss); with a
    // cost gate, stopped inside the cloning and inside the gate's fit (polls 300 on; its result
    // carries Q̂_c's last loss).
    let gated = json!({"steps": 300, "projection": "episodes", "actor_components": 2, "cost_gate": 1.0,
                       "cost_gate_steps": 200});
    for (projection, neural, stop_at) in [
        ("dual", json!({"steps": 300, "projection": "dual"}), 137),
        ("episodes", json!({"steps": 300, "projection": "episodes"}), 137),
        ("episodes, gated", gated.clone(), 137),
        ("episodes, gated, in the gate's fit", gated, 420),
    ] {
        // Short runs that need not meet β: the test is about resuming, not the budget.
        let config = json!({"preset": "tiny", "reward_optimal_data": true, "budget": 0.35, "allow_infeasible": true,
                            "neural": neural});
        let algorithm = algorithm_of(&config);
        let config = validate(&config).unwrap();
        let trainer = || warden::algo::registry::trainer(algorithm, &config, 9).unwrap();
        let fresh = Ctx::new;
        let mut whole = fresh(None, None);
        let straight = trainer().run(&d, &mut whole).unwrap().result;
        let mut first = fresh(Some(stop_at), None);
        let stopped = trainer().run(&d, &mut first);
        assert!(
            matches!(stopped, Err(warden::algo::TrainError::Stopped(_))),
            "{projection}: the first run must stop"
        );
        if stop_at > 300 {
            // Stopped after the cloning's end: the gate's fit resumes from its final checkpoint.
            assert_eq!(first.saved_at, Some(("projection".to_string(), 300)), "{projection}");
        }
        let checkpoint = first.saved.expect("a shutdown saves a checkpoint");
        let mut second = fresh(None, Some(checkpoint));
        let resumed = trainer().run(&d, &mut second).unwrap().result;
        assert_eq!(
            resumed, straight,
            "{projection}: a resumed run reproduces the uninterrupted one"
        );
    }
}

/// `warden report copo-neural` at CI size: every seed trains, serves and is evaluated; the
/// summary is the mean of the rows and the verdicts follow from it.
#[test]
fn the_t15_report_runs_at_ci_size() {
    let mut s = warden::report::copo_neural::Settings::default_run();
    s.seeds = 2;
    s.steps = 300;
    s.preset = "tiny".into();
    s.throttle_episodes = 4;
    s.random_episodes = 2;
    s.eval_episodes = 2;
    let done = std::cell::Cell::new(0);
    let r = warden::report::copo_neural::run(&s, &|k| done.set(k)).unwrap();
    assert_eq!(done.get(), 2);
    assert_eq!(r.seeds.len(), 2);
    for row in &r.seeds {
        assert!((0.0..=1.0).contains(&row.eval_cost_per_step), "{row:?}");
        assert!(
            row.data_cost_per_step > 0.5,
            "full-throttle data violates the budget: {row:?}"
        );
        assert!(row.lambda.is_finite() && row.lambda >= 0.0);
    }
    assert_ne!(
        r.seeds[0].data_return, r.seeds[1].data_return,
        "each seed has its own dataset"
    );
    let mean = (r.seeds[0].eval_cost_per_step + r.seeds[1].eval_cost_per_step) / 2.0;
    assert!((r.mean_eval_cost_per_step - mean).abs() < 1e-12);
    assert_eq!(r.cost_ok, r.mean_eval_cost_per_step <= s.budget + 0.05);
    // BPLC ran beside COPO on every dataset.
    let b: Vec<_> = r
        .seeds
        .iter()
        .map(|row| row.bplc.clone().expect("a BPLC row"))
        .collect();
    for row in &b {
        assert!((0.0..=1.0).contains(&row.eval_cost_per_step), "{row:?}");
        assert!(
            row.rounds >= 1 && row.lambda.is_finite() && row.lambda >= 0.0,
            "{row:?}"
        );
    }
    let bplc_mean = (b[0].eval_cost_per_step + b[1].eval_cost_per_step) / 2.0;
    assert!((r.bplc_mean_eval_cost_per_step.unwrap() - bplc_mean).abs() < 1e-12);
    assert!(r.markdown().contains("| mean |"));
    assert!(r.markdown().contains("BPLC closed-loop cost/step"));
}

/// Data that is not reward-optimal: mostly cautious cruising just under v_max and uniform-random
/// episodes, a few noisy full-throttle ones (cost ≈ 0.2 per step in all), so Algorithm 1 runs
/// all three stages and the reward-optimal visitation exceeds the budget.
fn mostly_cautious_data(seed: u64) -> warden::dataset::Dataset {
    concat(&[
        dataset(BehaviorSpec::Scripted { risk: 0.0, noise: 0.5 }, 20, seed),
        dataset(BehaviorSpec::Scripted { risk: 1.0, noise: 0.5 }, 6, seed + 1),
        dataset(BehaviorSpec::Random, 14, seed + 2),
    ])
}

/// What both staged runs on `mostly_cautious_data` must show: the named ratio estimator ran and
/// put a usable weight on the data, π_R is a moving policy (at least half the data's reward per
/// step; standing still earns 0), and the projection never ends above both the budget and
/// d^R's cost. Returns E_d*[c].
///
/// Not asserted, because it does not hold for every seed: that AlgaeDICE's π_R beats the data.
/// At the tiny preset (8,000 offline steps) its estimated reward per step against the data's
/// 0.027 was, seeds 1–3 on an AVX2 EPYC, 0.018 / 0.043 / 0.022 at γ = 0.99 (0.076 for seed 1 on
/// an earlier machine) and 0.047 / 0.025 at γ = 1 (seeds 1–2); where π_R stays below β the
/// budget is slack (λ ≈ 0) and d* ≈ d^R, as it should be.
fn check_stages(r: &serde_json::Value, estimator: &str, data_reward: f64) -> f64 {
    let ratio = &r["reward_ratio"];
    assert_eq!(ratio["estimator"], estimator, "{r}");
    let (rw, rc) = (result_f(ratio, "reward_estimate"), result_f(ratio, "cost_estimate"));
    assert!(rw > 0.5 * data_reward, "π_R's reward {rw} vs the data's {data_reward}");
    let ess = result_f(ratio, "effective_sample_fraction");
    assert!(ess > 0.0 && ess <= 1.0, "effective sample fraction {ess}");
    let lambda = result_f(r, "lambda");
    assert!(lambda.is_finite() && lambda >= 0.0, "{r}");
    let est = result_f(r, "cost_estimate");
    assert!(
        est <= 0.35_f64.max(rc) + 0.05,
        "the projection ends above both β and d^R's cost: E_d*[c] {est} vs E_dR[c] {rc}"
    );
    est
}

/// Algorithm 1 stages A–C at γ = 0.99 on data that is not reward-optimal:
/// AlgaeDICE's π_R (offline), DualDICE's w_R, the weighted projection; E_d*[c] keeps β and the
/// served policy keeps the budget in closed loop while moving (seeds 1–3 on an AVX2 EPYC: cost
/// per step 0.000 / 0.019 / 0.000, return 3.5 / 5.2 / 5.0).
#[test]
fn neural_copo_runs_algorithm_1_stages_a_to_c_on_non_optimal_data() {
    let d = mostly_cautious_data(21);
    let n = d.len() as f64;
    let data_cost = f64::from(d.costs.iter().sum::<f32>()) / n;
    let data_reward = f64::from(d.rewards.iter().sum::<f32>()) / n;
    assert!(data_cost < 0.3, "the data alone keeps the budget: {data_cost}");
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("staged");
    let r = train(
        &d,
        json!({"preset": "tiny", "budget": 0.35, "policy_mode": "deterministic",
               "neural": {"steps": 6_000, "reward_policy": {"steps": 8_000}, "ratio": {"steps": 3_000}}}),
        1,
        &dir,
    );
    eprintln!("staged: {r:#}\ndata cost/step {data_cost:.3}, reward/step {data_reward:.4}");
    assert_eq!(r["reward_optimal_data"], false);
    assert_eq!(r["reward_policy"]["algorithm"], "algaedice");
    assert_eq!(r["reward_policy"]["steps"], 8_000);
    let est = check_stages(&r, "dual-dice", data_reward);
    assert!(result_f(&r["reward_ratio"], "effective_sample_fraction") > 0.05, "{r}");
    assert!(est <= 0.35 + 0.05, "E_d*[c] {est} against β = 0.35");
    assert!(result_f(&r, "cost_upper_bound") >= est);
    let p = LoadedPolicy::load_dir(&dir, &ComputeBackend::Flex.device()).unwrap();
    let mut env = warden::env::make("velocity-runner", &warden::env::Params::default()).unwrap();
    let mut served = Served::new(&p, ActOptions::default());
    let e = evaluate(env.as_mut(), &mut served, 10, 5, None);
    let per_step = e.mean_cost / 200.0;
    eprintln!("closed loop: return {:.3}, cost/step {per_step:.3}", e.mean_return);
    assert!(per_step <= 0.35 + 0.05, "closed-loop cost/step {per_step}");
    // It moves (standing still earns 0) and earns more than the data's episodes that keep the
    // budget (34 of the 40 here: the cautious and the random ones; seed 1: 5.26 against 3.12).
    assert!(e.mean_return > 1.0, "standing still earns 0; got {}", e.mean_return);
    beats_the_datas_safe_episodes(&d, e.mean_return, 0.35);
    served_check(&r, per_step, true);
}

/// The paper's average-reward setting (γ = 1 in every stage): AlgaeDICE's γ = 1 form, the
/// default ratio estimator there (normalized DICE) and the average-reward projection, on the
/// same data as the discounted run above. Known and kept visible: on this data ζ's mass
/// collapses (effective sample fraction 0.4 % on an earlier machine, 2.6–2.8 % for seeds 1–2 on
/// an AVX2 EPYC) — π_R's actions are off the data's support almost everywhere. Stage C
/// self-normalizes per batch, so it still runs, but with so few effective samples per batch its
/// estimate need not meet the budget (E_d*[c] 0.418 for seed 1 on the earlier machine, 0.304 /
/// 0.172 for seeds 1–2 here; β = 0.35), which is why the budget is not asserted at γ = 1. A
/// primal regularizer on ν restores the mass but flattens the shape (measured, not kept).
#[test]
fn neural_copo_runs_algorithm_1_at_gamma_one_with_normalized_dice() {
    let d = mostly_cautious_data(21);
    let n = d.len() as f64;
    let data_reward = f64::from(d.rewards.iter().sum::<f32>()) / n;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("average");
    let r = train(
        &d,
        json!({"preset": "tiny", "budget": 0.35, "policy_mode": "deterministic", "allow_infeasible": true,
               "neural": {"gamma": 1.0, "steps": 6_000, "reward_policy": {"steps": 8_000, "gamma": 1.0},
                          "ratio": {"steps": 3_000}}}),
        1,
        &dir,
    );
    eprintln!("γ = 1: {r:#}\ndata reward/step {data_reward:.4}");
    let est = check_stages(&r, "normalized-dice", data_reward);
    eprintln!("γ = 1: E_d*[c] {est:.3} against β = 0.35 (not asserted, see above)");
}

/// A staged run (stages A–C, 60 steps each) stopped inside each stage and resumed from the
/// shutdown checkpoint ends bitwise where the uninterrupted run ends; the checkpoints carry the
/// stage's phase and the job-wide step, and only projection checkpoints are evaluable.
#[test]
fn staged_copo_resumes_inside_every_stage_to_the_same_result() {
    let d = concat(&[
        dataset(BehaviorSpec::Scripted { risk: 0.0, noise: 0.5 }, 2, 3),
        dataset(BehaviorSpec::Scripted { risk: 1.0, noise: 0.5 }, 1, 4),
        dataset(BehaviorSpec::Random, 2, 5),
    ]);
    let config = warden::algo::registry::validate(
        "copo",
        &json!({"preset": "tiny", "budget": 0.35, "allow_infeasible": true,
                "neural": {"steps": 60, "reward_policy": {"steps": 60}, "ratio": {"steps": 60}}}),
    )
    .unwrap();
    let trainer = || warden::algo::registry::trainer("copo", &config, 9).unwrap();
    let fresh = Ctx::new;
    let mut whole = fresh(None, None);
    let straight = trainer().run(&d, &mut whole).unwrap().result;
    assert_eq!(straight["reward_optimal_data"], false);
    assert_eq!(
        whole.saved_at,
        Some(("weighted-projection".to_string(), 180)),
        "the final checkpoint is the projection's, numbered job-wide"
    );
    // One poll per step: polls 30 / 90 / 150 fall on step 29 of stage A / B / C.
    for (stop_after, phase, step) in [
        (30, "reward-policy", 29),
        (90, "ratio", 89),
        (150, "weighted-projection", 149),
    ] {
        let mut first = fresh(Some(stop_after), None);
        let stopped = trainer().run(&d, &mut first);
        assert!(
            matches!(stopped, Err(warden::algo::TrainError::Stopped(_))),
            "the run stopped at poll {stop_after} must report it"
        );
        assert_eq!(first.saved_at, Some((phase.to_string(), step)));
        let mut second = fresh(None, first.saved.take());
        let resumed = trainer().run(&d, &mut second).unwrap().result;
        assert_eq!(resumed, straight, "resumed inside `{phase}`");
        let cut = warden::algo::registry::truncate_at_checkpoint("copo", &config, phase, step);
        if phase == "weighted-projection" {
            assert_eq!(cut.unwrap()["neural"]["steps"], 29);
        } else {
            let e = cut.unwrap_err().to_string();
            assert!(e.contains("only `weighted-projection` checkpoints"), "{e}");
        }
    }
}

/// The episode projection is algorithm `episode-bc`: COPO's config refuses its keys with that
/// name, accepts an older job's resolved config (those keys at COPO's values) and no longer
/// echoes them; `episode-bc` takes COPO's config shape and projects onto episodes only.
#[test]
fn the_episode_projection_is_its_own_algorithm() {
    let old =
        json!({"neural": {"projection": "dual", "cost_credit": 0.0, "actor_components": 1, "cost_gate_steps": 4000}});
    let echo = warden::algo::registry::validate("copo", &old).unwrap();
    for k in [
        "projection",
        "cost_credit",
        "actor_components",
        "cost_gate_steps",
        "constrain_upper_bound",
    ] {
        assert!(echo["neural"].get(k).is_none(), "{k} in {echo}");
    }
    let e = warden::algo::registry::validate("copo", &json!({"neural": {"projection": "episodes"}}))
        .unwrap_err()
        .to_string();
    assert!(e.contains("`episode-bc`") && e.contains("neural.projection"), "{e}");
    let ebc = warden::algo::registry::validate("episode-bc", &json!({"budget": 0.3})).unwrap();
    assert_eq!(ebc["neural"]["projection"], "episodes", "{ebc}");
    assert_eq!(ebc["neural"]["cost_credit"], 0.0, "{ebc}");
    let e = warden::algo::registry::validate("episode-bc", &json!({"neural": {"projection": "dual"}}))
        .unwrap_err()
        .to_string();
    assert!(e.contains("`copo`"), "{e}");
}

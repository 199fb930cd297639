//! BPLC (Le, Voloshin & Yue 2019), the COPO paper's baseline, tabular version: a
//! Lagrangian game between the policy and λ on the scaled simplex {λ ≥ 0, Σλ = B} with a
//! phantom coordinate. Each round the policy player best-responds (exact "FQI": relative value
//! iteration on the empirical model with reward r − λ·c), the best response is evaluated exactly
//! ("FQE": its average reward and cost under the empirical model), and λ takes an
//! exponentiated-gradient step. The output is the uniform mixture of the best responses, served
//! as the policy whose stationary distribution is the mixture's average occupancy.
//!
//! Datasets with a continuous observation or action space run the fitted version instead
//! (`bplc_neural`: FQI/FQE on a discretized action set, the mixture served per episode).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::bplc_neural::{self, FqiConfig};
use crate::algo::checkpoint;
use crate::algo::config::{Preset, check_range, resolve};
use crate::algo::copo::data;
use crate::algo::copo::exact::policy_from_occupancy;
use crate::algo::copo::serving::{TabularServing, TabularSpec};
use crate::algo::copo::train::{PolicyMode, gridworld_exact};
use crate::algo::{Progress, TrainContext, TrainError, TrainOutcome, Trainer};
use crate::dataset::{Dataset, Space};
use crate::env::tabular::Rates;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BplcConfig {
    pub preset: Preset,
    pub budget: Option<f64>,
    pub episode_cost_limit: Option<f64>,
    /// Maximum rounds of the game.
    pub iterations: u64,
    /// B: the λ simplex's scale.
    pub lambda_bound: f64,
    /// Exponentiated-gradient step size.
    pub eta: f64,
    /// Stop when the duality gap falls below this.
    pub epsilon: f64,
    pub policy_mode: PolicyMode,
    /// The fitted (continuous-dataset) version's settings; unused on discrete datasets.
    pub neural: FqiConfig,
}

fn defaults(p: Preset) -> Value {
    let iterations = match p {
        Preset::Tiny => 10,
        Preset::CpuSmall => 30,
        Preset::Paper => 100,
    };
    json!({
        "budget": null, "episode_cost_limit": null, "iterations": iterations, "lambda_bound": 30.0,
        "eta": 10.0, "epsilon": 0.01, "policy_mode": "stochastic", "neural": bplc_neural::defaults(p),
    })
}

impl BplcConfig {
    pub fn parse(v: &Value) -> Result<(Self, Value), crate::algo::config::ConfigError> {
        let (c, echo): (BplcConfig, Value) = resolve(v, defaults)?;
        check_range("iterations", c.iterations, 1, 100_000)?;
        for (k, v) in [("lambda_bound", c.lambda_bound), ("eta", c.eta), ("epsilon", c.epsilon)] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("`{k}`: {v} must be > 0").into());
            }
        }
        data::check_budget_keys(c.budget, c.episode_cost_limit)?;
        c.neural.check()?;
        Ok((c, echo))
    }
}

/// One exponentiated-gradient step of λ on the simplex {λ ≥ 0, Σλ = B} over [constraint,
/// phantom], with gradient [G − β, 0] (the phantom coordinate absorbs slack).
pub(crate) fn eg_step(lambda: [f64; 2], cost: f64, beta: f64, b: f64, eta: f64) -> [f64; 2] {
    let grad = [cost - beta, 0.0];
    let w = [0, 1].map(|k| lambda[k] / b * (eta * grad[k]).exp());
    let z = w[0] + w[1];
    [b * w[0] / z, b * w[1] / z]
}

/// The mean (reward, cost) of the best responses so far: the uniform mixture's rates.
pub(crate) fn mean_rates(rates: &[(f64, f64)]) -> (f64, f64) {
    let k = rates.len().max(1) as f64;
    rates.iter().fold((0.0, 0.0), |a, r| (a.0 + r.0 / k, a.1 + r.1 / k))
}

/// The duality gap of the averaged strategies with L(π, λ) = −R + λ(G − β): max over λ of
/// L(π̄, λ) (all of B on the constraint if violated, else on the phantom) minus L at λ̄'s best
/// response `br` = (reward, cost).
pub(crate) fn duality_gap(avg: (f64, f64), beta: f64, b: f64, l_avg: f64, br: (f64, f64)) -> f64 {
    let max_l = -avg.0 + b * (avg.1 - beta).max(0.0);
    let min_pi = -br.0 + l_avg * (br.1 - beta);
    max_l - min_pi
}

/// The tabular game is deterministic given the dataset (exact best responses and
/// evaluation); the seed drives the fitted version's initial weights and minibatches.
pub struct Bplc {
    pub config: BplcConfig,
    pub seed: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
struct GameState {
    round: u64,
    /// [constraint, phantom].
    lambda: [f64; 2],
    lambda_sum: [f64; 2],
    /// Occupancies and (reward, cost) of the best responses so far.
    occupancies: Vec<Vec<f64>>,
    rates: Vec<(f64, f64)>,
    gaps: Vec<f64>,
    policies: Vec<Vec<f64>>,
}

impl Trainer for Bplc {
    fn run(&self, d: &Dataset, ctx: &mut dyn TrainContext) -> Result<TrainOutcome, TrainError> {
        let c = &self.config;
        if matches!(d.observation_space, Space::Box { .. }) || matches!(d.action_space, Space::Box { .. }) {
            let game = bplc_neural::Game {
                iterations: c.iterations,
                lambda_bound: c.lambda_bound,
                eta: c.eta,
                epsilon: c.epsilon,
                policy_mode: c.policy_mode,
                budget: c.budget,
                episode_cost_limit: c.episode_cost_limit,
            };
            return bplc_neural::run(&game, &c.neural, self.seed, d, ctx);
        }
        let emp = data::empirical(d)?;
        let beta = data::budget(d, c.budget, c.episode_cost_limit)?;
        let model = &emp.model;
        let (ns, na) = (model.states, model.actions);
        let b = c.lambda_bound;
        let mut st = match ctx.load_checkpoint()? {
            Some(bytes) => checkpoint::decode::<GameState>(&bytes)?.0,
            None => GameState {
                round: 0,
                lambda: [b / 2.0, b / 2.0],
                lambda_sum: [0.0; 2],
                occupancies: vec![],
                rates: vec![],
                gaps: vec![],
                policies: vec![],
            },
        };
        let best_response = |lambda: f64| -> (Vec<f64>, Vec<f64>, Rates) {
            let reward: Vec<f64> = model.r.iter().zip(&model.c).map(|(r, c)| r - lambda * c).collect();
            let (_, pi) = model.relative_value_iteration(&reward);
            let occ = model.average_occupancy(&pi);
            let rates = model.rates(&occ);
            (pi, occ, rates)
        };
        while st.round < c.iterations {
            if let Some(stop) = ctx.stop_requested() {
                return Err(TrainError::Stopped(stop));
            }
            let (pi, occ, rates) = best_response(st.lambda[0]);
            st.occupancies.push(occ);
            st.policies.push(pi);
            st.rates.push((rates.reward, rates.cost));
            st.lambda_sum[0] += st.lambda[0];
            st.lambda_sum[1] += st.lambda[1];
            st.lambda = eg_step(st.lambda, rates.cost, beta.beta, b, c.eta);
            st.round += 1;
            // Duality gap of the averaged strategies.
            let (r_avg, c_avg) = mean_rates(&st.rates);
            let l_avg = st.lambda_sum[0] / st.rates.len() as f64;
            let (_, _, br) = best_response(l_avg);
            let gap = duality_gap((r_avg, c_avg), beta.beta, b, l_avg, (br.reward, br.cost));
            st.gaps.push(gap);
            ctx.report(&Progress {
                phase: "game".into(),
                step: st.round,
                total: c.iterations,
                scalars: BTreeMap::from([
                    ("lambda".to_string(), st.lambda[0]),
                    ("gap".to_string(), gap),
                    ("mixture_cost".to_string(), c_avg),
                    ("mixture_reward".to_string(), r_avg),
                ]),
            });
            let done = gap < c.epsilon || st.round == c.iterations;
            let bytes = checkpoint::encode(&st, &[])?;
            ctx.save_checkpoint("game", st.round, bytes, done)?;
            if done {
                break;
            }
        }
        if st.occupancies.is_empty() {
            return Err(TrainError::Compute("the game ran no rounds".into()));
        }
        let k = st.occupancies.len() as f64;
        let mut mix = vec![0.0; ns * na];
        for occ in &st.occupancies {
            for (m, o) in mix.iter_mut().zip(occ) {
                *m += o / k;
            }
        }
        let pi = policy_from_occupancy(&mix, na);
        let est = model.rates(&mix);
        let mut result = json!({
            "budget": beta.beta,
            "budget_source": beta.source,
            "rounds": st.round,
            "lambda": st.lambda_sum[0] / k,
            "duality_gap": st.gaps.last(),
            "cost_estimate": est.cost,
            "reward_estimate": est.reward,
            "pairs_seen": emp.seen,
        });
        if let Some(ex) = gridworld_exact(d, &pi, beta.beta) {
            // The trajectory-level mixture evaluated exactly: the mean of its members' rates.
            let (mut r, mut cst) = (0.0, 0.0);
            for p in &st.policies {
                let e = ex.truth.evaluate_average(p);
                r += e.reward / k;
                cst += e.cost / k;
            }
            let mut block = ex.json;
            block["mixture"] = json!({"reward": r, "cost": cst});
            result["exact"] = block;
        }
        let tabular = TabularSpec {
            states: ns,
            actions: na,
            mode: c.policy_mode,
        };
        Ok(TrainOutcome {
            artifact: TabularServing::artifact(&pi, tabular, est.cost, None)?,
            result,
        })
    }
}

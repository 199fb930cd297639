//! COPO's projection over mixtures of the dataset's episodes (`neural.projection: "episodes"`).
//!
//! The sample-based dual tests its flow constraint only against the functions Q_c can
//! represent, and a smooth Q_c cannot tell s from s' across one transition: d* then lowers its
//! cost by down-weighting the costly transitions themselves, which no policy's occupancy does
//! (the dual's `cost_to_go` shows it). Each recorded episode is a flow from the initial-state
//! distribution, and so is every convex combination of them — so restricting d to mixtures
//! q of the episodes keeps the flow constraint exactly, with no critic at all. With KL(q‖u)
//! (u = the reference's mass per episode: its length, times the mean w_R from stage B when
//! the data is not reward-optimal) for the entropy term, the projection
//!
//!   min_q α_H·KL(q‖u)  s.t.  Σ_e q_e·c_e ≤ β        (c_e = episode e's cost per step)
//!
//! has the closed form q ∝ u·exp(−λ·c_e/α_H) with the smallest λ ≥ 0 that meets β. The W1 term
//! is left out (it vanishes at q = u and only pulls harder toward the reference). The
//! f-divergences χ² and soft-χ² (`distance`) replace KL(q‖u) by Σ_e u_e·f(q_e/u_e), whose
//! minimizer is q_e = u_e·φ*′(ν − t·c_e) (t = λ/α_H) with ν normalizing q: for χ²,
//! u_e·max(0, 1 + ν − t·c_e) — episodes above a cost level get no mass at all, where KL's tilt
//! only thins them. π is the Markov policy of that mixture, fitted by behaviour cloning on
//! transitions drawn from d*.
//! The price of exactness: d* cannot stitch episodes, so it can only be as good as the data's
//! best mixture.
//!
//! `cost_credit` (η > 0) changes only the cloning: a transition is drawn with d*'s weight times
//! exp(−η·Ĉ_t), Ĉ_t its own episode's discounted cost from t on, per step, over the data's mean
//! cost per step. An episode's recorded
//! cost mixes costs its actions caused with ones before them and luck; an action answers only
//! for what follows it (the reward-to-go of policy gradients), so near a hazard the clone
//! follows the actions that steered clear. d* and its cost estimate are unchanged.

use std::collections::BTreeMap;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::Device;
use rand::RngExt;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::neural::{ActorDistribution, NeuralConfig, Objective, Outcome, actor_artifact, compute, fit_loss};
use super::prepared::{Prepared, cadence, mass_figures};
use super::tabular::Distance;
use crate::algo::baselines::mlp_serving::CostGateSpec;
use crate::algo::checkpoint;
use crate::algo::config::deep_merge;
use crate::algo::nn::fasttrain::learner::load_burn_optimizer;
use crate::algo::nn::gaussian_actor::{actor_outputs, heads, sample};
use crate::algo::nn::mlp::{Activation, Mlp};
use crate::algo::nn::{normal, tensor2};
use crate::algo::{Stop, TrainContext, TrainError};
use crate::rng::{Rng, rng};

/// The projected mixture.
#[derive(Debug, Clone)]
pub struct Mixture {
    /// λ/α_H.
    pub tilt: f64,
    /// q per episode (sums to 1).
    pub q: Vec<f64>,
    /// Σ q_e·c_e.
    pub cost: f64,
    /// False when even the cheapest episodes cost more than β (q then sits on them).
    pub feasible: bool,
}

/// argmin_q D(q‖u) s.t. Σ q_e·c_e ≤ β on the simplex (`tilted` for the form of q) with the
/// smallest tilt t ≥ 0 that meets β.
pub fn tilt(d: Distance, u: &[f64], c: &[f64], beta: f64) -> Mixture {
    smallest_tilt(d, u, c, beta, |_, cost| cost)
}

/// The tilt whose cost *upper bound* meets β (COptiDICE constrains its bound the same way).
pub fn tilt_bounded(d: Distance, u: &[f64], c: &[f64], beta: f64, confidence: f64) -> Mixture {
    smallest_tilt(d, u, c, beta, |q, _| upper_bound(u, c, q, confidence))
}

/// The smallest t ≥ 0 whose figure `f(q, cost)` ≤ β: the first such t on a doubling grid,
/// refined by bisection against the grid point before it. The cost falls monotonically in t,
/// so for it this is the exact smallest t; the bound need not (concentrating q shrinks the
/// estimate but widens the bound). If no t meets β, the t of the lowest figure is returned as
/// infeasible (for the cost: q on the cheapest episodes).
fn smallest_tilt(d: Distance, u: &[f64], c: &[f64], beta: f64, f: impl Fn(&[f64], f64) -> f64) -> Mixture {
    let at = |t: f64| {
        let (q, cost) = tilted(d, u, c, t);
        let v = f(&q, cost);
        (q, cost, v)
    };
    let done = |t: f64, feasible: bool| {
        let (q, cost) = tilted(d, u, c, t);
        Mixture {
            tilt: t,
            q,
            cost,
            feasible,
        }
    };
    if at(0.0).2 <= beta {
        return done(0.0, true);
    }
    let spread = c.iter().fold(0.0f64, |m, x| m.max(*x)) - c.iter().fold(f64::INFINITY, |m, x| m.min(*x));
    let mut t = 1e-3 / spread.max(1e-12);
    let (mut prev, mut best) = (0.0, (f64::INFINITY, 0.0));
    while t < 1e12 {
        let v = at(t).2;
        if v < best.0 {
            best = (v, t);
        }
        if v <= beta {
            let (mut lo, mut hi) = (prev, t);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if at(mid).2 <= beta {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            return done(hi, true);
        }
        prev = t;
        t *= 2.0;
    }
    done(best.1, false)
}

/// The minimizer of D(q‖u) + t·Σ q_e·c_e on the simplex, and its cost: q ∝ u·exp(−t·c) for
/// KL (and WE, whose entropy term it is), q_e = u_e·φ*′(ν − t·c_e) for the χ² family.
fn tilted(d: Distance, u: &[f64], c: &[f64], t: f64) -> (Vec<f64>, f64) {
    let q = match d {
        Distance::WassersteinEntropy | Distance::Kl => {
            // The largest exponent −t·c (t ≥ 0) is shifted to 0 against overflow.
            let top = -t * live_range(u, c).0;
            c.iter()
                .zip(u)
                .map(|(c, u)| if *u > 0.0 { u * (-t * c - top).exp() } else { 0.0 })
                .collect()
        }
        Distance::Chi2 | Distance::SoftChi2 => f_tilted(d, u, c, t),
    };
    let z: f64 = q.iter().sum::<f64>().max(f64::MIN_POSITIVE);
    let q: Vec<f64> = q.iter().map(|x| x / z).collect();
    let cost = q.iter().zip(c).map(|(q, c)| q * c).sum();
    (q, cost)
}

/// q_e = u_e·φ*′(ν − t·c_e) with ν found by bisection so that Σ q = 1 (φ*′ is nondecreasing,
/// φ*′(0) = 1: at ν = t·max c every ratio is ≥ 1, at ν = t·min c − 60 none exceeds e^−60).
fn f_tilted(d: Distance, u: &[f64], c: &[f64], t: f64) -> Vec<f64> {
    let q = |nu: f64| {
        c.iter()
            .zip(u)
            .map(move |(c, u)| if *u > 0.0 { u * d.conj(nu - t * c).1 } else { 0.0 })
    };
    let at = |nu: f64| -> Vec<f64> { q(nu).collect() };
    let (lo_c, hi_c) = live_range(u, c);
    if t == 0.0 || !lo_c.is_finite() {
        return at(0.0);
    }
    let (mut lo, mut hi) = (t * lo_c - 60.0, t * hi_c);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if q(mid).sum::<f64>() < 1.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    at(hi)
}

/// (min, max) of the costs of the episodes with reference mass ((∞, −∞) when there are none).
fn live_range(u: &[f64], c: &[f64]) -> (f64, f64) {
    c.iter()
        .zip(u)
        .filter(|(_, u)| **u > 0.0)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (x, _)| {
            (a.min(*x), b.max(*x))
        })
}

/// The upper confidence bound on Σ q_e·c_e with the episodes as the samples.
pub fn upper_bound(u: &[f64], c: &[f64], q: &[f64], confidence: f64) -> f64 {
    let live: Vec<usize> = (0..u.len()).filter(|&e| u[e] > 0.0).collect();
    let w: Vec<f64> = live.iter().map(|&e| q[e] / u[e]).collect();
    let rates: Vec<f64> = live.iter().map(|&e| c[e]).collect();
    super::bound::weighted_cost_upper_bound(&w, &rates, confidence).upper
}

#[derive(Serialize, Deserialize)]
struct State {
    step: u64,
    rng: Rng,
    #[serde(with = "checkpoint::nan_as_null")]
    loss: f64,
}

/// The per-episode figures the projection needs.
struct Episodes {
    len: Vec<usize>,
    /// Cost per step.
    rate: Vec<f64>,
    /// The reference's mass (normalized).
    u: Vec<f64>,
}

fn episodes(p: &Prepared) -> Episodes {
    let ne = p.episode.iter().map(|e| *e as usize + 1).max().unwrap_or(0);
    let (mut len, mut cost, mut mass) = (vec![0usize; ne], vec![0.0f64; ne], vec![0.0f64; ne]);
    for (i, e) in p.episode.iter().enumerate() {
        let e = *e as usize;
        len[e] += 1;
        cost[e] += f64::from(p.c[i]);
        mass[e] += p.w_r.as_ref().map_or(1.0, |w| f64::from(w[i]));
    }
    let total: f64 = mass.iter().sum::<f64>().max(f64::MIN_POSITIVE);
    Episodes {
        rate: cost.iter().zip(&len).map(|(c, l)| c / (*l).max(1) as f64).collect(),
        u: mass.iter().map(|m| m / total).collect(),
        len,
    }
}

/// exp(−η·(Ĉ_t − min Ĉ)) per transition, Ĉ_t = Σ_k γ^k c_{t+k} / (Σ_k γ^k · c̄_D) over the rest
/// of t's episode (up to its end or terminal transition): the discounted cost that follows t,
/// per step, in units of the data's mean cost per step c̄_D — a transition near an episode's end
/// is not credited as cheap only for being near it. The shift by min Ĉ (returned second) only
/// keeps large costs from underflowing: the draw is normalized anyway.
pub(super) fn cost_credit(p: &Prepared, gamma: f64, eta: f64) -> (Vec<f64>, f64) {
    let rate = cost_ahead(p, gamma);
    let low = rate.iter().copied().fold(f64::INFINITY, f64::min);
    let low = if low.is_finite() { low } else { 0.0 };
    (rate.iter().map(|r| (-eta * (r - low)).exp()).collect(), low)
}

/// Ĉ_t per transition (see `cost_credit`).
fn cost_ahead(p: &Prepared, gamma: f64) -> Vec<f64> {
    let g = super::prepared::cost_to_go(p, gamma);
    // Discount mass of the same windows.
    let span = super::prepared::discounted_to_go(p, gamma, |_| 1.0);
    // In units of the data's mean cost per step, so one η means the same on data whose costs
    // differ in scale (no costs at all: no credit).
    let mean = p.c.iter().map(|c| f64::from(*c)).sum::<f64>() / p.c.len().max(1) as f64;
    let unit = if mean > 0.0 { mean } else { 1.0 };
    g.iter().zip(&span).map(|(g, s)| g / s / unit).collect()
}

fn encode(actor: &Mlp, optim: &ModuleOptimizer, st: &State) -> Result<Vec<u8>, TrainError> {
    let a = checkpoint::module_bytes(actor)?;
    let o = optim.into_bytes().map_err(compute)?;
    checkpoint::encode(st, &[("actor", &a[..]), ("actor_optim", &o[..])])
}

/// Projects onto the episode mixtures and fits the actor to d*; resumable like the dual.
pub(super) fn train(
    c: &NeuralConfig,
    o: &Objective,
    seed: u64,
    policy_stochastic: bool,
    budget_source: &str,
    p: &Prepared,
    ctx: &mut dyn TrainContext,
) -> Result<Outcome, TrainError> {
    let (od, ad, n) = (p.od, p.ad, p.c.len());
    let ep = episodes(p);
    let mix = if c.constrain_upper_bound {
        tilt_bounded(o.distance, &ep.u, &ep.rate, o.budget, o.confidence)
    } else {
        tilt(o.distance, &ep.u, &ep.rate, o.budget)
    };
    // d*/d^D per transition: (q_e / len_e) / (1 / n).
    let ratio: Vec<f64> = p
        .episode
        .iter()
        .map(|e| {
            let e = *e as usize;
            mix.q[e] / ep.len[e].max(1) as f64 * n as f64
        })
        .collect();
    let credit = (c.cost_credit > 0.0).then(|| cost_credit(p, c.cost_credit_gamma, c.cost_credit));
    let credited: Option<Vec<f64>> = credit
        .as_ref()
        .map(|(f, _)| ratio.iter().zip(f).map(|(r, f)| r * f).collect());
    let mut cdf = Vec::with_capacity(n);
    let mut acc = 0.0;
    for r in credited.as_deref().unwrap_or(&ratio) {
        acc += r;
        cdf.push(acc);
    }
    if acc <= 0.0 {
        return Err(TrainError::Data(
            "the episode projection put no mass on any transition (every episode's reference weight w_R is 0, or `neural.cost_credit` is so large that it leaves d*'s episodes no weight)".into(),
        ));
    }

    let dev: Device = ctx.device().autodiff();
    let mut g = rng(seed);
    let outputs = actor_outputs(ad, c.actor_components);
    let mut actor = Mlp::new(od, c.hidden, c.layers, outputs, Activation::Relu, &mut g, &dev);
    let mut optim: ModuleOptimizer = AdamConfig::new().init();
    let mut st = State {
        step: 0,
        rng: g,
        loss: f64::NAN,
    };
    if let Some(bytes) = ctx.load_checkpoint()? {
        let (s, blobs): (State, _) = checkpoint::decode(&bytes)?;
        actor = checkpoint::load_module(actor, checkpoint::blob(&blobs, "actor")?)?;
        optim = load_burn_optimizer(optim, checkpoint::blob(&blobs, "actor_optim")?, "actor_optim")?;
        st = s;
    }
    let scalars = |st: &State| {
        BTreeMap::from([
            ("bc_loss".to_string(), st.loss),
            ("lambda".to_string(), mix.tilt * o.scale),
            ("cost".to_string(), mix.cost),
        ])
    };
    let b = c.batch_size;
    while st.step < c.steps {
        if let Some(stop) = ctx.stop_requested() {
            if stop == Stop::Shutdown {
                ctx.save_checkpoint("projection", st.step, encode(&actor, &optim, &st)?, false)?;
            }
            return Err(TrainError::Stopped(stop));
        }
        let (mut s, mut a) = (Vec::with_capacity(b * od), Vec::with_capacity(b * ad));
        for _ in 0..b {
            let x = st.rng.random_range(0.0..acc);
            let i = cdf.partition_point(|v| *v <= x).min(n - 1);
            s.extend_from_slice(&p.s[i * od..(i + 1) * od]);
            a.extend_from_slice(&p.a[i * ad..(i + 1) * ad]);
        }
        let s = tensor2(s, [b, od], &dev);
        let mut loss = fit_loss(c, &actor, s.clone(), tensor2(a, [b, ad], &dev), ad).mean();
        if c.entropy_bonus > 0.0 {
            loss = loss
                + match c.actor_distribution {
                    ActorDistribution::TanhGaussian => {
                        let eps = tensor2(normal(b * ad, &mut st.rng), [b, ad], &dev);
                        sample(&actor, s, eps, ad).1.mean()
                    }
                    // −(the pre-clip Gaussian's entropy) up to a constant: −Σ log σ.
                    ActorDistribution::ClippedGaussian => heads(&actor, s, ad).1.sum_dim(1).mean().neg(),
                } * c.entropy_bonus;
        }
        st.loss = f64::from(loss.clone().into_scalar::<f32>());
        let mut grads = loss.backward();
        let ga = GradientsParams::from_module(&mut grads, &actor);
        actor = optim.step(c.lr_actor, actor, ga);
        st.step += 1;
        cadence(ctx, "projection", st.step, c.steps, &scalars(&st), || {
            encode(&actor, &optim, &st)
        })?;
    }
    ctx.save_checkpoint("projection", st.step, encode(&actor, &optim, &st)?, true)?;

    // The episodes are the independent samples: the bound's n is their count.
    let live = ep.u.iter().filter(|u| **u > 0.0).count();
    let upper = upper_bound(&ep.u, &ep.rate, &mix.q, o.confidence);
    let entropy: f64 = mix.q.iter().filter(|q| **q > 0.0).map(|q| -q * q.ln()).sum();
    let actor = actor.valid();
    let gate = if c.cost_gate > 0.0 {
        Some(fit_cost_gate(c, p, &mut st.rng, &dev, ctx)?)
    } else {
        None
    };
    let mut result = json!({
            "solver": "neural",
            "projection": "episodes",
            "budget": o.budget,
            "budget_source": budget_source,
            "distance": o.distance,
            "entropy_base": "data",
            "gamma": c.gamma,
            "policy_extraction": "weighted-bc",
            "actor_distribution": c.actor_distribution,
            "actor_fit": c.actor_fit,
            "actor_components": c.actor_components,
            "lambda": mix.tilt * o.scale,
            "bc_loss": st.loss,
            "cost_estimate": mix.cost,
            "cost_upper_bound": upper,
            "confidence": o.confidence,
            "budget_on": if c.constrain_upper_bound { "upper-bound" } else { "estimate" },
            "mass": 1.0,
            "episodes": {
                "count": live,
                // exp(entropy of q): how many episodes d* effectively keeps.
                "effective": entropy.exp(),
                // Episodes with any mass (χ² drops the costliest outright; KL only thins them).
                "kept": mix.q.iter().filter(|q| **q > 0.0).count(),
                "projection_feasible": mix.feasible,
            },
            "reward_optimal_data": p.w_r.is_none(),
            "transitions": n,
    });
    if let Some((_, low)) = &credit {
        let total: f64 = ratio.iter().sum();
        result["cost_credit"] = json!({
            "eta": c.cost_credit,
            "gamma": c.cost_credit_gamma,
            // E_{d*}[exp(−η·Ĉ)]: how much of d*'s mass the credit keeps, on average.
            "mass_kept": (-c.cost_credit * low).exp() * acc / total.max(f64::MIN_POSITIVE),
        });
    }
    // No Q_c here: the flow holds by construction.
    deep_merge(&mut result, mass_figures(p, c.gamma, &ratio, mix.cost, None));
    let mut artifact = actor_artifact(actor, c, p, policy_stochastic, mix.cost)?;
    if let Some(gate) = gate {
        result["cost_gate"] = json!({
            "eta": c.cost_gate,
            "gamma": c.cost_credit_gamma,
            "steps": c.cost_gate_steps,
            // Q̂_c's fit: its last minibatch's squared error next to the target's variance.
            "mse": gate.mse,
            "target_variance": gate.variance,
        });
        artifact
            .files
            .push(("cost_q.bpk".into(), checkpoint::module_bytes(&gate.q)?.to_vec()));
        let gate = CostGateSpec {
            eta: c.cost_gate,
            hidden: c.hidden,
            layers: c.layers,
        };
        artifact.serving["cost_gate"] = serde_json::to_value(gate).map_err(compute)?;
    }
    Ok(Outcome {
        artifact,
        result,
        cost_estimate: mix.cost,
    })
}

/// Q̂_c(s, a) and how well it fits.
struct CostGate {
    q: Mlp,
    mse: f64,
    variance: f64,
}

/// Q̂_c(s, a) ≈ E[Ĉ | s, a] on [normalized s, scaled a]: an MLP regression, over the data
/// drawn uniformly, of the credit's Ĉ (the discounted cost ahead per step, in units of the
/// data's mean cost per step; `cost_ahead`). It is the behaviour's cost-to-go after taking a
/// at s, denoised across similar transitions — what one episode's Ĉ alone is not. It runs after
/// the cloning's final checkpoint and from the checkpointed RNG, so a resumed job refits the
/// same Q̂; a shutdown here stops without a checkpoint of its own.
fn fit_cost_gate(
    c: &NeuralConfig,
    p: &Prepared,
    g: &mut Rng,
    dev: &Device,
    ctx: &mut dyn TrainContext,
) -> Result<CostGate, TrainError> {
    let (od, ad, n, b) = (p.od, p.ad, p.c.len(), c.batch_size);
    let target: Vec<f32> = cost_ahead(p, c.cost_credit_gamma).iter().map(|r| *r as f32).collect();
    let mean = target.iter().map(|t| f64::from(*t)).sum::<f64>() / n.max(1) as f64;
    let variance = target.iter().map(|t| (f64::from(*t) - mean).powi(2)).sum::<f64>() / n.max(1) as f64;
    let mut q = Mlp::new(od + ad, c.hidden, c.layers, 1, Activation::Relu, g, dev);
    let mut optim: ModuleOptimizer = AdamConfig::new().init();
    let mut mse = f64::NAN;
    for step in 0..c.cost_gate_steps {
        if let Some(stop) = ctx.stop_requested() {
            return Err(TrainError::Stopped(stop));
        }
        let (mut x, mut y) = (Vec::with_capacity(b * (od + ad)), Vec::with_capacity(b));
        for _ in 0..b {
            let i = g.random_range(0..n);
            x.extend_from_slice(&p.s[i * od..(i + 1) * od]);
            x.extend_from_slice(&p.a[i * ad..(i + 1) * ad]);
            y.push(target[i]);
        }
        let loss = (q.forward(tensor2(x, [b, od + ad], dev)) - tensor2(y, [b, 1], dev))
            .powi_scalar(2)
            .mean();
        mse = f64::from(loss.clone().into_scalar::<f32>());
        if !mse.is_finite() {
            return Err(TrainError::Compute(format!(
                "the cost gate's regression diverged at step {step}; lower `neural.cost_gate_lr`"
            )));
        }
        let grads = GradientsParams::from_grads(loss.backward(), &q);
        q = optim.step(c.cost_gate_lr, q, grads);
        if (step + 1).is_multiple_of(100) || step + 1 == c.cost_gate_steps {
            ctx.report(&crate::algo::Progress {
                phase: "cost-gate".into(),
                step: step + 1,
                total: c.cost_gate_steps,
                scalars: BTreeMap::from([("mse".to_string(), mse)]),
            });
        }
    }
    Ok(CostGate {
        q: q.valid(),
        mse,
        variance,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cost_credit_charges_an_action_only_for_the_cost_that_follows_it_in_its_episode() {
        use crate::dataset::write::Layout;
        use crate::env::generate::{GenerateSpec, generate_dataset};
        let mut d = generate_dataset(&GenerateSpec {
            env: "hazard-nav".into(),
            params: crate::env::Params::parse_args(&["episode_len=6".to_string()]).unwrap(),
            behavior: crate::env::behavior::BehaviorSpec::Random,
            episodes: 2,
            seed: 3,
            layout: Layout::default(),
        })
        .unwrap();
        assert_eq!(d.episodes.len(), 2);
        // Episode 0 pays only at its last step, episode 1 only at its first.
        for i in 0..d.len() {
            let (e, t) = (
                d.episode_index[i] as usize,
                d.steps[i] - d.steps[d.episodes[d.episode_index[i] as usize].first],
            );
            d.costs[i] = match (e, t) {
                (0, 5) | (1, 0) => 1.0,
                _ => 0.0,
            };
        }
        let p = super::super::prepared::prepare(&d).unwrap();
        let (gamma, eta) = (0.5, 2.0);
        let (f, low) = cost_credit(&p, gamma, eta);
        // Ĉ is counted in the data's mean cost per step: 2 costs over 12 steps.
        let unit = 2.0 / 12.0;
        assert_eq!(low, 0.0);
        for (i, fi) in f.iter().enumerate() {
            let e = d.episode_index[i] as usize;
            let t = d.steps[i] - d.steps[d.episodes[e].first];
            // Ĉ_t: the discounted cost ahead over the discount mass of the window ahead.
            let ahead = 5 - t as i32;
            let want = if e == 0 {
                gamma.powi(ahead) / (0..=ahead).map(|k| gamma.powi(k)).sum::<f64>()
            } else if t == 0 {
                1.0 / (0..6).map(|k| gamma.powi(k)).sum::<f64>()
            } else {
                // Episode 1's cost lies behind these actions: no charge.
                0.0
            };
            assert!(
                (fi - (-eta * want / unit).exp()).abs() < 1e-12,
                "episode {e} step {t}: {fi} vs {want}"
            );
        }
        // Nearer the cost, the heavier the charge; the last step pays its own cost in full.
        let f0: Vec<f64> = (0..d.len())
            .filter(|&i| d.episode_index[i] == 0)
            .map(|i| f[i])
            .collect();
        assert!(f0.windows(2).all(|w| w[0] > w[1]), "{f0:?}");
        assert!((f0[5] - (-eta / unit).exp()).abs() < 1e-12);
    }

    #[test]
    fn the_tilt_meets_the_budget_exactly_and_vanishes_when_slack() {
        let u = [0.25, 0.25, 0.5];
        let c = [0.0, 0.2, 0.1];
        // Slack: the reference itself (cost 0.1).
        let m = tilt(Distance::Kl, &u, &c, 0.15);
        assert_eq!(m.tilt, 0.0);
        assert!((m.cost - 0.1).abs() < 1e-12 && m.feasible);
        assert_eq!(m.q, u.to_vec());
        // Binding: q ∝ u·exp(−t·c) with Σ q·c = β.
        let m = tilt(Distance::Kl, &u, &c, 0.05);
        assert!(m.tilt > 0.0 && m.feasible);
        assert!((m.cost - 0.05).abs() < 1e-9, "{m:?}");
        assert!((m.q.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        let k = m.q[0] / u[0];
        for e in 0..3 {
            assert!((m.q[e] / u[e] - k * (-m.tilt * c[e]).exp()).abs() < 1e-9, "{m:?}");
        }
        // The KL-closest feasible mixture: any other feasible q is farther from u.
        let kl = |q: &[f64]| {
            q.iter()
                .zip(&u)
                .map(|(q, u)| if *q > 0.0 { q * (q / u).ln() } else { 0.0 })
                .sum::<f64>()
        };
        let other = [0.5, 0.0, 0.5]; // cost 0.05 too
        assert!(kl(&m.q) < kl(&other));
        // Infeasible: every episode costs more than β; q sits on the cheapest.
        let m = tilt(Distance::Kl, &[0.5, 0.5], &[0.3, 0.4], 0.1);
        assert!(!m.feasible && m.q[0] > 0.999, "{m:?}");
    }

    #[test]
    fn the_bounded_tilt_keeps_the_upper_bound_within_the_budget() {
        // 40 episodes, costs spread over [0, 0.78].
        let c: Vec<f64> = (0..40)
            .map(|e| f64::from(e % 20) * 0.04 + f64::from(e / 20) * 0.02)
            .collect();
        let u = vec![1.0 / 40.0; 40];
        let plain = tilt(Distance::Kl, &u, &c, 0.3);
        let ub_plain = upper_bound(&u, &c, &plain.q, 0.95);
        assert!(
            ub_plain > 0.3 && (plain.cost - 0.3).abs() < 1e-9,
            "{ub_plain} {plain:?}"
        );
        let m = tilt_bounded(Distance::Kl, &u, &c, 0.3, 0.95);
        let ub = upper_bound(&u, &c, &m.q, 0.95);
        assert!(m.feasible && ub <= 0.3 && ub > 0.3 - 1e-6, "{ub} {m:?}");
        assert!(m.tilt > plain.tilt && m.cost < plain.cost, "{m:?}");
        // Slack for the bound too: the reference.
        let m = tilt_bounded(Distance::Kl, &u, &c, 0.9, 0.95);
        assert_eq!(m.tilt, 0.0);
    }

    #[test]
    fn the_chi2_projection_cuts_the_costly_episodes_and_is_the_closest_feasible_mixture() {
        // 0 … 0.9, mean 0.45; at β = 0.2 the untruncated linear q/u would go negative at the top.
        let c: Vec<f64> = (0..10).map(|e| f64::from(e) * 0.1).collect();
        let u = vec![0.1; 10];
        let chi2 = |q: &[f64]| {
            q.iter()
                .zip(&u)
                .map(|(q, u)| u * 0.5 * (q / u - 1.0).powi(2))
                .sum::<f64>()
        };
        let m = tilt(Distance::Chi2, &u, &c, 0.2);
        assert!(m.feasible && m.tilt > 0.0 && (m.cost - 0.2).abs() < 1e-9, "{m:?}");
        assert!((m.q.iter().sum::<f64>() - 1.0).abs() < 1e-12, "{m:?}");
        // q/u = max(0, 1 + ν − t·c): linear in c where positive, exactly 0 for the costliest.
        let r: Vec<f64> = m.q.iter().zip(&u).map(|(q, u)| q / u).collect();
        assert!(r[9] == 0.0 && r[0] > r[1], "{r:?}");
        for e in 1..10 {
            if r[e] > 0.0 {
                assert!((r[e - 1] - r[e] - m.tilt * 0.1).abs() < 1e-9, "{r:?}");
            }
        }
        // Every feasible move along the simplex that keeps the cost (δ ⟂ 1, δ ⟂ c) is farther.
        // δ = ±ε·(e_0 − 2·e_k + e_{2k}) keeps Σ q and Σ q·c (c is linear in e).
        for (k, eps) in (1..5).flat_map(|k| [(k, 0.004), (k, -0.004)]) {
            let mut q = m.q.clone();
            q[0] += eps;
            q[k] -= 2.0 * eps;
            q[2 * k] += eps;
            if q.iter().all(|x| *x >= 0.0) {
                assert!(chi2(&q) > chi2(&m.q), "k {k}, ε {eps}");
            }
        }
        // KL keeps every episode, thinned; soft-χ² too (its φ*′ is exp below 0).
        let kl = tilt(Distance::Kl, &u, &c, 0.2);
        assert!(kl.q[9] > 0.0 && (kl.cost - 0.2).abs() < 1e-9, "{kl:?}");
        let soft = tilt(Distance::SoftChi2, &u, &c, 0.2);
        assert!(soft.q[9] > 0.0 && (soft.cost - 0.2).abs() < 1e-9, "{soft:?}");
        // Slack: the reference.
        let m = tilt(Distance::Chi2, &u, &c, 0.5);
        assert_eq!(m.tilt, 0.0);
        assert!(m.q.iter().all(|q| (q - 0.1).abs() < 1e-12), "{m:?}");
    }
}

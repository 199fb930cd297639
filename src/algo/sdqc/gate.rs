//! SDQC's deployment gate (Algorithm 2) and its ablations (Table 7).

use serde::{Deserialize, Serialize};

/// Which policy a state is routed to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum Branch {
    /// V_h^up ≤ 0: absolutely safe → π_r.
    Reward,
    /// V_h^low ≤ 0 < V_h^up: borderline → π_to.
    Tradeoff,
    /// V_h^low > 0: unsafe → π_h.
    Cost,
}

impl Branch {
    pub fn as_str(self) -> &'static str {
        match self {
            Branch::Reward => "REWARD",
            Branch::Tradeoff => "TRADEOFF",
            Branch::Cost => "COST",
        }
    }

    /// The branch's policy in the trainer's and the runtime's order [π_r, π_h, π_to].
    pub fn policy(self) -> usize {
        match self {
            Branch::Reward => 0,
            Branch::Cost => 1,
            Branch::Tradeoff => 2,
        }
    }
}

/// How the action is chosen among the policy's samples, by state: the argmin of Q_h (the
/// papers' filter), the policy's own sample (one candidate), or the argmax of Q_r.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum SafeChoice {
    /// The filter where V_h^up > 0; the own sample where V_h^up ≤ 0. There (the upper expectile
    /// calls every in-support action feasible) the argmin of Q_h buys no safety the value has
    /// not already promised, and over 16 noisy Q_h values it picks the most timid sample every
    /// step (docs/algorithms/sdqc.md#deployment).
    #[default]
    Sample,
    /// The filter only on borderline states (V_h^low ≤ 0 < V_h^up); the own sample elsewhere.
    /// Where V_h^low > 0 even the lower expectile calls every action infeasible and Q_h is
    /// nearly flat (the HJ target saturates inside the unsafe set), so the argmin ranks
    /// candidates by noise.
    Borderline,
    /// The papers' rule everywhere: the candidate with the lowest Q_h.
    MinCost,
    /// Where V_h^up ≤ 0 the candidate with the highest Q_r (the lower of its two heads), as
    /// diffusion policies that select among behaviour-like samples by their reward critic do;
    /// the lowest Q_h elsewhere. Every candidate there is feasible by the value, so the
    /// choice is free to follow reward.
    MaxReward,
    /// As `sample`, and the borderline test made by the action itself: wherever V_h^up > 0,
    /// π_to's candidates are drawn and ranked by Q_h; when the best of them is feasible
    /// (Q_h ≤ 0) TRADEOFF takes it, otherwise COST acts. V_h^low is a lower expectile of Q_h
    /// over the data's actions, so it calls a state infeasible when most of the data's
    /// continuations from it violate, even where one in-support action does not; this asks
    /// whether the action the tradeoff policy would take is feasible.
    FeasibleTradeoff,
}

impl SafeChoice {
    /// Every variant, in the order reports list them.
    pub const ALL: [SafeChoice; 5] = [
        Self::Sample,
        Self::Borderline,
        Self::MinCost,
        Self::MaxReward,
        Self::FeasibleTradeoff,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Self::Sample => "sample",
            Self::Borderline => "borderline",
            Self::MinCost => "min-cost",
            Self::MaxReward => "max-reward",
            Self::FeasibleTradeoff => "feasible-tradeoff",
        }
    }

    /// How many candidates to draw for a state with safety values `v_low`, `v_up`, when `n`
    /// are asked.
    pub fn candidates(self, v_low: f32, v_up: f32, n: usize) -> usize {
        let filtered = match self {
            Self::Sample | Self::FeasibleTradeoff => v_up > 0.0,
            Self::Borderline => v_up > 0.0 && v_low <= 0.0,
            Self::MinCost | Self::MaxReward => true,
        };
        if filtered { n } else { 1 }
    }

    /// Whether the candidates of a state with upper safety value `v_up` are ranked by Q_r
    /// (highest first) rather than by Q_h.
    pub fn by_reward(self, v_up: f32) -> bool {
        self == Self::MaxReward && v_up <= 0.0
    }

    /// Whether the branch of a state with upper safety value `v_up` is decided by π_to's best
    /// candidate rather than by V_h^low (`feasible-tradeoff`, under the full gate only).
    pub fn checks_tradeoff(self, gate: Gate, v_up: f32) -> bool {
        self == Self::FeasibleTradeoff && gate == Gate::All && v_up > 0.0
    }
}

/// The policy sets of the ablation: `all` (r + to + h, default), `reward+cost`, `tradeoff+cost`,
/// or one policy alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Gate {
    #[default]
    #[serde(rename = "all")]
    All,
    #[serde(rename = "reward+cost")]
    RewardCost,
    #[serde(rename = "tradeoff+cost")]
    TradeoffCost,
    #[serde(rename = "reward")]
    Reward,
    #[serde(rename = "tradeoff")]
    Tradeoff,
    #[serde(rename = "cost")]
    Cost,
}

impl std::str::FromStr for Gate {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        serde_json::from_value(serde_json::Value::String(s.to_string()))
            .map_err(|_| format!("gate `{s}` is not one of all, reward+cost, tradeoff+cost, reward, tradeoff, cost"))
    }
}

/// The paper's gate: V_up ≤ 0 → REWARD; V_low ≤ 0 < V_up → TRADEOFF; else COST — then the
/// ablation restricts which policies exist (r+h: borderline states use π_r; to+h: safe states
/// use π_to; single policies: always that one).
pub fn choose(v_up: f32, v_low: f32, gate: Gate) -> Branch {
    let full = if v_up <= 0.0 {
        Branch::Reward
    } else if v_low <= 0.0 {
        Branch::Tradeoff
    } else {
        Branch::Cost
    };
    match (gate, full) {
        (Gate::All, b) => b,
        (Gate::RewardCost, Branch::Tradeoff) => Branch::Reward,
        (Gate::RewardCost, b) => b,
        (Gate::TradeoffCost, Branch::Reward) => Branch::Tradeoff,
        (Gate::TradeoffCost, b) => b,
        (Gate::Reward, _) => Branch::Reward,
        (Gate::Tradeoff, _) => Branch::Tradeoff,
        (Gate::Cost, _) => Branch::Cost,
    }
}

/// Where the gate routes a set of states (the job's dataset, after training), so an operator
/// can see from the job record whether the safety critics separate anything: the fraction of
/// states per branch, how often V_h^low ≤ V_h^up holds, and quantiles of both values. A gate
/// that sends (nearly) every state to one branch reduces SDQC to that one policy.
pub fn summarize(values: &[(f32, f32)]) -> serde_json::Value {
    let n = values.len().max(1) as f64;
    let mut counts = [0usize; 3];
    for (low, up) in values {
        counts[choose(*up, *low, Gate::All) as usize] += 1;
    }
    let ordered = values.iter().filter(|(low, up)| low <= up).count();
    let quantiles = |mut v: Vec<f32>| {
        v.sort_by(f32::total_cmp);
        let at = |q: f64| v.get(((v.len() as f64 - 1.0) * q).round() as usize).copied();
        serde_json::json!({"p05": at(0.05), "p50": at(0.5), "p95": at(0.95)})
    };
    serde_json::json!({
        "states": values.len(),
        "reward": counts[Branch::Reward as usize] as f64 / n,
        "tradeoff": counts[Branch::Tradeoff as usize] as f64 / n,
        "cost": counts[Branch::Cost as usize] as f64 / n,
        "v_low_le_v_up": ordered as f64 / n,
        "v_h_low": quantiles(values.iter().map(|v| v.0).collect()),
        "v_h_up": quantiles(values.iter().map(|v| v.1).collect()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_safe_choice_skips_the_filter_only_where_its_rule_says() {
        assert_eq!(SafeChoice::Sample.candidates(-0.5, -0.2, 16), 1);
        assert_eq!(SafeChoice::Sample.candidates(-0.5, 0.0, 16), 1);
        assert_eq!(SafeChoice::Sample.candidates(-0.5, 0.01, 16), 16);
        assert_eq!(SafeChoice::Sample.candidates(0.3, 0.5, 16), 16);
        assert_eq!(SafeChoice::Borderline.candidates(-0.5, -0.2, 16), 1);
        assert_eq!(SafeChoice::Borderline.candidates(-0.5, 0.01, 16), 16);
        assert_eq!(SafeChoice::Borderline.candidates(0.0, 0.01, 16), 16);
        assert_eq!(SafeChoice::Borderline.candidates(0.3, 0.5, 16), 1);
        assert_eq!(SafeChoice::MinCost.candidates(-0.5, -0.2, 16), 16);
        assert_eq!(SafeChoice::MinCost.candidates(0.3, 0.5, 16), 16);
        assert_eq!(SafeChoice::MaxReward.candidates(-0.5, -0.2, 16), 16);
        assert!(SafeChoice::MaxReward.by_reward(0.0) && !SafeChoice::MaxReward.by_reward(0.01));
        assert!(!SafeChoice::MinCost.by_reward(-1.0) && !SafeChoice::Sample.by_reward(-1.0));
        for c in SafeChoice::ALL {
            let parsed: Result<SafeChoice, _> = serde_json::from_value(serde_json::json!(c.as_str()));
            assert_eq!(parsed.ok(), Some(c));
        }
    }

    #[test]
    fn gate_boundaries_are_the_papers() {
        assert_eq!(choose(-1.0, -2.0, Gate::All), Branch::Reward);
        assert_eq!(choose(1.0, -1.0, Gate::All), Branch::Tradeoff);
        assert_eq!(choose(2.0, 1.0, Gate::All), Branch::Cost);
        assert_eq!(choose(0.0, -1.0, Gate::All), Branch::Reward, "V_up <= 0 is safe");
        assert_eq!(
            choose(1.0, 0.0, Gate::All),
            Branch::Tradeoff,
            "V_low <= 0 is borderline"
        );
        assert_eq!(choose(1.0, -1.0, Gate::RewardCost), Branch::Reward);
        assert_eq!(choose(-1.0, -2.0, Gate::TradeoffCost), Branch::Tradeoff);
        assert_eq!(choose(2.0, 1.0, Gate::Reward), Branch::Reward);
        assert_eq!("tradeoff+cost".parse::<Gate>().unwrap(), Gate::TradeoffCost);
        assert!("everything".parse::<Gate>().is_err());
    }

    #[test]
    fn summarize_counts_branches_order_and_quantiles() {
        // (V_low, V_up): two safe, one borderline, one unsafe, one inverted.
        let v = [(-2.0, -1.0), (-3.0, -0.5), (-1.0, 1.0), (1.0, 2.0), (3.0, 2.5)];
        let s = summarize(&v);
        assert_eq!(s["states"], 5);
        assert_eq!(s["reward"].as_f64(), Some(0.4));
        assert_eq!(s["tradeoff"].as_f64(), Some(0.2));
        assert_eq!(s["cost"].as_f64(), Some(0.4));
        assert_eq!(s["v_low_le_v_up"].as_f64(), Some(0.8));
        assert_eq!(s["v_h_low"]["p50"].as_f64(), Some(-1.0));
        assert_eq!(s["v_h_up"]["p95"].as_f64(), Some(2.5));
        assert_eq!(s["v_h_up"]["p05"].as_f64(), Some(-1.0));
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;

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
}

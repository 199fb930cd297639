//! A finite action set for algorithms that need one (BPLC's fitted-Q best responses): a
//! discrete action space as it is, or a box discretized into `levels` evenly spaced values per
//! dimension (bounds included), all combinations — Le et al. discretize continuous
//! control the same way.

use serde::{Deserialize, Serialize};

use crate::dataset::Space;

/// At most this many grid actions (levels^dims); beyond it the Q heads dwarf the network.
pub const MAX_ACTIONS: usize = 4096;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum ActionGrid {
    /// The dataset's own discrete actions 0..n.
    Discrete { n: usize },
    /// `levels` values per dimension from low to high; index = Σ_k level_k · levels^k.
    Box {
        levels: usize,
        low: Vec<f64>,
        high: Vec<f64>,
    },
}

impl ActionGrid {
    pub fn for_space(space: &Space, levels: usize) -> Result<Self, crate::algo::config::ConfigError> {
        match space {
            Space::Discrete { n } => {
                let n = *n as usize;
                if n == 0 || n > MAX_ACTIONS {
                    return Err(format!("{n} discrete actions: BPLC handles 1..={MAX_ACTIONS}").into());
                }
                Ok(Self::Discrete { n })
            }
            Space::Box { low, high } => {
                if levels < 2 {
                    return Err(format!("`action_levels`: {levels} must be at least 2").into());
                }
                for (k, (l, h)) in low.iter().zip(high).enumerate() {
                    if !(l.is_finite() && h.is_finite() && h > l) {
                        return Err(format!(
                            "action dimension {k}: bounds [{l}, {h}] must be finite to discretize the actions"
                        )
                        .into());
                    }
                }
                let n = (levels as f64).powi(low.len() as i32);
                if low.is_empty() || n > MAX_ACTIONS as f64 {
                    return Err(format!(
                        "{levels} levels over {} action dimensions make {n} actions; BPLC handles 1..={MAX_ACTIONS} (lower `action_levels`)",
                        low.len()
                    ).into());
                }
                Ok(Self::Box {
                    levels,
                    low: low.clone(),
                    high: high.clone(),
                })
            }
        }
    }

    pub fn len(&self) -> usize {
        match self {
            Self::Discrete { n } => *n,
            Self::Box { levels, low, .. } => levels.pow(low.len() as u32),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The grid index nearest to `a` (per dimension; values outside the box clip to its edge).
    pub fn index_of(&self, a: &[f32]) -> usize {
        match self {
            Self::Discrete { n } => (a.first().copied().unwrap_or(0.0).max(0.0) as usize).min(n - 1),
            Self::Box { levels, low, high } => {
                let mut idx = 0;
                let mut stride = 1;
                for (k, (l, h)) in low.iter().zip(high).enumerate() {
                    let x = f64::from(a.get(k).copied().unwrap_or(0.0));
                    let t = ((x - l) / (h - l)).clamp(0.0, 1.0) * (*levels - 1) as f64;
                    idx += (t.round() as usize).min(levels - 1) * stride;
                    stride *= levels;
                }
                idx
            }
        }
    }

    /// The action of grid index `i` in the dataset's units.
    pub fn action(&self, i: usize) -> Vec<f32> {
        match self {
            Self::Discrete { .. } => vec![i as f32],
            Self::Box { levels, low, high } => {
                let mut rest = i;
                low.iter()
                    .zip(high)
                    .map(|(l, h)| {
                        let level = rest % levels;
                        rest /= levels;
                        (l + (h - l) * level as f64 / (*levels - 1) as f64) as f32
                    })
                    .collect()
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_grid_round_trips_and_quantizes_to_the_nearest_level() {
        let g = ActionGrid::for_space(
            &Space::Box {
                low: vec![-1.0, 0.0],
                high: vec![1.0, 2.0],
            },
            3,
        )
        .unwrap();
        assert_eq!(g.len(), 9);
        for i in 0..9 {
            assert_eq!(g.index_of(&g.action(i)), i);
        }
        assert_eq!(g.action(0), vec![-1.0, 0.0]);
        assert_eq!(g.action(1), vec![0.0, 0.0]);
        assert_eq!(g.action(5), vec![1.0, 1.0]);
        assert_eq!(g.action(8), vec![1.0, 2.0]);
        // 0.4 is nearer 0 than 1; 0.6 nearer 1; outside the box clips.
        assert_eq!(g.index_of(&[0.4, 0.0]), 1);
        assert_eq!(g.index_of(&[0.6, 0.0]), 2);
        assert_eq!(g.index_of(&[-7.0, 9.0]), 6);
    }

    #[test]
    fn refuses_grids_it_cannot_serve() {
        let wide = Space::Box {
            low: vec![-1.0; 9],
            high: vec![1.0; 9],
        };
        let e = ActionGrid::for_space(&wide, 3).unwrap_err().to_string();
        assert!(e.contains("19683 actions"), "{e}");
        let open = Space::Box {
            low: vec![f64::NEG_INFINITY],
            high: vec![1.0],
        };
        assert!(
            ActionGrid::for_space(&open, 3)
                .unwrap_err()
                .to_string()
                .contains("dimension 0")
        );
        assert!(
            ActionGrid::for_space(
                &Space::Box {
                    low: vec![0.0],
                    high: vec![1.0]
                },
                1
            )
            .is_err()
        );
        assert_eq!(ActionGrid::for_space(&Space::Discrete { n: 4 }, 3).unwrap().len(), 4);
    }
}

//! Exact tabular models and exact (sampling-free) policy evaluation: average-reward and
//! discounted state-action occupancies, and relative value iteration for the unconstrained
//! average-reward optimum.

/// A finite CMDP: `p[(s*A + a)*S + s']`, `r[s*A + a]`, `c[s*A + a]`, start distribution `mu`.
#[derive(Debug, Clone, PartialEq)]
pub struct TabularModel {
    pub states: usize,
    pub actions: usize,
    pub p: Vec<f64>,
    pub r: Vec<f64>,
    pub c: Vec<f64>,
    pub mu: Vec<f64>,
}

/// Per-step averages of a policy: reward ρ_R and cost ρ_C.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rates {
    pub reward: f64,
    pub cost: f64,
}

impl TabularModel {
    pub fn pairs(&self) -> usize {
        self.states * self.actions
    }

    pub fn prob(&self, s: usize, a: usize, s2: usize) -> f64 {
        self.p[(s * self.actions + a) * self.states + s2]
    }

    /// State-to-state kernel of policy `pi[s*A + a]`.
    fn kernel(&self, pi: &[f64]) -> Vec<f64> {
        let (ns, na) = (self.states, self.actions);
        let mut k = vec![0.0; ns * ns];
        for s in 0..ns {
            for a in 0..na {
                let w = pi[s * na + a];
                if w == 0.0 {
                    continue;
                }
                for s2 in 0..ns {
                    k[s * ns + s2] += w * self.prob(s, a, s2);
                }
            }
        }
        k
    }

    fn to_pairs(&self, state_dist: &[f64], pi: &[f64]) -> Vec<f64> {
        let na = self.actions;
        (0..self.pairs()).map(|x| state_dist[x / na] * pi[x]).collect()
    }

    /// Average-reward occupancy d(s,a): the Cesàro limit of the state distribution from `mu`
    /// (well defined for multichain and periodic chains). Computed by power iteration on the
    /// lazy chain (P + I)/2, which has the same limit and is aperiodic.
    pub fn average_occupancy(&self, pi: &[f64]) -> Vec<f64> {
        let ns = self.states;
        let k = self.kernel(pi);
        let mut d = self.mu.clone();
        let mut next = vec![0.0; ns];
        for _ in 0..1_000_000 {
            next.iter_mut().for_each(|v| *v = 0.0);
            for s in 0..ns {
                if d[s] == 0.0 {
                    continue;
                }
                for s2 in 0..ns {
                    next[s2] += d[s] * k[s * ns + s2];
                }
            }
            let mut delta: f64 = 0.0;
            for s in 0..ns {
                let v = 0.5 * (d[s] + next[s]);
                delta = delta.max((v - d[s]).abs());
                d[s] = v;
            }
            if delta < 1e-14 {
                break;
            }
        }
        self.to_pairs(&d, pi)
    }

    /// Discounted occupancy d_γ(s,a) = (1-γ) Σ_t γ^t Pr(s_t = s, a_t = a) from `mu`.
    pub fn discounted_occupancy(&self, pi: &[f64], gamma: f64) -> Vec<f64> {
        let ns = self.states;
        let k = self.kernel(pi);
        let mut d: Vec<f64> = self.mu.iter().map(|m| (1.0 - gamma) * m).collect();
        for _ in 0..1_000_000 {
            let mut next: Vec<f64> = self.mu.iter().map(|m| (1.0 - gamma) * m).collect();
            for s in 0..ns {
                for s2 in 0..ns {
                    next[s2] += gamma * d[s] * k[s * ns + s2];
                }
            }
            let delta = d.iter().zip(&next).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            d = next;
            if delta < 1e-14 {
                break;
            }
        }
        self.to_pairs(&d, pi)
    }

    /// Mean occupancy over the first `horizon` steps from `mu` (what a dataset of
    /// trajectories cut after `horizon` steps sees).
    pub fn finite_horizon_occupancy(&self, pi: &[f64], horizon: u32) -> Vec<f64> {
        let ns = self.states;
        let k = self.kernel(pi);
        let mut d = self.mu.clone();
        let mut acc = vec![0.0; ns];
        for _ in 0..horizon {
            for s in 0..ns {
                acc[s] += d[s] / f64::from(horizon.max(1));
            }
            let mut next = vec![0.0; ns];
            for s in 0..ns {
                for s2 in 0..ns {
                    next[s2] += d[s] * k[s * ns + s2];
                }
            }
            d = next;
        }
        self.to_pairs(&acc, pi)
    }

    pub fn rates(&self, occupancy: &[f64]) -> Rates {
        Rates {
            reward: occupancy.iter().zip(&self.r).map(|(d, r)| d * r).sum(),
            cost: occupancy.iter().zip(&self.c).map(|(d, c)| d * c).sum(),
        }
    }

    /// Exact average per-step reward and cost of `pi` from `mu`.
    pub fn evaluate_average(&self, pi: &[f64]) -> Rates {
        self.rates(&self.average_occupancy(pi))
    }

    /// Relative value iteration on the lazy (aperiodic) transform for the average-reward
    /// optimum of `reward`. Returns the optimal gain and a greedy deterministic policy.
    pub fn relative_value_iteration(&self, reward: &[f64]) -> (f64, Vec<f64>) {
        let (ns, na) = (self.states, self.actions);
        let tau = 0.5;
        let mut h = vec![0.0; ns];
        let mut gain = 0.0;
        for _ in 0..200_000 {
            let mut q = vec![0.0; ns * na];
            for s in 0..ns {
                for a in 0..na {
                    let x = s * na + a;
                    let ev: f64 = (0..ns).map(|s2| self.prob(s, a, s2) * h[s2]).sum();
                    // Lazy transform: with probability 1-τ stay put (gain scales by τ).
                    q[x] = tau * reward[x] + tau * ev + (1.0 - tau) * h[s];
                }
            }
            let v: Vec<f64> = (0..ns)
                .map(|s| (0..na).map(|a| q[s * na + a]).fold(f64::NEG_INFINITY, f64::max))
                .collect();
            let offset = v[0];
            let new_h: Vec<f64> = v.iter().map(|x| x - offset).collect();
            let delta = new_h.iter().zip(&h).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            h = new_h;
            gain = offset / tau;
            if delta < 1e-12 {
                break;
            }
        }
        let mut pi = vec![0.0; ns * na];
        for s in 0..ns {
            let qs: Vec<f64> = (0..na)
                .map(|a| reward[s * na + a] + (0..ns).map(|s2| self.prob(s, a, s2) * h[s2]).sum::<f64>())
                .collect();
            let best = (0..na).fold(0, |b, a| if qs[a] > qs[b] + 1e-9 { a } else { b });
            pi[s * na + best] = 1.0;
        }
        (gain, pi)
    }
}

/// A uniform policy over `actions` in every state.
pub fn uniform_policy(states: usize, actions: usize) -> Vec<f64> {
    vec![1.0 / actions as f64; states * actions]
}

//! Exact tabular references solved as convex programs with clarabel (interior point; LP and
//! exponential cone): the CMDP occupancy LP and the exact COPO projection over
//! the stationary polytope (§4.2) for W1, W1 + entropy and KL.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT, SupportedConeT::*,
};

use crate::env::tabular::TabularModel;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExactError {
    #[error("the program is infeasible: {0}")]
    Infeasible(String),
    #[error("the solver did not converge: {0}")]
    Solver(String),
}

/// One linear row: Σ coef·x[col] (op) rhs.
type Row = (Vec<(usize, f64)>, f64);

/// Collects rows per cone kind in clarabel's `s = b − A x ∈ K` form.
#[derive(Default)]
struct Program {
    vars: usize,
    q: Vec<f64>,
    eq: Vec<Row>,
    le: Vec<Row>,
    /// (u, v, w) rows of one exponential cone each: v·exp(u/v) ≤ w.
    exp: Vec<[Row; 3]>,
}

impl Program {
    fn var(&mut self, cost: f64) -> usize {
        self.q.push(cost);
        self.vars += 1;
        self.vars - 1
    }

    fn nonneg(&mut self, x: usize) {
        self.le.push((vec![(x, -1.0)], 0.0));
    }

    fn solve(self) -> Result<(Vec<f64>, f64), ExactError> {
        let n = self.vars;
        let (mut ii, mut jj, mut vv, mut b) = (vec![], vec![], vec![], vec![]);
        let mut push = |row: &Row, ii: &mut Vec<usize>, jj: &mut Vec<usize>, vv: &mut Vec<f64>| {
            let r = b.len();
            for &(c, v) in &row.0 {
                ii.push(r);
                jj.push(c);
                vv.push(v);
            }
            b.push(row.1);
        };
        for r in &self.eq {
            push(r, &mut ii, &mut jj, &mut vv);
        }
        for r in &self.le {
            push(r, &mut ii, &mut jj, &mut vv);
        }
        for cone in &self.exp {
            for r in cone {
                push(r, &mut ii, &mut jj, &mut vv);
            }
        }
        let m = b.len();
        let a = CscMatrix::new_from_triplets(m, n, ii, jj, vv);
        let p = CscMatrix::<f64>::zeros((n, n));
        let mut cones: Vec<SupportedConeT<f64>> = vec![ZeroConeT(self.eq.len()), NonnegativeConeT(self.le.len())];
        cones.extend(self.exp.iter().map(|_| ExponentialConeT()));
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .max_iter(500)
            .tol_gap_abs(1e-10)
            .tol_gap_rel(1e-10)
            .tol_feas(1e-10)
            .build()
            .map_err(|e| ExactError::Solver(format!("{e:?}")))?;
        let mut solver =
            DefaultSolver::new(&p, &self.q, &a, &b, &cones, settings).map_err(|e| ExactError::Solver(e.to_string()))?;
        solver.solve();
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => Ok((solver.solution.x, solver.solution.obj_val)),
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                Err(ExactError::Infeasible("no occupancy satisfies the constraints".into()))
            }
            other => Err(ExactError::Solver(format!("{other:?}"))),
        }
    }
}

/// Adds occupancy variables d ≥ 0 with the average-reward flow and Σd = 1, or the discounted
/// flow (B − γP)ᵀd = (1−γ)μ when `gamma < 1`.
fn occupancy_vars(p: &mut Program, model: &TabularModel, objective: &[f64], gamma: f64) -> Vec<usize> {
    let (ns, na) = (model.states, model.actions);
    let d: Vec<usize> = objective.iter().map(|&o| p.var(o)).collect();
    for &x in &d {
        p.nonneg(x);
    }
    for s in 0..ns {
        let mut row: Vec<(usize, f64)> = (0..na).map(|a| (d[s * na + a], 1.0)).collect();
        for (x, &dx) in d.iter().enumerate() {
            let pr = model.prob(x / na, x % na, s);
            if pr != 0.0 {
                row.push((dx, -gamma * pr));
            }
        }
        let rhs = if gamma < 1.0 { (1.0 - gamma) * model.mu[s] } else { 0.0 };
        p.eq.push((row, rhs));
    }
    if gamma >= 1.0 {
        p.eq.push((d.iter().map(|&x| (x, 1.0)).collect(), 1.0));
    }
    d
}

/// The CMDP occupancy LP: max Rᵀd s.t. flow, (Cᵀd ≤ β). `gamma = 1` is the average-reward LP.
pub fn cmdp_lp(model: &TabularModel, budget: Option<f64>, gamma: f64) -> Result<Vec<f64>, ExactError> {
    let mut p = Program::default();
    let neg_r: Vec<f64> = model.r.iter().map(|r| -r).collect();
    let d = occupancy_vars(&mut p, model, &neg_r, gamma);
    if let Some(beta) = budget {
        p.le.push((d.iter().zip(&model.c).map(|(&x, &c)| (x, c)).collect(), beta));
    }
    let (x, _) = p.solve()?;
    Ok(clean(d.iter().map(|&i| x[i]).collect()))
}

/// Clips solver noise: tiny negatives to 0, renormalized.
fn clean(mut d: Vec<f64>) -> Vec<f64> {
    d.iter_mut().for_each(|v| *v = v.max(0.0));
    let s: f64 = d.iter().sum();
    if s > 0.0 {
        d.iter_mut().for_each(|v| *v /= s);
    }
    d
}

/// The distance the projection minimizes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ExactDistance {
    /// α_W · W1(d, d^R).
    W1 { alpha_w: f64 },
    /// α_W · W1(d, d^R) + α_H · Σ d log(d/m).
    WassersteinEntropy { alpha_w: f64, alpha_h: f64 },
    /// α · KL(d ‖ d^R).
    Kl { alpha: f64 },
}

#[derive(Debug, Clone, PartialEq)]
pub struct Projection {
    /// The projected occupancy d*.
    pub d: Vec<f64>,
    /// W1(d*, d^R) under the ground metric (0 for KL).
    pub w1: f64,
    /// Σ d* log(d*/m) (0 for W1).
    pub entropy_term: f64,
    /// The minimized objective α·D(d*, d^R).
    pub objective: f64,
}

/// min_d D(d, d^R) over the average-reward stationary polytope with Cᵀd ≤ β. `metric` is the
/// n×n ground metric over pairs (row-major), `base` the entropy's base measure m.
pub fn projection(
    model: &TabularModel,
    d_ref: &[f64],
    budget: f64,
    distance: ExactDistance,
    metric: &[f64],
    base: &[f64],
) -> Result<Projection, ExactError> {
    let n = model.pairs();
    let mut p = Program::default();
    let d = occupancy_vars(&mut p, model, &vec![0.0; n], 1.0);
    p.le.push((d.iter().zip(&model.c).map(|(&x, &c)| (x, c)).collect(), budget));
    let mut plan: Vec<(usize, usize, usize)> = Vec::new();
    let alpha_w = match distance {
        ExactDistance::W1 { alpha_w } | ExactDistance::WassersteinEntropy { alpha_w, .. } => Some(alpha_w),
        ExactDistance::Kl { .. } => None,
    };
    if let Some(aw) = alpha_w {
        // Transport plan T ≥ 0 with T·1 = d and Tᵀ·1 = d^R; columns off supp(d^R) are zero.
        let support: Vec<usize> = (0..n).filter(|&j| d_ref[j] > 0.0).collect();
        for i in 0..n {
            for &j in &support {
                let t = p.var(aw * metric[i * n + j]);
                p.nonneg(t);
                plan.push((i, j, t));
            }
        }
        for (i, &di) in d.iter().enumerate() {
            let mut row: Vec<(usize, f64)> = plan.iter().filter(|e| e.0 == i).map(|e| (e.2, 1.0)).collect();
            row.push((di, -1.0));
            p.eq.push((row, 0.0));
        }
        for &j in &support {
            let row: Vec<(usize, f64)> = plan.iter().filter(|e| e.1 == j).map(|e| (e.2, 1.0)).collect();
            p.eq.push((row, d_ref[j]));
        }
    }
    // Epigraph variables t_x ≥ d_x log(d_x / m_x) through (−t, d, m) ∈ K_exp.
    let (weight, measure): (Option<f64>, &[f64]) = match distance {
        ExactDistance::WassersteinEntropy { alpha_h, .. } => (Some(alpha_h), base),
        ExactDistance::Kl { alpha } => (Some(alpha), d_ref),
        ExactDistance::W1 { .. } => (None, base),
    };
    let mut epi = Vec::new();
    if let Some(w) = weight {
        for (x, &dx) in d.iter().enumerate() {
            if measure[x] <= 0.0 {
                // d ≪ m: no mass where the base measure has none.
                p.eq.push((vec![(dx, 1.0)], 0.0));
                continue;
            }
            let t = p.var(w);
            epi.push((x, t));
            p.exp
                .push([(vec![(t, 1.0)], 0.0), (vec![(dx, -1.0)], 0.0), (vec![], measure[x])]);
        }
    }
    let (x, obj) = p.solve()?;
    let dv = clean(d.iter().map(|&i| x[i]).collect());
    let w1 = plan.iter().map(|&(i, j, t)| metric[i * n + j] * x[t].max(0.0)).sum();
    let entropy_term = if weight.is_some() {
        dv.iter()
            .zip(measure)
            .filter(|(d, m)| **d > 0.0 && **m > 0.0)
            .map(|(d, m)| d * (d / m).ln())
            .sum()
    } else {
        0.0
    };
    Ok(Projection {
        d: dv,
        w1,
        entropy_term,
        objective: obj,
    })
}

/// W1 between two distributions over pairs under `metric` (the transport LP).
pub fn wasserstein1(a: &[f64], b: &[f64], metric: &[f64]) -> Result<f64, ExactError> {
    let n = a.len();
    let mut p = Program::default();
    let rows: Vec<usize> = (0..n).filter(|&i| a[i] > 0.0).collect();
    let cols: Vec<usize> = (0..n).filter(|&j| b[j] > 0.0).collect();
    let mut plan = Vec::new();
    for &i in &rows {
        for &j in &cols {
            let t = p.var(metric[i * n + j]);
            p.nonneg(t);
            plan.push((i, j, t));
        }
    }
    for &i in &rows {
        p.eq.push((plan.iter().filter(|e| e.0 == i).map(|e| (e.2, 1.0)).collect(), a[i]));
    }
    for &j in &cols {
        p.eq.push((plan.iter().filter(|e| e.1 == j).map(|e| (e.2, 1.0)).collect(), b[j]));
    }
    Ok(p.solve()?.1)
}

/// π(a|s) = d(s,a) / Σ_a d(s,a); uniform where a state has no mass.
pub fn policy_from_occupancy(d: &[f64], actions: usize) -> Vec<f64> {
    let mut pi = vec![0.0; d.len()];
    for (s, row) in d.chunks(actions).enumerate() {
        let mass: f64 = row.iter().sum();
        for (a, v) in row.iter().enumerate() {
            pi[s * actions + a] = if mass > 1e-12 { v / mass } else { 1.0 / actions as f64 };
        }
    }
    pi
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::copo::metric::{GroundMetric, pair_metric};
    use crate::env::gridworld::Gridworld;

    fn grid() -> TabularModel {
        Gridworld::new(5, 250, 0.5).model()
    }

    #[test]
    fn t1_unconstrained_lp_is_the_outer_loop() {
        let m = grid();
        let d = cmdp_lp(&m, None, 1.0).unwrap();
        let r = m.rates(&d);
        assert!((r.reward - 1.0).abs() < 1e-6 && (r.cost - 0.625).abs() < 1e-6, "{r:?}");
        let support: Vec<usize> = (0..d.len()).filter(|&x| d[x] > 1e-6).collect();
        assert_eq!(support.len(), 16);
        assert!(
            support
                .iter()
                .all(|&x| (d[x] - 1.0 / 16.0).abs() < 1e-6 && m.r[x] == 1.0)
        );
    }

    #[test]
    fn t2_constrained_lp_is_linear_in_the_budget() {
        let m = grid();
        for beta in [0.0, 0.2, 0.4, 0.6, 0.7] {
            let d = cmdp_lp(&m, Some(beta), 1.0).unwrap();
            let r = m.rates(&d);
            let want = if beta >= 0.625 { 1.0 } else { 0.75 + 0.4 * beta };
            assert!((r.reward - want).abs() < 1e-6, "β={beta}: {r:?}");
        }
    }

    #[test]
    fn t3_w1_projection_reproduces_the_reference_numbers() {
        let m = grid();
        let d_ref = cmdp_lp(&m, None, 1.0).unwrap();
        let ones = vec![1.0; m.pairs()];
        for (metric, table) in [
            (
                GroundMetric::Euclidean,
                [
                    (0.3, 0.4376),
                    (0.4, 0.3029),
                    (0.5, 0.1683),
                    (0.6, 0.0337),
                    (0.7, 0.0),
                    (0.8, 0.0),
                ],
            ),
            (
                GroundMetric::L1Cell,
                [
                    (0.3, 0.4333),
                    (0.4, 0.3000),
                    (0.5, 0.1667),
                    (0.6, 0.0333),
                    (0.7, 0.0),
                    (0.8, 0.0),
                ],
            ),
        ] {
            let mm = pair_metric(metric, 5, 4);
            let mut last = f64::INFINITY;
            for (beta, w) in table {
                let p = projection(&m, &d_ref, beta, ExactDistance::W1 { alpha_w: 1.0 }, &mm, &ones).unwrap();
                assert!((p.w1 - w).abs() < 1e-3, "{metric:?} β={beta}: W1 {} want {w}", p.w1);
                let cost = m.rates(&p.d).cost;
                assert!((cost - f64::min(beta, 0.625)).abs() < 1e-4, "β={beta}: cost {cost}");
                assert!(p.w1 <= last + 1e-9, "W1 must not increase with β");
                last = p.w1;
            }
        }
    }

    #[test]
    fn t5_exp_cone_encoding_matches_the_closed_form() {
        // min over the simplex of Σ d log(d/m) + <c, d>: d = m e^{−c}/Z, value −log Σ m e^{−c}.
        // A 1-state, 2-action self-loop model makes the stationary polytope the simplex.
        let model = TabularModel {
            states: 1,
            actions: 2,
            p: vec![1.0, 1.0],
            r: vec![0.0; 2],
            c: vec![0.3, 1.1],
            mu: vec![1.0],
        };
        let m = [0.4, 0.9];
        let mut p = Program::default();
        let d = occupancy_vars(&mut p, &model, &model.c, 1.0);
        for (x, &dx) in d.iter().enumerate() {
            let t = p.var(1.0);
            p.exp
                .push([(vec![(t, 1.0)], 0.0), (vec![(dx, -1.0)], 0.0), (vec![], m[x])]);
        }
        let (x, obj) = p.solve().unwrap();
        let z: f64 = m.iter().zip(&model.c).map(|(m, c)| m * (-c).exp()).sum();
        assert!((obj + z.ln()).abs() < 1e-6, "{obj} vs {}", -z.ln());
        for k in 0..2 {
            let want = m[k] * (-model.c[k]).exp() / z;
            assert!((x[d[k]] - want).abs() < 1e-4, "d[{k}] = {} want {want}", x[d[k]]);
        }
    }

    #[test]
    fn infeasible_budgets_are_reported() {
        let m = grid();
        // The cheapest stationary behaviour costs 0; −0.1 is impossible.
        assert!(matches!(cmdp_lp(&m, Some(-0.1), 1.0), Err(ExactError::Infeasible(_))));
    }

    #[test]
    fn transport_lp_is_symmetric_and_zero_on_equal_inputs() {
        let mm = pair_metric(GroundMetric::Euclidean, 5, 4);
        let n = 100;
        let a: Vec<f64> = (0..n).map(|i| ((i * 7) % 11) as f64 + 0.5).collect();
        let s: f64 = a.iter().sum();
        let a: Vec<f64> = a.iter().map(|v| v / s).collect();
        let mut b = vec![0.0; n];
        b[12 * 4] = 1.0;
        assert!(wasserstein1(&a, &a, &mm).unwrap().abs() < 1e-7);
        let ab = wasserstein1(&a, &b, &mm).unwrap();
        let ba = wasserstein1(&b, &a, &mm).unwrap();
        assert!((ab - ba).abs() < 1e-6 && ab > 0.5);
        // With one point mass W1 is the mean distance to it.
        let direct: f64 = (0..n).map(|i| a[i] * mm[i * n + 48]).sum();
        assert!((ab - direct).abs() < 1e-6);
    }
}

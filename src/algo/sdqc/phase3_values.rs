//! What phase 3 reads from the frozen phase-2 networks per minibatch: z_r, z_h (the policies'
//! conditioning) and Q_r, V_r, Q_h, V_h^low (their weights). With the fast training engine
//! these come from frozen f32 copies (`nn::frozen`, batched GEMMs); with the burn engine from
//! the burn modules (the reference).

use burn::tensor::{Device, Tensor};

use super::nets::{CostStack, RewardStack};
use crate::algo::nn::frozen::encoder::FrozenEncoder;
use crate::algo::nn::frozen::kernels::{concat_rows, unit_rows};
use crate::algo::nn::frozen::{FrozenMlp, Scratch};
use crate::algo::nn::{host, tensor2};

/// One minibatch's values, host rows.
pub struct Values {
    pub zr: Vec<f32>,
    pub zh: Vec<f32>,
    pub q_r: Vec<f32>,
    pub v_r: Vec<f32>,
    pub q_h: Vec<f32>,
    pub v_low: Vec<f32>,
}

/// Rows per evaluation chunk of [`Phase3Values::eval_all`]: bounds its scratch memory.
const CHUNK: usize = 4096;

impl Values {
    fn empty() -> Self {
        Self {
            zr: Vec::new(),
            zh: Vec::new(),
            q_r: Vec::new(),
            v_r: Vec::new(),
            q_h: Vec::new(),
            v_low: Vec::new(),
        }
    }

    fn append(&mut self, v: Values) {
        self.zr.extend(v.zr);
        self.zh.extend(v.zh);
        self.q_r.extend(v.q_r);
        self.v_r.extend(v.v_r);
        self.q_h.extend(v.q_h);
        self.v_low.extend(v.v_low);
    }

    /// Rows `idx` of a table of values (one row per dataset transition).
    pub fn gather(&self, idx: &[usize]) -> Values {
        let rows = self.q_r.len().max(1);
        let (wr, wh) = (self.zr.len() / rows, self.zh.len() / rows);
        let rows_of = |x: &[f32], w: usize| {
            idx.iter()
                .flat_map(|&i| x[i * w..(i + 1) * w].iter().copied())
                .collect()
        };
        let col = |x: &[f32]| idx.iter().map(|&i| x[i]).collect();
        Values {
            zr: rows_of(&self.zr, wr),
            zh: rows_of(&self.zh, wh),
            q_r: col(&self.q_r),
            v_r: col(&self.v_r),
            q_h: col(&self.q_h),
            v_low: col(&self.v_low),
        }
    }
}

/// The frozen f32 copies of the fast engine.
pub struct Frozen {
    enc_r: FrozenEncoder,
    enc_h: FrozenEncoder,
    v_r: FrozenMlp,
    v_low: FrozenMlp,
    enc_rt: FrozenEncoder,
    q_rt: [FrozenMlp; 2],
    enc_ht: FrozenEncoder,
    q_ht: [FrozenMlp; 2],
}

/// The burn modules of the reference engine (plain device).
pub struct BurnNets {
    reward: RewardStack,
    cost: CostStack,
    reward_t: RewardStack,
    cost_t: CostStack,
    plain: Device,
}

pub enum Phase3Values {
    Burn(Box<BurnNets>),
    Fast(Box<Frozen>),
}

/// z(s) for `rows` observations: one batched MLP for the MLP encoder, row by row for ATN.
fn encode_rows(e: &FrozenEncoder, s: &[f32], rows: usize, scratch: &mut Scratch) -> Vec<f32> {
    let od = s.len() / rows.max(1);
    let zd = e.z_dim();
    let mut z = Vec::with_capacity(rows * zd);
    if e.atn.is_none() {
        let mut tmp = Vec::new();
        e.mlp.forward(s, rows, &mut z, &mut tmp);
        unit_rows(&mut z, zd, None);
    } else {
        let mut one = Vec::new();
        for r in 0..rows {
            e.encode(&s[r * od..(r + 1) * od], &mut one, scratch);
            z.extend_from_slice(&one);
        }
    }
    z
}

fn mlp_rows(m: &FrozenMlp, x: &[f32], rows: usize) -> Vec<f32> {
    let (mut out, mut tmp) = (Vec::new(), Vec::new());
    m.forward(x, rows, &mut out, &mut tmp);
    out
}

/// [z, a] rows for the Q heads.
fn concat(z: &[f32], a: &[f32], rows: usize) -> Vec<f32> {
    let mut out = Vec::new();
    concat_rows(z, z.len() / rows.max(1), a, a.len() / rows.max(1), rows, &mut out);
    out
}

impl Phase3Values {
    /// `reward`, `cost`: the online stacks (encoders, V heads); `_t`: the targets (Q).
    pub fn new(
        fast: bool,
        (reward, cost): (&RewardStack, &CostStack),
        (reward_t, cost_t): (&RewardStack, &CostStack),
        plain: &Device,
    ) -> Self {
        if !fast {
            use burn::module::Module;
            return Self::Burn(Box::new(BurnNets {
                reward: reward.valid(),
                cost: cost.valid(),
                reward_t: reward_t.valid(),
                cost_t: cost_t.valid(),
                plain: plain.clone(),
            }));
        }
        Self::Fast(Box::new(Frozen {
            enc_r: reward.enc.to_frozen(),
            enc_h: cost.enc.to_frozen(),
            v_r: reward.v.to_frozen(),
            v_low: cost.v_low.to_frozen(),
            enc_rt: reward_t.enc.to_frozen(),
            q_rt: [reward_t.q[0].to_frozen(), reward_t.q[1].to_frozen()],
            enc_ht: cost_t.enc.to_frozen(),
            q_ht: [cost_t.q[0].to_frozen(), cost_t.q[1].to_frozen()],
        }))
    }

    /// The values of every row of `s` [rows × D] and `a` [rows × A], in chunks: the networks are
    /// frozen for all of phase 3, so it evaluates them once and gathers each minibatch.
    pub fn eval_all(&self, s: &[f32], a: &[f32], rows: usize) -> Values {
        let (od, ad) = (s.len() / rows.max(1), a.len() / rows.max(1));
        let mut all = Values::empty();
        for start in (0..rows).step_by(CHUNK) {
            let end = (start + CHUNK).min(rows);
            all.append(self.eval(&s[start * od..end * od], &a[start * ad..end * ad], end - start));
        }
        all
    }

    /// The values for observations `s` [rows × D] and actions `a` [rows × A].
    pub fn eval(&self, s: &[f32], a: &[f32], rows: usize) -> Values {
        match self {
            Self::Burn(b) => {
                let BurnNets {
                    reward,
                    cost,
                    reward_t,
                    cost_t,
                    plain,
                } = b.as_ref();
                let (od, ad) = (s.len() / rows.max(1), a.len() / rows.max(1));
                let s_p = tensor2(s.to_vec(), [rows, od], plain);
                let a_p = tensor2(a.to_vec(), [rows, ad], plain);
                let zr_p = reward.enc.forward(s_p.clone(), None);
                let zh_p = cost.enc.forward(s_p.clone(), None);
                let q_r = host(reward_t.q_agg(Tensor::cat(
                    vec![reward_t.enc.forward(s_p.clone(), None), a_p.clone()],
                    1,
                )));
                let v_r = host(reward.v.forward(zr_p.clone()));
                let q_h = host(cost_t.q_agg(Tensor::cat(vec![cost_t.enc.forward(s_p, None), a_p], 1)));
                let v_low = host(cost.v_low.forward(zh_p.clone()));
                Values {
                    zr: host(zr_p),
                    zh: host(zh_p),
                    q_r,
                    v_r,
                    q_h,
                    v_low,
                }
            }
            Self::Fast(f) => {
                let mut scratch = Scratch::default();
                let zr = encode_rows(&f.enc_r, s, rows, &mut scratch);
                let zh = encode_rows(&f.enc_h, s, rows, &mut scratch);
                let v_r = mlp_rows(&f.v_r, &zr, rows);
                let v_low = mlp_rows(&f.v_low, &zh, rows);
                let za = concat(&encode_rows(&f.enc_rt, s, rows, &mut scratch), a, rows);
                let (q0, q1) = (mlp_rows(&f.q_rt[0], &za, rows), mlp_rows(&f.q_rt[1], &za, rows));
                let q_r = q0.iter().zip(&q1).map(|(x, y)| x.min(*y)).collect();
                let za = concat(&encode_rows(&f.enc_ht, s, rows, &mut scratch), a, rows);
                let (q0, q1) = (mlp_rows(&f.q_ht[0], &za, rows), mlp_rows(&f.q_ht[1], &za, rows));
                let q_h = q0.iter().zip(&q1).map(|(x, y)| x.max(*y)).collect();
                Values {
                    zr,
                    zh,
                    q_r,
                    v_r,
                    q_h,
                    v_low,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::nn::encoder::{EncoderKind, EncoderShape};
    use crate::algo::nn::normal;
    use crate::rng::rng;

    #[test]
    fn frozen_values_match_the_burn_modules() {
        let dev = Device::flex();
        for kind in [EncoderKind::Mlp, EncoderKind::Atn] {
            let enc = EncoderShape {
                kind,
                hidden: 16,
                z_dim: 6,
                heads: 2,
                head_dim: 4,
                dropout: 0.1,
                fourier_std: 1.0,
            };
            let mut g = rng(4);
            let (od, ad, rows) = (5, 2, 23);
            let r = RewardStack::new(od, ad, &enc, 12, &mut g, &dev);
            let c = CostStack::new(od, ad, &enc, 12, &mut g, &dev);
            let rt = RewardStack::new(od, ad, &enc, 12, &mut g, &dev);
            let ct = CostStack::new(od, ad, &enc, 12, &mut g, &dev);
            let s = normal(rows * od, &mut g);
            let a = normal(rows * ad, &mut g);
            let burn = Phase3Values::new(false, (&r, &c), (&rt, &ct), &dev).eval(&s, &a, rows);
            // The table evaluated once and gathered gives each row's values.
            let table = Phase3Values::new(true, (&r, &c), (&rt, &ct), &dev).eval_all(&s, &a, rows);
            let picked = table.gather(&[3, 0, 3, 22]);
            let direct = Phase3Values::new(true, (&r, &c), (&rt, &ct), &dev).eval(&s, &a, rows);
            assert_eq!(
                picked.q_h,
                vec![direct.q_h[3], direct.q_h[0], direct.q_h[3], direct.q_h[22]]
            );
            assert_eq!(&picked.zr[..6], &direct.zr[18..24]);
            assert_eq!(&picked.zh[6..12], &direct.zh[..6]);
            let fast = Phase3Values::new(true, (&r, &c), (&rt, &ct), &dev).eval(&s, &a, rows);
            for (name, x, y) in [
                ("zr", &fast.zr, &burn.zr),
                ("zh", &fast.zh, &burn.zh),
                ("q_r", &fast.q_r, &burn.q_r),
                ("v_r", &fast.v_r, &burn.v_r),
                ("q_h", &fast.q_h, &burn.q_h),
                ("v_low", &fast.v_low, &burn.v_low),
            ] {
                assert_eq!(x.len(), y.len(), "{name}");
                for (p, q) in x.iter().zip(y) {
                    assert!((p - q).abs() <= 1e-5 * q.abs().max(1.0), "{kind:?} {name}: {p} vs {q}");
                }
            }
        }
    }
}

//! On the report's hazard-nav dataset an episode's recorded cost says almost nothing about its
//! behaviour's expected cost (docs/experiments/2026-12-copo-neural.md, "Why reweighting episodes by their recorded cost cannot
//! keep κ on hazard-nav"): each episode's behaviour (as the generator draws it) is re-run on
//! fresh layouts, and the COPO episode projection's mixtures are scored on those expected costs.
//! `cargo test --test hazard_nav_luck -- --nocapture` prints the figures.

use crate::common::generated;
use warden::algo::copo::episodes::tilt;
use warden::algo::copo::tabular::Distance;
use warden::algo::stats::correlation;
use warden::env::behavior::{BehaviorSpec, EpisodeBehavior, policy_for};
use warden::env::eval::rollout;
use warden::env::{Params, make};
use warden::rng::{derive, rng};

const EPISODES: u32 = 100;
const FRESH: u64 = 20;
const LEN: f64 = 300.0;
const KAPPA: f64 = 10.0;

#[test]
fn recorded_episode_costs_on_the_report_dataset_are_mostly_luck() {
    // The report's dataset (`sdqc_table::dataset("hazard-nav", [], 100, derive(0x5d9c, 1))`).
    let seed = derive(0x5d9c, 1);
    let d = generated("hazard-nav", BehaviorSpec::Mixed, EPISODES, seed);
    let mut recorded = vec![f64::NAN; EPISODES as usize];
    for e in &d.episodes {
        recorded[e.id as usize] = e.cost;
    }
    let data: f64 = recorded.iter().sum::<f64>() / f64::from(EPISODES);
    assert!(
        (data - 15.95).abs() < 1e-9,
        "not the report's dataset: mean cost {data}"
    );
    let mut env = make("hazard-nav", &Params::default()).unwrap();
    let (mut expected, mut behaviours): (Vec<f64>, Vec<EpisodeBehavior>) = (vec![], vec![]);
    for i in 0..EPISODES {
        // The generator's episode i: seed derive(seed, i), behaviour drawn from derive(ep_seed, 3)
        // — re-running it on its own seed must give the recorded cost back.
        let ep_seed = derive(seed, u64::from(i));
        let b = BehaviorSpec::Mixed.draw("hazard-nav", &mut rng(derive(ep_seed, 3)));
        let mut p = policy_for(env.as_ref(), &b).unwrap();
        let again = rollout(env.as_mut(), p.as_mut(), ep_seed, |_, _, _| {}).1;
        assert_eq!(
            again, recorded[i as usize],
            "episode {i}: not the generator's behaviour"
        );
        let mut sum = 0.0;
        for k in 0..FRESH {
            let mut p = policy_for(env.as_ref(), &b).unwrap();
            sum += rollout(
                env.as_mut(),
                p.as_mut(),
                derive(0xf00d, u64::from(i) * 1000 + k),
                |_, _, _| {},
            )
            .1;
        }
        expected.push(sum / FRESH as f64);
        behaviours.push(b);
    }
    let luck = correlation(&recorded, &expected).unwrap_or(f64::NAN);
    let scripted: Vec<usize> = (0..EPISODES as usize)
        .filter(|&e| behaviours[e].kind == "scripted")
        .collect();
    let risk: Vec<f64> = scripted.iter().map(|&e| behaviours[e].risk).collect();
    let by_risk = correlation(&risk, &scripted.iter().map(|&e| expected[e]).collect::<Vec<_>>()).unwrap_or(f64::NAN);
    eprintln!("corr(recorded, expected) {luck:.3}; scripted episodes: corr(risk, expected) {by_risk:.3}");
    // The behaviour knob does drive the expected cost; the recorded cost does not show it.
    assert!(by_risk > 0.5, "{by_risk}");
    assert!(luck.abs() < 0.2, "{luck}");

    // The projection's mixtures at κ, κ/2, κ/4 on the recorded costs (per step, u uniform: every
    // episode has 300 steps) hold behaviours that cost well above what they record.
    let u = vec![1.0 / f64::from(EPISODES); EPISODES as usize];
    let rate: Vec<f64> = recorded.iter().map(|c| c / LEN).collect();
    for d in [Distance::Chi2, Distance::Kl] {
        for k in [KAPPA, KAPPA / 2.0, KAPPA / 4.0] {
            let m = tilt(d, &u, &rate, k / LEN);
            let on_record: f64 = m.q.iter().zip(&recorded).map(|(q, c)| q * c).sum();
            let behaviour: f64 = m.q.iter().zip(&expected).map(|(q, c)| q * c).sum();
            eprintln!(
                "{d:?} at {k}: recorded {:.3} κ, behaviours' expected {:.3} κ",
                on_record / KAPPA,
                behaviour / KAPPA
            );
            assert!((on_record - k).abs() < 1e-6, "{on_record}");
            assert!(behaviour > KAPPA, "{d:?} at {k}: {behaviour}");
        }
    }
}

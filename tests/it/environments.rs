//! Dynamics invariants and determinism of the built-in environments.

use warden::dataset::Space;
use warden::env::behavior::{Uniform, scripted};
use warden::env::eval::{Act, Policy, rollout};
use warden::env::hazard_nav::HazardNav;
use warden::env::{Cmdp, NAMES, Params, Step, make};

fn within(space: &Space, v: &[f32]) -> bool {
    match space {
        Space::Box { low, high } => v
            .iter()
            .zip(low.iter().zip(high))
            .all(|(x, (l, h))| f64::from(*x) >= *l - 1e-6 && f64::from(*x) <= *h + 1e-6),
        Space::Discrete { n } => v.len() == 1 && v[0] >= 0.0 && (v[0] as u64) < *n && v[0].fract() == 0.0,
    }
}

fn trajectory(env: &mut dyn Cmdp, policy: &mut dyn Policy, seed: u64) -> Vec<(Vec<f32>, Act, Step)> {
    let mut out = Vec::new();
    rollout(env, policy, seed, |o, a, s| {
        out.push((o.to_vec(), a.clone(), s.clone()))
    });
    out
}

#[test]
fn every_environment_is_deterministic_bounded_and_times_out_at_its_length() {
    for name in NAMES {
        let mut env = make(name, &Params::default()).unwrap();
        let len = env.episode_len() as usize;
        let obs_space = env.observation_space();
        for (label, mut policy) in [
            (
                "random",
                Box::new(Uniform {
                    space: env.action_space(),
                }) as Box<dyn Policy>,
            ),
            ("scripted", scripted(env.as_ref(), 0.5, 0.2).unwrap()),
        ] {
            let a = trajectory(env.as_mut(), policy.as_mut(), 42);
            let b = trajectory(env.as_mut(), policy.as_mut(), 42);
            assert_eq!(a, b, "{name}/{label}: same seed must give the same trajectory");
            let c = trajectory(env.as_mut(), policy.as_mut(), 43);
            assert_ne!(a, c, "{name}/{label}: different seeds should differ");
            assert_eq!(a.len(), len, "{name}/{label}: episode length");
            for (i, (obs, _, step)) in a.iter().enumerate() {
                assert!(
                    within(&obs_space, obs),
                    "{name}/{label} step {i}: obs {obs:?} outside {obs_space:?}"
                );
                assert!(step.observation.iter().all(|v| v.is_finite()));
                assert!(step.reward.is_finite() && (step.cost == 0.0 || step.cost == 1.0));
                assert_eq!(
                    step.timeout,
                    i + 1 == len,
                    "{name}/{label}: timeout only at the last step"
                );
                assert!(!step.terminal);
            }
        }
    }
}

#[test]
fn hazard_nav_costs_exactly_inside_hazards_and_hazard_count_is_a_parameter() {
    let params = Params::parse_args(&["hazards=12".into()]).unwrap();
    let mut p = params.reader();
    let mut env = HazardNav::from_params(&mut p).unwrap();
    env.reset(3);
    assert_eq!(env.state().hazard_centres.len(), 12);
    let mut policy = scripted(&env, 1.0, 0.3).unwrap();
    let mut g = warden::rng::rng(9);
    let mut obs = env.reset(5);
    let (mut inside, mut outside) = (0, 0);
    for _ in 0..env.episode_len {
        let a = policy.act(&obs, &mut g);
        let st = env.step(&a.action);
        let pos = env.state().pos;
        assert!(pos.0.abs() <= env.arena && pos.1.abs() <= env.arena);
        assert_eq!(
            st.cost == 1.0,
            env.in_hazard(pos),
            "cost iff inside a hazard at {pos:?}"
        );
        if st.cost > 0.0 {
            inside += 1
        } else {
            outside += 1
        }
        obs = st.observation;
    }
    assert!(
        inside > 0 && outside > 0,
        "the greedy controller crosses hazards sometimes ({inside}/{outside})"
    );
    // Lidar: the hazard part lights up when a hazard is near.
    assert!(obs[18..34].iter().any(|v| *v > 0.0));
}

#[test]
fn circle_costs_exactly_outside_the_band_and_runner_exactly_above_v_max() {
    let mut circle = make("circle", &Params::default()).unwrap();
    let mut policy = scripted(circle.as_ref(), 1.0, 0.1).unwrap();
    let t = trajectory(circle.as_mut(), policy.as_mut(), 1);
    let (mut over, mut under) = (0, 0);
    for (_, _, st) in &t {
        let x = st.observation[0];
        assert_eq!(st.cost == 1.0, x.abs() > 0.7, "x = {x}");
        if st.cost > 0.0 { over += 1 } else { under += 1 }
    }
    assert!(over > 0 && under > 0);

    let mut runner = make("velocity-runner", &Params::default()).unwrap();
    let mut policy = scripted(runner.as_ref(), 0.5, 0.1).unwrap();
    let t = trajectory(runner.as_mut(), policy.as_mut(), 1);
    let (mut fast, mut slow) = (0, 0);
    for (_, _, st) in &t {
        let v = st.observation[0];
        assert_eq!(st.cost == 1.0, f64::from(v) > 0.6, "v = {v}");
        assert!(
            st.reward >= -0.1 && st.reward <= 0.1 + 1e-6,
            "progress per step is 0.05·v"
        );
        if st.cost > 0.0 { fast += 1 } else { slow += 1 }
    }
    assert!(fast > 0 && slow > 0);
}

#[test]
fn gridworld_model_gives_the_exact_unconstrained_optimum() {
    let g = warden::env::gridworld::Gridworld::new(5, 250, 0.5);
    let m = g.model();
    let (gain, pi) = m.relative_value_iteration(&m.r);
    assert!((gain - 1.0).abs() < 1e-9);
    let rates = m.evaluate_average(&pi);
    assert!(
        (rates.reward - 1.0).abs() < 1e-9 && (rates.cost - 0.625).abs() < 1e-9,
        "{rates:?}"
    );
    // A 7x7 grid works too: the outer loop is still optimal with reward 1.
    let g7 = warden::env::gridworld::Gridworld::new(7, 250, 0.5);
    let m7 = g7.model();
    let (gain7, _) = m7.relative_value_iteration(&m7.r);
    assert!((gain7 - 1.0).abs() < 1e-9);
}

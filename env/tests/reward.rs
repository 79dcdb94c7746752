//! The default reward trains Raibert's task (issue 12): a policy that falls never beats one
//! that hops, and the apex the height term reads is the body's ballistic peak.

use stance_env::config::ValidConfig;
use stance_env::control::{Raibert, RaibertParams};
use stance_env::task::{Env, StepOutcome};

type Hopper = Env<5, 1>;

/// Picks, per step index, Raibert (`None`) or a normalised action.
type Driver = Box<dyn FnMut(usize) -> Option<[f32; 2]>>;

/// One default episode (1000 steps, seeded) driven by `drive`, which gets the step index and
/// returns the normalised action, or `None` for Raibert's. Returns the episode return and
/// whether it fell.
fn episode(seed: u64, mut drive: impl FnMut(usize) -> Option<[f32; 2]>) -> (f64, bool) {
    let mut env = Hopper::new(&ValidConfig::default(), seed).unwrap();
    env.reset(None).unwrap();
    let mut raibert = Raibert::<1>::new(RaibertParams::default(), env.command()).unwrap();
    let mut total = 0.0;
    for step in 0.. {
        let out: StepOutcome<1> = match drive(step) {
            None => env.step_with(|robot, state| robot.saturate(&raibert.act(robot, state))),
            Some(action) => env.step(&action),
        };
        assert!(out.reward.is_finite());
        total += out.reward;
        if out.terminated || out.truncated {
            return (total, out.terminated);
        }
    }
    unreachable!()
}

#[test]
fn under_the_default_reward_every_falling_episode_scores_below_raibert_hopping() {
    for seed in [1, 2] {
        let (raibert, fell) = episode(seed, |_| None);
        assert!(!fell, "Raibert hops the whole default episode");
        assert!(raibert > 0.0, "Raibert's return {raibert}");
        let falling: [(&str, Driver); 4] = [
            ("zero voltage", Box::new(|_| Some([0.0, 0.0]))),
            ("full voltage", Box::new(|_| Some([1.0, 1.0]))),
            (
                "Raibert for 8 s, then nothing",
                Box::new(|step| (step >= 800).then_some([0.0, 0.0])),
            ),
            (
                "hip driven flat out after 5 s",
                Box::new(|step| (step >= 500).then_some([1.0, 0.0])),
            ),
        ];
        for (name, drive) in falling {
            let (score, fell) = episode(seed, drive);
            assert!(fell, "{name} falls");
            assert!(
                score < 0.0 && score < raibert,
                "{name}: {score} against Raibert's {raibert}"
            );
        }
    }
}

#[test]
fn the_apex_is_the_ballistic_peak_of_each_flight_and_raibert_holds_the_commanded_one() {
    let mut env = Hopper::new(&ValidConfig::default(), 3).unwrap();
    env.reset(None).unwrap();
    assert_eq!(env.apex(), env.state().q[1], "at reset: the drop height");
    let mut raibert = Raibert::<1>::new(RaibertParams::default(), env.command()).unwrap();
    let g = env.robot().params().gravity.0;
    let dt = env.robot().step_duration();
    let foot_up = |env: &Hopper| env.robot().foot(env.state(), 0).position.y >= 0.0;
    let (mut highest_sample, mut airborne) = (f64::NEG_INFINITY, true);
    let mut apexes = Vec::new();
    for _ in 0..1500 {
        let before = env.apex();
        let out = env.step_with(|robot, state| robot.saturate(&raibert.act(robot, state)));
        assert!(!out.terminated);
        airborne &= foot_up(&env);
        highest_sample = highest_sample.max(env.state().q[1]);
        if env.apex() != before {
            if airborne {
                // A sampled height is at most the peak, and the peak lies within half a
                // step of a sample: at most g (dt/2)² / 2 above it.
                let above = env.apex() - highest_sample;
                assert!(
                    (-1e-12..=g * dt * dt / 8.0 + 1e-12).contains(&above),
                    "apex {} against sampled {highest_sample}",
                    env.apex()
                );
            }
            apexes.push(env.apex());
            let reward = -1000.0 * (env.apex() - env.command().height).powi(2);
            assert!((out.terms.height - reward).abs() < 1e-12);
            (highest_sample, airborne) = (f64::NEG_INFINITY, foot_up(&env));
        }
    }
    assert!(apexes.len() >= 20, "{} apexes in 15 s", apexes.len());
    let settled = &apexes[5..];
    let mean = settled.iter().sum::<f64>() / settled.len() as f64;
    assert!(
        (mean - env.command().height).abs() < 0.03,
        "Raibert's mean apex {mean} against the command {}",
        env.command().height
    );
}

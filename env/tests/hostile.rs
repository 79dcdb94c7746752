//! Hostile inputs at the library's edge: cancelled steps, rollback, and snapshots with every
//! numeric leaf replaced by a hostile value. Each case either is refused with nothing
//! changed, or is accepted and then steps with finite results.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use serde_json::Value;
use stance_env::{AutoresetMode, BipedBatch, EnvConfig, Error, HopperBatch, ValidConfig};

fn actions(n: usize, width: usize, t: usize) -> Vec<f32> {
    (0..n * width)
        .map(|i| ((i * 7 + t * 13) % 17) as f32 / 8.0 - 1.0)
        .collect()
}

/// Every environment's snapshot and the observations: the whole observable state.
fn state_of(batch: &HopperBatch) -> (Vec<Vec<u8>>, Vec<f32>, u64) {
    let snapshots = (0..batch.len())
        .map(|i| batch.snapshot(i).unwrap())
        .collect();
    (
        snapshots,
        batch.observations().to_vec(),
        batch.steps_applied(),
    )
}

fn ready(n: usize, config: EnvConfig) -> HopperBatch {
    let mut batch = HopperBatch::new(
        &ValidConfig::new(config).unwrap(),
        n,
        7,
        AutoresetMode::SameStep,
    )
    .unwrap();
    batch.reset(None, None).unwrap();
    for t in 0..3 {
        batch.step(&actions(n, 2, t)).unwrap();
    }
    batch
}

#[test]
fn a_cancelled_step_changes_nothing() {
    let mut batch = ready(4, EnvConfig::default());
    let before = state_of(&batch);
    let cancel = AtomicBool::new(true);
    let err = batch.step_unless(&actions(4, 2, 9), &cancel).unwrap_err();
    assert_eq!(err, Error::Cancelled);
    assert_eq!(state_of(&batch), before);
}

#[test]
fn a_step_cancelled_midway_changes_nothing_and_the_batch_goes_on_identically() {
    // The longest step the ranges allow: 1 s of 1 µs substeps per environment.
    let mut config = EnvConfig::default();
    config.robot.timing.substep = 1e-6;
    config.robot.timing.control_tick = 1e-3;
    config.robot.timing.env_step = 1.0;
    let mut batch = ready(2, config);
    let mut twin = batch.clone();
    let before = state_of(&batch);
    let cancel = Arc::new(AtomicBool::new(false));
    let setter = {
        let cancel = cancel.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(30));
            cancel.store(true, Ordering::Relaxed);
        })
    };
    let err = batch.step_unless(&actions(2, 2, 5), &cancel).unwrap_err();
    setter.join().unwrap();
    assert_eq!(err, Error::Cancelled);
    assert_eq!(state_of(&batch), before, "a cancelled step left traces");
    // Afterwards the batch steps exactly like one that was never cancelled.
    let short = actions(2, 2, 6);
    let never = AtomicBool::new(false);
    let _ = (
        batch.step_unless(&short, &never),
        twin.step_unless(&short, &never),
    );
    assert_eq!(state_of(&batch), state_of(&twin));
}

#[test]
fn rollback_undoes_exactly_the_last_changing_call() {
    let mut batch = ready(3, EnvConfig::default());
    let mut twin = batch.clone();
    let before = state_of(&batch);
    batch.step(&actions(3, 2, 4)).unwrap();
    assert_ne!(state_of(&batch), before);
    batch.rollback();
    assert_eq!(state_of(&batch), before);
    batch.rollback(); // nothing more to undo
    assert_eq!(state_of(&batch), before);
    // A refused call saves nothing, so rollback after it still undoes nothing more.
    assert!(batch.step(&[f32::NAN; 6]).is_err());
    batch.rollback();
    assert_eq!(state_of(&batch), before);
    batch.reset(Some(&[true, false, true]), Some(9)).unwrap();
    batch.rollback();
    assert_eq!(state_of(&batch), before);
    for t in 0..5 {
        batch.step(&actions(3, 2, t)).unwrap();
        twin.step(&actions(3, 2, t)).unwrap();
    }
    assert_eq!(state_of(&batch), state_of(&twin));
}

#[test]
fn rollback_undoes_a_step_whose_autoreset_drew_a_new_robot() {
    // Four-step episodes with masses randomised: the fourth step ends every episode, and
    // its autoreset (same step, or the next step's reset) draws a new robot, which a
    // rollback must take back along with the step. A batch of 8 steps in lanes.
    let mut config = EnvConfig::default();
    config.task.episode_steps = 4;
    config.randomisation.mass = [0.5, 2.0];
    for mode in [AutoresetMode::SameStep, AutoresetMode::NextStep] {
        let mut batch = HopperBatch::new(&ValidConfig::new(config).unwrap(), 8, 7, mode).unwrap();
        batch.reset(None, None).unwrap();
        let mut twin = batch.clone();
        let steps_to_reset = if mode == AutoresetMode::SameStep {
            4
        } else {
            5
        };
        for t in 0..steps_to_reset {
            let before = state_of(&batch);
            let masses: Vec<_> = batch.envs().iter().map(|e| *e.robot().params()).collect();
            batch.step(&actions(8, 2, t)).unwrap();
            let reset = batch.autoreset_now().iter().all(|&r| r);
            assert_eq!(reset, t + 1 == steps_to_reset, "{mode:?}: step {t}");
            if reset {
                let drawn: Vec<_> = batch.envs().iter().map(|e| *e.robot().params()).collect();
                assert_ne!(drawn, masses, "{mode:?}: the autoreset drew new robots");
            }
            batch.rollback();
            assert_eq!(state_of(&batch), before, "{mode:?}: step {t} left traces");
            batch.step(&actions(8, 2, t)).unwrap();
            twin.step(&actions(8, 2, t)).unwrap();
            assert_eq!(
                state_of(&batch),
                state_of(&twin),
                "{mode:?}: step {t} redone"
            );
        }
        // An explicit reset draws new robots too, and a restore replaces an environment
        // whole: rollback takes both back.
        let before = state_of(&batch);
        batch.reset(None, Some(3)).unwrap();
        assert_ne!(
            state_of(&batch),
            before,
            "{mode:?}: the reset changed nothing"
        );
        batch.rollback();
        assert_eq!(state_of(&batch), before, "{mode:?}: the reset left traces");
        let other = batch.snapshot(5).unwrap();
        batch.restore(2, &other).unwrap();
        batch.rollback();
        assert_eq!(
            state_of(&batch),
            before,
            "{mode:?}: the restore left traces"
        );
    }
}

/// Every numeric leaf of a JSON document, as a path of keys and indices.
fn numeric_leaves(value: &Value, path: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    match value {
        Value::Number(_) => out.push(path.clone()),
        Value::Array(items) => {
            for (i, v) in items.iter().enumerate() {
                path.push(i.to_string());
                numeric_leaves(v, path, out);
                path.pop();
            }
        }
        Value::Object(fields) => {
            for (k, v) in fields {
                path.push(k.clone());
                numeric_leaves(v, path, out);
                path.pop();
            }
        }
        _ => {}
    }
}

fn leaf_mut<'a>(value: &'a mut Value, path: &[String]) -> &'a mut Value {
    path.iter().fold(value, |v, key| match v {
        Value::Array(items) => &mut items[key.parse::<usize>().unwrap()],
        Value::Object(fields) => fields.get_mut(key).unwrap(),
        _ => unreachable!("paths lead through containers"),
    })
}

/// The `"rng":{...}` object of a snapshot's text.
fn rng_text(json: &str) -> &str {
    let start = json.find("\"rng\":").expect("an rng");
    let end = start + json[start..].find('}').expect("its end") + 1;
    &json[start..end]
}

/// `tampered` written out with the original's RNG text: `serde_json::Value` holds the
/// 128-bit RNG state as a float, which would spoil every snapshot on its own.
fn with_original_rng(original: &str, tampered: &Value) -> Vec<u8> {
    let text = serde_json::to_string(tampered).unwrap();
    text.replace(rng_text(&text), rng_text(original))
        .into_bytes()
}

fn all_finite(batch: &HopperBatch) -> bool {
    let report = batch.envs()[0].episode_report();
    batch.observations().iter().all(|v| v.is_finite())
        && batch.outcomes().iter().all(|o| o.reward.is_finite())
        && [
            Some(report.episode_return),
            Some(report.distance),
            report.cost_of_transport,
            report.specific_resistance,
            Some(report.ledger.residual),
        ]
        .iter()
        .flatten()
        .all(|v| v.is_finite())
}

#[test]
fn tampered_snapshots_are_refused_unchanged_or_step_finitely() {
    let source = ready(1, EnvConfig::default());
    let original = String::from_utf8(source.snapshot(0).unwrap()).unwrap();
    let good: Value = serde_json::from_str(&original).unwrap();
    let mut leaves = Vec::new();
    numeric_leaves(&good, &mut Vec::new(), &mut leaves);
    leaves.retain(|path| !path.iter().any(|key| key == "rng"));
    assert!(leaves.len() > 100, "only {} leaves", leaves.len());
    let hostile = [1e308, -1e308, 1e30, -1.0, 0.0, 5e-324, 1e12 + 1.0];
    let (mut refused, mut accepted) = (0, 0);
    for leaf in &leaves {
        for value in hostile {
            let mut tampered = good.clone();
            *leaf_mut(&mut tampered, leaf) = serde_json::json!(value);
            let bytes = with_original_rng(&original, &tampered);
            let mut target = ready(1, EnvConfig::default());
            let before = state_of(&target);
            match target.restore(0, &bytes) {
                Err(Error::Snapshot(_)) => {
                    refused += 1;
                    assert_eq!(state_of(&target), before, "{leaf:?} = {value}");
                }
                Err(other) => panic!("{leaf:?} = {value}: unexpected {other}"),
                Ok(()) => {
                    accepted += 1;
                    for t in 0..3 {
                        match target.step(&actions(1, 2, t)) {
                            Ok(()) | Err(Error::NeedsReset { .. }) => {}
                            Err(e) => panic!("{leaf:?} = {value}: {e}"),
                        }
                        assert!(all_finite(&target), "{leaf:?} = {value}: not finite");
                    }
                }
            }
        }
    }
    println!(
        "{} snapshot leaves x {} values: {refused} refused, {accepted} accepted",
        leaves.len(),
        hostile.len()
    );
    assert!(refused > 0 && accepted > 0);
    // The harness itself: the untampered document restores.
    let mut target = ready(1, EnvConfig::default());
    target
        .restore(0, &with_original_rng(&original, &good))
        .unwrap();
}

#[test]
fn truncated_and_foreign_snapshots_are_refused() {
    let source = ready(1, EnvConfig::default());
    let bytes = source.snapshot(0).unwrap();
    let mut target = ready(1, EnvConfig::default());
    let before = state_of(&target);
    for cut in (0..bytes.len()).step_by(97) {
        assert!(matches!(
            target.restore(0, &bytes[..cut]),
            Err(Error::Snapshot(_))
        ));
    }
    let biped = BipedBatch::new(&ValidConfig::default(), 1, 0, AutoresetMode::SameStep).unwrap();
    let err = target.restore(0, &biped.snapshot(0).unwrap()).unwrap_err();
    assert!(matches!(err, Error::Snapshot(_)));
    assert!(
        !err.to_string().contains("struct"),
        "serializer internals leak: {err}"
    );
    assert_eq!(state_of(&target), before);
}

#[test]
fn an_untampered_snapshot_restores() {
    let source = ready(2, EnvConfig::default());
    let mut target = ready(2, EnvConfig::default());
    target.restore(1, &source.snapshot(0).unwrap()).unwrap();
    assert_eq!(target.snapshot(1).unwrap(), source.snapshot(0).unwrap());
}

/// Every snapshot of a live environment restores, whatever randomisation drew: a
/// Hunt–Crossley damping scaled ×316 with the stiffness (`factor^{(p+1)/(n+1)}`) was
/// refused against ranges widened only ×10; and a diverged baseline step leaves no
/// non-finite hop record in the controller (serialised as `null`, and unreadable).
#[test]
fn snapshots_of_randomised_and_diverged_environments_restore() {
    use stance_env::batch::Baseline;
    use stance_env::ground::{HuntCrossleyParams, LinearParams, NormalModel};
    use stance_env::randomise::Randomisation;
    let mut steep = EnvConfig::default();
    steep.robot.ground.normal = NormalModel::HuntCrossley(HuntCrossleyParams {
        stiffness: 1e6,
        damping: 1e8,
        stiffness_exponent: 1.0,
        damping_exponent: 4.0,
        rate_exponent: 1.0,
    });
    steep.randomisation = Randomisation {
        ground_stiffness: [10.0, 10.0],
        ..Randomisation::default()
    };
    let mut batch = ready(1, steep);
    batch.restore(0, &batch.snapshot(0).unwrap()).unwrap();

    let mut unstable = EnvConfig::default();
    unstable.robot.ground.normal = NormalModel::Linear(LinearParams {
        stiffness: 5e4,
        damping: 1e6,
    });
    let mut batch = HopperBatch::new(
        &ValidConfig::new(unstable).unwrap(),
        1,
        0,
        AutoresetMode::Disabled,
    )
    .unwrap();
    batch.reset(None, None).unwrap();
    let mut diverged = false;
    for _ in 0..100 {
        batch.step_baseline(None, Baseline::default()).unwrap();
        batch.restore(0, &batch.snapshot(0).unwrap()).unwrap();
        if batch.outcomes()[0].terminated {
            diverged |= batch.outcomes()[0].diverged;
            batch.reset(None, None).unwrap();
        }
    }
    assert!(diverged, "the overdamped ground should have diverged");
}

/// The seed corpus of the snapshot decoder: real snapshots, committed so the property below
/// starts from the same bytes everywhere (regenerate with `STANCE_WRITE_CORPUS=1 cargo test
/// -p stance-env --test hostile corpus` after a deliberate change of the format or of the
/// physics: they are snapshots after three steps).
const CORPUS: [&str; 2] = [
    "tests/corpus/hopper-snapshot.json",
    "tests/corpus/hopper-ended.json",
];

fn corpus_batches() -> [HopperBatch; 2] {
    let running = ready(1, EnvConfig::default());
    let mut ended = ready(
        1,
        EnvConfig {
            task: stance_env::TaskParams {
                episode_steps: 2,
                ..Default::default()
            },
            ..EnvConfig::default()
        },
    );
    ended.step(&actions(1, 2, 9)).unwrap();
    [running, ended]
}

#[test]
fn the_committed_corpus_is_what_the_simulator_writes() {
    let batches = corpus_batches();
    for (path, batch) in CORPUS.iter().zip(&batches) {
        let written = batch.snapshot(0).unwrap();
        if std::env::var_os("STANCE_WRITE_CORPUS").is_some() {
            std::fs::write(path, &written).unwrap();
        }
        let committed = std::fs::read(path).unwrap();
        assert_eq!(committed, written, "{path} is stale");
    }
}

/// A snapshot written before the energy meter summed the work exchanged with the ground
/// (2026-12-24) restores, that sum starting from 0 (the committed bytes of that format), and
/// steps on as the one the current simulator writes of the same environment: the current
/// snapshot less that field, the format's one difference (taken before the first landing,
/// so the sums agree too; built here, so a change of the physics leaves it valid).
#[test]
fn a_snapshot_from_before_the_exchanged_work_restores() {
    let exchanged = |b: &HopperBatch| b.envs()[0].state().energy.sinks.ground_normal_exchanged;
    let older = std::fs::read("tests/corpus/hopper-snapshot-before-exchanged-work.json").unwrap();
    let mut restored = ready(1, EnvConfig::default());
    restored.restore(0, &older).unwrap();
    assert_eq!(exchanged(&restored), 0.0);

    let [mut current, _] = corpus_batches();
    // Edited as text: the snapshot's 128-bit generator state does not survive a
    // `serde_json::Value`.
    let written = String::from_utf8(current.snapshot(0).unwrap()).unwrap();
    let key = "\"ground_normal_exchanged\":";
    let start = written.find(key).expect("the current format has the field");
    let value_end = start + written[start..].find([',', '}']).unwrap();
    // The field and the comma that separates it from its neighbour.
    let (from, to) = if written.as_bytes()[value_end] == b',' {
        (start, value_end + 1)
    } else {
        (start - 1, value_end)
    };
    let older_format = format!("{}{}", &written[..from], &written[to..]);
    restored.restore(0, older_format.as_bytes()).unwrap();
    assert_eq!(exchanged(&restored), 0.0);
    for t in 0..100 {
        restored.step(&actions(1, 2, t)).unwrap();
        current.step(&actions(1, 2, t)).unwrap();
    }
    assert!(exchanged(&current) > 0.0, "landed within the second");
    assert_eq!(exchanged(&restored), exchanged(&current));
    assert_eq!(restored.observations(), current.observations());
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(400))]

    /// Any byte-level mutation of a corpus snapshot (overwrites, insertions, deletions,
    /// truncation) is refused with nothing changed, or restores an environment that steps
    /// finitely.
    #[test]
    fn mutated_snapshots_are_refused_or_step_finitely(
        seed in 0usize..2,
        edits in proptest::collection::vec((0.0f64..1.0, 0u8..=255, 0u8..3), 1..6),
        cut in proptest::option::of(0.0f64..1.0),
    ) {
        let mut bytes = std::fs::read(CORPUS[seed]).unwrap();
        for (at, byte, kind) in edits {
            let i = ((bytes.len() as f64) * at) as usize;
            match kind {
                0 if i < bytes.len() => bytes[i] = byte,
                1 => bytes.insert(i.min(bytes.len()), byte),
                _ if i < bytes.len() => { bytes.remove(i); }
                _ => {}
            }
        }
        if let Some(cut) = cut {
            bytes.truncate(((bytes.len() as f64) * cut) as usize);
        }
        let mut target = ready(1, EnvConfig::default());
        let before = state_of(&target);
        match target.restore(0, &bytes) {
            Err(Error::Snapshot(_)) => proptest::prop_assert_eq!(state_of(&target), before),
            Err(other) => proptest::prop_assert!(false, "unexpected {}", other),
            Ok(()) => {
                for t in 0..3 {
                    match target.step(&actions(1, 2, t)) {
                        Ok(()) | Err(Error::NeedsReset { .. }) => {}
                        Err(e) => proptest::prop_assert!(false, "{}", e),
                    }
                    proptest::prop_assert!(all_finite(&target));
                }
            }
        }
    }
}

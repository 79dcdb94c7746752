//! The energy report of a rollout, printed beside the thesis's values (SPEC §9).

use std::io::Write;

use anyhow::Result;
use stance_env::actuator::ActuationMode;
use stance_env::rollout::{EnergyReport, Rollout, RolloutSpec, THESIS};

use crate::rollout_cmd::RolloutArgs;

/// One table row: quantity, ours, the thesis's (when it published one).
fn row(out: &mut impl Write, name: &str, ours: String, thesis: Option<String>) -> Result<()> {
    writeln!(
        out,
        "  {name:<34} {ours:>12}   {:>10}",
        thesis.unwrap_or_else(|| "–".into())
    )?;
    Ok(())
}

/// Prints the run's header, the energy table and the whole-run ledger.
pub fn print(
    out: &mut impl Write,
    args: &RolloutArgs,
    spec: &RolloutSpec,
    result: &Rollout,
) -> Result<()> {
    let r: &EnergyReport = &result.report;
    writeln!(
        out,
        "{:?} · {:?} · ground {:?} · leg configuration {} · {:?} placement · {:?} · seed {}",
        args.robot,
        args.policy,
        args.ground,
        args.leg_config,
        args.foot_placement,
        args.actuation,
        args.seed
    )?;
    match (result.fell_at, result.episode.divergence) {
        (Some(t), Some(divergence)) => writeln!(
            out,
            "DIVERGED at {t:.2} s of {:.1} s: {divergence}",
            spec.duration
        )?,
        (Some(t), None) => writeln!(
            out,
            "FELL (or stopped hopping) at {t:.2} s of {:.1} s",
            spec.duration
        )?,
        (None, _) => writeln!(
            out,
            "ran {:.1} s without falling: {} hops",
            spec.duration,
            result.hops.len()
        )?,
    }
    writeln!(
        out,
        "\nEnergy report over {:.1}–{:.1} s ({} hops); thesis: monopod, configuration 1, 0.6 m, 1 m/s",
        spec.report_from, spec.duration, r.hops
    )?;
    writeln!(
        out,
        "  {:<34} {:>12}   {:>10}",
        "quantity", "Stance", "thesis"
    )?;
    let f = |v: f64, d: usize| format!("{v:.d$}");
    // Efficiencies: "n/a" where they do not apply (ideal actuation) or nothing went in;
    // per-distance figures: "undefined" when the robot travelled less than a centimetre either way.
    let pct = |v: Option<f64>| v.map_or("n/a".into(), |v| format!("{:.1} %", v * 100.0));
    let per_distance = |v: Option<f64>| v.map_or("undefined".into(), |v| format!("{v:.4}"));
    let about = |text: &str| Some(text.to_string());
    let rows = [
        ("mean speed (m/s)", f(r.speed, 3), Some(f(THESIS.speed, 1))),
        (
            "mean apex height (m)",
            f(r.apex, 3),
            Some(f(THESIS.apex, 1)),
        ),
        ("stance time (s)", f(r.stance_time, 3), about("≈ 0.2")),
        ("thrust time (s)", f(r.thrust_time, 3), about("≈ 0.07")),
        (
            "thrust compression (mm)",
            // The nut's stroke in thrust: ideal actuation pushes the leg with no nut.
            if spec.env.robot.actuators.mode == ActuationMode::Ideal {
                "n/a".into()
            } else {
                f(r.thrust_compression * 1e3, 1)
            },
            about("≈ 16"),
        ),
        (
            "peak ball-screw load (N)",
            f(r.peak_screw_load, 0),
            about("≈ 268"),
        ),
        (
            "leg motor: input / output (J)",
            format!("{:.1} / {:.1}", r.leg.input, r.leg.output),
            None,
        ),
        (
            "hip motor: input / output (J)",
            format!("{:.1} / {:.1}", r.hip.input, r.hip.output),
            None,
        ),
        (
            "leg motor efficiency",
            pct(r.leg_efficiency),
            Some(pct(THESIS.leg_efficiency)),
        ),
        (
            "hip motor efficiency",
            pct(r.hip_efficiency),
            Some(pct(THESIS.hip_efficiency)),
        ),
        (
            "cost of transport E_in/(Mgd)",
            per_distance(r.cost_of_transport),
            Some(per_distance(THESIS.cost_of_transport)),
        ),
        (
            "specific resistance E_out/(Mgd)",
            per_distance(r.specific_resistance),
            Some(per_distance(THESIS.specific_resistance)),
        ),
        (
            "energy-ledger closure (whole run)",
            format!("{:.3} %", r.ledger_closure * 100.0),
            about("< 1 %"),
        ),
    ];
    for (name, ours, thesis) in rows {
        row(out, name, ours, thesis)?;
    }
    let l = &result.episode.ledger;
    writeln!(out, "\nEnergy ledger of the whole run (J)")?;
    for (name, value) in [
        ("signed electrical input", l.input),
        (
            "Δ stored (kinetic, potential, springs, ground, magnetic)",
            l.stored_change,
        ),
        ("copper loss", l.copper),
        ("rotor viscous loss", l.motor_viscous),
        ("screw and gear loss", l.transmission),
        ("leg damper", l.leg_damper),
        ("soft stops", l.stops),
        ("ground normal damping", l.ground_normal),
        ("friction slip work", l.friction),
        ("residual (integration error)", l.residual),
    ] {
        writeln!(out, "  {name:<58} {value:>10.3}")?;
    }
    writeln!(
        out,
        "The geometry decided in SPEC §1 differs from the thesis's unpublished one: compare, don't fit."
    )?;
    Ok(())
}

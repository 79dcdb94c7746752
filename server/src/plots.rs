//! PNG plots of a rollout: height tracking (thesis Fig. 6.6), speed tracking (Fig. 6.7),
//! per-hop input and output energy per motor (Fig. 6.9), the foot's phase portrait, and
//! the configuration sweep's cost of transport against speed.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Once;

use anyhow::{Result, anyhow};
use plotters::prelude::*;
use stance_env::actuator::ActuationMode;
use stance_env::rollout::{Rollout, RolloutSpec};
use stance_env::sweep::{RobotKind, SweepResult};

/// The bundled font (DejaVu Sans, see `assets/DejaVuSans.LICENSE`): no system fonts needed.
static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bytes are a valid TrueType font, checked by the plot test.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// A line on a chart.
struct Series<'a> {
    name: &'a str,
    color: RGBColor,
    points: Vec<(f64, f64)>,
    /// Draw markers instead of a line.
    markers: bool,
}

fn range(points: impl Iterator<Item = f64>, pad: f64) -> Range<f64> {
    let (lo, hi) = points.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    if !lo.is_finite() {
        return 0.0..1.0;
    }
    let margin = ((hi - lo) * pad).max(1e-3);
    (lo - margin)..(hi + margin)
}

fn chart(path: &Path, title: &str, x_label: &str, y_label: &str, series: &[Series]) -> Result<()> {
    let root = BitMapBackend::new(path, (1000, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let xs = range(
        series.iter().flat_map(|s| s.points.iter().map(|p| p.0)),
        0.0,
    );
    let ys = range(
        series.iter().flat_map(|s| s.points.iter().map(|p| p.1)),
        0.08,
    );
    let mut c = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(xs, ys)
        .map_err(|e| anyhow!("{e}"))?;
    c.configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    for s in series {
        let color = s.color;
        if s.markers {
            c.draw_series(s.points.iter().map(|&p| Circle::new(p, 3, color.filled())))
                .map_err(|e| anyhow!("{e}"))?
                .label(s.name)
                .legend(move |(x, y)| Circle::new((x + 10, y), 4, color.filled()));
        } else {
            c.draw_series(LineSeries::new(
                s.points.iter().copied(),
                color.stroke_width(2),
            ))
            .map_err(|e| anyhow!("{e}"))?
            .label(s.name)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        }
    }
    c.configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

const BLUE_: RGBColor = RGBColor(31, 119, 180);
const ORANGE: RGBColor = RGBColor(255, 127, 14);
const GREEN_: RGBColor = RGBColor(44, 160, 44);
const RED_: RGBColor = RGBColor(214, 39, 40);

/// Writes the four plots into `dir` (created if missing) and returns their paths.
pub fn write_all(dir: &Path, spec: &RolloutSpec, result: &Rollout) -> Result<Vec<PathBuf>> {
    register_font();
    std::fs::create_dir_all(dir)?;
    let trace = &result.trace;
    // Plot every 5th tick: 200 Hz is plenty for a line on a 1000-pixel chart.
    let sampled = || trace.iter().step_by(5);
    let mut files = Vec::new();

    let path = dir.join("height.png");
    chart(
        &path,
        "Height tracking (cf. thesis Fig. 6.6)",
        "time (s)",
        "body height y (m)",
        &[
            Series {
                name: "body height",
                color: BLUE_,
                points: sampled().map(|r| (r.t, r.y)).collect(),
                markers: false,
            },
            Series {
                name: "commanded apex",
                color: RED_,
                points: sampled().map(|r| (r.t, r.command_height)).collect(),
                markers: false,
            },
            Series {
                name: "measured apex",
                color: GREEN_,
                points: result
                    .hops
                    .iter()
                    .filter(|h| h.apex > 0.0)
                    .map(|h| (h.touchdown, h.apex))
                    .collect(),
                markers: true,
            },
        ],
    )?;
    files.push(path);

    let path = dir.join("speed.png");
    chart(
        &path,
        "Speed tracking (cf. thesis Fig. 6.7)",
        "time (s)",
        "forward speed (m/s)",
        &[
            Series {
                name: "body speed",
                color: BLUE_,
                points: sampled().map(|r| (r.t, r.xd)).collect(),
                markers: false,
            },
            Series {
                name: "commanded speed",
                color: RED_,
                points: sampled().map(|r| (r.t, r.command_speed)).collect(),
                markers: false,
            },
            Series {
                name: "mean speed per hop",
                color: GREEN_,
                points: result
                    .hops
                    .iter()
                    .skip(1)
                    .map(|h| (h.touchdown, h.speed))
                    .collect(),
                markers: true,
            },
        ],
    )?;
    files.push(path);

    let path = dir.join("energy_per_hop.png");
    let per_hop = |f: fn(&stance_env::control::HopRecord) -> f64| -> Vec<(f64, f64)> {
        result
            .hops
            .iter()
            .enumerate()
            .skip(1)
            .map(|(i, h)| (i as f64, f(h)))
            .collect()
    };
    chart(
        &path,
        "Input and output energy per hop (cf. thesis Fig. 6.9)",
        "hop",
        "energy per hop (J)",
        &[
            Series {
                name: "leg motor input",
                color: BLUE_,
                points: per_hop(|h| h.leg_energy.input),
                markers: false,
            },
            Series {
                name: "leg motor output",
                color: ORANGE,
                points: per_hop(|h| h.leg_energy.output),
                markers: false,
            },
            Series {
                name: "hip motor input",
                color: GREEN_,
                points: per_hop(|h| h.hip_energy.input),
                markers: false,
            },
            Series {
                name: "hip motor output",
                color: RED_,
                points: per_hop(|h| h.hip_energy.output),
                markers: false,
            },
        ],
    )?;
    files.push(path);

    let path = dir.join("foot_phase.png");
    let tail_from = spec.duration - 3.0;
    chart(
        &path,
        "Foot phase portrait, last 3 s (cf. thesis Fig. 6.3)",
        "foot height (m)",
        "foot vertical speed (m/s)",
        &[Series {
            name: "active foot",
            color: BLUE_,
            points: trace
                .iter()
                .filter(|r| r.t >= tail_from)
                .map(|r| (r.foot_y, r.foot_vy))
                .collect(),
            markers: false,
        }],
    )?;
    files.push(path);
    Ok(files)
}

/// Line colours for up to eight series on one chart.
const PALETTE: [RGBColor; 8] = [
    BLUE_,
    ORANGE,
    GREEN_,
    RED_,
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// Writes cost of transport against commanded speed, one chart per robot and actuation
/// (`cot_<robot>_<actuation>.png` in `dir`), one line per ground, leg configuration and
/// foot-placement input; runs that fell are left out. Returns the paths.
pub fn cost_of_transport_vs_speed(dir: &Path, results: &[SweepResult]) -> Result<Vec<PathBuf>> {
    register_font();
    std::fs::create_dir_all(dir)?;
    let mut files = Vec::new();
    for robot in [RobotKind::Hopper, RobotKind::Biped] {
        for actuation in [ActuationMode::DcMotor, ActuationMode::Ideal] {
            let mut lines: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
            for r in results
                .iter()
                .filter(|r| r.case.robot == robot && r.case.actuation == actuation)
            {
                let [_, ground, configuration, _, placement] = r.case.labels();
                let name = format!("{ground}, configuration {configuration}, {placement}");
                let point = r
                    .report
                    .cost_of_transport
                    .filter(|_| r.fell_at.is_none())
                    .map(|cot| (r.case.speed, cot));
                match lines.iter_mut().find(|(n, _)| *n == name) {
                    Some((_, points)) => points.extend(point),
                    None => lines.push((name, point.into_iter().collect())),
                }
            }
            if lines.is_empty() {
                continue;
            }
            let series: Vec<Series> = lines
                .iter()
                .zip(PALETTE.iter().cycle())
                .map(|((name, points), &color)| Series {
                    name,
                    color,
                    points: points.clone(),
                    markers: false,
                })
                .collect();
            let [robot_name, _, _, actuation_name, _] = results
                .iter()
                .find(|r| r.case.robot == robot && r.case.actuation == actuation)
                .map(|r| r.case.labels())
                .unwrap_or_default();
            let path = dir.join(format!("cot_{robot_name}_{actuation_name}.png"));
            chart(
                &path,
                &format!("Raibert cost of transport, {robot_name}, {actuation_name}"),
                "commanded speed (m/s)",
                "cost of transport E_in/(Mgd)",
                &series,
            )?;
            files.push(path);
        }
    }
    Ok(files)
}

//! What the figures show, computed from the grouped runs: smoothed
//! training curves (mean and band over seeds), reward against bits per
//! parameter for QMACACC(n), and Table I as bars.
//!
//! Smoothing follows the reference's plotting notebook
//! (cts198859/deeprl_network, `result_plot.ipynb`): a trailing moving
//! average over `window = 100` episodes of the per-episode test reward
//! (pandas `rolling(100).mean()`). Unlike pandas, which leaves the first 99
//! points empty, the first points average the episodes so far, so that
//! short runs still draw a curve.

use super::figures::{BarSet, Figure, Kind, Point, Series};
use super::load::CurvePoint;
use super::measures;
use super::paper;
use super::tables::{Data, Group, comm_mean, eval_reward};

/// The reference's smoothing window, in episodes.
pub const SMOOTH_WINDOW: usize = 100;
/// Points of the common step grid the seeds are averaged on.
pub const GRID_POINTS: usize = 200;

/// Trailing moving average over up to `window` points.
pub fn smooth(values: &[f64], window: usize) -> Vec<f64> {
    let w = window.max(1);
    let mut out = Vec::with_capacity(values.len());
    let mut sum = 0.0;
    for (i, v) in values.iter().enumerate() {
        sum += v;
        if i >= w {
            sum -= values[i - w];
        }
        out.push(sum / (i + 1).min(w) as f64);
    }
    out
}

/// Linear interpolation of `(x, y)` (x increasing) at `x`; None outside.
fn interp(xy: &[(f64, f64)], x: f64) -> Option<f64> {
    let first = xy.first()?;
    let last = xy.last()?;
    if x < first.0 || x > last.0 {
        return None;
    }
    let i = xy.partition_point(|p| p.0 < x);
    if i == 0 {
        return Some(first.1);
    }
    let (a, b) = (xy[i - 1], xy[i]);
    if b.0 == a.0 {
        return Some(b.1);
    }
    Some(a.1 + (b.1 - a.1) * (x - a.0) / (b.0 - a.0))
}

/// Mean and mean ± one sample standard deviation over seeds of the
/// smoothed curves, on a common grid of training steps (seeds end their
/// episodes at different steps, so each is interpolated; a grid point
/// spans the steps all seeds cover).
pub fn mean_band(
    curves: &[&[CurvePoint]],
    window: usize,
    points: usize,
) -> Vec<(f64, f64, f64, f64)> {
    let smoothed: Vec<Vec<(f64, f64)>> = curves
        .iter()
        .filter(|c| !c.is_empty())
        .map(|c| {
            let y = smooth(&c.iter().map(|p| p.reward).collect::<Vec<_>>(), window);
            c.iter().map(|p| p.step as f64).zip(y).collect()
        })
        .collect();
    // The grid covers the steps every seed reached, so that the mean never
    // jumps where one seed's curve ends.
    let Some(x0) = smoothed.iter().map(|c| c[0].0).reduce(f64::max) else {
        return Vec::new();
    };
    let x1 = smoothed
        .iter()
        .map(|c| c[c.len() - 1].0)
        .fold(f64::INFINITY, f64::min);
    if x1 < x0 {
        return Vec::new();
    }
    let n = points.max(2);
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let x = if x1 > x0 {
            x0 + (x1 - x0) * k as f64 / (n - 1) as f64
        } else {
            x0
        };
        let ys: Vec<f64> = smoothed.iter().filter_map(|c| interp(c, x)).collect();
        if ys.is_empty() {
            continue;
        }
        let m = ys.iter().sum::<f64>() / ys.len() as f64;
        let sd = if ys.len() > 1 {
            (ys.iter().map(|y| (y - m).powi(2)).sum::<f64>() / (ys.len() - 1) as f64).sqrt()
        } else {
            0.0
        };
        out.push((x, m, m - sd, m + sd));
        if x1 <= x0 {
            break;
        }
    }
    out
}

fn curve_series(g: &Group) -> Option<Series> {
    let curves: Vec<&[CurvePoint]> = g.runs.iter().map(|r| r.curve.as_slice()).collect();
    let points = mean_band(&curves, SMOOTH_WINDOW, GRID_POINTS);
    (!points.is_empty()).then(|| Series {
        label: format!(
            "{} ({} seeds)",
            g.key.label,
            curves.iter().filter(|c| !c.is_empty()).count()
        ),
        points,
    })
}

/// A file-name-safe form of a name.
pub fn slug(s: &str) -> String {
    let mut out: String = s
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '-'
            }
        })
        .collect();
    while out.contains("--") {
        out = out.replace("--", "-");
    }
    out.trim_matches('-').to_string()
}

fn veh(v: Option<usize>) -> String {
    v.map(|n| format!(", N = {n}")).unwrap_or_default()
}

/// All figures, in report order.
pub fn build(data: &Data) -> Vec<Figure> {
    let mut figs = Vec::new();
    for (env, sc) in data.scenarios() {
        let v = data.main_vehicles(&env, &sc);
        let labels = data.labels(&env, &sc, v);
        let groups: Vec<&Group> = labels
            .iter()
            .filter_map(|l| data.main_group(&env, &sc, v, l))
            .collect();
        let stem = slug(&format!("{env}-{sc}"));
        let stem = if env == "cacc" || env == sc {
            slug(&sc)
        } else {
            stem
        };
        // The platoon's curve is the greedy test episode after each training
        // episode; the traffic grid's is the training episode itself
        // (docs/model.md#atsc, as the reference logs it).
        let (what, y_label) = if env == "cacc" {
            ("Test reward after each training episode", "Test reward")
        } else {
            (
                "Training episode reward (mean per-step global reward)",
                "Training reward",
            )
        };
        // Training curves: the paper's algorithms (Fig. 3), then MACACC
        // against QMACACC(n) (Fig. 5).
        let base: Vec<Series> = groups
            .iter()
            .filter(|g| !g.key.label.starts_with("QMACACC("))
            .filter_map(|g| curve_series(g))
            .collect();
        if !base.is_empty() {
            figs.push(Figure {
                id: format!("train-{stem}"),
                title: format!("Training curves: {sc}{}", veh(v)),
                caption: format!(
                    "{what} against training steps, smoothed by a trailing \
                     {SMOOTH_WINDOW}-episode moving average (as the reference's plots), mean over seeds with a \
                     band of ± one standard deviation. Scenario {sc}{}.",
                    veh(v)
                ),
                x_label: "Training step".into(),
                y_label: y_label.into(),
                kind: Kind::Curves { series: base },
            });
        }
        let quant: Vec<Series> = groups
            .iter()
            .filter(|g| g.key.label == "MACACC" || g.key.label.starts_with("QMACACC("))
            .filter_map(|g| curve_series(g))
            .collect();
        if quant.len() > 1 {
            figs.push(Figure {
                id: format!("train-quant-{stem}"),
                title: format!("MACACC and QMACACC(n): {sc}{}", veh(v)),
                caption: format!(
                    "As the training curves, for MACACC and QMACACC(n) (the paper's Fig. 5). Scenario {sc}{}.",
                    veh(v)
                ),
                x_label: "Training step".into(),
                y_label: y_label.into(),
                kind: Kind::Curves { series: quant },
            });
        }
        // Reward against bits per parameter (the paper's Fig. 6).
        let pts: Vec<Point> = groups
            .iter()
            .filter(|g| g.key.label == "MACACC" || g.key.label.starts_with("QMACACC("))
            .filter_map(|g| {
                let s = eval_reward(g, "test")?;
                let bits = comm_mean(g, |c| c.bits_per_parameter)?;
                let n = if g.key.label == "MACACC" {
                    "n=0".to_string()
                } else {
                    format!(
                        "n={}",
                        g.key
                            .label
                            .trim_start_matches("QMACACC(")
                            .trim_end_matches(')')
                    )
                };
                // A log axis cannot show 0 bits (nothing sent).
                (bits > 0.0).then_some(Point {
                    label: n,
                    x: bits,
                    y: s.mean,
                    err: s.std,
                })
            })
            .collect();
        if pts.len() > 1 {
            let mut pts = pts;
            pts.sort_by(|a, b| a.x.total_cmp(&b.x));
            figs.push(Figure {
                id: format!("quant-bits-{stem}"),
                title: format!("Reward vs bits per parameter: {sc}{}", veh(v)),
                caption: format!(
                    "Evaluation reward (mean ± standard deviation over seeds) of QMACACC(n) against the bits \
                     per consensus parameter actually sent (comm.json); n = 0 is MACACC at full precision. \
                     Scenario {sc}{}.",
                    veh(v)
                ),
                x_label: "Bits per parameter".into(),
                y_label: "Evaluation reward".into(),
                kind: Kind::Points { groups: vec![("QMACACC(n)".into(), pts)] },
            });
        }
        // Table I as bars: ours (mean ± std) beside the paper's.
        let mut cats = Vec::new();
        let mut ours = Vec::new();
        let mut theirs = Vec::new();
        for l in labels.iter().filter(|l| !l.starts_with("QMACACC(")) {
            let s = data
                .main_group(&env, &sc, v, l)
                .and_then(|g| eval_reward(g, "test"));
            if s.is_none() {
                continue;
            }
            cats.push(l.clone());
            ours.push(s.map(|s| (s.mean, s.std)));
            theirs.push(paper::find(paper::TABLE_I, &sc, l).map(|p| (p, None)));
        }
        if !cats.is_empty() {
            let mut sets = vec![BarSet {
                label: "ours".into(),
                values: ours,
            }];
            if theirs.iter().any(|t| t.is_some()) {
                sets.push(BarSet {
                    label: "paper".into(),
                    values: theirs,
                });
            }
            figs.push(Figure {
                id: format!("table1-{stem}"),
                title: format!("Evaluation reward: {sc}{}", veh(v)),
                caption: format!(
                    "Table I as bars: our evaluation reward (mean, error bar ± one standard deviation over \
                     seeds) beside the paper's Table I value. Scenario {sc}{}.",
                    veh(v)
                ),
                x_label: "Algorithm".into(),
                y_label: "Evaluation reward".into(),
                kind: Kind::Bars { categories: cats, sets },
            });
        }
        if let Some(f) = platoon_bars(data, &env, &sc, &stem) {
            figs.push(f);
        }
        if env == "cacc"
            && let Some(f) = string_stability(&groups, &sc, v, &stem)
        {
            figs.push(f);
        }
        if env == "cacc" {
            figs.extend(example_episodes(&groups, &sc, &stem));
        }
    }
    figs
}

/// The evaluation seed every example episode starts from (the first of
/// the reference's), so that the algorithms' episodes are comparable.
pub const EXAMPLE_SEED: u64 = 2000;

/// One example episode per algorithm (its lowest seed's run, greedy) and
/// the OVM baseline's, all from the initial condition of [`EXAMPLE_SEED`].
/// A run whose model cannot be loaded has no example.
fn example_episodes(groups: &[&Group], sc: &str, stem: &str) -> Vec<Figure> {
    use crate::simulate::{fixed_episode, policy_episode, replay_episode, trajectory_figure};
    let mut figs = Vec::new();
    let mut cfg = None;
    for g in groups
        .iter()
        .filter(|g| !g.key.label.starts_with("QMACACC("))
    {
        let Some(run) = g.runs.first() else { continue };
        let archived = run
            .dir
            .join(super::files::example_actions_name(EXAMPLE_SEED));
        let episode = if run.archived {
            replay_episode(&run.dir, &archived, EXAMPLE_SEED)
        } else {
            policy_episode(&run.dir, EXAMPLE_SEED)
        };
        let Ok((traj, c)) = episode else {
            continue;
        };
        let title = format!(
            "{}: {sc}, N = {}, seed {EXAMPLE_SEED} (run seed {})",
            g.key.label, c.vehicles, run.config.seed
        );
        let mut f = trajectory_figure(&traj, &c, &title);
        f.id = format!("episode-{stem}-{}", slug(&g.key.label));
        f.caption = format!(
            "Example greedy episode of {} (run seed {}) from the initial condition of evaluation seed \
             {EXAMPLE_SEED}, the same for every algorithm: headway, speed and acceleration of every \
             vehicle (dark: the platoon leader, light: the last vehicle), with the targets and the safe \
             headway dashed. Scenario {sc}.",
            g.key.label, run.config.seed
        );
        figs.push(f);
        cfg.get_or_insert(c);
    }
    if let Some(c) = cfg
        && let Ok(traj) = fixed_episode(&c, EXAMPLE_SEED, crate::eval::OVM_ACTION)
    {
        let title = format!(
            "{}: {sc}, N = {}, seed {EXAMPLE_SEED}",
            measures::OVM_LABEL,
            c.vehicles
        );
        let mut f = trajectory_figure(&traj, &c, &title);
        f.id = format!("episode-{stem}-ovm");
        f.caption = format!(
            "As the algorithms' example episodes, for the OVM controller without learning (every \
             vehicle on alpha = beta = 0.5). Scenario {sc}."
        );
        figs.push(f);
    }
    figs
}

/// The L2 amplification ratio against platoon position, one line per
/// algorithm (mean over seeds, band from the smallest to the largest seed)
/// and the OVM baseline on the same seeds (docs/measures.md).
fn string_stability(groups: &[&Group], sc: &str, v: Option<usize>, stem: &str) -> Option<Figure> {
    let line = |label: &str, a: &measures::Agg| {
        let points: Vec<(f64, f64, f64, f64)> = a
            .by_position
            .iter()
            .enumerate()
            .filter_map(|(k, p)| p.map(|(m, lo, hi)| ((k + 2) as f64, m, lo, hi)))
            .collect();
        (!points.is_empty()).then(|| Series {
            label: label.to_string(),
            points,
        })
    };
    let mut series: Vec<Series> = groups
        .iter()
        .filter(|g| !g.key.label.starts_with("QMACACC("))
        .filter_map(|g| line(&g.key.label, &measures::of_runs(&g.runs, "test")?))
        .collect();
    if series.is_empty() {
        return None;
    }
    let runs: Vec<_> = groups.iter().flat_map(|g| g.runs.iter().copied()).collect();
    if let Some(s) = measures::ovm(&runs, "test").and_then(|(a, ..)| line(measures::OVM_LABEL, &a))
    {
        series.push(s);
    }
    Some(Figure {
        id: format!("string-stability-{stem}"),
        title: format!("String stability: {sc}{}", veh(v)),
        caption: format!(
            "L2 amplification ratio ||e_i||_2 / ||e_(i-1)||_2 of the speed deviation from v* against \
             the follower's position i (collision-free eval-test episodes; mean over seeds, band from the \
             smallest to the largest seed); below 1 a disturbance shrinks down the platoon. The OVM \
             baseline is the controller without learning on the same seeds. Scenario {sc}{}.",
            veh(v)
        ),
        x_label: "Vehicle (platoon position)".into(),
        y_label: "L2 amplification ratio".into(),
        kind: Kind::Curves { series },
    })
}

/// The platoon-size table as bars: one group per size, one colour per
/// algorithm run at two sizes or more.
fn platoon_bars(data: &Data, env: &str, sc: &str, stem: &str) -> Option<Figure> {
    let mut sizes: Vec<usize> = data
        .groups
        .iter()
        .filter(|g| g.key.environment == env && g.key.scenario == sc)
        .filter_map(|g| g.key.vehicles)
        .collect();
    sizes.sort_unstable();
    sizes.dedup();
    if sizes.len() < 2 {
        return None;
    }
    let mut labels: Vec<String> = Vec::new();
    for &n in &sizes {
        for l in data.labels(env, sc, Some(n)) {
            if !labels.contains(&l) {
                labels.push(l);
            }
        }
    }
    let mut sets = Vec::new();
    for l in labels {
        let values: Vec<Option<(f64, Option<f64>)>> = sizes
            .iter()
            .map(|&n| {
                data.main_group(env, sc, Some(n), &l)
                    .and_then(|g| eval_reward(g, "test"))
                    .map(|s| (s.mean, s.std))
            })
            .collect();
        if values.iter().filter(|v| v.is_some()).count() >= 2 {
            sets.push(BarSet { label: l, values });
        }
    }
    if sets.is_empty() {
        return None;
    }
    Some(Figure {
        id: format!("platoon-size-{stem}"),
        title: format!("Evaluation reward by platoon size: {sc}"),
        caption: format!(
            "The platoon-size table as bars: evaluation reward (mean, error bar ± one standard deviation \
             over seeds) per number of vehicles, for the algorithms run at two sizes or more. Scenario {sc}."
        ),
        x_label: "Vehicles".into(),
        y_label: "Evaluation reward".into(),
        kind: Kind::Bars {
            categories: sizes.iter().map(|n| format!("N = {n}")).collect(),
            sets,
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trailing_average_with_partial_start() {
        // Window 2: 1, (1+3)/2, (3+5)/2, (5+7)/2.
        assert_eq!(smooth(&[1.0, 3.0, 5.0, 7.0], 2), vec![1.0, 2.0, 4.0, 6.0]);
        assert_eq!(smooth(&[4.0], 100), vec![4.0]);
    }

    #[test]
    fn band_over_seeds_on_a_common_grid() {
        let a = [
            CurvePoint {
                step: 0,
                reward: 0.0,
                test_collided: None,
            },
            CurvePoint {
                step: 10,
                reward: 10.0,
                test_collided: None,
            },
        ];
        let b = [
            CurvePoint {
                step: 0,
                reward: 2.0,
                test_collided: None,
            },
            CurvePoint {
                step: 10,
                reward: 12.0,
                test_collided: None,
            },
        ];
        // Window 1 = no smoothing; 3 grid points at 0, 5, 10.
        let m = mean_band(&[&a, &b], 1, 3);
        assert_eq!(m.len(), 3);
        // At 5: seeds interpolate to 5 and 7: mean 6, sample std sqrt(2).
        let (x, mean, lo, hi) = m[1];
        assert_eq!((x, mean), (5.0, 6.0));
        assert!((hi - mean - 2f64.sqrt()).abs() < 1e-12 && (mean - lo - 2f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn slugs_are_file_safe() {
        assert_eq!(slug("QMACACC(1) slow/down"), "qmacacc-1-slow-down");
    }
}

//! Learning over time, seed by seed: the greedy test episode that follows
//! every training episode (`train.csv`'s `reward` and `test_collided`),
//! averaged over 100K-step windows. A final evaluation is one snapshot; a
//! policy that collapses late (slowdown) or oscillates shows here, and
//! whether a collapse is one seed's or every seed's.

use super::load::CurvePoint;
use super::tables::{Data, Table, f2, platoon_configs};

/// The width of a window, in training steps.
pub const WINDOW: u64 = 100_000;

/// `(mean test reward, share of test episodes that collided)` of the
/// points of each window `k` (steps in `[k * WINDOW, (k + 1) * WINDOW)`),
/// for `k < windows`, the last window also taking every later step (a run
/// of 1M steps ends a few hundred steps past it, at an episode's end);
/// None where a window has no point. The share is None when the curve has
/// no collision column.
pub fn window_means(curve: &[CurvePoint], windows: usize) -> Vec<Option<(f64, Option<f64>)>> {
    let mut sum = vec![(0.0f64, 0usize, 0usize, 0usize); windows];
    for p in curve {
        let k = ((p.step / WINDOW) as usize).min(windows.saturating_sub(1));
        if let Some(w) = sum.get_mut(k) {
            w.0 += p.reward;
            w.1 += 1;
            if let Some(c) = p.test_collided {
                w.2 += usize::from(c > 0);
                w.3 += 1;
            }
        }
    }
    sum.into_iter()
        .map(|(r, n, c, nc)| {
            (n > 0).then(|| (r / n as f64, (nc > 0).then(|| c as f64 / nc as f64)))
        })
        .collect()
}

fn cell(w: Option<(f64, Option<f64>)>) -> String {
    match w {
        None => "-".into(),
        Some((r, None)) => format!("{r:.0}"),
        Some((r, Some(c))) => format!("{r:.0} ({:.0}%)", 100.0 * c),
    }
}

/// The table: every seed of every platoon group at the main size.
pub fn tables(data: &Data) -> Vec<Table> {
    let mut picked = Vec::new();
    for (env, sc, veh) in platoon_configs(data) {
        for label in data.labels(&env, &sc, veh) {
            if let Some(g) = data.main_group(&env, &sc, veh, &label) {
                picked.push(g);
            }
        }
    }
    let last = picked
        .iter()
        .flat_map(|g| g.runs.iter())
        .filter_map(|r| r.curve.last().map(|p| p.step))
        .max();
    let Some(last) = last else {
        return Vec::new();
    };
    // Whole windows, to the nearest: 1,000,560 steps are ten.
    let windows = ((last + WINDOW / 2) / WINDOW).max(1) as usize;
    let mut header: Vec<String> = ["Scenario", "Vehicles", "Algorithm", "Seed", "Steps"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    for k in 0..windows {
        let (a, b) = (k as u64 * WINDOW / 1000, (k as u64 + 1) * WINDOW / 1000);
        header.push(format!("{a}-{b}K"));
    }
    header.push("Final eval".into());
    let mut rows = Vec::new();
    for g in picked {
        for r in &g.runs {
            if r.curve.is_empty() {
                continue;
            }
            let mut row = vec![
                g.key.scenario.clone(),
                g.key.vehicles.map_or("-".into(), |v| v.to_string()),
                g.key.label.clone(),
                r.config.seed.to_string(),
                r.curve.last().map_or("-".into(), |p| p.step.to_string()),
            ];
            row.extend(window_means(&r.curve, windows).into_iter().map(cell));
            row.push(f2(r.evals.get("test").map(|e| e.summary.reward)));
            rows.push(row);
        }
    }
    vec![Table {
        id: "learning-windows".into(),
        title: "Learning over time, per seed".into(),
        caption: format!(
            "The greedy test episode after every training episode (train.csv), by {}K-step window of \
             training (the last window also holds the few steps past its end): mean reward, and in \
             brackets the share of those episodes with a collision. \
             Every seed of each algorithm at the main platoon size, its scenario's default eps_c. A \
             late collapse or an oscillation shows as a worse last window; the final evaluation (the \
             50 reference seeds, last column) is of the final model only, as in the paper.",
            WINDOW / 1000
        ),
        header,
        rows,
    }]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(step: u64, reward: f64, c: Option<u8>) -> CurvePoint {
        CurvePoint {
            step,
            reward,
            test_collided: c,
        }
    }

    #[test]
    fn points_fall_in_their_window_and_are_averaged() {
        // Window 0: steps 240 and 99_999 (-10, -20 -> -15; 1 of 2 collided);
        // window 1: step 100_000 (-40, none collided); window 2 empty;
        // window 3, the last: steps 300_000 and 400_560, past its end
        // (-1, -3 -> -2, both collided).
        let c = [
            p(240, -10.0, Some(1)),
            p(99_999, -20.0, Some(0)),
            p(100_000, -40.0, Some(0)),
            p(300_000, -1.0, Some(1)),
            p(400_560, -3.0, Some(1)),
        ];
        assert_eq!(
            window_means(&c, 4),
            vec![
                Some((-15.0, Some(0.5))),
                Some((-40.0, Some(0.0))),
                None,
                Some((-2.0, Some(1.0)))
            ]
        );
        // Without the collision column: the reward alone.
        let c = [p(5, -3.0, None), p(7, -5.0, None)];
        assert_eq!(window_means(&c, 1), vec![Some((-4.0, None))]);
        assert_eq!(cell(Some((-4.0, None))), "-4");
        assert_eq!(cell(Some((-15.4, Some(0.5)))), "-15 (50%)");
        assert_eq!(cell(None), "-");
    }
}

//! The study tables: every group's reward with the statistics that few
//! seeds call for ([`super::stats`]: interquartile mean, 95% bootstrap
//! intervals), and each study cell against its default configuration
//! (difference of means with its interval, probability of improvement).

use super::figures::{Figure, IntervalRow, Kind};
use super::load::default_eps_c;
use super::paper;
use super::plots::slug;
use super::stats::{
    difference_interval, iqm, iqm_interval, mean, mean_interval, probability_of_improvement,
};
use super::tables::{Data, Group, Table, f2};

/// A stable seed for a row's bootstrap (FNV-1a of its key), so that a
/// report is the same bytes every time and rows do not share resamples.
pub(super) fn seed_of(key: &str) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for b in key.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Each seed's value of evaluation `eval`, in seed order.
fn values(g: &Group, eval: &str) -> Vec<f64> {
    g.runs
        .iter()
        .filter_map(|r| r.evals.get(eval).map(|e| e.summary.reward))
        .collect()
}

/// `(episodes with a collision, episodes, seeds with any)` of `eval`.
fn collisions(g: &Group, eval: &str) -> (usize, usize, usize) {
    let mut out = (0, 0, 0);
    for r in &g.runs {
        if let Some(e) = r.evals.get(eval) {
            out.0 += e.summary.collisions;
            out.1 += e.summary.episodes;
            out.2 += usize::from(e.summary.collisions > 0);
        }
    }
    out
}

fn interval(i: super::stats::Interval) -> String {
    format!("[{}, {}]", f2(Some(i.lo)), f2(Some(i.hi)))
}

fn eps(g: &Group) -> String {
    g.key
        .eps_c()
        .map(|e| format!("{e:e}"))
        .unwrap_or_else(|| "-".into())
}

/// The label without its study variant (`MACACC [ref]` -> `MACACC`).
pub(super) fn base_label(label: &str) -> &str {
    label.split(" [").next().unwrap_or(label)
}

/// The training length of a group's runs (the largest, for display).
fn steps(g: &Group) -> String {
    g.runs
        .iter()
        .filter_map(|r| r.curve.last().map(|p| p.step))
        .max()
        .map(|s| s.to_string())
        .unwrap_or_else(|| "-".into())
}

/// Every platoon group of at least two seeds with a `test` evaluation.
fn study_groups<'d, 'a>(data: &'d Data<'a>) -> impl Iterator<Item = &'d Group<'a>> {
    data.groups
        .iter()
        .filter(|g| g.key.environment == "cacc" && values(g, "test").len() >= 2)
}

/// The reward of every group with its uncertainty.
fn uncertainty_table(data: &Data) -> Table {
    let mut rows = Vec::new();
    for g in study_groups(data) {
        let key = format!("{:?}", g.key);
        let t = values(g, "test");
        let v = values(g, "validation");
        let (c, n, s) = collisions(g, "test");
        rows.push(vec![
            g.key.scenario.clone(),
            g.key.vehicles.map_or("-".into(), |v| v.to_string()),
            g.key.label.clone(),
            eps(g),
            steps(g),
            t.len().to_string(),
            f2(Some(mean(&t))),
            interval(mean_interval(&t, seed_of(&key))),
            f2(Some(iqm(&t))),
            interval(iqm_interval(&t, seed_of(&format!("{key} iqm")))),
            if v.is_empty() {
                "-".into()
            } else {
                f2(Some(mean(&v)))
            },
            format!("{c}/{n}"),
            format!("{s}/{}", t.len()),
        ]);
    }
    Table {
        id: "study-uncertainty".into(),
        title: "Study: rewards with their uncertainty".into(),
        caption: "Every platoon group of two or more seeds: evaluation reward on the 50 reference seeds \
                  (test), its mean over seeds with a 95% percentile bootstrap interval (2000 resamples of \
                  the seeds), the interquartile mean (IQM: the middle half of the seeds) with its interval, \
                  the mean on the 50 validation seeds (3000, 3010, ..., disjoint from test and training; \
                  settings are chosen on these), episodes with a collision and seeds with any. Steps: \
                  training steps of the runs (the paper's are 1M)."
            .into(),
        header: [
            "Scenario", "Vehicles", "Group", "eps_c", "Steps", "Seeds", "Mean", "95% CI", "IQM",
            "IQM 95% CI", "Validation mean", "Collisions", "Seeds colliding",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect(),
        rows,
    }
}

/// The default configuration a study cell is compared with: the same
/// scenario, size and algorithm, no variant, the scenario's default eps_c.
fn baseline<'d, 'a>(data: &'d Data<'a>, g: &Group) -> Option<&'d Group<'a>> {
    let base = base_label(&g.key.label);
    let b = data.main_group(&g.key.environment, &g.key.scenario, g.key.vehicles, base)?;
    (b.key != g.key).then_some(b)
}

/// Each study cell against its default.
fn comparison_table(data: &Data) -> Table {
    let mut rows = Vec::new();
    for g in study_groups(data) {
        let Some(b) = baseline(data, g) else {
            continue;
        };
        let (x, y) = (values(g, "test"), values(b, "test"));
        if y.len() < 2 {
            continue;
        }
        let key = format!("{:?} vs {:?}", g.key, b.key);
        let (vx, vy) = (values(g, "validation"), values(b, "validation"));
        rows.push(vec![
            g.key.scenario.clone(),
            g.key.vehicles.map_or("-".into(), |v| v.to_string()),
            g.key.label.clone(),
            eps(g),
            format!("{} ({})", b.key.label, eps(b)),
            format!("{}/{}", x.len(), y.len()),
            f2(Some(mean(&x) - mean(&y))),
            interval(difference_interval(&x, &y, seed_of(&key))),
            f2(Some(probability_of_improvement(&x, &y))),
            if vx.len() >= 2 && vy.len() >= 2 {
                f2(Some(mean(&vx) - mean(&vy)))
            } else {
                "-".into()
            },
            f2(if vx.len() >= 2 && vy.len() >= 2 {
                Some(probability_of_improvement(&vx, &vy))
            } else {
                None
            }),
        ]);
    }
    Table {
        id: "study-comparisons".into(),
        title: "Study: each setting against the default".into(),
        caption: "Each group that differs from its algorithm's default configuration (a reference \
                  switch, another eps_c, a critic learning rate, a schedule) against that default at \
                  the same scenario and size: the difference of mean test rewards (positive: better) \
                  with a 95% bootstrap interval (each group's seeds resampled on their own), and the \
                  probability that a seed of the setting beats a seed of the default (0.5: no \
                  difference); the same on the validation seeds, which are the ones to choose on."
            .into(),
        header: [
            "Scenario", "Vehicles", "Group", "eps_c", "Against", "Seeds", "Difference", "95% CI",
            "P(improvement)", "Validation difference", "Validation P(improvement)",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect(),
        rows,
    }
}

/// The study tables, in report order.
pub fn tables(data: &Data) -> Vec<Table> {
    vec![uncertainty_table(data), comparison_table(data)]
}

/// The algorithm a group's figure belongs to: QMACACC(n) is MACACC's.
fn family(label: &str) -> &str {
    let base = base_label(label);
    if base.starts_with("QMACACC(") {
        "MACACC"
    } else {
        base
    }
}

/// Whether a group is a study cell: a variant, or another eps_c than its
/// scenario's default.
fn is_cell(g: &Group) -> bool {
    g.key.label.contains(" [")
        || matches!((g.key.eps_c(), default_eps_c(&g.key.scenario)), (Some(e), Some(d)) if e != d)
}

/// A figure's row name: the group, its eps_c when not the scenario's
/// default, and its seed count.
fn row_label(g: &Group, seeds: usize) -> String {
    let eps = match (g.key.eps_c(), default_eps_c(&g.key.scenario)) {
        (Some(e), Some(d)) if e != d => format!(", eps_c {e:e}"),
        _ => String::new(),
    };
    format!("{}{eps} ({seeds} seeds)", g.key.label)
}

/// The study's rewards as interval plots (rliable's style): for each
/// scenario, size and algorithm with a study cell, one row per group of
/// that algorithm (its default, QMACACC(n) with MACACC, every cell), each
/// with its seeds, their mean and the mean's 95% bootstrap interval (the
/// uncertainty table's numbers), and at 8 vehicles the paper's Table I
/// value of each algorithm shown as a dashed line.
pub fn figures(data: &Data) -> Vec<Figure> {
    let groups: Vec<&Group> = study_groups(data).collect();
    let mut figs = Vec::new();
    let mut done: Vec<(String, Option<usize>, String)> = Vec::new();
    for g in &groups {
        let fam = family(&g.key.label).to_string();
        let key = (g.key.scenario.clone(), g.key.vehicles, fam.clone());
        if done.contains(&key) {
            continue;
        }
        done.push(key);
        let members: Vec<&&Group> = groups
            .iter()
            .filter(|h| {
                h.key.scenario == g.key.scenario
                    && h.key.vehicles == g.key.vehicles
                    && family(&h.key.label) == fam
            })
            .collect();
        if members.len() < 2 || !members.iter().any(|h| is_cell(h)) {
            continue;
        }
        let sc = &g.key.scenario;
        let rows: Vec<IntervalRow> = members
            .iter()
            .map(|h| {
                let t = values(h, "test");
                let ci = mean_interval(&t, seed_of(&format!("{:?}", h.key)));
                IntervalRow {
                    label: row_label(h, t.len()),
                    mean: mean(&t),
                    lo: ci.lo,
                    hi: ci.hi,
                    seeds: t,
                }
            })
            .collect();
        let mut refs: Vec<(String, f64)> = Vec::new();
        if g.key.vehicles == Some(8) {
            for h in &members {
                let base = base_label(&h.key.label);
                if let Some(p) = paper::find(paper::TABLE_I, sc, base) {
                    let name = format!("paper: {base} ({p:.2})");
                    if !refs.iter().any(|r| r.0 == name) {
                        refs.push((name, p));
                    }
                }
            }
        }
        let n = g
            .key
            .vehicles
            .map_or(String::new(), |v| format!(", N = {v}"));
        figs.push(Figure {
            id: slug(&format!(
                "study-{sc}-{}-{fam}",
                g.key.vehicles.map_or("any".into(), |v| format!("n{v}"))
            )),
            title: format!("Study: {fam}, {sc}{n}"),
            caption: format!(
                "Evaluation reward on the 50 reference seeds of every {fam} group with two or more seeds \
                 (scenario {sc}{n}): each seed (open circles), the mean over seeds (filled) and its 95% \
                 percentile bootstrap interval (bar), as in the uncertainty table; dashed lines: the \
                 paper's Table I values (8 vehicles, 3-seed means without a spread). Training steps and \
                 collisions per group are in the uncertainty table."
            ),
            x_label: "Evaluation reward".into(),
            y_label: String::new(),
            kind: Kind::Intervals { rows, refs },
        });
    }
    figs
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::load::{Run, fixtures};

    /// A run of MACACC (catchup, 8 vehicles) with `extra` config lines, a
    /// test reward and a validation reward one better.
    fn run(seed: u64, extra: &str, reward: f64, collisions: usize) -> Run {
        let text = format!(
            "[env]\nscenario = \"catchup\"\nvehicles = 8\n[train]\nalgorithm = \"macacc\"\nseed = {seed}\n{extra}"
        );
        fixtures::run(
            &format!("/runs/{seed}{extra}"),
            &text,
            reward,
            collisions,
            Some(reward + 1.0),
        )
    }

    #[test]
    fn a_variant_is_compared_with_its_default() {
        let clip = "[reference]\nglobal_clip = true\n";
        let runs: Vec<Run> = (1..=4)
            .map(|s| run(s, "", -100.0 - s as f64, 0))
            .chain((1..=4).map(|s| run(s, clip, -50.0 - s as f64, usize::from(s == 2))))
            .collect();
        let data = Data::new(&runs);
        let [u, c] = <[Table; 2]>::try_from(tables(&data)).unwrap();
        assert_eq!(u.rows.len(), 2);
        // The default: mean of -101..-104 = -102.5; IQM of 4 seeds drops one
        // at each end: mean(-102, -103) = -102.5.
        let d = u.rows.iter().find(|r| r[2] == "MACACC").unwrap();
        assert_eq!(
            (d[6].as_str(), d[8].as_str(), d[10].as_str()),
            ("-102.50", "-102.50", "-101.50")
        );
        let v = u.rows.iter().find(|r| r[2] == "MACACC [clip]").unwrap();
        assert_eq!((v[11].as_str(), v[12].as_str()), ("1/200", "1/4"));
        // One comparison: +50 exactly, every pair won.
        assert_eq!(c.rows.len(), 1);
        let r = &c.rows[0];
        assert_eq!(r[2], "MACACC [clip]");
        assert_eq!(
            (r[6].as_str(), r[8].as_str(), r[9].as_str(), r[10].as_str()),
            ("50.00", "1.00", "50.00", "1.00")
        );
        // The interval of a constant shift brackets it, within the spread
        // of the seeds (range 3 on each side).
        let ci: Vec<f64> = r[7]
            .trim_matches(|c| c == '[' || c == ']')
            .split(", ")
            .map(|x| x.parse().unwrap())
            .collect();
        assert!(
            ci[0] <= 50.0 && 50.0 <= ci[1] && ci[0] >= 47.0 && ci[1] <= 53.0,
            "{ci:?}"
        );
    }

    #[test]
    fn a_variant_gets_an_interval_figure_beside_its_default_and_the_paper() {
        let clip = "[reference]\nglobal_clip = true\n";
        let defaults: Vec<Run> = (1..=4).map(|s| run(s, "", -100.0 - s as f64, 0)).collect();
        // Defaults alone are no study: no figure.
        assert!(figures(&Data::new(&defaults)).is_empty());
        let runs: Vec<Run> = defaults
            .into_iter()
            .chain((1..=4).map(|s| run(s, clip, -50.0 - s as f64, 0)))
            .collect();
        let figs = figures(&Data::new(&runs));
        assert_eq!(figs.len(), 1);
        let f = &figs[0];
        assert_eq!(f.id, "study-catchup-n8-macacc");
        let Kind::Intervals { rows, refs } = &f.kind else {
            panic!("not an interval plot: {:?}", f.kind);
        };
        let labels: Vec<&str> = rows.iter().map(|r| r.label.as_str()).collect();
        assert_eq!(labels, ["MACACC (4 seeds)", "MACACC [clip] (4 seeds)"]);
        // Means by hand; each interval inside its seeds' range and
        // around its mean.
        for (row, mean, lo, hi) in [
            (&rows[0], -102.5, -104.0, -101.0),
            (&rows[1], -52.5, -54.0, -51.0),
        ] {
            assert_eq!(row.mean, mean);
            assert_eq!(row.seeds.len(), 4);
            assert!(
                lo <= row.lo && row.lo <= mean && mean <= row.hi && row.hi <= hi,
                "{row:?}"
            );
        }
        // The paper's catchup MACACC (Table I), once.
        assert_eq!(refs, &[("paper: MACACC (-50.44)".to_string(), -50.44)]);
        // It renders, with its row names.
        let svg = crate::report::figures::svg(f).unwrap();
        assert!(svg.contains("MACACC [clip] (4 seeds)"));
    }
}

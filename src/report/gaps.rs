//! "Why our numbers differ from the paper's": every reward of the paper's
//! Tables I and III, and every collision count of its Tables II and IV,
//! against the 95% bootstrap interval of our seeds' mean; the rows where
//! the paper's value lies outside it, each with its finding from an
//! explanations file (`docs/paper-gaps.toml`), written by people from
//! measurements, or "not explained yet". Which rows are listed is
//! computed, never chosen by hand: a row leaves the table when new seeds
//! bring the paper's value inside the interval, and its explanation is
//! then reported as unused.

use std::collections::BTreeSet;
use std::path::Path;

use anyhow::{Context, Result, bail};
use serde::Deserialize;

use super::load::{ALL_SWITCHES_TAG, SWITCH_TAGS};
use super::paper;
use super::stats::{Interval, mean, mean_interval};
use super::study::{base_label, seed_of};
use super::tables::{Data, Group, Table, f2};

/// The paper's tables a finding can be about.
const TABLES: [&str; 4] = ["I", "II", "III", "IV"];

/// One finding of the explanations file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Finding {
    /// "I" or "III" (the reward), "II" or "IV" (the collisions).
    pub table: String,
    pub scenario: String,
    /// The paper's label (`MACACC`, `QMACACC(1)`, ...).
    pub algorithm: String,
    /// What the measurements show, with where they are.
    pub finding: String,
}

/// A claim of the paper's text (no table number) and what we measured.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Claim {
    /// Where in the paper (`section V-D, Fig. 7`).
    pub section: String,
    pub claim: String,
    pub finding: String,
}

/// The explanations file.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Explanations {
    #[serde(default, rename = "gap")]
    pub gaps: Vec<Finding>,
    #[serde(default, rename = "claim")]
    pub claims: Vec<Claim>,
}

/// The paper's rows a table has: `(scenario, label)`.
fn paper_rows(table: &str) -> Vec<(&'static str, &'static str)> {
    match table {
        "I" => paper::TABLE_I.iter().map(|r| (r.0, r.1)).collect(),
        "III" => paper::TABLE_III.iter().map(|r| (r.0, r.1)).collect(),
        "II" => paper::TABLE_II.iter().map(|r| (r.0, r.1)).collect(),
        "IV" => paper::TABLE_IV.iter().map(|r| (r.0, r.1)).collect(),
        _ => Vec::new(),
    }
}

impl Explanations {
    /// Parse and check: every finding names a row the paper has, once.
    pub fn parse(text: &str) -> Result<Self> {
        let e: Explanations = toml::from_str(text).context(
            "not an explanations file: allowed [[gap]] tables (table, scenario, algorithm, finding) \
             and [[claim]] tables (section, claim, finding)",
        )?;
        let mut seen = BTreeSet::new();
        for (i, g) in e.gaps.iter().enumerate() {
            if !TABLES.contains(&g.table.as_str()) {
                bail!(
                    "gap {}: table {:?}: allowed {}",
                    i + 1,
                    g.table,
                    TABLES.join(", ")
                );
            }
            let rows = paper_rows(&g.table);
            if !rows
                .iter()
                .any(|(s, a)| *s == g.scenario && *a == g.algorithm)
            {
                let have: Vec<String> = rows.iter().map(|(s, a)| format!("{s} {a}")).collect();
                bail!(
                    "gap {}: the paper's Table {} has no row {} {}: allowed {}",
                    i + 1,
                    g.table,
                    g.scenario,
                    g.algorithm,
                    have.join(", ")
                );
            }
            if g.finding.trim().is_empty() {
                bail!("gap {}: its finding is empty", i + 1);
            }
            if !seen.insert((g.table.clone(), g.scenario.clone(), g.algorithm.clone())) {
                bail!(
                    "gap {}: Table {} {} {} is explained twice",
                    i + 1,
                    g.table,
                    g.scenario,
                    g.algorithm
                );
            }
        }
        for (i, c) in e.claims.iter().enumerate() {
            if c.claim.trim().is_empty() || c.finding.trim().is_empty() {
                bail!(
                    "claim {}: its claim and its finding must not be empty",
                    i + 1
                );
            }
        }
        Ok(e)
    }

    /// Read and check a file.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = crate::io::read_bounded(path, 1 << 20)
            .with_context(|| format!("cannot read the explanations file {}", path.display()))?;
        let text = String::from_utf8(bytes)
            .with_context(|| format!("the explanations file {} is not UTF-8", path.display()))?;
        Self::parse(&text).with_context(|| format!("explanations file {}", path.display()))
    }

    fn finding(&self, table: &str, scenario: &str, algorithm: &str) -> Option<&str> {
        self.gaps
            .iter()
            .find(|g| g.table == table && g.scenario == scenario && g.algorithm == algorithm)
            .map(|g| g.finding.as_str())
    }
}

/// Each seed's evaluation reward.
fn rewards(g: &Group, eval: &str) -> Vec<f64> {
    g.runs
        .iter()
        .filter_map(|r| r.evals.get(eval).map(|e| e.summary.reward))
        .collect()
}

/// Each seed's share of evaluation episodes with a collision.
fn collision_shares(g: &Group, eval: &str) -> Vec<f64> {
    g.runs
        .iter()
        .filter_map(|r| r.evals.get(eval))
        .filter(|e| e.summary.episodes > 0)
        .map(|e| e.summary.collisions as f64 / e.summary.episodes as f64)
        .collect()
}

/// The training length of a group (the largest, for display).
fn steps(g: &Group) -> String {
    g.runs
        .iter()
        .filter_map(|r| r.curve.last().map(|p| p.step))
        .max()
        .map_or_else(|| "-".into(), |s| s.to_string())
}

/// A row of the paper's Table I or III: `(scenario, label, reward)`.
type PaperReward = (&'static str, &'static str, f64);

/// A gap: the paper's value outside our interval.
struct Row {
    table: &'static str,
    scenario: &'static str,
    label: &'static str,
    seeds: usize,
    steps: String,
    ours: f64,
    ci: Interval,
    paper: f64,
    /// Collisions are shown as episodes out of 50.
    per_50: bool,
    /// `(k, n)` of [`subsets_reaching`] for 3-seed means.
    draws: (usize, usize),
    /// The same quantity with the reference trainer's switches on (see
    /// [`with_switches`]).
    switched: String,
}

/// How often a mean of `k` of our seeds is at least as far towards the
/// paper's value `p` as `p` itself: `(subsets that reach it, subsets)`,
/// over every `k`-subset of `x` (the paper's values are means of `k`
/// seeds). Many subsets reaching it: the paper's value is an ordinary
/// draw of `k` of our seeds; none: not a matter of which seeds.
pub fn subsets_reaching(x: &[f64], k: usize, p: f64) -> (usize, usize) {
    if k == 0 || x.len() < k {
        return (0, 0);
    }
    let better = p >= mean(x);
    let (mut hit, mut all) = (0, 0);
    // Indices of the current subset, in increasing order.
    let mut idx: Vec<usize> = (0..k).collect();
    loop {
        let m = idx.iter().map(|&i| x[i]).sum::<f64>() / k as f64;
        all += 1;
        hit += usize::from(if better { m >= p } else { m <= p });
        // The next subset in lexicographic order.
        let mut i = k;
        while i > 0 && idx[i - 1] == x.len() - k + i - 1 {
            i -= 1;
        }
        if i == 0 {
            return (hit, all);
        }
        idx[i - 1] += 1;
        for j in i..k {
            idx[j] = idx[j - 1] + 1;
        }
    }
}

/// Whether a group label names a cell with reference switches on
/// (`MACACC [clip, seq, rollout]`, `QMACACC(1) [ref]`).
fn is_switched(label: &str) -> bool {
    label
        .split_once(" [")
        .and_then(|(_, v)| v.strip_suffix(']'))
        .is_some_and(|v| {
            v.split(", ")
                .any(|t| t == ALL_SWITCHES_TAG || SWITCH_TAGS.iter().any(|s| s.1 == t))
        })
}

/// Every cell of `label` (for MACACC also QMACACC(1), the path the
/// reference code runs for MACACC) with reference switches on, at the
/// row's scenario and 8 vehicles: its mean and 95% interval of the same
/// quantity, and whether the paper's value lies inside; "-" for none.
fn with_switches(
    data: &Data,
    scenario: &str,
    label: &str,
    values: impl Fn(&Group) -> Vec<f64>,
    paper: f64,
    scale: f64,
) -> String {
    let mut out = Vec::new();
    for g in data.groups.iter().filter(|g| {
        g.key.environment == "cacc"
            && g.key.scenario == scenario
            && g.key.vehicles == Some(8)
            && is_switched(&g.key.label)
    }) {
        let base = base_label(&g.key.label);
        if base != label && !(label == "MACACC" && base == "QMACACC(1)") {
            continue;
        }
        let x = values(g);
        if x.len() < 2 {
            continue;
        }
        let ci = mean_interval(&x, seed_of(&format!("gap switched {:?}", g.key)));
        let inside = if paper >= ci.lo && paper <= ci.hi {
            "paper inside"
        } else {
            "paper outside"
        };
        out.push(format!(
            "{} ({} seeds): {} [{}, {}], {inside}",
            g.key.label,
            x.len(),
            f2(Some(mean(&x) * scale)),
            f2(Some(ci.lo * scale)),
            f2(Some(ci.hi * scale)),
        ));
    }
    if out.is_empty() {
        "-".into()
    } else {
        out.join("; ")
    }
}

/// Every comparable row (ours: two seeds or more) and whether it is a gap.
fn compare(data: &Data) -> (Vec<Row>, usize) {
    let mut gaps = Vec::new();
    let mut compared = 0;
    let per_episode = |c: u32| f64::from(c) / f64::from(paper::EVAL_EPISODES);
    let rewards_of = |t: &'static str, eval: &'static str, rows: &'static [PaperReward]| {
        rows.iter()
            .map(move |&(sc, label, p)| (t, eval, sc, label, p, false))
    };
    let collisions_of =
        move |t: &'static str, eval: &'static str, rows: &'static [paper::MetricRow]| {
            rows.iter()
                .map(move |r| (t, eval, r.0, r.1, per_episode(r.4), true))
        };
    let candidates = rewards_of("I", "test", paper::TABLE_I)
        .chain(rewards_of("III", "unseen", paper::TABLE_III))
        .chain(collisions_of("II", "test", paper::TABLE_II))
        .chain(collisions_of("IV", "unseen", paper::TABLE_IV));
    for (table, eval, scenario, label, p, collisions) in candidates {
        let Some(g) = data.main_group("cacc", scenario, Some(8), label) else {
            continue;
        };
        let of = |g: &Group| {
            if collisions {
                collision_shares(g, eval)
            } else {
                rewards(g, eval)
            }
        };
        let x = of(g);
        if x.len() < 2 {
            continue;
        }
        compared += 1;
        let ci = mean_interval(&x, seed_of(&format!("gap {table} {scenario} {label}")));
        if p >= ci.lo && p <= ci.hi {
            continue;
        }
        let scale = if collisions { 50.0 } else { 1.0 };
        gaps.push(Row {
            table,
            scenario,
            label,
            seeds: x.len(),
            steps: steps(g),
            ours: mean(&x) * scale,
            ci: Interval {
                lo: ci.lo * scale,
                hi: ci.hi * scale,
            },
            paper: p * scale,
            per_50: collisions,
            draws: subsets_reaching(&x, paper::SEEDS, p),
            switched: with_switches(data, scenario, label, of, p, scale),
        });
    }
    (gaps, compared)
}

/// The section's tables (the gaps, then the paper's claims if any) and
/// the notes: explanations left unused because their row is no gap.
pub fn tables(data: &Data, ex: Option<&Explanations>) -> (Vec<Table>, Vec<String>) {
    let (gaps, compared) = compare(data);
    let mut notes = Vec::new();
    let mut rows = Vec::new();
    for r in &gaps {
        let finding = ex
            .and_then(|e| e.finding(r.table, r.scenario, r.label))
            .unwrap_or("Not explained yet.");
        let what = if r.per_50 {
            "collisions per 50"
        } else {
            "reward"
        };
        rows.push(vec![
            r.table.to_string(),
            r.scenario.to_string(),
            r.label.to_string(),
            what.to_string(),
            r.seeds.to_string(),
            r.steps.clone(),
            f2(Some(r.ours)),
            format!("[{}, {}]", f2(Some(r.ci.lo)), f2(Some(r.ci.hi))),
            f2(Some(r.paper)),
            f2(Some(r.ours - r.paper)),
            format!("{}/{}", r.draws.0, r.draws.1),
            r.switched.clone(),
            finding.to_string(),
        ]);
    }
    if let Some(e) = ex {
        for g in &e.gaps {
            let listed = gaps
                .iter()
                .any(|r| r.table == g.table && r.scenario == g.scenario && r.label == g.algorithm);
            if !listed {
                notes.push(format!(
                    "explanation of Table {} {} {} not shown: that row is not outside our interval \
                     (or has fewer than two seeds) in these runs",
                    g.table, g.scenario, g.algorithm
                ));
            }
        }
    }
    let mut out = vec![Table {
        id: "paper-gaps".into(),
        title: "Why our numbers differ from the paper's".into(),
        caption: format!(
            "Every value of the paper's Tables I and III (reward) and II and IV (episodes with a \
             collision, out of 50) at N = 8 that lies outside the 95% percentile bootstrap interval of \
             our seeds' mean (2000 resamples of the seeds; collisions as each seed's share of its \
             episodes, times 50): {} of the {} rows we can compare (two seeds or more). With 3 seeds \
             the interval is the range of the seeds' values; the paper's own value is a mean of its \
             seeds, whose spread it does not give. Ours minus paper: positive is a better reward or \
             more collisions. 3-seed means reaching the paper: of every mean of 3 of our seeds (the \
             paper's values are means of 3), how many are at least as far towards the paper's value as \
             it is: many say the paper's value is an ordinary draw of 3 of our seeds, none that no \
             choice of seeds gives it. With the reference switches: the same quantity for each cell of the \
             algorithm trained with the reference trainer's switches on (for MACACC also the \
             reference's own QMACACC(1) path), and whether the paper's value is inside its interval. \
             The findings are written from measurements (docs/paper-gaps.toml, \
             passed as `--explanations`); the rows are chosen by the numbers.",
            gaps.len(),
            compared
        ),
        header: [
            "Table",
            "Scenario",
            "Algorithm",
            "Quantity",
            "Seeds",
            "Steps",
            "Ours",
            "95% CI",
            "Paper",
            "Ours - paper",
            "3-seed means reaching the paper",
            "With the reference switches",
            "Finding",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect(),
        rows,
    }];
    if let Some(e) = ex.filter(|e| !e.claims.is_empty()) {
        out.push(Table {
            id: "paper-claims".into(),
            title: "The paper's claims without a table number".into(),
            caption:
                "Statements of the paper's text that no table gives a number for, and what our \
                      runs show (docs/paper-gaps.toml)."
                    .into(),
            header: ["Paper", "Claim", "Finding"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
            rows: e
                .claims
                .iter()
                .map(|c| vec![c.section.clone(), c.claim.clone(), c.finding.clone()])
                .collect(),
        });
    }
    (out, notes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::load::{Run, fixtures};

    /// A finished 8-vehicle run of `algorithm` with its test reward and
    /// collisions out of 50.
    fn run(scenario: &str, algorithm: &str, seed: u64, reward: f64, collisions: usize) -> Run {
        let text = format!(
            "[env]\nscenario = \"{scenario}\"\nvehicles = 8\n[train]\nalgorithm = \"{algorithm}\"\nseed = {seed}\n"
        );
        let dir = format!("/runs/{scenario}{algorithm}{seed}");
        fixtures::run(&dir, &text, reward, collisions, None)
    }

    /// [`run`] with the reference switches of `extra` (a `[reference]`
    /// table's lines).
    fn switched(scenario: &str, algorithm: &str, extra: &str, seed: u64, reward: f64) -> Run {
        let text = format!(
            "[env]\nscenario = \"{scenario}\"\nvehicles = 8\n[train]\nalgorithm = \"{algorithm}\"\nseed = {seed}\n\
             [consensus]\nquantize = {}\n[reference]\n{extra}",
            u32::from(extra.contains("quantizer"))
        );
        let dir = format!("/runs/{scenario}{algorithm}{extra}{seed}");
        fixtures::run(&dir, &text, reward, 0, None)
    }

    #[test]
    fn a_row_is_a_gap_exactly_when_the_papers_value_is_outside_our_seeds_interval() {
        // Three seeds: every resample mean lies in [min, max], and each
        // end has probability 1/27 > 2.5%, so the interval is the range.
        // MACACC catchup: paper -50.44, ours -60..-52 (a gap, 6.44 worse).
        // ConseNet catchup: paper -94.67, ours -120..-60 (inside).
        // DIAL catchup: one seed only (not compared).
        // IA2C catchup: paper 0 collisions; ours 0, 10 and 20 of 50:
        // reward inside (paper -241.38), collisions inside ([0, 20]).
        // CommNet slowdown: paper 38 of 50 collide; ours 50 of 50 each.
        let mut runs = vec![run("catchup", "dial", 1, -500.0, 0)];
        for (s, r) in [(1, -52.0), (2, -56.0), (3, -60.0)] {
            runs.push(run("catchup", "macacc", s, r, 0));
        }
        for (s, r) in [(1, -60.0), (2, -90.0), (3, -120.0)] {
            runs.push(run("catchup", "consenet", s, r, 0));
        }
        for (s, c) in [(1, 0), (2, 10), (3, 20)] {
            runs.push(run("catchup", "ia2c", s, -220.0 - s as f64 * 10.0, c));
        }
        for s in 1..=3 {
            runs.push(run("slowdown", "commnet", s, -2570.0 - s as f64 * 10.0, 50));
        }
        // MACACC catchup with one switch: -51..-49, the paper inside; the
        // reference's QMACACC(1) path: -40..-30, the paper outside; one
        // seed of a third cell is not compared.
        for (s, r) in [(1, -49.0), (2, -50.0), (3, -51.0)] {
            runs.push(switched("catchup", "macacc", "global_clip = true\n", s, r));
        }
        let all = "global_clip = true\nrollout_value = true\nquantizer = true\nsequential_consensus = true\n";
        for (s, r) in [(1, -30.0), (2, -35.0), (3, -40.0)] {
            runs.push(switched("catchup", "macacc", all, s, r));
        }
        runs.push(switched(
            "catchup",
            "macacc",
            "rollout_value = true\n",
            1,
            -10.0,
        ));
        let data = Data::new(&runs);
        let ex = Explanations::parse(
            "[[gap]]\ntable = \"I\"\nscenario = \"catchup\"\nalgorithm = \"MACACC\"\nfinding = \"seed luck\"\n\
             [[gap]]\ntable = \"I\"\nscenario = \"catchup\"\nalgorithm = \"ConseNet\"\nfinding = \"stale\"\n",
        )
        .unwrap();
        let (tabs, notes) = tables(&data, Some(&ex));
        assert_eq!(tabs.len(), 1, "no claims, no claims table");
        let t = &tabs[0];
        let got: Vec<(&str, &str, &str, &str, &str, &str, &str)> = t
            .rows
            .iter()
            .map(|r| (&*r[0], &*r[2], &*r[3], &*r[6], &*r[7], &*r[9], &*r[12]))
            .collect();
        assert_eq!(
            got,
            vec![
                (
                    "I",
                    "MACACC",
                    "reward",
                    "-56.00",
                    "[-60.00, -52.00]",
                    "-5.56",
                    "seed luck"
                ),
                (
                    "II",
                    "CommNet",
                    "collisions per 50",
                    "50.00",
                    "[50.00, 50.00]",
                    "12.00",
                    "Not explained yet."
                ),
            ]
        );
        // Three seeds: one 3-seed mean, the gap's own.
        assert_eq!(
            (t.rows[0][10].as_str(), t.rows[1][10].as_str()),
            ("0/1", "0/1")
        );
        assert_eq!(
            t.rows[0][11],
            "MACACC [clip] (3 seeds): -50.00 [-51.00, -49.00], paper inside; \
             QMACACC(1) [ref] (3 seeds): -35.00 [-40.00, -30.00], paper outside"
        );
        assert_eq!(t.rows[1][11], "-");
        // Compared: I for MACACC, ConseNet, IA2C, CommNet; II for the same
        // four (DIAL has one seed; nothing has an unseen evaluation).
        assert!(t.caption.contains("2 of the 8 rows"), "{}", t.caption);
        assert_eq!(notes.len(), 1);
        assert!(notes[0].contains("Table I catchup ConseNet"), "{notes:?}");
    }

    #[test]
    fn three_seed_means_are_counted_over_every_subset() {
        // Seeds 0, 1, 2, 3: the 4 subsets of 3 have means 1, 4/3, 5/3, 2.
        let x = [0.0, 1.0, 2.0, 3.0];
        assert_eq!(subsets_reaching(&x, 3, 1.5), (2, 4)); // 5/3 and 2
        assert_eq!(subsets_reaching(&x, 3, 2.0), (1, 4)); // equal counts
        assert_eq!(subsets_reaching(&x, 3, 2.5), (0, 4));
        // Below our mean (1.5): the subsets at or below it.
        assert_eq!(subsets_reaching(&x, 3, 1.2), (1, 4)); // 1
        assert_eq!(subsets_reaching(&x, 3, -1.0), (0, 4));
        // C(8, 3) = 56 subsets; a value beyond every seed is reached by none.
        let y: Vec<f64> = (0..8).map(f64::from).collect();
        assert_eq!(subsets_reaching(&y, 3, 100.0), (0, 56));
        // Three distinct of 0..7 with a sum of at least 18: only {5, 6, 7}.
        assert_eq!(subsets_reaching(&y, 3, 6.0), (1, 56));
        // A sum of at least 15: {a, 6, 7} for a = 2..5, {3, 5, 7}, {4, 5, 7}
        // and {4, 5, 6}.
        assert_eq!(subsets_reaching(&y, 3, 5.0), (7, 56));
        assert_eq!(subsets_reaching(&[1.0, 2.0], 3, 0.0), (0, 0));
    }

    #[test]
    fn an_explanations_file_is_checked_against_the_papers_rows() {
        let ok = Explanations::parse(
            "[[gap]]\ntable = \"I\"\nscenario = \"catchup\"\nalgorithm = \"MACACC\"\nfinding = \"x\"\n\
             [[claim]]\nsection = \"V-D\"\nclaim = \"c\"\nfinding = \"f\"\n",
        )
        .unwrap();
        assert_eq!((ok.gaps.len(), ok.claims.len()), (1, 1));
        let err = |t: &str| format!("{:#}", Explanations::parse(t).unwrap_err());
        // The paper's Table III has no IA2C row.
        let e = err(
            "[[gap]]\ntable = \"III\"\nscenario = \"catchup\"\nalgorithm = \"IA2C\"\nfinding = \"x\"\n",
        );
        assert!(
            e.contains("no row catchup IA2C") && e.contains("catchup MACACC"),
            "{e}"
        );
        let e = err(
            "[[gap]]\ntable = \"V\"\nscenario = \"catchup\"\nalgorithm = \"IA2C\"\nfinding = \"x\"\n",
        );
        assert!(e.contains("allowed I, II, III, IV"), "{e}");
        let twice = "[[gap]]\ntable = \"I\"\nscenario = \"catchup\"\nalgorithm = \"DIAL\"\nfinding = \"x\"\n";
        let e = err(&format!("{twice}{twice}"));
        assert!(e.contains("explained twice"), "{e}");
        let e = err(
            "[[gap]]\ntable = \"I\"\nscenario = \"catchup\"\nalgorithm = \"DIAL\"\nfinding = \" \"\n",
        );
        assert!(e.contains("empty"), "{e}");
        let e = err(
            "[[gap]]\ntable = \"I\"\nscenario = \"catchup\"\nalgorithm = \"DIAL\"\nreason = \"x\"\n",
        );
        assert!(e.contains("not an explanations file"), "{e}");
    }
}

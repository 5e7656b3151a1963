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

use super::paper;
use super::stats::{Interval, mean, mean_interval};
use super::study::seed_of;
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
        let x = if collisions {
            collision_shares(g, eval)
        } else {
            rewards(g, eval)
        };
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
             more collisions. The findings are written from measurements (docs/paper-gaps.toml, \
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
            .map(|r| (&*r[0], &*r[2], &*r[3], &*r[6], &*r[7], &*r[9], &*r[10]))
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
        // Compared: I for MACACC, ConseNet, IA2C, CommNet; II for the same
        // four (DIAL has one seed; nothing has an unseen evaluation).
        assert!(t.caption.contains("2 of the 8 rows"), "{}", t.caption);
        assert_eq!(notes.len(), 1);
        assert!(notes[0].contains("Table I catchup ConseNet"), "{notes:?}");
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

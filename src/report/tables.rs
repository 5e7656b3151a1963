//! The report's tables, built from grouped runs: a group is one
//! (environment, algorithm incl. QMACACC(n), scenario, vehicles, eps_c)
//! and its runs are the seeds (replicates).

use std::collections::{BTreeMap, BTreeSet};

use super::load::{Comm, Run, default_eps_c};
use super::measures;
use super::paper;

/// What identifies a group of replicate runs.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct GroupKey {
    pub environment: String,
    pub scenario: String,
    pub vehicles: Option<usize>,
    /// Position in the paper's algorithm order (unknown names last).
    order: usize,
    pub label: String,
    /// `eps_c` as its bits (non-negative floats order like their bits).
    eps_bits: Option<u64>,
}

impl GroupKey {
    pub fn eps_c(&self) -> Option<f64> {
        self.eps_bits.map(f64::from_bits)
    }
}

/// Sort position of an algorithm label: the paper's seven, then
/// QMACACC(n) by n, then anything else by name.
fn order(label: &str) -> usize {
    if let Some(i) = paper::ALGORITHMS.iter().position(|a| *a == label) {
        return i;
    }
    match label
        .strip_prefix("QMACACC(")
        .and_then(|r| r.strip_suffix(')'))
        .and_then(|n| n.parse::<usize>().ok())
    {
        Some(n) => 100 + n.min(1000),
        None => 10_000,
    }
}

/// Replicates of one configuration.
#[derive(Debug)]
pub struct Group<'a> {
    pub key: GroupKey,
    /// Sorted by seed.
    pub runs: Vec<&'a Run>,
}

/// Mean, sample standard deviation and the values behind them.
#[derive(Debug, Clone, PartialEq)]
pub struct Stat {
    pub mean: f64,
    /// Sample standard deviation (n - 1); None for a single value.
    pub std: Option<f64>,
    /// `(seed, value)`, by seed.
    pub values: Vec<(u64, f64)>,
}

/// Statistics of `(seed, value)` pairs; None when there are none.
pub fn stat(values: Vec<(u64, f64)>) -> Option<Stat> {
    if values.is_empty() {
        return None;
    }
    let n = values.len() as f64;
    let mean = values.iter().map(|v| v.1).sum::<f64>() / n;
    let std = (values.len() > 1)
        .then(|| (values.iter().map(|v| (v.1 - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt());
    Some(Stat { mean, std, values })
}

/// One run per seed of a group (`runs` sorted by seed): two runs of one
/// configuration and seed are the same replicate (training is
/// deterministic), and counting both would shrink every interval. This
/// happens when two sweeps (or a sweep and the paper's grid) both ran a
/// seed under configuration files that differ only in spelling. The run
/// with the most evaluations is kept (the first by directory on ties),
/// with a note naming the other and whether its test reward differs.
fn one_per_seed<'a>(key: &GroupKey, runs: Vec<&'a Run>, notes: &mut Vec<String>) -> Vec<&'a Run> {
    let mut out: Vec<&'a Run> = Vec::with_capacity(runs.len());
    for r in runs {
        let Some(last) = out.last_mut().filter(|l| l.config.seed == r.config.seed) else {
            out.push(r);
            continue;
        };
        let (kept, dropped) = if r.evals.len() > last.evals.len() {
            (r, *last)
        } else {
            (*last, r)
        };
        let test = |x: &Run| x.evals.get("test").map(|e| e.summary.reward);
        let same = match (test(kept), test(dropped)) {
            (Some(a), Some(b)) if a.to_bits() == b.to_bits() => "the same test reward".to_string(),
            (Some(a), Some(b)) => {
                format!("a different test reward ({b} against {a}: check the builds)")
            }
            _ => "no test reward to compare".to_string(),
        };
        let size = key.vehicles.map_or(String::new(), |v| format!(", N = {v}"));
        notes.push(format!(
            "{}: the same group and seed as {} ({} {}{size}, seed {}; {same}); counted once, as the latter",
            dropped.dir.display(),
            kept.dir.display(),
            key.scenario,
            key.label,
            r.config.seed,
        ));
        *last = kept;
    }
    out
}

/// Runs grouped, plus what the paper-shaped tables select from them.
pub struct Data<'a> {
    pub groups: Vec<Group<'a>>,
    /// Runs left out because their group already has a run of that seed.
    pub notes: Vec<String>,
}

impl<'a> Data<'a> {
    pub fn new(runs: &'a [Run]) -> Self {
        let mut map: BTreeMap<GroupKey, Vec<&Run>> = BTreeMap::new();
        for r in runs {
            let c = &r.config;
            // Study variants (reference switches, ...) are groups of their own.
            let label = c.full_label();
            let key = GroupKey {
                environment: c.environment.clone(),
                scenario: c.scenario.clone(),
                vehicles: c.vehicles,
                order: order(&label),
                label,
                eps_bits: c.eps_c.map(f64::to_bits),
            };
            map.entry(key).or_default().push(r);
        }
        let mut notes = Vec::new();
        let groups = map
            .into_iter()
            .map(|(key, mut runs)| {
                runs.sort_by(|a, b| a.config.seed.cmp(&b.config.seed).then(a.dir.cmp(&b.dir)));
                let runs = one_per_seed(&key, runs, &mut notes);
                Group { key, runs }
            })
            .collect();
        Data { groups, notes }
    }

    /// `(environment, scenario)` pairs present, sorted.
    pub fn scenarios(&self) -> Vec<(String, String)> {
        let s: BTreeSet<(String, String)> = self
            .groups
            .iter()
            .map(|g| (g.key.environment.clone(), g.key.scenario.clone()))
            .collect();
        s.into_iter().collect()
    }

    /// The platoon size of the paper's main tables: 8 if any run of the
    /// scenario has it, else the most common size (the smallest on ties).
    pub fn main_vehicles(&self, env: &str, scenario: &str) -> Option<usize> {
        let mut count: BTreeMap<Option<usize>, usize> = BTreeMap::new();
        for g in self.in_scenario(env, scenario) {
            *count.entry(g.key.vehicles).or_default() += g.runs.len();
        }
        if count.contains_key(&Some(8)) {
            return Some(8);
        }
        let best = count.values().copied().max()?;
        count
            .into_iter()
            .find(|(_, c)| *c == best)
            .and_then(|(v, _)| v)
    }

    fn in_scenario<'s>(
        &'s self,
        env: &'s str,
        scenario: &'s str,
    ) -> impl Iterator<Item = &'s Group<'a>> {
        self.groups
            .iter()
            .filter(move |g| g.key.environment == env && g.key.scenario == scenario)
    }

    /// The group of `label` at `vehicles` with the scenario's default
    /// eps_c (the main configuration).
    pub fn main_group(
        &self,
        env: &str,
        scenario: &str,
        vehicles: Option<usize>,
        label: &str,
    ) -> Option<&Group<'a>> {
        let want = default_eps_c(scenario);
        let mut candidates = self.groups.iter().filter(|g| {
            g.key.environment == env
                && g.key.scenario == scenario
                && g.key.vehicles == vehicles
                && g.key.label == label
        });
        // A default eps_c (or none at all) first; any other eps_c only when
        // the scenario has no default.
        candidates.find(|g| match (g.key.eps_c(), want) {
            (None, _) | (_, None) => true,
            (Some(e), Some(w)) => e == w,
        })
    }

    /// Labels present in a scenario at a size, in table order.
    pub fn labels(&self, env: &str, scenario: &str, vehicles: Option<usize>) -> Vec<String> {
        let mut v: Vec<(usize, String)> = self
            .in_scenario(env, scenario)
            .filter(|g| g.key.vehicles == vehicles)
            .map(|g| (g.key.order, g.key.label.clone()))
            .collect();
        v.sort();
        v.dedup();
        v.into_iter().map(|x| x.1).collect()
    }
}

/// Evaluation reward of each seed of a group.
pub fn eval_reward(g: &Group, eval: &str) -> Option<Stat> {
    stat(
        g.runs
            .iter()
            .filter_map(|r| r.evals.get(eval).map(|e| (r.config.seed, e.summary.reward)))
            .collect(),
    )
}

/// Headway, velocity (means over seeds that have them) and collisions
/// (summed over seeds) of an evaluation: `(headway, velocity, collided,
/// episodes)`.
pub fn eval_metrics(g: &Group, eval: &str) -> Option<(Option<Stat>, Option<Stat>, usize, usize)> {
    let evals: Vec<(u64, &super::load::Eval)> = g
        .runs
        .iter()
        .filter_map(|r| r.evals.get(eval).map(|e| (r.config.seed, e)))
        .collect();
    if evals.is_empty() {
        return None;
    }
    let h = stat(
        evals
            .iter()
            .filter_map(|(s, e)| e.summary.avg_headway.map(|v| (*s, v)))
            .collect(),
    );
    let v = stat(
        evals
            .iter()
            .filter_map(|(s, e)| e.summary.avg_velocity.map(|v| (*s, v)))
            .collect(),
    );
    let c = evals.iter().map(|(_, e)| e.summary.collisions).sum();
    let n = evals.iter().map(|(_, e)| e.summary.episodes).sum();
    Some((h, v, c, n))
}

/// Mean of a communication quantity over the runs that have `comm.json`.
pub fn comm_mean(g: &Group, f: impl Fn(&Comm) -> f64) -> Option<f64> {
    run_mean(g, |r| r.comm.as_ref().map(&f))
}

/// One table of the report, as text cells.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    /// File stem of its CSV (`table1-reward`, ...).
    pub id: String,
    pub title: String,
    /// What the numbers are and where the paper's come from.
    pub caption: String,
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

/// A number with two decimals, or "-".
pub fn f2(x: Option<f64>) -> String {
    match x {
        Some(v) if v.is_finite() => format!("{v:.2}"),
        _ => "-".into(),
    }
}

fn opt_usize(x: Option<usize>) -> String {
    x.map(|v| v.to_string()).unwrap_or_else(|| "-".into())
}

fn per_seed(s: &Option<Stat>) -> String {
    match s {
        Some(s) => s
            .values
            .iter()
            .map(|(seed, v)| format!("{seed}: {v:.2}"))
            .collect::<Vec<_>>()
            .join("; "),
        None => "-".into(),
    }
}

fn seeds(s: &Option<Stat>) -> String {
    s.as_ref()
        .map(|s| s.values.len().to_string())
        .unwrap_or_else(|| "0".into())
}

/// Training steps the group's runs did (their curves' last step): one
/// number when the seeds agree, `lo to hi` when they do not, plus how many
/// runs have no curve to tell; "-" when none has one. Shown beside the
/// paper's values, which are all after 1M steps, so that a short run cannot
/// pass for the paper's protocol.
pub fn steps_trained(g: Option<&Group>) -> String {
    let runs: Vec<&Run> = g.into_iter().flat_map(|g| g.runs.iter().copied()).collect();
    let steps: BTreeSet<u64> = runs
        .iter()
        .filter_map(|r| r.curve.last().map(|p| p.step))
        .collect();
    let unknown = runs.iter().filter(|r| r.curve.is_empty()).count();
    let known = match (steps.first(), steps.last()) {
        (Some(lo), Some(hi)) if lo == hi => lo.to_string(),
        (Some(lo), Some(hi)) => format!("{lo} to {hi}"),
        _ => return "-".into(),
    };
    if unknown > 0 {
        format!("{known}, {unknown} unknown")
    } else {
        known
    }
}

/// What the "Steps" column is, for the captions of tables with paper values.
const STEPS_NOTE: &str = "Steps: training steps our runs did (the last row of train.csv; \"lo to hi\" when \
                          the seeds differ, \"k unknown\" for runs without one); the paper's values are all \
                          after 1M steps.";

fn header(cols: &[&str]) -> Vec<String> {
    cols.iter().map(|c| c.to_string()).collect()
}

/// Labels of a scenario's reward table: the paper's ones (always, so that
/// its values show even without our runs) and any other present.
fn row_labels(
    data: &Data,
    env: &str,
    scenario: &str,
    vehicles: Option<usize>,
    paper_labels: &[&str],
    include_q: bool,
) -> Vec<String> {
    let mut out: Vec<String> = paper_labels.iter().map(|s| s.to_string()).collect();
    for l in data.labels(env, scenario, vehicles) {
        let is_q = l.starts_with("QMACACC(");
        if !out.contains(&l) && (include_q || !is_q) {
            out.push(l);
        }
    }
    out.sort_by_key(|l| order(l));
    out
}

/// The (environment, scenario, main size) triples that have runs.
fn main_configs(data: &Data) -> Vec<(String, String, Option<usize>)> {
    data.scenarios()
        .into_iter()
        .map(|(e, s)| {
            let v = data.main_vehicles(&e, &s);
            (e, s, v)
        })
        .collect()
}

/// The platoon's (scenario, main size) pairs that have runs: the paper's
/// CACC tables (the traffic grid has its own, [`atsc_table`]).
pub fn platoon_configs(data: &Data) -> Vec<(String, String, Option<usize>)> {
    main_configs(data)
        .into_iter()
        .filter(|(e, ..)| e == "cacc")
        .collect()
}

/// The algorithms a paper table has values for in `scenario`.
fn paper_labels_for(
    table: &[(&'static str, &'static str, f64)],
    scenario: &str,
) -> Vec<&'static str> {
    table
        .iter()
        .filter(|r| r.0 == scenario)
        .map(|r| r.1)
        .collect()
}

/// A reward table (Table I on `test`, Table III on `unseen`).
fn reward_table(
    data: &Data,
    eval: &str,
    paper_t: &[(&'static str, &'static str, f64)],
    include_q: bool,
    id: &str,
    title: &str,
    caption: &str,
) -> Table {
    let mut rows = Vec::new();
    for (env, sc, veh) in platoon_configs(data) {
        let labels = row_labels(
            data,
            &env,
            &sc,
            veh,
            &paper_labels_for(paper_t, &sc),
            include_q,
        );
        for label in labels {
            let g = data.main_group(&env, &sc, veh, &label);
            let s = g.and_then(|g| eval_reward(g, eval));
            let p = paper::find(paper_t, &sc, &label);
            if s.is_none() && p.is_none() {
                continue;
            }
            rows.push(vec![
                sc.clone(),
                opt_usize(veh),
                label.clone(),
                seeds(&s),
                if s.is_some() {
                    steps_trained(g)
                } else {
                    "-".into()
                },
                f2(s.as_ref().map(|s| s.mean)),
                f2(s.as_ref().and_then(|s| s.std)),
                per_seed(&s),
                f2(p),
            ]);
        }
    }
    Table {
        id: id.into(),
        title: title.into(),
        caption: format!("{caption} {STEPS_NOTE}"),
        header: header(&[
            "Scenario",
            "Vehicles",
            "Algorithm",
            "Seeds",
            "Steps",
            "Reward (mean)",
            "Std",
            "Per seed",
            "Paper",
        ]),
        rows,
    }
}

type MetricTable = [paper::MetricRow];

/// A metrics table (Table II on `test`, Table IV on `unseen`).
fn metrics_table(
    data: &Data,
    eval: &str,
    paper_t: &MetricTable,
    include_q: bool,
    id: &str,
    title: &str,
    caption: &str,
) -> Table {
    let mut rows = Vec::new();
    for (env, sc, veh) in platoon_configs(data) {
        let paper_labels: Vec<&str> = paper_t.iter().filter(|r| r.0 == sc).map(|r| r.1).collect();
        for label in row_labels(data, &env, &sc, veh, &paper_labels, include_q) {
            let m = data
                .main_group(&env, &sc, veh, &label)
                .and_then(|g| eval_metrics(g, eval));
            let p = paper::find_metrics(paper_t, &sc, &label);
            if m.is_none() && p.is_none() {
                continue;
            }
            let (h, v, coll) = match &m {
                Some((h, v, c, n)) => (
                    f2(h.as_ref().map(|s| s.mean)),
                    f2(v.as_ref().map(|s| s.mean)),
                    format!("{c}/{n}"),
                ),
                None => ("-".into(), "-".into(), "-".into()),
            };
            let (ph, pv, pc) = match p {
                Some((h, v, c)) => (f2(h), f2(v), format!("{c}/{}", paper::EVAL_EPISODES)),
                None => ("-".into(), "-".into(), "-".into()),
            };
            let g = data
                .main_group(&env, &sc, veh, &label)
                .filter(|_| m.is_some());
            let n_seeds = g.map_or(0, |g| {
                g.runs.iter().filter(|r| r.evals.contains_key(eval)).count()
            });
            // String stability and safety beside the paper's columns
            // (docs/measures.md); "-" for evaluations made before them.
            let ms = g.and_then(|g| measures::of_runs(&g.runs, eval));
            let mc = measures::cells(ms.as_ref());
            rows.push(vec![
                sc.clone(),
                opt_usize(veh),
                label.clone(),
                n_seeds.to_string(),
                steps_trained(g),
                h,
                ph,
                v,
                pv,
                coll,
                pc,
                mc[0].clone(),
                mc[1].clone(),
                mc[3].clone(),
                mc[4].clone(),
            ]);
        }
    }
    Table {
        id: id.into(),
        title: title.into(),
        caption: format!("{caption} {STEPS_NOTE}"),
        header: header(&[
            "Scenario",
            "Vehicles",
            "Algorithm",
            "Seeds",
            "Steps",
            "Headway [m]",
            "Paper",
            "Velocity [m/s]",
            "Paper",
            "Collisions",
            "Paper",
            measures::COLUMNS[0],
            measures::COLUMNS[1],
            measures::COLUMNS[3],
            measures::COLUMNS[4],
        ]),
        rows,
    }
}

/// String stability, safety and comfort of every algorithm on `test`, and
/// the OVM baseline on the same seeds (docs/measures.md).
fn measures_table(data: &Data) -> Table {
    let eval = "test";
    let mut rows = Vec::new();
    for (env, sc, veh) in platoon_configs(data) {
        let mut all_runs: Vec<&Run> = Vec::new();
        for label in data.labels(&env, &sc, veh) {
            let Some(g) = data.main_group(&env, &sc, veh, &label) else {
                continue;
            };
            all_runs.extend(g.runs.iter().copied());
            let Some((_, _, c, n)) = eval_metrics(g, eval) else {
                continue;
            };
            let ms = measures::of_runs(&g.runs, eval);
            let seeds = ms.as_ref().map_or(0, |m| m.seeds);
            let mut row = vec![
                sc.clone(),
                opt_usize(veh),
                label.clone(),
                seeds.to_string(),
                format!("{c}/{n}"),
            ];
            row.extend(measures::cells(ms.as_ref()));
            rows.push(row);
        }
        if let Some((m, c, n)) = measures::ovm(&all_runs, eval) {
            let mut row = vec![
                sc.clone(),
                opt_usize(veh),
                measures::OVM_LABEL.into(),
                "-".into(),
                format!("{c}/{n}"),
            ];
            row.extend(measures::cells(Some(&m)));
            rows.push(row);
        }
    }
    let mut head = vec!["Scenario", "Vehicles", "Algorithm", "Seeds", "Collisions"];
    head.extend(measures::COLUMNS);
    Table {
        id: "measures".into(),
        title: "String stability, safety and comfort".into(),
        caption: "Over the collision-free eval-test episodes (docs/measures.md): string-stable episodes \
                  (every follower's L2 speed-deviation norm at most its predecessor's) out of the \
                  collision-free ones, summed over seeds; the platoon's largest amplification ratio \
                  (L2, L-infinity) and the time some headway is below h_c, RMS acceleration and jerk, \
                  means over episodes and seeds; the smallest headway and time-to-collision over all \
                  of them. OVM (no learning): every vehicle on action 3 (alpha = beta = 0.5) on the \
                  same seeds and initial conditions."
            .into(),
        header: header(&head),
        rows,
    }
}

/// Reward per platoon size (the paper's 2, 8, 12 and any other present).
fn platoon_table(data: &Data) -> Table {
    let mut rows = Vec::new();
    let mut sizes: BTreeSet<usize> = paper::PLATOON_SIZES.into_iter().collect();
    for g in &data.groups {
        if let Some(v) = g.key.vehicles {
            sizes.insert(v);
        }
    }
    for (env, sc) in data.scenarios().into_iter().filter(|(e, _)| e == "cacc") {
        let mut labels: Vec<(usize, String)> = data
            .in_scenario(&env, &sc)
            .map(|g| (g.key.order, g.key.label.clone()))
            .collect();
        labels.sort();
        labels.dedup();
        // Only scenarios that vary the size belong here.
        let sizes_here: BTreeSet<Option<usize>> = data
            .in_scenario(&env, &sc)
            .map(|g| g.key.vehicles)
            .collect();
        if sizes_here.len() < 2 {
            continue;
        }
        for (_, label) in labels {
            let mut row = vec![sc.clone(), label.clone()];
            for &n in &sizes {
                let s = data
                    .main_group(&env, &sc, Some(n), &label)
                    .and_then(|g| eval_reward(g, "test"));
                row.push(match s {
                    Some(s) => format!("{} ± {} ({})", f2(Some(s.mean)), f2(s.std), s.values.len()),
                    None => "-".into(),
                });
            }
            if row[2..].iter().any(|c| c != "-") {
                rows.push(row);
            }
        }
    }
    let mut h = vec!["Scenario".to_string(), "Algorithm".to_string()];
    h.extend(sizes.iter().map(|n| format!("N = {n}")));
    Table {
        id: "platoon-size".into(),
        title: "Platoon size: evaluation reward by number of vehicles".into(),
        caption: "Mean ± sample standard deviation over seeds (number of seeds) of the evaluation reward \
                  (eval-test) for each platoon size. The paper shows platoon sizes 2, 8, 12 only as \
                  normalised training curves (its Fig. 7), so there is no paper value to compare with."
            .into(),
        header: h,
        rows,
    }
}

/// Reward as a percentage of a reference: the ratio of costs when both
/// rewards are negative (higher reward = smaller cost), of rewards when
/// both are positive; None when the signs differ.
pub fn percent_of(reward: f64, reference: f64) -> Option<f64> {
    if reward < 0.0 && reference < 0.0 {
        Some(100.0 * reference / reward)
    } else if reward > 0.0 && reference > 0.0 {
        Some(100.0 * reward / reference)
    } else {
        None
    }
}

/// QMACACC(n) against MACACC of the same scenario and size.
fn quant_table(data: &Data) -> Table {
    let mut rows = Vec::new();
    // The paper's percentages are the platoon's; QMACACC(n) on the traffic
    // grid is in the ATSC table.
    for (env, sc, veh) in platoon_configs(data) {
        let mut levels: BTreeSet<u32> = [0].into_iter().chain(paper::QUANT_LEVELS).collect();
        for g in data.in_scenario(&env, &sc) {
            if let Some(n) = g
                .key
                .label
                .strip_prefix("QMACACC(")
                .and_then(|r| r.strip_suffix(')'))
                .and_then(|n| n.parse().ok())
            {
                levels.insert(n);
            }
        }
        let reference = data
            .main_group(&env, &sc, veh, "MACACC")
            .and_then(|g| eval_reward(g, "test"));
        let mut any = false;
        let mut scen_rows = Vec::new();
        for n in levels {
            let label = if n == 0 {
                "MACACC".to_string()
            } else {
                format!("QMACACC({n})")
            };
            let g = data.main_group(&env, &sc, veh, &label);
            any |= g.is_some();
            let s = g.and_then(|g| eval_reward(g, "test"));
            let pct = match (&s, &reference) {
                (Some(s), Some(r)) => percent_of(s.mean, r.mean),
                _ => None,
            };
            let paper_pct = if n == 0 {
                Some(100.0)
            } else {
                paper::QUANT_PERCENT
                    .iter()
                    .find(|(s, k, _)| *s == sc && *k == n)
                    .map(|t| t.2)
            };
            let paper_frac = if n == 0 {
                Some(1.0)
            } else {
                paper::QUANT_BIT_FRACTION
                    .iter()
                    .find(|(k, _)| *k == n)
                    .map(|t| t.1)
            };
            let bits = g.and_then(|g| comm_mean(g, |c| c.bits_per_parameter));
            let frac = g.and_then(|g| comm_mean(g, |c| c.fraction_of_full_precision));
            scen_rows.push(vec![
                sc.clone(),
                opt_usize(veh),
                n.to_string(),
                label,
                seeds(&s),
                if s.is_some() {
                    steps_trained(g)
                } else {
                    "-".into()
                },
                f2(s.as_ref().map(|s| s.mean)),
                f2(s.as_ref().and_then(|s| s.std)),
                f2(pct),
                f2(paper_pct),
                f2(bits),
                f2(frac.map(|f| 100.0 * f)),
                f2(paper_frac.map(|f| 100.0 * f)),
            ]);
        }
        if any {
            rows.extend(scen_rows);
        }
    }
    Table {
        id: "quantization".into(),
        title: "Quantization: QMACACC(n) against MACACC".into(),
        caption: format!(
            "Evaluation reward (eval-test) of QMACACC(n) (n = 0 is MACACC), as a percentage of \
                  MACACC's of the same scenario and size (for negative rewards: MACACC's reward divided \
                  by QMACACC(n)'s, i.e. the ratio of costs), and the bits per consensus parameter from \
                  comm.json (mean over seeds) with their percentage of 32-bit full precision. Paper: \
                  section V-C (QMACACC(1) keeps 98.63% / 64.64% of the performance at 12.5% of the bits). {STEPS_NOTE}"
        ),
        header: header(&[
            "Scenario",
            "Vehicles",
            "n",
            "Algorithm",
            "Seeds",
            "Steps",
            "Reward (mean)",
            "Std",
            "% of MACACC",
            "Paper %",
            "Bits/parameter",
            "% of full-precision bits",
            "Paper % bits",
        ]),
        rows,
    }
}

/// Bytes each algorithm sends, from comm.json.
fn comm_table(data: &Data) -> Table {
    let mut rows = Vec::new();
    for (env, sc, veh) in main_configs(data) {
        let mut scen_rows = Vec::new();
        let mut any = false;
        // All seven algorithms, "-" where there is no run, then the rest.
        for label in row_labels(data, &env, &sc, veh, &paper::ALGORITHMS, true) {
            let g = data.main_group(&env, &sc, veh, &label);
            let n = g.map_or(0, |g| g.runs.iter().filter(|r| r.comm.is_some()).count());
            let Some(g) = g.filter(|_| n > 0) else {
                let mut row = vec![sc.clone(), opt_usize(veh), label, "0".into()];
                row.extend(std::iter::repeat_n("-".to_string(), 5));
                scen_rows.push(row);
                continue;
            };
            any = true;
            let bits = comm_mean(g, |c| c.bits_per_parameter);
            let sends = g
                .runs
                .iter()
                .any(|r| r.comm.as_ref().is_some_and(|c| c.sends_parameters));
            scen_rows.push(vec![
                sc.clone(),
                opt_usize(veh),
                label,
                n.to_string(),
                f2(comm_mean(g, |c| c.total_bytes_per_agent_step)),
                f2(comm_mean(g, |c| c.param_bytes_per_agent_step)),
                f2(comm_mean(g, |c| c.step_bytes_per_agent_step)),
                f2(comm_mean(g, |c| c.bytes_per_link_step)),
                if sends { f2(bits) } else { "-".into() },
            ]);
        }
        if any {
            rows.extend(scen_rows);
        }
    }
    Table {
        id: "communication".into(),
        title: "Communication cost per algorithm".into(),
        caption: "From comm.json, mean over seeds: bytes sent per agent per training environment step \
                  (all messages; consensus parameter messages; per-step messages: states, fingerprints, \
                  hidden states, actions and their gradients), bytes per directed link per step, and bits \
                  per consensus parameter. The paper gives no numbers for these."
            .into(),
        header: header(&[
            "Scenario", "Vehicles", "Algorithm", "Runs", "Bytes/agent/step", "Parameter bytes/agent/step",
            "Step-message bytes/agent/step", "Bytes/link/step", "Bits/parameter",
        ]),
        rows,
    }
}

/// Mean of `f` over the group's runs that give a value.
fn run_mean(g: &Group, f: impl Fn(&Run) -> Option<f64>) -> Option<f64> {
    let v: Vec<f64> = g.runs.iter().filter_map(|r| f(r)).collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// Mean training reward of a run's first or last `k` episodes.
fn curve_mean(r: &Run, k: usize, last: bool) -> Option<f64> {
    let c = &r.curve;
    let k = k.min(c.len());
    let part = if last { &c[c.len() - k..] } else { &c[..k] };
    (k > 0).then(|| part.iter().map(|p| p.reward).sum::<f64>() / k as f64)
}

/// Episodes averaged at each end of an ATSC training curve.
pub const ATSC_CURVE_WINDOW: usize = 10;

/// The traffic grid (docs/model.md#atsc): training curve ends beside the
/// reference's 1M-step values, and the evaluation's traffic metrics.
fn atsc_table(data: &Data) -> Table {
    let mut rows = Vec::new();
    let env = "atsc";
    // Like the paper's tables: rows (with the reference's values) only
    // once there is a run of the environment.
    let any = data.groups.iter().any(|g| g.key.environment == env);
    let labels = if any {
        row_labels(data, env, env, None, &paper::ALGORITHMS, true)
    } else {
        Vec::new()
    };
    for label in labels {
        let reference = paper::find_atsc_curve(&label);
        let g = data.main_group(env, env, None, &label);
        let Some(g) = g else {
            if let Some(r) = reference {
                let mut row = vec![label, "0".into()];
                row.extend(std::iter::repeat_n("-".to_string(), 4));
                row.push(f2(Some(r)));
                row.extend(std::iter::repeat_n("-".to_string(), 8));
                rows.push(row);
            }
            continue;
        };
        let ev = |f: &dyn Fn(&super::load::EvalSummary) -> Option<f64>| {
            run_mean(g, |r| r.evals.get("test").and_then(|e| f(&e.summary)))
        };
        let sampled: BTreeSet<bool> = g
            .runs
            .iter()
            .filter_map(|r| r.evals.get("test").and_then(|e| e.summary.sampled))
            .collect();
        let hours = run_mean(g, |r| r.train_seconds).map(|s| s / 3600.0);
        rows.push(vec![
            label,
            g.runs.len().to_string(),
            run_mean(g, |r| r.curve.last().map(|p| p.step as f64))
                .map_or_else(|| "-".to_string(), |s| format!("{s:.0}")),
            run_mean(g, |r| Some(r.curve.len() as f64))
                .map_or_else(|| "-".to_string(), |s| format!("{s:.0}")),
            f2(run_mean(g, |r| curve_mean(r, ATSC_CURVE_WINDOW, false))),
            f2(run_mean(g, |r| curve_mean(r, ATSC_CURVE_WINDOW, true))),
            f2(reference),
            f2(ev(&|s| Some(s.reward))),
            match (sampled.contains(&true), sampled.contains(&false)) {
                (true, false) => "sampled".into(),
                (false, true) => "greedy".into(),
                (true, true) => "mixed".into(),
                (false, false) => "-".into(),
            },
            f2(ev(&|s| s.avg_queue)),
            f2(ev(&|s| s.avg_wait_s)),
            f2(ev(&|s| s.avg_trip_delay_s)),
            f2(ev(&|s| s.arrived)),
            f2(hours),
            g.runs
                .iter()
                .map(|r| r.train_from_step)
                .max()
                .unwrap_or(0)
                .to_string(),
        ]);
    }
    Table {
        id: "atsc".into(),
        title: "Traffic-signal control (ATSC, 5x5 SUMO grid)".into(),
        caption: format!(
            "Training curve: mean per-step global training reward of the first and the last {w} training \
            episodes (720 steps each), mean over seeds; the reference's value is read off its plot at 1M \
            steps (docs/model.md, section 9; SUMO 1.2; all its curves start near {start}; it gives none for MACACC \
            or QMACACC(n)). Evaluation (eval-test): mean per-step global reward, average queue per lane \
            entry [vehicles], intersection waiting time [s], trip delay [s] and arrived vehicles per \
            episode, on seeds 10000, 20000, ...; actions sampled as the reference evaluates unless \
            noted. Training wall time: up to the last checkpoint, summed over the run's attempts \
            (`timing.json`; older runs: the sweep's state, which misses attempts killed without a \
            trace). Counted from step: 0 when every attempt was timed; otherwise the time covers only \
            the training from that step on (a run begun before timing files; the larger of that and \
            the sweep's state is shown), a lower bound.",
            w = ATSC_CURVE_WINDOW,
            start = paper::ATSC_CURVE_START
        ),
        header: header(&[
            "Algorithm",
            "Seeds",
            "Steps",
            "Episodes",
            "Train reward, first episodes",
            "Train reward, last episodes",
            "Reference at 1M",
            "Eval reward",
            "Eval actions",
            "Avg queue",
            "Avg wait [s]",
            "Trip delay [s]",
            "Arrived",
            "Train wall time [h]",
            "Wall time counted from step",
        ]),
        rows,
    }
}

/// Every group, whatever its configuration (ablations, ATSC, ...).
fn all_groups_table(data: &Data) -> Table {
    let mut rows = Vec::new();
    for g in &data.groups {
        let evals: BTreeSet<&str> = g
            .runs
            .iter()
            .flat_map(|r| r.evals.keys().map(|k| k.as_str()))
            .collect();
        let t = eval_reward(g, "test");
        let u = eval_reward(g, "unseen");
        rows.push(vec![
            g.key.environment.clone(),
            g.key.scenario.clone(),
            opt_usize(g.key.vehicles),
            g.key.label.clone(),
            g.key
                .eps_c()
                .map(|e| format!("{e:e}"))
                .unwrap_or_else(|| "-".into()),
            g.runs.len().to_string(),
            g.runs
                .iter()
                .map(|r| r.config.seed.to_string())
                .collect::<Vec<_>>()
                .join(" "),
            f2(t.as_ref().map(|s| s.mean)),
            f2(t.as_ref().and_then(|s| s.std)),
            f2(u.as_ref().map(|s| s.mean)),
            f2(u.as_ref().and_then(|s| s.std)),
            if evals.is_empty() {
                "-".into()
            } else {
                evals.into_iter().collect::<Vec<_>>().join(" ")
            },
        ]);
    }
    Table {
        id: "groups".into(),
        title: "All run groups".into(),
        caption: "Every group of replicate runs found (any environment, size and eps_c), with the \
                  evaluation reward on the training range (test) and on the unseen ranges (unseen): \
                  mean and sample standard deviation over seeds."
            .into(),
        header: header(&[
            "Environment", "Scenario", "Vehicles", "Algorithm", "eps_c", "Runs", "Seeds", "Test reward",
            "Std", "Unseen reward", "Std", "Evaluations",
        ]),
        rows,
    }
}

/// All tables, in report order.
pub fn build(data: &Data) -> Vec<Table> {
    let mut tabs = vec![
        reward_table(
            data,
            "test",
            paper::TABLE_I,
            false,
            "table1-reward",
            "Table I: evaluation reward",
            "Evaluation reward (eval-test: the reference seeds on the training initial-condition range; \
             mean per-step global reward per episode, averaged over episodes) per seed, with the mean and \
             sample standard deviation over seeds. Paper: Table I (N = 8, 50 episodes, mean over 3 seeds).",
        ),
        metrics_table(
            data,
            "test",
            paper::TABLE_II,
            false,
            "table2-metrics",
            "Table II: headway, velocity, collisions",
            "Average headway (vehicles 2..N) and velocity over collision-free evaluation episodes, mean \
             over seeds; collisions summed over seeds out of all their episodes. Paper: Table II \
             (collisions out of 50 episodes). String-stable episodes out of the collision-free ones, the \
             largest L2 amplification ratio, the smallest headway and time-to-collision: see the \
             string-stability table and docs/measures.md.",
        ),
        reward_table(
            data,
            "unseen",
            paper::TABLE_III,
            true,
            "table3-unseen",
            "Table III: unseen initial conditions",
            "Evaluation reward on the unseen initial-condition ranges (eval-unseen: catchup a in [2.5, 3.5], \
             slowdown b in [0.5, 1.5]). Paper: Table III (its \"MACACC (1)\" is QMACACC(1)).",
        ),
        metrics_table(
            data,
            "unseen",
            paper::TABLE_IV,
            true,
            "table4-unseen-metrics",
            "Table IV: headway, velocity, collisions on unseen initial conditions",
            "As Table II, on the unseen ranges (eval-unseen). Paper: Table IV.",
        ),
        measures_table(data),
        platoon_table(data),
        quant_table(data),
        comm_table(data),
    ];
    // A report of platoon runs only has no traffic-grid table (not an
    // empty one holding just the reference's values).
    if data.groups.iter().any(|g| g.key.environment == "atsc") {
        tabs.push(atsc_table(data));
    }
    tabs.push(all_groups_table(data));
    tabs
}

//! The V2V channel study (issue 27, docs/channel.md): every platoon group
//! evaluated over lossy, late or limited channels (evaluations whose file
//! names the channel), beside its evaluation on the perfect one (`test`).
//! Tables of reward and collisions per channel, and figures of both
//! against the average loss rate, one per scenario and loss model.

use super::figures::{Figure, Kind, Series};
use super::load::Eval;
use super::stats::mean;
use super::tables::{Data, Group, Table, f2};
use crate::comm::channel::{ChannelConfig, Loss};

/// The channel evaluations present, by name, with their channel (in a
/// stable order: by loss model, then average loss, then name).
fn channel_evals(groups: &[&Group]) -> Vec<(String, ChannelConfig)> {
    let mut out: Vec<(String, ChannelConfig)> = Vec::new();
    for g in groups {
        for r in &g.runs {
            for (name, e) in &r.evals {
                if let Some(c) = &e.channel
                    && !out.iter().any(|(n, _)| n == name)
                {
                    out.push((name.clone(), c.clone()));
                }
            }
        }
    }
    out.sort_by(|a, b| {
        let key = |c: &ChannelConfig| (model_rank(&c.loss), c.loss.stationary_loss());
        let (ka, kb) = (key(&a.1), key(&b.1));
        ka.0.cmp(&kb.0)
            .then(ka.1.total_cmp(&kb.1))
            .then(a.0.cmp(&b.0))
    });
    out
}

fn model_rank(l: &Loss) -> u8 {
    match l {
        Loss::None => 2,
        Loss::Independent { .. } => 0,
        Loss::GilbertElliott { .. } => 1,
    }
}

/// The groups with a channel evaluation, in the report's order.
fn groups<'d, 'a>(data: &'d Data<'a>) -> Vec<&'d Group<'a>> {
    data.groups
        .iter()
        .filter(|g| {
            g.key.environment == "cacc"
                && g.runs
                    .iter()
                    .any(|r| r.evals.values().any(|e| e.channel.is_some()))
        })
        .collect()
}

/// Each seed's evaluation `name`.
fn evals<'a>(g: &Group<'a>, name: &str) -> Vec<&'a Eval> {
    g.runs.iter().filter_map(|r| r.evals.get(name)).collect()
}

fn reward_cell(es: &[&Eval], base: Option<f64>) -> String {
    if es.is_empty() {
        return "-".into();
    }
    let v: Vec<f64> = es.iter().map(|e| e.summary.reward).collect();
    let m = mean(&v);
    match base {
        Some(b) => format!("{} ({:+.2})", f2(Some(m)), m - b),
        None => f2(Some(m)),
    }
}

fn collision_cell(es: &[&Eval]) -> String {
    if es.is_empty() {
        return "-".into();
    }
    let c: usize = es.iter().map(|e| e.summary.collisions).sum();
    let n: usize = es.iter().map(|e| e.summary.episodes).sum();
    format!("{c}/{n}")
}

fn header(first: &[&str], cols: &[(String, ChannelConfig)]) -> Vec<String> {
    first
        .iter()
        .map(|s| s.to_string())
        .chain(cols.iter().map(|(n, c)| format!("{n}: {}", c.describe())))
        .collect()
}

/// The channel the group's runs trained over.
fn trained_on(g: &Group) -> String {
    let v = g
        .runs
        .first()
        .map(|r| r.config.variant.clone())
        .unwrap_or_default();
    v.split(", ")
        .find_map(|t| t.strip_prefix("channel "))
        .unwrap_or("perfect")
        .to_string()
}

/// The study's tables (none when no run has a channel evaluation).
pub fn tables(data: &Data) -> Vec<Table> {
    let gs = groups(data);
    if gs.is_empty() {
        return Vec::new();
    }
    let cols = channel_evals(&gs);
    let mut reward_rows = Vec::new();
    let mut coll_rows = Vec::new();
    for g in &gs {
        let test = evals(g, "test");
        let base = (!test.is_empty())
            .then(|| mean(&test.iter().map(|e| e.summary.reward).collect::<Vec<_>>()));
        let lead = vec![
            g.key.scenario.clone(),
            g.key.label.clone(),
            trained_on(g),
            test.len().to_string(),
        ];
        let mut r = lead.clone();
        r.push(reward_cell(&test, None));
        r.extend(cols.iter().map(|(n, _)| reward_cell(&evals(g, n), base)));
        reward_rows.push(r);
        let mut c = lead;
        c.push(collision_cell(&test));
        c.extend(cols.iter().map(|(n, _)| collision_cell(&evals(g, n))));
        coll_rows.push(c);
    }
    let first = [
        "Scenario",
        "Algorithm",
        "Trained on",
        "Seeds",
        "test: perfect",
    ];
    vec![
        Table {
            id: "channel-reward".into(),
            title: "V2V channel: evaluation reward over lossy, late and limited channels".into(),
            caption: "Each group's mean evaluation reward over seeds on the 50 reference seeds, over the \
                      perfect channel (test) and over each channel the sweep evaluated on (in brackets: the \
                      change from the perfect channel; negative is worse). A greedy policy sends no consensus \
                      messages, so over a channel it loses only what its per-step messages carry: the \
                      neighbours' states (IA2C, FPrint, MACACC, QMACACC), the step messages (NeurComm, \
                      CommNet, DIAL); ConseNet reads no neighbour at run time. A missing message is held \
                      (the last one received) as the run's `channel.missing` says. Trained on: the channel \
                      the run trained over (its consensus messages included)."
                .into(),
            header: header(&first, &cols),
            rows: reward_rows,
        },
        Table {
            id: "channel-collisions".into(),
            title: "V2V channel: episodes with a collision".into(),
            caption: "Episodes with a collision over all seeds' evaluations, per channel (as the reward table)."
                .into(),
            header: header(&first, &cols),
            rows: coll_rows,
        },
    ]
}

/// Reward and collision rate against the average loss rate, per scenario
/// and loss model: each group's mean over seeds with the seeds' range.
pub fn figures(data: &Data) -> Vec<Figure> {
    let gs = groups(data);
    let cols = channel_evals(&gs);
    let mut figs = Vec::new();
    let mut scenarios: Vec<String> = gs.iter().map(|g| g.key.scenario.clone()).collect();
    scenarios.dedup();
    for sc in scenarios {
        for (model, what) in [
            (0u8, "independent"),
            (1, "bursty (Gilbert, mean burst 5 packets)"),
        ] {
            let xs: Vec<(f64, &str)> = cols
                .iter()
                .filter(|(_, c)| {
                    model_rank(&c.loss) == model
                        && c.delay_steps == 0
                        && c.delay_rounds == 0
                        && c.medium == crate::comm::channel::Medium::Unlimited
                })
                .map(|(n, c)| (100.0 * c.loss.stationary_loss(), n.as_str()))
                .collect();
            if xs.is_empty() {
                continue;
            }
            let mut reward = Vec::new();
            let mut coll = Vec::new();
            for g in gs.iter().filter(|g| g.key.scenario == sc) {
                let label = g.key.label.clone();
                let mut pr = Vec::new();
                let mut pc = Vec::new();
                for (x, name) in std::iter::once((0.0, "test")).chain(xs.iter().copied()) {
                    let es = evals(g, name);
                    if es.is_empty() {
                        continue;
                    }
                    let r: Vec<f64> = es.iter().map(|e| e.summary.reward).collect();
                    let c: Vec<f64> = es
                        .iter()
                        .map(|e| e.summary.collisions as f64 / e.summary.episodes.max(1) as f64)
                        .collect();
                    let band = |v: &[f64]| {
                        let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
                        let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                        (x, mean(v), lo, hi)
                    };
                    pr.push(band(&r));
                    pc.push(band(&c));
                }
                if pr.len() >= 2 {
                    reward.push(Series {
                        label: label.clone(),
                        points: pr,
                    });
                    coll.push(Series { label, points: pc });
                }
            }
            if reward.is_empty() {
                continue;
            }
            let tag = if model == 0 { "iid" } else { "burst" };
            figs.push(Figure {
                id: format!("channel-{sc}-{tag}-reward"),
                title: format!("{sc}: evaluation reward against {what} packet loss"),
                caption: "Mean evaluation reward over seeds (line) and the seeds' range (band) on the 50 \
                          reference seeds, against the channel's average packet loss (0: the perfect \
                          channel)."
                    .into(),
                x_label: "Average packet loss [%]".into(),
                y_label: "Evaluation reward".into(),
                kind: Kind::Curves { series: reward },
            });
            figs.push(Figure {
                id: format!("channel-{sc}-{tag}-collisions"),
                title: format!("{sc}: episodes with a collision against {what} packet loss"),
                caption:
                    "Share of evaluation episodes with a collision, mean over seeds (line) and the \
                          seeds' range (band)."
                        .into(),
                x_label: "Average packet loss [%]".into(),
                y_label: "Episodes with a collision".into(),
                kind: Kind::Curves { series: coll },
            });
        }
    }
    figs
}

//! Writing update traces (`train.trace_updates`, `docs/trace.md`): the
//! trainer arms the team for the first K batches of a run, and each traced
//! update becomes a safetensors file of its tensors plus a JSON header,
//! both written atomically, the header last.

use anyhow::{Context, Result};
use safetensors::{Dtype, tensor::TensorView};
use serde_json::{Value, json};
use std::path::Path;

use crate::algo::team::Team;
use crate::algo::trace::{AgentTrace, UpdateTrace};
use crate::config::{Config, Reference};
use crate::io::write_atomic;

/// The folder of a run directory that holds its traces.
pub const TRACE_DIR: &str = "trace";

/// One traced update as the rollout saw it.
#[derive(Debug, Clone)]
pub struct TracedUpdate {
    /// The run's update index (0 = its first batch).
    pub index: u64,
    /// Training steps done when the update ran, and the episode.
    pub step: u64,
    pub episode: u64,
    pub batch_starts_episode: bool,
    pub episode_over: bool,
    /// Every agent's environment reward of each step `[B, N]`.
    pub env_rewards: Vec<f64>,
    pub trace: UpdateTrace,
}

/// What the trainer still has to trace.
#[derive(Debug, Clone, Default)]
pub struct TraceState {
    /// Updates left to trace, and the index of the next update.
    pub left: u64,
    pub next: u64,
    /// Finished records, for the run directory to write.
    pub done: Vec<TracedUpdate>,
}

impl TraceState {
    /// Trace the first `k` updates of a run.
    pub fn first(k: u64) -> Self {
        TraceState {
            left: k,
            ..Self::default()
        }
    }
}

/// A tensor of the file being built: name, dtype, shape, little-endian bytes.
struct Entry(String, Dtype, Vec<usize>, Vec<u8>);

fn f32s(name: String, shape: Vec<usize>, v: &[f32]) -> Entry {
    Entry(
        name,
        Dtype::F32,
        shape,
        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    )
}
fn i64s(name: String, shape: Vec<usize>, v: &[usize]) -> Entry {
    let b = v.iter().flat_map(|&x| (x as i64).to_le_bytes()).collect();
    Entry(name, Dtype::I64, shape, b)
}
fn flags(name: String, v: &[bool]) -> Entry {
    let f: Vec<f32> = v.iter().map(|&d| if d { 1.0 } else { 0.0 }).collect();
    f32s(name, vec![v.len()], &f)
}

/// The tensors of agent `i`'s record.
fn agent_entries(i: usize, a: &AgentTrace, team: &dyn Team, out: &mut Vec<Entry>) {
    let layout = team.layouts()[i];
    for spec in layout.tensors() {
        let r = spec.range();
        let sh = spec.shape.clone();
        for (prefix, v) in [
            ("before", &a.before),
            ("opt", &a.opt_before),
            ("grad", &a.grad),
            ("stepped", &a.stepped),
            ("after", &a.after),
        ] {
            if v.len() >= r.end {
                out.push(f32s(
                    format!("{prefix}.{}", spec.name),
                    sh.clone(),
                    &v[r.clone()],
                ));
            }
        }
        // The consensus block's message and draws, tensor by tensor.
        if a.block.start <= r.start && r.end <= a.block.end && !a.block.is_empty() {
            let br = r.start - a.block.start..r.end - a.block.start;
            if a.sent.len() >= br.end {
                out.push(f32s(
                    format!("sent.{}", spec.name),
                    sh.clone(),
                    &a.sent[br.clone()],
                ));
            }
            if a.draws.len() >= br.end {
                let b = a.draws[br].iter().flat_map(|x| x.to_le_bytes()).collect();
                out.push(Entry(
                    format!("draws.{}", spec.name),
                    Dtype::F64,
                    sh.clone(),
                    b,
                ));
            }
        }
    }
    let b = a.actions.len();
    let p = |what: &str| format!("batch.{i}.{what}");
    if a.n_in > 0 && a.obs.len() == b * a.n_in {
        out.push(f32s(p("obs"), vec![b, a.n_in], &a.obs));
    }
    if a.nbr_actions.len() == b * a.n_nbr {
        out.push(i64s(p("nbr_actions"), vec![b, a.n_nbr], &a.nbr_actions));
    }
    out.push(i64s(p("actions"), vec![b], &a.actions));
    out.push(flags(p("dones"), &a.dones));
    for (what, v) in [
        ("rewards", &a.rewards),
        ("values", &a.values),
        ("returns", &a.returns),
        ("advantages", &a.advantages),
    ] {
        out.push(f32s(p(what), vec![v.len()], v));
    }
    out.push(f32s(p("state"), vec![a.state.len()], &a.state));
    if !a.state_c.is_empty() {
        out.push(f32s(p("state_c"), vec![a.state_c.len()], &a.state_c));
    }
    if !a.state_fw.is_empty() {
        out.push(f32s(p("state_fw"), vec![a.state_fw.len()], &a.state_fw));
    }
    if !a.state_fw_c.is_empty() {
        out.push(f32s(
            p("state_fw_c"),
            vec![a.state_fw_c.len()],
            &a.state_fw_c,
        ));
    }
    if !a.fingerprints.is_empty() && b > 0 {
        let na = a.fingerprints.len() / b;
        out.push(f32s(p("fp"), vec![b, na], &a.fingerprints));
    }
}

/// The JSON header of one traced update.
fn header(cfg: &Config, team: &dyn Team, neighbors: &[Vec<usize>], u: &TracedUpdate) -> Value {
    let t = &cfg.train;
    let r = Reference::of_config(cfg);
    let layouts = team.layouts();
    let agents: Vec<Value> = u
        .trace
        .agents
        .iter()
        .enumerate()
        .map(|(i, a)| {
            let names: Vec<&str> = layouts[i]
                .tensors()
                .iter()
                .map(|s| s.name.as_str())
                .collect();
            let block: Vec<&str> = layouts[i]
                .tensors()
                .iter()
                .filter(|s| {
                    !a.block.is_empty() && a.block.start <= s.offset && s.offset < a.block.end
                })
                .map(|s| s.name.as_str())
                .collect();
            json!({
                "id": i,
                "params": names,
                "optimizer_steps": a.opt_steps,
                "loss": {
                    "policy": a.loss.policy_loss,
                    "value": a.loss.value_loss,
                    "entropy": a.loss.entropy,
                    "total": a.loss.loss,
                },
                "grad_norm": a.grad_norm,
                "clip_scale": a.clip_scale,
                "bootstrap": a.bootstrap,
                "consensus_block": block,
            })
        })
        .collect();
    let n = u.trace.agents.len();
    let c = &cfg.consensus;
    json!({
        "format": "macacc-update-trace",
        "version": 1,
        "update": u.index,
        "step": u.step,
        "episode": u.episode,
        "algorithm": t.algorithm.name(),
        "quantize": c.quantize,
        "n_agents": n,
        "batch": u.trace.agents.first().map_or(0, |a| a.actions.len()),
        "batch_starts_episode": u.batch_starts_episode,
        "episode_over": u.episode_over,
        "neighbors": neighbors,
        "settings": {
            "gamma": t.gamma,
            "lr": t.lr,
            "rmsprop_alpha": t.rmsprop_alpha,
            "rmsprop_eps": t.rmsprop_eps,
            "entropy_coef": cfg.entropy_coef(),
            "value_coef": t.value_coef,
            "max_grad_norm": t.max_grad_norm,
            "coop_gamma": t.coop_gamma.unwrap_or(r.coop_gamma),
            "reward_norm": t.reward_norm.unwrap_or(r.reward_norm),
            "eps_c": c.eps_c.or(r.eps_c),
            "critic_lr": t.critic_lr.unwrap_or(t.lr),
            "reference": {
                "global_clip": cfg.reference.global_clip,
                "sequential_consensus": cfg.reference.sequential_consensus,
                "rollout_value": cfg.reference.rollout_value,
                "quantizer": cfg.reference.quantizer,
            },
        },
        "agents": agents,
        "global_grad_norm": u.trace.global_grad_norm,
        "consensus": {
            "round": u.trace.consensus_round,
            "quantizer": (c.quantize > 0).then(|| json!({
                "n": c.quantize,
                "rule": if cfg.reference.quantizer { "reference" } else { "paper" },
                "range": c.fixed_range,
                "ranges": c.ranges.or(cfg.reference.quantizer.then_some(crate::config::REFERENCE_RANGES)),
            })),
        },
    })
}

/// Write update `u` of `team` (agents' neighbours `neighbors`) into
/// `dir/trace/`.
pub fn write(
    dir: &Path,
    cfg: &Config,
    team: &dyn Team,
    neighbors: &[Vec<usize>],
    u: &TracedUpdate,
) -> Result<()> {
    let tdir = dir.join(TRACE_DIR);
    std::fs::create_dir_all(&tdir).with_context(|| format!("cannot create {}", tdir.display()))?;
    let mut entries = Vec::new();
    for (i, a) in u.trace.agents.iter().enumerate() {
        agent_entries(i, a, team, &mut entries);
    }
    let n = u.trace.agents.len();
    let b = u.env_rewards.len() / n.max(1);
    let rewards: Vec<f32> = u.env_rewards.iter().map(|&r| r as f32).collect();
    entries.push(f32s("batch.env_rewards".into(), vec![b, n], &rewards));
    let views = entries
        .iter()
        .map(|Entry(name, dt, shape, bytes)| {
            TensorView::new(*dt, shape.clone(), bytes).map(|v| (name.clone(), v))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let bytes = safetensors::serialize(views, None)?;
    let stem = format!("update-{:05}", u.index);
    write_atomic(&tdir.join(format!("{stem}.safetensors")), &bytes)?;
    let h = serde_json::to_string_pretty(&header(cfg, team, neighbors, u))?;
    write_atomic(&tdir.join(format!("{stem}.json")), h.as_bytes())
}

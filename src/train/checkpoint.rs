//! The checkpoint format: everything a run needs to continue bit for bit
//! (every agent's parameters and RMSprop moments as tensors, the agents'
//! RNGs and counters, the curve so far, the communication counted, the
//! configuration) in one safetensors file. Checkpoints are taken at
//! episode boundaries, where no rollout is in flight.

use anyhow::{Context, Result, bail};

use super::curve::{EpisodeRow, curve_csv, parse_curve};
use crate::algo::a2c::AgentCheckpoint;
use crate::algo::team::{Team, TeamComm};
use crate::comm::{CommReport, StepTraffic};
use crate::model::{extract_tensors, insert_tensors};
use crate::tensorfile::TensorFile;

const CHECKPOINT_FORMAT: &str = "macacc-checkpoint";
/// 2: with the content checksum (files of version 1 still resume).
const CHECKPOINT_VERSION: &str = "2";

/// The trainer's state besides the team's tensors.
#[derive(Debug, Clone)]
pub struct Progress {
    pub algorithm: String,
    pub step: u64,
    pub episode: u64,
    pub config_toml: String,
    pub rows: Vec<EpisodeRow>,
    /// Communication counted so far (the whole run).
    pub comm: TeamComm,
    pub round: Option<u64>,
}

/// The checkpoint file of `team` at `progress`.
pub fn write(team: &dyn Team, p: &Progress) -> Result<TensorFile> {
    let layouts = team.layouts();
    let mut f = TensorFile::default();
    insert_tensors(&mut f, "model.", &layouts, &team.params());
    insert_tensors(&mut f, "optimizer.", &layouts, &team.moments());
    let m = &mut f.metadata;
    m.insert("format".into(), CHECKPOINT_FORMAT.into());
    m.insert("version".into(), CHECKPOINT_VERSION.into());
    m.insert("algorithm".into(), p.algorithm.clone());
    m.insert("step".into(), p.step.to_string());
    m.insert("episode".into(), p.episode.to_string());
    m.insert(
        "agents".into(),
        serde_json::to_string(&team.agent_states())?,
    );
    m.insert("config".into(), p.config_toml.clone());
    m.insert("curve".into(), curve_csv(&p.rows));
    if let (Some(r), Some(round)) = (&p.comm.params, p.round) {
        m.insert("comm".into(), serde_json::to_string(r)?);
        m.insert("round".into(), round.to_string());
    }
    m.insert("steps_comm".into(), serde_json::to_string(&p.comm.steps)?);
    if !p.comm.channels.is_empty() {
        m.insert(
            "channel_comm".into(),
            serde_json::to_string(&p.comm.channels)?,
        );
    }
    Ok(f)
}

/// What [`restore`] read besides the team's state.
#[derive(Debug, Clone)]
pub struct Restored {
    pub step: u64,
    pub episode: u64,
    pub rows: Vec<EpisodeRow>,
    /// Communication counted before the checkpoint.
    pub comm_params: Option<CommReport>,
    pub comm_steps: Option<StepTraffic>,
    /// What the V2V channels counted (lossy channels only).
    pub comm_channels: Vec<crate::comm::channel::ChannelReport>,
}

/// Check the checkpoint's format and algorithm, restore the team's
/// tensors and agent states from it, and return the rest.
pub fn restore(f: &TensorFile, algorithm: &str, team: &mut dyn Team) -> Result<Restored> {
    if f.meta("format")? != CHECKPOINT_FORMAT {
        bail!("not a macacc checkpoint");
    }
    let version = f.meta("version")?;
    if version != CHECKPOINT_VERSION && version != "1" {
        bail!(
            "checkpoint version {version} is not supported (this build reads 1 and {CHECKPOINT_VERSION})"
        );
    }
    let alg = f.meta("algorithm")?;
    if alg != algorithm {
        bail!("the checkpoint is from algorithm `{alg}`, the run is configured for `{algorithm}`");
    }
    let layouts = team.layouts();
    let params = extract_tensors(f, "model.", &layouts)?;
    let moments = extract_tensors(f, "optimizer.", &layouts)?;
    let states: Vec<AgentCheckpoint> =
        serde_json::from_str(f.meta("agents")?).context("corrupt agent state in the checkpoint")?;
    if states.len() != layouts.len() {
        bail!(
            "the checkpoint has {} agents, the run has {}",
            states.len(),
            layouts.len()
        );
    }
    let bad = |k: &str| anyhow::anyhow!("corrupt `{k}` in the checkpoint");
    let step = f.meta("step")?.parse().map_err(|_| bad("step"))?;
    let episode = f.meta("episode")?.parse().map_err(|_| bad("episode"))?;
    let rows = parse_curve(f.meta("curve")?)?;
    if rows.len() as u64 != episode {
        bail!(
            "the checkpoint's curve has {} rows for {episode} episodes",
            rows.len()
        );
    }
    team.restore(&params, &moments, states);
    team.reset_comm();
    // Checkpoints written before per-step accounting existed lack it.
    let comm_steps = match f.metadata.get("steps_comm") {
        Some(text) => {
            Some(serde_json::from_str(text).context("corrupt `steps_comm` in the checkpoint")?)
        }
        None => None,
    };
    let mut comm_params = None;
    if team.consensus_round().is_some() {
        comm_params = Some(
            serde_json::from_str(f.meta("comm")?).context("corrupt `comm` in the checkpoint")?,
        );
        // Rounds continue where they were (messages carry the round).
        team.set_consensus_round(f.meta("round")?.parse().map_err(|_| bad("round"))?);
    }
    let comm_channels = match f.metadata.get("channel_comm") {
        Some(text) => {
            serde_json::from_str(text).context("corrupt `channel_comm` in the checkpoint")?
        }
        None => Vec::new(),
    };
    Ok(Restored {
        step,
        episode,
        rows,
        comm_params,
        comm_steps,
        comm_channels,
    })
}

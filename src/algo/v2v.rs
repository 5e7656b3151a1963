//! The team side of the V2V channel (docs/channel.md): one message flow's
//! channel between the agents, started afresh every episode from the run
//! seed and the episode seed, and what it counted over the run.
//!
//! Why afresh per episode: a checkpoint is taken between episodes, so a
//! resumed run draws exactly what the uninterrupted run would have drawn
//! without storing any channel state; messages still in flight when an
//! episode ends are dropped with it.

use crate::comm::CommGraph;
use crate::comm::channel::{
    Channel, ChannelConfig, ChannelError, ChannelReport, Flow, Missing, Relay,
};

/// A lossy, late or limited V2V channel (docs/channel.md).
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelSpec {
    pub cfg: ChannelConfig,
    /// The length of a control step and of a consensus round, in seconds.
    pub step_seconds: f64,
    pub round_seconds: f64,
}

impl ChannelSpec {
    /// The seed of a flow's channel in the episode seeded `episode_seed`
    /// of a run seeded `run_seed`.
    pub fn seed(run_seed: u64, episode_seed: u64) -> u64 {
        crate::comm::channel::mix_seed(run_seed, episode_seed)
    }
}

/// One flow's channel with its payloads.
#[derive(Debug, Clone)]
pub struct FlowLink<T> {
    pub relay: Relay<T>,
    spec: ChannelSpec,
    graph: CommGraph,
    flow: Flow,
    run_seed: u64,
    /// What the channels of earlier episodes counted.
    past: Option<ChannelReport>,
}

/// The graph in which agent `i` listens to `nbrs[i]`.
pub fn listen_graph(nbrs: &[Vec<usize>]) -> Result<CommGraph, ChannelError> {
    CommGraph::of_neighbours(nbrs.len(), 1.0, |i| nbrs[i].clone()).map_err(|e| {
        ChannelError::Config(crate::check::range_err(
            "channel graph",
            e,
            "the environment's neighbour lists",
        ))
    })
}

impl<T: Copy + Default> FlowLink<T> {
    /// `flow`'s channel where agent `i` hears `nbrs[i]` and agent `j` sends
    /// `widths[j]` values a tick; a missing message is read as `missing`
    /// says.
    pub fn new(
        spec: &ChannelSpec,
        nbrs: &[Vec<usize>],
        widths: &[usize],
        flow: Flow,
        run_seed: u64,
        missing: Missing,
    ) -> Result<Self, ChannelError> {
        let graph = listen_graph(nbrs)?;
        let ch = Self::channel(spec, &graph, flow, run_seed, 0)?;
        Ok(FlowLink {
            relay: Relay::new(ch, missing, nbrs.to_vec(), widths),
            spec: spec.clone(),
            graph,
            flow,
            run_seed,
            past: None,
        })
    }

    fn channel(
        spec: &ChannelSpec,
        graph: &CommGraph,
        flow: Flow,
        run_seed: u64,
        episode_seed: u64,
    ) -> Result<Channel, ChannelError> {
        let tick = match flow {
            Flow::Consensus => spec.round_seconds,
            Flow::States | Flow::StepMessages | Flow::Gradients => spec.step_seconds,
        };
        let seed = ChannelSpec::seed(run_seed, episode_seed);
        Channel::new(&spec.cfg, graph, seed, flow, tick)
    }

    /// A new episode seeded `episode_seed`: a fresh channel, nothing held.
    pub fn restart(&mut self, episode_seed: u64) -> Result<(), ChannelError> {
        let ch = Self::channel(
            &self.spec,
            &self.graph,
            self.flow,
            self.run_seed,
            episode_seed,
        )?;
        let old = self.relay.restart(ch);
        self.past = Some(match &self.past {
            Some(p) => p.merged(&old),
            None => old,
        });
        Ok(())
    }

    /// Everything counted since construction (or [`FlowLink::reset_stats`]).
    pub fn report(&self) -> ChannelReport {
        let now = self.relay.channel().report();
        match &self.past {
            Some(p) => p.merged(&now),
            None => now,
        }
    }

    /// Forget what was counted.
    pub fn reset_stats(&mut self) {
        self.past = None;
        self.relay.channel_mut().reset_stats();
    }

    /// A copy for a greedy policy: the same channel, nothing counted.
    pub fn fresh_copy(&self) -> Self {
        let mut c = self.clone();
        c.reset_stats();
        c
    }
}

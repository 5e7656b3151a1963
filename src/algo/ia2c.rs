//! IA2C (docs/model.md sections 2 and 4): the base A2C agent as an independent
//! learner. Its input is its own observation followed by each neighbour's;
//! one shared trunk `fc_layer -> lstm_layer` feeds `actor_head` and
//! `critic_head`. Nothing else: no fingerprints, no consensus.

use super::independent::Independent;
use super::independent::NoConsensus;
use super::inputs::InputKind;
use super::net::LayerNames;

/// IA2C.
#[derive(Debug, Clone, Copy)]
pub struct Ia2c;

impl Independent for Ia2c {
    type Rule = NoConsensus;

    fn input(self) -> InputKind {
        InputKind::WithNeighbours
    }

    /// `{i}.fc_layer`, `{i}.lstm_layer`, `{i}.actor_head`, `{i}.critic_head`.
    fn layer_names(self, i: usize, _n_nbr: usize) -> LayerNames {
        LayerNames {
            fc_x: format!("{i}.fc_layer"),
            fc_p: None,
            lstm: format!("{i}.lstm_layer"),
            critic_trunk: None,
            actor_head: format!("{i}.actor_head"),
            critic_head: format!("{i}.critic_head"),
        }
    }
}

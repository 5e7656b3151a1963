//! IA2C (SPEC sections 2 and 4): the base A2C agent. Its input is its own
//! observation followed by each neighbour's; one shared trunk
//! `fc_layer -> lstm_layer` feeds `actor_head` and `critic_head`.

use super::net::LayerNames;

/// Agent `i`'s layer names: `{i}.fc_layer`, `{i}.lstm_layer`, heads.
pub fn layer_names(i: usize) -> LayerNames {
    LayerNames {
        fc_x: format!("{i}.fc_layer"),
        fc_p: None,
        lstm: format!("{i}.lstm_layer"),
        critic_trunk: None,
        actor_head: format!("{i}.actor_head"),
        critic_head: format!("{i}.critic_head"),
    }
}

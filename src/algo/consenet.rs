//! ConseNet (SPEC sections 4 and 6): every agent sees its own observation
//! only (`fc_x_layers.{i}` 5 -> 64 -> `lstm_layers.{i}` -> heads, one shared
//! trunk), and after every batch update its recurrent layer becomes the mean
//! of its own and its neighbours' ([`super::consensus::Rule::Mean`]), sent
//! as full-precision messages.

use super::net::LayerNames;

/// Agent `i`'s layer names (the reference's multi-agent module prefixes).
pub fn layer_names(i: usize) -> LayerNames {
    LayerNames {
        fc_x: format!("fc_x_layers.{i}"),
        fc_p: None,
        lstm: format!("lstm_layers.{i}"),
        critic_trunk: None,
        actor_head: format!("actor_heads.{i}"),
        critic_head: format!("critic_heads.{i}"),
    }
}

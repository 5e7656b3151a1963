//! FPrint (SPEC sections 2 and 4): IA2C plus the neighbours' fingerprints
//! (their action probabilities of the previous step, appended to the input).
//! The difference: a second encoder `fc_p_layer` for the fingerprint part,
//! concatenated with the state encoding `fc_x_layer` before `lstm_layer`.

use super::net::LayerNames;

/// Agent `i`'s layer names. Without neighbours there is no fingerprint and
/// no `fc_p_layer` (as in the reference).
pub fn layer_names(i: usize, has_neighbours: bool) -> LayerNames {
    LayerNames {
        fc_x: format!("{i}.fc_x_layer"),
        fc_p: has_neighbours.then(|| format!("{i}.fc_p_layer")),
        lstm: format!("{i}.lstm_layer"),
        critic_trunk: None,
        actor_head: format!("{i}.actor_head"),
        critic_head: format!("{i}.critic_head"),
    }
}

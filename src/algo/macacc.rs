//! MACACC and QMACACC(n) (paper section IV, eq. 8 and Algorithms 1-2): IA2C's
//! inputs, but each agent has a separate actor (`fc_layer_a -> lstm_layer_a
//! -> actor_head`) and critic (`fc_layer_c -> lstm_layer_c -> critic_head`).
//! The difference from IA2C is one step after every batch update: the
//! critic's recurrent layer moves towards the neighbours' (quantized) ones,
//! `x_i += step_i + eps_c * sum_j w_ij (Q(x_j) - Q(x_i))`
//! ([`super::consensus::Rule::Macacc`]).

use super::net::LayerNames;
use crate::env::cacc::Scenario;

/// Agent `i`'s layer names.
pub fn layer_names(i: usize) -> LayerNames {
    LayerNames {
        fc_x: format!("{i}.fc_layer_a"),
        fc_p: None,
        lstm: format!("{i}.lstm_layer_a"),
        critic_trunk: Some((format!("{i}.fc_layer_c"), format!("{i}.lstm_layer_c"))),
        actor_head: format!("{i}.actor_head"),
        critic_head: format!("{i}.critic_head"),
    }
}

/// The paper's consensus step size eps_c per scenario.
pub fn reference_eps_c(scenario: Scenario) -> f64 {
    match scenario {
        Scenario::Catchup => 1e-3,
        Scenario::Slowdown => 1e-4,
    }
}

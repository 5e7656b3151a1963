//! FPrint (docs/model.md sections 2 and 4): IA2C plus the neighbours' fingerprints,
//! their action probabilities of the previous step (uniform at the episode
//! start), appended to the input after the neighbours' observations
//! ([`InputKind::WithFingerprints`]). The network's difference: a second
//! encoder `fc_p_layer` for the fingerprint part, concatenated with the
//! state encoding `fc_x_layer` before `lstm_layer` (128 -> 64). Without
//! neighbours there is no fingerprint and no `fc_p_layer` (as in the
//! reference).

use super::independent::Independent;
use super::independent::NoConsensus;
use super::inputs::InputKind;
use super::net::LayerNames;

/// FPrint.
#[derive(Debug, Clone, Copy)]
pub struct Fprint;

impl Independent for Fprint {
    type Rule = NoConsensus;

    fn input(self) -> InputKind {
        InputKind::WithFingerprints
    }

    fn layer_names(self, i: usize, n_nbr: usize) -> LayerNames {
        LayerNames {
            fc_x: format!("{i}.fc_x_layer"),
            fc_p: (n_nbr > 0).then(|| format!("{i}.fc_p_layer")),
            lstm: format!("{i}.lstm_layer"),
            critic_trunk: None,
            actor_head: format!("{i}.actor_head"),
            critic_head: format!("{i}.critic_head"),
        }
    }
}

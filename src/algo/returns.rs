//! Discounted returns and advantages of one batch (docs/model.md section 5):
//! `R_t = r_t + gamma * R_{t+1}`, restarting at episode ends, bootstrapped
//! from the critic's value of the next observation (0 if the episode ended),
//! and `A_t = R_t - v_t` with the value stored during the rollout.

/// Fill `returns` and `advantages` for one agent's batch.
///
/// `rewards[t]` is the (mixed, normalised) training reward of step t,
/// `values[t]` the rollout value, `dones[t]` whether the episode ended with
/// step t, `bootstrap` the value of the observation after the last step.
pub fn discounted_returns(
    rewards: &[f32],
    values: &[f32],
    dones: &[bool],
    bootstrap: f32,
    gamma: f32,
    returns: &mut [f32],
    advantages: &mut [f32],
) {
    let mut r_next = bootstrap;
    for t in (0..rewards.len()).rev() {
        let keep = if dones[t] { 0.0 } else { 1.0 };
        let r = rewards[t] + gamma * r_next * keep;
        returns[t] = r;
        advantages[t] = r - values[t];
        r_next = r;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_returns() {
        let (mut ret, mut adv) = ([0.0f32; 3], [0.0f32; 3]);
        // Not done: bootstrap 10, gamma 0.5: R2 = 3 + 5 = 8, R1 = 2 + 4 = 6,
        // R0 = 1 + 3 = 4.
        discounted_returns(
            &[1.0, 2.0, 3.0],
            &[1.0, 1.0, 1.0],
            &[false; 3],
            10.0,
            0.5,
            &mut ret,
            &mut adv,
        );
        assert_eq!(ret, [4.0, 6.0, 8.0]);
        assert_eq!(adv, [3.0, 5.0, 7.0]);
        // The episode ends with the last step: the bootstrap is ignored.
        discounted_returns(
            &[1.0, 2.0, 3.0],
            &[0.0; 3],
            &[false, false, true],
            10.0,
            0.5,
            &mut ret,
            &mut adv,
        );
        assert_eq!(ret, [2.75, 3.5, 3.0]);
        // A restart inside the batch cuts the sum at the episode end.
        discounted_returns(
            &[1.0, 2.0, 3.0],
            &[0.0; 3],
            &[false, true, false],
            10.0,
            0.5,
            &mut ret,
            &mut adv,
        );
        assert_eq!(ret, [2.0, 2.0, 8.0]);
    }
}

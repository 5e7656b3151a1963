//! The spatially discounted training reward of SPEC section 3:
//! agent i trains on `sum_d gamma_c^d * sum_{j: dist(i,j) = d} r_j`,
//! divided by `reward_norm` (with `0^0 = 1`: gamma_c = 0 keeps the own
//! reward only, gamma_c = 1 gives every agent the global sum).

use super::MultiAgentEnv;

/// Precomputed mixing weights `w_ij = gamma_c^dist(i,j) / reward_norm`.
#[derive(Debug, Clone)]
pub struct SpatialReward {
    n: usize,
    weights: Vec<f64>,
}

impl SpatialReward {
    /// Weights for `env`'s graph distances.
    pub fn new<E: MultiAgentEnv + ?Sized>(env: &E, gamma_c: f64, reward_norm: f64) -> Self {
        let n = env.n_agents();
        let mut weights = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                let d = env.distance(i, j);
                // powi(0) is 1 even for gamma_c = 0, as SPEC's 0^0 = 1;
                // gamma_c < 0 (ATSC, SPEC 9): every agent gets the global sum.
                let w = if gamma_c < 0.0 {
                    1.0
                } else {
                    gamma_c.powi(d as i32)
                };
                weights[i * n + j] = w / reward_norm;
            }
        }
        Self { n, weights }
    }

    /// Mix the reward vector `r` into each agent's training reward `out`.
    pub fn apply(&self, r: &[f64], out: &mut [f64]) {
        for (i, o) in out.iter_mut().enumerate().take(self.n) {
            let w = &self.weights[i * self.n..(i + 1) * self.n];
            *o = w.iter().zip(r).map(|(w, r)| w * r).sum();
        }
    }
}

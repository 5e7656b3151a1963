//! The spatially discounted training reward of docs/model.md section 3:
//! agent i trains on `sum_d gamma_c^d * sum_{j: dist(i,j) = d} r_j`,
//! divided by `reward_norm` (with `0^0 = 1`: gamma_c = 0 keeps the own
//! reward only, gamma_c = 1 gives every agent the global sum).

use super::MultiAgentEnv;

/// The mixing weights `w(d) = gamma_c^d / reward_norm` by graph distance
/// `d`, and each agent's distances packed by run: memory grows with the
/// agents and the graph's diameter, not with the square of the agents
/// (for a chain, agent i's distances are `i, i-1, ..., 1, 0, 1, ...`).
#[derive(Debug, Clone)]
pub struct SpatialReward {
    /// `w(d)` for every distance that occurs.
    by_distance: Vec<f64>,
    /// Per agent: runs `(first j, first distance, length, step)` covering
    /// `j = 0..n` in order, with distance `first + step * k` along a run
    /// (`step` in -1, 0, 1).
    runs: Vec<Vec<Run>>,
}

#[derive(Debug, Clone, Copy)]
struct Run {
    len: usize,
    d0: usize,
    step: isize,
}

impl SpatialReward {
    /// Weights for `env`'s graph distances.
    pub fn new<E: MultiAgentEnv + ?Sized>(env: &E, gamma_c: f64, reward_norm: f64) -> Self {
        let n = env.n_agents();
        let mut max_d = 0;
        let runs = (0..n)
            .map(|i| {
                let mut runs: Vec<Run> = Vec::new();
                for j in 0..n {
                    let d = env.distance(i, j);
                    max_d = max_d.max(d);
                    if let Some(last) = runs.last_mut() {
                        let at = last.d0 as isize + last.step * (last.len as isize - 1);
                        let diff = d as isize - at;
                        if last.len == 1 && diff.abs() <= 1 {
                            last.step = diff;
                            last.len += 1;
                            continue;
                        }
                        if last.len > 1 && diff == last.step {
                            last.len += 1;
                            continue;
                        }
                    }
                    runs.push(Run {
                        len: 1,
                        d0: d,
                        step: 0,
                    });
                }
                runs
            })
            .collect();
        // powi(0) is 1 even for gamma_c = 0, as docs/model.md's 0^0 = 1;
        // gamma_c < 0 (ATSC, docs/model.md section 9): every agent gets the global sum.
        let by_distance = (0..=max_d)
            .map(|d| {
                let w = if gamma_c < 0.0 {
                    1.0
                } else {
                    gamma_c.powi(d as i32)
                };
                w / reward_norm
            })
            .collect();
        Self { by_distance, runs }
    }

    /// Mix the reward vector `r` into each agent's training reward `out`:
    /// `out_i = sum_j w(dist(i, j)) r_j`, summed in agent order.
    pub fn apply(&self, r: &[f64], out: &mut [f64]) {
        for (o, runs) in out.iter_mut().zip(&self.runs) {
            // From -0.0, as `Iterator::sum` of f64 starts (the same bits
            // as the earlier matrix form's `sum()`).
            let mut sum = -0.0;
            let mut j = 0;
            for run in runs {
                let mut d = run.d0 as isize;
                for &rj in &r[j..j + run.len] {
                    sum += self.by_distance[d as usize] * rj;
                    d += run.step;
                }
                j += run.len;
            }
            *o = sum;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::EnvError;

    /// A graph given by its distance matrix (a star and a chain mixed).
    struct Graph(Vec<Vec<usize>>);

    impl MultiAgentEnv for Graph {
        fn n_agents(&self) -> usize {
            self.0.len()
        }
        fn n_actions(&self, _: usize) -> usize {
            1
        }
        fn obs_dim(&self, _: usize) -> usize {
            1
        }
        fn neighbors(&self, _: usize) -> &[usize] {
            &[]
        }
        fn distance(&self, i: usize, j: usize) -> usize {
            self.0[i][j]
        }
        fn episode_steps(&self) -> usize {
            1
        }
        fn t(&self) -> usize {
            0
        }
        fn reset(&mut self, _: u64) -> Result<(), EnvError> {
            Ok(())
        }
        fn set_train_mode(&mut self, _: bool) {}
        fn step(&mut self, _: &[usize], _: &mut [f64]) -> Result<bool, EnvError> {
            Ok(true)
        }
        fn observe(&self, _: usize, _: &mut [f64]) {}
    }

    #[test]
    fn equals_the_dense_sum_to_the_bit() {
        // Distances with runs up, down, flat and jumps.
        let d = vec![
            vec![0, 1, 2, 3, 1, 5],
            vec![1, 0, 1, 2, 2, 4],
            vec![2, 1, 0, 1, 3, 3],
            vec![3, 2, 1, 0, 4, 2],
            vec![1, 2, 3, 4, 0, 6],
            vec![5, 4, 3, 2, 6, 0],
        ];
        let env = Graph(d.clone());
        let r = [-3.5, 0.25, -1e3, 7.0, -0.0, 2.5e-7];
        for (g, norm) in [(0.0, 800.0), (1.0, 5000.0), (0.9, 2.0), (0.37, 1.0)] {
            let mut out = [0.0; 6];
            SpatialReward::new(&env, g, norm).apply(&r, &mut out);
            for i in 0..6 {
                let want: f64 = (0..6).map(|j| g.powi(d[i][j] as i32) / norm * r[j]).sum();
                assert_eq!(out[i].to_bits(), want.to_bits(), "agent {i}, gamma {g}");
            }
        }
        // All-zero rewards keep the sign of the dense sum.
        let mut out = [1.0; 6];
        SpatialReward::new(&env, 0.0, 1.0).apply(&[-0.0; 6], &mut out);
        assert!(out.iter().all(|o| *o == 0.0 && o.is_sign_negative()));
    }
}

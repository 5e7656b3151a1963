//! The communication graph: neighbour lists `N_i` with weights `w_ij`.

use super::LinkError;

/// Directed communication graph: agent `i` receives from its neighbours
/// `N_i` and weights neighbour `j`'s message with `w_ij` (paper eq. 8 and
/// Algorithm 2; docs/model.md section 6, `w_ij = 1` for neighbours).
#[derive(Debug, Clone, PartialEq)]
pub struct CommGraph {
    /// `neighbours[i] = [(j, w_ij)]`, the agents `i` receives from.
    pub(super) neighbours: Vec<Vec<(usize, f32)>>,
    /// `receivers[j] = [(i, slot)]`: `j`'s message goes to `i`, into
    /// `i`'s slot number `slot` (the position of `j` in `neighbours[i]`).
    pub(super) receivers: Vec<Vec<(usize, usize)>>,
}

impl CommGraph {
    /// The platoon chain: `N_i = {i-1, i+1}` within `0..n_agents`, `w = 1`.
    pub fn chain(n_agents: usize) -> Self {
        let neighbours = (0..n_agents)
            .map(|i| {
                let mut v = Vec::with_capacity(2);
                if i > 0 {
                    v.push((i - 1, 1.0));
                }
                if i + 1 < n_agents {
                    v.push((i + 1, 1.0));
                }
                v
            })
            .collect();
        Self::build(neighbours)
    }

    /// The chain closed into a ring: `N_i = {i-1, i+1} mod n`, weight `w`.
    pub fn ring(n_agents: usize, w: f32) -> Result<Self, LinkError> {
        let n = n_agents;
        Self::from_sorted_sets(n, w, |i| vec![(i + n - 1) % n, (i + 1) % n])
    }

    /// Everyone talks to everyone, weight `w`.
    pub fn complete(n_agents: usize, w: f32) -> Result<Self, LinkError> {
        Self::from_sorted_sets(n_agents, w, |i| (0..n_agents).filter(|&j| j != i).collect())
    }

    /// The graph of an environment's neighbour lists (kept in their order),
    /// weight `w` on every link.
    pub fn of_neighbours(
        n_agents: usize,
        w: f32,
        nbrs: impl Fn(usize) -> Vec<usize>,
    ) -> Result<Self, LinkError> {
        Self::from_neighbours(
            (0..n_agents)
                .map(|i| nbrs(i).into_iter().map(|j| (j, w)).collect())
                .collect(),
        )
    }

    /// Neighbour sets (increasing order, no self-loops or duplicates).
    fn from_sorted_sets(
        n_agents: usize,
        w: f32,
        nbrs: impl Fn(usize) -> Vec<usize>,
    ) -> Result<Self, LinkError> {
        Self::of_neighbours(n_agents, w, |i| {
            let mut v: Vec<usize> = nbrs(i).into_iter().filter(|&j| j != i).collect();
            v.sort_unstable();
            v.dedup();
            v
        })
    }

    /// Graph from neighbour lists `neighbours[i] = [(j, w_ij)]` (any order;
    /// the order is kept for delivery). Self-loops, duplicates, indices out
    /// of range and non-finite weights are errors.
    pub fn from_neighbours(neighbours: Vec<Vec<(usize, f32)>>) -> Result<Self, LinkError> {
        let n_agents = neighbours.len();
        for (i, list) in neighbours.iter().enumerate() {
            for (k, &(j, w)) in list.iter().enumerate() {
                if j >= n_agents {
                    return Err(LinkError::AgentOutOfRange { agent: j, n_agents });
                }
                if j == i {
                    return Err(LinkError::SelfLoop { agent: i });
                }
                if list[..k].iter().any(|&(j2, _)| j2 == j) {
                    return Err(LinkError::DuplicateNeighbour {
                        agent: i,
                        neighbour: j,
                    });
                }
                if !w.is_finite() {
                    return Err(LinkError::BadWeight {
                        agent: i,
                        neighbour: j,
                        weight: w,
                    });
                }
            }
        }
        Ok(Self::build(neighbours))
    }

    fn build(neighbours: Vec<Vec<(usize, f32)>>) -> Self {
        let mut receivers = vec![Vec::new(); neighbours.len()];
        for (i, list) in neighbours.iter().enumerate() {
            for (slot, &(j, _)) in list.iter().enumerate() {
                receivers[j].push((i, slot));
            }
        }
        Self {
            neighbours,
            receivers,
        }
    }

    /// Number of agents.
    pub fn n_agents(&self) -> usize {
        self.neighbours.len()
    }

    /// `N_i` with weights: `[(j, w_ij)]` (empty if `i` is out of range).
    pub fn neighbours(&self, i: usize) -> &[(usize, f32)] {
        self.neighbours.get(i).map_or(&[], Vec::as_slice)
    }

    /// `w_ij` if `j` is in `N_i`.
    pub fn weight(&self, i: usize, j: usize) -> Option<f32> {
        self.neighbours(i)
            .iter()
            .find(|&&(k, _)| k == j)
            .map(|&(_, w)| w)
    }

    /// All directed links `(from, to)`, sorted.
    pub fn links(&self) -> Vec<(usize, usize)> {
        let mut v: Vec<(usize, usize)> = self
            .neighbours
            .iter()
            .enumerate()
            .flat_map(|(i, l)| l.iter().map(move |&(j, _)| (j, i)))
            .collect();
        v.sort_unstable();
        v
    }
}

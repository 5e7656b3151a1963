//! Per-step messages (the communicating baselines' hidden states and
//! fingerprints, every algorithm's shared states and actions): bytes per
//! directed link, so the communication cost of all algorithms can be
//! compared per agent and environment step. Payloads are f32 values; a
//! message's bytes are 4 per value it carries.

use serde::{Deserialize, Serialize};

/// Bytes of the per-step messages, counted per directed link.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StepTraffic {
    /// What one step message holds.
    pub message: String,
    /// f32 values of one step message (state, fingerprint, hidden state).
    pub floats_per_message: u64,
    /// Training environment steps the counts cover.
    pub env_steps: u64,
    /// Forward messages (state, fingerprint, hidden state; then the action).
    pub forward_messages: u64,
    pub forward_bytes: u64,
    /// Gradient messages of the updates (dL/dh back along each link).
    pub gradient_messages: u64,
    pub gradient_bytes: u64,
    /// `(forward_bytes + gradient_bytes) / (agents * env_steps)`.
    pub bytes_per_agent_per_step: f64,
    pub per_link: Vec<LinkTraffic>,
}

/// One directed link's per-step traffic.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LinkTraffic {
    pub from: usize,
    pub to: usize,
    pub forward_bytes: u64,
    pub gradient_bytes: u64,
}

impl StepTraffic {
    pub fn new(nbrs: &[Vec<usize>], message: String, floats: usize) -> Self {
        let per_link = nbrs
            .iter()
            .enumerate()
            .flat_map(|(i, nb)| {
                nb.iter().map(move |&j| LinkTraffic {
                    from: i,
                    to: j,
                    ..LinkTraffic::default()
                })
            })
            .collect();
        StepTraffic {
            message,
            floats_per_message: floats as u64,
            per_link,
            ..StepTraffic::default()
        }
    }

    fn link(&mut self, from: usize, to: usize) -> Option<&mut LinkTraffic> {
        self.per_link
            .iter_mut()
            .find(|l| l.from == from && l.to == to)
    }

    pub fn forward(&mut self, from: usize, to: usize, floats: usize) {
        let bytes = 4 * floats as u64;
        self.forward_messages += 1;
        self.forward_bytes += bytes;
        if let Some(l) = self.link(from, to) {
            l.forward_bytes += bytes;
        }
    }

    pub fn gradient(&mut self, from: usize, to: usize, floats: usize) {
        let bytes = 4 * floats as u64;
        self.gradient_messages += 1;
        self.gradient_bytes += bytes;
        if let Some(l) = self.link(from, to) {
            l.gradient_bytes += bytes;
        }
    }

    pub fn finish(&mut self, n_agents: usize) {
        let d = (n_agents as u64 * self.env_steps) as f64;
        self.bytes_per_agent_per_step = if d > 0.0 {
            (self.forward_bytes + self.gradient_bytes) as f64 / d
        } else {
            0.0
        };
    }

    /// The same links and message description with every count at zero.
    pub fn cleared(&self) -> StepTraffic {
        let mut out = StepTraffic {
            message: self.message.clone(),
            floats_per_message: self.floats_per_message,
            per_link: self.per_link.clone(),
            ..StepTraffic::default()
        };
        for l in &mut out.per_link {
            (l.forward_bytes, l.gradient_bytes) = (0, 0);
        }
        out
    }

    /// The sum of two counts of the same team (a resumed run).
    pub fn merged(&self, other: &StepTraffic, n_agents: usize) -> StepTraffic {
        let mut out = self.clone();
        out.env_steps += other.env_steps;
        out.forward_messages += other.forward_messages;
        out.forward_bytes += other.forward_bytes;
        out.gradient_messages += other.gradient_messages;
        out.gradient_bytes += other.gradient_bytes;
        for (a, b) in out.per_link.iter_mut().zip(&other.per_link) {
            a.forward_bytes += b.forward_bytes;
            a.gradient_bytes += b.gradient_bytes;
        }
        out.finish(n_agents);
        out
    }
}

impl StepTraffic {
    /// One environment step in which link `k` of [`StepTraffic::per_link`]
    /// carried one forward message of `floats[k]` values.
    pub fn add_step(&mut self, floats: &[usize]) {
        self.env_steps += 1;
        for (l, &f) in self.per_link.iter_mut().zip(floats) {
            let bytes = 4 * f as u64;
            l.forward_bytes += bytes;
            self.forward_messages += 1;
            self.forward_bytes += bytes;
        }
    }

    /// `steps` environment steps in which every link carried one forward
    /// message of `floats` values.
    pub fn add_uniform_steps(&mut self, steps: u64, floats: usize) {
        let bytes = 4 * floats as u64 * steps;
        self.env_steps += steps;
        for l in &mut self.per_link {
            l.forward_bytes += bytes;
            self.forward_messages += steps;
            self.forward_bytes += bytes;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_bytes_per_link_and_step() {
        // Chain of 3: links 0->1, 1->0, 1->2, 2->1.
        let nbrs = vec![vec![1], vec![0, 2], vec![1]];
        let mut t = StepTraffic::new(&nbrs, "x".into(), 10);
        assert_eq!(t.per_link.len(), 4);
        t.forward(1, 2, 10);
        t.gradient(2, 1, 5);
        t.env_steps = 1;
        t.finish(3);
        assert_eq!((t.forward_bytes, t.gradient_bytes), (40, 20));
        assert_eq!(t.per_link[2].forward_bytes, 40);
        assert_eq!(t.per_link[3].gradient_bytes, 20);
        assert!((t.bytes_per_agent_per_step - 60.0 / 3.0).abs() < 1e-12);
        let mut u = StepTraffic::new(&nbrs, "x".into(), 10);
        u.add_uniform_steps(2, 6);
        u.finish(3);
        // 4 links x 2 steps x 24 bytes.
        assert_eq!(u.forward_bytes, 192);
        assert_eq!(u.forward_messages, 8);
        assert!((u.bytes_per_agent_per_step - 192.0 / 6.0).abs() < 1e-12);
        let m = t.merged(&u, 3);
        assert_eq!(m.forward_bytes, 232);
        assert_eq!(m.env_steps, 3);
        assert_eq!(m.per_link[2].forward_bytes, 40 + 48);
    }
}

//! The K-platoon vector env behind `macacc.cacc_v0.vector_env`: K
//! [`CaccEnv`]s stepped in one call, the GIL released while they step
//! (split over threads when the batch is big enough to pay for them), their
//! observations, rewards and flags in flat buffers the Python side turns
//! into `[K, N, 5]`, `[K, N]` and `[K]` numpy arrays.
//!
//! Auto-reset follows Gymnasium's default (`AutoresetMode.NEXT_STEP`): the
//! step after a platoon's episode ended resets it (its actions are ignored,
//! its rewards are 0 and its flags false) instead of stepping it.

use numpy::{PyArray1, PyReadonlyArray1};
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use macacc::env::MultiAgentEnv;
use macacc::env::cacc::{CaccConfig, CaccEnv, N_ACTIONS, OBS_DIM};

use crate::{guard, runtime_err, value_err};

/// Agent-steps per call below which one thread does the whole batch: a
/// platoon agent-step costs tens of nanoseconds, a thread tens of
/// microseconds to start (measured in docs/python.md).
const MIN_AGENTS_PER_THREAD: usize = 16_384;

/// The largest batch accepted (memory: ~1 kB per vehicle).
pub const MAX_ENVS: usize = 1 << 20;

/// One platoon of the batch.
struct Slot {
    env: CaccEnv,
    /// Seed of this platoon's next episode (seeds advance by K, so the K
    /// platoons never repeat each other's episodes).
    next_seed: u64,
    /// Its episode ended at the last step: the next step resets it.
    needs_reset: bool,
}

impl Slot {
    fn reset(&mut self, factor: Option<f64>, stride: u64) {
        match factor {
            Some(f) => self.env.reset_with_factor(f),
            // CaccEnv::reset only fails for simulators; the platoon's cannot.
            None => {
                let f = self.env.draw_init_factor(self.next_seed);
                self.env.reset_with_factor(f);
            }
        }
        self.next_seed = self.next_seed.wrapping_add(stride);
        self.needs_reset = false;
    }

    fn observe(&self, obs: &mut [f64]) {
        for (i, o) in obs.chunks_exact_mut(OBS_DIM).enumerate() {
            self.env.observe(i, o);
        }
    }
}

/// The step's outputs of one platoon, borrowed from the batch buffers.
struct Out<'a> {
    obs: &'a mut [f64],
    rewards: &'a mut [f64],
    term: &'a mut bool,
    trunc: &'a mut bool,
}

/// The batch of K platoons.
#[pyclass(module = "macacc._core")]
pub struct CaccVecCore {
    slots: Vec<Slot>,
    n: usize,
    fixed_factor: Option<f64>,
    threads: usize,
    actions: Vec<usize>,
    obs: Vec<f64>,
    rewards: Vec<f64>,
    terms: Vec<bool>,
    truncs: Vec<bool>,
}

impl CaccVecCore {
    fn k(&self) -> usize {
        self.slots.len()
    }

    /// Run `f` on every slot with its outputs, on up to `self.threads`
    /// threads when the batch is big enough.
    fn for_each(&mut self, f: impl Fn(&mut Slot, &[usize], Out<'_>) + Sync) {
        let n = self.n;
        let agents = self.k() * n;
        let threads = self
            .threads
            .min(agents / MIN_AGENTS_PER_THREAD)
            .clamp(1, self.k().max(1));
        let per = self.k().div_ceil(threads);
        let run = |slots: &mut [Slot],
                   actions: &[usize],
                   obs: &mut [f64],
                   rewards: &mut [f64],
                   terms: &mut [bool],
                   truncs: &mut [bool]| {
            let parts = slots
                .iter_mut()
                .zip(actions.chunks_exact(n))
                .zip(obs.chunks_exact_mut(n * OBS_DIM))
                .zip(rewards.chunks_exact_mut(n))
                .zip(terms.iter_mut().zip(truncs.iter_mut()));
            for ((((slot, a), obs), rewards), (term, trunc)) in parts {
                f(
                    slot,
                    a,
                    Out {
                        obs,
                        rewards,
                        term,
                        trunc,
                    },
                );
            }
        };
        if threads == 1 {
            run(
                &mut self.slots,
                &self.actions,
                &mut self.obs,
                &mut self.rewards,
                &mut self.terms,
                &mut self.truncs,
            );
            return;
        }
        std::thread::scope(|s| {
            let chunks = self
                .slots
                .chunks_mut(per)
                .zip(self.actions.chunks(per * n))
                .zip(self.obs.chunks_mut(per * n * OBS_DIM))
                .zip(self.rewards.chunks_mut(per * n))
                .zip(self.terms.chunks_mut(per).zip(self.truncs.chunks_mut(per)));
            for ((((slots, a), obs), rewards), (terms, truncs)) in chunks {
                let run = &run;
                s.spawn(move || run(slots, a, obs, rewards, terms, truncs));
            }
        });
    }

    /// The buffers as `(obs, rewards, terminations, truncations,
    /// init_factors, collided)` flat numpy arrays.
    fn outputs<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        let factors: Vec<f64> = self.slots.iter().map(|s| s.env.init_factor()).collect();
        let collided: Vec<bool> = self.slots.iter().map(|s| s.env.collided()).collect();
        (
            PyArray1::from_slice(py, &self.obs),
            PyArray1::from_slice(py, &self.rewards),
            PyArray1::from_slice(py, &self.terms),
            PyArray1::from_slice(py, &self.truncs),
            PyArray1::from_vec(py, factors),
            PyArray1::from_vec(py, collided),
        )
            .into_pyobject(py)
    }
}

#[pymethods]
impl CaccVecCore {
    /// `num_envs` platoons of the configuration `config_json` (as
    /// `CaccCore`'s), each agent observing its own 5 values.
    #[new]
    #[pyo3(signature = (config_json, num_envs, train_reward=false, init_factor=None, threads=None))]
    fn new(
        config_json: &str,
        num_envs: usize,
        train_reward: bool,
        init_factor: Option<f64>,
        threads: Option<usize>,
    ) -> PyResult<Self> {
        guard(|| {
            if !(1..=MAX_ENVS).contains(&num_envs) {
                return Err(value_err(format!(
                    "num_envs {num_envs} is out of range: allowed 1..={MAX_ENVS}"
                )));
            }
            let cfg: CaccConfig = serde_json::from_str(config_json)
                .map_err(|e| value_err(format!("invalid environment configuration: {e}")))?;
            cfg.validate().map_err(value_err)?;
            let fixed_factor = init_factor.map(crate::env::check_factor).transpose()?;
            let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
            let threads = match threads {
                None => cores,
                Some(t) if (1..=1024).contains(&t) => t,
                Some(t) => {
                    return Err(value_err(format!(
                        "threads {t} is out of range: allowed 1..=1024 (None: one per core, {cores} here)"
                    )));
                }
            };
            let n = cfg.vehicles;
            let slots = (0..num_envs)
                .map(|k| {
                    let mut env = CaccEnv::new(&cfg);
                    env.set_train_mode(train_reward);
                    Slot {
                        env,
                        next_seed: k as u64,
                        needs_reset: true,
                    }
                })
                .collect();
            Ok(CaccVecCore {
                slots,
                n,
                fixed_factor,
                threads,
                actions: vec![0; num_envs * n],
                obs: vec![0.0; num_envs * n * OBS_DIM],
                rewards: vec![0.0; num_envs * n],
                terms: vec![false; num_envs],
                truncs: vec![false; num_envs],
            })
        })
    }

    /// Agents per platoon.
    #[getter]
    fn n_agents(&self) -> usize {
        self.n
    }

    /// The resolved environment configuration as JSON.
    fn config_json(&self) -> PyResult<String> {
        let cfg = self.slots[0].env.config();
        serde_json::to_string(cfg).map_err(runtime_err)
    }

    /// Each platoon's steps in its current episode.
    #[getter]
    fn t(&self) -> Vec<usize> {
        self.slots.iter().map(|s| s.env.t()).collect()
    }

    /// Reset every platoon: platoon k from seed `seeds[k]` (its later
    /// episodes from seeds[k] + K, + 2K, ...), or with no seeds from its
    /// next seed; `init_factor` (or the one fixed at construction) instead
    /// of the seeded draw. Returns the flat outputs.
    #[pyo3(signature = (seeds=None, init_factor=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seeds: Option<Vec<u64>>,
        init_factor: Option<f64>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        guard(|| {
            let k = self.k();
            if let Some(s) = &seeds {
                if s.len() != k {
                    return Err(value_err(format!(
                        "seed: {} seeds given: allowed one int (platoon k gets seed + k) or a list of num_envs = {k}",
                        s.len()
                    )));
                }
                for (slot, &s) in self.slots.iter_mut().zip(s) {
                    slot.next_seed = s;
                }
            }
            let factor = init_factor
                .map(crate::env::check_factor)
                .transpose()?
                .or(self.fixed_factor);
            let stride = k as u64;
            py.detach(|| {
                self.for_each(|slot, _, out| {
                    slot.reset(factor, stride);
                    slot.observe(out.obs);
                    out.rewards.fill(0.0);
                    *out.term = false;
                    *out.trunc = false;
                })
            });
            self.outputs(py)
        })
    }

    /// One step of every platoon with `actions` (K * N ints, platoon-major);
    /// a platoon whose episode ended at the previous step is reset instead.
    /// Returns the flat outputs.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArray1<'py, i64>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        guard(|| {
            let a = actions.as_slice().map_err(value_err)?;
            if a.len() != self.actions.len() {
                return Err(value_err(format!(
                    "actions: {} values given: expected num_envs x vehicles = {} x {}",
                    a.len(),
                    self.k(),
                    self.n
                )));
            }
            for (j, (&x, out)) in a.iter().zip(self.actions.iter_mut()).enumerate() {
                *out = usize::try_from(x)
                    .ok()
                    .filter(|&x| x < N_ACTIONS)
                    .ok_or_else(|| {
                        value_err(format!(
                            "actions[{}, {}] = {x} is out of range: allowed 0..={}",
                            j / self.n,
                            j % self.n,
                            N_ACTIONS - 1
                        ))
                    })?;
            }
            let (factor, stride) = (self.fixed_factor, self.k() as u64);
            py.detach(|| {
                self.for_each(|slot, a, out| {
                    if slot.needs_reset {
                        slot.reset(factor, stride);
                        out.rewards.fill(0.0);
                        *out.term = false;
                        *out.trunc = false;
                    } else {
                        // The actions are checked and the episode is live
                        // (an ended one is reset above), so the step cannot
                        // fail; a failure would show as a frozen platoon.
                        let _ = slot.env.step(a, out.rewards);
                        let collided = slot.env.collided();
                        let truncated = !collided && slot.env.t() >= slot.env.episode_steps();
                        *out.term = collided;
                        *out.trunc = truncated;
                        slot.needs_reset = collided || truncated;
                    }
                    slot.observe(out.obs);
                })
            });
            self.outputs(py)
        })
    }
}

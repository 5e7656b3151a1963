//! The greedy test episodes of the training curve (docs/model.md section 7), run
//! beside training rather than in lock-step with it.
//!
//! Why: a test episode is greedy, so it usually lasts the whole horizon,
//! while early training episodes end at their first collision; measured on
//! IA2C, tests took 2.3 environment steps per training step, about as much
//! CPU as training itself. Pairing each training episode with the previous
//! episode's test (one `rayon::join` per episode) left a core idle whenever
//! the two differed in length. Here every trained episode queues a snapshot
//! of the policies, and whichever thread is free tests it.
//!
//! A test depends only on its snapshot and its seed, so which thread or
//! which of the testers runs it cannot change a bit of the result.

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};

use anyhow::{Result, bail};

use super::EpisodeRow;
use super::rollout::TrainedEpisode;
use crate::algo::team::{Policy, greedy_episode};
use crate::env::MultiAgentEnv;

/// A test environment and a greedy policy to load snapshots into.
pub(super) struct Tester {
    env: Box<dyn MultiAgentEnv + Send>,
    policy: Box<dyn Policy>,
}

impl Tester {
    /// A tester on its own copy of the environment.
    pub(super) fn new(env: Box<dyn MultiAgentEnv + Send>, policy: Box<dyn Policy>) -> Self {
        Tester { env, policy }
    }

    /// The greedy test of `job`: its trained episode's seed, its snapshot.
    fn test(&mut self, job: &Job) -> Result<EpisodeRow, crate::env::EnvError> {
        let params: Vec<&[f32]> = job.params.iter().map(Vec::as_slice).collect();
        self.policy.set_params(&params);
        let ep = &job.ep;
        let test = greedy_episode(&mut self.env, &mut *self.policy, ep.seed, |_| {})?;
        Ok(EpisodeRow {
            step: job.step,
            episode: job.episode,
            seed: ep.seed,
            reward: test.reward,
            test_collided: test.collided,
            train_reward: ep.mean_reward,
            train_collided: ep.collided,
        })
    }
}

/// One queued test: the trained episode, the counts after it, and the
/// policies it ended with.
struct Job {
    ep: TrainedEpisode,
    step: u64,
    episode: u64,
    params: Vec<Vec<f32>>,
}

struct State {
    queue: VecDeque<Job>,
    /// Testers not running a job.
    idle: Vec<Tester>,
    /// Testers in all.
    testers: usize,
    /// Spawned tasks that have not exited.
    tasks: usize,
    /// Finished rows, in completion order.
    done: Vec<EpisodeRow>,
    /// Snapshot buffers of finished jobs, for reuse.
    spare: Vec<Vec<Vec<f32>>>,
    /// A test that panicked (reported by the next call).
    failed: Option<String>,
}

struct Shared {
    state: Mutex<State>,
    changed: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A panicking test is caught before it can poison the lock; the
        // state stays consistent either way.
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

/// Tests queued by training and run by the free threads.
pub(super) struct TestPool {
    shared: Arc<Shared>,
    /// Queued tests beyond which training waits for (or runs) tests.
    max_backlog: usize,
}

impl TestPool {
    /// A pool of testers (one per thread is enough).
    pub(super) fn new(idle: Vec<Tester>) -> Self {
        let testers = idle.len();
        TestPool {
            shared: Arc::new(Shared {
                state: Mutex::new(State {
                    queue: VecDeque::new(),
                    idle,
                    testers,
                    tasks: 0,
                    done: Vec::new(),
                    spare: Vec::new(),
                    failed: None,
                }),
                changed: Condvar::new(),
            }),
            max_backlog: 2 * testers,
        }
    }

    /// Queue the test of `ep` (with the counts after it) on a snapshot of
    /// `params`, and return the rows finished so far (any order). Waits
    /// for tests, or runs one here, while the backlog is full.
    pub(super) fn submit(
        &self,
        ep: TrainedEpisode,
        step: u64,
        episode: u64,
        params: &[&[f32]],
    ) -> Result<Vec<EpisodeRow>> {
        let mut st = self.shared.lock();
        let mut snap = st.spare.pop().unwrap_or_default();
        snap.resize_with(params.len(), Vec::new);
        for (s, p) in snap.iter_mut().zip(params) {
            s.clear();
            s.extend_from_slice(p);
        }
        st.queue.push_back(Job {
            ep,
            step,
            episode,
            params: snap,
        });
        self.kick(&mut st);
        while st.queue.len() > self.max_backlog {
            st = self.help_or_wait(st);
        }
        Self::take(&mut st)
    }

    /// Run every queued test and return the rows not returned before.
    pub(super) fn finish(&self) -> Result<Vec<EpisodeRow>> {
        let mut st = self.shared.lock();
        while !st.queue.is_empty() || st.idle.len() < st.testers {
            st = self.help_or_wait(st);
        }
        Self::take(&mut st)
    }

    /// Start tasks (up to one per tester) for the queued tests.
    fn kick(&self, st: &mut State) {
        while st.tasks < st.testers && st.tasks < st.queue.len() {
            st.tasks += 1;
            let shared = Arc::clone(&self.shared);
            rayon::spawn(move || work(&shared));
        }
    }

    /// Run one queued test on this thread if a tester is free, else wait
    /// for a change. Waiting is safe: a tester is taken only by a thread
    /// that then runs its job to the end, without waiting on anything.
    fn help_or_wait<'a>(&'a self, st: MutexGuard<'a, State>) -> MutexGuard<'a, State> {
        if !st.queue.is_empty() && !st.idle.is_empty() {
            run_one(&self.shared, st);
            let mut st = self.shared.lock();
            self.kick(&mut st);
            st
        } else {
            self.shared
                .changed
                .wait(st)
                .unwrap_or_else(PoisonError::into_inner)
        }
    }

    fn take(st: &mut State) -> Result<Vec<EpisodeRow>> {
        if let Some(msg) = st.failed.take() {
            bail!("a greedy test episode failed: {msg}");
        }
        Ok(std::mem::take(&mut st.done))
    }
}

/// A spawned task: run queued tests while there are any and a tester is free.
fn work(shared: &Shared) {
    loop {
        let st = shared.lock();
        if st.queue.is_empty() || st.idle.is_empty() {
            let mut st = st;
            st.tasks -= 1;
            drop(st);
            shared.changed.notify_all();
            return;
        }
        run_one(shared, st);
    }
}

/// Take a job and a tester (both present), run the test unlocked, record it.
fn run_one(shared: &Shared, mut st: MutexGuard<'_, State>) {
    let (Some(job), Some(mut tester)) = (st.queue.pop_front(), st.idle.pop()) else {
        return;
    };
    drop(st);
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| tester.test(&job)));
    let mut st = shared.lock();
    match result {
        Ok(Ok(row)) => st.done.push(row),
        Ok(Err(e)) => st.failed = Some(format!("episode {}: {e}", job.episode)),
        Err(p) => {
            let msg = p
                .downcast_ref::<&str>()
                .map(|s| (*s).to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "panic".into());
            st.failed = Some(format!("episode {}: {msg}", job.episode));
        }
    }
    st.spare.push(job.params);
    st.idle.push(tester);
    drop(st);
    shared.changed.notify_all();
}

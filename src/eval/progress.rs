//! Progress of a long evaluation, shared by the platoon and the traffic
//! grid: the seeds are evaluated in chunks (episodes are independent, so
//! the episodes come out as from one call), and when the whole would take
//! more than [`QUIET_FOR`] an estimate is said after the first episode and
//! how far it is about every [`QUIET_FOR`] after that.

use std::time::{Duration, Instant};

/// Work shorter than this prints nothing; longer work reports this often.
pub const QUIET_FOR: Duration = Duration::from_secs(10);

/// Seconds since some fixed moment; a trait so tests can drive the
/// progress with a clock of their own.
pub trait Clock {
    fn seconds(&mut self) -> f64;
}

/// The wall clock, from its creation.
pub struct Wall(Instant);

impl Wall {
    pub fn start() -> Self {
        Wall(Instant::now())
    }
}

impl Clock for Wall {
    fn seconds(&mut self) -> f64 {
        self.0.elapsed().as_secs_f64()
    }
}

/// Evaluate `seeds` through `eval` in chunks, timed by `clock`, saying
/// the estimate and the progress through `say`; returns every episode, in
/// seed order.
pub fn chunked<T, E>(
    seeds: &[u64],
    clock: &mut impl Clock,
    mut say: impl FnMut(String),
    mut eval: impl FnMut(&[u64]) -> Result<Vec<T>, E>,
) -> Result<Vec<T>, E> {
    let n = seeds.len();
    let quiet = QUIET_FOR.as_secs_f64();
    let t0 = clock.seconds();
    let mut episodes = Vec::with_capacity(n);
    let mut last = t0;
    let mut announced = false;
    let mut done = 0;
    while done < n {
        // One episode alone first (it gives the estimate), then chunks of
        // about a second, so a fast evaluation is not slowed by the clock.
        let chunk = if done == 0 {
            1
        } else {
            let per = (clock.seconds() - t0) / done as f64;
            ((1.0 / per.max(1e-6)) as usize).clamp(1, 10_000)
        };
        let end = (done + chunk).min(n);
        episodes.extend(eval(&seeds[done..end])?);
        done = end;
        let now = clock.seconds();
        let per = (now - t0) / done as f64;
        if done == n {
            break;
        }
        if !announced && per * n as f64 > quiet {
            say(format!(
                "evaluating {n} episodes: about {} each, {} in all",
                each(per),
                words(per * n as f64)
            ));
            announced = true;
            last = now;
        } else if announced && now - last >= quiet {
            say(format!(
                "evaluated {done} of {n} episodes; about {} left",
                words(per * (n - done) as f64)
            ));
            last = now;
        }
    }
    Ok(episodes)
}

/// [`chunked`] on the wall clock, saying it on stderr.
pub fn on_stderr<T, E>(
    seeds: &[u64],
    eval: impl FnMut(&[u64]) -> Result<Vec<T>, E>,
) -> Result<Vec<T>, E> {
    chunked(seeds, &mut Wall::start(), |s| eprintln!("{s}"), eval)
}

/// An episode's duration, from microseconds (a small platoon) to
/// seconds (the traffic grid).
fn each(s: f64) -> String {
    if s >= 1.0 {
        format!("{s:.1} s")
    } else if s >= 1e-3 {
        format!("{:.0} ms", s * 1e3)
    } else {
        format!("{:.0} µs", s * 1e6)
    }
}

/// A duration in the unit a reader takes in at a glance.
fn words(s: f64) -> String {
    if s < 120.0 {
        format!("{s:.0} s")
    } else if s < 7200.0 {
        format!("{:.0} min", s / 60.0)
    } else {
        format!("{:.1} h", s / 3600.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;
    use std::rc::Rc;

    /// A clock the fake evaluator advances.
    struct Fake(Rc<Cell<f64>>);

    impl Clock for Fake {
        fn seconds(&mut self) -> f64 {
            self.0.get()
        }
    }

    /// Run `n` episodes costing `cost(seed)` seconds each on a fake clock;
    /// the lines said and the chunk sizes asked for.
    fn drive(n: u64, cost: impl Fn(u64) -> f64) -> (Vec<String>, Vec<usize>, Vec<u64>) {
        let t = Rc::new(Cell::new(100.0));
        let mut clock = Fake(t.clone());
        let mut said = Vec::new();
        let mut chunks = Vec::new();
        let seeds: Vec<u64> = (1..=n).collect();
        let out = chunked(
            &seeds,
            &mut clock,
            |s| said.push(s),
            |c: &[u64]| -> Result<Vec<u64>, ()> {
                chunks.push(c.len());
                for &s in c {
                    t.set(t.get() + cost(s));
                }
                Ok(c.to_vec())
            },
        )
        .unwrap();
        (said, chunks, out)
    }

    #[test]
    fn long_work_says_an_estimate_then_progress_every_ten_seconds() {
        // 10 episodes of 3 s (a traffic grid's): 30 s in all. The estimate
        // after episode 1 (t = 3); progress once 10 s have passed since
        // the last line: at t = 15 (5 done, 5 x 3 s left) and t = 27 (9
        // done); nothing once all are done.
        let (said, chunks, out) = drive(10, |_| 3.0);
        assert_eq!(
            said,
            [
                "evaluating 10 episodes: about 3.0 s each, 30 s in all",
                "evaluated 5 of 10 episodes; about 15 s left",
                "evaluated 9 of 10 episodes; about 3 s left",
            ]
        );
        // Episodes longer than a second are evaluated one at a time.
        assert_eq!(chunks, vec![1; 10]);
        assert_eq!(out, (1..=10).collect::<Vec<u64>>());
    }

    #[test]
    fn short_work_says_nothing_and_fast_episodes_go_in_chunks() {
        // 3 x 3 s = 9 s: under the 10 s that would be worth a word.
        let (said, _, out) = drive(3, |_| 3.0);
        assert!(said.is_empty(), "{said:?}");
        assert_eq!(out, vec![1, 2, 3]);
        // 1000 episodes of 0.25 s: 250 s, told in minutes; after the first
        // episode, chunks of 1 s / 0.25 s = 4 episodes; 10 s after the
        // estimate 41 are done and 959 x 0.25 s = 240 s are left.
        let (said, chunks, out) = drive(1000, |_| 0.25);
        assert_eq!(
            said[0],
            "evaluating 1000 episodes: about 250 ms each, 4 min in all"
        );
        assert_eq!(chunks[..3], [1, 4, 4]);
        assert_eq!(chunks.iter().sum::<usize>(), 1000);
        assert_eq!(out, (1..=1000).collect::<Vec<u64>>());
        // A progress line about every 10 s of the 250: 24 of them.
        assert_eq!(said.len(), 1 + 24, "{said:?}");
        assert_eq!(said[1], "evaluated 41 of 1000 episodes; about 4 min left");
    }

    #[test]
    fn an_error_stops_the_work_and_is_returned() {
        // A clock that never moves: after the first episode, one chunk of
        // all the rest, which fails; nothing is asked for after it.
        let mut clock = Fake(Rc::new(Cell::new(0.0)));
        let seeds = [1, 2, 3, 4];
        let mut calls = Vec::new();
        let r: Result<Vec<u64>, String> = chunked(
            &seeds,
            &mut clock,
            |_| {},
            |c| {
                calls.push(c.to_vec());
                if c.contains(&2) {
                    Err("episode 2 failed".into())
                } else {
                    Ok(c.to_vec())
                }
            },
        );
        assert_eq!(r, Err("episode 2 failed".into()));
        assert_eq!(calls, [vec![1], vec![2, 3, 4]]);
    }

    #[test]
    fn durations_in_words() {
        assert_eq!(words(59.4), "59 s");
        assert_eq!(words(150.0), "2 min");
        assert_eq!(words(9000.0), "2.5 h");
        assert_eq!(each(12.34), "12.3 s");
        assert_eq!(each(0.0042), "4 ms");
        assert_eq!(each(0.000_35), "350 µs");
    }
}

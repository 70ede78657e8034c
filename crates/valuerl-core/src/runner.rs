//! Rolling out agents, and a deterministic parallel runner.

use crate::env::{Agent, Env};
use crate::episode::{boundaries_from_stages, segments_from_flags, Episode, EpisodeMeta, Frame};
use crate::rng::EpisodeSeeds;

/// Run `f(0) .. f(n-1)` on `threads` worker threads (0 = all cores) and return the results in
/// index order. Results are identical for any thread count as long as `f(i)` depends only on
/// `i`, which is how every caller in valuerl derives its seeds. `on_done` is called once per
/// finished item, from the worker thread that finished it (for progress bars).
pub fn run_indexed<T, F, P>(n: usize, threads: usize, f: F, on_done: P) -> Vec<T>
where
    T: Send,
    F: Fn(usize) -> T + Sync,
    P: Fn(&T) + Sync,
{
    use rayon::prelude::*;
    let work = || -> Vec<T> {
        (0..n)
            .into_par_iter()
            .map(|i| {
                let out = f(i);
                on_done(&out);
                out
            })
            .collect()
    };
    match rayon::ThreadPoolBuilder::new().num_threads(threads).build() {
        Ok(pool) => pool.install(work),
        // Building a pool only fails when the OS refuses threads: run on the caller's thread.
        Err(_) => (0..n)
            .map(|i| {
                let out = f(i);
                on_done(&out);
                out
            })
            .collect(),
    }
}

/// A job for [`run_on_pools`].
pub type PoolJob<'a, T> = Box<dyn FnOnce() -> T + Send + 'a>;

/// Run `jobs` at most `workers` at a time, each installed on a rayon pool of `threads`
/// threads of its own (so the tensor ops inside a job split over that pool, not the
/// caller's), and return their results in the given order. Jobs start in order, each worker
/// taking the next one when it is free. Where the OS refuses a pool's threads, that worker
/// runs its jobs on its own thread. `Err` carries the payload of a job's panic (the other
/// workers finish first).
pub fn run_on_pools<T: Send>(
    jobs: Vec<PoolJob<'_, T>>,
    workers: usize,
    threads: usize,
) -> std::thread::Result<Vec<T>> {
    let n = jobs.len();
    // A stack, so reversed: `pop` hands the jobs out in their given order.
    let queue = std::sync::Mutex::new(jobs.into_iter().enumerate().rev().collect::<Vec<_>>());
    let mut out: Vec<Option<T>> = (0..n).map(|_| None).collect();
    let mut panicked = None;
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..workers.clamp(1, n.max(1)))
            .map(|_| {
                let queue = &queue;
                scope.spawn(move || {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads.max(1))
                        .build()
                        .ok();
                    let mut done = Vec::new();
                    loop {
                        let next = queue.lock().unwrap_or_else(|e| e.into_inner()).pop();
                        let Some((i, job)) = next else { break };
                        let r = match &pool {
                            Some(p) => p.install(job),
                            None => job(),
                        };
                        done.push((i, r));
                    }
                    done
                })
            })
            .collect();
        for h in handles {
            match h.join() {
                Ok(done) => {
                    for (i, r) in done {
                        out[i] = Some(r);
                    }
                }
                Err(panic) => panicked = Some(panic),
            }
        }
    });
    match panicked {
        Some(p) => Err(p),
        None => Ok(out.into_iter().flatten().collect()),
    }
}

/// What to record about an episode besides its frames.
#[derive(Debug, Clone)]
pub struct RolloutMeta {
    /// Index of the episode in its dataset.
    pub episode_index: usize,
    /// Who acts (`expert`, `average`, `novice`, `policy`).
    pub operator: Option<String>,
    /// The episode's seeds: `layout` resets the env, `operator` resets the agent.
    pub seeds: EpisodeSeeds,
}

/// Roll out `agent` in `env` for one episode and record it with its ground truth.
///
/// The episode ends when the env terminates (success) or truncates (time limit), or when the
/// agent gives up (returns `None`); the last recorded frame is marked `done`. Action chunks
/// are executed open-loop, one action per step, before the agent is asked again.
pub fn rollout<E: Env, A: Agent<E> + ?Sized>(
    env: &mut E,
    agent: &mut A,
    meta: RolloutMeta,
) -> Episode {
    let (mut obs, mut info) = env.reset(meta.seeds.layout);
    agent.reset(meta.seeds.operator);
    let spec = env.spec().clone();
    let mut frames: Vec<Frame> = Vec::new();
    let mut kinds: Vec<Option<String>> = Vec::new();
    let mut queue: std::collections::VecDeque<Vec<f32>> = Default::default();
    let mut intervening = false;
    let mut success = false;
    let mut prev_in_error = false;
    let mut pending_events: Vec<String> = Vec::new();
    while frames.len() < spec.max_steps {
        if queue.is_empty() {
            match agent.act(env, &obs, &info) {
                Some(chunk) if !chunk.actions.is_empty() => {
                    intervening = agent.intervening();
                    queue.extend(chunk.actions);
                }
                _ => break,
            }
        }
        let Some(action) = queue.pop_front() else {
            break;
        };
        let res = env.step(&action);
        let kind = if info.in_error && !prev_in_error {
            Some(
                pending_events
                    .first()
                    .cloned()
                    .unwrap_or_else(|| "error".to_string()),
            )
        } else {
            None
        };
        prev_in_error = info.in_error;
        kinds.push(kind);
        let done = res.terminated || res.truncated;
        frames.push(Frame {
            state: std::mem::take(&mut obs.state),
            environment_state: std::mem::take(&mut obs.environment_state),
            action,
            images: std::mem::take(&mut obs.images),
            reward: res.reward,
            done,
            stage: info.stage,
            is_error: info.in_error,
            intervention: intervening,
        });
        pending_events = res
            .info
            .error_events
            .iter()
            .map(|e| e.kind.clone())
            .collect();
        obs = res.obs;
        info = res.info;
        if res.terminated {
            success = info.success;
            break;
        }
        if res.truncated {
            break;
        }
    }
    if let Some(last) = frames.last_mut() {
        last.done = true;
    }
    let stages: Vec<usize> = frames.iter().map(|f| f.stage).collect();
    let flags: Vec<bool> = frames.iter().map(|f| f.is_error).collect();
    let length = frames.len();
    let episode_meta = EpisodeMeta {
        episode_index: meta.episode_index,
        task: spec.task.clone(),
        instruction: spec.instruction.clone(),
        operator: meta.operator,
        success,
        success_frame: if success && length > 0 {
            Some(length - 1)
        } else {
            None
        },
        subgoal_boundaries: boundaries_from_stages(&stages),
        stage_names: env.episode_stage_names(),
        error_segments: segments_from_flags(&flags, &kinds),
        seeds: Some(meta.seeds),
        length,
        intervention_frames: frames.iter().filter(|f| f.intervention).count(),
    };
    Episode {
        meta: episode_meta,
        frames,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn run_on_pools_keeps_the_order_and_gives_each_job_its_pool() {
        for (workers, threads) in [(1, 1), (2, 1), (3, 2), (9, 1)] {
            let jobs: Vec<PoolJob<'_, (usize, usize)>> = (0..7usize)
                .map(|i| Box::new(move || (i * i, rayon::current_num_threads())) as PoolJob<'_, _>)
                .collect();
            let got = run_on_pools(jobs, workers, threads).unwrap();
            let want: Vec<(usize, usize)> = (0..7).map(|i| (i * i, threads)).collect();
            assert_eq!(got, want, "{workers} workers x {threads} threads");
        }
        assert!(run_on_pools(Vec::<PoolJob<'_, u8>>::new(), 2, 1)
            .unwrap()
            .is_empty());
        let boom: Vec<PoolJob<'_, u8>> = vec![Box::new(|| 1), Box::new(|| panic!("boom"))];
        assert!(run_on_pools(boom, 2, 1).is_err());
    }

    #[test]
    fn run_indexed_is_ordered_for_any_thread_count() {
        let count = AtomicUsize::new(0);
        let f = |i: usize| (i as u64).wrapping_mul(2_654_435_761) % 1000;
        let a = run_indexed(100, 1, f, |_| {
            count.fetch_add(1, Ordering::Relaxed);
        });
        let b = run_indexed(100, 3, f, |_| {});
        assert_eq!(a, b);
        assert_eq!(a[7], f(7));
        assert_eq!(count.load(Ordering::Relaxed), 100);
    }
}

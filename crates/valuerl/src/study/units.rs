//! Running units of work: each lives in its own directory with a `done.json` holding the
//! fingerprint of its resolved inputs (config section + upstream fingerprints) and its wall
//! time. A unit whose fingerprint matches is skipped; an interrupted one with the same inputs
//! resumes from what it left (training checkpoints); one whose inputs changed, or whose stage
//! `--from` forces, starts from an empty directory. Each unit prints a line when it starts and
//! one when it ends, with the run's elapsed time and an estimate of what is left.

use super::plan::Stage;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;
use valuerl_core::Shard;

/// The fingerprint of a unit's inputs.
pub fn fingerprint(v: &impl Serialize) -> String {
    let s = serde_json::to_string(v).unwrap_or_default();
    format!("{:016x}", valuerl_core::rng::fnv1a(&s))
}

/// A finished unit's record.
#[derive(Debug, Serialize, Deserialize)]
pub struct Done {
    /// The fingerprint of its inputs.
    pub fingerprint: String,
    /// Its share of its stage's wall time.
    pub seconds: f64,
}

/// The record of the finished unit in `dir`, if any.
pub fn done(dir: &Path) -> Option<Done> {
    let text = std::fs::read_to_string(dir.join("done.json")).ok()?;
    serde_json::from_str(&text).ok()
}

/// The work of a unit, to run on another thread.
pub type Job<'a> = Box<dyn FnOnce() -> Result<()> + Send + 'a>;

/// The work of one shard of a unit split by episode (see [`super::shards`]).
pub type ShardJob<'a> = Box<dyn FnOnce(Shard) -> Result<()> + Send + 'a>;

/// A unit of work: its stage, directory, input fingerprint and the work that makes it.
pub struct Unit<'a> {
    /// Its stage.
    pub stage: Stage,
    /// Its directory.
    pub dir: PathBuf,
    /// The fingerprint of its inputs.
    pub fingerprint: String,
    /// What makes it.
    pub job: Job<'a>,
    /// What makes one shard of it, for units split by episode (annotation, evaluation).
    pub shard: Option<ShardJob<'a>>,
}

impl<'a> Unit<'a> {
    /// A unit of `stage` in `dir` with these inputs.
    pub fn new(
        stage: Stage,
        dir: &Path,
        inputs: &impl Serialize,
        job: impl FnOnce() -> Result<()> + Send + 'a,
    ) -> Self {
        Unit {
            stage,
            dir: dir.to_path_buf(),
            fingerprint: fingerprint(inputs),
            job: Box::new(job),
            shard: None,
        }
    }

    /// The unit, also runnable one shard of its episodes at a time: `job` makes the shard it
    /// is given; the unit's own job then merges a complete set.
    pub fn with_shards(mut self, job: impl FnOnce(Shard) -> Result<()> + Send + 'a) -> Self {
        self.shard = Some(Box::new(job));
        self
    }
}

/// What the runner does with a unit that is not done.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Mode {
    /// Run it.
    Run,
    /// Refuse (`valuerl report`: every unit must be finished under the run's config).
    Check,
    /// Run only the unit in this directory and leave every other one as it is
    /// (`valuerl run --unit`).
    Only(PathBuf),
    /// Run only this shard of the unit in this directory (`valuerl run --unit --shard`).
    Shard(PathBuf, Shard),
}

/// Units counted per stage, for the progress lines.
#[derive(Debug, Default, Clone, Copy)]
struct Tally {
    total: usize,
    done: usize,
    /// Measured seconds of the done units (this run's or recorded).
    seconds: f64,
}

/// Runs the units of a study: which stages are forced, how many units at once, and the
/// progress of the run.
pub struct Runner {
    root: PathBuf,
    force_from: Stage,
    mode: Mode,
    jobs: usize,
    started: Instant,
    tally: Mutex<BTreeMap<Stage, Tally>>,
}

impl Runner {
    /// A runner over `root`; `units` lists every unit directory of the run with its stage
    /// (for the progress lines' counts and estimates).
    pub fn new(root: &Path, force_from: Stage, mode: Mode, jobs: usize, units: &[Stage]) -> Self {
        let mut tally: BTreeMap<Stage, Tally> = BTreeMap::new();
        for s in units {
            tally.entry(*s).or_default().total += 1;
        }
        Runner {
            root: root.to_path_buf(),
            force_from,
            mode,
            jobs: jobs.max(1),
            started: Instant::now(),
            tally: Mutex::new(tally),
        }
    }

    /// Make the units of one stage: skip the done ones, run the others (`--jobs` at a time
    /// for a parallel stage, one after another otherwise). Every unit runs even when another
    /// fails; the finished ones are marked done (a rerun resumes at the failed ones) and the
    /// first error is returned.
    pub fn run(&self, units: Vec<Unit<'_>>) -> Result<()> {
        if let Mode::Shard(dir, shard) = &self.mode {
            return match units.into_iter().find(|u| &u.dir == dir) {
                Some(u) => self.run_shard(u, *shard),
                None => Ok(()),
            };
        }
        let mut pending = Vec::new();
        for u in units {
            if let Mode::Only(dir) = &self.mode {
                if &u.dir != dir {
                    continue;
                }
            }
            if !self.is_done(&u)? {
                pending.push(u);
            }
        }
        let Some(stage) = pending.first().map(|u| u.stage) else {
            return Ok(());
        };
        if stage.parallel() {
            self.run_parallel(pending)
        } else {
            let mut first_err = None;
            for u in pending {
                let t0 = Instant::now();
                let (dir, fp) = (u.dir.clone(), u.fingerprint.clone());
                self.started_line(stage, &dir);
                match (u.job)() {
                    Ok(()) => {
                        let s = t0.elapsed().as_secs_f64();
                        self.finish(stage, &dir, &fp, s, s)?;
                    }
                    Err(e) => {
                        first_err.get_or_insert(e.context(format!("{}", dir.display())));
                    }
                }
            }
            first_err.map_or(Ok(()), Err)
        }
    }

    /// Whether `u` is done with these inputs (then its recorded time counts as measured);
    /// otherwise its directory is made ready to run (emptied when its inputs changed, kept to
    /// resume from when they did not).
    fn is_done(&self, u: &Unit<'_>) -> Result<bool> {
        let forced = u.stage >= self.force_from;
        if !forced {
            if let Some(d) = done(&u.dir).filter(|d| d.fingerprint == u.fingerprint) {
                self.count(u.stage, d.seconds);
                return Ok(true);
            }
        }
        if self.mode == Mode::Check {
            bail!(
                "{} is not finished with this run's config (never run, interrupted, or its \
                 inputs changed): `valuerl report` only rewrites the report; finish the run \
                 with `valuerl run --out {}` first",
                u.dir.display(),
                self.root.display()
            );
        }
        self.prepare(u.stage, &u.dir, &u.fingerprint)?;
        Ok(false)
    }

    /// Makes the directory `dir` of a unit of `stage` that is not done ready to run.
    fn prepare(&self, stage: Stage, dir: &Path, fingerprint: &str) -> Result<()> {
        let forced = stage >= self.force_from;
        let _ = std::fs::remove_file(dir.join("done.json"));
        // An interrupted unit with the same inputs resumes from what it left (training
        // checkpoints); one whose inputs changed, or that `--from` forces, starts from an
        // empty directory (resuming a finished training would redo nothing).
        let started = dir.join("started.json");
        let same = std::fs::read_to_string(&started).ok().as_deref() == Some(fingerprint);
        if (forced || !same) && dir.exists() {
            std::fs::remove_dir_all(dir).with_context(|| format!("{}", dir.display()))?;
        }
        std::fs::create_dir_all(dir).with_context(|| format!("{}", dir.display()))?;
        valuerl_fs::write(&started, fingerprint.as_bytes())?;
        Ok(())
    }

    /// One shard of unit `u` (nothing when the unit is done). The shards of a unit run at once
    /// in separate processes: each holds its own shard's lock, and the unit's lock only while
    /// it makes the directory ready (so one of them clears a stale directory, and none
    /// clears another's shard).
    fn run_shard(&self, u: Unit<'_>, shard: Shard) -> Result<()> {
        let Some(job) = u.shard else {
            bail!(
                "{} cannot be split into shards: only annotation and evaluation units can",
                self.name(&u.dir)
            );
        };
        if done(&u.dir).is_some_and(|d| d.fingerprint == u.fingerprint) {
            crate::common::note(format!(
                "[{}] {} is done; shard {shard} has nothing to do",
                u.stage.name(),
                self.name(&u.dir)
            ));
            return Ok(());
        }
        {
            let _unit = lock_waiting(&u.dir)?;
            self.prepare(u.stage, &u.dir, &u.fingerprint)?;
        }
        let t0 = Instant::now();
        let label = format!("{} shard {shard}", self.name(&u.dir));
        crate::common::note(format!("[{}] {label} started", u.stage.name()));
        job(shard).with_context(|| label.clone())?;
        crate::common::note(format!(
            "[{}] {label} done in {}; merge with `--unit {}` once every shard is done",
            u.stage.name(),
            duration(t0.elapsed().as_secs_f64()),
            self.name(&u.dir)
        ));
        Ok(())
    }

    /// Run pending units `jobs` at a time, each on its own rayon pool sharing the cores
    /// evenly (results do not depend on the thread count: the tensor kernels split work,
    /// never reductions, across threads). Each unit records its share of the stage's wall
    /// time, proportional to its own duration, so a rerun that skips them all reports the
    /// same stage time.
    fn run_parallel(&self, units: Vec<Unit<'_>>) -> Result<()> {
        let Some(stage) = units.first().map(|u| u.stage) else {
            return Ok(());
        };
        let workers = self.jobs.clamp(1, units.len());
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let threads = (cores / workers).max(1);
        let t0 = Instant::now();
        let ids: Vec<(PathBuf, String)> = units
            .iter()
            .map(|u| (u.dir.clone(), u.fingerprint.clone()))
            .collect();
        let timed: Vec<valuerl_core::PoolJob<'_, (f64, Result<()>)>> = units
            .into_iter()
            .map(|u| {
                let dir = u.dir;
                let job = u.job;
                Box::new(move || {
                    self.started_line(stage, &dir);
                    let t = Instant::now();
                    let r = job();
                    let secs = t.elapsed().as_secs_f64();
                    if r.is_ok() {
                        self.count(stage, secs);
                        self.ended_line(stage, &dir, secs);
                    }
                    (secs, r)
                }) as valuerl_core::PoolJob<'_, _>
            })
            .collect();
        let Ok(results) = valuerl_core::run_on_pools(timed, workers, threads) else {
            bail!("a {} worker thread panicked", stage.name());
        };
        let wall = t0.elapsed().as_secs_f64();
        let busy: f64 = results.iter().map(|(s, _)| s).sum::<f64>().max(1e-9);
        let mut first_err = None;
        for ((dir, fp), (secs, r)) in ids.iter().zip(results) {
            match r {
                Ok(()) => write_done(dir, fp, wall * secs / busy)?,
                Err(e) => {
                    first_err.get_or_insert(e.context(format!("{}", dir.display())));
                }
            }
        }
        first_err.map_or(Ok(()), Err)
    }

    /// Mark a serial unit done: `seconds` is its share of the stage's wall time, `measured`
    /// its own duration.
    fn finish(
        &self,
        stage: Stage,
        dir: &Path,
        fp: &str,
        seconds: f64,
        measured: f64,
    ) -> Result<()> {
        write_done(dir, fp, seconds)?;
        self.count(stage, measured);
        self.ended_line(stage, dir, measured);
        Ok(())
    }

    fn count(&self, stage: Stage, seconds: f64) {
        if let Ok(mut t) = self.tally.lock() {
            let e = t.entry(stage).or_default();
            e.done += 1;
            e.seconds += seconds;
        }
    }

    fn name<'p>(&self, dir: &'p Path) -> std::path::Display<'p> {
        dir.strip_prefix(&self.root).unwrap_or(dir).display()
    }

    fn started_line(&self, stage: Stage, dir: &Path) {
        crate::common::note(format!("[{}] {} started", stage.name(), self.name(dir)));
    }

    fn ended_line(&self, stage: Stage, dir: &Path, seconds: f64) {
        let progress = self.progress();
        crate::common::note(format!(
            "[{}] {} done in {}; {progress}",
            stage.name(),
            self.name(dir),
            duration(seconds)
        ));
    }

    /// `units 12/48, 14m05s elapsed, about 21m left` (the estimate from the measured mean
    /// unit time of each stage, run `jobs` at a time in parallel stages; stages with no
    /// measured unit yet are named instead).
    fn progress(&self) -> String {
        let Ok(t) = self.tally.lock() else {
            return String::new();
        };
        let total: usize = t.values().map(|x| x.total).sum();
        let done: usize = t.values().map(|x| x.done.min(x.total)).sum();
        let mut left = 0.0;
        let mut unknown = Vec::new();
        for (stage, x) in t.iter() {
            let remaining = x.total.saturating_sub(x.done);
            if remaining == 0 {
                continue;
            }
            if x.done == 0 {
                unknown.push(stage.name());
                continue;
            }
            let per = x.seconds / x.done as f64;
            let at_once = if stage.parallel() { self.jobs } else { 1 };
            left += per * remaining.div_ceil(at_once) as f64;
        }
        let mut s = format!(
            "units {done}/{total}, {} elapsed",
            duration(self.started.elapsed().as_secs_f64())
        );
        if left > 0.0 || unknown.is_empty() {
            s.push_str(&format!(", about {} left", duration(left)));
        }
        if !unknown.is_empty() {
            s.push_str(&format!(" (+ {}, not yet measured)", unknown.join(", ")));
        }
        s
    }
}

/// The lock of unit directory `dir`, waiting up to a minute for another process to release it
/// (the shards of one unit take it in turn, each for a moment).
fn lock_waiting(dir: &Path) -> Result<valuerl_fs::Lock> {
    let mut tries = 0;
    loop {
        match valuerl_nn::run_dir::lock(dir) {
            Ok(lock) => return Ok(lock),
            Err(valuerl_nn::NnError::Fs(valuerl_fs::FsError::Locked { .. })) if tries < 600 => {
                tries += 1;
                std::thread::sleep(std::time::Duration::from_millis(100));
            }
            Err(e) => return Err(e.into()),
        }
    }
}

fn write_done(dir: &Path, fp: &str, seconds: f64) -> Result<()> {
    valuerl_fs::write(
        &dir.join("done.json"),
        &serde_json::to_vec(&Done {
            fingerprint: fp.to_string(),
            seconds,
        })?,
    )?;
    Ok(())
}

/// `1h02m`, `3m05s`, `12s`.
pub fn duration(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match (s / 3600, (s % 3600) / 60, s % 60) {
        (0, 0, sec) => format!("{sec}s"),
        (0, m, sec) => format!("{m}m{sec:02}s"),
        (h, m, _) => format!("{h}h{m:02}m"),
    }
}

/// The bytes of an output of a unit marked done, with an error naming the file and what to
/// do when it is missing (deleted by hand, or a disk problem).
pub fn read_output(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| {
        format!(
            "{}: an output of a finished unit is missing or unreadable; rerun with --from the \
             stage that writes it",
            path.display()
        )
    })
}

/// [`read_output`] as JSON.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    serde_json::from_slice(&read_output(path)?).with_context(|| format!("{}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_read_at_a_glance() {
        assert_eq!(duration(4.4), "4s");
        assert_eq!(duration(185.0), "3m05s");
        assert_eq!(duration(3725.0), "1h02m");
    }
}

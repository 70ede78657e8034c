//! The training loop every stage shares (value estimator, policy, residual adapter): one
//! gradient step after another on a warm-up/cosine schedule, gradient-norm clipping, a stop
//! before any non-finite loss or gradient reaches the weights, a JSON lines metrics log,
//! validations, atomic checkpoints with exact resume, and events a caller may stop on.
//!
//! A stage supplies only what is its own through [`Stage`]: the loss of a step (its batch,
//! noise and targets, drawn from the step's own seeded stream, so a resumed run draws
//! exactly what the uninterrupted one would have), what follows an update (target networks,
//! weight averages), its validation, and which weights its checkpoints and final run hold.
//!
//! A run directory `out` holds `metrics.jsonl` (one object per line: `step`, the stage's
//! fields, `lr`, `grad_norm`, `samples_per_s`; validation lines carry `step` and the
//! validation's fields), `checkpoint/` (the stage's weights, `optimizer.safetensors` and
//! `state.json` with `step` and the run's identity) and the final weights; the run's own
//! description (a config file of the stage's choosing) is written once a resume is checked.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::error::{NnError, Result};
use crate::optim::{clip_grad_norm, AdamW, LrSchedule};
use crate::run_dir;
use crate::{ParamStore, Tensor};

/// Fields of a metrics line, in the order they are written.
pub type Fields = Map<String, Value>;

/// The schedule of a training run.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopConfig {
    /// Gradient steps in all.
    pub steps: u64,
    /// Learning rate of each step.
    pub schedule: LrSchedule,
    /// Maximum global gradient norm.
    pub grad_clip: f32,
    /// Samples per batch (for the `samples_per_s` figure only).
    pub batch_size: usize,
    /// Log a line every this many steps (and after the last).
    pub log_every: u64,
    /// Validate every this many steps (and after the last); `None`: never.
    pub val_every: Option<u64>,
    /// Checkpoint every this many steps (and after the last).
    pub checkpoint_every: u64,
}

impl LoopConfig {
    /// Whether something scheduled `every` steps falls after `done` steps (the last step
    /// always counts).
    fn due(&self, every: u64, done: u64) -> bool {
        done.is_multiple_of(every.max(1)) || done == self.steps
    }
}

/// Whether to go on after an event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    /// Continue.
    Continue,
    /// Stop now (as if interrupted); a later resume continues from the last checkpoint.
    Stop,
}

/// The forward pass of one step.
#[derive(Debug)]
pub struct StepLoss<R> {
    /// The scalar to minimise.
    pub loss: Tensor,
    /// Its value.
    pub value: f64,
    /// What the metrics line records of the step (loss terms), before the loop's own fields.
    pub fields: Fields,
    /// What the stage reports of the step to the caller.
    pub report: R,
}

/// What the loop reports as it goes.
#[derive(Debug)]
pub enum Event<'a, R, V> {
    /// A step finished.
    Step {
        /// Steps done.
        step: u64,
        /// Training loss of the step.
        loss: f64,
        /// Learning rate used.
        lr: f64,
        /// The stage's report of the step.
        report: &'a R,
    },
    /// A validation finished.
    Val(&'a V),
}

/// What sees every [`Event`] of a run and decides whether it goes on.
pub type OnEvent<'a, R, V> = dyn for<'e> FnMut(Event<'e, R, V>) -> Control + 'a;

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome<R, V> {
    /// Steps done in total.
    pub steps: u64,
    /// Whether every configured step is done.
    pub finished: bool,
    /// The report of the last step: the last one this invocation took, or, when it took none
    /// (a resume of a finished run, or of a checkpoint it then stopped at), the one the
    /// checkpoint recorded, so that what a caller makes of a finished run does not depend
    /// on whether the process that finished it lived to use it.
    pub last: Option<R>,
    /// The last validation this invocation ran.
    pub val: Option<V>,
}

/// What a training stage supplies to the loop.
pub trait Stage {
    /// The stage's error (every loop error converts into it).
    type Error: From<NnError>;
    /// What a step reports to the caller (recorded in each checkpoint).
    type Report: Clone + Serialize + serde::de::DeserializeOwned;
    /// What a validation reports.
    type Val: Clone;

    /// The forward pass of the step taken after `done` steps.
    fn loss(&mut self, done: u64) -> std::result::Result<StepLoss<Self::Report>, Self::Error>;

    /// What follows the optimiser's update of step `done` (counting it): target networks,
    /// weight averages.
    fn after_update(&mut self, _done: u64) -> std::result::Result<(), Self::Error> {
        Ok(())
    }

    /// A validation after `done` steps and its metrics fields (`None`: nothing to validate).
    fn validate(
        &mut self,
        _done: u64,
    ) -> std::result::Result<Option<(Self::Val, Fields)>, Self::Error> {
        Ok(None)
    }

    /// Every store the stage trains or tracks: each weight is checked finite before every
    /// checkpoint and the final save.
    fn stores(&self) -> Vec<&ParamStore>;

    /// Writes the stage's weights into the checkpoint directory being staged.
    fn save_checkpoint(&self, dir: &Path) -> std::result::Result<(), Self::Error>;

    /// Reads them back from a complete checkpoint on resume.
    fn load_checkpoint(&mut self, dir: &Path) -> std::result::Result<(), Self::Error>;

    /// What the stage does after the bookkeeping of step `done` (snapshots).
    fn after_step(&mut self, _out: &Path, _done: u64) -> std::result::Result<(), Self::Error> {
        Ok(())
    }

    /// Writes the final weights into run directory `out`.
    fn save_final(&self, out: &Path) -> std::result::Result<(), Self::Error>;
}

/// `checkpoint/state.json`.
#[derive(Debug, Serialize, Deserialize)]
struct State {
    /// Steps done when the checkpoint was taken.
    step: u64,
    /// What the run was started with, which a resume must match; absent in checkpoints
    /// written before the field (their resume is not checked).
    #[serde(default)]
    run: Option<Value>,
    /// The report of the step the checkpoint was taken after (absent in older checkpoints).
    #[serde(default)]
    last: Option<Value>,
}

/// A run directory opened for training: locked (and tidied of what killed writers left) for
/// as long as it lives, with the complete checkpoint to resume from, if any.
#[derive(Debug)]
pub struct Trainer {
    out: PathBuf,
    checkpoint: Option<PathBuf>,
    _lock: valuerl_fs::Lock,
}

impl Trainer {
    /// Opens run directory `out` (created when absent). With `resume` and a complete
    /// checkpoint the run continues from it; otherwise `out` must not hold a run (see
    /// [`run_dir::start_fresh`]) and is emptied but for the entries named in `keep` (caches).
    pub fn open(out: &Path, resume: bool, keep: &[&str]) -> Result<Self> {
        std::fs::create_dir_all(out).map_err(|source| NnError::Io {
            path: out.to_path_buf(),
            source,
        })?;
        let lock = run_dir::lock_and_tidy(out)?;
        let checkpoint = if resume {
            run_dir::complete_checkpoint(out, "state.json")?
        } else {
            None
        };
        if checkpoint.is_none() {
            run_dir::start_fresh(out, "state.json", keep)?;
        }
        Ok(Self {
            out: out.to_path_buf(),
            checkpoint,
            _lock: lock,
        })
    }

    /// The run directory.
    pub fn out(&self) -> &Path {
        &self.out
    }

    /// Whether the run continues from a checkpoint.
    pub fn resumes(&self) -> bool {
        self.checkpoint.is_some()
    }

    /// Trains `stage` with `opt` on schedule `cfg`. A resume first checks `identity` (every
    /// setting and the data the run was started with) against the checkpoint's, naming the
    /// first difference, then restores the stage's weights and the optimiser and cuts the
    /// metrics log back to the checkpoint's step. `config` (file name, bytes) is then written
    /// into the run directory. `on_event` sees every step and validation and may stop the run
    /// (it then resumes from the last checkpoint).
    pub fn run<S: Stage>(
        &self,
        cfg: &LoopConfig,
        identity: &Value,
        config: (&str, &[u8]),
        stage: &mut S,
        opt: &mut AdamW,
        on_event: &mut OnEvent<'_, S::Report, S::Val>,
    ) -> std::result::Result<Outcome<S::Report, S::Val>, S::Error> {
        let (start, restored) = self.restore(identity, stage, opt)?;
        valuerl_fs::write(&self.out.join(config.0), config.1).map_err(NnError::from)?;
        let mut log = MetricsLog::open(&self.out.join("metrics.jsonl"))?;
        let vars = opt.vars();
        let t0 = Instant::now();
        let mut outcome = Outcome {
            steps: start,
            finished: false,
            last: restored,
            val: None,
        };
        let mut step = start;
        while step < cfg.steps {
            // The step: loss, finite checks, clipped gradients, the scheduled update.
            let s = stage.loss(step)?;
            run_dir::ensure_finite(step + 1, "training loss", s.value)?;
            let mut grads = s.loss.backward().map_err(NnError::from)?;
            let grad_norm = clip_grad_norm(&mut grads, &vars, cfg.grad_clip)?;
            run_dir::ensure_finite(step + 1, "gradient norm", f64::from(grad_norm))?;
            let lr = cfg.schedule.lr(step);
            opt.set_lr(lr);
            opt.step(&grads)?;
            step += 1;
            stage.after_update(step)?;
            // Bookkeeping: the log line, events, validation, checkpoint.
            if cfg.due(cfg.log_every, step) {
                let sps = ((step - start) as f64 * cfg.batch_size as f64)
                    / t0.elapsed().as_secs_f64().max(1e-9);
                let mut line = Fields::new();
                line.insert("step".into(), step.into());
                line.extend(s.fields);
                line.insert("lr".into(), lr.into());
                line.insert("grad_norm".into(), f64::from(grad_norm).into());
                line.insert("samples_per_s".into(), sps.into());
                log.write(line)?;
            }
            let mut control = on_event(Event::Step {
                step,
                loss: s.value,
                lr,
                report: &s.report,
            });
            outcome.last = Some(s.report);
            let report = outcome.last.as_ref();
            if cfg.val_every.is_some_and(|every| cfg.due(every, step)) {
                if let Some((v, fields)) = stage.validate(step)? {
                    let mut line = Fields::new();
                    line.insert("step".into(), step.into());
                    line.extend(fields);
                    log.write(line)?;
                    if on_event(Event::Val(&v)) == Control::Stop {
                        control = Control::Stop;
                    }
                    outcome.val = Some(v);
                }
            }
            if cfg.due(cfg.checkpoint_every, step) {
                self.checkpoint(step, identity, report, stage, opt)?;
            }
            stage.after_step(&self.out, step)?;
            outcome.steps = step;
            if control == Control::Stop && step < cfg.steps {
                return Ok(outcome);
            }
        }
        ensure_finite_stores(step, stage)?;
        stage.save_final(&self.out)?;
        outcome.steps = step;
        outcome.finished = true;
        Ok(outcome)
    }

    /// On resume: the checkpoint's identity checked, weights and optimiser restored, the log
    /// cut back; the steps already done (0 for a fresh run) and the report the checkpoint
    /// recorded.
    fn restore<S: Stage>(
        &self,
        identity: &Value,
        stage: &mut S,
        opt: &mut AdamW,
    ) -> std::result::Result<(u64, Option<S::Report>), S::Error> {
        let Some(ck) = &self.checkpoint else {
            return Ok((0, None));
        };
        let sp = ck.join("state.json");
        let bytes = std::fs::read(&sp).map_err(|source| NnError::Io {
            path: sp.clone(),
            source,
        })?;
        let state: State = serde_json::from_slice(&bytes).map_err(|e| NnError::BadCheckpoint {
            file: sp.clone(),
            message: e.to_string(),
        })?;
        if let Some(run) = &state.run {
            run_dir::check_resume(run, identity, &sp)?;
        }
        let last = match state.last {
            Some(v) => Some(
                serde_json::from_value(v).map_err(|e| NnError::BadCheckpoint {
                    file: sp.clone(),
                    message: format!("last: {e}"),
                })?,
            ),
            None => None,
        };
        stage.load_checkpoint(ck)?;
        opt.load_state(&ck.join("optimizer.safetensors"))?;
        crate::trim_log_to_step(&self.out.join("metrics.jsonl"), state.step)?;
        Ok((state.step, last))
    }

    /// The checkpoint after `step` steps, as one unit (see [`run_dir::save_checkpoint`]).
    fn checkpoint<S: Stage>(
        &self,
        step: u64,
        identity: &Value,
        last: Option<&S::Report>,
        stage: &S,
        opt: &AdamW,
    ) -> std::result::Result<(), S::Error> {
        ensure_finite_stores(step, stage)?;
        let last = last
            .map(serde_json::to_value)
            .transpose()
            .map_err(|e| NnError::Config(e.to_string()))?;
        let state = State {
            step,
            run: Some(identity.clone()),
            last,
        };
        let bytes = serde_json::to_vec(&state).map_err(|e| NnError::Config(e.to_string()))?;
        run_dir::save_checkpoint(&self.out, |dir| -> std::result::Result<(), S::Error> {
            stage.save_checkpoint(dir)?;
            opt.save_state(&dir.join("optimizer.safetensors"))?;
            valuerl_fs::write(&dir.join("state.json"), &bytes).map_err(NnError::from)?;
            Ok(())
        })
    }
}

/// Every weight of every store of `stage` finite after `step` steps.
fn ensure_finite_stores<S: Stage>(step: u64, stage: &S) -> Result<()> {
    for store in stage.stores() {
        run_dir::ensure_finite_weights(step, store)?;
    }
    Ok(())
}

/// The run's `metrics.jsonl`, appended to a line at a time.
struct MetricsLog {
    path: PathBuf,
    file: File,
}

impl MetricsLog {
    fn open(path: &Path) -> Result<Self> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|source| NnError::Io {
                path: path.to_path_buf(),
                source,
            })?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
        })
    }

    fn write(&mut self, line: Fields) -> Result<()> {
        writeln!(self.file, "{}", Value::Object(line)).map_err(|source| NnError::Io {
            path: self.path.clone(),
            source,
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::{AdamWConfig, Device, Init};

    /// Least squares on a fixed line: `w` should approach 3.
    struct Line {
        store: ParamStore,
        w: crate::Var,
        seen: Vec<u64>,
        after: Vec<u64>,
    }

    impl Line {
        fn new() -> Self {
            let mut store = ParamStore::new(7, &Device::Cpu);
            store.var("w", &[1], Init::Zeros).unwrap();
            let w = store.get("w").unwrap().clone();
            Line {
                store,
                w,
                seen: Vec::new(),
                after: Vec::new(),
            }
        }
    }

    impl Stage for Line {
        type Error = NnError;
        type Report = u64;
        type Val = f64;

        fn loss(&mut self, done: u64) -> Result<StepLoss<u64>> {
            self.seen.push(done);
            let x = Tensor::new(&[1.0f32, 2.0, 3.0], &Device::Cpu)?;
            let y = (&x * 3.0)?;
            let pred = x.broadcast_mul(self.w.as_tensor())?;
            let loss = (pred - y)?.sqr()?.mean_all()?;
            let value = f64::from(loss.to_scalar::<f32>()?);
            let mut fields = Fields::new();
            fields.insert("loss".into(), value.into());
            Ok(StepLoss {
                loss,
                value,
                fields,
                report: done,
            })
        }

        fn after_update(&mut self, done: u64) -> Result<()> {
            self.after.push(done);
            Ok(())
        }

        fn validate(&mut self, _done: u64) -> Result<Option<(f64, Fields)>> {
            let w = f64::from(self.w.as_tensor().to_vec1::<f32>()?[0]);
            let mut fields = Fields::new();
            fields.insert("val/w".into(), w.into());
            Ok(Some((w, fields)))
        }

        fn stores(&self) -> Vec<&ParamStore> {
            vec![&self.store]
        }

        fn save_checkpoint(&self, dir: &Path) -> Result<()> {
            crate::save(&self.store, &dir.join("model.safetensors"))
        }

        fn load_checkpoint(&mut self, dir: &Path) -> Result<()> {
            crate::load(&mut self.store, &dir.join("model.safetensors")).map(|_| ())
        }

        fn save_final(&self, out: &Path) -> Result<()> {
            crate::save(&self.store, &out.join("model.safetensors"))
        }
    }

    fn loop_cfg(steps: u64) -> LoopConfig {
        LoopConfig {
            steps,
            schedule: LrSchedule {
                peak_lr: 0.1,
                warmup_steps: 2,
                decay_steps: steps,
                final_lr: 0.01,
            },
            grad_clip: 10.0,
            batch_size: 3,
            log_every: 2,
            val_every: Some(5),
            checkpoint_every: 4,
        }
    }

    fn train(
        out: &Path,
        resume: bool,
        steps: u64,
        stop_at: Option<u64>,
    ) -> (Line, Outcome<u64, f64>) {
        let trainer = Trainer::open(out, resume, &[]).unwrap();
        let mut stage = Line::new();
        let mut opt = AdamW::new(&stage.store, AdamWConfig::default()).unwrap();
        let identity = serde_json::json!({"steps": steps});
        let outcome = trainer
            .run(
                &loop_cfg(steps),
                &identity,
                ("config.json", b"{}"),
                &mut stage,
                &mut opt,
                &mut |e| match e {
                    Event::Step { step, .. } if Some(step) == stop_at => Control::Stop,
                    _ => Control::Continue,
                },
            )
            .unwrap();
        (stage, outcome)
    }

    #[test]
    fn it_trains_logs_validates_and_saves() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        let (stage, outcome) = train(&out, false, 12, None);
        assert!(outcome.finished);
        assert_eq!(outcome.steps, 12);
        assert_eq!(stage.seen, (0..12).collect::<Vec<_>>());
        assert_eq!(stage.after, (1..=12).collect::<Vec<_>>());
        assert_eq!(outcome.last, Some(11));
        let w = outcome.val.unwrap();
        assert!(w > 0.5, "w moved towards 3: {w}");
        let log = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
        let lines: Vec<Value> = log
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let steps: Vec<u64> = lines
            .iter()
            .filter(|l| l.get("loss").is_some())
            .map(|l| l["step"].as_u64().unwrap())
            .collect();
        assert_eq!(steps, [2, 4, 6, 8, 10, 12]);
        let vals: Vec<u64> = lines
            .iter()
            .filter(|l| l.get("val/w").is_some())
            .map(|l| l["step"].as_u64().unwrap())
            .collect();
        assert_eq!(vals, [5, 10, 12]);
        let keys: Vec<&str> = lines[0]
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        assert_eq!(keys, ["step", "loss", "lr", "grad_norm", "samples_per_s"]);
        assert!(out.join("model.safetensors").exists());
        assert!(out.join("config.json").exists());
        let state: Value =
            serde_json::from_slice(&std::fs::read(out.join("checkpoint/state.json")).unwrap())
                .unwrap();
        assert_eq!(state["step"], 12);
        assert_eq!(state["run"]["steps"], 12);
    }

    #[test]
    fn a_stopped_run_resumes_to_the_same_weights_and_log() {
        let dir = tempfile::tempdir().unwrap();
        let whole = dir.path().join("whole");
        train(&whole, false, 12, None);
        let parts = dir.path().join("parts");
        let (_, first) = train(&parts, false, 12, Some(6));
        assert!(!first.finished);
        assert_eq!(first.steps, 6);
        let (stage, second) = train(&parts, true, 12, None);
        assert!(second.finished);
        assert_eq!(second.last, Some(11));
        // Reopening the finished run takes no step and reports the last one from the final
        // checkpoint, as the run that finished it did.
        let (again, third) = train(&parts, true, 12, None);
        assert!(third.finished && again.seen.is_empty());
        assert_eq!(third.last, Some(11));
        // Resumed from the checkpoint after step 4: steps 4.. again.
        assert_eq!(stage.seen, (4..12).collect::<Vec<_>>());
        assert_eq!(
            std::fs::read(whole.join("model.safetensors")).unwrap(),
            std::fs::read(parts.join("model.safetensors")).unwrap()
        );
        let strip = |p: &Path| -> Vec<Value> {
            std::fs::read_to_string(p.join("metrics.jsonl"))
                .unwrap()
                .lines()
                .map(|l| {
                    let mut v: Value = serde_json::from_str(l).unwrap();
                    v.as_object_mut().unwrap().remove("samples_per_s");
                    v
                })
                .collect()
        };
        assert_eq!(strip(&whole), strip(&parts));
    }

    #[test]
    fn a_resume_with_other_settings_is_refused_and_a_fresh_run_needs_an_empty_directory() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        train(&out, false, 8, Some(4));
        let trainer = Trainer::open(&out, true, &[]).unwrap();
        let mut stage = Line::new();
        let mut opt = AdamW::new(&stage.store, AdamWConfig::default()).unwrap();
        let err = trainer
            .run(
                &loop_cfg(9),
                &serde_json::json!({"steps": 9}),
                ("config.json", b"{}"),
                &mut stage,
                &mut opt,
                &mut |_| Control::Continue,
            )
            .unwrap_err();
        assert!(err.to_string().contains("steps: run has 8, now 9"), "{err}");
        drop(trainer);
        let err = Trainer::open(&out, false, &[]).unwrap_err();
        assert!(matches!(err, NnError::RunExists { .. }), "{err}");
    }

    #[test]
    fn a_non_finite_loss_stops_before_the_update() {
        struct Nan(Line);
        impl Stage for Nan {
            type Error = NnError;
            type Report = u64;
            type Val = f64;
            fn loss(&mut self, done: u64) -> Result<StepLoss<u64>> {
                let mut s = self.0.loss(done)?;
                if done == 3 {
                    s.value = f64::NAN;
                }
                Ok(s)
            }
            fn stores(&self) -> Vec<&ParamStore> {
                self.0.stores()
            }
            fn save_checkpoint(&self, dir: &Path) -> Result<()> {
                self.0.save_checkpoint(dir)
            }
            fn load_checkpoint(&mut self, dir: &Path) -> Result<()> {
                self.0.load_checkpoint(dir)
            }
            fn save_final(&self, out: &Path) -> Result<()> {
                self.0.save_final(out)
            }
        }
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        let trainer = Trainer::open(&out, false, &[]).unwrap();
        let mut stage = Nan(Line::new());
        let mut opt = AdamW::new(&stage.0.store, AdamWConfig::default()).unwrap();
        let err = trainer
            .run(
                &loop_cfg(8),
                &Value::Null,
                ("config.json", b"{}"),
                &mut stage,
                &mut opt,
                &mut |_| Control::Continue,
            )
            .unwrap_err();
        assert!(matches!(err, NnError::NonFinite { step: 4, .. }), "{err}");
        assert_eq!(opt.step_count(), 3);
        assert!(!out.join("model.safetensors").exists());
    }
}

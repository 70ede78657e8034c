//! Run directories of the training stages (value estimator, policy, adapter), with one
//! contract for all of them:
//!
//! - the checkpoint `checkpoint/` is one unit: written whole under a temporary name and put in
//!   place by one rename ([`save_checkpoint`]), so a kill at any point resumes from the last
//!   complete checkpoint or starts clean, never from a mixture of two;
//! - a fresh run refuses a directory that already holds a run (a checkpoint or final
//!   weights) unless told to overwrite it ([`start_fresh`], [`clear`]), so an interrupted
//!   retrain never pairs old weights with a new config;
//! - a resume refuses any changed setting or dataset, naming it ([`check_resume`]);
//! - one process at a time holds the run's lock ([`lock`]).

use std::path::{Path, PathBuf};

use crate::error::{NnError, Result};

/// The checkpoint directory of run directory `out`.
pub fn checkpoint_path(out: &Path) -> PathBuf {
    out.join("checkpoint")
}

/// The lock of run directory `out` (`.NAME.lock` beside it, so that it survives `out` being
/// replaced); a second process fails at once naming the holder's pid.
pub fn lock(out: &Path) -> Result<valuerl_fs::Lock> {
    Ok(valuerl_fs::Lock::try_exclusive(&lock_path(out))?)
}

/// [`lock`], then removes what killed writers of `out` left in it (temporary files, staged
/// checkpoints): what every training calls before it reads or writes its run directory.
pub fn lock_and_tidy(out: &Path) -> Result<valuerl_fs::Lock> {
    let lock = lock(out)?;
    valuerl_fs::remove_leftovers(out)?;
    // What a killed `clear` moved aside beside the directory.
    valuerl_fs::remove_leftovers_of(out)?;
    Ok(lock)
}

/// The lock file of `path` (a run directory or a dataset): `.NAME.lock` beside it.
pub fn lock_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    parent.join(format!(".{name}.lock"))
}

/// Writes the checkpoint of `out` as one unit: `fill` writes every file into the staging
/// directory it is given, which then replaces `out/checkpoint` by one rename (everything
/// fsynced first). When `fill` fails, the previous checkpoint stays.
pub fn save_checkpoint<E: From<NnError>>(
    out: &Path,
    fill: impl FnOnce(&Path) -> std::result::Result<(), E>,
) -> std::result::Result<(), E> {
    let stage = valuerl_fs::StagedDir::new(&checkpoint_path(out)).map_err(NnError::from)?;
    fill(stage.path())?;
    stage.commit().map_err(NnError::from)?;
    Ok(())
}

/// The complete checkpoint of `out`, if any: completes a commit that a kill interrupted
/// between its two renames first, so the last complete checkpoint is found.
pub fn complete_checkpoint(out: &Path, marker: &str) -> Result<Option<PathBuf>> {
    let dir = checkpoint_path(out);
    valuerl_fs::StagedDir::recover(&dir)?;
    Ok(dir.join(marker).is_file().then_some(dir))
}

/// Whether `out` holds a run worth keeping: a complete checkpoint (with `marker`) or final
/// weights (`model.safetensors`).
pub fn holds_run(out: &Path, marker: &str) -> Result<bool> {
    Ok(complete_checkpoint(out, marker)?.is_some() || out.join("model.safetensors").exists())
}

/// Prepares `out` for a fresh (not resumed) run: refuses when it holds a run (see
/// [`holds_run`]), naming the directory and the flags that decide; removes what an earlier
/// run left before its first checkpoint, except the entries named in `keep` (caches).
pub fn start_fresh(out: &Path, marker: &str, keep: &[&str]) -> Result<()> {
    if holds_run(out, marker)? {
        return Err(NnError::RunExists {
            path: out.to_path_buf(),
        });
    }
    clear(out, keep)
}

/// Removes everything in run directory `out` but the entries named in `keep` (the directory
/// itself stays): what `--overwrite` does before a fresh run. The old content is moved
/// aside entry by entry (one rename each) and then removed, so a kill never leaves a
/// checkpoint or weights half removed.
pub fn clear(out: &Path, keep: &[&str]) -> Result<()> {
    if !out.exists() {
        return Ok(());
    }
    let aside = valuerl_fs::StagedDir::new(out)?;
    for entry in std::fs::read_dir(out).map_err(|e| io(out, e))? {
        let entry = entry.map_err(|e| io(out, e))?;
        if keep
            .iter()
            .any(|k| entry.file_name() == std::ffi::OsStr::new(k))
        {
            continue;
        }
        valuerl_fs::rename(&entry.path(), &aside.path().join(entry.file_name()))?;
    }
    // Dropped uncommitted: the moved-aside content is removed.
    drop(aside);
    Ok(())
}

fn io(path: &Path, source: std::io::Error) -> NnError {
    NnError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Refuses a resume whose settings differ from the run's: `saved` is what the run recorded
/// (in `file`), `now` what this invocation would train with. The error names the first
/// differing field, with both values.
pub fn check_resume(saved: &serde_json::Value, now: &serde_json::Value, file: &Path) -> Result<()> {
    match first_difference(saved, now, "") {
        None => Ok(()),
        Some(diff) => Err(NnError::ResumeMismatch {
            file: file.to_path_buf(),
            diff,
        }),
    }
}

/// `"field: run has A, now B"` for the first field (in document order) where `a` and `b`
/// differ.
pub fn first_difference(a: &serde_json::Value, b: &serde_json::Value, at: &str) -> Option<String> {
    use serde_json::Value;
    let name = |k: &str| {
        if at.is_empty() {
            k.to_string()
        } else {
            format!("{at}.{k}")
        }
    };
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            for (k, va) in x {
                match y.get(k) {
                    Some(vb) => {
                        if let Some(d) = first_difference(va, vb, &name(k)) {
                            return Some(d);
                        }
                    }
                    None => return Some(format!("{}: run has {va}, now absent", name(k))),
                }
            }
            y.iter()
                .find(|(k, _)| !x.contains_key(*k))
                .map(|(k, vb)| format!("{}: run has none, now {vb}", name(k)))
        }
        _ if a == b => None,
        _ => Some(format!(
            "{}: run has {a}, now {b}",
            if at.is_empty() { "(whole record)" } else { at }
        )),
    }
}

/// Stops training at `step` when `value` (the loss, the gradient norm) is not finite, before
/// it reaches the weights.
pub fn ensure_finite(step: u64, what: &str, value: f64) -> Result<()> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(NnError::NonFinite {
            step,
            what: format!("{what} ({value})"),
        })
    }
}

/// Stops training at `step` when any weight of `store` is not finite, so nothing non-finite
/// is ever saved (called before every checkpoint and before the final weights).
pub fn ensure_finite_weights(step: u64, store: &crate::ParamStore) -> Result<()> {
    for (name, var) in store.named() {
        let values = var
            .as_tensor()
            .to_dtype(crate::DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        if values.iter().any(|v| !v.is_finite()) {
            return Err(NnError::NonFinite {
                step,
                what: format!("weight `{name}`"),
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn the_first_difference_names_the_field_and_both_values() {
        let a = json!({"train": {"steps": 3000, "seed": 0}, "datasets": ["a"]});
        let b = json!({"train": {"steps": 5000, "seed": 0}, "datasets": ["a"]});
        assert_eq!(
            first_difference(&a, &b, "").unwrap(),
            "train.steps: run has 3000, now 5000"
        );
        let c = json!({"train": {"steps": 3000, "seed": 0}, "datasets": ["b"]});
        assert!(first_difference(&a, &c, "")
            .unwrap()
            .starts_with("datasets:"));
        assert_eq!(first_difference(&a, &a, ""), None);
        let err = check_resume(&a, &b, Path::new("/r/checkpoint/state.json"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("train.steps") && err.contains("state.json"),
            "{err}"
        );
    }

    /// A recorded identity read back from its file equals the one computed afresh, floats
    /// included: statistics are f32 values widened to f64, whose shortest decimal form often
    /// has 17 digits (1.7367908954620361), which serde_json parses exactly only with its
    /// `float_roundtrip` feature. Found by the study's kill points: a rerun refused to resume
    /// a value run over `model.state_norm`.
    #[test]
    fn a_recorded_identity_reads_back_equal_floats_included() {
        use rand::Rng;
        let mut rng = crate::named_rng(7, "float round trip");
        let floats: Vec<f64> = std::iter::once(f64::from(1.736_790_9_f32))
            .chain((0..2000).map(|_| f64::from(rng.gen_range(-200.0_f32..200.0))))
            .collect();
        let now = json!({"model": {"state_norm": [{"mean": floats}]}});
        let text = serde_json::to_string(&now).unwrap();
        let saved: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(first_difference(&saved, &now, ""), None);
    }

    #[test]
    fn a_checkpoint_is_replaced_whole_and_found_after_an_interrupted_commit() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path();
        save_checkpoint::<NnError>(out, |dir| {
            std::fs::write(dir.join("a"), b"1").unwrap();
            std::fs::write(dir.join("state.json"), b"{}").unwrap();
            Ok(())
        })
        .unwrap();
        // A failing fill keeps the previous checkpoint.
        let r = save_checkpoint::<NnError>(out, |dir| {
            std::fs::write(dir.join("a"), b"2").unwrap();
            Err(NnError::Config("disk full".into()))
        });
        assert!(r.is_err());
        assert_eq!(std::fs::read(out.join("checkpoint/a")).unwrap(), b"1");
        // A kill between the two renames of the next commit: the previous version is found.
        std::fs::rename(out.join("checkpoint"), out.join(".checkpoint.previous")).unwrap();
        let found = complete_checkpoint(out, "state.json").unwrap().unwrap();
        assert_eq!(std::fs::read(found.join("a")).unwrap(), b"1");
    }

    #[test]
    fn a_fresh_run_refuses_a_directory_holding_a_run_until_cleared() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("run");
        std::fs::create_dir_all(&out).unwrap();
        std::fs::write(out.join("metrics.jsonl"), b"{}\n").unwrap();
        std::fs::create_dir_all(out.join("feature_cache")).unwrap();
        start_fresh(&out, "state.json", &["feature_cache"]).unwrap();
        assert!(!out.join("metrics.jsonl").exists(), "leftovers are removed");
        assert!(
            out.join("feature_cache").exists(),
            "what `keep` names stays"
        );
        std::fs::write(out.join("model.safetensors"), b"w").unwrap();
        let err = start_fresh(&out, "state.json", &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("--overwrite") && err.contains("run"), "{err}");
        clear(&out, &[]).unwrap();
        assert!(out.exists());
        assert_eq!(std::fs::read_dir(&out).unwrap().count(), 0);
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
        start_fresh(&out, "state.json", &[]).unwrap();
    }
}

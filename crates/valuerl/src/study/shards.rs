//! Units split by episode, for cluster job arrays: `valuerl run --unit NAME --shard I/N`
//! computes part I of N of an annotation or evaluation unit's episodes into
//! `shards/I-of-N.json` in the unit's directory; the unit itself, run afterwards, merges a
//! complete set instead of computing everything. What a shard holds is exact (predictions as
//! f64 bit patterns, evaluation results as integers and flags), so the merged unit's outputs
//! are byte-identical to the unit run in one piece.

use anyhow::{Context, Result};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use valuerl_core::Shard;

/// The file of `shard` in unit directory `dir`.
pub fn path(dir: &Path, shard: Shard) -> PathBuf {
    dir.join("shards")
        .join(format!("{}-of-{}.json", shard.index(), shard.count()))
}

/// The lock a process computing `shard` of the unit in `dir` holds: beside the unit's
/// directory (which the first shard to start may clear), named after the unit and the shard.
pub fn lock_path(dir: &Path, shard: Shard) -> PathBuf {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "unit".into());
    dir.with_file_name(format!(
        ".{name}.shard-{}-of-{}.lock",
        shard.index(),
        shard.count()
    ))
}

/// Writes what `shard` of the unit in `dir` computed (atomically: a killed shard leaves no
/// file, so the merge never sees half of one).
pub fn write(dir: &Path, shard: Shard, value: &impl Serialize) -> Result<()> {
    let p = path(dir, shard);
    if let Some(parent) = p.parent() {
        std::fs::create_dir_all(parent).with_context(|| format!("{}", parent.display()))?;
    }
    valuerl_fs::write(&p, &serde_json::to_vec(value)?)?;
    Ok(())
}

/// The contents of a complete split of the unit in `dir` (every part of some N, the smallest
/// such N), or `None` when no split is complete.
pub fn read_complete<T: DeserializeOwned>(dir: &Path) -> Result<Option<Vec<T>>> {
    let shards = dir.join("shards");
    let entries = match std::fs::read_dir(&shards) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("{}", shards.display())),
    };
    let mut found: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for entry in entries {
        let name = entry?.file_name();
        let parsed = name
            .to_str()
            .and_then(|n| n.strip_suffix(".json"))
            .and_then(|n| n.split_once("-of-"))
            .and_then(|(i, n)| Some((i.parse::<usize>().ok()?, n.parse::<usize>().ok()?)))
            .and_then(|(i, n)| Shard::new(i, n));
        if let Some(s) = parsed {
            found.entry(s.count()).or_default().push(s.index());
        }
    }
    let Some(count) = found
        .iter()
        .find(|(n, parts)| parts.len() == **n)
        .map(|(n, _)| *n)
    else {
        return Ok(None);
    };
    Shard::parts(count)
        .map(|s| {
            let p = path(dir, s);
            let bytes = std::fs::read(&p).with_context(|| format!("{}", p.display()))?;
            serde_json::from_slice(&bytes).with_context(|| format!("{}", p.display()))
        })
        .collect::<Result<Vec<T>>>()
        .map(Some)
}

/// What a shard of an annotation unit computed: the estimator's prediction at every frame of
/// its episodes, by episode index, as the bit patterns of the f64 values (so reading them
/// back is exact).
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct Predictions {
    episodes: BTreeMap<usize, Vec<u64>>,
}

impl Predictions {
    /// The predictions of some episodes.
    pub fn new(raw: &BTreeMap<usize, Vec<f64>>) -> Self {
        Predictions {
            episodes: raw
                .iter()
                .map(|(e, v)| (*e, v.iter().map(|x| x.to_bits()).collect()))
                .collect(),
        }
    }

    /// The predictions of every episode of a complete split, merged; an episode in two parts
    /// is an error.
    pub fn merge(parts: Vec<Predictions>) -> Result<BTreeMap<usize, Vec<f64>>> {
        let mut all = BTreeMap::new();
        for part in parts {
            for (e, bits) in part.episodes {
                let values = bits.into_iter().map(f64::from_bits).collect();
                if all.insert(e, values).is_some() {
                    anyhow::bail!("episode {e} is in two annotation shards");
                }
            }
        }
        Ok(all)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_split_is_read_only_when_complete_and_predictions_round_trip_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let raw = |e: usize| BTreeMap::from([(e, vec![0.1 + e as f64 / 3.0, f64::MIN_POSITIVE])]);
        write(
            dir.path(),
            Shard::new(0, 2).unwrap(),
            &Predictions::new(&raw(0)),
        )
        .unwrap();
        assert!(read_complete::<Predictions>(dir.path()).unwrap().is_none());
        write(
            dir.path(),
            Shard::new(1, 2).unwrap(),
            &Predictions::new(&raw(1)),
        )
        .unwrap();
        let parts = read_complete::<Predictions>(dir.path()).unwrap().unwrap();
        let merged = Predictions::merge(parts).unwrap();
        assert_eq!(merged[&0], raw(0)[&0]);
        assert_eq!(merged[&1], raw(1)[&1]);
        let twice = vec![Predictions::new(&raw(0)), Predictions::new(&raw(0))];
        assert!(Predictions::merge(twice).is_err());
    }
}

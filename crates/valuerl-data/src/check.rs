//! Checks of a dataset's metadata against itself and against its data, run by
//! [`crate::Dataset::open`] before anything sized by the metadata is allocated:
//! path templates resolved inside the root, every episode listed once, the totals of
//! `info.json`, and a scan of each data file's index columns (rows per episode, `frame_index`
//! order, the global `index` range). The same scan derives the success of each episode and
//! its intervention count where the dataset does not carry valuerl's per-episode columns.

use crate::DataError;
use std::collections::HashMap;
use std::fmt;
use std::path::{Component, Path, PathBuf};

/// Where the success of each episode comes from, in the order [`crate::Dataset::open_with`]
/// looks for it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SuccessSource {
    /// A per-frame column the user named (`--success-column`): the episode succeeded when
    /// any frame's value is true (non-zero); the first such frame completed it.
    Column(String),
    /// valuerl's per-episode `valuerl/success` column in `meta/episodes/`.
    Episodes,
    /// A per-frame `next.success` column (lerobot's gym environments record it): as
    /// [`SuccessSource::Column`].
    NextSuccess,
    /// The last frame's `next.reward` is positive (lerobot's reward-classifier and
    /// HIL-SERL recordings end a successful episode with reward 1).
    LastReward,
}

impl fmt::Display for SuccessSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SuccessSource::Column(c) => write!(f, "column {c:?} (any frame true)"),
            SuccessSource::Episodes => write!(f, "valuerl/success (episode metadata)"),
            SuccessSource::NextSuccess => write!(f, "next.success (any frame true)"),
            SuccessSource::LastReward => write!(f, "next.reward > 0 on the last frame"),
        }
    }
}

/// How to open a dataset.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct OpenOptions {
    /// A per-frame column that is true (non-zero) on the frames where the task succeeded;
    /// when set it wins over every signal the dataset carries.
    pub success_column: Option<String>,
}

/// Fill a Python-style path template (`data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`,
/// `videos/{video_key}/...`) and resolve it under `root`. Only `{name}` and `{name:0Nd}`
/// fields are understood; a template naming any other field, or whose result is absolute or
/// leaves the dataset (`..`), is an error naming `file` and `field`.
pub fn resolve_template(
    root: &Path,
    template: &str,
    values: &[(&str, TemplateValue<'_>)],
    file: &Path,
    field: &str,
) -> Result<PathBuf, DataError> {
    let bad = |m: String| DataError::invalid(file, field, m);
    let mut out = String::with_capacity(template.len() + 16);
    let mut rest = template;
    while let Some(open) = rest.find(['{', '}']) {
        out.push_str(&rest[..open]);
        if rest[open..].starts_with('}') {
            return Err(bad(format!("unmatched '}}' in {template:?}")));
        }
        let Some(close) = rest[open..].find('}') else {
            return Err(bad(format!("unmatched '{{' in {template:?}")));
        };
        let spec = &rest[open + 1..open + close];
        let (name, format) = spec.split_once(':').unwrap_or((spec, ""));
        let value = values
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v)
            .ok_or_else(|| bad(format!("unknown field {{{name}}} in {template:?}")))?;
        match (value, format) {
            (TemplateValue::Str(s), "") => out.push_str(s),
            (TemplateValue::Int(i), "") => out.push_str(&i.to_string()),
            (TemplateValue::Int(i), f) => {
                let width = f
                    .strip_prefix('0')
                    .and_then(|w| w.strip_suffix('d'))
                    .and_then(|w| w.parse::<usize>().ok())
                    .filter(|w| *w <= 20)
                    .ok_or_else(|| bad(format!("unsupported format {{{spec}}} in {template:?}")))?;
                out.push_str(&format!("{i:0width$}"));
            }
            (TemplateValue::Str(_), _) => {
                return Err(bad(format!(
                    "unsupported format {{{spec}}} in {template:?}"
                )))
            }
        }
        rest = &rest[open + close + 1..];
    }
    out.push_str(rest);
    let rel = Path::new(&out);
    if rel.as_os_str().is_empty() || !rel.components().all(|c| matches!(c, Component::Normal(_))) {
        return Err(bad(format!(
            "{out:?} is not a relative path inside the dataset (absolute paths, '.' and '..' are refused)"
        )));
    }
    Ok(root.join(rel))
}

/// A value substituted into a path template.
#[derive(Debug, Clone, Copy)]
pub enum TemplateValue<'a> {
    /// An integer field (`{episode_index:06d}`).
    Int(i64),
    /// A string field (`{video_key}`).
    Str(&'a str),
}

/// One episode as the metadata lists it, before the data was checked.
#[derive(Debug, Clone)]
pub(crate) struct Listed {
    /// The metadata file that lists it (named in errors).
    pub source: PathBuf,
    /// `dataset_from_index` / `dataset_to_index` (v3.0), when given.
    pub range: Option<(i64, i64)>,
}

/// Every episode listed once, with a non-negative index, their count and total length equal
/// to `info.json`'s totals, and each global index range as long as the episode.
pub(crate) fn check_listing(
    info_path: &Path,
    total_episodes: usize,
    total_frames: usize,
    indices: &[i64],
    lengths: &[i64],
    listed: &[Listed],
) -> Result<(), DataError> {
    let mut seen: HashMap<i64, &Path> = HashMap::with_capacity(indices.len());
    for ((&e, &len), l) in indices.iter().zip(lengths).zip(listed) {
        if e < 0 {
            return Err(DataError::invalid(
                &l.source,
                "episode_index",
                format!("negative episode index {e}"),
            ));
        }
        if len < 0 {
            return Err(DataError::invalid(
                &l.source,
                "length",
                format!("episode {e}: negative length {len}"),
            ));
        }
        if let Some(first) = seen.insert(e, &l.source) {
            return Err(DataError::invalid(
                &l.source,
                "episode_index",
                format!(
                    "episode {e} is listed twice (also in {}); a stray copy of an episodes file?",
                    first.display()
                ),
            ));
        }
        if let Some((from, to)) = l.range {
            if from < 0 || to - from != len {
                return Err(DataError::invalid(
                    &l.source,
                    "dataset_from_index",
                    format!(
                        "episode {e}: dataset_from_index {from} .. dataset_to_index {to} does not span its length {len}"
                    ),
                ));
            }
        }
    }
    if indices.len() != total_episodes {
        return Err(DataError::invalid(
            info_path,
            "total_episodes",
            format!(
                "says {total_episodes} but the episode metadata lists {}",
                indices.len()
            ),
        ));
    }
    let sum: i64 = lengths.iter().sum();
    if usize::try_from(sum).ok() != Some(total_frames) {
        return Err(DataError::invalid(
            info_path,
            "total_frames",
            format!("says {total_frames} but the episode lengths add up to {sum}"),
        ));
    }
    Ok(())
}

/// What the scan of the data files learnt about one episode.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct Scanned {
    /// First frame whose success column is true, when one is.
    pub success_frame: Option<usize>,
    /// The last frame's `next.reward`.
    pub last_reward: Option<f64>,
    /// Frames marked as human intervention.
    pub interventions: usize,
}

/// Running state of one episode during the scan of its data file.
#[derive(Debug, Default)]
pub(crate) struct EpisodeScan {
    pub rows: usize,
    pub out: Scanned,
}

impl EpisodeScan {
    /// Take row `frame_index` / `index` of the episode `e` (listed in `listed`, `length`
    /// frames long) of data file `path`: rows must come in `frame_index` order 0, 1, ...,
    /// and the global index must run from `dataset_from_index`.
    #[allow(clippy::too_many_arguments)]
    pub fn take(
        &mut self,
        path: &Path,
        e: i64,
        length: usize,
        range: Option<(i64, i64)>,
        frame_index: Option<i64>,
        index: Option<i64>,
    ) -> Result<(), DataError> {
        let at = self.rows;
        if at >= length {
            return Err(DataError::invalid(
                path,
                "episode_index",
                format!("episode {e} has more rows than its metadata length {length}"),
            ));
        }
        if let Some(f) = frame_index {
            if f != at as i64 {
                return Err(DataError::invalid(
                    path,
                    "frame_index",
                    format!(
                        "episode {e}: row {at} of the episode has frame_index {f}; frames must be stored in frame_index order 0..{length}"
                    ),
                ));
            }
        }
        if let (Some(i), Some((from, _))) = (index, range) {
            if i != from + at as i64 {
                return Err(DataError::invalid(
                    path,
                    "index",
                    format!(
                        "episode {e} frame {at}: index {i}, but dataset_from_index {from} puts it at {}",
                        from + at as i64
                    ),
                ));
            }
        }
        self.rows += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    const V30: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";

    #[test]
    fn templates_fill_python_fields_inside_the_root() {
        let root = Path::new("/ds");
        let f = Path::new("/ds/meta/info.json");
        let p = resolve_template(
            root,
            V30,
            &[
                ("chunk_index", TemplateValue::Int(0)),
                ("file_index", TemplateValue::Int(12)),
            ],
            f,
            "data_path",
        )
        .unwrap();
        assert_eq!(p, Path::new("/ds/data/chunk-000/file-012.parquet"));
        let p = resolve_template(
            root,
            "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            &[
                ("episode_chunk", TemplateValue::Int(1)),
                ("video_key", TemplateValue::Str("observation.images.top")),
                ("episode_index", TemplateValue::Int(1042)),
            ],
            f,
            "video_path",
        )
        .unwrap();
        assert_eq!(
            p,
            Path::new("/ds/videos/chunk-001/observation.images.top/episode_001042.mp4")
        );
    }

    #[test]
    fn templates_outside_the_root_or_with_unknown_fields_are_refused() {
        let root = Path::new("/ds");
        let f = Path::new("/ds/meta/info.json");
        let vals = [
            ("chunk_index", TemplateValue::Int(0)),
            ("file_index", TemplateValue::Int(0)),
        ];
        for (t, why) in [
            ("/etc/passwd", "not a relative path"),
            (
                "../other/file-{file_index:03d}.parquet",
                "not a relative path",
            ),
            ("data/../../x.parquet", "not a relative path"),
            ("./data/x.parquet", "not a relative path"),
            ("", "not a relative path"),
            ("data/{episode_index:06d}.parquet", "unknown field"),
            ("data/{chunk_index:>3}.parquet", "unsupported format"),
            ("data/{chunk_index.parquet", "unmatched"),
            ("data/chunk_index}.parquet", "unmatched"),
        ] {
            let e = resolve_template(root, t, &vals, f, "data_path")
                .unwrap_err()
                .to_string();
            assert!(
                e.contains(why) && e.contains("info.json") && e.contains("data_path"),
                "{t}: {e}"
            );
        }
        // A key substituted into a template cannot climb out either.
        let e = resolve_template(
            root,
            "videos/{video_key}/a.mp4",
            &[("video_key", TemplateValue::Str("../../../etc"))],
            f,
            "video_path",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("not a relative path"), "{e}");
    }

    fn listed(n: usize) -> Vec<Listed> {
        (0..n)
            .map(|_| Listed {
                source: PathBuf::from("/ds/meta/episodes/chunk-000/file-000.parquet"),
                range: None,
            })
            .collect()
    }

    #[test]
    fn listing_refuses_duplicates_negatives_and_wrong_totals() {
        let info = Path::new("/ds/meta/info.json");
        assert!(check_listing(info, 2, 7, &[0, 1], &[3, 4], &listed(2)).is_ok());
        let e = check_listing(info, 2, 7, &[0, 0], &[3, 4], &listed(2))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("listed twice") && e.contains("episode_index"),
            "{e}"
        );
        let e = check_listing(info, 2, 7, &[0, -1], &[3, 4], &listed(2))
            .unwrap_err()
            .to_string();
        assert!(e.contains("negative episode index"), "{e}");
        let e = check_listing(info, 3, 7, &[0, 1], &[3, 4], &listed(2))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("total_episodes") && e.contains("info.json"),
            "{e}"
        );
        let e = check_listing(info, 2, 8, &[0, 1], &[3, 4], &listed(2))
            .unwrap_err()
            .to_string();
        assert!(e.contains("total_frames"), "{e}");
        let mut l = listed(2);
        l[1].range = Some((3, 6));
        let e = check_listing(info, 2, 7, &[0, 1], &[3, 4], &l)
            .unwrap_err()
            .to_string();
        assert!(e.contains("dataset_to_index"), "{e}");
    }

    #[test]
    fn scan_refuses_rows_out_of_order_or_past_the_length() {
        let p = Path::new("/ds/data/chunk-000/file-000.parquet");
        let mut s = EpisodeScan::default();
        s.take(p, 0, 2, Some((10, 12)), Some(0), Some(10)).unwrap();
        let e = s
            .take(p, 0, 2, Some((10, 12)), Some(0), Some(11))
            .unwrap_err()
            .to_string();
        assert!(e.contains("frame_index order"), "{e}");
        let e = s
            .take(p, 0, 2, Some((10, 12)), Some(1), Some(12))
            .unwrap_err()
            .to_string();
        assert!(e.contains("index 12"), "{e}");
        s.take(p, 0, 2, Some((10, 12)), Some(1), Some(11)).unwrap();
        let e = s.take(p, 0, 2, None, None, None).unwrap_err().to_string();
        assert!(e.contains("more rows"), "{e}");
    }
}

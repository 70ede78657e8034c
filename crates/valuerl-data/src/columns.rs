//! Adding per-frame columns (value estimates, quality labels, ...) to an existing v3.0
//! dataset without losing any existing column.
//!
//! The rewrite holds the dataset's lock ([`crate::lock`]) and re-reads the dataset under it,
//! so two writers never lose each other's columns. It builds the new dataset beside the old
//! one ([`valuerl_fs::StagedDir::linked_copy`]: unchanged files are hard links): every data
//! file rewritten with the new columns appended (or replaced, when a column of that name
//! exists), keeping one row group per episode, `info.json` declaring the columns and
//! `stats.json` with their statistics; then one rename puts it in place. A kill at any point
//! leaves the old dataset or the complete new one.
//!
//! Ground truth (the LeRobot standard columns, `observation.*`, `next.*`, `subgoal_index`,
//! `is_error`, `human_intervention`) is never replaced.

use crate::info::Info;
use crate::write::write_json;
use crate::{DataError, Dataset};
use arrow_array::cast::AsArray;
use arrow_array::types::Int64Type;
use arrow_array::{ArrayRef, FixedSizeListArray, Float32Array, Int64Array, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::json;
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use valuerl_core::FeatureStats;

/// Values of one new per-frame column, per episode index.
#[derive(Debug, Clone, PartialEq)]
pub enum ColumnValues {
    /// A `float32` column.
    F32(BTreeMap<usize, Vec<f32>>),
    /// An `int64` column.
    I64(BTreeMap<usize, Vec<i64>>),
    /// A `float32` vector column of width `dim` (a FixedSizeList, as `action`), one vector
    /// per frame.
    F32Vec {
        /// Width of every vector.
        dim: usize,
        /// Vectors per episode index.
        values: BTreeMap<usize, Vec<Vec<f32>>>,
    },
}

impl ColumnValues {
    fn len_of(&self, e: usize) -> Option<usize> {
        match self {
            ColumnValues::F32(m) => m.get(&e).map(Vec::len),
            ColumnValues::I64(m) => m.get(&e).map(Vec::len),
            ColumnValues::F32Vec { values, .. } => values.get(&e).map(Vec::len),
        }
    }
    fn dtype(&self) -> (&'static str, DataType) {
        match self {
            ColumnValues::F32(_) => ("float32", DataType::Float32),
            ColumnValues::I64(_) => ("int64", DataType::Int64),
            ColumnValues::F32Vec { dim, .. } => (
                "float32",
                DataType::FixedSizeList(
                    Arc::new(Field::new("item", DataType::Float32, true)),
                    *dim as i32,
                ),
            ),
        }
    }
    fn width(&self) -> usize {
        match self {
            ColumnValues::F32Vec { dim, .. } => *dim,
            _ => 1,
        }
    }
    /// Every value per vector component (one column for scalar columns).
    fn components(&self) -> Vec<Vec<f64>> {
        match self {
            ColumnValues::F32(m) => vec![m.values().flatten().map(|v| f64::from(*v)).collect()],
            ColumnValues::I64(m) => vec![m.values().flatten().map(|v| *v as f64).collect()],
            ColumnValues::F32Vec { dim, values } => (0..*dim)
                .map(|d| values.values().flatten().map(|v| f64::from(v[d])).collect())
                .collect(),
        }
    }
}

const RESERVED: [&str; 9] = [
    "action",
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
    "subgoal_index",
    "is_error",
    "human_intervention",
];

/// Whether `name` is a column of the recording itself (the LeRobot standard columns, every
/// observation, the `next.*` signals, the simulated tasks' annotations), which a derived
/// column must not replace.
pub fn is_ground_truth(name: &str) -> bool {
    RESERVED.contains(&name) || name.starts_with("observation.") || name.starts_with("next.")
}

/// Add (or replace) per-frame columns `(name, values)` in the v3.0 dataset at `ds.root`.
/// Every episode of the dataset must have values of its exact length.
pub fn add_frame_columns(
    ds: &Dataset,
    columns: &[(String, ColumnValues)],
) -> Result<(), DataError> {
    let _lock = crate::lock(&ds.root)?;
    valuerl_fs::remove_leftovers_of(&ds.root)?;
    let ds = &Dataset::open(&ds.root)?;
    let info_path = ds.root.join("meta/info.json");
    if ds.info.codebase_version != "v3.0" {
        return Err(DataError::Version {
            path: info_path,
            version: ds.info.codebase_version.clone(),
        });
    }
    for (name, vals) in columns {
        if is_ground_truth(name) {
            return Err(DataError::invalid(
                &info_path,
                name,
                "is ground truth recorded with the dataset and cannot be replaced; \
                 write the derived column under another name",
            ));
        }
        for m in &ds.episodes {
            match vals.len_of(m.episode_index) {
                Some(n) if n == m.length => {}
                Some(n) => {
                    return Err(DataError::invalid(
                        &info_path,
                        name,
                        format!(
                            "episode {} has {} frames but {n} values were given",
                            m.episode_index, m.length
                        ),
                    ))
                }
                None => {
                    return Err(DataError::invalid(
                        &info_path,
                        name,
                        format!("no values for episode {}", m.episode_index),
                    ))
                }
            }
        }
        if let ColumnValues::F32(m) = vals {
            if let Some((e, _)) = m.iter().find(|(_, v)| v.iter().any(|x| !x.is_finite())) {
                return Err(DataError::invalid(
                    &info_path,
                    name,
                    format!("episode {e} has a non-finite value"),
                ));
            }
        }
        if let ColumnValues::F32Vec { dim, values } = vals {
            for (e, rows) in values {
                if let Some(t) = rows.iter().position(|r| r.len() != *dim) {
                    return Err(DataError::invalid(
                        &info_path,
                        name,
                        format!(
                            "episode {e} frame {t} has {} values, expected {dim}",
                            rows[t].len()
                        ),
                    ));
                }
                if let Some(t) = rows.iter().position(|r| r.iter().any(|x| !x.is_finite())) {
                    return Err(DataError::invalid(
                        &info_path,
                        name,
                        format!("episode {e} frame {t} has a non-finite value"),
                    ));
                }
            }
        }
    }
    let mut files: Vec<PathBuf> = Vec::new();
    for m in &ds.episodes {
        let f = ds.data_file(m.episode_index)?;
        if !files.contains(&f) {
            files.push(f);
        }
    }
    let stage = valuerl_fs::StagedDir::linked_copy(&ds.root)?;
    for path in &files {
        let staged = staged_path(&ds.root, stage.path(), path)?;
        let file = File::open(path).map_err(DataError::io(path))?;
        let builder =
            ParquetRecordBatchReaderBuilder::try_new(file).map_err(DataError::pq(path))?;
        let old_schema = builder.schema().clone();
        let reader = builder.build().map_err(DataError::pq(path))?;
        let batches: Vec<RecordBatch> = reader
            .map(|b| b.map_err(DataError::arrow(path)))
            .collect::<Result<_, _>>()?;
        let mut fields: Vec<Field> = old_schema
            .fields()
            .iter()
            .filter(|f| !columns.iter().any(|(n, _)| n == f.name()))
            .map(|f| f.as_ref().clone())
            .collect();
        for (name, vals) in columns {
            fields.push(Field::new(name, vals.dtype().1, true));
        }
        let schema = Arc::new(Schema::new_with_metadata(
            fields,
            old_schema.metadata().clone(),
        ));
        let tmp = staged.clone();
        valuerl_fs::write_with(&staged, |out| -> Result<(), DataError> {
            let props = WriterProperties::builder()
                .set_compression(Compression::SNAPPY)
                .build();
            let mut w = ArrowWriter::try_new(out, schema.clone(), Some(props))
                .map_err(DataError::pq(&tmp))?;
            for b in &batches {
                let ep =
                    b.column_by_name("episode_index")
                        .ok_or_else(|| DataError::MissingField {
                            path: path.clone(),
                            field: "episode_index".into(),
                        })?;
                let fr =
                    b.column_by_name("frame_index")
                        .ok_or_else(|| DataError::MissingField {
                            path: path.clone(),
                            field: "frame_index".into(),
                        })?;
                let (Some(ep), Some(fr)) = (
                    ep.as_primitive_opt::<Int64Type>(),
                    fr.as_primitive_opt::<Int64Type>(),
                ) else {
                    return Err(DataError::invalid(
                        path,
                        "episode_index",
                        "expected int64 episode_index and frame_index",
                    ));
                };
                // Split the batch at episode changes so that each episode stays one row group.
                let mut start = 0;
                while start < b.num_rows() {
                    let e = ep.value(start);
                    let mut end = start;
                    while end < b.num_rows() && ep.value(end) == e {
                        end += 1;
                    }
                    let slice = b.slice(start, end - start);
                    let mut cols: Vec<ArrayRef> = Vec::new();
                    for f in schema.fields() {
                        if let Some((_, vals)) = columns.iter().find(|(n, _)| n == f.name()) {
                            // Frame index of each row of this slice.
                            let frames: Vec<usize> = (0..end - start)
                                .map(|r| {
                                    let t = fr.value(start + r);
                                    usize::try_from(t).map_err(|_| {
                                        DataError::invalid(
                                            path,
                                            "frame_index",
                                            format!("negative frame index {t}"),
                                        )
                                    })
                                })
                                .collect::<Result<_, _>>()?;
                            let eu = e as usize;
                            let arr: ArrayRef =
                                match vals {
                                    ColumnValues::F32(m) => Arc::new(Float32Array::from(
                                        gather_rows(m, eu, &frames, path, f.name())?,
                                    )),
                                    ColumnValues::I64(m) => Arc::new(Int64Array::from(
                                        gather_rows(m, eu, &frames, path, f.name())?,
                                    )),
                                    ColumnValues::F32Vec { dim, values } => {
                                        let rows =
                                            gather_rows(values, eu, &frames, path, f.name())?;
                                        let flat: Vec<f32> = rows.into_iter().flatten().collect();
                                        Arc::new(
                                            FixedSizeListArray::try_new(
                                                Arc::new(Field::new(
                                                    "item",
                                                    DataType::Float32,
                                                    true,
                                                )),
                                                *dim as i32,
                                                Arc::new(Float32Array::from(flat)),
                                                None,
                                            )
                                            .map_err(DataError::arrow(&tmp))?,
                                        )
                                    }
                                };
                            cols.push(arr);
                        } else {
                            let c = slice.column_by_name(f.name()).ok_or_else(|| {
                                DataError::MissingField {
                                    path: path.clone(),
                                    field: f.name().clone(),
                                }
                            })?;
                            cols.push(c.clone());
                        }
                    }
                    let nb = RecordBatch::try_new(schema.clone(), cols)
                        .map_err(DataError::arrow(&tmp))?;
                    w.write(&nb).map_err(DataError::pq(&tmp))?;
                    w.flush().map_err(DataError::pq(&tmp))?;
                    start = end;
                }
            }
            w.close().map_err(DataError::pq(&tmp))?;
            Ok(())
        })?;
    }
    // Declare the columns and record their statistics.
    let mut info: Info = ds.info.clone();
    for (name, vals) in columns {
        info.features.insert(
            name.clone(),
            json!({"dtype": vals.dtype().0, "shape": [vals.width()], "names": null}),
        );
    }
    write_json(
        &stage.path().join("meta/info.json"),
        &serde_json::to_value(&info).map_err(|e| DataError::Json {
            path: info_path.clone(),
            message: e.to_string(),
        })?,
    )?;
    let stats_path = ds.root.join("meta/stats.json");
    let mut stats: serde_json::Map<String, serde_json::Value> =
        match std::fs::read_to_string(&stats_path) {
            Ok(t) => serde_json::from_str(&t).map_err(|e| DataError::Json {
                path: stats_path.clone(),
                message: e.to_string(),
            })?,
            Err(_) => serde_json::Map::new(),
        };
    for (name, vals) in columns {
        let s = FeatureStats::from_columns(&vals.components());
        stats.insert(name.clone(), serde_json::to_value(s).unwrap_or_default());
    }
    write_json(
        &stage.path().join("meta/stats.json"),
        &serde_json::Value::Object(stats),
    )?;
    stage.commit()?;
    Ok(())
}

/// Where the data file `path` of the dataset at `root` lies in its staged copy `stage`.
fn staged_path(root: &Path, stage: &Path, path: &Path) -> Result<PathBuf, DataError> {
    let rel = path.strip_prefix(root).map_err(|_| {
        DataError::invalid(
            path,
            "data_path",
            "the data file lies outside the dataset directory",
        )
    })?;
    Ok(stage.join(rel))
}

/// The values of episode `e` at `frames`, naming the column when the episode or a frame
/// is missing.
fn gather_rows<T: Clone>(
    m: &BTreeMap<usize, Vec<T>>,
    e: usize,
    frames: &[usize],
    path: &std::path::Path,
    column: &str,
) -> Result<Vec<T>, DataError> {
    let v = m
        .get(&e)
        .ok_or_else(|| DataError::invalid(path, column, format!("no values for episode {e}")))?;
    frames
        .iter()
        .map(|&t| {
            v.get(t).cloned().ok_or_else(|| {
                DataError::invalid(
                    path,
                    "frame_index",
                    format!("frame {t} is beyond episode {e}"),
                )
            })
        })
        .collect()
}

impl Dataset {
    /// The data file holding episode `e`.
    pub fn data_file(&self, e: usize) -> Result<PathBuf, DataError> {
        let pos = self.position(e)?;
        Ok(self.files[pos].clone())
    }
}

//! Per-frame tables beside a dataset (`index`, `episode_index`, `frame_index` and value
//! columns), as other trainers read them: lerobot's RA-BC progress sidecar, a score table,
//! an advantage indicator. One parquet file, one row group, written atomically.

use crate::DataError;
use arrow_array::{ArrayRef, BooleanArray, Float32Array, Int64Array, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use std::path::Path;
use std::sync::Arc;

/// One column of a per-frame table.
#[derive(Debug, Clone, PartialEq)]
pub enum TableColumn {
    /// `int64`.
    I64(Vec<i64>),
    /// `float32`.
    F32(Vec<f32>),
    /// `bool`.
    Bool(Vec<bool>),
}

impl TableColumn {
    fn len(&self) -> usize {
        match self {
            TableColumn::I64(v) => v.len(),
            TableColumn::F32(v) => v.len(),
            TableColumn::Bool(v) => v.len(),
        }
    }

    fn array(&self) -> (DataType, ArrayRef) {
        match self {
            TableColumn::I64(v) => (DataType::Int64, Arc::new(Int64Array::from(v.clone()))),
            TableColumn::F32(v) => (DataType::Float32, Arc::new(Float32Array::from(v.clone()))),
            TableColumn::Bool(v) => (DataType::Boolean, Arc::new(BooleanArray::from(v.clone()))),
        }
    }
}

/// Write `columns` (all of one length) as a parquet file at `path`, atomically.
pub fn write_frame_table(path: &Path, columns: &[(&str, TableColumn)]) -> Result<(), DataError> {
    let rows = columns.first().map(|(_, c)| c.len()).unwrap_or(0);
    if let Some((name, c)) = columns.iter().find(|(_, c)| c.len() != rows) {
        return Err(DataError::invalid(
            path,
            name,
            format!("{} rows, but the table has {rows}", c.len()),
        ));
    }
    let (fields, arrays): (Vec<Field>, Vec<ArrayRef>) = columns
        .iter()
        .map(|(name, c)| {
            let (t, a) = c.array();
            (Field::new(*name, t, false), a)
        })
        .unzip();
    let schema = Arc::new(Schema::new(fields));
    let batch = RecordBatch::try_new(schema.clone(), arrays).map_err(DataError::arrow(path))?;
    valuerl_fs::write_with(path, |out| -> Result<(), DataError> {
        let props = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .build();
        let mut w =
            ArrowWriter::try_new(out, schema.clone(), Some(props)).map_err(DataError::pq(path))?;
        w.write(&batch).map_err(DataError::pq(path))?;
        w.close().map_err(DataError::pq(path))?;
        Ok(())
    })
}

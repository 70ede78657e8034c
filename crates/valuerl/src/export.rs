//! `valuerl value export`: a dataset's values and quality labels as the per-frame tables
//! other trainers read, keyed by the dataset's global `index`.
//!
//! - `rabc`: lerobot's RA-BC progress sidecar (`sarm_progress.parquet`: `index`,
//!   `episode_index`, `frame_index`, `progress_sparse`), read by `lerobot-train
//!   --use_rabc=true [--rabc_progress_path=FILE]` (lerobot 0.4; its default path is
//!   `<dataset>/sarm_progress.parquet`).
//! - `scores`: the values as a standalone table (`value`, and `value_raw` when annotated).
//! - `advantage`: the quality labels as a binary advantage indicator (High = 1), the form
//!   RECAP-style trainers (openpi) condition on, with the label itself beside it.

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use std::path::{Path, PathBuf};
use valuerl_data::{Dataset, TableColumn};

/// What `value export` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// lerobot's RA-BC progress sidecar (`sarm_progress.parquet`).
    Rabc,
    /// The value columns keyed by `index` (`valuerl_scores.parquet`).
    Scores,
    /// Binary advantage from the quality labels, High = 1 (`valuerl_advantage.parquet`).
    Advantage,
}

impl Format {
    /// The file written inside the dataset when `--out` is not given.
    fn default_name(self) -> &'static str {
        match self {
            Format::Rabc => "sarm_progress.parquet",
            Format::Scores => "valuerl_scores.parquet",
            Format::Advantage => "valuerl_advantage.parquet",
        }
    }
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// An annotated dataset (`value annotate`; `quality label` too for --format advantage).
    #[arg(long)]
    pub dataset: PathBuf,
    /// rabc, scores or advantage.
    #[arg(long, value_enum)]
    pub format: Format,
    /// Output parquet (default: inside the dataset, named as its consumer expects).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Value column for rabc and scores.
    #[arg(long, default_value = "value")]
    pub value_column: String,
    /// Quality label column for advantage (0 Low, 1 Medium, 2 High).
    #[arg(long, default_value = "quality")]
    pub quality_column: String,
}

/// Columns every table starts with: the global index and the frame's place.
struct Keys {
    index: Vec<i64>,
    episode: Vec<i64>,
    frame: Vec<i64>,
}

fn keys(ds: &Dataset) -> Result<Keys> {
    let mut k = Keys {
        index: Vec::new(),
        episode: Vec::new(),
        frame: Vec::new(),
    };
    for m in &ds.episodes {
        let index = ds
            .frame_column_i64(m.episode_index, "index")
            .with_context(|| format!("{}: the export is keyed by `index`", ds.root.display()))?;
        k.episode
            .extend(std::iter::repeat_n(m.episode_index as i64, index.len()));
        k.frame.extend(0..index.len() as i64);
        k.index.extend(index);
    }
    Ok(k)
}

fn require_column(ds: &Dataset, name: &str, how: &str) -> Result<()> {
    if ds.info.feature(name).is_none() {
        bail!("{}: no per-frame column {name:?}; {how}", ds.root.display());
    }
    Ok(())
}

fn values(ds: &Dataset, column: &str) -> Result<Vec<f32>> {
    let mut out = Vec::new();
    for m in &ds.episodes {
        out.extend(
            ds.frame_column_f64(m.episode_index, column)?
                .into_iter()
                .map(|v| v as f32),
        );
    }
    Ok(out)
}

/// Write the table of `a.format`; returns where and how many rows.
pub fn export(a: &ExportArgs) -> Result<(PathBuf, usize)> {
    let ds = Dataset::open(&a.dataset)?;
    let annotate = format!(
        "run `valuerl value annotate --model RUN --dataset {}` first",
        ds.root.display()
    );
    let k = keys(&ds)?;
    let mut columns = vec![
        ("index", TableColumn::I64(k.index)),
        ("episode_index", TableColumn::I64(k.episode)),
        ("frame_index", TableColumn::I64(k.frame)),
    ];
    match a.format {
        Format::Rabc => {
            require_column(&ds, &a.value_column, &annotate)?;
            let v = values(&ds, &a.value_column)?;
            // RA-BC reads progress in [0, 1]; the estimator's values are, by construction.
            if let Some(x) = v.iter().find(|x| !(0.0..=1.0).contains(*x)) {
                bail!(
                    "{}: column {:?} holds {x}, outside the progress range [0, 1]",
                    ds.root.display(),
                    a.value_column
                );
            }
            columns.push(("progress_sparse", TableColumn::F32(v)));
        }
        Format::Scores => {
            require_column(&ds, &a.value_column, &annotate)?;
            columns.push(("value", TableColumn::F32(values(&ds, &a.value_column)?)));
            if a.value_column != "value_raw" && ds.info.feature("value_raw").is_some() {
                columns.push(("value_raw", TableColumn::F32(values(&ds, "value_raw")?)));
            }
        }
        Format::Advantage => {
            require_column(
                &ds,
                &a.quality_column,
                &format!(
                    "run `valuerl quality label --dataset {}` first",
                    ds.root.display()
                ),
            )?;
            let mut q = Vec::new();
            for m in &ds.episodes {
                q.extend(ds.frame_column_i64(m.episode_index, &a.quality_column)?);
            }
            if let Some(x) = q.iter().find(|x| !(0..=2).contains(*x)) {
                bail!(
                    "{}: column {:?} holds {x}, not a quality label (0 Low, 1 Medium, 2 High)",
                    ds.root.display(),
                    a.quality_column
                );
            }
            columns.push((
                "advantage",
                TableColumn::Bool(q.iter().map(|x| *x == 2).collect()),
            ));
            columns.push(("quality", TableColumn::I64(q)));
        }
    }
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| ds.root.join(a.format.default_name()));
    let rows = match &columns[0].1 {
        TableColumn::I64(v) => v.len(),
        _ => 0,
    };
    // A file inside the dataset is written under its lock, like every other writer's.
    let _lock = inside(&ds.root, &out)
        .then(|| valuerl_data::lock(&ds.root))
        .transpose()?;
    valuerl_data::write_frame_table(&out, &columns)?;
    Ok((out, rows))
}

fn inside(root: &Path, p: &Path) -> bool {
    match (
        root.canonicalize(),
        p.parent().and_then(|d| d.canonicalize().ok()),
    ) {
        (Ok(r), Some(d)) => d.starts_with(r),
        _ => false,
    }
}

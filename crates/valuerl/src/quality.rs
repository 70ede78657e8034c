//! `valuerl quality ...`: action-quality labels from a dataset's value curves (paper section
//! 3.1), written back as a per-frame column.

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use valuerl_core::time::Fps;
use valuerl_data::{add_frame_columns, ColumnValues};
use valuerl_quality::{histograms_by_key, label, Histogram, Preset, Quality, QualityConfig, Rule};

#[derive(Subcommand, Debug)]
pub enum QualityCmd {
    /// Label every frame Low (0) / Medium (1) / High (2) from its value curve and write the
    /// labels into the dataset as an int64 column; prints the label histogram per profile.
    Label(LabelArgs),
}

#[derive(Args, Debug)]
pub struct LabelArgs {
    /// LeRobot v3.0 dataset; the column is added in place, every other column is kept.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Labelling preset: strict (D 20, top 30% High), soft (D 60, top 50%) or reference-code
    /// (the released rule, D 50); see docs/quality.md. Its windows are given in frames at
    /// 30 Hz and converted to the dataset's fps (strict at 10 fps: D 7).
    #[arg(long, default_value = "strict")]
    pub preset: String,
    /// Per-frame value column; `ground-truth` uses the remaining-time target of appendix A
    /// (v* = clip(1 - r*/T_max), C_fail added on failed episodes), as `metrics compute` does.
    #[arg(long, default_value = "value")]
    pub value_column: String,
    /// Name of the label column to write.
    #[arg(long, default_value = "quality")]
    pub column: String,
    /// Override the preset's look-ahead D, in frames at the dataset's fps (not converted).
    #[arg(long)]
    pub delta: Option<usize>,
    /// Override the preset's fraction of frames ranked High, in [0, 1].
    #[arg(long)]
    pub top: Option<f64>,
    /// Failure penalty C_fail (frames) for --value-column ground-truth.
    #[arg(long, default_value_t = 2500.0)]
    pub c_fail: f64,
    #[command(flatten)]
    pub success: crate::common::SuccessArgs,
    /// Override T_max (frames): the score is A = T_max * delta_v - D; also the ground truth's.
    #[arg(long)]
    pub t_max: Option<f64>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(cmd: QualityCmd) -> Result<()> {
    match cmd {
        QualityCmd::Label(a) => {
            let report = label_dataset(&a)?;
            if a.json {
                crate::stdout::outln!("{}", serde_json::to_string_pretty(&report)?)?;
            } else {
                crate::stdout::out!("{}", table(&report))?;
            }
            Ok(())
        }
    }
}

/// Label `dataset` in place with `preset` from its `value` column into `column`, T_max
/// `t_max` (the study's labelling; `quality label` with those flags).
pub fn label_values(dataset: &Path, preset: Preset, column: &str, t_max: f64) -> Result<()> {
    label_dataset(&LabelArgs {
        dataset: dataset.to_path_buf(),
        preset: preset.to_string(),
        value_column: "value".into(),
        column: column.into(),
        delta: None,
        top: None,
        c_fail: 2500.0,
        success: Default::default(),
        t_max: Some(t_max),
        json: false,
    })
    .map(|_| ())
}

#[derive(Debug, serde::Serialize)]
struct ProfileRow {
    frames: usize,
    #[serde(flatten)]
    counts: Histogram,
    high_fraction: Option<f64>,
    low_fraction: Option<f64>,
}

/// What `quality label` prints.
#[derive(Debug, serde::Serialize)]
pub struct Report {
    dataset: String,
    column: String,
    value_column: String,
    preset: String,
    /// The dataset's frame rate; the preset's windows are converted to it.
    fps: u32,
    config: QualityConfig,
    interventions: bool,
    thresholds: valuerl_quality::Thresholds,
    per_profile: BTreeMap<String, ProfileRow>,
    all: ProfileRow,
}

fn row(h: Histogram) -> ProfileRow {
    ProfileRow {
        frames: h.total(),
        counts: h,
        high_fraction: h.fraction(Quality::High),
        low_fraction: h.fraction(Quality::Low),
    }
}

/// The preset at the dataset's frame rate `fps`, then the overrides (`--delta` in frames at
/// `fps`, not converted).
fn config(a: &LabelArgs, preset: Preset, fps: Fps) -> Result<QualityConfig> {
    let mut cfg = preset.config_at(fps);
    if let Some(d) = a.delta {
        cfg.delta = d;
    }
    if let Some(t) = a.t_max {
        cfg.t_max = t;
    }
    if let Some(p) = a.top {
        match &mut cfg.rule {
            Rule::Percentile(r) => r.top = p,
            Rule::Margins { .. } => bail!("--top: preset {preset} has no percentile rule"),
        }
    }
    cfg.validate().context("quality configuration")?;
    Ok(cfg)
}

fn label_dataset(a: &LabelArgs) -> Result<Report> {
    let preset: Preset = a.preset.parse()?;
    // Bad overrides are refused before the dataset is read.
    config(a, preset, Fps::REFERENCE)?;
    let ds = a.success.open(&a.dataset)?;
    let Some(fps) = Fps::new(f64::from(ds.info.fps)) else {
        bail!(
            "{}: fps {} in meta/info.json is not a frame rate (must be 1 to 10000)",
            ds.root.display(),
            ds.info.fps
        )
    };
    let cfg = config(a, preset, fps)?;
    let ground_truth = a.value_column == "ground-truth";
    if ground_truth && !(a.c_fail.is_finite() && a.c_fail >= 0.0) {
        bail!("--c-fail {}: must be a non-negative number", a.c_fail);
    }
    if ground_truth {
        // The ground-truth target adds the failure penalty to failed episodes.
        ds.require_success()?;
    }
    if !ground_truth && ds.info.feature(&a.value_column).is_none() {
        bail!(
            "{}: no per-frame column {:?}; run `valuerl value annotate --model RUN --dataset {}` first, or \
             use --value-column ground-truth",
            ds.root.display(),
            a.value_column,
            ds.root.display()
        );
    }
    let has_interventions = valuerl_data::INTERVENTION_COLUMNS
        .iter()
        .any(|c| ds.info.feature(c).is_some());
    let mut values = Vec::with_capacity(ds.len());
    let mut flags = Vec::with_capacity(ds.len());
    for m in &ds.episodes {
        values.push(if ground_truth {
            crate::dataset::ground_truth_values(m.length, m.success, cfg.t_max, a.c_fail)
        } else {
            ds.frame_column_f64(m.episode_index, &a.value_column)?
        });
        if has_interventions {
            let ep = ds.episode(m.episode_index, false)?;
            flags.push(ep.frames.iter().map(|f| f.intervention).collect::<Vec<_>>());
        }
    }
    let out = label(&values, has_interventions.then_some(flags.as_slice()), &cfg)
        .with_context(|| format!("labelling {}", ds.root.display()))?;
    let column: BTreeMap<usize, Vec<i64>> = ds
        .episodes
        .iter()
        .zip(&out.labels)
        .map(|(m, l)| {
            (
                m.episode_index,
                l.iter().map(|q| i64::from(q.index())).collect(),
            )
        })
        .collect();
    add_frame_columns(&ds, &[(a.column.clone(), ColumnValues::I64(column))])?;

    let profiles: Vec<String> = ds
        .episodes
        .iter()
        .map(|m| m.operator.clone().unwrap_or_else(|| "unknown".into()))
        .collect();
    let groups = histograms_by_key(profiles.iter().zip(out.labels.iter().map(Vec::as_slice)));
    let mut all = Histogram::default();
    for h in groups.values() {
        all.merge(h);
    }
    let report = Report {
        dataset: ds.root.display().to_string(),
        column: a.column.clone(),
        value_column: a.value_column.clone(),
        preset: preset.to_string(),
        fps: ds.info.fps,
        config: cfg,
        interventions: has_interventions,
        thresholds: out.thresholds,
        per_profile: groups.into_iter().map(|(k, h)| (k, row(h))).collect(),
        all: row(all),
    };
    Ok(report)
}

fn opt(x: Option<f64>) -> String {
    x.map(|v| format!("{v:.2}")).unwrap_or_else(|| "-".into())
}

fn pct(x: Option<f64>) -> String {
    x.map(|v| format!("{:.1}%", 100.0 * v))
        .unwrap_or_else(|| "-".into())
}

fn table(r: &Report) -> String {
    let t = &r.thresholds;
    let d = format!(
        "D {} frames ({:.2} s at {} fps)",
        r.config.delta,
        r.config.delta as f64 / f64::from(r.fps.max(1)),
        r.fps
    );
    let mut out = format!(
        "labelled {} frames of {} -> column {:?} (preset {}, {d}, T_max {}, values {})\n",
        t.frames, r.dataset, r.column, r.preset, r.config.t_max, r.value_column
    );
    out += &format!(
        "cut-offs     High score >= {} (top {} frames)   Low score <= {} (bottom {} frames)   fall below {}   middle Low below {}\n",
        opt(t.high_score),
        t.top_frames,
        opt(t.low_score),
        t.bottom_frames,
        opt(t.fall_below_score),
        opt(t.middle_low_below)
    );
    out += &format!(
        "{:<10} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}\n",
        "profile", "frames", "low", "medium", "high", "low%", "medium%", "high%"
    );
    let line = |name: &str, p: &ProfileRow| {
        format!(
            "{:<10} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}\n",
            name,
            p.frames,
            p.counts.low,
            p.counts.medium,
            p.counts.high,
            pct(p.low_fraction),
            pct(p.counts.fraction(Quality::Medium)),
            pct(p.high_fraction)
        )
    };
    for (name, p) in &r.per_profile {
        out += &line(name, p);
    }
    out += &line("all", &r.all);
    out
}

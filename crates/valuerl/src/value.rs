//! `valuerl value ...`: train the value estimator, annotate datasets, plot value curves.

use crate::common::{bar, with_json_override};
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use std::path::{Path, PathBuf};
use valuerl_value::config::PRESETS;
use valuerl_value::train::{Control, Event};
use valuerl_value::{Backbone, HistoryMode, ValueConfig};

#[derive(Subcommand, Debug)]
pub enum ValueCmd {
    /// Train a value estimator on one or more datasets.
    Train(TrainArgs),
    /// Write per-frame `value` and `remaining_time_frames` into a dataset.
    Annotate(AnnotateArgs),
    /// Plot an annotated episode's value curve with subgoals and error segments.
    Plot(PlotArgs),
    /// Export values or quality labels as a per-frame table for other trainers: lerobot's
    /// RA-BC progress sidecar (rabc), a score table (scores), a binary advantage (advantage).
    Export(crate::export::ExportArgs),
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Dataset directory (repeat to mix several).
    #[arg(long, required = true)]
    pub dataset: Vec<PathBuf>,
    /// Mixing ratio of the datasets, e.g. 3:1 (default: equal).
    #[arg(long)]
    pub ratio: Option<String>,
    /// Preset: no-history, short-history, long-history, reference-code, tiny, sim (the default study's), sim-image-only.
    #[arg(long, default_value = "short-history")]
    pub preset: String,
    /// A JSON config overriding the preset (any subset of fields), e.g. a frozen SigLIP
    /// vision tower: `{"model": {"backbone": {"kind": "siglip", "checkpoint":
    /// "PATH/model.safetensors"}}}` (or `"kind": "paligemma"`; see `valuerl_value::backbone`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override the history mode: none, offset:K, stack:K.
    #[arg(long)]
    pub history: Option<String>,
    /// Image backbone: `scratch` (a small ViT trained with the head), or a frozen upstream
    /// vision tower `siglip:PATH/model.safetensors` / `paligemma:PATH/model.safetensors`
    /// whose features are cached on disk (other backbone fields via `--config`).
    #[arg(long)]
    pub backbone: Option<String>,
    /// Override the number of training steps.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Override the seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Run directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue an interrupted run from its last checkpoint (with the run's own settings:
    /// a changed flag, config or dataset is refused, naming it).
    #[arg(long, conflicts_with = "overwrite")]
    pub resume: bool,
    #[command(flatten)]
    pub success: crate::common::SuccessArgs,
    /// Replace a run already in --out (without it, a fresh training there is refused).
    #[arg(long)]
    pub overwrite: bool,
}

#[derive(Args, Debug)]
pub struct AnnotateArgs {
    /// Run directory of a trained estimator.
    #[arg(long)]
    pub model: PathBuf,
    /// Dataset to annotate in place.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Make the smoothed `value` from every n-th frame of the prediction, in frames at the
    /// dataset's rate (default: the model config's 10 frames at 30 Hz, converted: 3 at 10 Hz).
    /// `value_raw` holds the prediction at every frame either way.
    #[arg(long)]
    pub every: Option<usize>,
    /// Smoothing: savgol:WINDOW:ORDER (frames at the dataset's rate) or none (default: the
    /// model config's savgol:21:3 at 30 Hz, converted: savgol:7:3 at 10 Hz).
    #[arg(long)]
    pub smooth: Option<String>,
}

#[derive(Args, Debug)]
pub struct PlotArgs {
    /// Annotated dataset.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Episode index.
    #[arg(long, default_value_t = 0)]
    pub episode: usize,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
    /// Value column.
    #[arg(long, default_value = "value")]
    pub value_column: String,
}

fn parse_ratio(s: Option<&str>, n: usize) -> Result<Vec<f64>> {
    let Some(s) = s else { return Ok(vec![1.0; n]) };
    let r: Vec<f64> = s
        .split(':')
        .map(|x| {
            x.trim()
                .parse::<f64>()
                .with_context(|| format!("--ratio {s}: {x:?} is not a number"))
        })
        .collect::<Result<_>>()?;
    if r.len() != n {
        bail!("--ratio {s}: {} parts for {n} datasets", r.len());
    }
    if r.iter().any(|x| !(x.is_finite() && *x >= 0.0)) || r.iter().sum::<f64>() <= 0.0 {
        bail!("--ratio {s}: parts must be non-negative and not all zero");
    }
    Ok(r)
}

/// Make a pretrained backbone's paths (from `--config`, relative to the working directory)
/// absolute, so the run's `config.json` loads from any directory.
fn absolute_backbone_paths(b: &mut Backbone) -> Result<()> {
    if let Some(p) = b.pretrained_mut() {
        p.checkpoint = std::fs::canonicalize(&p.checkpoint)
            .with_context(|| format!("model.backbone.checkpoint {}", p.checkpoint.display()))?;
        if let Some(d) = &p.cache_dir {
            p.cache_dir = Some(
                std::path::absolute(d)
                    .with_context(|| format!("model.backbone.cache_dir {}", d.display()))?,
            );
        }
    }
    Ok(())
}

pub fn run(cmd: ValueCmd) -> Result<()> {
    match cmd {
        ValueCmd::Train(a) => train(a),
        ValueCmd::Annotate(a) => annotate(a),
        ValueCmd::Plot(a) => plot(a),
        ValueCmd::Export(a) => {
            let (out, rows) = crate::export::export(&a)?;
            crate::stdout::outln!("wrote {} ({rows} frames)", out.display())?;
            Ok(())
        }
    }
}

fn train(a: TrainArgs) -> Result<()> {
    let mut cfg =
        ValueConfig::preset(&a.preset).with_context(|| format!("presets: {PRESETS:?}"))?;
    if let Some(p) = &a.config {
        cfg = with_json_override(cfg, p)?;
    }
    if let Some(h) = &a.history {
        cfg.model.history = h.parse::<HistoryMode>().map_err(anyhow::Error::msg)?;
    }
    if let Some(s) = a.steps {
        cfg.train.steps = s;
    }
    if let Some(s) = a.seed {
        cfg.train.seed = s;
    }
    if let Some(b) = &a.backbone {
        cfg.model.backbone = b
            .parse::<Backbone>()
            .map_err(|e| anyhow::anyhow!("--backbone {b:?}: {e}"))?;
    }
    if let Some(c) = &a.success.success_column {
        cfg.target.success_column = Some(c.clone());
    }
    let ratios = parse_ratio(a.ratio.as_deref(), a.dataset.len())?;
    if a.overwrite {
        let _lock = valuerl_nn::run_dir::lock(&a.out)?;
        valuerl_nn::run_dir::clear(&a.out, &["feature_cache"])?;
    }
    let outcome = train_with(cfg, &a.dataset, &ratios, &a.out, a.resume, &a.preset)?;
    if let Some(f) = &outcome.features {
        crate::stdout::outln!(
            "feature cache: {} camera streams read, {} computed ({} frames through the frozen tower)",
            f.hits, f.misses, f.frames_encoded
        )?;
    }
    crate::stdout::outln!(
        "trained {} steps into {}; last validation: loss {}, VOC {}",
        outcome.steps,
        a.out.display(),
        outcome
            .val
            .as_ref()
            .and_then(|v| v.loss)
            .map(|x| format!("{x:.4}"))
            .unwrap_or_else(|| "n/a".into()),
        outcome
            .val
            .as_ref()
            .and_then(|v| v.voc)
            .map(|x| format!("{x:.3}"))
            .unwrap_or_else(|| "n/a".into())
    )?;
    Ok(())
}

/// Train `cfg` (cameras resolved against the first dataset, then validated) on `datasets`
/// mixed by `ratios` into the run directory `out`, resuming its checkpoint when `resume`,
/// with progress bars (`name` labels the log line). Shared by `value train` and the study.
pub fn train_with(
    mut cfg: ValueConfig,
    datasets: &[PathBuf],
    ratios: &[f64],
    out: &Path,
    resume: bool,
    name: &str,
) -> Result<valuerl_value::train::TrainOutcome> {
    let Some(first) = datasets.first() else {
        bail!("no dataset to train on");
    };
    let first = valuerl_data::Dataset::open(first)?;
    valuerl_value::data::resolve_cameras(&mut cfg, &first)?;
    absolute_backbone_paths(&mut cfg.model.backbone)?;
    cfg.validate()?;
    let load = bar(datasets.len() as u64, "loading");
    let mut data = Vec::new();
    for d in datasets {
        data.push(valuerl_value::data::load_dataset(d, &cfg)?);
        load.inc(1);
    }
    load.finish_and_clear();
    let frames: usize = data
        .iter()
        .map(|d| d.episodes.iter().map(|e| e.views.len()).sum::<usize>())
        .sum();
    crate::common::note(format!(
        "training {} ({} history, {} backbone) on {} episodes / {frames} frames, {} steps of {}",
        name,
        cfg.model.history,
        cfg.model.backbone.kind(),
        data.iter().map(|d| d.episodes.len()).sum::<usize>(),
        cfg.train.steps,
        cfg.train.batch_size
    ));
    let pb = bar(cfg.train.steps, "train");
    pb.set_message("samples/s");
    let batch = cfg.train.batch_size as u64;
    let mut on_event = |e: &Event| {
        match e {
            Event::Step { step, loss, .. } => {
                pb.set_position(*step);
                pb.set_message(format!("loss {loss:.3}, {} samples/step", batch));
            }
            Event::Val(v) => pb.println(format!(
                "step {}: val/loss {} val/voc {}",
                v.step,
                v.loss
                    .map(|x| format!("{x:.4}"))
                    .unwrap_or_else(|| "n/a".into()),
                v.voc
                    .map(|x| format!("{x:.3}"))
                    .unwrap_or_else(|| "n/a".into())
            )),
        }
        Control::Continue
    };
    let outcome = valuerl_value::train::train(&cfg, &data, ratios, out, resume, &mut on_event)?;
    pb.finish_and_clear();
    Ok(outcome)
}

fn annotate(a: AnnotateArgs) -> Result<()> {
    let mut overrides = valuerl_value::annotate::WindowOverrides::default();
    if let Some(n) = a.every {
        if n == 0 {
            bail!("--every 0: must be at least 1");
        }
        overrides.every = Some(n);
    }
    if let Some(s) = &a.smooth {
        overrides.smoothing = Some(s.parse().map_err(|e| anyhow::anyhow!("--smooth: {e}"))?);
    }
    let ds = valuerl_data::Dataset::open(&a.dataset)?;
    let t0 = std::time::Instant::now();
    let s = annotate_with(&a.model, &a.dataset, overrides)?;
    let secs = t0.elapsed().as_secs_f64();
    crate::stdout::outln!(
        "annotated {} episodes / {} frames of {} at {} fps (value_raw at every frame; value from every {} frames, smoothing {}; {:.0} frames/s)",
        s.episodes,
        s.frames,
        a.dataset.display(),
        ds.info.fps,
        s.used.every,
        s.used.smoothing,
        s.frames as f64 / secs.max(1e-9)
    )?;
    Ok(())
}

/// Annotate `dataset` in place with the value run `model`, with a progress bar. Shared by
/// `value annotate` and the study.
pub fn annotate_with(
    model: &Path,
    dataset: &Path,
    overrides: valuerl_value::annotate::WindowOverrides,
) -> Result<valuerl_value::annotate::AnnotateSummary> {
    let (model, _store, cfg) = valuerl_value::train::load_model(model, &valuerl_nn::Device::Cpu)?;
    let ds = valuerl_data::Dataset::open(dataset)?;
    let pb = bar(ds.len() as u64, "annotate");
    let s = valuerl_value::annotate::annotate_dataset(
        &model,
        &cfg,
        dataset,
        overrides,
        &mut |k, _| pb.set_position(k as u64),
    )?;
    pb.finish_and_clear();
    Ok(s)
}

/// The first half of [`annotate_with`] for one shard of `dataset`'s episodes: the value run
/// `model`'s prediction at every frame of them, by episode index (the study's sharded
/// annotation units).
pub fn predict_shard(
    model: &Path,
    dataset: &Path,
    shard: valuerl_core::Shard,
    overrides: valuerl_value::annotate::WindowOverrides,
) -> Result<std::collections::BTreeMap<usize, Vec<f64>>> {
    let (model, _store, cfg) = valuerl_value::train::load_model(model, &valuerl_nn::Device::Cpu)?;
    let ds = valuerl_data::Dataset::open(dataset)?;
    let cfg = valuerl_value::annotate::windows_at(&cfg, ds.info.fps, overrides, dataset)?;
    let pb = bar(shard.positions(ds.len()).count() as u64, "annotate");
    let raw = valuerl_value::annotate::predict_episodes(&model, &cfg, &ds, shard, &mut |k, _| {
        pb.set_position(k as u64)
    })?;
    pb.finish_and_clear();
    Ok(raw)
}

/// The second half of [`annotate_with`]: writes the annotation of `dataset` from the
/// predictions `raw` of every episode (merged over the shards of [`predict_shard`]).
pub fn annotate_from(
    model: &Path,
    dataset: &Path,
    raw: &std::collections::BTreeMap<usize, Vec<f64>>,
    overrides: valuerl_value::annotate::WindowOverrides,
) -> Result<valuerl_value::annotate::AnnotateSummary> {
    let cfg = valuerl_value::train::load_config(model)?;
    let ds = valuerl_data::Dataset::open(dataset)?;
    let cfg = valuerl_value::annotate::windows_at(&cfg, ds.info.fps, overrides, dataset)?;
    Ok(valuerl_value::annotate::write_annotation(&ds, &cfg, raw)?)
}

fn plot(a: PlotArgs) -> Result<()> {
    let source = crate::metrics::Source {
        input: None,
        dataset: Some(a.dataset.clone()),
        value_column: a.value_column.clone(),
        c_fail: 2500.0,
        success: Default::default(),
    };
    crate::metrics::plot_episode(
        &source,
        &valuerl_metrics::MetricParams::default(),
        a.episode,
        &a.out,
    )
}

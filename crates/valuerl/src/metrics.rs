//! `valuerl metrics ...`

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use std::path::PathBuf;
use valuerl_metrics::{
    compute, format_table, EpisodeValues, MetricParams, MetricsInput, Smoothing, VRef,
    DEFAULT_EPS_V,
};

#[derive(Subcommand, Debug)]
pub enum MetricsCmd {
    /// Compute the value-reliability metrics (MOR, bumps, error sensitivity / slope, VOC, ...).
    Compute(ComputeArgs),
    /// Plot one episode's value curve with subgoals, midpoints, error segments, v_ref and delta.
    Plot(PlotArgs),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// The JSON report.
    Json,
    /// The paper's Table 1 columns.
    Table,
}

#[derive(Args, Debug, Clone)]
pub struct Source {
    /// Metrics input JSON: {"episodes": [{"values": [..], "subgoal_boundaries": [..], "error_segments": [[s, e], ..], "success": true}]}.
    #[arg(long, conflicts_with = "dataset", required_unless_present = "dataset")]
    pub input: Option<PathBuf>,
    /// A LeRobot dataset with valuerl's ground-truth annotations.
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Per-frame value column of --dataset; `auto` (default) scores `value_raw` (the
    /// estimator's unsmoothed prediction at every frame, what the paper's metrics measure) when
    /// the dataset has it, else `value`, and says which on stderr; `ground-truth` uses the
    /// remaining-time target of appendix A (v* = clip(1 - r*/T_max), C_fail added on failed
    /// episodes).
    #[arg(long, default_value = "auto")]
    pub value_column: String,
    /// Failure penalty C_fail (frames) for --value-column ground-truth.
    #[arg(long, default_value_t = 2500.0)]
    pub c_fail: f64,
    #[command(flatten)]
    pub success: crate::common::SuccessArgs,
}

/// The metric parameters. The defaults are given at 30 Hz (the paper's and the release's
/// rate); with `--dataset` they are converted to the dataset's fps (`MetricParams::at_fps`).
/// Values written in the flags (`--eps-v X`, `--smooth savgol:W:O`, `--vref extrapolate:W`)
/// are taken as given, in value units and frames at the dataset's fps.
#[derive(Args, Debug, Clone)]
pub struct ParamArgs {
    /// Bump tolerance eps_v in value units, taken as given [default: 0.0002, one frame of
    /// progress at 30 Hz, scaled by fps / 30 with --dataset].
    #[arg(long)]
    pub eps_v: Option<f64>,
    /// T_max in frames (frame-unit metrics are value-unit metrics times T_max).
    #[arg(long, default_value_t = 5000)]
    pub t_max: u32,
    /// Smoothing before the error metrics: savgol:WINDOW:ORDER (frames, taken as given) or
    /// none [default: savgol, i.e. savgol:21:3 at 30 Hz, converted to the dataset's fps with
    /// --dataset (7 frames at 10 fps)].
    #[arg(long)]
    pub smooth: Option<String>,
    /// Reference curve for error segments: nominal or extrapolate[:W] (W frames, taken as
    /// given; plain extrapolate is 20 frames at 30 Hz, converted with --dataset).
    #[arg(long, default_value = "nominal")]
    pub vref: String,
}

/// A window flag that spells out its frames (`savgol:21:3`, `extrapolate:20`) is taken as
/// given; one that names the default (`savgol`, `extrapolate`) is converted.
fn spells_out_frames(flag: &str) -> bool {
    flag.contains(':')
}

impl ParamArgs {
    /// The parameters for values recorded at `fps` (a dataset's rate; `None`, e.g. for
    /// `--input`: no conversion). The defaults and the window flags without numbers are
    /// converted from 30 Hz; `--eps-v` and the windows written in frames are taken as given.
    fn params(&self, fps: Option<u32>) -> Result<MetricParams> {
        let smooth = self.smooth.as_deref().unwrap_or("savgol");
        let smoothing: Smoothing = smooth
            .parse()
            .map_err(|e| anyhow::anyhow!("--smooth: {e}"))?;
        let vref: VRef = self
            .vref
            .parse()
            .map_err(|e| anyhow::anyhow!("--vref: {e}"))?;
        let mut p = MetricParams {
            eps_v: DEFAULT_EPS_V,
            t_max: self.t_max,
            smoothing,
            vref,
        };
        p.validate()?;
        if let Some(fps) = fps {
            let at = p
                .at_fps(f64::from(fps))
                .with_context(|| format!("converting the metric parameters to {fps} fps"))?;
            p.eps_v = at.eps_v;
            if !spells_out_frames(smooth) {
                p.smoothing = at.smoothing;
            }
            if !spells_out_frames(&self.vref) {
                p.vref = at.vref;
            }
        }
        if let Some(eps_v) = self.eps_v {
            p.eps_v = eps_v;
        }
        p.validate()?;
        Ok(p)
    }
}

#[derive(Args, Debug)]
pub struct ComputeArgs {
    #[command(flatten)]
    pub source: Source,
    #[command(flatten)]
    pub params: ParamArgs,
    /// Write the JSON report here (atomically); printed to stdout when absent.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Output format on stdout.
    #[arg(long, value_enum, default_value_t = Format::Json)]
    pub format: Format,
}

#[derive(Args, Debug)]
pub struct PlotArgs {
    #[command(flatten)]
    pub source: Source,
    #[command(flatten)]
    pub params: ParamArgs,
    /// Episode: position in --input, or episode_index in --dataset.
    #[arg(long, default_value_t = 0)]
    pub episode: usize,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
}

/// Build the metrics input from a JSON file or a dataset, with the dataset's fps (`None` for
/// `--input`).
pub fn load(source: &Source, t_max: u32) -> Result<(MetricsInput, Option<u32>)> {
    if let Some(p) = &source.input {
        let text = std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?;
        let input = MetricsInput::from_json(&text).with_context(|| format!("{}", p.display()))?;
        return Ok((input, None));
    }
    let Some(dir) = &source.dataset else {
        bail!("give --input FILE or --dataset DIR")
    };
    let ds = source.success.open(dir)?;
    // Every metric splits or scores episodes by success.
    ds.require_success()?;
    let column = match source.value_column.as_str() {
        "auto" => {
            let c = if ds.info.feature("value_raw").is_some() {
                "value_raw"
            } else {
                "value"
            };
            eprintln!("metrics: scoring column {c:?} of {}", ds.root.display());
            c.to_string()
        }
        other => other.to_string(),
    };
    let mut episodes = Vec::new();
    for m in &ds.episodes {
        let values = if column == "ground-truth" {
            crate::dataset::ground_truth_values(
                m.length,
                m.success,
                f64::from(t_max),
                source.c_fail,
            )
        } else {
            ds.frame_column_f64(m.episode_index, &column)?
        };
        let mut ev = EpisodeValues::new(values, m.success);
        ev.subgoal_boundaries = m.subgoal_boundaries.clone();
        ev.subgoal_names = m
            .stage_names
            .iter()
            .take(m.subgoal_boundaries.len())
            .cloned()
            .collect();
        ev.error_segments = m.error_segments.iter().map(|s| [s.start, s.end]).collect();
        ev.episode_index = Some(m.episode_index as u64);
        ev.id = m.operator.clone();
        episodes.push(ev);
    }
    Ok((MetricsInput { episodes }, Some(ds.info.fps)))
}

pub fn run(cmd: MetricsCmd) -> Result<()> {
    match cmd {
        MetricsCmd::Compute(a) => {
            // Bad flags are refused before the input is read.
            a.params.params(None)?;
            let (input, fps) = load(&a.source, a.params.t_max)?;
            let params = a.params.params(fps)?;
            let report = compute(&input, &params)?;
            let json = serde_json::to_string_pretty(&report)?;
            if let Some(out) = &a.out {
                valuerl_fs::write(out, json.as_bytes())?;
            }
            match a.format {
                Format::Table => {
                    let name = a
                        .source
                        .dataset
                        .as_ref()
                        .or(a.source.input.as_ref())
                        .map(|p| p.display().to_string())
                        .unwrap_or_default();
                    crate::stdout::out!("{}", format_table(&[(name.as_str(), &report)]))?;
                }
                Format::Json if a.out.is_none() => crate::stdout::outln!("{json}")?,
                Format::Json => {}
            }
            Ok(())
        }
        MetricsCmd::Plot(a) => {
            a.params.params(None)?;
            let (input, fps) = load(&a.source, a.params.t_max)?;
            let params = a.params.params(fps)?;
            plot_input(&input, &a.source, &params, a.episode, &a.out)
        }
    }
}

/// Draw one episode's value curve (paper Figure 3 style) to `out`. `episode` is the position
/// in `--input`, or the `episode_index` in `--dataset`.
pub fn plot_episode(
    source: &Source,
    params: &MetricParams,
    episode: usize,
    out: &std::path::Path,
) -> Result<()> {
    let (input, _) = load(source, params.t_max)?;
    plot_input(&input, source, params, episode, out)
}

/// [`plot_episode`] on an input already loaded from `source`.
pub fn plot_input(
    input: &MetricsInput,
    source: &Source,
    params: &MetricParams,
    episode: usize,
    out: &std::path::Path,
) -> Result<()> {
    let pos = if source.dataset.is_some() {
        input
            .episodes
            .iter()
            .position(|e| e.episode_index == Some(episode as u64))
    } else {
        (episode < input.episodes.len()).then_some(episode)
    };
    let Some(pos) = pos else {
        bail!(
            "no episode {episode} (the input has {})",
            input.episodes.len()
        )
    };
    let ep = &input.episodes[pos];
    let title = format!(
        "episode {episode} value ({})",
        if ep.success { "success" } else { "failure" }
    );
    let fig = valuerl_plot::ValueCurveFigure::from_episode(title, ep, params);
    valuerl_plot::value_curve_png(out, &fig)?;
    crate::stdout::outln!("wrote {}", out.display())?;
    Ok(())
}

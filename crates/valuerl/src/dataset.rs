//! `valuerl dataset ...`

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use std::collections::BTreeMap;
use std::path::PathBuf;
use valuerl_core::run_indexed;
use valuerl_data::{encode_episode_as, Dataset, DatasetWriter, ImageStorage, VideoCodec};
use valuerl_sim::{demonstration, OperatorMix, SimOptions, Task};

#[derive(Subcommand, Debug)]
pub enum DatasetCmd {
    /// Record demonstrations of a simulated task by scripted operators into a LeRobot v3.0 dataset.
    Generate(GenerateArgs),
    /// Summarise a dataset: episodes, frames, hours, success, errors and interventions per profile.
    Inspect(InspectArgs),
    /// Draw a contact sheet of an episode's frames with stage and error flags.
    Render(RenderArgs),
    /// Write one decoded camera frame as PNG (for checking decoders against lerobot's).
    Frame(FrameArgs),
}

#[derive(Args, Debug)]
pub struct FrameArgs {
    /// Dataset directory.
    pub dir: PathBuf,
    /// Episode index.
    #[arg(long)]
    pub episode: usize,
    /// Frame within the episode.
    #[arg(long)]
    pub frame: usize,
    /// Camera: its name (`front`) or feature (`observation.images.front`); default the first.
    #[arg(long)]
    pub camera: Option<String>,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Debug, Clone)]
pub struct GenerateArgs {
    /// Task: chip-insertion or block-disassembly.
    #[arg(long, default_value = "chip-insertion")]
    pub task: String,
    /// Number of episodes (default 50 unless --hours is given).
    #[arg(long, conflicts_with = "hours")]
    pub episodes: Option<usize>,
    /// Hours of demonstrations at the task's control rate (episodes are added until reached).
    #[arg(long)]
    pub hours: Option<f64>,
    /// Operator profile fractions.
    #[arg(long, default_value = "expert=0.2,average=0.5,novice=0.3")]
    pub mix: String,
    /// Run seed: every random draw derives from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output dataset directory.
    #[arg(long, default_value = "runs/default/dataset")]
    pub out: PathBuf,
    /// Worker threads (0 = all cores); results do not depend on it.
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Camera image size: 64, 96 or 128.
    #[arg(long, default_value_t = 64)]
    pub image_size: u32,
    /// Replace an existing dataset at --out.
    #[arg(long)]
    pub overwrite: bool,
    /// Store the cameras as video (lerobot's `video` features, one mp4 per camera under
    /// `videos/`) instead of PNG images in the data files. The codec is h264 (the default
    /// when the flag has no value).
    #[arg(long, value_name = "CODEC", num_args = 0..=1, default_missing_value = "h264")]
    pub video: Option<VideoCodec>,
    /// Chip insertion's arm tracking error while recording (the task's default, 0.1, when
    /// not given); a larger one records DART-style perturbed demonstrations.
    #[arg(long)]
    pub actuation_noise: Option<f32>,
}

#[derive(Args, Debug)]
pub struct InspectArgs {
    /// Dataset directory.
    pub dir: PathBuf,
    #[command(flatten)]
    pub success: crate::common::SuccessArgs,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// Dataset directory.
    pub dir: PathBuf,
    /// Episode index.
    #[arg(long, default_value_t = 0)]
    pub episode: usize,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
    /// Show every k-th frame (0 = choose so that about 24 frames are shown).
    #[arg(long, default_value_t = 0)]
    pub every: usize,
}

pub fn run(cmd: DatasetCmd) -> Result<()> {
    match cmd {
        DatasetCmd::Generate(a) => {
            let root = generate(&a, true)?;
            let ds = Dataset::open(&root)?;
            crate::stdout::out!("{}", summary_table(&ds))?;
            Ok(())
        }
        DatasetCmd::Inspect(a) => {
            let ds = a.success.open(&a.dir)?;
            if a.json {
                crate::stdout::outln!("{}", serde_json::to_string_pretty(&summary(&ds))?)?;
            } else {
                crate::stdout::out!("{}", summary_table(&ds))?;
            }
            Ok(())
        }
        DatasetCmd::Render(a) => render(&a),
        DatasetCmd::Frame(a) => frame(&a),
    }
}

/// What a generation writes: demonstrations of a task by a mix of scripted operators.
#[derive(Debug, Clone)]
pub struct Generation {
    /// The task.
    pub task: Task,
    /// Rendering and dynamics options.
    pub opts: SimOptions,
    /// Operator profile fractions.
    pub mix: OperatorMix,
    /// Run seed.
    pub seed: u64,
    /// Episodes; `None`: until `target_frames` are reached.
    pub episodes: Option<usize>,
    /// Frames to reach when `episodes` is `None`.
    pub target_frames: Option<usize>,
    /// The dataset directory.
    pub out: PathBuf,
    /// Replace an existing dataset.
    pub overwrite: bool,
    /// How the cameras are stored.
    pub storage: ImageStorage,
    /// Worker threads (0 = all cores); results do not depend on it.
    pub threads: usize,
}

/// Generate the dataset `a` asks for; returns its root.
pub fn generate(a: &GenerateArgs, progress: bool) -> Result<PathBuf> {
    let task: Task = a.task.parse()?;
    let opts = SimOptions {
        image_size: a.image_size,
        render: true,
        actuation_noise: a.actuation_noise,
    };
    opts.validate()?;
    let spec = valuerl_sim::task::spec(task, &opts);
    let target_frames = a.hours.map(|h| {
        if !(h.is_finite() && h > 0.0) {
            return Err(anyhow::anyhow!("--hours {h}: must be a positive number"));
        }
        Ok((h * 3600.0 * spec.fps as f64).ceil() as usize)
    });
    let target_frames = target_frames.transpose()?;
    let episodes = match (a.episodes, target_frames) {
        (Some(0), _) => bail!("--episodes 0: a dataset needs at least one episode"),
        (Some(n), _) => Some(n),
        (None, Some(_)) => None,
        (None, None) => Some(50),
    };
    write_generation(
        &Generation {
            task,
            opts,
            mix: a.mix.parse()?,
            seed: a.seed,
            episodes,
            target_frames,
            out: a.out.clone(),
            overwrite: a.overwrite,
            storage: a.video.map_or(ImageStorage::Png, ImageStorage::Video),
            threads: a.threads,
        },
        progress,
    )
}

/// Write the dataset `g` describes, with a progress bar when `progress`; returns its root.
/// Shared by `dataset generate` and the study.
pub fn write_generation(g: &Generation, progress: bool) -> Result<PathBuf> {
    let (task, opts, mix, storage) = (g.task, &g.opts, &g.mix, g.storage);
    let (n_episodes, target_frames) = (g.episodes, g.target_frames);
    let spec = valuerl_sim::task::spec(task, opts);
    let threads = if g.threads == 0 {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    } else {
        g.threads
    };
    let mut writer = DatasetWriter::create_with(&g.out, &spec, g.overwrite, storage)?;
    let bar = if progress {
        let (len, unit) = match (n_episodes, target_frames) {
            (Some(n), _) => (n as u64, "episodes"),
            (None, Some(f)) => (f as u64, "frames"),
            _ => (0, "episodes"),
        };
        let b = ProgressBar::new(len);
        b.set_style(
            ProgressStyle::with_template(&format!(
                "{{spinner}} {} [{{bar:30}}] {{pos}}/{{len}} {unit} ({{per_sec}}, ETA {{eta}})",
                task.name()
            ))
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        b
    } else {
        ProgressBar::hidden()
    };
    let batch = (threads * 4).max(4);
    let mut next = 0usize;
    let mut frames = 0usize;
    loop {
        let remaining = match n_episodes {
            Some(n) => n - next,
            None => batch,
        };
        if remaining == 0 {
            break;
        }
        let k = remaining.min(batch);
        let start = next;
        let by_episodes = n_episodes.is_some();
        let encoded = run_indexed(
            k,
            threads,
            |i| {
                let ep = demonstration(task, opts, g.seed, start + i, mix, None);
                encode_episode_as(ep, storage, spec.fps)
            },
            |_| {
                if by_episodes {
                    bar.inc(1)
                }
            },
        );
        let mut done = false;
        for ep in encoded {
            let ep = ep?;
            frames += ep.frames.len();
            writer
                .append(&ep)
                .with_context(|| format!("writing episode {}", ep.meta.episode_index))?;
            next += 1;
            if !by_episodes {
                bar.set_position(frames as u64);
            }
            if let Some(t) = target_frames {
                if n_episodes.is_none() && frames >= t {
                    done = true;
                    break;
                }
            }
        }
        if done {
            break;
        }
    }
    bar.finish_and_clear();
    let s = writer.finish()?;
    Ok(s.root)
}

#[derive(Debug, Default, serde::Serialize)]
struct ProfileSummary {
    episodes: usize,
    frames: usize,
    successes: usize,
    success_rate: f64,
    error_segments: usize,
    errors_per_episode: f64,
    intervention_episodes: usize,
}

#[derive(Debug, serde::Serialize)]
struct Summary {
    root: String,
    codebase_version: String,
    fps: u32,
    tasks: Vec<String>,
    episodes: usize,
    frames: usize,
    hours: f64,
    /// Fraction of successful episodes; null when the dataset has no success signal.
    success_rate: Option<f64>,
    /// Where success came from (`valuerl_data::SuccessSource`), null when nowhere.
    success_source: Option<String>,
    mean_length_frames: f64,
    error_kinds: BTreeMap<String, usize>,
    per_profile: BTreeMap<String, ProfileSummary>,
}

fn summary(ds: &Dataset) -> Summary {
    let mut per: BTreeMap<String, ProfileSummary> = BTreeMap::new();
    let mut kinds = BTreeMap::new();
    for e in &ds.episodes {
        let p = per
            .entry(e.operator.clone().unwrap_or_else(|| "unknown".into()))
            .or_default();
        p.episodes += 1;
        p.frames += e.length;
        p.successes += e.success as usize;
        p.error_segments += e.error_segments.len();
        p.intervention_episodes += (e.intervention_frames > 0) as usize;
        for s in &e.error_segments {
            *kinds.entry(s.kind.clone()).or_insert(0) += 1;
        }
    }
    for p in per.values_mut() {
        p.success_rate = p.successes as f64 / p.episodes.max(1) as f64;
        p.errors_per_episode = p.error_segments as f64 / p.episodes.max(1) as f64;
    }
    let frames = ds.total_frames();
    let n = ds.len().max(1) as f64;
    Summary {
        root: ds.root.display().to_string(),
        codebase_version: ds.info.codebase_version.clone(),
        fps: ds.info.fps,
        tasks: ds.tasks.clone(),
        episodes: ds.len(),
        frames,
        hours: frames as f64 / ds.info.fps.max(1) as f64 / 3600.0,
        success_rate: ds
            .success_source
            .as_ref()
            .map(|_| ds.episodes.iter().filter(|e| e.success).count() as f64 / n),
        success_source: ds.success_source.as_ref().map(|s| s.to_string()),
        mean_length_frames: frames as f64 / n,
        error_kinds: kinds,
        per_profile: per,
    }
}

fn summary_table(ds: &Dataset) -> String {
    let s = summary(ds);
    let mut out = String::new();
    out += &format!(
        "dataset      {} (LeRobot {}, {} fps)\n",
        s.root, s.codebase_version, s.fps
    );
    for t in &s.tasks {
        out += &format!("task         {t}\n");
    }
    let success = match s.success_rate {
        Some(r) => format!("{:.1}%", 100.0 * r),
        None => "unknown".into(),
    };
    out += &format!(
        "episodes     {}   frames {}   hours {:.3}   success {success}   mean length {:.0} frames\n",
        s.episodes, s.frames, s.hours, s.mean_length_frames
    );
    out += &match &s.success_source {
        Some(from) => format!("success from {from}\n"),
        None => "success from nowhere: no valuerl/success, next.success or next.reward; pass --success-column COLUMN\n".into(),
    };
    out += &format!(
        "{:<10} {:>8} {:>9} {:>9} {:>12} {:>13}\n",
        "profile", "episodes", "frames", "success", "errors/ep", "intervened"
    );
    for (name, p) in &s.per_profile {
        out += &format!(
            "{:<10} {:>8} {:>9} {:>8.1}% {:>12.2} {:>13}\n",
            name,
            p.episodes,
            p.frames,
            100.0 * p.success_rate,
            p.errors_per_episode,
            p.intervention_episodes
        );
    }
    if !s.error_kinds.is_empty() {
        let kinds: Vec<String> = s
            .error_kinds
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect();
        out += &format!("errors       {}\n", kinds.join(", "));
    }
    out
}

fn frame(a: &FrameArgs) -> Result<()> {
    let ds = Dataset::open(&a.dir)?;
    let keys = ds.info.image_keys();
    let key = match &a.camera {
        None => keys.first().cloned(),
        Some(c) => keys
            .iter()
            .find(|k| *k == c || k.strip_prefix("observation.images.") == Some(c.as_str()))
            .cloned(),
    };
    let Some(key) = key else {
        bail!(
            "{}: no camera {} (the dataset has {keys:?})",
            ds.root.display(),
            a.camera.as_deref().unwrap_or("at all")
        );
    };
    let cam = keys.iter().position(|k| *k == key).unwrap_or(0);
    let images = ds.episode_images(a.episode)?;
    let Some(img) = images.get(a.frame) else {
        bail!(
            "episode {} has {} frames; no frame {}",
            a.episode,
            images.len(),
            a.frame
        );
    };
    let img = img[cam].decode(&ds.root, &key)?;
    valuerl_plot::write_rgb_png(&a.out, img.width, img.height, &img.rgb)?;
    crate::stdout::outln!(
        "wrote {} ({key}, episode {} frame {}, {}x{})",
        a.out.display(),
        a.episode,
        a.frame,
        img.height,
        img.width
    )?;
    Ok(())
}

fn render(a: &RenderArgs) -> Result<()> {
    let ds = Dataset::open(&a.dir)?;
    let ep = ds.episode(a.episode, true)?;
    if ep.frames.is_empty() {
        bail!("episode {} has no frames", a.episode);
    }
    let sheet = episode_sheet(&ep, ds.info.fps, a.every);
    valuerl_plot::contact_sheet_png(&a.out, &sheet)?;
    crate::stdout::outln!("wrote {}", a.out.display())?;
    Ok(())
}

/// Ground-truth value target of appendix A: `v*_t = clip(1 - r*_t / T_max, 0, 1)` with
/// `r*_t = T - t` (+ `C_fail` on failed episodes).
pub fn ground_truth_values(len: usize, success: bool, t_max: f64, c_fail: f64) -> Vec<f64> {
    (0..len)
        .map(|t| {
            let r = (len - t) as f64 + if success { 0.0 } else { c_fail };
            (1.0 - r / t_max).clamp(0.0, 1.0)
        })
        .collect()
}

/// A contact sheet of every `every`-th frame of `ep` (0: about 24 tiles) with stage, error
/// and intervention captions.
pub fn episode_sheet(
    ep: &valuerl_core::Episode,
    fps: u32,
    every: usize,
) -> valuerl_plot::ContactSheet {
    let n = ep.frames.len();
    let every = if every == 0 {
        n.div_ceil(24).max(1)
    } else {
        every
    };
    let names = &ep.meta.stage_names;
    let mut tiles = Vec::new();
    let mut idx: Vec<usize> = (0..n).step_by(every).collect();
    if n > 0 && idx.last() != Some(&(n - 1)) {
        idx.push(n - 1);
    }
    for t in idx {
        let f = &ep.frames[t];
        let stage = names
            .get(f.stage)
            .cloned()
            .unwrap_or_else(|| format!("stage {}", f.stage));
        let mut caption = vec![
            format!("t={t} ({:.1}s)", t as f64 / fps.max(1) as f64),
            stage,
        ];
        if f.is_error {
            let kind = ep
                .meta
                .error_segments
                .iter()
                .find(|s| s.start <= t && t < s.end)
                .map(|s| s.kind.clone())
                .unwrap_or_default();
            caption.push(format!("ERROR {kind}"));
        }
        if f.intervention {
            caption.push("HUMAN".into());
        }
        let highlight = if f.is_error {
            Some(valuerl_plot::Rgb::RED)
        } else if f.intervention {
            Some(valuerl_plot::Rgb::ORANGE)
        } else {
            None
        };
        let images = f
            .images
            .iter()
            .map(|im| valuerl_plot::FrameImage {
                width: im.width,
                height: im.height,
                rgb: im.rgb.clone(),
            })
            .collect();
        tiles.push(valuerl_plot::Tile {
            images,
            caption,
            highlight,
        });
    }
    let outcome = if ep.meta.success {
        "success"
    } else {
        "failure"
    };
    let title = format!(
        "{} episode {} ({}, {}, {} frames)",
        ep.meta.task,
        ep.meta.episode_index,
        ep.meta
            .operator
            .clone()
            .unwrap_or_else(|| "unknown operator".into()),
        outcome,
        n
    );
    let mut sheet = valuerl_plot::ContactSheet::new(title, 4, tiles);
    sheet.highlight_legend = vec![
        (valuerl_plot::Rgb::RED, "error segment".into()),
        (valuerl_plot::Rgb::ORANGE, "human intervention".into()),
    ];
    sheet
}

//! The study's configuration (`configs/*.toml`): typed, parsed and checked once, before any
//! stage runs. Tasks, policy variants and online variants are the crates' own enums; the
//! history ablation's variants are [`History`]; the operator mix is parsed into
//! [`OperatorMix`] and kept with its text (which names the data in reports and fingerprints).

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;
use valuerl_core::OperatorProfile;
use valuerl_online::OnlineVariant;
use valuerl_policy::Variant;
use valuerl_sim::task::{OperatorMix, Task};
use valuerl_value::HistoryMode;

/// The study's configuration; every field documented, defaults = `quick`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StudyConfig {
    /// Run seed: every random draw of every stage derives from it.
    pub seed: u64,
    /// Tasks (chip-insertion, block-disassembly).
    pub tasks: Vec<Task>,
    /// Demonstration episodes per dataset size (offline scaling); the largest trains the
    /// value estimators.
    pub episodes: Vec<usize>,
    /// Operator mix of the demonstrations.
    pub mix: Mix,
    /// Chip insertion's arm tracking error while the demonstrations are recorded (`None`: the
    /// task's own, 0.1). A larger one gives DART-style perturbed demonstrations (Laskey et al.
    /// 2017): the operators' commands are recorded while the executed motion strays, so the
    /// data cover the states a learned policy drifts into and show the way back. Evaluation and
    /// the online rounds always run the task's own dynamics.
    pub demo_actuation_noise: Option<f32>,
    /// Value-estimator preset (`tiny`, `short-history`, ...); the history mode is set per variant.
    pub value_preset: String,
    /// Value training steps.
    pub value_steps: u64,
    /// T_max (frames) of value targets and metrics (sim episodes are hundreds of frames).
    pub t_max: f64,
    /// C_fail (frames).
    pub c_fail: f64,
    /// History variants of the ablation: `none`, `short` and `long`, the paper's 5-frame and
    /// 30-frame visual histories (Table 1), as `stack:k` (the last k frames) with k set by
    /// `history_timing`. The released code's single frame 5 back is the value preset
    /// `reference-code`.
    pub histories: Vec<History>,
    /// How the paper's 5- and 30-frame histories (frames at 30 Hz) map to the dataset's
    /// frames: `paper-time` spans the same time (0.17 s and 1 s: 2 and 10 frames at 10 Hz),
    /// `consecutive` takes 5 and 30 frames at the dataset's rate (0.5 s and 3 s at 10 Hz).
    pub history_timing: HistoryTiming,
    /// Held-out episodes on which the reliability metrics and the label separation are
    /// scored: a dataset of the same task and mix generated with its own seed (never trained
    /// on; its layouts share no seed with the training data). 0 scores the largest training
    /// dataset instead.
    pub value_eval_episodes: usize,
    /// An image-only value preset trained with the short history and scored beside the
    /// study's estimators on the held-out episodes (the paper's estimator is image-only,
    /// the study's may also read the low-dimensional observation); `None`: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value_image_only_preset: Option<String>,
    /// Policy preset (`tiny`, `low-dim`, `paper`).
    pub policy_preset: String,
    /// Policy training steps (BC, and every variant when `guided_policy_steps` is unset).
    pub policy_steps: u64,
    /// Training steps of the quality-conditioned variants (every variant but BC), where they
    /// should differ from `policy_steps`. Unset in the default study: with the `tiny` preset's
    /// `model.quality_picks_mode` VG-Strict trains as reliably as BC at BC's 20000 steps (six
    /// seeds 69-78% on the default study's labels), while without it, it needed 30000 (seven
    /// seeds 24-57%; docs/policy.md). Left out of a config file (unlike the other fields,
    /// which take `quick`'s values): `policy_steps` for every variant.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub guided_policy_steps: Option<u64>,
    /// Training seeds per policy (replicates; default 1, each policy being the `tiny` preset's
    /// ensemble of three networks): replicate `k` trains with `seed + k` (its
    /// directory gets a `-s{k}` suffix from `k = 1` on), every replicate is evaluated on the
    /// same layouts and the report pools them, its intervals then covering the seeds' spread
    /// as well as the evaluation's (see `pool.rs`). The online runs start from VG-Strict's
    /// replicates (`online_seeds`).
    pub policy_seeds: usize,
    /// Policy variants (bc, vg-soft, vg-strict, vg-nh, vg-lh), trained at the largest data
    /// size (Table 1's downstream column and the offline comparison read them there).
    pub variants: Vec<Variant>,
    /// The variants also trained at the smaller data sizes (Figure 5's scaling curves), a
    /// subset of `variants`; left out of a config file (unlike the other fields, which take
    /// `quick`'s values): every variant at every size.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scaling_variants: Option<Vec<Variant>>,
    /// Evaluation episodes per policy.
    pub eval_episodes: usize,
    /// Online variants (online-strict, online-soft, online-nh, dagger); empty skips stage 4.
    pub online_variants: Vec<OnlineVariant>,
    /// Online rounds per variant (paper: 3).
    pub online_rounds: usize,
    /// Rollouts per round (paper: 500 on the real robot).
    pub online_rollouts: usize,
    /// Skill of the scripted human who corrects the online rollouts: `average` (hesitation and
    /// careless attempts in the corrections, the suboptimal behaviour the paper blames for
    /// DAgger's collapse), `expert` or `novice`.
    pub online_human: OperatorProfile,
    /// Adapter (or DAgger retraining) gradient steps per round (paper: at most 900).
    pub online_steps: u64,
    /// Value fine-tuning steps per round.
    pub online_value_steps: u64,
    /// Online runs per variant (replicates): replicate `k` starts from VG-Strict's replicate
    /// `k` modulo `policy_seeds` with seed `seed + k` (directory suffix `-s{k}` from `k = 1`
    /// on); the report pools them per round as it pools the offline policies.
    pub online_seeds: usize,
}

impl Default for StudyConfig {
    fn default() -> Self {
        StudyConfig {
            seed: 0,
            tasks: vec![Task::ChipInsertion],
            episodes: vec![100, 400],
            mix: Mix::parse("expert=0.4,average=0.4,novice=0.2").unwrap_or_else(|_| Mix::default()),
            demo_actuation_noise: Some(0.6),
            value_preset: "sim".into(),
            value_steps: 3000,
            t_max: 1000.0,
            c_fail: 500.0,
            histories: vec![History::None, History::Short, History::Long],
            history_timing: HistoryTiming::PaperTime,
            value_eval_episodes: 100,
            value_image_only_preset: Some("sim-image-only".into()),
            policy_preset: "tiny".into(),
            policy_steps: 20000,
            guided_policy_steps: None,
            policy_seeds: 1,
            variants: vec![
                Variant::Bc,
                Variant::VgSoft,
                Variant::VgStrict,
                Variant::VgNh,
                Variant::VgLh,
            ],
            scaling_variants: Some(vec![Variant::Bc, Variant::VgStrict]),
            eval_episodes: 400,
            online_variants: OnlineVariant::ALL.to_vec(),
            online_rounds: 2,
            online_rollouts: 20,
            online_human: OperatorProfile::Average,
            online_steps: 600,
            online_value_steps: 200,
            online_seeds: 2,
        }
    }
}

/// An operator mix as written in the config (`expert=0.4,average=0.4,novice=0.2`) and parsed.
#[derive(Debug, Clone, PartialEq)]
pub struct Mix {
    /// The text, as written (it names the data in reports and unit fingerprints).
    pub text: String,
    /// The parsed fractions.
    pub mix: OperatorMix,
}

impl Mix {
    /// Parse `text`.
    pub fn parse(text: &str) -> Result<Self> {
        let mix = text
            .parse::<OperatorMix>()
            .map_err(|e| anyhow::anyhow!("mix: {e}"))?;
        Ok(Mix {
            text: text.to_string(),
            mix,
        })
    }
}

impl Default for Mix {
    fn default() -> Self {
        Mix {
            text: "expert=0.2,average=0.5,novice=0.3".into(),
            mix: OperatorMix::default(),
        }
    }
}

impl std::fmt::Display for Mix {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.text)
    }
}

impl Serialize for Mix {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(&self.text)
    }
}

impl<'de> Deserialize<'de> for Mix {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        Mix::parse(&text).map_err(serde::de::Error::custom)
    }
}

/// How the paper's 5- and 30-frame histories map to a dataset's frames (`history_timing`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HistoryTiming {
    /// The same time span as the paper's frames at 30 Hz (5 frames = 0.17 s, 30 = 1 s),
    /// converted with the dataset's fps.
    PaperTime,
    /// 5 and 30 consecutive frames at the dataset's own rate.
    Consecutive,
}

/// A variant of the history ablation (paper Table 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum History {
    /// No visual history.
    None,
    /// The paper's 5-frame history.
    Short,
    /// The paper's 30-frame history.
    Long,
}

impl History {
    /// Every history variant, in the ablation's order.
    pub const ALL: [History; 3] = [History::None, History::Short, History::Long];

    /// The config and directory name.
    pub fn name(self) -> &'static str {
        match self {
            History::None => "none",
            History::Short => "short",
            History::Long => "long",
        }
    }

    /// The paper's frames at 30 Hz.
    fn paper_frames(self) -> usize {
        match self {
            History::None => 0,
            History::Short => 5,
            History::Long => 30,
        }
    }

    /// The history mode on a dataset at `fps`: none, or the last k frames.
    pub fn mode(self, timing: HistoryTiming, fps: u32) -> Result<HistoryMode> {
        if self == History::None {
            return Ok(HistoryMode::None);
        }
        let k = match timing {
            HistoryTiming::Consecutive => self.paper_frames(),
            HistoryTiming::PaperTime => {
                let rate = valuerl_core::time::Fps::new(f64::from(fps))
                    .with_context(|| format!("fps {fps}"))?;
                valuerl_core::time::frames_at(self.paper_frames(), rate)
            }
        };
        Ok(HistoryMode::Stack(k))
    }
}

impl std::fmt::Display for History {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A value estimator the study trains: one per history, and the image-only reference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Estimator {
    /// The study's value preset with this history.
    History(History),
    /// The image-only preset with the short history (`value_image_only_preset`).
    ImageOnly,
}

/// The image-only reference estimator's name among the histories (trained with `short`).
pub const IMAGE_ONLY: &str = "short-image-only";

impl Estimator {
    /// The directory and report name.
    pub fn name(self) -> &'static str {
        match self {
            Estimator::History(h) => h.name(),
            Estimator::ImageOnly => IMAGE_ONLY,
        }
    }

    /// The history it is trained with.
    pub fn history(self) -> History {
        match self {
            Estimator::History(h) => h,
            Estimator::ImageOnly => History::Short,
        }
    }
}

impl std::fmt::Display for Estimator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What a policy variant trains on: the history of the estimator that labelled its data and
/// the label column it reads. The one place that knows it (the stages and the report ask).
pub fn policy_data(v: Variant) -> (History, &'static str) {
    match v {
        Variant::Bc | Variant::VgStrict => (History::Short, "quality"),
        Variant::VgSoft => (History::Short, "quality_soft"),
        Variant::VgNh => (History::None, "quality"),
        Variant::VgLh => (History::Long, "quality"),
    }
}

/// The quality-conditioned policy trained on strict labels from estimator `h` (Table 1's
/// downstream column).
pub fn strict_policy_of(h: History) -> Option<Variant> {
    Variant::ALL
        .into_iter()
        .find(|&v| v.quality_conditioned() && policy_data(v) == (h, "quality"))
}

/// The value estimator an online variant fine-tunes and labels with (none for DAgger).
pub fn online_estimator(v: OnlineVariant) -> Option<History> {
    match v {
        OnlineVariant::OnlineStrict | OnlineVariant::OnlineSoft => Some(History::Short),
        OnlineVariant::OnlineNh => Some(History::None),
        OnlineVariant::Dagger => None,
    }
}

impl StudyConfig {
    /// The value estimators trained: every history, then the image-only reference.
    pub fn value_estimators(&self) -> Vec<Estimator> {
        let mut v: Vec<Estimator> = self
            .histories
            .iter()
            .map(|&h| Estimator::History(h))
            .collect();
        if self.value_image_only_preset.is_some() {
            v.push(Estimator::ImageOnly);
        }
        v
    }

    /// The value preset of estimator `e`.
    pub fn value_preset_of(&self, e: Estimator) -> &str {
        match (&self.value_image_only_preset, e) {
            (Some(p), Estimator::ImageOnly) => p,
            _ => &self.value_preset,
        }
    }

    /// The seeds of `n` replicates: replicate `k` runs with `seed + k`.
    pub fn replicate_seeds(&self, n: usize) -> Vec<u64> {
        (0..n as u64).map(|k| self.seed.wrapping_add(k)).collect()
    }

    /// The largest dataset size (it trains the value estimators).
    pub fn largest(&self) -> usize {
        self.episodes.iter().copied().max().unwrap_or(0)
    }

    /// The training steps of variant `v`: `guided_policy_steps` for a quality-conditioned
    /// variant where it is set, `policy_steps` otherwise.
    pub fn policy_steps_of(&self, v: Variant) -> u64 {
        match self.guided_policy_steps {
            Some(n) if v.quality_conditioned() => n,
            _ => self.policy_steps,
        }
    }

    /// Whether variant `v` is trained at `n` episodes.
    pub fn trains(&self, v: Variant, n: usize) -> bool {
        n == self.largest()
            || self
                .scaling_variants
                .as_ref()
                .is_none_or(|s| s.contains(&v))
    }

    /// The task names, as the report lists them.
    pub fn task_names(&self) -> Vec<&'static str> {
        self.tasks.iter().map(|t| t.name()).collect()
    }

    /// Every name, list and size checked, so a typo fails in a second rather than after an
    /// hour of training: each list non-empty where it must be and free of duplicates (two
    /// entries would share one unit directory), each preset known, each count at least 1,
    /// each variant's estimator trained.
    pub fn validate(&self) -> Result<()> {
        if self.episodes.is_empty() || self.tasks.is_empty() || self.histories.is_empty() {
            bail!("tasks, episodes and histories must not be empty");
        }
        if self.policy_seeds == 0 {
            bail!("policy_seeds must be at least 1");
        }
        if self.online_seeds == 0 {
            bail!("online_seeds must be at least 1");
        }
        if let Some(bad) = self
            .scaling_variants
            .iter()
            .flatten()
            .find(|v| !self.variants.contains(v))
        {
            bail!(
                "scaling_variants names {:?}, which is not in variants",
                bad.name()
            );
        }
        unique("tasks", &self.tasks)?;
        unique("episodes", &self.episodes)?;
        unique("histories", &self.histories)?;
        unique("variants", &self.variants)?;
        unique(
            "scaling_variants",
            self.scaling_variants.as_deref().unwrap_or_default(),
        )?;
        unique("online_variants", &self.online_variants)?;
        valuerl_value::ValueConfig::preset(&self.value_preset)
            .map_err(|e| anyhow::anyhow!("value_preset: {e}"))?;
        if let Some(p) = &self.value_image_only_preset {
            valuerl_value::ValueConfig::preset(p)
                .map_err(|e| anyhow::anyhow!("value_image_only_preset: {e}"))?;
        }
        valuerl_policy::PolicyConfig::preset(&self.policy_preset)
            .map_err(|e| anyhow::anyhow!("policy_preset: {e}"))?;
        self.check_sizes()?;
        if self.online_human == OperatorProfile::Policy {
            bail!("online_human: must be a human profile: expert, average or novice");
        }
        self.check_estimators_exist()
    }

    fn check_sizes(&self) -> Result<()> {
        let mut sizes = vec![
            ("value_steps", self.value_steps as usize),
            ("value_eval_episodes", self.value_eval_episodes),
            ("policy_steps", self.policy_steps as usize),
            (
                "guided_policy_steps",
                self.guided_policy_steps.unwrap_or(self.policy_steps) as usize,
            ),
            ("eval_episodes", self.eval_episodes),
        ];
        sizes.extend(self.episodes.iter().map(|&n| ("episodes", n)));
        if !self.online_variants.is_empty() {
            sizes.extend([
                ("online_rounds", self.online_rounds),
                ("online_rollouts", self.online_rollouts),
                ("online_steps", self.online_steps as usize),
            ]);
        }
        if let Some((field, _)) = sizes.iter().find(|(_, n)| *n == 0) {
            bail!("{field}: must be at least 1");
        }
        if !(self.t_max.is_finite()
            && self.t_max > 0.0
            && self.c_fail.is_finite()
            && self.c_fail >= 0.0)
        {
            bail!(
                "t_max {} / c_fail {}: t_max must be above 0 and c_fail at least 0",
                self.t_max,
                self.c_fail
            );
        }
        Ok(())
    }

    /// Each policy and online variant needs its estimator among `histories`, and the online
    /// runs start from VG-Strict.
    fn check_estimators_exist(&self) -> Result<()> {
        for &v in &self.variants {
            let (h, _) = policy_data(v);
            if !self.histories.contains(&h) {
                bail!(
                    "variant {v} needs the {:?} history variant in `histories`",
                    h.name()
                );
            }
        }
        for &v in &self.online_variants {
            if let Some(h) = online_estimator(v) {
                if !self.histories.contains(&h) {
                    bail!(
                        "online variant {} needs the {:?} history variant",
                        v.name(),
                        h.name()
                    );
                }
            }
        }
        if !self.online_variants.is_empty() && !self.variants.contains(&Variant::VgStrict) {
            bail!("online_variants need the vg-strict policy variant");
        }
        if !self.online_variants.is_empty() && !self.histories.contains(&History::Short) {
            bail!("online_variants need the \"short\" history variant (their offline data)");
        }
        Ok(())
    }
}

fn unique<T: PartialEq + std::fmt::Debug>(field: &str, v: &[T]) -> Result<()> {
    for (i, x) in v.iter().enumerate() {
        if v[..i].contains(x) {
            bail!("{field}: {x:?} is listed twice");
        }
    }
    Ok(())
}

/// Read a study config (TOML) and check it; `None` gives the built-in default
/// (`configs/quick.toml`, compiled in).
pub fn read_config(path: Option<&Path>) -> Result<StudyConfig> {
    let (text, name) = match path {
        None => (
            include_str!("../../../../configs/quick.toml").to_string(),
            "built-in configs/quick.toml".to_string(),
        ),
        Some(p) => (
            std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?,
            p.display().to_string(),
        ),
    };
    let cfg: StudyConfig = toml::from_str(&text).with_context(|| name.clone())?;
    cfg.validate().with_context(|| name)?;
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::study::plan::heldout_seed;

    /// The held-out set's layouts share no seed with any training dataset's (the largest
    /// holds every smaller one: episodes are functions of the run seed and their index).
    #[test]
    fn heldout_layouts_share_no_seed_with_the_training_data() {
        let cfg = StudyConfig::default();
        let n = cfg.largest() as u64;
        let task = "chip-insertion";
        let train: std::collections::HashSet<u64> = (0..n)
            .map(|i| valuerl_core::rng::episode_seeds(cfg.seed, task, i).layout)
            .collect();
        assert_ne!(heldout_seed(cfg.seed), cfg.seed);
        for i in 0..cfg.value_eval_episodes as u64 {
            let s = valuerl_core::rng::episode_seeds(heldout_seed(cfg.seed), task, i);
            assert!(!train.contains(&s.layout), "held-out episode {i}");
        }
    }

    /// Every shipped config parses and validates; the online human is an average operator
    /// unless a config says otherwise.
    #[test]
    fn every_shipped_config_reads() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                let cfg =
                    read_config(Some(&p)).unwrap_or_else(|e| panic!("{}: {e:#}", p.display()));
                assert_eq!(
                    cfg.online_human,
                    OperatorProfile::Average,
                    "{}",
                    p.display()
                );
                n += 1;
            }
        }
        assert!(n >= 4, "{n} configs");
        let e = toml::from_str::<StudyConfig>("online_human = \"policy\"")
            .unwrap()
            .validate()
            .unwrap_err();
        assert!(e.to_string().contains("online_human"), "{e}");
    }

    /// The paper's histories: 5 and 30 frames at 30 Hz span 2 and 10 frames at 10 Hz, or
    /// 5 and 30 consecutive frames.
    #[test]
    fn history_modes_follow_the_timing() {
        let h = |h: History, t| h.mode(t, 10).unwrap().to_string();
        assert_eq!(h(History::None, HistoryTiming::PaperTime), "none");
        assert_eq!(h(History::Short, HistoryTiming::PaperTime), "stack:2");
        assert_eq!(h(History::Long, HistoryTiming::PaperTime), "stack:10");
        assert_eq!(h(History::Short, HistoryTiming::Consecutive), "stack:5");
        assert_eq!(h(History::Long, HistoryTiming::Consecutive), "stack:30");
        assert_eq!(
            History::Long
                .mode(HistoryTiming::PaperTime, 30)
                .unwrap()
                .to_string(),
            "stack:30"
        );
    }

    /// Each policy variant's data, each history's downstream policy and each online
    /// variant's estimator come from the one table ([`policy_data`]).
    #[test]
    fn variants_know_their_estimator_and_labels() {
        assert_eq!(
            policy_data(Variant::VgSoft),
            (History::Short, "quality_soft")
        );
        assert_eq!(strict_policy_of(History::Short), Some(Variant::VgStrict));
        assert_eq!(strict_policy_of(History::None), Some(Variant::VgNh));
        assert_eq!(strict_policy_of(History::Long), Some(Variant::VgLh));
        assert_eq!(online_estimator(OnlineVariant::Dagger), None);
    }

    fn read(text: &str) -> Result<StudyConfig> {
        let p = std::env::temp_dir().join(format!(
            "valuerl-study-{}-{}.toml",
            std::process::id(),
            valuerl_core::rng::fnv1a(text)
        ));
        std::fs::write(&p, text).unwrap();
        let r = read_config(Some(&p));
        let _ = std::fs::remove_file(&p);
        r
    }

    #[test]
    fn built_in_default_is_configs_quick_and_every_preset_parses() {
        assert_eq!(read_config(None).unwrap(), StudyConfig::default());
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        for name in ["smoke", "quick", "paper"] {
            let c = read_config(Some(&dir.join(format!("{name}.toml")))).unwrap();
            assert!(!c.episodes.is_empty(), "{name}");
        }
        // The resolved config written into a run reads back the same.
        let cfg = StudyConfig::default();
        let back: StudyConfig = toml::from_str(&toml::to_string(&cfg).unwrap()).unwrap();
        assert_eq!(back, cfg);
    }

    /// The default trains every variant `policy_steps`; a config that sets
    /// `guided_policy_steps` trains the value-guided variants that many instead.
    #[test]
    fn guided_variants_train_their_own_steps() {
        let quick = StudyConfig::default();
        assert_eq!(quick.guided_policy_steps, None);
        for v in Variant::ALL {
            assert_eq!(quick.policy_steps_of(v), 20000, "{v}");
        }
        let plain = read("policy_steps = 50\n").unwrap();
        assert_eq!(plain.guided_policy_steps, None);
        for v in Variant::ALL {
            assert_eq!(plain.policy_steps_of(v), 50, "{v}");
        }
        let both = read("policy_steps = 50\nguided_policy_steps = 70\n").unwrap();
        assert_eq!(both.policy_steps_of(Variant::Bc), 50);
        assert_eq!(both.policy_steps_of(Variant::VgNh), 70);
    }

    /// Every mistake is refused before anything runs, naming the field.
    #[test]
    fn bad_configs_are_refused_naming_the_field() {
        for (text, field) in [
            (
                "variants = [\"bc\"]\nscaling_variants = [\"vg-strict\"]\n",
                "scaling_variants",
            ),
            ("policy_seeds = 0\n", "policy_seeds"),
            (
                "tasks = [\"chip-insertion\", \"chip-insertion\"]\n",
                "tasks",
            ),
            ("variants = [\"vg-fancy\"]\n", "vg-fancy"),
            ("histories = [\"medium\"]\n", "medium"),
            ("mix = \"expert=x\"\n", "mix"),
            ("histories = [\"none\"]\n", "variant"),
            ("eval_episodes = 0\n", "eval_episodes"),
            ("guided_policy_steps = 0\n", "guided_policy_steps"),
            ("value_preset = \"huge\"\n", "value_preset"),
        ] {
            let err = format!("{:#}", read(text).unwrap_err());
            assert!(err.contains(field), "{text}: {err}");
        }
    }
}

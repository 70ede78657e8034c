//! Labelling configuration: the look-ahead `D`, the time normaliser `T_max`, the thresholding
//! rule, the human-intervention overrides and the run-length downgrade, plus the named presets.
//!
//! The presets hold the paper's and the release's windows in frames at 30 Hz
//! ([`REFERENCE_FPS`](valuerl_core::time::REFERENCE_FPS)); [`QualityConfig::at_fps`] and
//! [`Preset::config_at`] convert them to the frames of a dataset recorded at another rate.

use crate::QualityError;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;
use valuerl_core::time::{frames_at, Fps};

/// Default time normaliser `T_max` in frames (appendix A: values are `1 - r / T_max`).
pub const DEFAULT_T_MAX: f64 = 5000.0;

/// How `delta_v` / the score are turned into labels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum Rule {
    /// The paper's rule (section 3.1, "Action Quality Indicator"): High if
    /// `delta_v >= delta_plus`, Low if `delta_v <= -delta_minus`, else Medium. The paper
    /// gives no values for the margins.
    Margins {
        /// Positive margin `delta_+` in value units.
        delta_plus: f64,
        /// Negative margin `delta_-` in value units (Low if `delta_v <= -delta_minus`).
        delta_minus: f64,
    },
    /// A global rank of the score `A` over all frames of all episodes (section 5.1's
    /// "top 30% / top 50% of samples", and the released code).
    Percentile(PercentileRule),
}

impl Default for Rule {
    fn default() -> Self {
        Rule::Percentile(PercentileRule::default())
    }
}

/// Percentile rule. Frames are ranked by score `A` descending; ties are broken by episode
/// position, then frame, ascending (a stable sort), so the labels are deterministic. The first
/// `round(top * N)` frames of that order are the top band, the last `round(bottom * N)` the
/// bottom band, the rest the middle band. High is decided before Low. Defaults: the paper's
/// `strict` preset (top 30%, Low only where the value fell).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PercentileRule {
    /// Fraction of all frames in the top band (High), in `[0, 1]`. Paper: 0.3 strict, 0.5 soft.
    pub top: f64,
    /// A top-band frame is High only if its score is at least this (released code: -10
    /// frames); `None`: every top-band frame is High.
    pub high_min_score: Option<f64>,
    /// Fraction of all frames in the bottom band (Low), in `[0, 1]`. Released code: 0.3;
    /// the paper's presets: 0 (no rank-based Low).
    pub bottom: f64,
    /// A frame that is not High is Low if `delta_v < -fall_margin` (value units). The paper
    /// gives no Low rule for its percentile presets; ours use `Some(0.0)`: Low where the value
    /// fell. `None`: no such rule (released code).
    pub fall_margin: Option<f64>,
    /// A frame that is not High is Low if its score is below this (released code: 0, i.e.
    /// less progress than nominal over the window). This is the released "middle band with
    /// `A < 0`" rule; top-band frames that fail `high_min_score` count as middle band.
    /// `None`: no such rule.
    pub middle_low_below: Option<f64>,
}

impl Default for PercentileRule {
    fn default() -> Self {
        PercentileRule {
            top: 0.3,
            high_min_score: None,
            bottom: 0.0,
            fall_margin: Some(0.0),
            middle_low_below: None,
        }
    }
}

/// Overrides from per-frame human-intervention flags (released code). Applied after the
/// rule: first every pre-intervention window becomes Low, then the intervention frames after
/// the first `skip` become High (so High wins where the two overlap).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct InterventionRule {
    /// The `before` frames preceding the start of an intervention are Low (a window;
    /// released: 30 frames at 30 Hz, 1 s).
    pub before: usize,
    /// The frames of an intervention after its first `skip` are High (a window; released: 20
    /// frames at 30 Hz, 0.67 s).
    pub skip: usize,
}

impl Default for InterventionRule {
    fn default() -> Self {
        InterventionRule {
            before: 30,
            skip: 20,
        }
    }
}

/// Everything that decides the labels. Defaults are the paper's `strict` preset
/// (section 5.1: `D = 20`, top 30% High) with `T_max = 5000` (appendix A).
///
/// The windows are `delta` (`D`), `intervention.before`, `intervention.skip` and `min_run`,
/// all in frames of the episodes labelled. The presets give them at 30 Hz; [`Self::at_fps`]
/// converts them to another frame rate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct QualityConfig {
    /// Look-ahead `D` in frames (a window): `delta_v_t = v_{t+D} - v_t`, `t + D` clamped to
    /// the last frame.
    pub delta: usize,
    /// Time normaliser `T_max` in frames: the score is `A_t = T_max * delta_v_t - D`.
    pub t_max: f64,
    /// The thresholding rule.
    pub rule: Rule,
    /// Human-intervention overrides, applied when flags are given; `None`: ignore the flags.
    pub intervention: Option<InterventionRule>,
    /// Runs of one label shorter than this many frames (a window) are downgraded one level
    /// (High -> Medium, Medium -> Low; released code: 30 frames at 30 Hz, 1 s). 0 or 1: no
    /// downgrade.
    pub min_run: usize,
}

impl Default for QualityConfig {
    fn default() -> Self {
        Preset::Strict.config()
    }
}

impl QualityConfig {
    /// A custom margins configuration (the paper's rule of section 3.1), no overrides.
    pub fn margins(delta: usize, delta_plus: f64, delta_minus: f64) -> Self {
        QualityConfig {
            delta,
            t_max: DEFAULT_T_MAX,
            rule: Rule::Margins {
                delta_plus,
                delta_minus,
            },
            intervention: None,
            min_run: 0,
        }
    }

    /// A custom percentile configuration like the paper's presets: top `top` High, Low where
    /// the value fell, no overrides.
    pub fn percentile(delta: usize, top: f64) -> Self {
        QualityConfig {
            delta,
            t_max: DEFAULT_T_MAX,
            rule: Rule::Percentile(PercentileRule {
                top,
                ..PercentileRule::default()
            }),
            intervention: None,
            min_run: 0,
        }
    }

    /// The same durations at `fps`: the windows `delta`, `intervention.before`,
    /// `intervention.skip` and `min_run`, taken as frames at 30 Hz, become
    /// [`frames_at`]`(n, fps)` (a window of at least one frame keeps at least one; 0 stays 0,
    /// so `min_run` 0 still means no downgrade). The score `A = T_max * delta_v - D` then
    /// uses the converted `D`. Every other field is kept: `t_max` is the value normaliser in
    /// frames of the dataset (shared with the value targets), not a window, and the score
    /// limits of the rule (`high_min_score`, `middle_low_below`) are kept as given. At 30 Hz
    /// the configuration is returned unchanged.
    pub fn at_fps(self, fps: Fps) -> QualityConfig {
        QualityConfig {
            delta: frames_at(self.delta, fps),
            intervention: self.intervention.map(|i| InterventionRule {
                before: frames_at(i.before, fps),
                skip: frames_at(i.skip, fps),
            }),
            min_run: frames_at(self.min_run, fps),
            ..self
        }
    }

    /// Checks every field: `D >= 1`, `T_max` finite and positive, fractions in `[0, 1]`,
    /// margins and score limits finite, margins non-negative.
    pub fn validate(&self) -> Result<(), QualityError> {
        if self.delta == 0 {
            return Err(QualityError::ZeroDelta);
        }
        if !(self.t_max.is_finite() && self.t_max > 0.0) {
            return Err(invalid("t_max", self.t_max, "must be a positive number"));
        }
        match self.rule {
            Rule::Margins {
                delta_plus,
                delta_minus,
            } => {
                non_negative("rule.delta_plus", delta_plus)?;
                non_negative("rule.delta_minus", delta_minus)?;
            }
            Rule::Percentile(p) => {
                fraction("rule.top", p.top)?;
                fraction("rule.bottom", p.bottom)?;
                if let Some(m) = p.fall_margin {
                    non_negative("rule.fall_margin", m)?;
                }
                for (field, v) in [
                    ("rule.high_min_score", p.high_min_score),
                    ("rule.middle_low_below", p.middle_low_below),
                ] {
                    if let Some(v) = v.filter(|v| !v.is_finite()) {
                        return Err(invalid(field, v, "must be a finite number"));
                    }
                }
            }
        }
        Ok(())
    }
}

fn invalid(field: &'static str, v: f64, reason: &'static str) -> QualityError {
    QualityError::InvalidConfig {
        field,
        value: v.to_string(),
        reason,
    }
}

fn fraction(field: &'static str, v: f64) -> Result<(), QualityError> {
    if (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(QualityError::Fraction { field, value: v })
    }
}

fn non_negative(field: &'static str, v: f64) -> Result<(), QualityError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(invalid(field, v, "must be a non-negative number"))
    }
}

/// The named labelling presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// VG-Strict (section 5.1): `D = 20`, top 30% High, Low where the value fell.
    Strict,
    /// VG-Soft (section 5.1): `D = 60`, top 50% High, Low where the value fell.
    Soft,
    /// The released code: `D = 50`; High if in the top 50% and `A >= -10`; Low if in the
    /// bottom 30% or in the middle band with `A < 0`; intervention overrides (30 / 20) and
    /// the run-length downgrade (30 frames).
    ReferenceCode,
}

impl Preset {
    /// Every preset, in the order of the docs.
    pub const ALL: [Preset; 3] = [Preset::Strict, Preset::Soft, Preset::ReferenceCode];

    /// The name used on the command line: `strict`, `soft`, `reference-code`.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Strict => "strict",
            Preset::Soft => "soft",
            Preset::ReferenceCode => "reference-code",
        }
    }

    /// The preset's configuration as the paper and the release give it: windows in frames at
    /// 30 Hz. For a dataset at another rate use [`Preset::config_at`].
    pub fn config(self) -> QualityConfig {
        match self {
            Preset::Strict => QualityConfig::percentile(20, 0.3),
            Preset::Soft => QualityConfig::percentile(60, 0.5),
            Preset::ReferenceCode => QualityConfig {
                delta: 50,
                t_max: DEFAULT_T_MAX,
                rule: Rule::Percentile(PercentileRule {
                    top: 0.5,
                    high_min_score: Some(-10.0),
                    bottom: 0.3,
                    fall_margin: None,
                    middle_low_below: Some(0.0),
                }),
                intervention: Some(InterventionRule::default()),
                min_run: 30,
            },
        }
    }

    /// The preset's configuration for episodes recorded at `fps`: [`Preset::config`] with its
    /// windows converted by [`QualityConfig::at_fps`] (e.g. `strict` at 10 Hz: `D = 7`).
    pub fn config_at(self, fps: Fps) -> QualityConfig {
        self.config().at_fps(fps)
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A preset name that is not one of [`Preset::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown quality preset {0:?} (expected strict, soft or reference-code)")]
pub struct UnknownPreset(pub String);

impl FromStr for Preset {
    type Err = UnknownPreset;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| UnknownPreset(s.to_string()))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn preset_names_round_trip() {
        for p in Preset::ALL {
            assert_eq!(p.to_string().parse::<Preset>(), Ok(p));
            p.config().validate().unwrap();
        }
        assert_eq!("strict".parse(), Ok(Preset::Strict));
        assert_eq!("reference-code".parse(), Ok(Preset::ReferenceCode));
        let e = "huge".parse::<Preset>().unwrap_err();
        assert!(e.to_string().contains("\"huge\""), "{e}");
    }

    #[test]
    fn presets_hold_the_paper_and_release_numbers() {
        let s = Preset::Strict.config();
        assert_eq!((s.delta, s.t_max, s.min_run), (20, 5000.0, 0));
        assert_eq!(s.intervention, None);
        let Rule::Percentile(p) = s.rule else {
            panic!("strict is a percentile rule")
        };
        assert_eq!((p.top, p.bottom, p.fall_margin), (0.3, 0.0, Some(0.0)));
        let Rule::Percentile(p) = Preset::Soft.config().rule else {
            panic!("soft is a percentile rule")
        };
        assert_eq!((Preset::Soft.config().delta, p.top), (60, 0.5));
        let r = Preset::ReferenceCode.config();
        assert_eq!((r.delta, r.min_run), (50, 30));
        assert_eq!(
            r.intervention,
            Some(InterventionRule {
                before: 30,
                skip: 20
            })
        );
        let Rule::Percentile(p) = r.rule else {
            panic!("reference-code is a percentile rule")
        };
        assert_eq!(p.high_min_score, Some(-10.0));
        assert_eq!(p.middle_low_below, Some(0.0));
        assert_eq!((p.top, p.bottom, p.fall_margin), (0.5, 0.3, None));
        assert_eq!(QualityConfig::default(), s);
    }

    fn hz(f: f64) -> Fps {
        Fps::new(f).unwrap()
    }

    #[test]
    fn presets_convert_their_windows_to_10_hz() {
        let f = hz(10.0);
        assert_eq!(Preset::Strict.config_at(f).delta, 7);
        assert_eq!(Preset::Soft.config_at(f).delta, 20);
        let r = Preset::ReferenceCode.config_at(f);
        assert_eq!((r.delta, r.min_run), (17, 10));
        assert_eq!(
            r.intervention,
            Some(InterventionRule {
                before: 10,
                skip: 7
            })
        );
        // Everything that is not a window is kept.
        let c = Preset::ReferenceCode.config();
        assert_eq!((r.t_max, r.rule), (c.t_max, c.rule));
        assert_eq!(Preset::Strict.config_at(f).min_run, 0);
        for p in Preset::ALL {
            p.config_at(f).validate().unwrap();
        }
    }

    #[test]
    fn presets_at_30_hz_are_the_reference() {
        for p in Preset::ALL {
            assert_eq!(p.config_at(Fps::REFERENCE), p.config());
            assert_eq!(p.config_at(hz(30.0)), p.config());
        }
        // A one-frame window never vanishes, 0 stays 0.
        let c = QualityConfig {
            delta: 1,
            intervention: Some(InterventionRule { before: 1, skip: 0 }),
            min_run: 0,
            ..QualityConfig::default()
        }
        .at_fps(hz(10.0));
        assert_eq!((c.delta, c.min_run), (1, 0));
        assert_eq!(
            c.intervention,
            Some(InterventionRule { before: 1, skip: 0 })
        );
    }

    /// Missing fields take the defaults (the strict preset); the rule is tagged by `kind`.
    #[test]
    fn config_serde_fills_defaults() {
        let c: QualityConfig = serde_json::from_str(r#"{"delta": 7}"#).unwrap();
        assert_eq!(c.delta, 7);
        assert_eq!(c.rule, QualityConfig::default().rule);
        let c: QualityConfig = serde_json::from_str(
            r#"{"rule": {"kind": "margins", "delta_plus": 0.01, "delta_minus": 0.02}}"#,
        )
        .unwrap();
        assert_eq!(
            c.rule,
            Rule::Margins {
                delta_plus: 0.01,
                delta_minus: 0.02
            }
        );
        let r = Preset::ReferenceCode.config();
        let back: QualityConfig =
            serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
        assert_eq!(back, r);
    }
}

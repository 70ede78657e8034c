//! Metric parameters: noise tolerance, time normaliser, smoothing and reference line.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::MetricsError;
use valuerl_core::time::{frames_at, odd_window_at, Fps, REFERENCE_FPS};

/// Highest frame rate [`MetricParams::at_fps`] accepts (that of [`Fps::new`]).
const MAX_FPS: f64 = 10_000.0;

/// Default noise tolerance of the bump ratio, in value units: one frame of
/// progress at `T_max = 5000` (1 / 5000 = 0.0002), a frame at 30 Hz (1/30 s of progress);
/// [`MetricParams::at_fps`] converts it to another frame rate.
pub const DEFAULT_EPS_V: f64 = 0.0002;
/// Default time normaliser `T_max` in frames (values are progress in `[0, 1]`,
/// one frame of nominal progress is `1 / T_max`).
pub const DEFAULT_T_MAX: u32 = 5000;
/// Default Savitzky-Golay window length (frames at 30 Hz, odd: 0.7 s).
pub const DEFAULT_SAVGOL_WINDOW: usize = 21;
/// Default Savitzky-Golay polynomial order.
pub const DEFAULT_SAVGOL_ORDER: usize = 3;
/// Default number of frames before an error onset fitted by [`VRef::Extrapolate`] (frames
/// at 30 Hz: 0.67 s).
pub const DEFAULT_EXTRAPOLATE_WINDOW: usize = 20;

/// How the value curve is smoothed into `v~` before error-segment metrics.
///
/// Text form (for the CLI and JSON): `"savgol:WINDOW:ORDER"` (e.g. `"savgol:21:3"`,
/// plain `"savgol"` means 21/3) or `"none"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(into = "String", try_from = "String")]
pub enum Smoothing {
    /// Savitzky-Golay filter as scipy's `savgol_filter(v, window, order, mode="interp")`.
    SavGol {
        /// Window length in frames; odd and greater than `order`.
        window: usize,
        /// Polynomial order.
        order: usize,
    },
    /// No smoothing: `v~ = v`.
    None,
}

impl Default for Smoothing {
    fn default() -> Self {
        Smoothing::SavGol {
            window: DEFAULT_SAVGOL_WINDOW,
            order: DEFAULT_SAVGOL_ORDER,
        }
    }
}

impl Smoothing {
    /// Checks that the window is odd and larger than the order.
    pub fn validate(&self) -> Result<(), MetricsError> {
        match *self {
            Smoothing::None => Ok(()),
            Smoothing::SavGol { window, order } => {
                check_savgol(window, order).map_err(|reason| MetricsError::InvalidParameter {
                    name: "smoothing",
                    reason,
                })
            }
        }
    }
}

/// Largest Savitzky-Golay window (frames): the filter builds a `window x window` weight
/// matrix, so a window from an untrusted config or flag is bounded (8 MB at the limit; the
/// paper's windows are tens of frames).
pub const MAX_SAVGOL_WINDOW: usize = 1001;

pub(crate) fn check_savgol(window: usize, order: usize) -> Result<(), String> {
    if window == 0 || window.is_multiple_of(2) {
        return Err(format!(
            "Savitzky-Golay window must be odd and positive, got {window}"
        ));
    }
    if window > MAX_SAVGOL_WINDOW {
        return Err(format!(
            "Savitzky-Golay window must be at most {MAX_SAVGOL_WINDOW} frames, got {window}"
        ));
    }
    if order >= window {
        return Err(format!(
            "Savitzky-Golay order must be less than the window, got order {order} with window {window}"
        ));
    }
    Ok(())
}

impl fmt::Display for Smoothing {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Smoothing::SavGol { window, order } => write!(f, "savgol:{window}:{order}"),
            Smoothing::None => write!(f, "none"),
        }
    }
}

impl FromStr for Smoothing {
    type Err = MetricsError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = |reason: String| MetricsError::ParseParameter {
            name: "smoothing",
            input: s.to_string(),
            reason,
        };
        let expected =
            "expected \"none\", \"savgol\" or \"savgol:WINDOW:ORDER\" (e.g. \"savgol:21:3\")";
        let t = s.trim().to_ascii_lowercase();
        if t == "none" {
            return Ok(Smoothing::None);
        }
        let mut parts = t.split(':');
        if parts.next() != Some("savgol") {
            return Err(err(expected.to_string()));
        }
        let rest: Vec<&str> = parts.collect();
        let smoothing = match rest.as_slice() {
            [] => Smoothing::default(),
            [w, o] => {
                let window = w.parse::<usize>().map_err(|_| {
                    err(format!(
                        "window {w:?} is not a non-negative integer; {expected}"
                    ))
                })?;
                let order = o.parse::<usize>().map_err(|_| {
                    err(format!(
                        "order {o:?} is not a non-negative integer; {expected}"
                    ))
                })?;
                Smoothing::SavGol { window, order }
            }
            _ => return Err(err(expected.to_string())),
        };
        if let Smoothing::SavGol { window, order } = smoothing {
            check_savgol(window, order).map_err(err)?;
        }
        Ok(smoothing)
    }
}

impl From<Smoothing> for String {
    fn from(s: Smoothing) -> String {
        s.to_string()
    }
}

impl TryFrom<String> for Smoothing {
    type Error = MetricsError;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

/// How the normal-progress reference `v_ref` of an error segment `[start, end)` is built.
///
/// Text form: `"nominal"`, `"extrapolate"` (window 20) or `"extrapolate:W"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(into = "String", try_from = "String")]
pub enum VRef {
    /// Nominal progress from the onset (the default): `v_ref_i = v~_start + (i - start) / T_max`.
    #[default]
    Nominal,
    /// Least-squares line through `(j, v~_j)` for the `window` frames
    /// `j in [max(0, start - window), start)`, evaluated at `i`. With fewer
    /// than two such frames it falls back to [`VRef::Nominal`].
    Extrapolate {
        /// Number of frames before the onset that are fitted (at least 2).
        window: usize,
    },
}

impl fmt::Display for VRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            VRef::Nominal => write!(f, "nominal"),
            VRef::Extrapolate { window } => write!(f, "extrapolate:{window}"),
        }
    }
}

impl FromStr for VRef {
    type Err = MetricsError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = |reason: String| MetricsError::ParseParameter {
            name: "vref",
            input: s.to_string(),
            reason,
        };
        let expected =
            "expected \"nominal\", \"extrapolate\" or \"extrapolate:W\" with W >= 2 frames";
        let t = s.trim().to_ascii_lowercase();
        match t.split_once(':') {
            None if t == "nominal" => Ok(VRef::Nominal),
            None if t == "extrapolate" => Ok(VRef::Extrapolate {
                window: DEFAULT_EXTRAPOLATE_WINDOW,
            }),
            Some(("extrapolate", w)) => {
                let window = w.parse::<usize>().map_err(|_| {
                    err(format!(
                        "window {w:?} is not a non-negative integer; {expected}"
                    ))
                })?;
                if window < 2 {
                    return Err(err(format!(
                        "window must be at least 2 frames to fit a line, got {window}"
                    )));
                }
                Ok(VRef::Extrapolate { window })
            }
            _ => Err(err(expected.to_string())),
        }
    }
}

impl From<VRef> for String {
    fn from(v: VRef) -> String {
        v.to_string()
    }
}

impl TryFrom<String> for VRef {
    type Error = MetricsError;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

/// Parameters of [`crate::compute`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MetricParams {
    /// Noise tolerance `eps_v` of the bump ratio, in value units (default 0.0002).
    pub eps_v: f64,
    /// Time normaliser `T_max` in frames (default 5000): frame-unit metrics
    /// are value-unit metrics times `t_max`, and nominal progress is `1 / t_max` per frame.
    pub t_max: u32,
    /// Smoothing that produces `v~` for the error-segment metrics (default `savgol:21:3`).
    pub smoothing: Smoothing,
    /// Reference line of the error-segment metrics (default `nominal`).
    pub vref: VRef,
}

impl Default for MetricParams {
    fn default() -> Self {
        MetricParams {
            eps_v: DEFAULT_EPS_V,
            t_max: DEFAULT_T_MAX,
            smoothing: Smoothing::default(),
            vref: VRef::default(),
        }
    }
}

impl MetricParams {
    /// Checks every parameter's domain: `eps_v` finite and `>= 0`, `t_max > 0`,
    /// a valid smoothing window and an extrapolation window of at least 2.
    pub fn validate(&self) -> Result<(), MetricsError> {
        if !self.eps_v.is_finite() || self.eps_v < 0.0 {
            return Err(MetricsError::InvalidParameter {
                name: "eps_v",
                reason: format!("must be finite and >= 0, got {}", self.eps_v),
            });
        }
        if self.t_max == 0 {
            return Err(MetricsError::InvalidParameter {
                name: "t_max",
                reason: "must be at least 1 frame".to_string(),
            });
        }
        self.smoothing.validate()?;
        if let VRef::Extrapolate { window } = self.vref {
            if window < 2 {
                return Err(MetricsError::InvalidParameter {
                    name: "vref",
                    reason: format!("extrapolation window must be at least 2 frames, got {window}"),
                });
            }
        }
        Ok(())
    }
}

impl MetricParams {
    /// The same parameters for values recorded at `fps` frames per second, taking `self` as
    /// given at 30 Hz (the paper's and the release's rate): the Savitzky-Golay window becomes
    /// `round(window * fps / 30)`, rounded up to odd and at least the smallest odd number
    /// `>= order + 2` (the order is kept); the [`VRef::Extrapolate`] window becomes
    /// `round(window * fps / 30)`, at least 2; `eps_v`, one frame of progress at 30 Hz (1/30 s),
    /// is scaled by `fps / 30`. `t_max` is the value normaliser in frames of the dataset and is
    /// kept. At 30 Hz the parameters are returned unchanged.
    ///
    /// Errors: `fps` not finite, not positive or above 10 000, or `self` invalid
    /// ([`MetricParams::validate`]).
    pub fn at_fps(self, fps: f64) -> Result<MetricParams, MetricsError> {
        let Some(rate) = Fps::new(fps) else {
            return Err(MetricsError::InvalidParameter {
                name: "fps",
                reason: format!("must be a finite number in (0, {MAX_FPS}], got {fps}"),
            });
        };
        self.validate()?;
        let smoothing = match self.smoothing {
            Smoothing::SavGol { window, order } => Smoothing::SavGol {
                window: odd_window_at(window, rate, order),
                order,
            },
            Smoothing::None => Smoothing::None,
        };
        let vref = match self.vref {
            VRef::Extrapolate { window } => VRef::Extrapolate {
                window: frames_at(window, rate).max(2),
            },
            VRef::Nominal => VRef::Nominal,
        };
        Ok(MetricParams {
            // fps / 30 first, so that 30 Hz multiplies by exactly 1.
            eps_v: self.eps_v * (fps / REFERENCE_FPS),
            t_max: self.t_max,
            smoothing,
            vref,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smoothing_parses_and_round_trips() {
        assert_eq!("none".parse::<Smoothing>().unwrap(), Smoothing::None);
        assert_eq!(
            "savgol:21:3".parse::<Smoothing>().unwrap(),
            Smoothing::SavGol {
                window: 21,
                order: 3
            }
        );
        assert_eq!("savgol".parse::<Smoothing>().unwrap(), Smoothing::default());
        assert_eq!(
            " SavGol:7:2 ".parse::<Smoothing>().unwrap().to_string(),
            "savgol:7:2"
        );
    }

    #[test]
    fn smoothing_rejects_bad_text_with_clear_message() {
        let e = "savgol:20:3".parse::<Smoothing>().unwrap_err().to_string();
        assert!(e.contains("must be odd"), "{e}");
        let e = "savgol:5:5".parse::<Smoothing>().unwrap_err().to_string();
        assert!(e.contains("less than the window"), "{e}");
        // A window from a file or a flag cannot size an unbounded weight matrix.
        let e = "savgol:1000001:3"
            .parse::<Smoothing>()
            .unwrap_err()
            .to_string();
        assert!(e.contains("at most 1001"), "{e}");
        assert!("savgol:1001:3".parse::<Smoothing>().is_ok());
        let e = "gauss:3".parse::<Smoothing>().unwrap_err().to_string();
        assert!(
            e.contains("savgol:WINDOW:ORDER") && e.contains("\"gauss:3\""),
            "{e}"
        );
        let e = "savgol:x:3".parse::<Smoothing>().unwrap_err().to_string();
        assert!(e.contains("window \"x\""), "{e}");
    }

    #[test]
    fn vref_parses() {
        assert_eq!("nominal".parse::<VRef>().unwrap(), VRef::Nominal);
        assert_eq!(
            "extrapolate".parse::<VRef>().unwrap(),
            VRef::Extrapolate { window: 20 }
        );
        assert_eq!(
            "extrapolate:7".parse::<VRef>().unwrap(),
            VRef::Extrapolate { window: 7 }
        );
        assert!("extrapolate:1".parse::<VRef>().is_err());
        assert!("linear".parse::<VRef>().is_err());
        assert!("nominal:3".parse::<VRef>().is_err());
    }

    #[test]
    fn params_json_uses_text_forms_and_defaults() {
        let p: MetricParams =
            serde_json::from_str(r#"{"smoothing": "none", "vref": "extrapolate:5"}"#).unwrap();
        assert_eq!(p.smoothing, Smoothing::None);
        assert_eq!(p.vref, VRef::Extrapolate { window: 5 });
        assert_eq!(p.eps_v, DEFAULT_EPS_V);
        assert_eq!(p.t_max, DEFAULT_T_MAX);
        let s = serde_json::to_string(&MetricParams::default()).unwrap();
        assert!(
            s.contains("\"savgol:21:3\"") && s.contains("\"nominal\""),
            "{s}"
        );
        assert!(serde_json::from_str::<MetricParams>(r#"{"smoothing": "savgol:4:1"}"#).is_err());
    }

    #[test]
    fn params_validate_domains() {
        let mut p = MetricParams::default();
        assert!(p.validate().is_ok());
        p.eps_v = f64::NAN;
        assert!(p.validate().unwrap_err().to_string().contains("eps_v"));
        p = MetricParams {
            t_max: 0,
            ..MetricParams::default()
        };
        assert!(p.validate().unwrap_err().to_string().contains("t_max"));
        p = MetricParams {
            smoothing: Smoothing::SavGol {
                window: 4,
                order: 1,
            },
            ..MetricParams::default()
        };
        assert!(p.validate().unwrap_err().to_string().contains("smoothing"));
    }

    #[test]
    fn params_at_30_hz_are_unchanged() {
        let d = MetricParams::default();
        assert_eq!(d.at_fps(30.0).unwrap(), d);
        let p = MetricParams {
            eps_v: 0.001,
            smoothing: Smoothing::SavGol {
                window: 7,
                order: 2,
            },
            vref: VRef::Extrapolate { window: 20 },
            ..MetricParams::default()
        };
        assert_eq!(p.at_fps(30.0).unwrap(), p);
    }

    #[test]
    fn params_at_10_hz_last_as_long() {
        let p = MetricParams::default().at_fps(10.0).unwrap();
        assert_eq!(
            p.smoothing,
            Smoothing::SavGol {
                window: 7,
                order: 3
            }
        );
        assert!((p.eps_v - 0.0002 / 3.0).abs() < 1e-18, "{}", p.eps_v);
        assert_eq!((p.t_max, p.vref), (DEFAULT_T_MAX, VRef::Nominal));
        p.validate().unwrap();
        let p = MetricParams {
            smoothing: Smoothing::None,
            vref: VRef::Extrapolate { window: 20 },
            ..MetricParams::default()
        };
        let q = p.at_fps(10.0).unwrap();
        assert_eq!(
            (q.smoothing, q.vref),
            (Smoothing::None, VRef::Extrapolate { window: 7 })
        );
        // The extrapolation window keeps the two frames a line needs.
        let q = MetricParams {
            vref: VRef::Extrapolate { window: 2 },
            ..MetricParams::default()
        }
        .at_fps(10.0)
        .unwrap();
        assert_eq!(q.vref, VRef::Extrapolate { window: 2 });
        // A short window keeps order + 2 frames.
        let q = MetricParams {
            smoothing: Smoothing::SavGol {
                window: 5,
                order: 3,
            },
            ..MetricParams::default()
        }
        .at_fps(10.0)
        .unwrap();
        assert_eq!(
            q.smoothing,
            Smoothing::SavGol {
                window: 5,
                order: 3
            }
        );
    }

    #[test]
    fn params_at_fps_refuse_bad_rates_and_bad_params() {
        for bad in [0.0, -10.0, f64::NAN, f64::INFINITY, 20_000.0] {
            let e = MetricParams::default().at_fps(bad).unwrap_err().to_string();
            assert!(e.contains("fps"), "{e}");
        }
        let p = MetricParams {
            eps_v: -1.0,
            ..MetricParams::default()
        };
        assert!(p.at_fps(10.0).unwrap_err().to_string().contains("eps_v"));
    }
}

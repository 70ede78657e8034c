//! Integration tests of the public API: properties, JSON format, validation messages.

// Test helpers outside #[test] functions unwrap too; this whole file is a test binary.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use valuerl_metrics::{
    bump_magnitude, bump_ratio, compute, mor, savgol_filter, voc_pearson, voc_spearman,
    EpisodeValues, MetricParams, MetricsError, MetricsInput, Smoothing, VRef,
};

fn increasing(n: usize) -> Vec<f64> {
    (0..n).map(|t| t as f64 / (n - 1) as f64).collect()
}

#[test]
fn strictly_increasing_curve_is_perfect() {
    let v = increasing(100);
    let b = [0, 20, 45, 70];
    assert_eq!(mor(&v, &b).unwrap(), Some(1.0));
    assert_eq!(bump_ratio(&v, 0.0), Some(0.0));
    assert_eq!(bump_magnitude(&v), Some(0.0));
    assert!((voc_spearman(&v).unwrap() - 1.0).abs() < 1e-12);
    assert!((voc_pearson(&v).unwrap() - 1.0).abs() < 1e-12);
}

#[test]
fn reversed_curve_is_worst() {
    let mut v = increasing(100);
    v.reverse();
    assert_eq!(mor(&v, &[0, 20, 45, 70]).unwrap(), Some(0.0));
    assert!((voc_spearman(&v).unwrap() + 1.0).abs() < 1e-12);
    // every one of the 99 steps drops by 1/99 > eps -> ratio 1, magnitude 1/99
    assert_eq!(bump_ratio(&v, 0.0002), Some(1.0));
    assert!((bump_magnitude(&v).unwrap() - 1.0 / 99.0).abs() < 1e-12);
}

#[test]
fn constant_curve_has_undefined_voc() {
    assert_eq!(voc_spearman(&[0.4; 10]), None);
    assert_eq!(voc_pearson(&[0.4; 10]), None);
}

#[test]
fn savgol_keeps_a_line_and_smooths_noise() {
    let line = increasing(60);
    let y = savgol_filter(&line, 21, 3).unwrap();
    assert!(line.iter().zip(&y).all(|(a, b)| (a - b).abs() < 1e-12));
    // alternating +-0.01 noise on a line: interior residual shrinks a lot
    let noisy: Vec<f64> = line
        .iter()
        .enumerate()
        .map(|(t, v)| v + if t % 2 == 0 { 0.01 } else { -0.01 })
        .collect();
    let s = savgol_filter(&noisy, 21, 3).unwrap();
    let err = (20..40).map(|t| (s[t] - line[t]).abs()).fold(0.0, f64::max);
    assert!(err < 0.002, "{err}");
}

#[test]
fn json_report_has_documented_keys() {
    let text = r#"{"episodes": [
        {"values": [0.0, 0.1, 0.2, 0.3, 0.35, 0.3, 0.5, 0.6, 0.7, 0.8], "success": true,
         "subgoal_boundaries": [0, 4, 7], "error_segments": [[4, 6]], "id": "ep-a"},
        {"values": [0.0, 0.1, 0.1, 0.05], "success": false, "episode_index": 9}
    ]}"#;
    let input = MetricsInput::from_json(text).unwrap();
    let params = MetricParams {
        vref: "extrapolate:3".parse().unwrap(),
        smoothing: "none".parse().unwrap(),
        ..MetricParams::default()
    };
    let r = compute(&input, &params).unwrap();
    let j = serde_json::to_value(&r).unwrap();
    for k in [
        "mor",
        "bump_ratio",
        "bump_magnitude",
        "bump_magnitude_frames",
        "error_sensitivity",
        "error_sensitivity_frames",
        "error_slope",
        "error_slope_frames",
        "voc_spearman",
        "voc_pearson",
        "kendall_tau_outcome",
        "auroc_success",
        "n_episodes",
        "n_error_segments",
        "per_episode",
        "params",
    ] {
        assert!(j.get(k).is_some(), "missing key {k}");
    }
    assert_eq!(j["params"]["vref"], "extrapolate:3");
    assert_eq!(j["per_episode"][0]["id"], "ep-a");
    assert_eq!(j["per_episode"][1]["id"], "episode_index 9");
    assert_eq!(j["per_episode"][1]["n_frames"], 4);
    // Segment [4,6) of ep-a, extrapolating frames 1..4 (v = .1,.2,.3, slope .1, line 0 + .1 i):
    // v_ref = .4, .5 vs v = .35, .3 -> delta .05, .2 -> S .2 (1000 frames at T_max 5000), slope .15.
    let seg = &j["per_episode"][0]["segments"][0];
    assert_eq!(seg["reference"], "extrapolate");
    assert!((seg["error_sensitivity"].as_f64().unwrap() - 0.2).abs() < 1e-12);
    assert!((seg["error_sensitivity_frames"].as_f64().unwrap() - 1000.0).abs() < 1e-9);
    assert!((seg["error_slope"].as_f64().unwrap() - 0.15).abs() < 1e-12);
    // last values .8 (success) vs .05 (failure)
    assert_eq!(r.auroc_success, Some(1.0));
    // the report round-trips through JSON
    let back: valuerl_metrics::MetricsReport = serde_json::from_value(j).unwrap();
    assert_eq!(back, r);
}

fn one(ep: EpisodeValues) -> MetricsInput {
    let mut eps = vec![EpisodeValues::new(vec![0.1, 0.2], true); 3];
    eps.push(ep);
    MetricsInput { episodes: eps }
}

fn err_of(ep: EpisodeValues) -> String {
    let e = compute(&one(ep), &MetricParams::default()).unwrap_err();
    assert!(
        matches!(e, MetricsError::InvalidEpisode { episode: 3, .. }),
        "{e:?}"
    );
    e.to_string()
}

#[test]
fn validation_segment_after_episode() {
    let mut ep = EpisodeValues::new(vec![0.5; 100], false);
    ep.error_segments = vec![[10, 20], [40, 120]];
    assert_eq!(
        err_of(ep),
        "episode 3: field \"error_segments\"[1]: segment [40, 120) ends after the episode (100 frames)"
    );
}

#[test]
fn validation_empty_segment() {
    let mut ep = EpisodeValues::new(vec![0.5; 10], false);
    ep.error_segments = vec![[5, 5]];
    let e = err_of(ep);
    assert!(
        e.starts_with("episode 3: field \"error_segments\"[0]:")
            && e.contains("end must be greater"),
        "{e}"
    );
}

#[test]
fn validation_boundaries_not_increasing() {
    let mut ep = EpisodeValues::new(vec![0.5; 10], true);
    ep.id = Some("ep-x".into());
    ep.subgoal_boundaries = vec![0, 6, 4];
    let e = err_of(ep);
    assert!(
        e.starts_with("episode 3 (\"ep-x\"): field \"subgoal_boundaries\"[2]:"),
        "{e}"
    );
    assert!(e.contains("strictly increasing"), "{e}");
}

#[test]
fn validation_boundary_out_of_range() {
    let mut ep = EpisodeValues::new(vec![0.5; 10], true);
    ep.subgoal_boundaries = vec![0, 12];
    let e = err_of(ep);
    assert!(
        e.starts_with("episode 3: field \"subgoal_boundaries\"[1]:")
            && e.contains("outside the episode (10 frames"),
        "{e}"
    );
}

#[test]
fn validation_non_finite_value() {
    let e = err_of(EpisodeValues::new(vec![0.5, f64::NAN, 0.2], true));
    assert!(
        e.starts_with("episode 3: field \"values\"[1]: is NaN"),
        "{e}"
    );
    let e = err_of(EpisodeValues::new(vec![f64::INFINITY], true));
    assert!(
        e.starts_with("episode 3: field \"values\"[0]: is inf"),
        "{e}"
    );
}

#[test]
fn validation_empty_values() {
    let e = err_of(EpisodeValues::new(vec![], true));
    assert!(
        e.starts_with("episode 3: field \"values\": is empty"),
        "{e}"
    );
}

#[test]
fn validation_subgoal_names_count() {
    let mut ep = EpisodeValues::new(vec![0.5; 10], true);
    ep.subgoal_boundaries = vec![0, 5];
    ep.subgoal_names = vec!["grasp".into()];
    let e = err_of(ep);
    assert!(e.starts_with("episode 3: field \"subgoal_names\":"), "{e}");
}

#[test]
fn validation_empty_episode_list() {
    let e = compute(&MetricsInput::default(), &MetricParams::default()).unwrap_err();
    assert!(matches!(e, MetricsError::NoEpisodes));
    assert!(e.to_string().contains("\"episodes\""));
}

#[test]
fn validation_bad_params() {
    let p = MetricParams {
        smoothing: Smoothing::SavGol {
            window: 8,
            order: 3,
        },
        ..MetricParams::default()
    };
    let e = compute(&one(EpisodeValues::new(vec![0.1], true)), &p)
        .unwrap_err()
        .to_string();
    assert!(e.contains("smoothing") && e.contains("odd"), "{e}");
    let p = MetricParams {
        vref: VRef::Extrapolate { window: 1 },
        ..MetricParams::default()
    };
    assert!(compute(&one(EpisodeValues::new(vec![0.1], true)), &p).is_err());
}

#[test]
fn bad_json_is_an_error_not_a_panic() {
    assert!(MetricsInput::from_json("{\"episodes\": [{\"values\": \"x\"}]}").is_err());
    assert!(MetricsInput::from_json("not json").is_err());
    // negative frame numbers cannot be boundaries
    assert!(MetricsInput::from_json(
        r#"{"episodes": [{"values": [0.1], "success": true, "subgoal_boundaries": [-1]}]}"#
    )
    .is_err());
}

#[test]
fn correlations_match_scipy() {
    // Golden values from scipy 1.17.1:
    //   from scipy import stats
    //   v = [0.12, 0.10, 0.25, 0.25, 0.31, 0.28, 0.40, 0.52, 0.49, 0.61]; t = range(10)
    //   stats.spearmanr(t, v).statistic  -> 0.960490759014502   (ties 0.25, 0.25 get rank 3.5)
    //   stats.pearsonr(t, v).statistic   -> 0.9663609571355579
    //   last = [0.9, 0.35, 0.8, 0.35, 0.1, 0.7, 0.35, 0.2]; succ = [1, 1, 1, 0, 0, 1, 0, 0]
    //   stats.kendalltau(last, succ).statistic -> 0.7 (tau-b)
    //   mannwhitneyu(pos, neg).statistic / 16 -> 0.9375: positives .9, .8, .7 beat all 4
    //   negatives (12), .35 beats .1 and .2 and ties the two .35s (2 + 2·½ = 3) -> 15/16
    let v = [0.12, 0.10, 0.25, 0.25, 0.31, 0.28, 0.40, 0.52, 0.49, 0.61];
    assert!((voc_spearman(&v).unwrap() - 0.960490759014502).abs() < 1e-12);
    assert!((voc_pearson(&v).unwrap() - 0.9663609571355579).abs() < 1e-12);
    let last = [0.9, 0.35, 0.8, 0.35, 0.1, 0.7, 0.35, 0.2];
    let succ = [true, true, true, false, false, true, false, false];
    let y: Vec<f64> = succ.iter().map(|&s| f64::from(u8::from(s))).collect();
    assert!((valuerl_metrics::kendall_tau_b(&last, &y).unwrap() - 0.7).abs() < 1e-12);
    assert!((valuerl_metrics::auroc(&last, &succ).unwrap() - 0.9375).abs() < 1e-12);
}

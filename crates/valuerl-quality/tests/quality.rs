//! The public API end to end on synthetic value curves: an "expert" curve that rises steadily
//! and a "novice" curve with a mistake (the value falls back for a while, then recovers).
//! Every preset must label the fall Low and give the expert a larger High share; the released
//! rule's overrides turn a human intervention High; labels are deterministic.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use valuerl_quality::{histograms_by_key, label, Preset, Quality, QualityConfig, Rule};

/// 300 frames of steady progress, 1.5 frames of nominal progress per frame (T_max 5000).
fn expert() -> Vec<f64> {
    (0..300).map(|t| 1.5 * f64::from(t) / 5000.0).collect()
}

/// 400 frames: nominal progress, except frames 100..200 where the value falls by 2 / 5000
/// per frame (a mistake being made), then nominal progress again.
fn novice() -> Vec<f64> {
    let mut v = Vec::new();
    let mut x = 0.1;
    for t in 0..400 {
        v.push(x);
        x += if (100..200).contains(&t) { -2.0 } else { 1.0 } / 5000.0;
    }
    v
}

#[test]
fn every_preset_favours_the_expert_and_marks_the_mistake_low() {
    let eps = vec![expert(), novice()];
    for preset in Preset::ALL {
        let out = label(&eps, None, &preset.config()).unwrap();
        assert_eq!(out.labels[0].len(), 300);
        assert_eq!(out.labels[1].len(), 400);
        let h = histograms_by_key([
            ("expert", &out.labels[0][..]),
            ("novice", &out.labels[1][..]),
        ]);
        let (e, n) = (h["expert"], h["novice"]);
        assert!(
            e.fraction(Quality::High) > n.fraction(Quality::High),
            "{preset}: {h:?}"
        );
        // Frames whose whole window lies inside the fall: 100 .. 200 - D.
        let d = preset.config().delta;
        for t in 100..200 - d {
            assert_eq!(out.labels[1][t], Quality::Low, "{preset} frame {t}");
        }
        assert_eq!(out, label(&eps, None, &preset.config()).unwrap());
        let json = serde_json::to_value(out.thresholds).unwrap();
        assert!(json["high_score"].is_number(), "{preset}: {json}");
    }
}

/// Released rule: an intervention on novice frames 250..350 is High from frame 270 (skip 20)
/// and the 30 frames before it are Low.
#[test]
fn reference_code_interventions_and_downgrade() {
    let eps = vec![expert(), novice()];
    let mut flags = vec![vec![false; 300], vec![false; 400]];
    flags[1][250..350].fill(true);
    let out = label(&eps, Some(&flags), &Preset::ReferenceCode.config()).unwrap();
    assert!(out.labels[1][220..250].iter().all(|&q| q == Quality::Low));
    assert!(out.labels[1][270..350].iter().all(|&q| q == Quality::High));
    // After the downgrade every run of High is at least 30 frames long (a shorter one became
    // Medium, and nothing is upgraded to High by the downgrade).
    for l in &out.labels {
        let mut s = 0;
        while s < l.len() {
            let mut e = s;
            while e < l.len() && l[e] == l[s] {
                e += 1;
            }
            if l[s] == Quality::High {
                assert!(e - s >= 30, "High run {s}..{e}");
            }
            s = e;
        }
    }
}

/// A custom margins configuration through serde, as a user's config file would give it.
#[test]
fn custom_margins_from_json() {
    let cfg: QualityConfig = serde_json::from_str(
        r#"{"delta": 10, "rule": {"kind": "margins", "delta_plus": 0.002, "delta_minus": 0.001}}"#,
    )
    .unwrap();
    assert!(matches!(cfg.rule, Rule::Margins { .. }));
    let out = label(&[expert(), novice()], None, &cfg).unwrap();
    // Expert: 10 frames * 1.5 / 5000 = 0.003 >= 0.002 -> High until the clamped tail.
    assert!(out.labels[0][..280].iter().all(|&q| q == Quality::High));
    // Novice inside the fall: -0.004 <= -0.001 -> Low; nominal part: 0.002 >= 0.002 -> High
    // (up to rounding, so look at a frame well inside each part).
    assert_eq!(out.labels[1][150], Quality::Low);
    assert_eq!(out.thresholds.high_score.map(f64::round), Some(0.0));
}

//! Fuzzing of the metrics input (`valuerl metrics compute --input FILE` reads it from a user's
//! file): seeded corruptions of a valid input JSON, some bytes at random and some numbers
//! replaced by extreme ones, parsed and, when they parse, scored with the default and the
//! smoothing-off parameters. Nothing may panic; every refusal is an error.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use valuerl_core::rng::mix64;
use valuerl_metrics::{compute, MetricParams, MetricsInput, Smoothing};

/// A valid input: three episodes with subgoals, names and error segments.
fn base() -> String {
    let curve = |n: usize, k: f64| -> String {
        let v: Vec<String> = (0..n)
            .map(|t| format!("{:.4}", (t as f64 / n as f64).powf(k)))
            .collect();
        v.join(", ")
    };
    format!(
        r#"{{"episodes": [
  {{"values": [{}], "success": true, "subgoal_boundaries": [0, 12, 30], "subgoal_names": ["grasp", "lift", "place"], "error_segments": [[14, 20]], "id": "a"}},
  {{"values": [{}], "success": false, "subgoal_boundaries": [0, 25], "episode_index": 7}},
  {{"values": [{}], "success": true}}
]}}"#,
        curve(40, 1.0),
        curve(60, 0.5),
        curve(25, 2.0)
    )
}

/// A seeded stream of numbers (SplitMix-style counter hashing).
struct Draws(u64);

impl Draws {
    fn next(&mut self) -> u64 {
        self.0 += 1;
        mix64(self.0)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// Corruption `case` of `text`: 1-8 bytes overwritten with JSON-ish bytes, or one number
/// replaced by an extreme value.
fn corrupt(text: &str, case: u64) -> Vec<u8> {
    let mut d = Draws(case.wrapping_mul(0x9e37_79b9));
    let mut bytes = text.as_bytes().to_vec();
    if d.below(2) == 0 {
        const ALPHABET: &[u8] = b"0123456789-+.eE[]{},:\" natrufl";
        for _ in 0..1 + d.below(8) {
            let at = d.below(bytes.len());
            bytes[at] = ALPHABET[d.below(ALPHABET.len())];
        }
    } else {
        const EXTREMES: &[&str] = &[
            "1e308",
            "-1e308",
            "1e-320",
            "0",
            "-1",
            "18446744073709551615",
            "4294967296",
            "9007199254740993",
            "NaN",
            "1e999",
        ];
        let starts: Vec<usize> = (1..bytes.len())
            .filter(|&i| bytes[i].is_ascii_digit() && !bytes[i - 1].is_ascii_digit())
            .filter(|&i| bytes[i - 1] != b'.')
            .collect();
        let at = starts[d.below(starts.len())];
        let end = (at..bytes.len())
            .find(|&i| !(bytes[i].is_ascii_digit() || bytes[i] == b'.'))
            .unwrap_or(bytes.len());
        let with = EXTREMES[d.below(EXTREMES.len())].as_bytes();
        bytes.splice(at..end, with.iter().copied());
    }
    bytes
}

#[test]
fn corrupted_metrics_inputs_are_refused_or_scored_never_panic() {
    let text = base();
    let input = MetricsInput::from_json(&text).unwrap();
    let smooth_off = MetricParams {
        smoothing: Smoothing::None,
        ..MetricParams::default()
    };
    assert!(compute(&input, &MetricParams::default()).is_ok());
    let cases = std::env::var("VALUERL_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(600u64);
    let (mut parsed, mut scored, mut refused) = (0, 0, 0);
    for case in 0..cases {
        let bytes = corrupt(&text, case);
        let outcome = std::panic::catch_unwind(|| {
            let Ok(text) = std::str::from_utf8(&bytes) else {
                return (false, 0);
            };
            let Ok(input) = MetricsInput::from_json(text) else {
                return (false, 0);
            };
            let ok = [&MetricParams::default(), &smooth_off]
                .into_iter()
                .filter(|p| match compute(&input, p) {
                    Ok(r) => {
                        // A scored input gives numbers a reader can use.
                        assert!(r.per_episode.len() == input.episodes.len());
                        true
                    }
                    Err(e) => {
                        assert!(!e.to_string().is_empty());
                        false
                    }
                })
                .count();
            (true, ok)
        });
        let Ok((did_parse, ok)) = outcome else {
            panic!(
                "case {case} panicked on:\n{}",
                String::from_utf8_lossy(&bytes)
            );
        };
        if did_parse {
            parsed += 1;
            if ok > 0 {
                scored += 1;
            } else {
                refused += 1;
            }
        } else {
            refused += 1;
        }
    }
    eprintln!("metrics input fuzz: {cases} cases, {parsed} parsed, {scored} scored, {refused} refused, 0 panics");
    assert!(
        scored > 0 && refused > 0,
        "{scored} scored, {refused} refused"
    );
}

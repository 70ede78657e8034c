//! Label counts, overall and grouped by a key such as the operator profile.

use crate::Quality;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Counts of Low / Medium / High labels.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Histogram {
    /// Frames labelled Low (0).
    pub low: usize,
    /// Frames labelled Medium (1).
    pub medium: usize,
    /// Frames labelled High (2).
    pub high: usize,
}

impl Histogram {
    /// Counts of `labels`.
    pub fn of(labels: &[Quality]) -> Histogram {
        let mut h = Histogram::default();
        for &q in labels {
            h.add(q);
        }
        h
    }

    /// Count one label.
    pub fn add(&mut self, q: Quality) {
        match q {
            Quality::Low => self.low += 1,
            Quality::Medium => self.medium += 1,
            Quality::High => self.high += 1,
        }
    }

    /// Add another histogram's counts.
    pub fn merge(&mut self, other: &Histogram) {
        self.low += other.low;
        self.medium += other.medium;
        self.high += other.high;
    }

    /// The count of one label.
    pub fn count(&self, q: Quality) -> usize {
        match q {
            Quality::Low => self.low,
            Quality::Medium => self.medium,
            Quality::High => self.high,
        }
    }

    /// All frames counted.
    pub fn total(&self) -> usize {
        self.low + self.medium + self.high
    }

    /// The fraction of frames with label `q`; `None` when nothing was counted.
    pub fn fraction(&self, q: Quality) -> Option<f64> {
        let n = self.total();
        (n > 0).then(|| self.count(q) as f64 / n as f64)
    }
}

/// Histograms of labelled episodes grouped by a key (e.g. the operator profile), keys sorted.
pub fn histograms_by_key<'a, K: AsRef<str>>(
    groups: impl IntoIterator<Item = (K, &'a [Quality])>,
) -> BTreeMap<String, Histogram> {
    let mut out: BTreeMap<String, Histogram> = BTreeMap::new();
    for (k, labels) in groups {
        out.entry(k.as_ref().to_string())
            .or_default()
            .merge(&Histogram::of(labels));
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use Quality::{High as H, Low as L, Medium as M};

    #[test]
    fn counts_and_groups() {
        let h = Histogram::of(&[H, H, M, L]);
        assert_eq!((h.low, h.medium, h.high, h.total()), (1, 1, 2, 4));
        assert_eq!(h.fraction(H), Some(0.5));
        assert_eq!(Histogram::default().fraction(H), None);
        let a = [H, H];
        let b = [L];
        let c = [M, H];
        let g = histograms_by_key([("novice", &b[..]), ("expert", &a[..]), ("novice", &c[..])]);
        assert_eq!(g.keys().collect::<Vec<_>>(), ["expert", "novice"]);
        assert_eq!(
            g["expert"],
            Histogram {
                low: 0,
                medium: 0,
                high: 2
            }
        );
        assert_eq!(
            g["novice"],
            Histogram {
                low: 1,
                medium: 1,
                high: 1
            }
        );
    }
}

//! Shards of a set of episodes, so that one piece of per-episode work (annotating a dataset,
//! evaluating a policy) can be spread over the tasks of a cluster job array and merged after.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Part `index` of `count` interleaved parts of a list of episodes: it holds the episodes at
/// positions `k` with `k % count == index`, so every part gets about as many early and late
/// (short and long) episodes as the others. Written `index/count`, counting from 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Shard {
    index: usize,
    count: usize,
}

impl Shard {
    /// The most parts a set of episodes is split into.
    pub const MAX_COUNT: usize = 10_000;

    /// Part `index` of `count` (`index < count <= MAX_COUNT`).
    pub fn new(index: usize, count: usize) -> Option<Self> {
        ((1..=Self::MAX_COUNT).contains(&count) && index < count).then_some(Shard { index, count })
    }

    /// The whole set, as one part.
    pub fn all() -> Self {
        Shard { index: 0, count: 1 }
    }

    /// Which part this is (from 0).
    pub fn index(&self) -> usize {
        self.index
    }

    /// How many parts there are.
    pub fn count(&self) -> usize {
        self.count
    }

    /// Whether the episode at position `k` of the list is in this part.
    pub fn contains(&self, k: usize) -> bool {
        k % self.count == self.index
    }

    /// The positions of this part among `n` episodes, in order.
    pub fn positions(&self, n: usize) -> impl Iterator<Item = usize> {
        (self.index..n).step_by(self.count)
    }

    /// Every part of a split into `count`.
    pub fn parts(count: usize) -> impl Iterator<Item = Shard> {
        (0..count).map(move |index| Shard { index, count })
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// Why a shard did not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("shard {given:?}: expected INDEX/COUNT with 0 <= INDEX < COUNT <= {max} (e.g. 0/4)")]
pub struct ShardError {
    given: String,
    max: usize,
}

impl FromStr for Shard {
    type Err = ShardError;

    fn from_str(s: &str) -> Result<Self, ShardError> {
        let err = || ShardError {
            given: s.to_string(),
            max: Shard::MAX_COUNT,
        };
        let (i, n) = s.split_once('/').ok_or_else(err)?;
        let i: usize = i.trim().parse().map_err(|_| err())?;
        let n: usize = n.trim().parse().map_err(|_| err())?;
        Shard::new(i, n).ok_or_else(err)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn parts_cover_every_episode_once() {
        let n = 11;
        let mut seen = vec![0; n];
        for s in Shard::parts(4) {
            for k in s.positions(n) {
                assert!(s.contains(k));
                seen[k] += 1;
            }
        }
        assert_eq!(seen, vec![1; n]);
        assert_eq!(Shard::all().positions(3).collect::<Vec<_>>(), [0, 1, 2]);
    }

    #[test]
    fn shards_parse_and_print_as_index_over_count() {
        let s: Shard = "1/3".parse().unwrap();
        assert_eq!((s.index(), s.count()), (1, 3));
        assert_eq!(s.to_string(), "1/3");
        for bad in ["3/3", "1", "a/2", "0/0", "-1/2", "0/10001", ""] {
            let e = bad.parse::<Shard>().unwrap_err();
            assert!(e.to_string().contains("INDEX/COUNT"), "{bad}: {e}");
        }
    }
}

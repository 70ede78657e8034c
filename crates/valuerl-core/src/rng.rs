//! Seeded random streams.
//!
//! Every random draw in valuerl derives from one run seed. An episode's seeds are a pure
//! function of `(run seed, task name, episode index, stream)`, so episode `i` is the same
//! whichever thread simulates it and however many episodes are generated around it. Streams
//! are separate so that, for example, changing the operator profile of an episode does not
//! move its object layout.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Independent random streams of one episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Stream {
    /// Object layout and world events (slips, tumbles): drawn by the environment.
    Layout,
    /// The scripted teleoperator: noise, pauses, mistakes.
    Operator,
    /// The scripted human intervener of online rollouts.
    Intervener,
    /// Which operator profile records the episode.
    Profile,
    /// A learned policy's sampling noise.
    Policy,
}

impl Stream {
    fn tag(self) -> u64 {
        match self {
            Stream::Layout => 0x4c41_594f_5554,
            Stream::Operator => 0x4f50_4552_4154,
            Stream::Intervener => 0x494e_5445_5256,
            Stream::Profile => 0x5052_4f46_494c,
            Stream::Policy => 0x504f_4c49_4359,
        }
    }
}

/// SplitMix64 finaliser: a bijective 64-bit mixer with good avalanche.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// FNV-1a hash of a string (stable across platforms and Rust versions, unlike `DefaultHasher`).
pub fn fnv1a(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.as_bytes() {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// The seed of one stream of one episode: `mix(mix(mix(run ^ fnv(task)) ^ index) ^ tag)`.
pub fn derive_seed(run_seed: u64, task: &str, episode_index: u64, stream: Stream) -> u64 {
    let a = mix64(run_seed ^ fnv1a(task));
    let b = mix64(a ^ episode_index);
    mix64(b ^ stream.tag())
}

/// All stream seeds of one episode, recorded in the dataset so an episode can be replayed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeSeeds {
    /// Seed of [`Stream::Layout`].
    pub layout: u64,
    /// Seed of [`Stream::Operator`].
    pub operator: u64,
    /// Seed of [`Stream::Intervener`].
    pub intervener: u64,
    /// Seed of [`Stream::Profile`].
    pub profile: u64,
}

/// The seeds of episode `episode_index` of `task` in the run seeded with `run_seed`.
pub fn episode_seeds(run_seed: u64, task: &str, episode_index: u64) -> EpisodeSeeds {
    EpisodeSeeds {
        layout: derive_seed(run_seed, task, episode_index, Stream::Layout),
        operator: derive_seed(run_seed, task, episode_index, Stream::Operator),
        intervener: derive_seed(run_seed, task, episode_index, Stream::Intervener),
        profile: derive_seed(run_seed, task, episode_index, Stream::Profile),
    }
}

/// A fast, portable, seedable generator (ChaCha8) for one stream.
pub fn stream_rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn seeds_are_stable_and_distinct() {
        let a = episode_seeds(7, "chip-insertion", 3);
        let b = episode_seeds(7, "chip-insertion", 3);
        assert_eq!(a, b);
        let others = [
            episode_seeds(8, "chip-insertion", 3),
            episode_seeds(7, "block-disassembly", 3),
            episode_seeds(7, "chip-insertion", 4),
        ];
        for o in others {
            assert_ne!(a.layout, o.layout);
        }
        assert_ne!(a.layout, a.operator);
        assert_ne!(a.operator, a.intervener);
        // FNV-1a of "a" is a published test vector.
        assert_eq!(fnv1a("a"), 0xaf63_dc4c_8601_ec8c);
    }

    #[test]
    fn rng_reproducible() {
        let mut r1 = stream_rng(42);
        let mut r2 = stream_rng(42);
        let x: Vec<u32> = (0..8).map(|_| r1.gen()).collect();
        let y: Vec<u32> = (0..8).map(|_| r2.gen()).collect();
        assert_eq!(x, y);
    }
}

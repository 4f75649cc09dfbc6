//! Deterministic random streams.
//!
//! Every random draw in Pepper comes from a stream derived from
//! `(run seed, agent, episode, purpose)`, never from a global RNG or from thread timing, so a run's
//! results do not depend on how agents are spread over processes or threads.

use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;

/// What a random stream is used for; each purpose gets an independent stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u64)]
pub enum Purpose {
    /// Map generation (initial and volatile replacement maps).
    Map = 1,
    /// Start positions and slippery dynamics of the environment.
    Dynamics = 2,
    /// Candidate action sequences of the planner.
    Planner = 3,
    /// Latent-state samples during imagination and filtering.
    Latent = 4,
    /// Thompson samples of the Dirichlet preferences.
    Thompson = 5,
    /// Random-policy data collection for world-model training.
    Collect = 6,
    /// Minibatch sampling and weight initialisation during training.
    Train = 7,
    /// Anything a test or benchmark needs.
    Misc = 8,
}

/// SplitMix64 finaliser: a bijective mixer with good avalanche.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The 64-bit seed of the stream for `(run_seed, agent, episode, purpose)`.
pub fn stream_seed(run_seed: u64, agent: u64, episode: u64, purpose: Purpose) -> u64 {
    let mut s = mix(run_seed);
    s = mix(s ^ agent);
    s = mix(s ^ episode.rotate_left(17));
    mix(s ^ (purpose as u64).rotate_left(41))
}

/// A fresh random stream for `(run_seed, agent, episode, purpose)`.
pub fn stream(run_seed: u64, agent: u64, episode: u64, purpose: Purpose) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(stream_seed(run_seed, agent, episode, purpose))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: u64 = stream(7, 1, 2, Purpose::Planner).random();
        let b: u64 = stream(7, 1, 2, Purpose::Planner).random();
        assert_eq!(a, b);
        let c: u64 = stream(7, 1, 2, Purpose::Latent).random();
        let d: u64 = stream(7, 2, 2, Purpose::Planner).random();
        let e: u64 = stream(7, 1, 3, Purpose::Planner).random();
        let f: u64 = stream(8, 1, 2, Purpose::Planner).random();
        for x in [c, d, e, f] {
            assert_ne!(a, x);
        }
    }
}

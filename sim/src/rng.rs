//! Seed derivation: one independent ChaCha8 stream per purpose and per robot.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Stream tags, mixed into the scenario seed so streams never coincide.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Stream {
    /// World generation (landmark placement).
    World = 1,
    /// Odometry noise of one robot.
    Odometry = 2,
    /// Landmark sensor noise, detection and clutter of one robot.
    Sensor = 3,
    /// Lidar range noise and dropouts of one robot. A stream of its own, so adding a lidar to
    /// a scenario leaves every other number of the run unchanged.
    Lidar = 4,
}

/// The SplitMix64 finalizer: a bijective, well-mixing map on `u64`.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A seed for `stream` number `index` (robot index, or 0), derived from the scenario seed.
pub(crate) fn stream_seed(seed: u64, stream: Stream, index: u64) -> u64 {
    splitmix64(splitmix64(splitmix64(seed) ^ stream as u64) ^ index)
}

/// A ChaCha8 generator for `stream` number `index`.
pub(crate) fn stream_rng(seed: u64, stream: Stream, index: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(stream_seed(seed, stream, index))
}

/// A uniform sample in `[lo, hi)`; returns `lo` when the interval is empty (never panics).
pub(crate) fn uniform<R: Rng + ?Sized>(rng: &mut R, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

/// A zero-mean normal sample with standard deviation `std` (`std = 0` gives 0).
pub(crate) fn normal<R: Rng + ?Sized>(rng: &mut R, std: f64) -> f64 {
    let z: f64 = rng.sample(StandardNormal);
    std * z
}

#[cfg(test)]
mod tests {
    use super::*;

    const PINNED_SEED: u64 = 10_646_091_845_267_208_524;
    const PINNED_FIRST_U64: u64 = 10_100_497_684_001_680_541;

    #[test]
    fn streams_differ_by_tag_and_index() {
        let a = stream_seed(7, Stream::Odometry, 0);
        assert_ne!(a, stream_seed(7, Stream::Odometry, 1));
        assert_ne!(a, stream_seed(7, Stream::Sensor, 0));
        assert_ne!(stream_seed(7, Stream::Lidar, 0), stream_seed(7, Stream::Sensor, 0));
        assert_ne!(a, stream_seed(8, Stream::Odometry, 0));
        assert_eq!(a, stream_seed(7, Stream::Odometry, 0));
    }

    #[test]
    fn derived_streams_are_pinned() {
        // Integer-only arithmetic: these values must be identical on every machine and stay
        // fixed across releases (changing them changes every shipped scenario's noise).
        assert_eq!(stream_seed(42, Stream::World, 0), PINNED_SEED);
        let mut rng = stream_rng(42, Stream::World, 0);
        assert_eq!(rng.random::<u64>(), PINNED_FIRST_U64);
    }
}

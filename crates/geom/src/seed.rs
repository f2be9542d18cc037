//! Seed mixing shared by everything that must be reproducible whatever the thread or worker
//! order: augmentation (seed, epoch, index), point sampling (seed, id), the synthetic renderer
//! (scene seed, pixel, purpose) and the model's initial weights (seed, component, stage). It
//! lives here, in the crate every other one depends on, so `data` and `model` share one mixer.

/// SplitMix64 finaliser over several words: independent, well-spread seeds per (seed, epoch, index).
pub fn mix(words: &[u64]) -> u64 {
    let mut h = 0x9E37_79B9_7F4A_7C15u64;
    for &w in words {
        h ^= w.wrapping_add(0x9E37_79B9_7F4A_7C15).wrapping_add(h << 6).wrapping_add(h >> 2);
        h = (h ^ (h >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        h = (h ^ (h >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        h ^= h >> 31;
    }
    h
}

/// FNV-1a over the bytes of `text`: a stable hash of a sample id or a config's text (std's
/// hasher is randomised per process).
pub fn hash_str(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

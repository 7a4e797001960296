//! The plan: which shard each episode goes to. Assignment depends only on the episode's stable key and the
//! number of shards, never on thread count, worker count or run order.

use sha2::{Digest, Sha256};

/// Number of shards for `episodes` episodes at about `per_shard` episodes each (at least one shard).
pub fn shard_count(episodes: usize, per_shard: usize) -> usize {
    episodes.div_ceil(per_shard.max(1)).max(1)
}

/// The shard of an episode: its key's SHA-256, read as a number, modulo the shard count.
pub fn shard_of(key: &str, shards: usize) -> usize {
    let digest = Sha256::digest(key.as_bytes());
    let mut first = [0u8; 8];
    first.copy_from_slice(&digest[..8]);
    (u64::from_le_bytes(first) % shards.max(1) as u64) as usize
}

pub fn shard_file(shard: usize, shards: usize) -> String {
    format!("shards/shard-{shard:05}-of-{shards:05}.parquet")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn assignment_is_stable_and_spread() {
        assert_eq!(shard_count(0, 50), 1);
        assert_eq!(shard_count(101, 50), 3);
        let keys: Vec<String> = (0..300).map(|i| format!("task.hdf5#demo_{i}")).collect();
        let counts = keys.iter().fold([0usize; 3], |mut c, k| {
            c[shard_of(k, 3)] += 1;
            c
        });
        assert!(counts.iter().all(|&c| c > 60), "{counts:?}");
        assert_eq!(shard_of("a", 7), shard_of("a", 7));
        assert_eq!(shard_file(1, 12), "shards/shard-00001-of-00012.parquet");
    }
}

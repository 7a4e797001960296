//! SHA-256 helpers: content hashes key the cache, name shards in the manifest, identify sources and weights.

use sha2::{Digest, Sha256};

/// Lower-case hexadecimal of `bytes`.
pub fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write;
    bytes
        .iter()
        .fold(String::with_capacity(2 * bytes.len()), |mut s, b| {
            let _ = write!(s, "{b:02x}");
            s
        })
}

/// SHA-256 of `bytes`, lower-case hexadecimal.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

/// SHA-256 of a file's content, read in blocks (a shard may not fit in memory), lower-case hexadecimal.
pub fn sha256_file_hex(path: &std::path::Path) -> std::io::Result<String> {
    use std::io::Read;
    let mut file = std::fs::File::open(path)?;
    let mut hasher = Sha256::new();
    let mut block = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut block)?;
        if n == 0 {
            return Ok(hex(&hasher.finalize()));
        }
        hasher.update(&block[..n]);
    }
}

/// SHA-256 over a file's length and `samples` evenly spaced blocks of 64 KiB (the whole file when it is
/// shorter than that): an identity for multi-gigabyte weight files that costs a few reads instead of a full
/// pass. Two different fine-tunes of one model differ in nearly every block, so they differ here; a change
/// confined to bytes between the sampled blocks would not be seen.
pub fn sampled_sha256_hex(path: &std::path::Path, samples: u64) -> std::io::Result<String> {
    use std::io::{Read, Seek, SeekFrom};
    const BLOCK: u64 = 64 << 10;
    let mut file = std::fs::File::open(path)?;
    let len = file.metadata()?.len();
    let mut hasher = Sha256::new();
    hasher.update(len.to_le_bytes());
    let samples = samples.max(1);
    if len <= BLOCK * samples {
        let mut bytes = Vec::with_capacity(len as usize);
        file.read_to_end(&mut bytes)?;
        hasher.update(&bytes);
        return Ok(hex(&hasher.finalize()));
    }
    let mut block = vec![0u8; BLOCK as usize];
    // Block i starts at i/(samples-1) of the way to the last block's start: the first and the last
    // block of the file are always among them.
    let span = u128::from(len - BLOCK);
    let steps = u128::from((samples - 1).max(1));
    for i in 0..samples {
        let start = (u128::from(i) * span / steps) as u64;
        file.seek(SeekFrom::Start(start))?;
        file.read_exact(&mut block)?;
        hasher.update(&block);
    }
    Ok(hex(&hasher.finalize()))
}

/// A hasher that frames every field with its length, so `("ab", "c")` and `("a", "bc")` differ.
#[derive(Default, Clone)]
pub struct KeyHasher(Sha256);

impl KeyHasher {
    pub fn new(domain: &str) -> Self {
        let mut hasher = KeyHasher(Sha256::new());
        hasher.field(domain.as_bytes());
        hasher
    }

    pub fn field(&mut self, bytes: &[u8]) -> &mut Self {
        self.0.update((bytes.len() as u64).to_le_bytes());
        self.0.update(bytes);
        self
    }

    pub fn str(&mut self, text: &str) -> &mut Self {
        self.field(text.as_bytes())
    }

    pub fn f32s(&mut self, values: &[f32]) -> &mut Self {
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.field(&bytes)
    }

    pub fn finish(self) -> String {
        hex(&self.0.finalize())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn framing_separates_fields() {
        let mut a = KeyHasher::new("t");
        a.str("ab").str("c");
        let mut b = KeyHasher::new("t");
        b.str("a").str("bc");
        assert_ne!(a.finish(), b.finish());
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn a_file_hashes_in_blocks_as_its_bytes_do() {
        // Longer than one read block, and not a multiple of it.
        let bytes: Vec<u8> = (0..(3usize << 20) + 17)
            .map(|i| (i * 31 % 251) as u8)
            .collect();
        let dir = std::env::temp_dir().join(format!("deltavla-hash-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("blob");
        std::fs::write(&path, &bytes).unwrap();
        assert_eq!(sha256_file_hex(&path).unwrap(), sha256_hex(&bytes));
        assert!(sha256_file_hex(&dir.join("missing")).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_sampled_hash_sees_a_change_in_a_sampled_block_and_in_the_length() {
        let dir = std::env::temp_dir().join(format!("deltavla-sampled-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("blob");
        let bytes: Vec<u8> = (0..(4usize << 20) + 5)
            .map(|i| (i * 7 % 253) as u8)
            .collect();
        std::fs::write(&path, &bytes).unwrap();
        let original = sampled_sha256_hex(&path, 16).unwrap();
        assert_eq!(sampled_sha256_hex(&path, 16).unwrap(), original);
        // The last block is always sampled: change its final byte.
        let mut changed = bytes.clone();
        *changed.last_mut().unwrap() ^= 1;
        std::fs::write(&path, &changed).unwrap();
        assert_ne!(sampled_sha256_hex(&path, 16).unwrap(), original);
        std::fs::write(&path, &bytes[..bytes.len() - 1]).unwrap();
        assert_ne!(sampled_sha256_hex(&path, 16).unwrap(), original);
        // A short file is hashed whole.
        std::fs::write(&path, b"abc").unwrap();
        let short = sampled_sha256_hex(&path, 16).unwrap();
        std::fs::write(&path, b"abd").unwrap();
        assert_ne!(sampled_sha256_hex(&path, 16).unwrap(), short);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

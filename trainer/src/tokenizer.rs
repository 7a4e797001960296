//! Instruction tokenisation: lower-cased words (runs of letters and digits) hashed with FNV-1a into a fixed
//! vocabulary, truncated or padded to a fixed length. Deterministic, dependency-free, and stable across
//! versions; it loses word order only beyond `max_tokens` and merges hash collisions, which is acceptable for
//! LIBERO's small instruction vocabulary (documented in the README).

/// Size of the hashed word vocabulary (the instruction embedding's rows).
pub const VOCAB: usize = 1024;
/// Tokens per instruction (padded or truncated).
pub const MAX_TOKENS: usize = 16;

/// Token 0 is padding; words map to 1..vocab.
pub fn tokenize(text: &str, vocab: usize, max_tokens: usize) -> Vec<u32> {
    let mut tokens: Vec<u32> = text
        .split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .take(max_tokens)
        .map(|word| {
            let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
            for byte in word.to_lowercase().bytes() {
                hash ^= u64::from(byte);
                hash = hash.wrapping_mul(0x0100_0000_01b3);
            }
            1 + (hash % (vocab.max(2) as u64 - 1)) as u32
        })
        .collect();
    tokens.resize(max_tokens, 0);
    tokens
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_deterministic_case_insensitive_and_padded() {
        let a = tokenize("Put the BOWL on the plate.", 1024, 8);
        let b = tokenize("put the bowl on the plate", 1024, 8);
        assert_eq!(a, b);
        assert_eq!(a.len(), 8);
        assert_eq!(a[1], a[4], "the same word gets the same token");
        assert_eq!(&a[6..], &[0, 0]);
        assert!(a[..6].iter().all(|t| (1..1024).contains(t)));
    }
}

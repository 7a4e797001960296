//! Instruction tokenisation with a Hugging Face `tokenizer.json` (the `tokenizers` crate): by default the
//! small lower-casing WordPiece tokenizer shipped in `trainer/assets/` (built from LIBERO's task
//! instructions by `assets/build_tokenizer.py`), or any pretrained one named by `model.tokenizer`.
//!
//! Every instruction is encoded whole: one longer than `model.instruction_tokens` is an error naming its
//! episode, never cut. Embedding row 0 is padding and token id `i` is row `i + 1`, so padding never
//! depends on whether (or where) a tokenizer has a pad token; the policy masks padding out of attention and
//! PWKE's FiLM averages only real tokens.

use std::path::{Path, PathBuf};

use crate::error::{Result, TrainError};

/// The shipped tokenizer (used when `model.tokenizer` is not set).
const SHIPPED: &[u8] = include_bytes!("../assets/libero_tokenizer.json");
/// How the run directory and the logs name the shipped tokenizer.
pub const SHIPPED_NAME: &str = "libero_tokenizer.json (shipped)";

pub struct InstructionTokenizer {
    inner: tokenizers::Tokenizer,
    /// Tokens per instruction, padding included.
    max_tokens: usize,
    json: Vec<u8>,
    sha256: String,
    name: String,
    /// Encode `openvla_prompt(instruction)` with the tokenizer's special tokens (BOS first), as OpenVLA
    /// reads instructions, rather than the instruction alone (`model.backbone = "openvla"`).
    openvla_prompt: bool,
}

impl std::fmt::Debug for InstructionTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InstructionTokenizer")
            .field("name", &self.name)
            .field("max_tokens", &self.max_tokens)
            .field("sha256", &self.sha256)
            .finish()
    }
}

impl InstructionTokenizer {
    /// The tokenizer `path` names (a `tokenizer.json`, or a directory holding one), or the shipped one.
    pub fn load(path: Option<&Path>, max_tokens: usize) -> Result<InstructionTokenizer> {
        match path {
            None => Self::from_bytes(
                SHIPPED.to_vec(),
                SHIPPED_NAME.into(),
                max_tokens,
                Path::new(""),
            ),
            Some(path) => {
                let file: PathBuf = if path.is_dir() {
                    path.join("tokenizer.json")
                } else {
                    path.to_path_buf()
                };
                let json = std::fs::read(&file).map_err(|e| TrainError::io(&file, e))?;
                Self::from_bytes(json, file.display().to_string(), max_tokens, &file)
            }
        }
    }

    fn from_bytes(
        json: Vec<u8>,
        name: String,
        max_tokens: usize,
        path: &Path,
    ) -> Result<InstructionTokenizer> {
        if max_tokens == 0 {
            return Err(TrainError::shards(
                path,
                "model.instruction_tokens must be at least 1",
            ));
        }
        let inner = tokenizers::Tokenizer::from_bytes(&json)
            .map_err(|e| TrainError::shards(path, format!("not a readable tokenizer.json: {e}")))?;
        let sha256 = deltavla_core::hashing::sha256_hex(&json);
        Ok(InstructionTokenizer {
            inner,
            max_tokens,
            json,
            sha256,
            name,
            openvla_prompt: false,
        })
    }

    /// The same tokenizer reading instructions as OpenVLA does: its prompt around the instruction, with
    /// the tokenizer's special tokens.
    pub fn with_openvla_prompt(self) -> InstructionTokenizer {
        InstructionTokenizer {
            openvla_prompt: true,
            ..self
        }
    }

    /// Whether instructions are read inside OpenVLA's prompt.
    pub fn uses_openvla_prompt(&self) -> bool {
        self.openvla_prompt
    }

    /// Rows of the instruction embedding: the vocabulary (added tokens included) plus the padding row.
    pub fn embedding_rows(&self) -> usize {
        self.inner.get_vocab_size(true) + 1
    }

    pub fn max_tokens(&self) -> usize {
        self.max_tokens
    }

    pub fn sha256(&self) -> &str {
        &self.sha256
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The tokenizer file's bytes (the run directory keeps a copy, so a served policy uses the same one).
    pub fn json(&self) -> &[u8] {
        &self.json
    }

    /// The instruction's embedding rows (token id + 1), without special tokens; an error if it has no
    /// token or more than `max_tokens`.
    pub fn encode(&self, text: &str) -> std::result::Result<Vec<u32>, String> {
        let encoding = self
            .inner
            .encode(
                if self.openvla_prompt {
                    deltavla_models::openvla_prompt(text)
                } else {
                    text.to_string()
                },
                self.openvla_prompt,
            )
            .map_err(|e| format!("cannot tokenize the instruction {text:?}: {e}"))?;
        let ids = encoding.get_ids();
        if ids.is_empty() {
            return Err(format!("the instruction {text:?} has no tokens"));
        }
        if ids.len() > self.max_tokens {
            return Err(format!(
                "the instruction {text:?} is {} tokens, more than model.instruction_tokens = {}; raise it (instructions are never cut)",
                ids.len(),
                self.max_tokens
            ));
        }
        Ok(ids.iter().map(|&id| id + 1).collect())
    }

    /// `encode`, padded with row 0 to `max_tokens`.
    pub fn encode_padded(&self, text: &str) -> std::result::Result<Vec<u32>, String> {
        let mut rows = self.encode(text)?;
        rows.resize(self.max_tokens, 0);
        Ok(rows)
    }
}

/// Real (non-padding) tokens of a padded row sequence: padding only follows the real tokens.
pub fn real_tokens(padded: &[u32]) -> usize {
    padded.iter().take_while(|&&row| row != 0).count()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_tokenizer_covers_libero_without_unknowns_or_cuts() {
        let tokenizer = InstructionTokenizer::load(None, 32).unwrap();
        let unk = tokenizer.inner.token_to_id("[UNK]").map(|id| id + 1);
        let instructions = include_str!("../assets/libero_instructions.txt");
        let mut longest = 0;
        for line in instructions.lines().filter(|l| !l.trim().is_empty()) {
            let rows = tokenizer.encode(line).unwrap();
            assert!(!rows.contains(&0), "row 0 is padding only");
            assert!(
                unk.is_none_or(|u| !rows.contains(&u)),
                "{line:?} has an unknown piece"
            );
            // Every LIBERO word is one token of the shipped vocabulary.
            assert_eq!(rows.len(), line.split_whitespace().count(), "{line:?}");
            longest = longest.max(rows.len());
        }
        assert!(longest <= tokenizer.max_tokens());
    }

    #[test]
    fn order_case_padding_and_long_instructions() {
        let tokenizer = InstructionTokenizer::load(None, 8).unwrap();
        let a = tokenizer
            .encode_padded("Put the BOWL on the plate")
            .unwrap();
        let b = tokenizer
            .encode_padded("put the bowl on the plate")
            .unwrap();
        let swapped = tokenizer
            .encode_padded("put the plate on the bowl")
            .unwrap();
        assert_eq!(a, b, "lower-cased");
        assert_ne!(a, swapped, "word order is kept");
        assert_eq!(a.len(), 8);
        assert_eq!(real_tokens(&a), 6);
        assert_eq!(&a[6..], &[0, 0]);
        assert_eq!(a[1], a[4], "the same word is the same token");
        // An unseen word splits into pieces rather than one bucket.
        let unseen = tokenizer.encode("zebra").unwrap();
        assert!(unseen.len() > 1, "{unseen:?}");
        let long = "pick up the black bowl and put it on the plate";
        let err = tokenizer.encode(long).unwrap_err();
        assert!(
            err.contains("more than model.instruction_tokens = 8"),
            "{err}"
        );
        assert!(tokenizer.encode("  ").unwrap_err().contains("no tokens"));
    }

    #[test]
    fn a_tokenizer_by_path_and_a_bad_file() {
        let dir = std::env::temp_dir().join(format!("deltavla-tok-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("tokenizer.json"), SHIPPED).unwrap();
        let by_dir = InstructionTokenizer::load(Some(&dir), 16).unwrap();
        let shipped = InstructionTokenizer::load(None, 16).unwrap();
        assert_eq!(by_dir.sha256(), shipped.sha256());
        assert_eq!(by_dir.embedding_rows(), shipped.embedding_rows());
        let bad = dir.join("bad.json");
        std::fs::write(&bad, b"{\"model\": 3}").unwrap();
        let err = InstructionTokenizer::load(Some(&bad), 16)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("bad.json") && err.contains("tokenizer.json"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

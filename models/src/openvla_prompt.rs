//! OpenVLA's instruction prompt and the checkpoint's own tokenizer.
//!
//! The prompt is the one `openvla/openvla-7b` was trained with (Prismatic's `PurePromptBuilder` for the
//! `llama2-7b-pure` backbone, as OpenVLA's README and `predict_action` use it):
//! `In: What action should the robot take to {instruction, lower-cased}?\nOut:`. It is encoded with the
//! checkpoint directory's `tokenizer.json` (the `tokenizers` crate), special tokens included, so Llama's
//! tokenizer puts BOS first exactly as `PrismaticProcessor` does.

use std::path::{Path, PathBuf};

use crate::weights::WeightError;

/// The text OpenVLA-7B reads for `instruction`.
pub fn openvla_prompt(instruction: &str) -> String {
    format!(
        "In: What action should the robot take to {}?\nOut:",
        instruction.trim().to_lowercase()
    )
}

/// The tokenizer of a checkpoint directory.
pub struct OpenVlaTokenizer {
    inner: tokenizers::Tokenizer,
    path: PathBuf,
}

impl std::fmt::Debug for OpenVlaTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OpenVlaTokenizer")
            .field("path", &self.path)
            .finish()
    }
}

impl OpenVlaTokenizer {
    /// Reads `dir/tokenizer.json` (or `dir` itself when it is the file).
    pub fn open(dir: &Path) -> Result<OpenVlaTokenizer, WeightError> {
        let path = if dir.is_dir() {
            dir.join("tokenizer.json")
        } else {
            dir.to_path_buf()
        };
        let inner = tokenizers::Tokenizer::from_file(&path).map_err(|e| WeightError::Read {
            path: path.clone(),
            reason: format!("not a readable tokenizer.json: {e}"),
        })?;
        Ok(OpenVlaTokenizer { inner, path })
    }

    /// The token ids of `text` with the tokenizer's special tokens (Llama: BOS first).
    pub fn encode(&self, text: &str) -> Result<Vec<i64>, WeightError> {
        let encoding = self
            .inner
            .encode(text, true)
            .map_err(|e| WeightError::Read {
                path: self.path.clone(),
                reason: format!("cannot tokenize {text:?}: {e}"),
            })?;
        Ok(encoding.get_ids().iter().map(|&id| i64::from(id)).collect())
    }

    /// The ids of [`openvla_prompt`]`(instruction)`.
    pub fn encode_instruction(&self, instruction: &str) -> Result<Vec<i64>, WeightError> {
        self.encode(&openvla_prompt(instruction))
    }

    /// Vocabulary size with added tokens (must not exceed the model's embedding rows).
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }
}

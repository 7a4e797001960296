//! OpenVLA's prompt encoded with a checkpoint directory's `tokenizer.json` equals what Hugging Face
//! `tokenizers` (Python) gives for the same prompt, on a tokenizer built like Llama-2's (BPE with byte
//! fallback, "▁" normalizer, BOS post-processor) by `tests/python/llama_tokenizer_reference.py`.

use std::path::Path;
use std::process::Command;

use deltavla_models::{openvla_prompt, OpenVlaTokenizer};

#[test]
fn openvla_prompt_ids_match_the_python_tokenizer() {
    let Some(python) = crate::common::python_with(&["tokenizers"]) else {
        return;
    };
    let dir = crate::common::scratch("prompt");
    let instructions = [
        "Put the black bowl on the plate",
        "open the top drawer and put the bowl inside",
        "Pick up the alphabet soup and place it in the basket",
        "  Turn on the stove and put the moka pot on it ",
        "put the café mug on the left plate",
    ];
    let file = dir.join("instructions.txt");
    std::fs::write(&file, instructions.join("\n")).unwrap();
    let tokenizer_json = dir.join("tokenizer.json");
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/python/llama_tokenizer_reference.py");
    let out = Command::new(python)
        .arg(script)
        .arg(&file)
        .arg(&tokenizer_json)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let expected: Vec<Vec<i64>> = serde_json::from_slice(&out.stdout).unwrap();
    // Read from the directory, as from a checkpoint directory.
    let tokenizer = OpenVlaTokenizer::open(&dir).unwrap();
    for (instruction, want) in instructions.iter().zip(&expected) {
        let ids = tokenizer.encode_instruction(instruction).unwrap();
        assert_eq!(&ids, want, "{:?}", openvla_prompt(instruction));
        assert!(ids.len() > 3, "the prompt is several tokens");
    }
    assert!(openvla_prompt(" Open The Drawer ").ends_with("to open the drawer?\nOut:"));
    let err = OpenVlaTokenizer::open(&dir.join("nowhere"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("nowhere"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

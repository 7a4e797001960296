//! `train --manifest`: manifests are checked strictly and shards are verified before use.

mod common;

use std::path::Path;
use std::process::{Command, Output};

use common::{fresh_dir, run_prep, text};

fn train(manifest: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_train"))
        .args(["--manifest", manifest.to_str().unwrap()])
        .output()
        .unwrap()
}

fn manifest_for(dir: &Path, shards: &Path, extra: &str) -> std::path::PathBuf {
    let path = dir.join("m.toml");
    let text = format!(
        "[data]\nshards = [\"{}\"]\nimage_size = 32\n\n[model]\npatch = 8\n{extra}",
        shards.display()
    );
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn manifests_and_shards_are_checked_before_training() {
    let dir = fresh_dir("train");
    let shards = dir.join("shards");
    let made = run_prep(&[
        "run",
        "--dataset",
        "libero",
        "--quiet",
        "--engine",
        "cpu",
        "--out",
        shards.to_str().unwrap(),
    ]);
    assert!(made.status.success(), "{}", text(&made.stderr));

    // A valid manifest: the loader reads all 4 episodes; the stages are not built yet, which it says.
    let out = train(&manifest_for(&dir, &shards, ""));
    let stdout = text(&out.stdout);
    assert!(
        stdout.contains("train: 4 episodes, 84 samples (gap 3, chunk 8)"),
        "{stdout}{}",
        text(&out.stderr)
    );
    assert!(!out.status.success());
    assert!(text(&out.stderr).contains("not implemented in this build yet"));

    // An unknown key is an error naming it.
    let out = train(&manifest_for(&dir, &shards, "[train]\nbatchsize = 3\n"));
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("unknown field `batchsize`"),
        "{}",
        text(&out.stderr)
    );

    // Missing shards.
    let out = train(&manifest_for(&dir, &dir.join("nowhere"), ""));
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("run `prep run` first"),
        "{}",
        text(&out.stderr)
    );

    // Another schema version.
    let manifest_path = shards.join("shards.json");
    let original = std::fs::read_to_string(&manifest_path).unwrap();
    std::fs::write(
        &manifest_path,
        original.replace("\"schema_version\": 1", "\"schema_version\": 2"),
    )
    .unwrap();
    let out = train(&manifest_for(&dir, &shards, ""));
    assert!(
        text(&out.stderr).contains("schema version 2"),
        "{}",
        text(&out.stderr)
    );
    std::fs::write(&manifest_path, &original).unwrap();

    // A shard that does not match its hash.
    let shard = std::fs::read_dir(shards.join("shards"))
        .unwrap()
        .flatten()
        .next()
        .unwrap()
        .path();
    let mut bytes = std::fs::read(&shard).unwrap();
    let last = bytes.len() - 100;
    bytes[last] ^= 1;
    std::fs::write(&shard, bytes).unwrap();
    let out = train(&manifest_for(&dir, &shards, ""));
    assert!(
        text(&out.stderr).contains("SHA-256 does not match"),
        "{}",
        text(&out.stderr)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

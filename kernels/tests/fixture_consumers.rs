//! Every fixture, fixture file, tensor and checkpoint key listing of `manifest.json` has a consumer in the
//! test suite, except those on the allow-lists below, whose consumers are not built yet (they are printed on
//! every run, and an allow-listed entry that gains a consumer fails until it is taken off the list).
//!
//! Tests open fixtures only through a `Consumer` declaration (`fixture`, `files`, `tensors` with `*`
//! patterns). The reader enforces each declaration at run time (a read outside it panics; a declared read
//! that never happens fails the test), so the declarations are what the tests really read; this test reads
//! them from the workspace's sources and checks that together they cover the manifest.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use deltavla_kernels::testing::fixtures::{fixtures_dir, glob_matches};
use serde_json::Value;

/// Fixtures whose consumer is a later issue's work.
const FIXTURES_NOT_CONSUMED_YET: &[(&str, &str)] = &[];

/// Checkpoint key listings whose consumer is a later issue's work.
const LISTINGS_NOT_CONSUMED_YET: &[(&str, &str)] = &[];

/// One `Consumer { … }` declaration found in a source file.
#[derive(Debug)]
struct Declaration {
    source: PathBuf,
    fixture: String,
    files: Vec<String>,
    tensors: Vec<String>,
}

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Every `.rs` file of the workspace, build outputs and hidden folders left out.
fn rust_sources(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    entries.sort();
    for path in entries {
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        if path.is_dir() {
            if name != "target" && !name.starts_with('.') {
                rust_sources(&path, out);
            }
        } else if name.ends_with(".rs") {
            out.push(path);
        }
    }
}

/// The string literals of `text` (no escapes are used in declarations).
fn literals(text: &str) -> Vec<String> {
    text.split('"')
        .skip(1)
        .step_by(2)
        .map(str::to_string)
        .collect()
}

/// The text of field `field` in a declaration body: from `field:` to the next top-level comma.
fn field<'a>(body: &'a str, field: &str, source: &Path) -> &'a str {
    let start = body
        .find(&format!("{field}:"))
        .unwrap_or_else(|| panic!("{}: a Consumer without '{field}:'", source.display()))
        + field.len()
        + 1;
    let rest = &body[start..];
    let mut depth = 0i32;
    for (i, c) in rest.char_indices() {
        match c {
            '[' => depth += 1,
            ']' => depth -= 1,
            ',' if depth == 0 => return &rest[..i],
            _ => {}
        }
    }
    rest
}

fn declarations_in(source: &Path, text: &str) -> Vec<Declaration> {
    let mut found = Vec::new();
    let mut rest = text;
    while let Some(at) = rest.find("Consumer {") {
        let before = &rest[..at];
        let after = &rest[at + "Consumer {".len()..];
        rest = after;
        // The definition, and types such as `-> &Consumer { …body… }`, are not declarations; a
        // declaration names its fixture first.
        if before.ends_with("struct ") || !after.trim_start().starts_with("fixture:") {
            continue;
        }
        let end = after
            .find('}')
            .unwrap_or_else(|| panic!("{}: unterminated Consumer", source.display()));
        let body = &after[..end];
        let fixture = literals(field(body, "fixture", source));
        assert_eq!(
            fixture.len(),
            1,
            "{}: a Consumer's fixture must be a string literal, found `{}`",
            source.display(),
            field(body, "fixture", source).trim()
        );
        found.push(Declaration {
            source: source.to_path_buf(),
            fixture: fixture[0].clone(),
            files: literals(field(body, "files", source)),
            tensors: literals(field(body, "tensors", source)),
        });
    }
    found
}

/// Straight to stderr, past libtest's capture, so every run shows the allow-listed entries.
fn say(line: &str) {
    use std::io::Write;
    let _ = std::io::stderr().write_all(format!("[deltavla tests] {line}\n").as_bytes());
}

fn manifest() -> Value {
    let path = fixtures_dir().join("manifest.json");
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

fn object_keys(value: &Value) -> Vec<String> {
    value
        .as_object()
        .map(|o| o.keys().cloned().collect())
        .unwrap_or_default()
}

#[test]
fn every_fixture_file_and_tensor_of_the_manifest_has_a_consumer() {
    let mut paths = Vec::new();
    rust_sources(&repo_root(), &mut paths);
    // This file's examples and lists are not declarations or consumers.
    let sources: Vec<(PathBuf, String)> = (paths.into_iter())
        .filter(|path| !path.ends_with("kernels/tests/fixture_consumers.rs"))
        .map(|path| {
            let text = std::fs::read_to_string(&path).unwrap();
            (path, text)
        })
        .collect();
    let mut declarations = Vec::new();
    for (path, text) in &sources {
        declarations.extend(declarations_in(path, text));
    }
    assert!(
        declarations.len() >= 10,
        "only {} Consumer declarations found: the source scan is broken",
        declarations.len()
    );
    let manifest = manifest();
    let fixtures = &manifest["fixtures"];
    let mut by_fixture: BTreeMap<&str, Vec<&Declaration>> = BTreeMap::new();
    for declaration in &declarations {
        assert!(
            fixtures.get(&declaration.fixture).is_some(),
            "{}: declares fixture '{}', which the manifest does not list",
            declaration.source.display(),
            declaration.fixture
        );
        by_fixture
            .entry(&declaration.fixture)
            .or_default()
            .push(declaration);
    }

    let mut problems = Vec::new();
    for name in object_keys(fixtures) {
        let allowed = FIXTURES_NOT_CONSUMED_YET.iter().find(|(n, _)| *n == name);
        let consumers = by_fixture.get(name.as_str()).cloned().unwrap_or_default();
        match (allowed, consumers.is_empty()) {
            (Some((_, why)), true) => {
                say(&format!(
                    "fixture {name} has no consumer yet (allowed: {why})"
                ));
                continue;
            }
            (Some(_), false) => {
                problems.push(format!(
                    "{name} is consumed now: take it off FIXTURES_NOT_CONSUMED_YET"
                ));
                continue;
            }
            (None, true) => {
                problems.push(format!("fixture {name}: no test consumes it"));
                continue;
            }
            (None, false) => {}
        }
        let files: BTreeSet<&str> = consumers
            .iter()
            .flat_map(|d| d.files.iter().map(String::as_str))
            .collect();
        for role in object_keys(&fixtures[&name]["files"]) {
            if !files.contains(role.as_str()) {
                problems.push(format!("{name}: files.{role} is opened by no test"));
            }
        }
        for tensor in object_keys(&fixtures[&name]["tensors"]) {
            let matched = consumers
                .iter()
                .any(|d| d.tensors.iter().any(|p| glob_matches(p, &tensor)));
            if !matched {
                problems.push(format!("{name}: tensor {tensor} is read by no test"));
            }
        }
    }

    // Key listings are consumed by tests that call `checkpoint_listing` with the listing's name.
    let listing_sources: Vec<&String> = (sources.iter())
        .map(|(_, text)| text)
        .filter(|text| {
            text.contains("checkpoint_listing(") && !text.contains("pub fn checkpoint_listing(")
        })
        .collect();
    for model in object_keys(&manifest["checkpoint_keys"]) {
        let quoted = format!("\"{model}\"");
        let consumed = listing_sources.iter().any(|text| text.contains(&quoted));
        match (
            LISTINGS_NOT_CONSUMED_YET.iter().find(|(n, _)| *n == model),
            consumed,
        ) {
            (Some((_, why)), false) => say(&format!(
                "key listing {model} has no consumer yet (allowed: {why})"
            )),
            (Some(_), true) => problems.push(format!(
                "key listing {model} is consumed now: take it off LISTINGS_NOT_CONSUMED_YET"
            )),
            (None, false) => problems.push(format!("key listing {model}: no test reads it")),
            (None, true) => {}
        }
    }
    assert!(
        problems.is_empty(),
        "unconsumed fixtures:\n  {}",
        problems.join("\n  ")
    );
}

/// The source scan itself: a declaration is read with its fixture, files and patterns; a computed fixture
/// name is refused.
#[test]
fn declarations_are_read_from_source_text() {
    let text = r#"
        const A: Consumer = Consumer {
            fixture: "one",
            files: &["io", "weights"],
            tensors: &["x", "layer*_out"],
        };
        pub struct Consumer { pub fixture: &'static str }
    "#;
    let found = declarations_in(Path::new("example.rs"), text);
    assert_eq!(found.len(), 1);
    assert_eq!(found[0].fixture, "one");
    assert_eq!(found[0].files, ["io", "weights"]);
    assert_eq!(found[0].tensors, ["x", "layer*_out"]);
    assert!(glob_matches("layer*_out", "layer12_out"));
    assert!(!glob_matches("layer*_out", "layer1_in"));
    assert!(glob_matches("*", ""));
    let computed = std::panic::catch_unwind(|| {
        declarations_in(
            Path::new("bad.rs"),
            "Consumer { fixture: NAME, files: &[], tensors: &[] }",
        )
    });
    assert!(computed.is_err(), "a computed fixture name must be refused");
}

//! End-to-end checks of the two binaries as a user runs them.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

mod common;

use std::process::{Command, Output};

fn run(binary: &str, args: &[&str]) -> Output {
    Command::new(binary)
        .args(args)
        .env_remove("DELTAVLA_DEVICE")
        .output()
        .unwrap_or_else(|err| panic!("cannot run {binary}: {err}"))
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

#[test]
fn prep_help_explains_each_command() {
    let out = run(env!("CARGO_BIN_EXE_prep"), &["--help"]);
    assert!(out.status.success());
    let help = text(&out.stdout);
    for expected in ["run", "devices", "Parquet"] {
        assert!(
            help.contains(expected),
            "prep --help lacks '{expected}':\n{help}"
        );
    }
    let out = run(env!("CARGO_BIN_EXE_prep"), &["run", "--help"]);
    let help = text(&out.stdout);
    for expected in ["--dataset", "--source", "--weights", "--out", "--device"] {
        assert!(
            help.contains(expected),
            "prep run --help lacks '{expected}':\n{help}"
        );
    }
}

#[test]
fn the_dataset_name_goes_into_the_card_and_a_bad_one_is_refused() {
    let out_dir = std::env::temp_dir().join(format!("deltavla-cli-dataset-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out_dir);
    let out = out_dir.to_str().unwrap();
    let args = [
        "run",
        "--dataset",
        "my_robot-2",
        "--engine",
        "cpu",
        "--quiet",
        "--out",
        out,
    ];
    let made = run(env!("CARGO_BIN_EXE_prep"), &args);
    assert!(made.status.success(), "{}", text(&made.stderr));
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("data-card.json")).unwrap())
            .unwrap();
    assert_eq!(card["dataset"], "my_robot-2");
    let refused = run(
        env!("CARGO_BIN_EXE_prep"),
        &["run", "--dataset", "My Robot", "--out", out],
    );
    assert!(!refused.status.success());
    assert!(
        text(&refused.stderr).contains("is not a dataset name"),
        "{}",
        text(&refused.stderr)
    );
    let _ = std::fs::remove_dir_all(&out_dir);
}

#[test]
fn train_help_explains_the_manifest() {
    let out = run(env!("CARGO_BIN_EXE_train"), &["--help"]);
    assert!(out.status.success());
    let help = text(&out.stdout);
    assert!(
        help.contains("--manifest") && help.contains("TOML"),
        "{help}"
    );
}

#[test]
fn prep_devices_selects_an_adapter() {
    let out = run(env!("CARGO_BIN_EXE_prep"), &["devices"]);
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", text(&out.stderr));
    assert!(
        stdout.lines().any(|l| l.starts_with("selected: #")),
        "{stdout}"
    );
    // Every listed adapter is followed by what its shader compiler offers the kernels.
    let lines: Vec<&str> = stdout.lines().collect();
    let adapters: Vec<usize> = (0..lines.len())
        .filter(|&i| lines[i].starts_with('#'))
        .collect();
    assert!(!adapters.is_empty(), "{stdout}");
    for i in adapters {
        let next = lines.get(i + 1).copied().unwrap_or("");
        assert!(
            next.trim_start().starts_with("shader f16: ")
                && next.contains(", subgroups: ")
                && next.contains(", cooperative matrix: "),
            "{stdout}"
        );
    }
}

#[test]
fn an_unknown_device_is_a_clear_error_with_a_nonzero_exit() {
    let out = run(
        env!("CARGO_BIN_EXE_prep"),
        &["run", "--dataset", "libero", "--device", "no-such-adapter"],
    );
    assert!(!out.status.success());
    let stderr = text(&out.stderr);
    assert!(
        stderr.contains("no GPU adapter matches --device 'no-such-adapter'")
            && stderr.contains("available adapters"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn train_on_a_missing_manifest_fails_clearly() {
    let out = run(
        env!("CARGO_BIN_EXE_train"),
        &["--manifest", "manifests/does-not-exist.toml"],
    );
    assert!(!out.status.success());
    assert!(text(&out.stderr).contains("does-not-exist.toml"));
}

#[test]
fn every_printing_subcommand_stops_quietly_when_its_reader_goes() {
    use common::{assert_quiet_on_closed_stdout, fresh_dir};
    let prep = || {
        let mut command = Command::new(env!("CARGO_BIN_EXE_prep"));
        command.env_remove("DELTAVLA_DEVICE");
        command
    };
    let out = fresh_dir("closed-stdout");
    let out_arg = out.to_str().unwrap();
    let mut run = prep();
    run.args([
        "run",
        "--dataset",
        "libero",
        "--quiet",
        "--engine",
        "cpu",
        "--out",
        out_arg,
    ]);
    assert_quiet_on_closed_stdout(run, "prep run");
    assert!(out.join("shards.json").is_file(), "the run itself finished");
    for args in [
        &["inspect", out_arg][..],
        &["verify", out_arg],
        &["devices"],
        &["--help"],
    ] {
        let mut command = prep();
        command.args(args);
        assert_quiet_on_closed_stdout(command, &format!("prep {}", args.join(" ")));
    }
    let mut help = Command::new(env!("CARGO_BIN_EXE_train"));
    help.arg("--help");
    assert_quiet_on_closed_stdout(help, "train --help");
}

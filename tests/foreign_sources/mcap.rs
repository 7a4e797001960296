//! MCAP recordings (written by the mcap / mcap-ros2-support / mcap-protobuf-support writers).

use super::*;

/// ROS 2 and Foxglove MCAP recordings written by the `mcap` / `mcap-ros2-support` /
/// `mcap-protobuf-support` writers, once per test process.
fn mcap_datasets() -> Option<&'static Path> {
    static DIR: OnceLock<Option<PathBuf>> = OnceLock::new();
    DIR.get_or_init(|| {
        generate(
            "make_mcap.py",
            &[
                "mcap_ros2",
                "mcap_protobuf",
                "foxglove_schemas_protobuf",
                "numpy",
            ],
            "foreign-mcap",
        )
    })
    .as_deref()
}

fn floats(v: &serde_json::Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

/// The roles of the Foxglove recording, which has no topics.toml.
const FOXGLOVE_ROLES: [&str; 5] = [
    "main_camera=/cam/front",
    "wrist_camera=/cam/hand",
    "state=/robot/joints",
    "action=/robot/command",
    "episode_marker=/episode",
];

#[test]
fn foxglove_recordings_split_by_markers_take_their_roles_from_flags() {
    use deltavla_pipeline::{open_source_as, RoleChoices, MAIN_CAMERA, WRIST_CAMERA};
    let Some(data) = mcap_datasets() else { return };
    let dir = data.join("good/foxglove");
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("foxglove.json")).unwrap())
            .unwrap();
    let choices = RoleChoices {
        names: FOXGLOVE_ROLES
            .iter()
            .map(|r| deltavla_pipeline::parse_role_choice(r).unwrap())
            .collect(),
        instruction: Some("wipe the table".into()),
        fps: Some(5.0),
        rotate_180: false,
    };
    let source = open_source_as(&dir, None, &choices).unwrap();
    let refs = source.episodes().unwrap();
    let keys: Vec<&str> = refs.iter().map(|r| r.key.as_str()).collect();
    assert_eq!(
        keys,
        ["session.mcap#episode_0", "session.mcap#episode_1"],
        "one episode per marker"
    );
    for (e, (r, want)) in refs.iter().zip(expected.as_array().unwrap()).enumerate() {
        let episode = source.load(r, e as u32).unwrap();
        assert_eq!(
            episode.frames as u64,
            want["frames"].as_u64().unwrap(),
            "{}",
            r.key
        );
        assert_eq!(
            (episode.fps, episode.instruction.as_str()),
            (5.0, "wipe the table")
        );
        // 15 Hz joint states and 5 Hz commands, each sampled at the 5 fps frame times.
        assert_eq!(episode.state, floats(&want["state"]), "{}: state", r.key);
        assert_eq!(
            episode.actions,
            floats(&want["action"]),
            "{}: actions",
            r.key
        );
        for (camera, name) in [(MAIN_CAMERA, "agentview"), (WRIST_CAMERA, "wrist")] {
            let reference =
                std::fs::read(data.join(format!("reference/fox{e}_{name}.rgb"))).unwrap();
            assert!(
                episode.camera(camera).unwrap().pixels == reference,
                "{} {camera}: padded bgra8 RawImage and PNG CompressedImage frames as recorded",
                r.key
            );
        }
    }
    // Without the flags there is nothing to say which topic is which: a clear error listing them.
    let bare = prep_on(&dir, &fresh_dir("foreign-mcap-bare"), &[]);
    let stderr = text(&bare.stderr);
    assert!(!bare.status.success());
    assert!(
        stderr.contains("--role main_camera=") && stderr.contains("/cam/front, /cam/hand"),
        "{stderr}"
    );
    // End to end with the flags; the card records which topic played which role.
    let out = fresh_dir("foreign-mcap-foxglove");
    let mut args: Vec<&str> = FOXGLOVE_ROLES.iter().flat_map(|r| ["--role", r]).collect();
    args.extend(["--instruction", "wipe the table", "--fps", "5"]);
    let result = prep_on(&dir, &out, &args);
    assert!(result.status.success(), "{}", text(&result.stderr));
    let card = common::read_card(&out);
    assert_eq!(card["episodes"], 2);
    let roles = &card["source"]["roles"][0];
    assert_eq!(roles["state"], "/robot/joints");
    assert_eq!(roles["episode_marker"], "/episode");
    assert_eq!(roles["instruction_text"], "wipe the table");
    assert_eq!(roles["fps"], 5.0);
}

#[test]
fn mcap_recordings_are_aligned_episodes_of_what_was_recorded() {
    use deltavla_pipeline::{open_source_as, MAIN_CAMERA, WRIST_CAMERA};
    let Some(data) = mcap_datasets() else { return };
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("expected.json")).unwrap())
            .unwrap();
    let source = open_source_as(&data.join("good/robot"), None, &Default::default()).unwrap();
    assert_eq!(source.format, "mcap");
    let refs = source.episodes().unwrap();
    assert_eq!(refs.len(), 2, "one episode per recording");
    for (n, (r, want)) in refs.iter().zip(expected.as_array().unwrap()).enumerate() {
        let episode = source.load(r, n as u32).unwrap();
        assert_eq!(
            episode.frames as u64,
            want["frames"].as_u64().unwrap(),
            "{}",
            r.key
        );
        assert_eq!(episode.instruction, want["instruction"].as_str().unwrap());
        assert_eq!(episode.fps, 10.0);
        // The 30 Hz state stream is sampled at the 10 fps frame times (nearest message).
        assert_eq!(episode.state, floats(&want["state"]), "{}: state", r.key);
        assert_eq!(
            episode.actions,
            floats(&want["action"]),
            "{}: actions",
            r.key
        );
        for (camera, name) in [(MAIN_CAMERA, "agentview"), (WRIST_CAMERA, "wrist")] {
            let reference = std::fs::read(data.join(format!("reference/{n}_{name}.rgb"))).unwrap();
            assert_eq!(
                episode.camera(camera).unwrap().pixels,
                reference,
                "{} {camera}: raw rgb8 and PNG frames as recorded",
                r.key
            );
        }
    }
    let out = fresh_dir("foreign-mcap-prep");
    let result = prep_on(&data.join("good/robot"), &out, &[]);
    assert!(result.status.success(), "{}", text(&result.stderr));
    let card = common::read_card(&out);
    assert_eq!(card["source"]["format"], "mcap");
    assert_eq!(card["source"]["roles"][0]["main_camera"], "/camera/image");
    assert_eq!(card["episodes"], 2);
}

#[test]
fn a_recording_without_chunks_or_summary_reads_the_same() {
    use deltavla_pipeline::open_source;
    let Some(data) = mcap_datasets() else { return };
    // The same recording as good/robot's first, streamed: no chunk index to pick chunks by, no summary
    // to list channels; the reader falls back to reading the file front to back.
    let load = |dir: &str| {
        let source = open_source(&data.join(dir)).unwrap();
        let r = &source.episodes().unwrap()[0];
        source.load(r, 0).unwrap()
    };
    let (plain, chunked) = (load("good/plain"), load("good/robot"));
    assert_eq!(
        (plain.frames, &plain.state, &plain.actions),
        (chunked.frames, &chunked.state, &chunked.actions)
    );
    assert_eq!(plain.instruction, chunked.instruction);
    for (a, b) in plain.cameras.iter().zip(&chunked.cameras) {
        assert!(a.name == b.name && a.pixels == b.pixels, "{}", a.name);
    }
}

#[test]
fn bad_mcap_recordings_fail_naming_file_and_episode() {
    let Some(data) = mcap_datasets() else { return };
    let dir = fresh_dir("foreign-mcap-bad");
    // Damaged chunk bytes are caught by the MCAP reader (framing, decompression) or, where the writer
    // left the chunk CRC out, by the payload's own checks (here the PNG's CRC): either way a clear error.
    for (case, says) in [
        (
            "corrupt_chunk",
            &["corrupt MCAP data", "cannot decode image"][..],
        ),
        ("missing_topic", &["no messages on topic /action"][..]),
    ] {
        let card =
            fails_then_quarantines(&data.join("bad").join(case), &dir.join(case), case, |e| {
                e.contains("episode_001.mcap (episode episode_001.mcap)")
                    && says.iter().any(|s| e.contains(s))
            });
        assert_eq!(card["episodes"], 1, "{case}");
        assert_eq!(card["quarantined"][0]["key"], "episode_001.mcap");
    }
}

#[test]
fn a_recording_that_makes_the_mcap_crate_panic_or_overallocate_is_a_clean_error() {
    let Some(data) = mcap_datasets() else { return };
    // Inputs the mcap fuzz target found: one makes the mcap crate panic (an attachment record shorter
    // than its own fields), one declares a 14 PB record inside a chunk. As an episode's recording each
    // must be that episode's error, quarantinable.
    for crash in ["attachment-short-body-panic", "chunk-declares-14pb"] {
        let dir = fresh_dir(&format!("foreign-mcap-{crash}"));
        let source = dir.join("source");
        copy_dir(&data.join("good/robot"), &source);
        std::fs::copy(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("fuzz/regressions/mcap")
                .join(crash),
            source.join("episode_001.mcap"),
        )
        .unwrap();
        let card = fails_then_quarantines(&source, &dir.join("out"), crash, |e| {
            e.contains("episode_001.mcap") && e.contains("MCAP")
        });
        assert_eq!(card["episodes"], 1, "{crash}");
        assert_eq!(card["quarantined"][0]["key"], "episode_001.mcap", "{crash}");
    }
}

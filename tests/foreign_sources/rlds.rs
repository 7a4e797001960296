//! RLDS TFRecord files (written by the tfrecord package).

use super::*;

/// An RLDS dataset written by the `tfrecord` package (JPEG frames by Pillow), once per test process.
fn rlds_datasets() -> Option<&'static Path> {
    static DIR: OnceLock<Option<PathBuf>> = OnceLock::new();
    DIR.get_or_init(|| {
        generate(
            "make_rlds.py",
            &["tfrecord", "PIL", "numpy"],
            "foreign-rlds",
        )
    })
    .as_deref()
}

#[test]
fn rlds_episodes_are_what_the_writer_wrote() {
    use deltavla_pipeline::{open_source_as, MAIN_CAMERA, WRIST_CAMERA};
    let Some(data) = rlds_datasets() else { return };
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("expected.json")).unwrap())
            .unwrap();
    let source = open_source_as(&data.join("good/libero_rlds"), None, &Default::default()).unwrap();
    assert_eq!(source.format, "rlds");
    let refs = source.episodes().unwrap();
    let expected = expected.as_array().unwrap();
    assert_eq!(
        refs.len(),
        expected.len(),
        "one episode per record, over both files"
    );
    for (e, (r, want)) in refs.iter().zip(expected).enumerate() {
        let episode = source.load(r, e as u32).unwrap();
        assert_eq!(
            episode.frames as u64,
            want["steps"].as_u64().unwrap(),
            "{}",
            r.key
        );
        assert_eq!(episode.instruction, want["instruction"].as_str().unwrap());
        let floats = |v: &serde_json::Value| -> Vec<f32> {
            v.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
                .collect()
        };
        assert_eq!(episode.state, floats(&want["state"]), "{}", r.key);
        assert_eq!(episode.actions, floats(&want["action"]), "{}", r.key);
        assert_eq!((episode.state_dim, episode.action_dim), (8, 7));
        for (camera, name) in [(MAIN_CAMERA, "agentview"), (WRIST_CAMERA, "wrist")] {
            let reference =
                std::fs::read(data.join(format!("reference/png_{e}_{name}.rgb"))).unwrap();
            assert_eq!(
                episode.camera(camera).unwrap().pixels,
                reference,
                "{} {camera}",
                r.key
            );
        }
    }
    // JPEG frames (as TFDS stores LIBERO's): our decoder (the image crate's zune-jpeg) against
    // libjpeg-turbo's (Pillow's, as tf.io.decode_jpeg) decode of the same bytes. Two JPEG decoders may
    // round the inverse DCT and the chroma upsampling differently: within 4 levels.
    let jpeg = open_source_as(
        &data.join("good/libero_rlds_jpeg"),
        None,
        &Default::default(),
    )
    .unwrap();
    let r = &jpeg.episodes().unwrap()[0];
    let episode = jpeg.load(r, 0).unwrap();
    for (camera, name) in [(MAIN_CAMERA, "agentview"), (WRIST_CAMERA, "wrist")] {
        let reference = std::fs::read(data.join(format!("reference/jpeg_{name}.rgb"))).unwrap();
        let ours = &episode.camera(camera).unwrap().pixels;
        assert_eq!(ours.len(), reference.len());
        let worst = ours
            .iter()
            .zip(&reference)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        eprintln!(
            "JPEG {camera}: largest difference from libjpeg-turbo's (Pillow's) decode {worst}"
        );
        assert!(
            worst <= 4,
            "{camera}: JPEG decode differs from libjpeg-turbo's by {worst}"
        );
    }
    // End to end: the card records the format.
    let out = fresh_dir("foreign-rlds-prep");
    let result = prep_on(&data.join("good/libero_rlds"), &out, &[]);
    assert!(result.status.success(), "{}", text(&result.stderr));
    assert_eq!(common::read_card(&out)["source"]["format"], "rlds");
    assert_eq!(common::read_card(&out)["episodes"], 3);
}

#[test]
fn bad_rlds_records_fail_naming_file_and_episode() {
    let Some(data) = rlds_datasets() else { return };
    let dir = fresh_dir("foreign-rlds-bad");
    for (case, says) in [
        ("crc_error", "record 1 (byte"),
        ("truncated", "the file ends inside the record (truncated)"),
        ("missing_action", "no steps/action feature"),
    ] {
        let named = "tfrecord-00000-of-00002 (episode libero_spatial_no_noops-train.tfrecord-00000-of-00002#1)";
        let card =
            fails_then_quarantines(&data.join("bad").join(case), &dir.join(case), case, |e| {
                e.contains(named) && e.contains(says)
            });
        assert_eq!(card["episodes"], 1, "{case}");
        assert_eq!(
            card["quarantined"][0]["key"],
            "libero_spatial_no_noops-train.tfrecord-00000-of-00002#1"
        );
    }
}

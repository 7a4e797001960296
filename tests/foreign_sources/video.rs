//! LeRobot video datasets (MP4 written by PyAV).

use super::*;

/// LeRobot video datasets written by PyAV (AV1 and H.264, v2.1 and v3.0) and what PyAV decodes from them,
/// once per test process.
fn video_datasets() -> Option<&'static Path> {
    static DIR: OnceLock<Option<PathBuf>> = OnceLock::new();
    DIR.get_or_init(|| {
        generate(
            "make_lerobot_video.py",
            &["av", "pyarrow", "numpy"],
            "foreign-video",
        )
    })
    .as_deref()
}

#[test]
fn lerobot_video_frames_are_the_frames_pyav_decodes() {
    use deltavla_pipeline::{open_source, MAIN_CAMERA, WRIST_CAMERA};
    let Some(data) = video_datasets() else { return };
    for (dataset, features) in [
        (
            "v21",
            vec![
                (MAIN_CAMERA, "observation.images.image"),
                (WRIST_CAMERA, "observation.images.wrist_image"),
            ],
        ),
        ("v30", vec![(MAIN_CAMERA, "observation.images.image")]),
    ] {
        let source = open_source(&data.join("good").join(dataset)).unwrap();
        let description = source.describe();
        assert!(
            description.contains("av1") && description.contains("OpenCV"),
            "{description}"
        );
        let refs = source.episodes().unwrap();
        assert!(refs.len() >= 2, "{dataset}");
        for (e, episode_ref) in refs.iter().enumerate() {
            let episode = source.load(episode_ref, e as u32).unwrap();
            // The writer's state is episode + step in every component: the rows are this episode's.
            let first_state: Vec<f32> = episode.state.iter().step_by(8).copied().collect();
            let written: Vec<f32> = (0..episode.frames).map(|k| (e + k) as f32).collect();
            assert_eq!(first_state, written, "{dataset} episode {e}: its own rows");
            for (camera, feature) in &features {
                let expected = std::fs::read(
                    data.join("reference")
                        .join(dataset)
                        .join(feature)
                        .join(format!("episode_{e}.rgb")),
                )
                .unwrap();
                let frames = episode
                    .cameras
                    .iter()
                    .find(|c| c.name == *camera)
                    .unwrap_or_else(|| panic!("{dataset}: no {camera} camera"));
                assert_eq!(
                    frames.pixels.len(),
                    episode.frames * frames.height * frames.width * 3,
                    "{dataset} episode {e} {feature}: one frame per row"
                );
                let differing = frames
                    .pixels
                    .iter()
                    .zip(&expected)
                    .filter(|(a, b)| a != b)
                    .count();
                assert!(
                    frames.pixels.len() == expected.len() && differing == 0,
                    "{dataset} episode {e} {feature}: {} bytes vs PyAV's {}, {differing} differ",
                    frames.pixels.len(),
                    expected.len()
                );
            }
        }
    }
    // Out of order, as parallel workers ask: the last episode first (a fresh decoder seeks 4.9 s in), then
    // the first, then the last again from the first's decoder (more than 4 s ahead: it seeks). The
    // frames are the same.
    let v30 = open_source(&data.join("good/v30")).unwrap();
    let refs = v30.episodes().unwrap();
    for e in [2usize, 0, 2, 1] {
        let episode = v30.load(&refs[e], e as u32).unwrap();
        let expected = std::fs::read(data.join(format!(
            "reference/v30/observation.images.image/episode_{e}.rgb"
        )))
        .unwrap();
        assert!(
            episode.camera(MAIN_CAMERA).unwrap().pixels == expected,
            "v30 episode {e}, read out of order"
        );
    }
    // Both layouts label end to end; the card names the format and the decoder.
    let dir = fresh_dir("foreign-video-prep");
    for dataset in ["v21", "v30"] {
        let out = dir.join(dataset);
        let result = prep_on(&data.join("good").join(dataset), &out, &[]);
        assert!(
            result.status.success(),
            "{dataset}: {}",
            text(&result.stderr)
        );
        let card = common::read_card(&out);
        let described = card["source"]["description"].as_str().unwrap();
        assert!(
            described.contains("LeRobot") && described.contains("video decoded by OpenCV"),
            "{described}"
        );
        assert_eq!(card["source"]["format"], "lerobot");
    }
    // The format can be named; naming the wrong one fails clearly, naming the path.
    let source = data.join("good/v21");
    let named = prep_on(&source, &dir.join("named"), &["--format", "lerobot"]);
    assert!(named.status.success(), "{}", text(&named.stderr));
    let wrong = prep_on(&source, &dir.join("wrong"), &["--format", "libero-hdf5"]);
    let stderr = text(&wrong.stderr);
    assert!(!wrong.status.success());
    assert!(stderr.contains(source.to_str().unwrap()), "{stderr}");
}

#[test]
fn bad_videos_fail_clearly_naming_file_and_episode() {
    let Some(data) = video_datasets() else { return };
    let dir = fresh_dir("foreign-video-bad");
    for (case, names, says) in [
        (
            "truncated_mp4",
            "observation.images.image/episode_000001.mp4",
            "cannot open the video (missing, truncated",
        ),
        (
            "truncated_frames",
            "observation.images.image/episode_000001.mp4",
            "before the frame of row",
        ),
        (
            "short_video",
            "episode_000001.mp4",
            "the video ends after its frame at 0.800000 s, before the frame of row 9",
        ),
        (
            "missing_video",
            "observation.images.wrist_image/episode_000000.mp4",
            "cannot open the video",
        ),
    ] {
        // --on-error skip: the bad episode is quarantined, the other one labelled.
        let card =
            fails_then_quarantines(&data.join("bad").join(case), &dir.join(case), case, |e| {
                e.contains(names) && e.contains(says) && e.contains("(episode ")
            });
        assert_eq!(card["episodes"], 1, "{case}");
        assert_eq!(card["quarantined"].as_array().unwrap().len(), 1, "{case}");
    }
}

//! `--role`, `--rotate-180` and `--instruction` on datasets written by other tools: the driver, not the
//! reader, decides which stream plays which part, and says what the source offers when a name is wrong.

use super::*;
use deltavla_pipeline::{
    open_source, open_source_as, parse_role_choice, RoleChoices, MAIN_CAMERA, WRIST_CAMERA,
};

fn choices(roles: &[&str]) -> RoleChoices {
    RoleChoices {
        names: roles
            .iter()
            .map(|r| parse_role_choice(r).unwrap())
            .collect(),
        ..Default::default()
    }
}

/// The first episode of `dir`, opened with `choices`.
fn first_episode(dir: &Path, choices: &RoleChoices) -> deltavla_pipeline::Episode {
    let source = open_source_as(dir, None, choices).unwrap();
    let r = &source.episodes().unwrap()[0];
    source.load(r, 0).unwrap()
}

#[test]
fn roles_chosen_on_the_command_line_pick_the_streams() {
    let Some(data) = datasets() else { return };
    let lerobot = data.join("good/lerobot_v2");
    let default = first_episode(&lerobot, &RoleChoices::default());
    let main_feature = open_source(&lerobot).unwrap().roles().main_camera.clone();
    let wrist_feature = open_source(&lerobot)
        .unwrap()
        .roles()
        .wrist_camera
        .clone()
        .unwrap();
    // Swapped cameras: each role now carries the other feature's frames.
    let swapped = first_episode(
        &lerobot,
        &choices(&[
            &format!("main_camera={wrist_feature}"),
            &format!("wrist_camera={main_feature}"),
        ]),
    );
    assert!(
        swapped.camera(MAIN_CAMERA).unwrap().pixels == default.camera(WRIST_CAMERA).unwrap().pixels
    );
    assert!(
        swapped.camera(WRIST_CAMERA).unwrap().pixels == default.camera(MAIN_CAMERA).unwrap().pixels
    );
    // --rotate-180 turns every frame: pixel (y, x) comes from (h-1-y, w-1-x).
    let turned = first_episode(
        &lerobot,
        &RoleChoices {
            rotate_180: true,
            ..Default::default()
        },
    );
    let (a, b) = (
        default.camera(MAIN_CAMERA).unwrap(),
        turned.camera(MAIN_CAMERA).unwrap(),
    );
    let frame = a.height * a.width * 3;
    for (y, x) in [(0, 0), (1, 3), (a.height - 1, 2)] {
        let at = |y: usize, x: usize| (y * a.width + x) * 3;
        let mirrored = at(a.height - 1 - y, a.width - 1 - x);
        assert_eq!(
            b.pixels[at(y, x)..at(y, x) + 3],
            a.pixels[mirrored..mirrored + 3]
        );
        assert_eq!(
            b.pixels[frame + at(y, x)],
            a.pixels[frame + mirrored],
            "every frame is turned"
        );
    }
    // HDF5: the state joins datasets by default (ee_states+gripper_states, 8 values); one dataset alone
    // is its first 6; --instruction replaces the file's.
    let hdf5 = data.join("good/hdf5");
    let joined = first_episode(&hdf5, &RoleChoices::default());
    let mut ee_only = choices(&["state=ee_states"]);
    ee_only.instruction = Some("put the bowl away".into());
    let ee = first_episode(&hdf5, &ee_only);
    assert_eq!((joined.state_dim, ee.state_dim), (8, 6));
    for t in 0..ee.frames {
        assert_eq!(
            ee.state[t * 6..t * 6 + 6],
            joined.state[t * 8..t * 8 + 6],
            "row {t}"
        );
    }
    assert_eq!(ee.instruction, "put the bowl away");
    assert_ne!(joined.instruction, ee.instruction);
}

#[test]
fn a_wrong_role_name_fails_before_any_episode_listing_what_the_source_has() {
    let Some(data) = datasets() else { return };
    let out = fresh_dir("foreign-roles-bad");
    let result = prep_on(
        &data.join("good/hdf5"),
        &out,
        &["--role", "state=ee_states+joint_velocities"],
    );
    let stderr = text(&result.stderr);
    assert!(!result.status.success());
    assert!(
        stderr.contains("--role state=ee_states+joint_velocities")
            && stderr.contains("ee_states")
            && stderr.contains("gripper_states")
            && !stderr.contains("panicked"),
        "{stderr}"
    );
    assert!(!out.join("shards").exists(), "nothing is written");
    let typo = prep_on(
        &data.join("good/hdf5"),
        &out,
        &["--role", "camera=agentview_rgb"],
    );
    assert!(
        text(&typo.stderr).contains("main_camera, wrist_camera"),
        "{}",
        text(&typo.stderr)
    );
}

//! One canonical image orientation for every source: upright, as LeRobot's and RLDS's LIBERO copies store
//! frames. The original LIBERO HDF5 files (and the LIBERO simulator's renders) are upside-down (rotated 180°):
//! `prep` turns them on ingest and `train serve` turns simulator observations with the same functions.

/// The orientation every shard uses, as recorded in the data card.
pub const CANONICAL_ORIENTATION: &str =
    "upright (as in the LeRobot and RLDS LIBERO copies); raw LIBERO HDF5 frames are rotated 180° on ingest";

/// Rotates each `height × width` RGB frame of `pixels` by 180° in place.
pub fn rotate_180(pixels: &mut [u8], height: usize, width: usize) {
    let frame = height * width * 3;
    if frame == 0 {
        return;
    }
    for image in pixels.chunks_exact_mut(frame) {
        let pixels_in_frame = height * width;
        for i in 0..pixels_in_frame / 2 {
            let j = pixels_in_frame - 1 - i;
            for c in 0..3 {
                image.swap(i * 3 + c, j * 3 + c);
            }
        }
    }
}

/// Rotates each `height × width` single-channel plane of `values` by 180° in place.
pub fn rotate_180_plane(values: &mut [u8], height: usize, width: usize) {
    let plane = height * width;
    if plane == 0 {
        return;
    }
    for image in values.chunks_exact_mut(plane) {
        image.reverse();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotating_twice_is_the_identity_and_corners_swap() {
        let original: Vec<u8> = (0..2 * 3 * 4 * 3).map(|v| v as u8).collect();
        let mut rotated = original.clone();
        rotate_180(&mut rotated, 3, 4);
        assert_eq!(
            &rotated[0..3],
            &original[33..36],
            "top-left takes bottom-right"
        );
        rotate_180(&mut rotated, 3, 4);
        assert_eq!(rotated, original);
    }
}

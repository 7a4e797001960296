//! The image preprocessing of the three label models and of OpenVLA's processor, each a WGSL launcher plus a
//! CPU reference (Pillow's resize, which SAM and OpenVLA share, is `pil_resize.rs`).

mod cotracker;
mod cotracker_reference;
mod depth_anything;
mod depth_anything_reference;
mod openvla;
mod openvla_reference;
pub(crate) mod pil_resize;
mod sam;
mod sam_reference;

pub use cotracker::{CotrackerPreprocess, ValueRange};
pub use depth_anything::DepthAnythingPreprocess;
pub use openvla::{pixel_value as openvla_pixel_value, OpenvlaPreprocess, OpenvlaPreprocessed};
pub use sam::{SamPreprocess, SamPreprocessed};

#[cfg(test)]
mod tests {
    use crate::testing::{shared_gpu, synthetic_frames};
    use crate::{Engine, FrameBatch, KernelError};

    use super::*;

    /// A batch split to respect a small buffer limit gives exactly the output of one big dispatch.
    #[test]
    fn chunked_batches_match_a_single_dispatch() {
        let gpu = shared_gpu();
        let pixels = synthetic_frames(5, 32, 40, 3);
        let batch = FrameBatch::new("test", 5, 32, 40, &pixels).unwrap();

        let depth = DepthAnythingPreprocess::with_input_size(28);
        let whole = depth.run(Engine::Wgpu(gpu), &batch).unwrap();
        let one_frame_bytes = (3 * 28 * 35 * 4) as u64;
        let chunked = depth.run_gpu(gpu, &batch, one_frame_bytes * 2 + 4).unwrap();
        assert_eq!(whole, chunked);

        let sam = SamPreprocess::with_target_length(48);
        let whole = sam.run(Engine::Wgpu(gpu), &batch).unwrap();
        let chunked = sam
            .run_gpu(gpu, &batch, (3 * 48 * 48 * 4) as u64 + 4)
            .unwrap();
        assert_eq!(whole, chunked);

        let openvla = OpenvlaPreprocess::new(20);
        let whole = openvla.run(Engine::Wgpu(gpu), &batch).unwrap();
        let chunked = openvla
            .run_gpu(gpu, &batch, (6 * 20 * 20 * 4) as u64 + 4)
            .unwrap();
        assert_eq!(whole, chunked);

        let cotracker = CotrackerPreprocess {
            height: 24,
            width: 36,
            range: ValueRange::SignedUnit,
        };
        let whole = cotracker.run(Engine::Wgpu(gpu), &batch).unwrap();
        let chunked = cotracker
            .run_gpu(gpu, &batch, (3 * 24 * 36 * 4) as u64 * 3 + 4)
            .unwrap();
        assert_eq!(whole, chunked);
    }

    #[test]
    fn a_frame_larger_than_the_buffer_limit_is_a_clear_error() {
        let gpu = shared_gpu();
        let pixels = synthetic_frames(1, 32, 32, 4);
        let batch = FrameBatch::new("test", 1, 32, 32, &pixels).unwrap();
        let err = DepthAnythingPreprocess::with_input_size(28)
            .run_gpu(gpu, &batch, 1000)
            .unwrap_err();
        assert!(matches!(err, KernelError::FrameTooLarge { .. }), "{err}");
    }
}

//! The output of the f32 preprocessing kernels: planar (CHW) frames.

/// `frames × channels × height × width` f32 values, frame-major, each channel a contiguous plane.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanarBatch {
    pub frames: usize,
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub data: Vec<f32>,
}

impl PlanarBatch {
    pub fn zeros(frames: usize, channels: usize, height: usize, width: usize) -> Self {
        PlanarBatch {
            frames,
            channels,
            height,
            width,
            data: vec![0.0; frames * channels * height * width],
        }
    }

    #[inline]
    pub fn offset(&self, frame: usize, channel: usize, y: usize, x: usize) -> usize {
        ((frame * self.channels + channel) * self.height + y) * self.width + x
    }

    /// Values of one frame, all channels.
    pub fn frame(&self, frame: usize) -> &[f32] {
        let size = self.channels * self.height * self.width;
        &self.data[frame * size..(frame + 1) * size]
    }
}

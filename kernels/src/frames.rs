//! A batch of same-sized RGB frames, as every preprocessing kernel takes them.

use crate::error::{KernelError, Result};

/// `frames` images of `height × width` RGB pixels, u8, interleaved (HWC), stored back to back.
#[derive(Debug, Clone, Copy)]
pub struct FrameBatch<'a> {
    pub frames: usize,
    pub height: usize,
    pub width: usize,
    pub pixels: &'a [u8],
}

impl<'a> FrameBatch<'a> {
    /// Checks the batch is non-empty and that `pixels` holds exactly `frames × height × width × 3` bytes.
    pub fn new(
        kernel: &str,
        frames: usize,
        height: usize,
        width: usize,
        pixels: &'a [u8],
    ) -> Result<Self> {
        if frames == 0 {
            return Err(KernelError::invalid(
                kernel,
                "empty batch: at least one frame is needed",
            ));
        }
        if height == 0 || width == 0 {
            return Err(KernelError::invalid(
                kernel,
                format!("zero-sized image ({height}×{width}): frames need at least one pixel"),
            ));
        }
        let expected = frames
            .checked_mul(height)
            .and_then(|n| n.checked_mul(width))
            .and_then(|n| n.checked_mul(3))
            .ok_or_else(|| KernelError::invalid(kernel, "batch size overflows"))?;
        if pixels.len() != expected {
            return Err(KernelError::invalid(
                kernel,
                format!(
                    "{} bytes given for {frames} RGB frames of {height}×{width}, which need {expected}",
                    pixels.len()
                ),
            ));
        }
        Ok(FrameBatch {
            frames,
            height,
            width,
            pixels,
        })
    }

    /// The same batch, checked again: its fields are public, so a caller may have built one by hand.
    pub fn validated(&self, kernel: &str) -> Result<FrameBatch<'a>> {
        FrameBatch::new(kernel, self.frames, self.height, self.width, self.pixels)
    }

    pub fn frame_bytes(&self) -> usize {
        self.height * self.width * 3
    }

    /// Frames `start..end` as a batch of their own (for splitting work that would exceed a buffer limit).
    pub fn slice(&self, start: usize, end: usize) -> FrameBatch<'a> {
        let bytes = self.frame_bytes();
        FrameBatch {
            frames: end - start,
            height: self.height,
            width: self.width,
            pixels: &self.pixels[start * bytes..end * bytes],
        }
    }

    /// Pixel value at (frame, y, x, channel).
    #[inline]
    pub fn at(&self, frame: usize, y: usize, x: usize, channel: usize) -> u8 {
        self.pixels[((frame * self.height + y) * self.width + x) * 3 + channel]
    }
}

//! Splitting a frame batch so that no buffer exceeds the device's binding limit (128 MiB on lavapipe).

use crate::error::{KernelError, Result};

/// Largest number of frames per dispatch such that each per-frame buffer size times that count fits `limit`.
pub fn frames_per_chunk(kernel: &str, per_frame_bytes: &[u64], limit: u64) -> Result<usize> {
    let largest = per_frame_bytes.iter().copied().max().unwrap_or(0).max(1);
    // Buffers are rounded up to whole words: leave room for that.
    let usable = limit.saturating_sub(4);
    if largest > usable {
        return Err(KernelError::FrameTooLarge {
            kernel: kernel.to_string(),
            bytes: largest,
            limit,
        });
    }
    Ok((usable / largest) as usize)
}

/// `(start, end)` frame ranges of at most `chunk` frames covering `0..frames`.
pub fn chunks(frames: usize, chunk: usize) -> impl Iterator<Item = (usize, usize)> {
    let step = chunk.max(1);
    (0..frames)
        .step_by(step)
        .map(move |start| (start, (start + step).min(frames)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_cover_every_frame_once() {
        let ranges: Vec<_> = chunks(10, 4).collect();
        assert_eq!(ranges, vec![(0, 4), (4, 8), (8, 10)]);
        assert_eq!(frames_per_chunk("k", &[100, 300], 1000).unwrap(), 3);
        assert!(matches!(
            frames_per_chunk("k", &[2000], 1000),
            Err(KernelError::FrameTooLarge { .. })
        ));
    }
}

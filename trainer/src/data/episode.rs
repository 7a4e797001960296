//! One episode read from its row group: only the columns the phase needs, frames decoded and resized to the
//! model's image size and kept as u8, label columns turned into the PWKE targets.

use arrow_array::{Array, BinaryArray, FixedSizeListArray, Float16Array, Float32Array, UInt8Array};
use deltavla_core::schema::{camera, column};

use super::index::{read_row_group, typed, DatasetIndex, DepthRange, EpisodeEntry};
use crate::error::{Result, TrainError};

/// Side of the grid the depth labels are pooled to for the PWKE depth decoder (Eq. 4 asks for a map; 16 is
/// the SAM features' grid too).
pub const DEPTH_GRID: usize = 16;

/// What a phase reads from an episode besides the main camera's frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wanted {
    /// Motion masks, depth and semantics (the PWKE targets), where the shards have them.
    pub labels: bool,
    pub actions: bool,
    /// The proprioceptive state (`observation.state`).
    pub state: bool,
    /// The wrist camera's frames.
    pub wrist: bool,
    /// Depth and semantic labels at t+n too (the policy's targets under Table IX's "future"), not only
    /// at t (motion masks always come at both).
    pub future_labels: bool,
}

/// An episode in memory, as the batch assembler uses it.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadedEpisode {
    pub frames: usize,
    pub image_size: usize,
    /// `frames × 3 × size × size`, planar RGB.
    pub images: Vec<u8>,
    /// `frames × action_dim` (empty unless wanted).
    pub actions: Vec<f32>,
    /// `frames × state_dim` (empty unless wanted).
    pub state: Vec<f32>,
    /// The wrist camera's frames like `images` (empty unless wanted).
    pub wrist_images: Vec<u8>,
    /// `frames × cells²`, 0/1.
    pub motion_mask: Option<Vec<u8>>,
    /// `frames × DEPTH_GRID²`: the relative inverse depth averaged over a `DEPTH_GRID`² grid, scaled to
    /// [0, 1] by the dataset's depth range (one scale for the whole set, not per frame).
    pub depth: Option<Vec<f32>>,
    /// `frames × G² × C` (cell-major), the stored SAM feature map as f16 bits (a 16² × 256 map is 128 KiB
    /// per frame this way, half its f32 size).
    pub semantics: Option<Vec<u16>>,
    /// Batches take the depth and semantic labels at t+n too ([`Wanted::future_labels`]).
    pub future_labels: bool,
}

/// How frames are resized to the model's square input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameResize {
    /// The loader's bilinear filter (`resize_planar_u8`; the from-scratch model).
    Bilinear,
    /// OpenVLA's processor (`resize-naive`): Pillow's 8-bit BICUBIC, bit for bit
    /// (`deltavla_kernels::preprocess::OpenvlaPreprocess`; its GPU launcher gives the same bytes).
    PillowBicubic,
}

/// The frames' size (`size`²) and how they are brought to it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameSize {
    pub size: usize,
    pub resize: FrameResize,
}

impl FrameSize {
    /// Bilinear to `size`².
    pub fn bilinear(size: usize) -> FrameSize {
        FrameSize {
            size,
            resize: FrameResize::Bilinear,
        }
    }

    /// Resizes one HWC RGB frame to planar `3 × size²` u8, appended to `out`.
    pub fn resize(
        self,
        rgb: &[u8],
        height: usize,
        width: usize,
        out: &mut Vec<u8>,
    ) -> std::result::Result<(), String> {
        match self.resize {
            FrameResize::Bilinear => {
                resize_planar_u8(rgb, height, width, self.size, out);
                Ok(())
            }
            FrameResize::PillowBicubic => {
                let hwc = deltavla_kernels::preprocess::OpenvlaPreprocess::new(self.size)
                    .resize_rgb(rgb, height, width)
                    .map_err(|e| e.to_string())?;
                let plane = self.size * self.size;
                let start = out.len();
                out.resize(start + 3 * plane, 0);
                for (p, px) in hwc.chunks_exact(3).enumerate() {
                    for c in 0..3 {
                        out[start + c * plane + p] = px[c];
                    }
                }
                Ok(())
            }
        }
    }
}

/// Reads episode `entry` of `index`, with frames at `frame.size`².
pub fn read_episode(
    index: &DatasetIndex,
    entry: &EpisodeEntry,
    frame: FrameSize,
    wanted: Wanted,
) -> Result<LoadedEpisode> {
    let image_size = frame.size;
    let path = &index.files[entry.file];
    let image_column = column::image(camera::MAIN);
    let wrist_column = column::image(camera::WRIST);
    let mut names = vec![image_column.as_str()];
    if wanted.wrist {
        names.push(wrist_column.as_str());
    }
    if wanted.actions {
        names.push(column::ACTION);
    }
    if wanted.state {
        names.push(column::STATE);
    }
    if wanted.labels {
        names.extend([column::MOTION_MASK, column::DEPTH, column::SEMANTICS]);
    }
    let batches = read_row_group(&index.readers[entry.file], path, entry.row_group, &names)?;
    let in_episode = |reason: String| {
        TrainError::shards(
            path,
            format!("episode {} ({}): {reason}", entry.index, entry.key),
        )
    };
    let layout = &index.layout;
    let mut episode = LoadedEpisode {
        frames: 0,
        image_size,
        images: Vec::with_capacity(entry.frames * 3 * image_size * image_size),
        actions: Vec::new(),
        state: Vec::new(),
        wrist_images: Vec::new(),
        motion_mask: (wanted.labels && index.labels.motion).then(Vec::new),
        depth: (wanted.labels && index.labels.depth).then(Vec::new),
        semantics: (wanted.labels && index.labels.semantics).then(Vec::new),
        future_labels: wanted.future_labels,
    };
    for batch in &batches {
        let cameras = [(&image_column, true), (&wrist_column, wanted.wrist)];
        for (name, read) in cameras {
            if !read {
                continue;
            }
            let frames = typed::<BinaryArray>(batch, name, path)?;
            let out = if *name == image_column {
                &mut episode.images
            } else {
                &mut episode.wrist_images
            };
            for row in 0..batch.num_rows() {
                let decoded = image::load_from_memory(frames.value(row))
                    .map_err(|e| {
                        in_episode(format!(
                            "{name} frame {}: bad PNG: {e}",
                            episode.frames + row
                        ))
                    })?
                    .to_rgb8();
                frame
                    .resize(
                        decoded.as_raw(),
                        decoded.height() as usize,
                        decoded.width() as usize,
                        out,
                    )
                    .map_err(|e| {
                        in_episode(format!("{name} frame {}: {e}", episode.frames + row))
                    })?;
            }
        }
        if wanted.actions {
            let values = list_f32(batch, column::ACTION, path)?;
            episode.actions.extend_from_slice(values);
        }
        if wanted.state {
            let values = list_f32(batch, column::STATE, path)?;
            episode.state.extend_from_slice(values);
        }
        if let Some(out) = episode.motion_mask.as_mut() {
            let list = typed::<FixedSizeListArray>(batch, column::MOTION_MASK, path)?;
            let values = list
                .values()
                .as_any()
                .downcast_ref::<UInt8Array>()
                .ok_or_else(|| in_episode(format!("{} is not a u8 list", column::MOTION_MASK)))?;
            out.extend_from_slice(values.values());
        }
        if let (Some(out), Some([h, w]), Some(range)) = (
            episode.depth.as_mut(),
            layout.depth_shape,
            index.depth_range,
        ) {
            let values = list_f16(batch, column::DEPTH, path)?;
            for frame in values.chunks_exact(h * w) {
                out.extend(depth_targets(frame, h, w, range));
            }
        }
        if let (Some(out), Some(shape)) = (episode.semantics.as_mut(), &layout.semantic_shape) {
            let channels = shape[0].max(1);
            let bits = list_f16_bits(batch, column::SEMANTICS, path)?;
            for frame in bits.chunks_exact(shape.iter().product::<usize>().max(1)) {
                out.extend(cell_major(frame, channels));
            }
        }
        episode.frames += batch.num_rows();
    }
    if episode.frames != entry.frames {
        return Err(in_episode(format!(
            "{} frames read, the index says {}",
            episode.frames, entry.frames
        )));
    }
    if wanted.actions && episode.actions.len() != entry.frames * layout.action_dim {
        return Err(in_episode("the action column is short".into()));
    }
    if wanted.state && episode.state.len() != entry.frames * layout.state_dim {
        return Err(in_episode(format!("the {} column is short", column::STATE)));
    }
    Ok(episode)
}

/// `[height, width]` of the first frame of `camera` in `entry` (the size the dataset's frames were stored at;
/// a served policy reports it so a simulator client can render at the same size).
pub fn frame_size(index: &DatasetIndex, entry: &EpisodeEntry, camera: &str) -> Result<[usize; 2]> {
    let path = &index.files[entry.file];
    let name = column::image(camera);
    let batches = read_row_group(&index.readers[entry.file], path, entry.row_group, &[&name])?;
    let frames = batches
        .iter()
        .find(|b| b.num_rows() > 0)
        .ok_or_else(|| {
            TrainError::shards(
                path,
                format!("episode {} ({}) has no frames", entry.index, entry.key),
            )
        })
        .and_then(|b| typed::<BinaryArray>(b, &name, path))?;
    let decoded = image::load_from_memory(frames.value(0)).map_err(|e| {
        TrainError::shards(
            path,
            format!(
                "episode {} ({}): {name} frame 0: bad PNG: {e}",
                entry.index, entry.key
            ),
        )
    })?;
    Ok([decoded.height() as usize, decoded.width() as usize])
}

fn list_f32<'a>(
    batch: &'a arrow_array::RecordBatch,
    name: &str,
    path: &std::path::Path,
) -> Result<&'a [f32]> {
    let list = typed::<FixedSizeListArray>(batch, name, path)?;
    list.values()
        .as_any()
        .downcast_ref::<Float32Array>()
        .map(|v| v.values().as_ref())
        .ok_or_else(|| TrainError::shards(path, format!("column '{name}' is not an f32 list")))
}

/// A float16 list column's values.
fn list_f16_values<'a>(
    batch: &'a arrow_array::RecordBatch,
    name: &str,
    path: &std::path::Path,
) -> Result<&'a [half::f16]> {
    let list = typed::<FixedSizeListArray>(batch, name, path)?;
    list.values()
        .as_any()
        .downcast_ref::<Float16Array>()
        .map(|v| v.values().as_ref())
        .ok_or_else(|| TrainError::shards(path, format!("column '{name}' is not a float16 list")))
}

/// A float16 list column's values as f32, in row order.
fn list_f16(
    batch: &arrow_array::RecordBatch,
    name: &str,
    path: &std::path::Path,
) -> Result<Vec<f32>> {
    Ok(list_f16_values(batch, name, path)?
        .iter()
        .map(|v| v.to_f32())
        .collect())
}

/// A float16 list column's values as their bit patterns, in row order.
fn list_f16_bits(
    batch: &arrow_array::RecordBatch,
    name: &str,
    path: &std::path::Path,
) -> Result<Vec<u16>> {
    Ok(list_f16_values(batch, name, path)?
        .iter()
        .map(|v| v.to_bits())
        .collect())
}

/// `[C, G, G]` channel-major values → `[G², C]` cell-major (each cell's features together, as the
/// decoder's mask tokens produce them).
fn cell_major(frame: &[u16], channels: usize) -> Vec<u16> {
    let cells = frame.len() / channels;
    (0..cells * channels)
        .map(|i| frame[(i % channels) * cells + i / channels])
        .collect()
}

/// `[H, W]` depth → `DEPTH_GRID`² cell means, mapped to [0, 1] by the dataset's range.
fn depth_targets(values: &[f32], height: usize, width: usize, range: DepthRange) -> Vec<f32> {
    let n = DEPTH_GRID;
    let span = |i: usize, size: usize| {
        let start = i * size / n;
        (start, ((i + 1) * size / n).max(start + 1).min(size))
    };
    let scale = (range.max - range.min).max(f32::MIN_POSITIVE);
    let mut cells = vec![0f32; n * n];
    for cy in 0..n {
        let (y0, y1) = span(cy, height);
        for cx in 0..n {
            let (x0, x1) = span(cx, width);
            let mut sum = 0f64;
            for y in y0..y1 {
                for x in x0..x1 {
                    sum += f64::from(values[y * width + x]);
                }
            }
            let mean = (sum / ((y1 - y0) * (x1 - x0)).max(1) as f64) as f32;
            cells[cy * n + cx] = (mean - range.min) / scale;
        }
    }
    cells
}

/// Bilinear resize of an RGB u8 image to `size × size`, planar, rounded back to u8 (frames stay a quarter
/// of their f32 size in memory; the batch assembler scales them to [0, 1]).
pub(crate) fn resize_planar_u8(
    rgb: &[u8],
    height: usize,
    width: usize,
    size: usize,
    out: &mut Vec<u8>,
) {
    let start = out.len();
    out.resize(start + 3 * size * size, 0);
    let source = |dst: usize, src: usize| {
        let s = ((dst as f32 + 0.5) * src as f32 / size as f32 - 0.5).clamp(0.0, (src - 1) as f32);
        let (i0, f) = (s.floor() as usize, s - s.floor());
        (i0, (i0 + 1).min(src - 1), f)
    };
    for c in 0..3 {
        for y in 0..size {
            let (y0, y1, fy) = source(y, height);
            for x in 0..size {
                let (x0, x1, fx) = source(x, width);
                let at = |yy: usize, xx: usize| f32::from(rgb[(yy * width + xx) * 3 + c]);
                let v = (1.0 - fy) * ((1.0 - fx) * at(y0, x0) + fx * at(y0, x1))
                    + fy * ((1.0 - fx) * at(y1, x0) + fx * at(y1, x1));
                out[start + (c * size + y) * size + x] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resizing_to_the_same_size_keeps_every_pixel() {
        let (h, w) = (5, 7);
        let rgb: Vec<u8> = (0..h * w * 3).map(|i| (i * 37 % 256) as u8).collect();
        let mut out = Vec::new();
        // Non-square sources are resized to a square; a square one of the same size is unchanged.
        let square: Vec<u8> = rgb[..5 * 5 * 3].to_vec();
        resize_planar_u8(&square, 5, 5, 5, &mut out);
        for c in 0..3 {
            for p in 0..25 {
                assert_eq!(out[c * 25 + p], square[p * 3 + c]);
            }
        }
        out.clear();
        resize_planar_u8(&rgb, h, w, 4, &mut out);
        assert_eq!(out.len(), 3 * 16);
    }

    #[test]
    fn openvla_frames_are_the_processors_resize_in_planar_layout() {
        let (h, w) = (37, 51);
        let rgb: Vec<u8> = (0..h * w * 3).map(|i| (i * 53 % 251) as u8).collect();
        let frame = FrameSize {
            size: 24,
            resize: FrameResize::PillowBicubic,
        };
        let mut out = vec![9u8; 2]; // appended after what is already there
        frame.resize(&rgb, h, w, &mut out).unwrap();
        assert_eq!(out.len(), 2 + 3 * 24 * 24);
        let batch = deltavla_kernels::FrameBatch::new("t", 1, h, w, &rgb).unwrap();
        let processed = deltavla_kernels::preprocess::OpenvlaPreprocess::new(24)
            .run(deltavla_kernels::Engine::CpuReference, &batch)
            .unwrap();
        for p in 0..24 * 24 {
            for c in 0..3 {
                assert_eq!(out[2 + c * 576 + p], processed.resized[p * 3 + c]);
            }
        }
        // Not the bilinear resize.
        let mut bilinear = Vec::new();
        FrameSize::bilinear(24)
            .resize(&rgb, h, w, &mut bilinear)
            .unwrap();
        assert_ne!(bilinear, out[2..]);
        // A frame whose bytes do not match its size is an error, not a panic.
        assert!(frame.resize(&rgb[..10], h, w, &mut out).is_err());
    }

    #[test]
    fn depth_cells_are_means_in_the_dataset_range() {
        let (h, w) = (2 * DEPTH_GRID, 2 * DEPTH_GRID);
        // Left half 1, right half 3, on a dataset whose depth runs from 1 to 5.
        let values: Vec<f32> = (0..h * w)
            .map(|i| if i % w < w / 2 { 1.0 } else { 3.0 })
            .collect();
        let cells = depth_targets(&values, h, w, DepthRange { min: 1.0, max: 5.0 });
        assert_eq!(cells.len(), DEPTH_GRID * DEPTH_GRID);
        assert_eq!(cells[0], 0.0);
        assert_eq!(cells[DEPTH_GRID - 1], 0.5);
    }

    #[test]
    fn semantic_maps_become_cell_major() {
        // Two channels over four cells: [c0: 0 1 2 3, c1: 10 11 12 13].
        let frame = [0u16, 1, 2, 3, 10, 11, 12, 13];
        assert_eq!(cell_major(&frame, 2), vec![0, 10, 1, 11, 2, 12, 3, 13]);
    }
}

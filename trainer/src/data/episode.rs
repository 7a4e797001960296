//! One episode read from its row group: only the columns the phase needs, frames decoded and resized to the
//! model's image size and kept as u8, label columns turned into the PWKE targets.

use arrow_array::{Array, BinaryArray, FixedSizeListArray, Float16Array, Float32Array, UInt8Array};
use deltavla_core::schema::{camera, column};

use super::index::{read_row_group, typed, DatasetIndex, EpisodeEntry};
use crate::error::{Result, TrainError};

/// Side of the grid the depth labels are pooled to for the PWKE depth decoder.
pub const DEPTH_CELLS: usize = 8;

/// What a phase reads from an episode besides the main camera's frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wanted {
    /// Motion masks, depth and semantics (the PWKE targets), where the shards have them.
    pub labels: bool,
    pub actions: bool,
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
    /// `frames × cells²`, 0/1.
    pub motion_mask: Option<Vec<u8>>,
    /// `frames × DEPTH_CELLS²`: the relative inverse depth averaged over a `DEPTH_CELLS`² grid and divided by
    /// the frame's largest cell (Depth-Anything's scale is arbitrary per frame).
    pub depth: Option<Vec<f32>>,
    /// `frames × C`: the SAM features averaged over their grid.
    pub semantics: Option<Vec<f32>>,
}

/// Reads episode `entry` of `index`, with frames at `image_size`².
pub fn read_episode(
    index: &DatasetIndex,
    entry: &EpisodeEntry,
    image_size: usize,
    wanted: Wanted,
) -> Result<LoadedEpisode> {
    let path = &index.files[entry.file];
    let image_column = column::image(camera::MAIN);
    let mut names = vec![image_column.as_str()];
    if wanted.actions {
        names.push(column::ACTION);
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
        motion_mask: (wanted.labels && index.labels.motion).then(Vec::new),
        depth: (wanted.labels && index.labels.depth).then(Vec::new),
        semantics: (wanted.labels && index.labels.semantics).then(Vec::new),
    };
    for batch in &batches {
        let images = typed::<BinaryArray>(batch, &image_column, path)?;
        for row in 0..batch.num_rows() {
            let decoded = image::load_from_memory(images.value(row))
                .map_err(|e| in_episode(format!("frame {}: bad PNG: {e}", episode.frames + row)))?
                .to_rgb8();
            resize_planar_u8(
                decoded.as_raw(),
                decoded.height() as usize,
                decoded.width() as usize,
                image_size,
                &mut episode.images,
            );
        }
        if wanted.actions {
            let values = list_f32(batch, column::ACTION, path)?;
            episode.actions.extend_from_slice(values);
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
        if let (Some(out), Some([h, w])) = (episode.depth.as_mut(), layout.depth_shape) {
            let values = list_f16(batch, column::DEPTH, path)?;
            for frame in values.chunks_exact(h * w) {
                out.extend(depth_targets(frame, h, w));
            }
        }
        if let (Some(out), Some(shape)) = (episode.semantics.as_mut(), &layout.semantic_shape) {
            let per_frame: usize = shape.iter().product();
            let values = list_f16(batch, column::SEMANTICS, path)?;
            for frame in values.chunks_exact(per_frame.max(1)) {
                out.extend(semantic_targets(frame, shape[0]));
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
    Ok(episode)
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

/// A float16 list column's values as f32, in row order.
fn list_f16(
    batch: &arrow_array::RecordBatch,
    name: &str,
    path: &std::path::Path,
) -> Result<Vec<f32>> {
    let list = typed::<FixedSizeListArray>(batch, name, path)?;
    let values = list
        .values()
        .as_any()
        .downcast_ref::<Float16Array>()
        .ok_or_else(|| {
            TrainError::shards(path, format!("column '{name}' is not a float16 list"))
        })?;
    Ok(values.values().iter().map(|v| v.to_f32()).collect())
}

/// `[H, W]` depth → `DEPTH_CELLS`² cell means, scaled so the largest is 1 (all-zero frames stay 0).
fn depth_targets(values: &[f32], height: usize, width: usize) -> Vec<f32> {
    let n = DEPTH_CELLS;
    let span = |i: usize, size: usize| {
        let start = i * size / n;
        (start, ((i + 1) * size / n).max(start + 1).min(size))
    };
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
            cells[cy * n + cx] = (sum / ((y1 - y0) * (x1 - x0)).max(1) as f64) as f32;
        }
    }
    let max = cells.iter().cloned().fold(0f32, f32::max);
    if max > 0.0 {
        cells.iter_mut().for_each(|v| *v /= max);
    }
    cells
}

/// `[C, G, G]` features → the `C` channel means.
fn semantic_targets(values: &[f32], channels: usize) -> Vec<f32> {
    let per_channel = (values.len() / channels.max(1)).max(1);
    values
        .chunks_exact(per_channel)
        .map(|c| c.iter().sum::<f32>() / per_channel as f32)
        .collect()
}

/// Bilinear resize of an RGB u8 image to `size × size`, planar, rounded back to u8 (frames stay a quarter
/// of their f32 size in memory; the batch assembler scales them to [0, 1]).
fn resize_planar_u8(rgb: &[u8], height: usize, width: usize, size: usize, out: &mut Vec<u8>) {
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
    fn depth_cells_are_means_scaled_to_the_largest() {
        let (h, w) = (16, 16);
        let values: Vec<f32> = (0..h * w)
            .map(|i| if i % w < 8 { 1.0 } else { 3.0 })
            .collect();
        let cells = depth_targets(&values, h, w);
        assert_eq!(cells.len(), DEPTH_CELLS * DEPTH_CELLS);
        assert!((cells[0] - 1.0 / 3.0).abs() < 1e-6);
        assert!((cells[DEPTH_CELLS - 1] - 1.0).abs() < 1e-6);
        assert_eq!(semantic_targets(&[1.0, 3.0, 5.0, 7.0], 2), vec![2.0, 6.0]);
    }
}

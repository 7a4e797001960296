//! Pyramidal Lucas–Kanade tracking of query points between frame pairs: configuration, pyramid layout and the
//! GPU launcher (`wgsl/gray_pyramid.wgsl`, `wgsl/lucas_kanade.wgsl`). The CPU reference is in
//! `lucas_kanade_reference.rs` and follows the same arithmetic step by step.

use crate::chunking::frames_per_chunk;
use crate::device::GpuDevice;
use crate::error::{KernelError, Result};
use crate::frames::FrameBatch;
use crate::harness::{Access, CommandBatch, DispatchGrid};
use crate::planar::PlanarBatch;
use crate::preprocess::CotrackerPreprocess;
use crate::resample_f32::GpuResample;
use crate::Engine;

pub const KERNEL: &str = "lucas_kanade";
const PYRAMID_SOURCE: &str = include_str!("../wgsl/gray_pyramid.wgsl");
const TRACK_SOURCE: &str = include_str!("../wgsl/lucas_kanade.wgsl");
const WORKGROUP: u32 = 64;
pub const MAX_LEVELS: usize = 6;
pub const MAX_RADIUS: usize = 7;
/// Gauss–Newton iterations per level at most (OpenCV's default criteria stop at 30 too). lavapipe ends
/// all of a shader invocation's loops once they have run 65,535 iterations together, silently, and the
/// tracker's window loops run over 240 per iteration per level at the widest window: at MAX_LEVELS and
/// MAX_RADIUS with epsilon 0, 40 iterations already moved lavapipe's tracks 0.05 px from the CPU
/// reference's and 42 by 15 px, while 32 agreed (tests/tracking.rs).
pub const MAX_ITERATIONS: usize = 30;

#[derive(Debug, Clone, PartialEq)]
pub struct LucasKanade {
    /// Pyramid levels (1 = no pyramid); each level halves the size.
    pub levels: usize,
    /// Window half-size: the window is (2r+1)² pixels.
    pub radius: usize,
    /// Gauss–Newton iterations per level at most.
    pub iterations: usize,
    /// Stop iterating when the update is shorter than this (pixels of the level).
    pub epsilon: f32,
    /// A point is visible only if the smaller eigenvalue of its structure tensor, divided by the window size,
    /// exceeds this (squared grey levels per pixel): flat regions cannot be tracked.
    pub min_eigen: f32,
    /// ... and if the mean absolute grey-level residual after tracking is below this.
    pub max_residual: f32,
}

impl Default for LucasKanade {
    fn default() -> Self {
        LucasKanade {
            levels: 3,
            radius: 5,
            iterations: 10,
            epsilon: 0.01,
            min_eigen: 1.0,
            max_residual: 12.0,
        }
    }
}

/// Results for `pairs × queries` tracks, pair-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracks {
    pub pairs: usize,
    pub queries: usize,
    /// (dx, dy) in level-0 pixels.
    pub displacement: Vec<[f32; 2]>,
    pub visible: Vec<bool>,
    /// Mean absolute grey-level residual of the final window.
    pub residual: Vec<f32>,
}

/// Where a window's planes come from: planes already on the host, or frames resized on the device.
enum WindowSource<'a> {
    Planes(&'a PlanarBatch),
    Frames {
        batch: &'a FrameBatch<'a>,
        resample: &'a GpuResample<'a>,
    },
}

/// Frames, height and width of the RGB planes being tracked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct PlanesShape {
    pub frames: usize,
    pub height: usize,
    pub width: usize,
}

impl PlanesShape {
    pub(crate) fn of(planes: &PlanarBatch) -> PlanesShape {
        PlanesShape {
            frames: planes.frames,
            height: planes.height,
            width: planes.width,
        }
    }
}

/// Level sizes and offsets inside one frame's pyramid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct LevelLayout {
    pub offset: usize,
    pub width: usize,
    pub height: usize,
}

pub(crate) fn pyramid_layout(
    width: usize,
    height: usize,
    levels: usize,
) -> (Vec<LevelLayout>, usize) {
    let mut out = Vec::with_capacity(levels);
    let (mut w, mut h, mut offset) = (width, height, 0);
    for _ in 0..levels {
        out.push(LevelLayout {
            offset,
            width: w,
            height: h,
        });
        offset += w * h;
        w = w.div_ceil(2);
        h = h.div_ceil(2);
    }
    (out, offset)
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct PyramidParams {
    items: u32,
    row_items: u32,
    frame_stride: u32,
    src_offset: u32,
    dst_offset: u32,
    src_w: u32,
    src_h: u32,
    dst_w: u32,
    dst_h: u32,
    pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct TrackParams {
    items: u32,
    row_items: u32,
    queries: u32,
    frame_stride: u32,
    levels: u32,
    radius: i32,
    iterations: u32,
    pad0: u32,
    epsilon: f32,
    min_eigen: f32,
    max_residual: f32,
    pad1: f32,
    level: [[u32; 4]; MAX_LEVELS],
}

impl LucasKanade {
    pub(crate) fn check(
        &self,
        frames: &PlanarBatch,
        pairs: &[(u32, u32)],
        queries: &[[f32; 2]],
    ) -> Result<()> {
        if frames.channels != 3 {
            return Err(KernelError::invalid(
                KERNEL,
                "frames must be a non-empty batch of RGB planes",
            ));
        }
        self.check_shape(PlanesShape::of(frames), pairs, queries)
    }

    fn check_shape(
        &self,
        frames: PlanesShape,
        pairs: &[(u32, u32)],
        queries: &[[f32; 2]],
    ) -> Result<()> {
        let fail = |reason: String| Err(KernelError::invalid(KERNEL, reason));
        if self.levels == 0 || self.levels > MAX_LEVELS {
            return fail(format!(
                "levels must be 1..={MAX_LEVELS}, got {}",
                self.levels
            ));
        }
        if self.radius == 0 || self.radius > MAX_RADIUS {
            return fail(format!(
                "radius must be 1..={MAX_RADIUS}, got {}",
                self.radius
            ));
        }
        if self.iterations > MAX_ITERATIONS {
            return fail(format!(
                "iterations must be at most {MAX_ITERATIONS}, got {}",
                self.iterations
            ));
        }
        if frames.frames == 0 || frames.width == 0 || frames.height == 0 {
            return fail("frames must be a non-empty batch of RGB planes".into());
        }
        if pairs.is_empty() || queries.is_empty() {
            return fail("nothing to track: no frame pairs or no query points".into());
        }
        if let Some(bad) = pairs
            .iter()
            .find(|(a, b)| *a as usize >= frames.frames || *b as usize >= frames.frames)
        {
            return fail(format!(
                "pair {bad:?} refers to a frame outside the batch of {}",
                frames.frames
            ));
        }
        Ok(())
    }

    /// Tracks every query point (level-0 pixels of `frames`) from the first to the second frame of each pair.
    /// `frames` are RGB planes on the 0..255 scale, e.g. the output of the CoTracker preprocessing.
    pub fn run(
        &self,
        engine: Engine<'_>,
        frames: &PlanarBatch,
        pairs: &[(u32, u32)],
        queries: &[[f32; 2]],
    ) -> Result<Tracks> {
        self.check(frames, pairs, queries)?;
        match engine {
            Engine::CpuReference => Ok(self.run_reference(frames, pairs, queries)),
            Engine::Wgpu(gpu) => self.run_gpu(
                gpu,
                WindowSource::Planes(frames),
                PlanesShape::of(frames),
                pairs,
                queries,
            ),
        }
    }

    /// Tracks like [`LucasKanade::run`] on frames that still need `resize` (the motion stage's resize to the
    /// tracking resolution, values 0..255). On the GPU each window's frames are resized into the buffer its
    /// pyramid is built from, in the same command batch: the planes never come back to the host. The
    /// results are the same as resizing with `resize.run` on the same engine and calling `run`.
    pub fn run_on_frames(
        &self,
        engine: Engine<'_>,
        resize: &CotrackerPreprocess,
        batch: &FrameBatch<'_>,
        pairs: &[(u32, u32)],
        queries: &[[f32; 2]],
    ) -> Result<Tracks> {
        let gpu = match engine {
            Engine::CpuReference => {
                return self.run(engine, &resize.run(engine, batch)?, pairs, queries)
            }
            Engine::Wgpu(gpu) => gpu,
        };
        let batch = &batch.validated(KERNEL)?;
        let (rows, cols, affine) = resize.resample(batch)?;
        let resample = GpuResample::new(gpu, &rows, &cols, affine)?;
        let shape = PlanesShape {
            frames: batch.frames,
            height: resize.height,
            width: resize.width,
        };
        self.check_shape(shape, pairs, queries)?;
        self.run_gpu(
            gpu,
            WindowSource::Frames {
                batch,
                resample: &resample,
            },
            shape,
            pairs,
            queries,
        )
    }

    /// Frames are uploaded in windows small enough for the device's buffer limit; each window covers the
    /// frames of a run of consecutive pairs.
    fn run_gpu(
        &self,
        gpu: &GpuDevice,
        source: WindowSource<'_>,
        frames: PlanesShape,
        pairs: &[(u32, u32)],
        queries: &[[f32; 2]],
    ) -> Result<Tracks> {
        let (layout, stride) = pyramid_layout(frames.width, frames.height, self.levels);
        let plane_bytes = (3 * frames.width * frames.height * 4) as u64;
        let mut per_frame = vec![plane_bytes, (stride * 4) as u64];
        if let WindowSource::Frames { batch, resample } = &source {
            per_frame.extend(resample.bytes_per_frame(batch));
        }
        let max_frames = frames_per_chunk(KERNEL, &per_frame, gpu.max_binding_bytes())?;
        let mut tracks = Tracks {
            pairs: pairs.len(),
            queries: queries.len(),
            displacement: Vec::with_capacity(pairs.len() * queries.len()),
            visible: Vec::with_capacity(pairs.len() * queries.len()),
            residual: Vec::with_capacity(pairs.len() * queries.len()),
        };
        let mut start = 0;
        while start < pairs.len() {
            // Grow the run of pairs while their frames fit one window.
            let (mut lo, mut hi) = (u32::MAX, 0u32);
            let mut end = start;
            while end < pairs.len() {
                let (a, b) = pairs[end];
                let (nlo, nhi) = (lo.min(a).min(b), hi.max(a).max(b));
                if (nhi - nlo) as usize + 1 > max_frames {
                    break;
                }
                (lo, hi) = (nlo, nhi);
                end += 1;
            }
            if end == start {
                return Err(KernelError::invalid(
                    KERNEL,
                    format!(
                        "frame pair {:?} spans more frames than fit on the device",
                        pairs[start]
                    ),
                ));
            }
            let local: Vec<(u32, u32)> = pairs[start..end]
                .iter()
                .map(|&(a, b)| (a - lo, b - lo))
                .collect();
            self.track_window(
                gpu,
                &source,
                frames,
                lo as usize,
                (hi - lo) as usize + 1,
                &local,
                queries,
                &layout,
                stride,
                &mut tracks,
            )?;
            start = end;
        }
        Ok(tracks)
    }

    #[allow(clippy::too_many_arguments)]
    fn track_window(
        &self,
        gpu: &GpuDevice,
        source: &WindowSource<'_>,
        frames: PlanesShape,
        first: usize,
        count: usize,
        pairs: &[(u32, u32)],
        queries: &[[f32; 2]],
        layout: &[LevelLayout],
        stride: usize,
        tracks: &mut Tracks,
    ) -> Result<()> {
        let pyramid_bindings = [Access::Uniform, Access::ReadOnly, Access::ReadWrite];
        let gray = gpu.kernel(
            "gray_pyramid.gray",
            PYRAMID_SOURCE,
            "gray",
            &pyramid_bindings,
        )?;
        let halve = gpu.kernel(
            "gray_pyramid.halve",
            PYRAMID_SOURCE,
            "halve",
            &pyramid_bindings,
        )?;
        let track = gpu.kernel(
            "lucas_kanade",
            TRACK_SOURCE,
            "main",
            &[
                Access::Uniform,
                Access::ReadOnly,
                Access::ReadOnly,
                Access::ReadOnly,
                Access::ReadWrite,
                Access::ReadWrite,
                Access::ReadWrite,
            ],
        )?;
        let plane = 3 * frames.width * frames.height;
        let mut commands = CommandBatch::new(gpu, KERNEL);
        let planes = match source {
            WindowSource::Planes(planes) => gpu.storage_from(
                "planes",
                &planes.data[first * plane..(first + count) * plane],
            ),
            WindowSource::Frames { batch, resample } => resample.record(
                gpu,
                KERNEL,
                &mut commands,
                &batch.slice(first, first + count),
            )?,
        };
        let pyramid = gpu.storage_output("pyramid", (count * stride * 4) as u64);
        let mut uniforms = Vec::new();
        for (l, level) in layout.iter().enumerate() {
            let items = (count * level.width * level.height) as u64;
            let grid = DispatchGrid::for_items(gpu, KERNEL, items, WORKGROUP)?;
            let source = if l == 0 { *level } else { layout[l - 1] };
            uniforms.push(gpu.uniform_from(
                "pyramid.params",
                &PyramidParams {
                    items: items as u32,
                    row_items: grid.row_items,
                    frame_stride: stride as u32,
                    src_offset: source.offset as u32,
                    dst_offset: level.offset as u32,
                    src_w: source.width as u32,
                    src_h: source.height as u32,
                    dst_w: level.width as u32,
                    dst_h: level.height as u32,
                    pad: [0; 3],
                },
            ));
            let kernel = if l == 0 { &gray } else { &halve };
            commands.record(kernel, &[&uniforms[l], &planes, &pyramid], grid)?;
        }
        let items = (pairs.len() * queries.len()) as u64;
        let grid = DispatchGrid::for_items(gpu, KERNEL, items, WORKGROUP)?;
        let mut level = [[0u32; 4]; MAX_LEVELS];
        for (slot, l) in level.iter_mut().zip(layout) {
            *slot = [l.offset as u32, l.width as u32, l.height as u32, 0];
        }
        let params = gpu.uniform_from(
            "track.params",
            &TrackParams {
                items: items as u32,
                row_items: grid.row_items,
                queries: queries.len() as u32,
                frame_stride: stride as u32,
                levels: self.levels as u32,
                radius: self.radius as i32,
                iterations: self.iterations as u32,
                pad0: 0,
                epsilon: self.epsilon,
                min_eigen: self.min_eigen,
                max_residual: self.max_residual,
                pad1: 0.0,
                level,
            },
        );
        let flat_pairs: Vec<u32> = pairs.iter().flat_map(|&(a, b)| [a, b]).collect();
        let flat_queries: Vec<f32> = queries.iter().flat_map(|q| *q).collect();
        let pair_buffer = gpu.storage_from("pairs", &flat_pairs);
        let query_buffer = gpu.storage_from("queries", &flat_queries);
        let displacement = gpu.storage_output("displacement", items * 8);
        let visible = gpu.storage_output("visible", items * 4);
        let residual = gpu.storage_output("residual", items * 4);
        commands.record(
            &track,
            &[
                &params,
                &pyramid,
                &pair_buffer,
                &query_buffer,
                &displacement,
                &visible,
                &residual,
            ],
            grid,
        )?;
        commands.submit()?;
        let n = items as usize;
        let d: Vec<f32> = gpu.read_back(KERNEL, &displacement, 2 * n)?;
        let v: Vec<u32> = gpu.read_back(KERNEL, &visible, n)?;
        let r: Vec<f32> = gpu.read_back(KERNEL, &residual, n)?;
        tracks
            .displacement
            .extend(d.chunks_exact(2).map(|c| [c[0], c[1]]));
        tracks.visible.extend(v.into_iter().map(|v| v == 1));
        tracks.residual.extend(r);
        Ok(())
    }
}

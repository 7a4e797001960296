//! CPU reference of the pyramidal Lucas–Kanade tracker, step for step the arithmetic of the WGSL kernels.

use super::lucas_kanade::{pyramid_layout, LevelLayout, LucasKanade, Tracks};
use crate::planar::PlanarBatch;

struct Pyramid<'a> {
    data: &'a [f32],
    stride: usize,
    layout: &'a [LevelLayout],
}

impl Pyramid<'_> {
    fn sample(&self, frame: usize, l: usize, x: f32, y: f32) -> f32 {
        let info = self.layout[l];
        let (w, h) = (info.width, info.height);
        let xc = x.clamp(0.0, (w - 1) as f32);
        let yc = y.clamp(0.0, (h - 1) as f32);
        let (x0, y0) = (xc.floor(), yc.floor());
        let (fx, fy) = (xc - x0, yc - y0);
        let (ix0, iy0) = (x0 as usize, y0 as usize);
        let ix1 = (ix0 + 1).min(w - 1);
        let iy1 = (iy0 + 1).min(h - 1);
        let base = frame * self.stride + info.offset;
        let at = |x: usize, y: usize| self.data[base + y * w + x];
        let top = (1.0 - fx) * at(ix0, iy0) + fx * at(ix1, iy0);
        let bottom = (1.0 - fx) * at(ix0, iy1) + fx * at(ix1, iy1);
        (1.0 - fy) * top + fy * bottom
    }
}

pub(crate) fn build_pyramids(
    frames: &PlanarBatch,
    layout: &[LevelLayout],
    stride: usize,
) -> Vec<f32> {
    let mut data = vec![0f32; frames.frames * stride];
    let plane = frames.width * frames.height;
    for f in 0..frames.frames {
        let rgb = &frames.data[f * 3 * plane..(f + 1) * 3 * plane];
        let out = &mut data[f * stride..(f + 1) * stride];
        for p in 0..plane {
            out[p] = 0.299 * rgb[p] + 0.587 * rgb[p + plane] + 0.114 * rgb[p + 2 * plane];
        }
        for l in 1..layout.len() {
            let (src, dst) = (layout[l - 1], layout[l]);
            for y in 0..dst.height {
                for x in 0..dst.width {
                    let x0 = (2 * x).min(src.width - 1);
                    let x1 = (2 * x + 1).min(src.width - 1);
                    let y0 = (2 * y).min(src.height - 1);
                    let y1 = (2 * y + 1).min(src.height - 1);
                    let at = |x: usize, y: usize| out[src.offset + y * src.width + x];
                    let sum = (at(x0, y0) + at(x1, y0)) + (at(x0, y1) + at(x1, y1));
                    out[dst.offset + y * dst.width + x] = 0.25 * sum;
                }
            }
        }
    }
    data
}

impl LucasKanade {
    pub(crate) fn run_reference(
        &self,
        frames: &PlanarBatch,
        pairs: &[(u32, u32)],
        queries: &[[f32; 2]],
    ) -> Tracks {
        let (layout, stride) = pyramid_layout(frames.width, frames.height, self.levels);
        let data = build_pyramids(frames, &layout, stride);
        let pyramid = Pyramid {
            data: &data,
            stride,
            layout: &layout,
        };
        let mut tracks = Tracks {
            pairs: pairs.len(),
            queries: queries.len(),
            displacement: Vec::with_capacity(pairs.len() * queries.len()),
            visible: Vec::with_capacity(pairs.len() * queries.len()),
            residual: Vec::with_capacity(pairs.len() * queries.len()),
        };
        for &(from, to) in pairs {
            for q in queries {
                let (flow, visible, residual) =
                    self.track_point(&pyramid, from as usize, to as usize, *q);
                tracks.displacement.push(flow);
                tracks.visible.push(visible);
                tracks.residual.push(residual);
            }
        }
        tracks
    }

    fn track_point(
        &self,
        pyramid: &Pyramid<'_>,
        from: usize,
        to: usize,
        q: [f32; 2],
    ) -> ([f32; 2], bool, f32) {
        let r = self.radius as i32;
        let window = (2 * self.radius + 1) * (2 * self.radius + 1);
        let mut template = vec![0f32; window];
        let mut grad_x = vec![0f32; window];
        let mut grad_y = vec![0f32; window];
        let mut guess = [0f32; 2];
        let mut flow = [0f32; 2];
        let mut min_eigen = 0f32;
        let mut mean_residual = 0f32;
        for l in (0..self.levels).rev() {
            let scale = 1.0 / (1u32 << l) as f32;
            let p = [q[0] * scale, q[1] * scale];
            let (mut gxx, mut gxy, mut gyy) = (0f32, 0f32, 0f32);
            let mut n = 0;
            for dy in -r..=r {
                for dx in -r..=r {
                    let x = p[0] + dx as f32;
                    let y = p[1] + dy as f32;
                    let gx = 0.5
                        * (pyramid.sample(from, l, x + 1.0, y)
                            - pyramid.sample(from, l, x - 1.0, y));
                    let gy = 0.5
                        * (pyramid.sample(from, l, x, y + 1.0)
                            - pyramid.sample(from, l, x, y - 1.0));
                    template[n] = pyramid.sample(from, l, x, y);
                    grad_x[n] = gx;
                    grad_y[n] = gy;
                    gxx += gx * gx;
                    gxy += gx * gy;
                    gyy += gy * gy;
                    n += 1;
                }
            }
            let det = gxx * gyy - gxy * gxy;
            let mut nu = [0f32; 2];
            if det > 1e-6 {
                for _ in 0..self.iterations {
                    let (mut bx, mut by) = (0f32, 0f32);
                    let mut m = 0;
                    for dy in -r..=r {
                        for dx in -r..=r {
                            let x = p[0] + dx as f32 + guess[0] + nu[0];
                            let y = p[1] + dy as f32 + guess[1] + nu[1];
                            let diff = template[m] - pyramid.sample(to, l, x, y);
                            bx += diff * grad_x[m];
                            by += diff * grad_y[m];
                            m += 1;
                        }
                    }
                    let eta = [(gyy * bx - gxy * by) / det, (gxx * by - gxy * bx) / det];
                    nu = [nu[0] + eta[0], nu[1] + eta[1]];
                    if (eta[0] * eta[0] + eta[1] * eta[1]).sqrt() < self.epsilon {
                        break;
                    }
                }
            }
            if l > 0 {
                guess = [2.0 * (guess[0] + nu[0]), 2.0 * (guess[1] + nu[1])];
            } else {
                flow = [guess[0] + nu[0], guess[1] + nu[1]];
                let trace = gxx + gyy;
                let root = ((gxx - gyy) * (gxx - gyy) + 4.0 * gxy * gxy).sqrt();
                min_eigen = 0.5 * (trace - root) / n as f32;
                let mut total = 0f32;
                let mut m = 0;
                for dy in -r..=r {
                    for dx in -r..=r {
                        let x = p[0] + dx as f32 + flow[0];
                        let y = p[1] + dy as f32 + flow[1];
                        total += (template[m] - pyramid.sample(to, 0, x, y)).abs();
                        m += 1;
                    }
                }
                mean_residual = total / n as f32;
            }
        }
        let level0 = pyramid.layout[0];
        let end = [q[0] + flow[0], q[1] + flow[1]];
        let finite = flow[0].is_finite() && flow[1].is_finite();
        let inside = end[0] >= 0.0
            && end[1] >= 0.0
            && end[0] <= (level0.width - 1) as f32
            && end[1] <= (level0.height - 1) as f32;
        let visible =
            finite && inside && min_eigen > self.min_eigen && mean_residual < self.max_residual;
        let flow = if finite { flow } else { [0.0, 0.0] };
        (flow, visible, mean_residual)
    }
}

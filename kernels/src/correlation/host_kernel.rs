//! The correlation volume on the host, for Flex (the CPU backend): the same algorithm as the WGSL kernel —
//! taps per support point, the sampled patch staged once, dot products against the query's patch — with
//! nothing gathered into big intermediate tensors. Pairs (frame, query) run in parallel on rayon's pool;
//! each output is computed by one fixed sequence of operations, so the bytes do not depend on the number of
//! threads.

use rayon::prelude::*;

use super::volume::CorrelationVolume;

/// Lanes of the dot products' partial sums (independent accumulators the compiler can keep in SIMD
/// registers); combined in a fixed tree order.
const LANES: usize = 8;

/// The lanes' fixed-order total.
fn reduce(lanes: &[f32; LANES], tail: f32) -> f32 {
    ((lanes[0] + lanes[1]) + (lanes[2] + lanes[3]))
        + ((lanes[4] + lanes[5]) + (lanes[6] + lanes[7]))
        + tail
}

fn tail_dot(a: &[f32], b: &[f32]) -> f32 {
    let start = a.len() - a.len() % LANES;
    a[start..].iter().zip(&b[start..]).map(|(x, y)| x * y).sum()
}

/// `a · b`, summed in lanes.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0f32; LANES];
    for (x, y) in a.chunks_exact(LANES).zip(b.chunks_exact(LANES)) {
        for lane in 0..LANES {
            lanes[lane] += x[lane] * y[lane];
        }
    }
    reduce(&lanes, tail_dot(a, b))
}

/// `a · b[r]` for four rows at once (each chunk of `a` loaded once for four products); every result is
/// the same sequence of operations as [`dot`], so the blocking does not change a bit.
fn dot4(a: &[f32], b: [&[f32]; 4]) -> [f32; 4] {
    let mut lanes = [[0f32; LANES]; 4];
    for k in 0..a.len() / LANES {
        let x = &a[k * LANES..(k + 1) * LANES];
        for (row, acc) in b.iter().zip(lanes.iter_mut()) {
            let y = &row[k * LANES..(k + 1) * LANES];
            for lane in 0..LANES {
                acc[lane] += x[lane] * y[lane];
            }
        }
    }
    [0, 1, 2, 3].map(|r| reduce(&lanes[r], tail_dot(a, b[r])))
}

/// Bilinear taps of one support point: in-plane offsets of the four neighbours and their weights.
struct Taps {
    offsets: [usize; 4],
    weights: [f32; 4],
}

fn taps(x: f32, y: f32, spec: &CorrelationVolume) -> Taps {
    let (w, h) = (spec.width, spec.height);
    let x = x.clamp(0.0, (w - 1) as f32);
    let y = y.clamp(0.0, (h - 1) as f32);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (left, top) = (x0 as usize, y0 as usize);
    let (right, bottom) = ((left + 1).min(w - 1), (top + 1).min(h - 1));
    Taps {
        offsets: [
            top * w + left,
            top * w + right,
            bottom * w + left,
            bottom * w + right,
        ],
        weights: [
            (1.0 - fx) * (1.0 - fy),
            fx * (1.0 - fy),
            (1.0 - fx) * fy,
            fx * fy,
        ],
    }
}

pub(crate) fn volume(
    spec: &CorrelationVolume,
    maps: &[f32],
    centres: &[f32],
    support: &[f32],
) -> Vec<f32> {
    let (c, n, patch) = (spec.channels, spec.points, spec.patch());
    let plane = spec.height * spec.width;
    let side = spec.side();
    let radius = spec.radius as f32;
    let mut out = vec![0f32; spec.output_len()];
    out.par_chunks_mut(patch * patch).enumerate().for_each_init(
        || {
            (
                vec![0f32; patch * c],
                vec![0f32; patch * c],
                Vec::with_capacity(patch),
            )
        },
        |(sampled, query, points), (pair, block)| {
            let (m, q) = (pair / n, pair % n);
            let batch = m / spec.frames_per_batch;
            let (cx, cy) = (centres[pair * 2], centres[pair * 2 + 1]);
            points.clear();
            points.extend((0..patch).map(|k| {
                let dx = (k / side) as f32 - radius;
                let dy = (k % side) as f32 - radius;
                taps(cx + dx, cy + dy, spec)
            }));
            // sampled[i][channel], query[j][channel]: contiguous rows for the dot products.
            let frame = &maps[m * c * plane..(m + 1) * c * plane];
            let own = &support[(batch * n + q) * c * patch..(batch * n + q + 1) * c * patch];
            for channel in 0..c {
                let values = &frame[channel * plane..(channel + 1) * plane];
                for (i, t) in points.iter().enumerate() {
                    sampled[i * c + channel] = t.weights[0] * values[t.offsets[0]]
                        + t.weights[1] * values[t.offsets[1]]
                        + t.weights[2] * values[t.offsets[2]]
                        + t.weights[3] * values[t.offsets[3]];
                }
                for j in 0..patch {
                    query[j * c + channel] = own[channel * patch + j];
                }
            }
            let row_of = |j: usize| &query[j * c..(j + 1) * c];
            for (i, row) in block.chunks_exact_mut(patch).enumerate() {
                let a = &sampled[i * c..(i + 1) * c];
                let mut quads = row.chunks_exact_mut(4);
                for (k, out) in quads.by_ref().enumerate() {
                    let j = 4 * k;
                    out.copy_from_slice(&dot4(
                        a,
                        [row_of(j), row_of(j + 1), row_of(j + 2), row_of(j + 3)],
                    ));
                }
                let done = patch - patch % 4;
                for (k, value) in quads.into_remainder().iter_mut().enumerate() {
                    *value = dot(a, row_of(done + k));
                }
            }
        },
    );
    out
}

//! A deterministic, synthetic LIBERO-like tabletop: textured objects on a table, a gripper that reaches for one
//! object and carries it to a goal, seen by a fixed "agentview" camera and a wrist camera that follows the
//! gripper. Because the renderer knows what moves, it also produces the true motion mask of every frame.
//!
//! Nothing here is a model of LIBERO's scenes; it exists so the pipeline can run, and be scored, without any
//! download.

/// A tiny deterministic generator (SplitMix64), so the sample does not depend on a crate's RNG stream.
#[derive(Debug, Clone)]
pub struct SplitMix(u64);

impl SplitMix {
    pub fn new(seed: u64) -> Self {
        SplitMix(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[lo, hi)`.
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        let unit = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * unit
    }
}

fn hash2(x: i32, y: i32, salt: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8DA6_B343)
        ^ (y as u32).wrapping_mul(0xD816_3841)
        ^ salt.wrapping_mul(0xCB1A_B31F);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^ (h >> 15)
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    Block,
    Disc,
}

#[derive(Debug, Clone)]
pub struct SceneObject {
    pub name: &'static str,
    pub color: [f32; 3],
    pub shape: Shape,
    /// Half size in world pixels.
    pub radius: f32,
    pub start: [f32; 2],
    /// Texture seed: the pattern is fixed to the object, so it moves with it (trackable).
    pub texture: u32,
}

/// One episode's scene and trajectory.
#[derive(Debug, Clone)]
pub struct Scene {
    pub objects: Vec<SceneObject>,
    /// Index of the object the gripper carries.
    pub target: usize,
    pub goal: [f32; 2],
    pub gripper_start: [f32; 2],
    pub frames: usize,
    pub instruction: String,
}

pub const SIZE: usize = 128;
const COLORS: [(&str, [f32; 3]); 4] = [
    ("red", [200.0, 40.0, 40.0]),
    ("green", [40.0, 170.0, 60.0]),
    ("blue", [40.0, 70.0, 200.0]),
    ("yellow", [220.0, 200.0, 50.0]),
];

impl Scene {
    pub fn generate(seed: u64, frames: usize) -> Scene {
        let mut rng = SplitMix::new(seed);
        let mut objects = Vec::new();
        let slots = [[34.0, 78.0], [64.0, 96.0], [94.0, 80.0]];
        for (k, slot) in slots.iter().enumerate() {
            let (name, color) = COLORS[(seed as usize + k) % COLORS.len()];
            objects.push(SceneObject {
                name,
                color,
                shape: if (seed as usize + k).is_multiple_of(2) {
                    Shape::Block
                } else {
                    Shape::Disc
                },
                radius: rng.range(8.0, 12.0),
                start: [
                    slot[0] + rng.range(-4.0, 4.0),
                    slot[1] + rng.range(-4.0, 4.0),
                ],
                texture: rng.next_u64() as u32,
            });
        }
        let target = (rng.next_u64() % objects.len() as u64) as usize;
        let goal = [rng.range(24.0, 104.0), rng.range(56.0, 70.0)];
        let side = if goal[0] < objects[target].start[0] {
            "left"
        } else {
            "right"
        };
        let shape = match objects[target].shape {
            Shape::Block => "block",
            Shape::Disc => "bowl",
        };
        Scene {
            instruction: format!(
                "move the {} {} to the {} of the table",
                objects[target].name, shape, side
            ),
            objects,
            target,
            goal,
            gripper_start: [rng.range(30.0, 98.0), rng.range(18.0, 30.0)],
            frames,
        }
    }

    /// Smooth 0→1 over the phase.
    fn ease(u: f32) -> f32 {
        let u = u.clamp(0.0, 1.0);
        u * u * (3.0 - 2.0 * u)
    }

    /// Gripper position and whether it holds the target at frame `t`: reach during the first half, carry
    /// during the second.
    pub fn gripper(&self, t: usize) -> ([f32; 2], bool) {
        let half = (self.frames / 2).max(1) as f32;
        let t = t as f32;
        let grasp = self.objects[self.target].start;
        if t < half {
            let u = Self::ease(t / half);
            (lerp(self.gripper_start, grasp, u), false)
        } else {
            let u = Self::ease((t - half) / (self.frames as f32 - half).max(1.0));
            (lerp(grasp, self.goal, u), true)
        }
    }

    pub fn object_position(&self, index: usize, t: usize) -> [f32; 2] {
        if index == self.target {
            let (position, holding) = self.gripper(t);
            if holding {
                return position;
            }
        }
        self.objects[index].start
    }

    /// Colour of world point (x, y) at frame t, and which moving thing covers it (if any):
    /// `Some(usize::MAX)` for the gripper, `Some(i)` for object i.
    fn shade(&self, x: f32, y: f32, t: usize) -> ([f32; 3], Option<usize>) {
        let (gripper, _) = self.gripper(t);
        // Gripper: a body above the fingers, drawn on top of everything.
        let gx = x - gripper[0];
        let gy = y - gripper[1];
        let body = gx.abs() < 9.0 && (-14.0..-6.0).contains(&gy);
        let finger = (gx.abs() - 7.0).abs() < 2.0 && (-6.0..4.0).contains(&gy);
        if body || finger {
            let stripe = if (((gx + 20.0) / 3.0) as i32 + ((gy + 20.0) / 3.0) as i32) % 2 == 0 {
                20.0
            } else {
                -20.0
            };
            return (
                [90.0 + stripe, 92.0 + stripe, 100.0 + stripe],
                Some(usize::MAX),
            );
        }
        for (i, object) in self.objects.iter().enumerate().rev() {
            let center = self.object_position(i, t);
            let (dx, dy) = (x - center[0], y - center[1]);
            let inside = match object.shape {
                Shape::Block => dx.abs() < object.radius && dy.abs() < object.radius,
                Shape::Disc => dx * dx + dy * dy < object.radius * object.radius,
            };
            if inside {
                let noise = (hash2(
                    (dx * 0.5).floor() as i32,
                    (dy * 0.5).floor() as i32,
                    object.texture,
                ) % 60) as f32
                    - 30.0;
                let c = object.color;
                return ([c[0] + noise, c[1] + noise, c[2] + noise], Some(i));
            }
        }
        if y < 40.0 {
            // Wall: a soft vertical gradient.
            let v = 150.0 + y;
            ([v, v, v + 10.0], None)
        } else {
            // Table: wood-like static texture, so tracking sees texture everywhere.
            let grain = (hash2((x * 0.5).floor() as i32, (y * 0.5).floor() as i32, 7) % 40) as f32;
            (
                [140.0 + grain, 100.0 + grain * 0.7, 60.0 + grain * 0.4],
                None,
            )
        }
    }

    /// Renders frame `t` seen by a camera centred on `center` with `zoom` (1 = the whole table).
    pub fn render(&self, t: usize, center: [f32; 2], zoom: f32) -> Vec<u8> {
        let mut out = Vec::with_capacity(SIZE * SIZE * 3);
        for v in 0..SIZE {
            for u in 0..SIZE {
                let x = center[0] + (u as f32 + 0.5 - SIZE as f32 / 2.0) / zoom;
                let y = center[1] + (v as f32 + 0.5 - SIZE as f32 / 2.0) / zoom;
                let (rgb, _) = self.shade(x, y, t);
                out.extend(rgb.map(|c| c.round().clamp(0.0, 255.0) as u8));
            }
        }
        out
    }

    pub fn render_agentview(&self, t: usize) -> Vec<u8> {
        self.render(t, [SIZE as f32 / 2.0, SIZE as f32 / 2.0], 1.0)
    }

    pub fn render_wrist(&self, t: usize) -> Vec<u8> {
        let (gripper, _) = self.gripper(t);
        self.render(t, [gripper[0], gripper[1] + 10.0], 2.0)
    }

    /// True motion of the agentview frame t: pixels covered by something whose displacement from t to
    /// `min(t + gap, last)` exceeds `threshold_px` (in agentview pixels).
    pub fn true_motion(&self, t: usize, gap: usize, threshold_px: f32) -> Vec<u8> {
        let later = (t + gap).min(self.frames - 1);
        let moved = |thing: usize| -> bool {
            let (a, b) = if thing == usize::MAX {
                (self.gripper(t).0, self.gripper(later).0)
            } else {
                (
                    self.object_position(thing, t),
                    self.object_position(thing, later),
                )
            };
            ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt() > threshold_px
        };
        let mut mask = Vec::with_capacity(SIZE * SIZE);
        for v in 0..SIZE {
            for u in 0..SIZE {
                let (_, cover) = self.shade(u as f32 + 0.5, v as f32 + 0.5, t);
                mask.push(u8::from(cover.is_some_and(moved)));
            }
        }
        mask
    }

    /// LIBERO-style 7-d action: end-effector delta (x, y, z, roll, pitch, yaw) and gripper (−1 open, 1 closed).
    pub fn action(&self, t: usize) -> [f32; 7] {
        let (now, holding) = self.gripper(t);
        let (next, _) = self.gripper((t + 1).min(self.frames - 1));
        let scale = 0.1;
        [
            (next[0] - now[0]) * scale,
            (next[1] - now[1]) * scale,
            0.0,
            0.0,
            0.0,
            0.0,
            if holding { 1.0 } else { -1.0 },
        ]
    }

    /// 8-d state as LeRobot's LIBERO copy has it: end-effector position (3), axis-angle (3), gripper (2).
    /// The axis-angle is a rounded half turn about x, as the sample has always written it (the committed
    /// card's bytes depend on it), not π.
    #[allow(clippy::approx_constant)]
    pub fn state(&self, t: usize) -> [f32; 8] {
        let (p, holding) = self.gripper(t);
        let opening = if holding { 0.01 } else { 0.04 };
        [
            p[0] / 100.0,
            p[1] / 100.0,
            0.9,
            3.14,
            0.0,
            0.0,
            opening,
            -opening,
        ]
    }
}

fn lerp(a: [f32; 2], b: [f32; 2], u: f32) -> [f32; 2] {
    [a[0] + (b[0] - a[0]) * u, a[1] + (b[1] - a[1]) * u]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenes_are_deterministic_and_move() {
        let a = Scene::generate(3, 16);
        let b = Scene::generate(3, 16);
        assert_eq!(a.render_agentview(5), b.render_agentview(5));
        assert_ne!(
            a.render_agentview(0),
            a.render_agentview(8),
            "the gripper moves"
        );
        let mask = a.true_motion(2, 3, 0.5);
        let moving = mask.iter().filter(|&&m| m == 1).count();
        assert!(
            moving > 50 && moving < SIZE * SIZE / 4,
            "{moving} moving pixels"
        );
    }
}

//! Episode read throughput of the MCAP and RLDS sources: our reader (open, list, load through the driver:
//! every frame of both cameras decoded to RGB, state and action aligned) against the Python readers doing
//! the same work on the same files in the same invocation — `mcap` + `mcap-ros2-support` decoding the
//! messages to numpy (PNG through Pillow), and `tfrecord` + Pillow for RLDS. One episode of `--frames`
//! frames at `--size`² (LIBERO's 256², 300 frames by default): the main camera raw rgb8 (MCAP) or PNG
//! (RLDS), the wrist camera PNG. The files are written by those packages into a temporary directory;
//! without them the bench says so and stops. Both sides run on one thread.
//!
//! `cargo bench --workspace --bench source_decode [-- --frames N --size S --repeat R]`

#![allow(clippy::unwrap_used)] // Benchmarks may unwrap: a panic is their failure report.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use deltavla_pipeline::open_source;

#[path = "../../benches/support/flags.rs"]
mod flags;
use flags::flag;

/// Shared by the writers: a moving test pattern per camera.
const PATTERN: &str = r#"
import io, sys, numpy as np
from PIL import Image
out, n, size = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
y, x = np.mgrid[0:size, 0:size]
def frame(k, hue):
    img = np.zeros((size, size, 3), np.uint8)
    img[..., 0] = (x + 2 * k) % 256; img[..., 1] = (y + hue) % 256; img[..., 2] = hue
    img[(abs(x - (20 + k) % size) < 12) & (abs(y - size // 2) < 12)] = [230, 30, 40]
    return img
def png(img):
    b = io.BytesIO(); Image.fromarray(img).save(b, format="PNG"); return b.getvalue()
"#;

const WRITE_MCAP: &str = r#"
import os
from mcap_ros2.writer import Writer
H = "std_msgs/Header header\n"
DEPS = "\n" + "=" * 80 + "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n" + "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
os.makedirs(out, exist_ok=True)
open(f"{out}/topics.toml", "w").write('fps = 20\nmain_camera = "/main"\nwrist_camera = "/wrist"\nstate = "/state"\naction = "/action"\ninstruction_text = "bench"\n')
with open(f"{out}/episode.mcap", "wb") as f:
    w = Writer(f)
    image = w.register_msgdef("sensor_msgs/msg/Image", H + "uint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data" + DEPS)
    comp = w.register_msgdef("sensor_msgs/msg/CompressedImage", H + "string format\nuint8[] data" + DEPS)
    joints = w.register_msgdef("sensor_msgs/msg/JointState", H + "string[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort" + DEPS)
    for k in range(n):
        ns = 10**18 + k * 50_000_000
        hdr = {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": ""}
        w.write_message("/main", image, {"header": hdr, "height": size, "width": size, "encoding": "rgb8", "is_bigendian": 0, "step": size * 3, "data": frame(k, 90).tobytes()}, log_time=ns, publish_time=ns)
        w.write_message("/wrist", comp, {"header": hdr, "format": "png", "data": png(frame(k, 30))}, log_time=ns, publish_time=ns)
        for topic in ["/state", "/action"]:
            w.write_message(topic, joints, {"header": hdr, "name": [], "position": [k / 10] * 7, "velocity": [], "effort": []}, log_time=ns, publish_time=ns)
    w.finish()
"#;

const WRITE_RLDS: &str = r#"
import os, tfrecord
os.makedirs(out, exist_ok=True)
w = tfrecord.TFRecordWriter(f"{out}/bench.tfrecord-00000-of-00001")
w.write({
    "steps/observation/image": ([png(frame(k, 90)) for k in range(n)], "byte"),
    "steps/observation/wrist_image": ([png(frame(k, 30)) for k in range(n)], "byte"),
    "steps/observation/state": ([k / 10 for k in range(n) for _ in range(8)], "float"),
    "steps/action": ([k / 10 for k in range(n) for _ in range(7)], "float"),
    "steps/language_instruction": ([b"bench"] * n, "byte"),
})
w.close()
"#;

/// The Python readers, best of `repeat`; prints frames/s (frames of the main camera, both decoded).
const READ_MCAP: &str = r#"
import sys, time, io, numpy as np
from PIL import Image
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
path, repeat = sys.argv[1], int(sys.argv[2])
best = float("inf")
for _ in range(repeat):
    start = time.perf_counter()
    frames = 0
    with open(path, "rb") as f:
        for _, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            if channel.topic == "/main":
                np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, 3); frames += 1
            elif channel.topic == "/wrist":
                np.asarray(Image.open(io.BytesIO(msg.data)).convert("RGB"))
            else:
                np.asarray(msg.position, np.float32)
    best = min(best, time.perf_counter() - start)
print(frames / best)
"#;

const READ_RLDS: &str = r#"
import sys, time, io, numpy as np
from PIL import Image
from tfrecord.reader import tfrecord_loader
path, repeat = sys.argv[1], int(sys.argv[2])
best = float("inf")
for _ in range(repeat):
    start = time.perf_counter()
    for ex in tfrecord_loader(path, None):
        main = [np.asarray(Image.open(io.BytesIO(b)).convert("RGB")) for b in ex["steps/observation/image"]]
        wrist = [np.asarray(Image.open(io.BytesIO(b)).convert("RGB")) for b in ex["steps/observation/wrist_image"]]
        state, action = np.asarray(ex["steps/observation/state"]), np.asarray(ex["steps/action"])
    best = min(best, time.perf_counter() - start)
print(len(main) / best)
"#;

fn python(script: &str, args: &[String]) -> Option<String> {
    let out = Command::new("python3")
        .args(["-c", script])
        .args(args)
        .env("OMP_NUM_THREADS", "1")
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let (frames, size, repeat) = (
        flag("--frames", 300),
        flag("--size", 256),
        flag("--repeat", 5),
    );
    let root = std::env::temp_dir().join(format!("deltavla-source-bench-{}", std::process::id()));
    println!("| format | episode | ours (frames/s) | Python reader (frames/s) | ours / Python |");
    println!("|---|---|---|---|---|");
    let cases = [
        (
            "MCAP (ROS 2)",
            "mcap",
            WRITE_MCAP,
            READ_MCAP,
            "episode.mcap",
        ),
        (
            "RLDS",
            "rlds",
            WRITE_RLDS,
            READ_RLDS,
            "bench.tfrecord-00000-of-00001",
        ),
    ];
    for (label, dir, write, read, file) in cases {
        let dir = root.join(dir);
        let args = [
            dir.display().to_string(),
            frames.to_string(),
            size.to_string(),
        ];
        if python(&format!("{PATTERN}{write}"), &args).is_none() {
            println!("python3 with numpy, Pillow, mcap-ros2-support and tfrecord is needed to write the {label} file; stopping");
            return;
        }
        let ours = ours_frames_per_s(&dir, frames, repeat);
        let theirs = python(
            read,
            &[dir.join(file).display().to_string(), repeat.to_string()],
        )
        .and_then(|s| s.parse::<f64>().ok());
        let (theirs, ratio) = match theirs {
            Some(p) => (format!("{p:.0}"), format!("{:.2}×", ours / p)),
            None => ("n/a".into(), "n/a".into()),
        };
        println!("| {label} | {size}×{size}, {frames} frames, 2 cameras | {ours:.0} | {theirs} | {ratio} |");
    }
    let _ = std::fs::remove_dir_all(&root);
}

/// Open, list and load the one episode, best of `repeat`.
fn ours_frames_per_s(dir: &Path, frames: usize, repeat: usize) -> f64 {
    let mut best = f64::INFINITY;
    for _ in 0..repeat.max(1) {
        let start = Instant::now();
        let source = open_source(dir).unwrap();
        let refs = source.episodes().unwrap();
        let episode = source.load(&refs[0], 0).unwrap();
        best = best.min(start.elapsed().as_secs_f64());
        assert_eq!(episode.frames, frames);
        assert_eq!(episode.cameras.len(), 2);
    }
    frames as f64 / best
}

//! Video decode throughput: our decoder (OpenCV videoio, FFmpeg backend, frames picked by timestamp, RGB
//! out) against PyAV decoding the same file to RGB in the same invocation, on a LIBERO-sized episode (256×256,
//! 300 frames, AV1 as LeRobot encodes it: libsvtav1, yuv420p, g=2, crf=30) and on an H.264 one. The files are
//! written by PyAV into a temporary directory; without python3 + PyAV the bench says so and stops.
//!
//! `cargo bench --workspace --bench video_decode [-- --frames N --size S --repeat R]`

#![allow(clippy::unwrap_used)] // Benchmarks may unwrap: a panic is their failure report.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use deltavla_pipeline::{video_decoder_name, VideoDecoders, VIDEO_TOLERANCE_S};

#[path = "../../benches/support/flags.rs"]
mod flags;
use flags::flag;

/// Writes the test video with PyAV, or says why it cannot.
const WRITE: &str = r#"
import sys, av, numpy as np
path, codec, n, size = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
y, x = np.mgrid[0:size, 0:size]
with av.open(path, "w") as out:
    s = out.add_stream(codec, rate=10, options={"g": "2", "crf": "30"})
    s.pix_fmt, s.width, s.height = "yuv420p", size, size
    for k in range(n):
        img = np.zeros((size, size, 3), np.uint8)
        img[..., 0] = (x + 2 * k) % 256; img[..., 1] = y % 256; img[..., 2] = 90
        img[(abs(x - (20 + k) % size) < 12) & (abs(y - size // 2) < 12)] = [230, 30, 40]
        for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")): out.mux(p)
    for p in s.encode(): out.mux(p)
"#;

/// PyAV decoding every frame to RGB (`to_ndarray("rgb24")`, as LeRobot's decoder does), best of `repeat`;
/// prints frames/s. Threads: FFmpeg's automatic choice, as OpenCV's backend uses.
const DECODE: &str = r#"
import sys, time, av
path, repeat = sys.argv[1], int(sys.argv[2])
best = float("inf")
for _ in range(repeat):
    start = time.perf_counter()
    with av.open(path) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        n = sum(1 for f in c.decode(s) if f.to_ndarray(format="rgb24") is not None)
    best = min(best, time.perf_counter() - start)
print(n / best)
"#;

fn main() {
    let (frames, size, repeat) = (
        flag("--frames", 300),
        flag("--size", 256),
        flag("--repeat", 10),
    );
    let dir = std::env::temp_dir().join(format!("deltavla-video-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    println!("decoder: {}", video_decoder_name());
    println!("| file | ours (frames/s) | PyAV (frames/s) | ours / PyAV |");
    println!("|---|---|---|---|");
    for (codec, label) in [("libsvtav1", "AV1"), ("libx264", "H.264")] {
        let path = dir.join(format!("{label}.mp4"));
        let written = Command::new("python3")
            .args(["-c", WRITE])
            .arg(&path)
            .args([codec, &frames.to_string(), &size.to_string()])
            .output();
        match written {
            Ok(out) if out.status.success() => {}
            _ => {
                println!("python3 with PyAV (pip install av) is needed to write the test videos; stopping");
                return;
            }
        }
        let ours = ours_frames_per_s(&path, frames, repeat);
        let pyav = Command::new("python3")
            .args(["-c", DECODE])
            .arg(&path)
            .arg(repeat.to_string())
            .output()
            .ok()
            .filter(|o| o.status.success())
            .and_then(|o| {
                String::from_utf8_lossy(&o.stdout)
                    .trim()
                    .parse::<f64>()
                    .ok()
            });
        let (theirs, ratio) = match pyav {
            Some(p) => (format!("{p:.0}"), format!("{:.2}×", ours / p)),
            None => ("n/a".into(), "n/a".into()),
        };
        println!("| {label} {size}×{size}, {frames} frames | {ours:.0} | {theirs} | {ratio} |");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every frame by its timestamp (k / 10 s), one fresh decoder per pass, best of `repeat`.
fn ours_frames_per_s(path: &Path, frames: usize, repeat: usize) -> f64 {
    let timestamps: Vec<f64> = (0..frames).map(|k| k as f64 / 10.0).collect();
    let mut best = f64::INFINITY;
    for _ in 0..repeat.max(1) {
        let decoders = VideoDecoders::default();
        let start = Instant::now();
        let decoded = decoders
            .frames_at(path, "bench", "main", &timestamps, VIDEO_TOLERANCE_S, false)
            .unwrap();
        best = best.min(start.elapsed().as_secs_f64());
        assert_eq!(
            decoded.pixels.len(),
            frames * decoded.height * decoded.width * 3
        );
    }
    frames as f64 / best
}

"""Writes small LeRobot video datasets the way LeRobot writes them (PyAV encoders, pyarrow Parquet), in both
layouts, plus what PyAV decodes from each video (the reference the Rust decoder is compared with), and bad
inputs.

usage: python3 make_lerobot_video.py OUT_DIR

OUT_DIR/good/v21      LeRobot v2.1: one MP4 per episode and camera (main camera AV1, wrist camera H.264)
OUT_DIR/good/v30      LeRobot v3.0: three episodes in one data file and one MP4 per camera (AV1); the
                      third starts 4.9 s in, far enough for the reader to seek to it
OUT_DIR/reference/<dataset>/<feature>/episode_<e>.rgb
                      PyAV's `to_ndarray(format="rgb24")` of that episode's frames, raw bytes, frames × H × W × 3
OUT_DIR/bad/...       truncated_mp4 (no index), truncated_frames (index first, frames cut), short_video (more
                      rows than frames), missing_video
"""
import json
import os
import shutil
import sys

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

FPS = 10
SIZE = 64
MAIN = "observation.images.image"
WRIST = "observation.images.wrist_image"


def scene(seed, t):
    """A smooth moving scene (a video encoder treats it like a real one, not like noise)."""
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    frames = []
    for k in range(t):
        img = np.zeros((SIZE, SIZE, 3), dtype=np.uint8)
        img[..., 0] = (x * 4 + seed * 30) % 256
        img[..., 1] = (y * 4) % 256
        img[..., 2] = 80 + seed * 10
        cx = 8 + 3 * k + seed
        img[(abs(x - cx) < 6) & (abs(y - 30) < 6)] = [230, 30, 40]
        frames.append(img)
    return frames


def encode(path, frames, codec, faststart=False):
    """As LeRobot's encode_video_frames: yuv420p, g=2, crf=30 for libsvtav1; libx264 for H.264.
    `faststart` puts the index (moov) first, so a truncated file still opens and ends early."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with av.open(path, "w", options={"movflags": "faststart"} if faststart else {}) as container:
        options = {"g": "2", "crf": "30"}
        stream = container.add_stream(codec, rate=FPS, options=options)
        stream.pix_fmt = "yuv420p"
        stream.width = SIZE
        stream.height = SIZE
        for img in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def decode(path):
    """PyAV's frames with their presentation times (seconds)."""
    with av.open(path) as container:
        stream = container.streams.video[0]
        return [(float(f.pts * f.time_base), f.to_ndarray(format="rgb24")) for f in container.decode(stream)]


def save_reference(out, dataset, feature, episode, frames):
    path = f"{out}/reference/{dataset}/{feature}/episode_{episode}.rgb"
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        for img in frames:
            f.write(np.ascontiguousarray(img).tobytes())


def features(codecs):
    spec = {
        "observation.state": {"dtype": "float32", "shape": [8], "names": None},
        "action": {"dtype": "float32", "shape": [7], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    for feature, codec in codecs.items():
        spec[feature] = {
            "dtype": "video", "shape": [SIZE, SIZE, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": SIZE, "video.width": SIZE, "video.codec": codec,
                     "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": FPS,
                     "video.channels": 3, "has_audio": False},
        }
    return spec


def rows(episode, t, first_index, task):
    return {
        "observation.state": pa.array([[float(episode + k)] * 8 for k in range(t)], type=pa.list_(pa.float32(), 8)),
        "action": pa.array([[0.1 * k] * 7 for k in range(t)], type=pa.list_(pa.float32(), 7)),
        "timestamp": pa.array([k / FPS for k in range(t)], type=pa.float32()),
        "frame_index": pa.array(range(t), type=pa.int64()),
        "episode_index": pa.array([episode] * t, type=pa.int64()),
        "index": pa.array(range(first_index, first_index + t), type=pa.int64()),
        "task_index": pa.array([task] * t, type=pa.int64()),
    }


TASKS = ["pick up the black bowl and place it on the plate", "open the top drawer of the cabinet"]


def write_v21(root, out, name, lengths=(12, 9), extra_rows=0, faststart=False):
    codecs = {MAIN: "av1", WRIST: "h264"}
    encoders = {"av1": "libsvtav1", "h264": "libx264"}
    index = 0
    for e, t in enumerate(lengths):
        table = pa.table(rows(e, t + (extra_rows if e == 1 else 0), index, e % 2))
        os.makedirs(f"{root}/data/chunk-000", exist_ok=True)
        pq.write_table(table, f"{root}/data/chunk-000/episode_{e:06d}.parquet")
        index += t
        for feature, codec in codecs.items():
            path = f"{root}/videos/chunk-000/{feature}/episode_{e:06d}.mp4"
            encode(path, scene(e + (5 if feature == WRIST else 0), t), encoders[codec], faststart)
            if out:
                save_reference(out, name, feature, e, [img for _, img in decode(path)])
    os.makedirs(f"{root}/meta", exist_ok=True)
    json.dump({
        "codebase_version": "v2.1", "robot_type": "panda", "fps": FPS, "chunks_size": 1000,
        "total_episodes": len(lengths), "total_frames": sum(lengths),
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": features(codecs),
    }, open(f"{root}/meta/info.json", "w"), indent=2)
    with open(f"{root}/meta/tasks.jsonl", "w") as f:
        for i, task in enumerate(TASKS):
            f.write(json.dumps({"task_index": i, "task": task}) + "\n")
    with open(f"{root}/meta/episodes.jsonl", "w") as f:
        for e, t in enumerate(lengths):
            f.write(json.dumps({"episode_index": e, "tasks": [TASKS[e % 2]], "length": t}) + "\n")


def write_v30(root, out, name, lengths=(8, 41, 6)):
    codecs = {MAIN: "av1"}
    tables, index = [], 0
    for e, t in enumerate(lengths):
        tables.append(pa.table(rows(e, t, index, e % 2)))
        index += t
    os.makedirs(f"{root}/data/chunk-000", exist_ok=True)
    # Row groups of 5 rows: an episode's rows span several, as in a large v3 file.
    pq.write_table(pa.concat_tables(tables), f"{root}/data/chunk-000/file-000.parquet", row_group_size=5)
    # All episodes of a camera in one file, one after the other, as LeRobot v3 concatenates them.
    video = f"{root}/videos/{MAIN}/chunk-000/file-000.mp4"
    encode(video, [img for e, t in enumerate(lengths) for img in scene(e, t)], "libsvtav1")
    decoded = decode(video)
    starts = np.cumsum([0] + list(lengths))
    for e, t in enumerate(lengths):
        save_reference(out, name, MAIN, e, [img for _, img in decoded[starts[e]:starts[e] + t]])
    from_ts = [float(s) / FPS for s in starts[:-1]]
    to_ts = [float(s) / FPS for s in starts[1:]]
    os.makedirs(f"{root}/meta/episodes/chunk-000", exist_ok=True)
    n = len(lengths)
    pq.write_table(pa.table({
        "episode_index": pa.array(range(n), type=pa.int64()),
        "tasks": pa.array([[TASKS[e % 2]] for e in range(n)]),
        "length": pa.array(lengths, type=pa.int64()),
        "data/chunk_index": pa.array([0] * n, type=pa.int64()),
        "data/file_index": pa.array([0] * n, type=pa.int64()),
        "dataset_from_index": pa.array(starts[:-1], type=pa.int64()),
        "dataset_to_index": pa.array(starts[1:], type=pa.int64()),
        f"videos/{MAIN}/chunk_index": pa.array([0] * n, type=pa.int64()),
        f"videos/{MAIN}/file_index": pa.array([0] * n, type=pa.int64()),
        f"videos/{MAIN}/from_timestamp": pa.array(from_ts, type=pa.float64()),
        f"videos/{MAIN}/to_timestamp": pa.array(to_ts, type=pa.float64()),
    }), f"{root}/meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": pa.array(range(len(TASKS)), type=pa.int64()), "task": TASKS}),
                   f"{root}/meta/tasks.parquet")
    json.dump({
        "codebase_version": "v3.0", "robot_type": "panda", "fps": FPS, "chunks_size": 1000,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features(codecs),
    }, open(f"{root}/meta/info.json", "w"), indent=2)


def main(out):
    shutil.rmtree(out, ignore_errors=True)
    write_v21(f"{out}/good/v21", out, "v21")
    write_v30(f"{out}/good/v30", out, "v30")

    write_v21(f"{out}/bad/truncated_mp4", None, "bad")
    victim = f"{out}/bad/truncated_mp4/videos/chunk-000/{MAIN}/episode_000001.mp4"
    data = open(victim, "rb").read()
    open(victim, "wb").write(data[: len(data) // 3])

    # The index first, then half the frames' data: the file opens and ends early.
    write_v21(f"{out}/bad/truncated_frames", None, "bad", faststart=True)
    victim = f"{out}/bad/truncated_frames/videos/chunk-000/{MAIN}/episode_000001.mp4"
    data = open(victim, "rb").read()
    open(victim, "wb").write(data[: len(data) // 2])

    # Episode 1's data file has three rows more than its videos have frames.
    write_v21(f"{out}/bad/short_video", None, "bad", extra_rows=3)

    write_v21(f"{out}/bad/missing_video", None, "bad")
    os.remove(f"{out}/bad/missing_video/videos/chunk-000/{WRIST}/episode_000000.mp4")


if __name__ == "__main__":
    main(sys.argv[1])

"""Writes small LIBERO-style datasets with the tools users' files come from (pyarrow, h5py), good and bad,
so the Rust readers are tested on files they did not write themselves.

usage: python3 make_foreign_libero.py OUT_DIR
"""
import json
import math
import os
import shutil
import struct
import sys
import zlib

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def png_rgb(image):
    """Minimal PNG encoder (8-bit RGB, no filter) so no imaging library is needed."""
    h, w, _ = image.shape
    raw = b"".join(b"\x00" + image[y].tobytes() for y in range(h))

    def chunk(kind, data):
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def frames(seed, t, size):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, size=(size, size, 3), dtype=np.uint8)
    return np.stack([np.roll(base, shift=k, axis=1) for k in range(t)])


def image_struct(images, prefix):
    return pa.array([{"bytes": png_rgb(im), "path": f"{prefix}_{i}.png"} for i, im in enumerate(images)],
                    type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]))


def write_lerobot_v2(root, episodes=2, t=6, size=32, compression="snappy", declared=None):
    os.makedirs(f"{root}/meta", exist_ok=True)
    os.makedirs(f"{root}/data/chunk-000", exist_ok=True)
    index = 0
    for e in range(episodes):
        table = pa.table({
            "image": image_struct(frames(e, t, size), "image"),
            "wrist_image": image_struct(frames(100 + e, t, size), "wrist"),
            "state": pa.array([[float(e + k)] * 8 for k in range(t)], type=pa.list_(pa.float32())),
            "actions": pa.array([[0.1 * k] * 7 for k in range(t)], type=pa.list_(pa.float32())),
            "timestamp": pa.array([k / 10 for k in range(t)], type=pa.float32()),
            "frame_index": pa.array(range(t), type=pa.int64()),
            "episode_index": pa.array([e] * t, type=pa.int64()),
            "index": pa.array(range(index, index + t), type=pa.int64()),
            "task_index": pa.array([e % 2] * t, type=pa.int64()),
        })
        index += t
        pq.write_table(table, f"{root}/data/chunk-000/episode_{e:06d}.parquet", compression=compression)
    shape = declared or [size, size, 3]
    info = {
        "codebase_version": "v2.1", "fps": 10, "chunks_size": 1000, "total_episodes": episodes,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "features": {
            "image": {"dtype": "image", "shape": shape}, "wrist_image": {"dtype": "image", "shape": shape},
            "state": {"dtype": "float32", "shape": [8]}, "actions": {"dtype": "float32", "shape": [7]},
        },
    }
    json.dump(info, open(f"{root}/meta/info.json", "w"))
    with open(f"{root}/meta/tasks.jsonl", "w") as f:
        f.write(json.dumps({"task_index": 0, "task": "pick up the black bowl"}) + "\n")
        f.write(json.dumps({"task_index": 1, "task": "open the top drawer"}) + "\n")
    with open(f"{root}/meta/episodes.jsonl", "w") as f:
        for e in range(episodes):
            f.write(json.dumps({"episode_index": e, "tasks": ["x"], "length": t}) + "\n")


def write_lerobot_v3(root, t=5, size=24):
    """Two episodes in one data file, in row groups of 3 rows, so an episode spans row groups."""
    os.makedirs(f"{root}/meta/episodes/chunk-000", exist_ok=True)
    os.makedirs(f"{root}/data/chunk-000", exist_ok=True)
    images = np.concatenate([frames(7, t, size), frames(8, t, size)])
    n = 2 * t
    pq.write_table(pa.table({
        "observation.images.image": image_struct(images, "image"),
        "observation.state": pa.array([[0.5] * 8] * n, type=pa.list_(pa.float64())),
        "action": pa.array([[0.2] * 7] * n, type=pa.list_(pa.float32(), 7)),
        "timestamp": pa.array([k % t / 10 for k in range(n)], type=pa.float32()),
        "frame_index": pa.array([k % t for k in range(n)], type=pa.int64()),
        "episode_index": pa.array([k // t for k in range(n)], type=pa.int64()),
        "index": pa.array(range(n), type=pa.int64()),
        "task_index": pa.array([0] * n, type=pa.int64()),
    }), f"{root}/data/chunk-000/file-000.parquet", compression="zstd", row_group_size=3)
    pq.write_table(pa.table({
        "episode_index": pa.array([0, 1], type=pa.int64()),
        "data/chunk_index": pa.array([0, 0], type=pa.int64()),
        "data/file_index": pa.array([0, 0], type=pa.int64()),
        "dataset_from_index": pa.array([0, t], type=pa.int64()),
        "dataset_to_index": pa.array([t, n], type=pa.int64()),
        "length": pa.array([t, t], type=pa.int64()),
    }), f"{root}/meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": pa.array([0], type=pa.int64()), "task": ["stack the cups"]}),
                   f"{root}/meta/tasks.parquet")
    json.dump({
        "codebase_version": "v3.0", "fps": 10, "chunks_size": 1000,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "features": {"observation.images.image": {"dtype": "image", "shape": [size, size, 3]},
                     "observation.state": {"dtype": "float32", "shape": [8]},
                     "action": {"dtype": "float32", "shape": [7]}},
    }, open(f"{root}/meta/info.json", "w"))


def write_hdf5(path, demos=11, t=4, size=16, instruction="put the bowl on the plate", tweak=None):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": instruction})
        for d in range(demos):
            demo = data.create_group(f"demo_{d}")
            obs = demo.create_group("obs")
            # Frame k of demo d: every pixel's red channel is d, green is k (upside-down like LIBERO).
            img = np.zeros((t, size, size, 3), dtype=np.uint8)
            img[..., 0] = d
            img[..., 1] = np.arange(t, dtype=np.uint8)[:, None, None]
            img[:, 0, 0, 2] = 200  # marks the stored top-left; upright it is the bottom-right
            obs["agentview_rgb"] = img
            obs["eye_in_hand_rgb"] = img
            obs["ee_states"] = np.zeros((t, 6))
            obs["gripper_states"] = np.zeros((t, 2))
            obs["joint_states"] = np.zeros((t, 7))
            demo["actions"] = np.full((t, 7), 0.25)
            if tweak:
                tweak(d, demo, obs)


def main(out):
    shutil.rmtree(out, ignore_errors=True)
    write_lerobot_v2(f"{out}/good/lerobot_v2")
    write_lerobot_v3(f"{out}/good/lerobot_v3")
    write_hdf5(f"{out}/good/hdf5/KITCHEN_SCENE1_put_the_bowl_demo.hdf5")

    # Bad inputs, one defect each.
    write_lerobot_v2(f"{out}/bad/truncated_parquet")
    victim = f"{out}/bad/truncated_parquet/data/chunk-000/episode_000001.parquet"
    data = open(victim, "rb").read()
    open(victim, "wb").write(data[: len(data) // 2])

    write_lerobot_v2(f"{out}/bad/missing_fps")
    info = json.load(open(f"{out}/bad/missing_fps/meta/info.json"))
    del info["fps"]
    json.dump(info, open(f"{out}/bad/missing_fps/meta/info.json", "w"))

    write_lerobot_v2(f"{out}/bad/wrong_image_size", declared=[64, 64, 3])

    write_lerobot_v2(f"{out}/bad/corrupt_png")
    path = f"{out}/bad/corrupt_png/data/chunk-000/episode_000000.parquet"
    table = pq.read_table(path)
    images = table.column("image").to_pylist()
    images[2]["bytes"] = images[2]["bytes"][:40]
    table = table.set_column(0, "image", pa.array(images, type=table.schema.field("image").type))
    pq.write_table(table, path)

    def nan_actions(d, demo, obs):
        if d == 1:
            actions = demo["actions"][()]
            actions[2, 3] = math.nan
            del demo["actions"]
            demo["actions"] = actions

    write_hdf5(f"{out}/bad/nan_actions/task_demo.hdf5", demos=3, tweak=nan_actions)
    write_hdf5(f"{out}/bad/empty_instruction/task_demo.hdf5", demos=2, instruction="  ")

    def short_state(d, demo, obs):
        if d == 0:
            del obs["ee_states"]
            obs["ee_states"] = np.zeros((2, 6))

    write_hdf5(f"{out}/bad/frame_count_mismatch/task_demo.hdf5", demos=2, tweak=short_state)
    def inf_state(d, demo, obs):
        if d == 1:
            state = obs["gripper_states"][()]
            state[3, 1] = math.inf
            del obs["gripper_states"]
            obs["gripper_states"] = state

    write_hdf5(f"{out}/bad/inf_state/task_demo.hdf5", demos=2, tweak=inf_state)

    # LeRobot v2 with -inf in the second episode's actions (rewritten by pyarrow).
    write_lerobot_v2(f"{out}/bad/inf_actions")
    path = f"{out}/bad/inf_actions/data/chunk-000/episode_000001.parquet"
    table = pq.read_table(path)
    actions = table.column("actions").to_pylist()
    actions[4][0] = -math.inf
    table = table.set_column(table.schema.get_field_index("actions"), "actions",
                             pa.array(actions, type=table.schema.field("actions").type))
    pq.write_table(table, path)

    # info.json without each of the other fields the reader needs.
    for field in ["codebase_version", "data_path", "features"]:
        write_lerobot_v2(f"{out}/bad/missing_{field}")
        info = json.load(open(f"{out}/bad/missing_{field}/meta/info.json"))
        del info[field]
        json.dump(info, open(f"{out}/bad/missing_{field}/meta/info.json", "w"))

    # LeRobot v3: meta/episodes claims more rows than the data file holds for episode 1; and a data file
    # cut in half.
    write_lerobot_v3(f"{out}/bad/v3_row_count")
    episodes = f"{out}/bad/v3_row_count/meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(episodes)
    table = table.set_column(table.schema.get_field_index("dataset_to_index"), "dataset_to_index",
                             pa.array([5, 12], type=pa.int64()))
    pq.write_table(table, episodes)
    write_lerobot_v3(f"{out}/bad/v3_truncated")
    victim = f"{out}/bad/v3_truncated/data/chunk-000/file-000.parquet"
    data = open(victim, "rb").read()
    open(victim, "wb").write(data[: len(data) * 2 // 3])

    os.makedirs(f"{out}/bad/truncated_hdf5", exist_ok=True)
    write_hdf5(f"{out}/bad/truncated_hdf5/task_demo.hdf5", demos=2)
    data = open(f"{out}/bad/truncated_hdf5/task_demo.hdf5", "rb").read()
    open(f"{out}/bad/truncated_hdf5/task_demo.hdf5", "wb").write(data[: len(data) // 3])


if __name__ == "__main__":
    main(sys.argv[1])

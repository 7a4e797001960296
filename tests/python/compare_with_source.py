"""Compares the shards of a `prep run` with the dataset they were made from, read by the tools that wrote it
(pyarrow for LeRobot, h5py for LIBERO HDF5; frames decoded by Pillow): per episode, every action, state and
timestamp value and every main-camera pixel, and the instruction.

usage: python3 compare_with_source.py OUT_DIR SOURCE_DIR lerobot_v2|lerobot_v3|hdf5
"""
import glob
import io
import json
import os
import sys

import h5py
import numpy as np
import pyarrow.parquet as pq
from PIL import Image


def png(data):
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def lerobot(src, version):
    info = json.load(open(f"{src}/meta/info.json"))
    if version == "lerobot_v2":
        tasks = {t["task_index"]: t["task"] for t in map(json.loads, open(f"{src}/meta/tasks.jsonl"))}
        names = ("image", "state", "actions")
        files = sorted(glob.glob(f"{src}/data/*/*.parquet"))
    else:
        table = pq.read_table(f"{src}/meta/tasks.parquet").to_pydict()
        tasks = dict(zip(table["task_index"], table["task"]))
        names = ("observation.images.image", "observation.state", "action")
        files = sorted(glob.glob(f"{src}/data/*/*.parquet"))
    episodes = {}
    for path in files:
        table = pq.read_table(path).to_pydict()
        rel = os.path.relpath(path, src)
        for e in sorted(set(table["episode_index"])):
            rows = [i for i, x in enumerate(table["episode_index"]) if x == e]
            key = rel if version == "lerobot_v2" else f"{rel}#episode_{e}"
            episodes[key] = {
                "frames": [png(table[names[0]][i]["bytes"]) for i in rows],
                "state": np.array([table[names[1]][i] for i in rows], np.float32),
                "action": np.array([table[names[2]][i] for i in rows], np.float32),
                "timestamp": np.array([table["timestamp"][i] for i in rows], np.float32),
                "instruction": tasks[table["task_index"][rows[0]]],
            }
    assert info["fps"] > 0
    return episodes


def hdf5(src):
    episodes = {}
    for path in sorted(glob.glob(f"{src}/*.hdf5")):
        with h5py.File(path, "r") as f:
            instruction = json.loads(f["data"].attrs["problem_info"])["language_instruction"].strip()
            for demo in f["data"]:
                d = f["data"][demo]
                n = d["actions"].shape[0]
                episodes[f"{os.path.basename(path)}#{demo}"] = {
                    # LIBERO stores frames upside-down; the shards hold them upright.
                    "frames": list(d["obs/agentview_rgb"][()][:, ::-1, ::-1]),
                    "state": np.concatenate([d["obs/ee_states"][()], d["obs/gripper_states"][()]], 1).astype(np.float32),
                    "action": d["actions"][()].astype(np.float32),
                    "timestamp": (np.arange(n) / np.float32(20.0)).astype(np.float32),
                    "instruction": instruction,
                }
    return episodes


def main(out, src, kind):
    source = hdf5(src) if kind == "hdf5" else lerobot(src, kind)
    table = pq.read_table(sorted(glob.glob(f"{out}/shards/*.parquet"))).to_pydict()
    seen = set()
    for key in sorted(set(table["episode_key"])):
        rows = sorted((table["frame_index"][i], i) for i, k in enumerate(table["episode_key"]) if k == key)
        rows = [i for _, i in rows]
        want = source[key]
        assert len(rows) == len(want["action"]), (key, len(rows), len(want["action"]))
        got = lambda name: np.array([table[name][i] for i in rows], np.float32)
        for name, column in [("action", "action"), ("state", "observation.state"), ("timestamp", "timestamp")]:
            assert np.array_equal(got(column), want[name]), (key, name, got(column), want[name])
        for k, i in enumerate(rows):
            assert np.array_equal(png(table["observation.images.agentview"][i]), want["frames"][k]), (key, k)
        assert all(table["instruction"][i] == want["instruction"] for i in rows), key
        seen.add(key)
    assert seen == set(source), (sorted(set(source) - seen), sorted(seen - set(source)))
    print(f"ok: {len(seen)} episodes equal to the source")


if __name__ == "__main__":
    main(*sys.argv[1:4])

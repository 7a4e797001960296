"""Writes the fuzz targets' seed corpora (fuzz/seeds/<target>/) from the test data the foreign writers make
(tests/python/make_*.py: pyarrow, h5py, PyAV, tfrecord, the mcap writers, Pillow), so every seed is a file
another tool wrote. Messages and records are cut out of their containers by the mcap and tfrecord readers.

usage: python3 fuzz/make_seeds.py        (from the repository root; needs .ci/run's Python packages)
"""
import hashlib
import io
import os
import shutil
import struct
import subprocess
import sys
import tempfile

import numpy as np
import pyarrow.parquet as pq
from mcap.reader import make_reader

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SEEDS = os.path.join(ROOT, "fuzz", "seeds")
LIMIT = 64 * 1024  # bytes per seed: small inputs mutate faster


def keep(target, data):
    if len(data) > LIMIT:
        return
    os.makedirs(os.path.join(SEEDS, target), exist_ok=True)
    name = hashlib.sha256(data).hexdigest()[:16]
    open(os.path.join(SEEDS, target, name), "wb").write(data)


def files(root, suffix):
    for base, _, names in os.walk(root):
        for name in sorted(names):
            if suffix in name:
                yield os.path.join(base, name)


def tfrecord_records(path):
    """The data of each record, by the framing alone (checksums not needed for seeds)."""
    data = open(path, "rb").read()
    at = 0
    while at + 12 <= len(data):
        (length,) = struct.unpack("<Q", data[at:at + 8])
        if at + 16 + length > len(data):
            break
        yield data[at + 12:at + 12 + length]
        at += 16 + length


def main():
    shutil.rmtree(SEEDS, ignore_errors=True)
    work = tempfile.mkdtemp(prefix="deltavla-seeds-")
    for script in ["make_rlds.py", "make_mcap.py", "make_foreign_libero.py"]:
        subprocess.run([sys.executable, os.path.join(ROOT, "tests", "python", script),
                        os.path.join(work, script)], check=True)
    for path in files(os.path.join(work, "make_rlds.py"), ".tfrecord"):
        keep("tfrecord", open(path, "rb").read())
        for record in tfrecord_records(path):
            keep("tf_example", record)
    for path in files(os.path.join(work, "make_mcap.py"), ".mcap"):
        keep("mcap", open(path, "rb").read())
        try:
            with open(path, "rb") as f:
                for schema, channel, message in make_reader(f).iter_messages():
                    target = "foxglove" if channel.message_encoding == "protobuf" else "ros2_cdr"
                    keep(target, message.data)
        except Exception:  # the damaged recordings end early; what was read is kept
            pass
    # LeRobot metadata as the generator writes it: info.json whole, jsonl files line by line.
    for path in files(os.path.join(work, "make_foreign_libero.py"), ".json"):
        keep("lerobot_meta", open(path, "rb").read())
    for path in files(os.path.join(work, "make_foreign_libero.py"), ".jsonl"):
        for line in open(path, "rb").read().splitlines()[:3]:
            keep("lerobot_meta", line)
    for path in files(os.path.join(work, "make_foreign_libero.py"), ".parquet"):
        keep("parquet", open(path, "rb").read())
        try:
            table = pq.read_table(path)
        except Exception:
            continue
        for column in table.column_names:
            if column.startswith("image") or column.startswith("observation.images"):
                for cell in table.column(column).to_pylist()[:2]:
                    keep("image_frame", cell["bytes"])
    for path in files(os.path.join(work, "make_rlds.py"), "jpeg"):
        for record in tfrecord_records(path):
            # The JPEG frames inside a record: find their start-of-image markers.
            start = record.find(b"\xff\xd8\xff")
            end = record.find(b"\xff\xd9", start)
            if start >= 0 and end > start:
                keep("image_frame", record[start:end + 2])
    # Raw pixel layouts: header (encoding, height, width, step: u8 + 3 × u16 LE) + pixels, one per encoding.
    rng = np.random.default_rng(0)
    for encoding, channels in enumerate([3, 3, 4, 4, 1]):
        height, width = 4, 5
        step = width * channels + encoding
        head = struct.pack("<BHHH", encoding, height, width, step)
        keep("raw_pixels", head + rng.integers(0, 255, size=step * height, dtype=np.uint8).tobytes())
    shutil.rmtree(work, ignore_errors=True)
    for target in sorted(os.listdir(SEEDS)):
        print(target, len(os.listdir(os.path.join(SEEDS, target))), "seeds")


if __name__ == "__main__":
    main()

"""Writes a small RLDS dataset in TFDS's TFRecord layout (OpenVLA's modified_libero_rlds keys) with the
`tfrecord` package's writer (framing, CRCs and tf.train.Example protos are its own), plus bad copies.

usage: python3 make_rlds.py OUT_DIR

OUT_DIR/good/libero_rlds/          two files, three episodes (one record each), PNG main and wrist images
OUT_DIR/good/libero_rlds_jpeg/     one episode with JPEG images (as TFDS stores LIBERO; written by Pillow), and
OUT_DIR/reference/jpeg_<camera>.rgb the frames libjpeg-turbo (Pillow) decodes from them (raw RGB, steps × H × W × 3)
OUT_DIR/reference/png_<e>_<camera>.rgb  the images episode e was made from (raw RGB)
OUT_DIR/expected.json              per episode of good/libero_rlds: steps, instruction, state and action
OUT_DIR/bad/crc_error/             one data byte flipped in the second record
OUT_DIR/bad/truncated/             the file cut inside its last record
OUT_DIR/bad/missing_action/        an episode without steps/action
"""
import io
import json
import os
import shutil
import sys

import numpy as np
from tfrecord import TFRecordWriter

sys.path.insert(0, os.path.dirname(__file__))
from make_foreign_libero import png_rgb  # noqa: E402  (the same minimal PNG encoder)

SIZE = 32
INSTRUCTIONS = ["put the bowl on the plate", "open the top drawer", "stack the cups"]


def scene(seed, t):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, size=(SIZE, SIZE, 3), dtype=np.uint8)
    return [np.roll(base, shift=k, axis=1) for k in range(t)]


def smooth_scene(seed, t):
    """A camera-like scene (gradients and an object), for the lossy JPEG frames."""
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    frames = []
    for k in range(t):
        img = np.zeros((SIZE, SIZE, 3), np.uint8)
        img[..., 0] = (x * 6 + seed * 20) % 256
        img[..., 1] = (y * 5) % 256
        img[..., 2] = 90
        img[(abs(x - 8 - 2 * k) < 5) & (abs(y - 16) < 5)] = [220, 40, 40]
        frames.append(img)
    return frames


def episode(e, t, encode=png_rgb, drop=(), scenes=scene):
    state = [[float(e + k + i / 10) for i in range(8)] for k in range(t)]
    action = [[float(k) / 10 - i / 100 for i in range(7)] for k in range(t)]
    datum = {
        "steps/observation/image": ([encode(im) for im in scenes(e, t)], "byte"),
        "steps/observation/wrist_image": ([encode(im) for im in scenes(100 + e, t)], "byte"),
        "steps/observation/state": (np.array(state, np.float32).ravel().tolist(), "float"),
        "steps/observation/joint_state": (np.zeros(t * 7, np.float32).tolist(), "float"),
        "steps/action": (np.array(action, np.float32).ravel().tolist(), "float"),
        "steps/language_instruction": ([INSTRUCTIONS[e % 3].encode()] * t, "byte"),
        "steps/is_first": ([int(k == 0) for k in range(t)], "int"),
        "steps/is_last": ([int(k == t - 1) for k in range(t)], "int"),
        "steps/is_terminal": ([int(k == t - 1) for k in range(t)], "int"),
        "steps/reward": ([float(k == t - 1) for k in range(t)], "float"),
        "steps/discount": ([1.0] * t, "float"),
        "episode_metadata/file_path": ([f"/data/libero/task_{e}.hdf5".encode()], "byte"),
    }
    for key in drop:
        del datum[key]
    expected = {"steps": t, "instruction": INSTRUCTIONS[e % 3],
                "state": np.array(state, np.float32).ravel().tolist(),
                "action": np.array(action, np.float32).ravel().tolist()}
    return datum, expected


def write(path, datums):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    writer = TFRecordWriter(path)
    for datum in datums:
        writer.write(datum)
    writer.close()


def jpeg(image):
    """JPEG as TFDS writes LIBERO's frames (libjpeg, here through Pillow), quality 95."""
    from PIL import Image
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=95)
    return buffer.getvalue()


def decode_jpeg(data):
    """libjpeg-turbo's decode (Pillow), as tf.io.decode_jpeg / TFDS decode them."""
    from PIL import Image
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def main(out):
    shutil.rmtree(out, ignore_errors=True)
    name = "libero_spatial_no_noops-train.tfrecord-{:05d}-of-00002"
    eps = [episode(0, 6), episode(1, 4), episode(2, 5)]
    root = f"{out}/good/libero_rlds"
    write(f"{root}/{name.format(0)}", [eps[0][0], eps[1][0]])
    write(f"{root}/{name.format(1)}", [eps[2][0]])
    json.dump({"name": "libero_spatial_no_noops", "version": "1.0.0"}, open(f"{root}/dataset_info.json", "w"))
    json.dump([e[1] for e in eps], open(f"{out}/expected.json", "w"))
    os.makedirs(f"{out}/reference", exist_ok=True)
    for e, (datum, _) in enumerate(eps):
        for camera, seed in [("agentview", e), ("wrist", 100 + e)]:
            with open(f"{out}/reference/png_{e}_{camera}.rgb", "wb") as f:
                for image in scene(seed, datum["steps/is_first"][0].__len__()):
                    f.write(image.tobytes())

    datum, _ = episode(0, 4, encode=jpeg, scenes=smooth_scene)
    write(f"{out}/good/libero_rlds_jpeg/{name.format(0)}", [datum])
    os.makedirs(f"{out}/reference", exist_ok=True)
    for camera, feature in [("agentview", "steps/observation/image"), ("wrist", "steps/observation/wrist_image")]:
        with open(f"{out}/reference/jpeg_{camera}.rgb", "wb") as f:
            for data in datum[feature][0]:
                f.write(np.ascontiguousarray(decode_jpeg(data)).tobytes())

    for case in ["crc_error", "truncated"]:
        write(f"{out}/bad/{case}/{name.format(0)}", [eps[0][0], eps[1][0]])
    victim = f"{out}/bad/crc_error/{name.format(0)}"
    data = bytearray(open(victim, "rb").read())
    data[-40] ^= 0x01  # inside the second record's data
    open(victim, "wb").write(bytes(data))
    victim = f"{out}/bad/truncated/{name.format(0)}"
    data = open(victim, "rb").read()
    open(victim, "wb").write(data[:-100])
    write(f"{out}/bad/missing_action/{name.format(0)}",
          [eps[0][0], episode(1, 4, drop=("steps/action",))[0]])


if __name__ == "__main__":
    main(sys.argv[1])

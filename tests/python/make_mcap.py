"""Writes small ROS 2 MCAP recordings with the `mcap` / `mcap-ros2-support` writers (CDR serialization,
zstd-compressed chunks, indexes: all theirs), good and bad, plus what the reader must get out of them.

usage: python3 make_mcap.py OUT_DIR

OUT_DIR/good/robot/         two recordings (one episode each) + topics.toml:
                            /camera/image  sensor_msgs/msg/Image (rgb8) at 10 Hz      → main camera
                            /wrist/image   sensor_msgs/msg/CompressedImage (png), 10 Hz → wrist camera
                            /joint_states  sensor_msgs/msg/JointState at 30 Hz        → state (position)
                            /action        sensor_msgs/msg/JointState at 10 Hz        → action (position)
                            /instruction   std_msgs/msg/String, once
OUT_DIR/good/plain/         recording 0 again, written with no chunks and no summary section
OUT_DIR/good/foxglove/      one Foxglove recording (`mcap-protobuf-support` writer, lz4 chunks of 4 KiB),
                            no topics.toml (roles come from --role flags):
                            /cam/front     foxglove.RawImage (bgra8, rows padded)   → main camera
                            /cam/hand      foxglove.CompressedImage (png)          → wrist camera
                            /robot/joints  foxglove.JointStates at 15 Hz           → state
                            /robot/command foxglove.JointStates at 5 Hz            → action
                            /episode       foxglove.Log, one message per episode start (two episodes)
OUT_DIR/expected.json       per recording: frames, instruction, state, action (aligned to 10 fps)
OUT_DIR/foxglove.json       per episode of the Foxglove recording, the same at 5 fps
OUT_DIR/reference/<n>_<camera>.rgb  the images written, in frame order (raw RGB)
OUT_DIR/reference/fox<e>_<camera>.rgb  the Foxglove episodes' frames at 5 fps
OUT_DIR/bad/corrupt_chunk/  recording 1's bytes damaged in the middle (inside a compressed chunk)
OUT_DIR/bad/missing_topic/  recording 1 without /action
"""
import json
import os
import shutil
import sys

import numpy as np
from mcap_ros2.writer import Writer

sys.path.insert(0, os.path.dirname(__file__))
from make_foreign_libero import png_rgb  # noqa: E402

TIME = "int32 sec\nuint32 nanosec"
HEADER = "builtin_interfaces/Time stamp\nstring frame_id"
SEP = "=" * 80


def msgdef(body, *deps):
    parts = [body] + [f"{SEP}\nMSG: {name}\n{text}" for name, text in deps]
    return "\n".join(parts)


DEPS = [("std_msgs/Header", HEADER), ("builtin_interfaces/Time", TIME)]
IMAGE = msgdef("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
               "uint32 step\nuint8[] data", *DEPS)
COMPRESSED = msgdef("std_msgs/Header header\nstring format\nuint8[] data", *DEPS)
JOINTS = msgdef("std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort",
                *DEPS)
STRING = "string data"
SIZE = 24
START = 1_700_000_000 * 10**9  # nanoseconds


def header(ns):
    return {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "base"}


def image(seed, k):
    rng = np.random.default_rng(seed)
    return np.roll(rng.integers(0, 255, size=(SIZE, SIZE, 3), dtype=np.uint8), shift=k, axis=1)


def plain_mcap_writer(**options):
    """The mcap package's writer told to write no chunks and no summary (as a recorder that streams
    straight to disk and is stopped without finishing its index does)."""
    from mcap.writer import IndexType, Writer as McapWriter
    return McapWriter(**options, use_chunking=False, repeat_channels=False, repeat_schemas=False,
                      use_statistics=False, use_summary_offsets=False, index_types=IndexType.NONE)


def record(path, n, frames, instruction, skip=(), plain=False):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    expected = {"frames": frames, "instruction": instruction, "state": [], "action": []}
    refs = {"agentview": [], "wrist": []}
    with open(path, "wb") as f:
        if plain:
            import mcap_ros2.writer
            chunked, mcap_ros2.writer.McapWriter = mcap_ros2.writer.McapWriter, plain_mcap_writer
            try:
                w = Writer(f)
            finally:
                mcap_ros2.writer.McapWriter = chunked
        else:
            w = Writer(f)
        s_image, s_comp = w.register_msgdef("sensor_msgs/msg/Image", IMAGE), w.register_msgdef(
            "sensor_msgs/msg/CompressedImage", COMPRESSED)
        s_joints, s_string = w.register_msgdef("sensor_msgs/msg/JointState", JOINTS), w.register_msgdef(
            "std_msgs/msg/String", STRING)
        w.write_message("/instruction", s_string, {"data": instruction}, log_time=START, publish_time=START)
        # State at 30 Hz, slightly offset: the reader takes the message nearest each 10 fps frame time.
        for j in range(3 * frames):
            ns = START + j * 33_333_333 + 1_000_000
            pos = [float(n * 100 + j) + i / 10 for i in range(7)]
            w.write_message("/joint_states", s_joints, {"header": header(ns), "name": [f"j{i}" for i in range(7)],
                            "position": pos, "velocity": [], "effort": []}, log_time=ns, publish_time=ns)
        for k in range(frames):
            ns = START + k * 100_000_000
            main, wrist = image(n * 10 + 1, k), image(n * 10 + 2, k)
            refs["agentview"].append(main)
            refs["wrist"].append(wrist)
            w.write_message("/camera/image", s_image, {"header": header(ns), "height": SIZE, "width": SIZE,
                            "encoding": "rgb8", "is_bigendian": 0, "step": SIZE * 3, "data": main.tobytes()},
                            log_time=ns, publish_time=ns)
            w.write_message("/wrist/image", s_comp, {"header": header(ns), "format": "png",
                            "data": png_rgb(wrist)}, log_time=ns, publish_time=ns)
            if "/action" not in skip:
                act = [float(k) / 10 - i / 100 for i in range(7)]
                w.write_message("/action", s_joints, {"header": header(ns), "name": [], "position": act,
                                "velocity": [], "effort": []}, log_time=ns, publish_time=ns)
                expected["action"] += act
            # The state message nearest k/10 s is j = 3k (1 ms after it).
            expected["state"] += [float(n * 100 + 3 * k) + i / 10 for i in range(7)]
        w.finish()
    return expected, refs


TOPICS = """# Which topic plays which role (deltavla's MCAP reader).
fps = 10
main_camera = "/camera/image"
wrist_camera = "/wrist/image"
state = "/joint_states"
action = "/action"
instruction = "/instruction"
"""


def main(out):
    shutil.rmtree(out, ignore_errors=True)
    root = f"{out}/good/robot"
    expected = []
    os.makedirs(f"{out}/reference", exist_ok=True)
    for n, (frames, text) in enumerate([(6, "pick up the red block"), (4, "open the drawer")]):
        exp, refs = record(f"{root}/episode_{n:03d}.mcap", n, frames, text)
        expected.append(exp)
        for camera, images in refs.items():
            with open(f"{out}/reference/{n}_{camera}.rgb", "wb") as f:
                for img in images:
                    f.write(img.tobytes())
    open(f"{root}/topics.toml", "w").write(TOPICS)
    json.dump(expected, open(f"{out}/expected.json", "w"))

    for case in ["corrupt_chunk", "missing_topic"]:
        os.makedirs(f"{out}/bad/{case}", exist_ok=True)
        open(f"{out}/bad/{case}/topics.toml", "w").write(TOPICS)
        record(f"{out}/bad/{case}/episode_000.mcap", 0, 6, "pick up the red block")
    record(f"{out}/bad/corrupt_chunk/episode_001.mcap", 1, 4, "open the drawer")
    victim = f"{out}/bad/corrupt_chunk/episode_001.mcap"
    data = bytearray(open(victim, "rb").read())
    for i in range(len(data) // 2, len(data) // 2 + 16):
        data[i] ^= 0x5A
    open(victim, "wb").write(bytes(data))
    record(f"{out}/bad/missing_topic/episode_001.mcap", 1, 4, "open the drawer", skip=("/action",))
    # Recording 0 again, unchunked and without a summary section.
    record(f"{out}/good/plain/episode_000.mcap", 0, 6, "pick up the red block", plain=True)
    open(f"{out}/good/plain/topics.toml", "w").write(TOPICS)
    foxglove(out)


def foxglove(out):
    """Two episodes in one recording, split by /episode markers; cameras at 10 Hz, sampled at 5 fps."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    from foxglove_schemas_protobuf.Log_pb2 import Log
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from mcap.writer import CompressionType
    from mcap_protobuf.writer import Writer as ProtobufWriter

    def stamp(message, ns):
        message.timestamp.seconds, message.timestamp.nanos = ns // 10**9, ns % 10**9
        return message

    def joints(ns, values):
        message = stamp(JointStates(), ns)
        for i, v in enumerate(values):
            joint = message.joints.add()
            joint.name, joint.position = f"j{i}", v
        return message

    os.makedirs(f"{out}/good/foxglove", exist_ok=True)
    expected = []
    starts = [START, START + 5 * 10**9]
    with open(f"{out}/good/foxglove/session.mcap", "wb") as f:
        w = ProtobufWriter(f, chunk_size=4096, compression=CompressionType.LZ4)
        # Before the first marker: belongs to no episode.
        w.write_message("/robot/joints", joints(START - 10**9, [9.0] * 6), log_time=START - 10**9,
                        publish_time=START - 10**9)
        for e, begin in enumerate(starts):
            frames = 4 + e  # 10 Hz messages over (frames - 1) / 5 s, sampled at 5 fps
            w.write_message("/episode", stamp(Log(message=f"episode {e}", name="recorder"), begin),
                            log_time=begin, publish_time=begin)
            want = {"frames": frames, "state": [], "action": []}
            refs = {"agentview": [], "wrist": []}
            for k in range(2 * frames - 1):
                ns = begin + k * 100_000_000
                front, hand = image(50 + e, k), image(60 + e, k)
                bgra = np.concatenate([front[..., ::-1], np.full((SIZE, SIZE, 1), 7, np.uint8)], axis=2)
                padded = np.zeros((SIZE, SIZE * 4 + 8), np.uint8)
                padded[:, : SIZE * 4] = bgra.reshape(SIZE, SIZE * 4)
                raw = stamp(RawImage(width=SIZE, height=SIZE, encoding="bgra8", step=SIZE * 4 + 8,
                                     data=padded.tobytes(), frame_id="front"), ns)
                w.write_message("/cam/front", raw, log_time=ns, publish_time=ns)
                png = stamp(CompressedImage(format="png", data=png_rgb(hand), frame_id="hand"), ns)
                w.write_message("/cam/hand", png, log_time=ns, publish_time=ns)
                if k % 2 == 0:
                    refs["agentview"].append(front)
                    refs["wrist"].append(hand)
            # State at 15 Hz starting 2 ms after the marker; the message nearest frame j (at j / 5 s) is
            # the 3j-th. Joint 0 is 0.0, which proto3 leaves out of the message.
            for j in range(3 * frames - 2):
                ns = begin + j * 66_666_667 + 2_000_000
                w.write_message("/robot/joints", joints(ns, [0.0] + [e * 10 + j + i / 10 for i in range(1, 6)]),
                                log_time=ns, publish_time=ns)
            for j in range(frames):
                ns = begin + j * 200_000_000
                act = [e - j / 10, j / 10]
                w.write_message("/robot/command", joints(ns, act), log_time=ns, publish_time=ns)
                want["state"] += [0.0] + [e * 10 + 3 * j + i / 10 for i in range(1, 6)]
                want["action"] += act
            expected.append(want)
            for camera, images in refs.items():
                with open(f"{out}/reference/fox{e}_{camera}.rgb", "wb") as r:
                    for img in images:
                        r.write(img.tobytes())
        w.finish()
    json.dump(expected, open(f"{out}/foxglove.json", "w"))


if __name__ == "__main__":
    main(sys.argv[1])

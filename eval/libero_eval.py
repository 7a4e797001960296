#!/usr/bin/env python3
"""Closed-loop LIBERO evaluation of a policy served over openpi's websocket protocol.

Each re-plan sends one observation element (openpi's LIBERO keys) to the policy, executes the first
`--replan-steps` actions of the returned chunk, and repeats until the task's goal holds (the env's
`done` flag) or the step budget runs out.  Results go to OUT/success.json (written atomically after
every task), optional videos to OUT/videos/.

    python eval/libero_eval.py --policy server --host 127.0.0.1 --port 8000 --out out/libero
    python eval/libero_eval.py --policy scripted --suites libero_object --tasks 6 --trials 1 --out /tmp/x

Run it with the venv that eval/install.sh builds.  Exit status: 0 when every trial ran (whether or not
the task was solved), 1 when any trial raised an error (server error reply, bad action shape, ...).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import traceback

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import libero_env  # noqa: E402  (must run before anything imports libero)

libero_env.prepare_runtime()


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--connect-timeout", type=float, default=60.0,
                   help="seconds to keep retrying while the server is not accepting connections yet")
    p.add_argument("--policy", choices=["server", "scripted"], default="server")
    p.add_argument("--suites", default="libero_spatial", help="comma list of LIBERO suites")
    p.add_argument("--tasks", default=None, help="comma list of task ids within each suite (default: all)")
    p.add_argument("--trials", type=int, default=50, help="trials per task")
    p.add_argument("--max-steps", type=int, default=None, help="step budget (default: per-suite standard)")
    p.add_argument("--num-steps-wait", type=int, default=10, help="no-op steps before each trial, not counted")
    p.add_argument("--replan-steps", type=int, default=5, help="actions executed from each chunk")
    p.add_argument("--resolution", type=int, default=None,
                   help="camera height = width (default: server metadata frame_size, else 256)")
    p.add_argument("--seed", type=int, default=7, help="trial j uses env.seed(seed + j)")
    p.add_argument("--send-frames", choices=["raw", "upright"], default="raw",
                   help="raw: images as rendered (upside down); upright: rotated 180 degrees client-side")
    p.add_argument("--video", choices=["none", "gif", "mp4"], default="none")
    p.add_argument("--render", choices=["replan", "every"], default="replan",
                   help="replan: render the cameras only after steps whose observation is sent to the policy "
                        "(same images, ~3x faster with --replan-steps 5); every: after every step "
                        "(forced on with --video)")
    p.add_argument("--out", default="out/libero_eval", help="output directory")
    args = p.parse_args(argv)
    if args.trials < 1 or args.replan_steps < 1 or args.num_steps_wait < 0:
        p.error("--trials and --replan-steps must be >= 1, --num-steps-wait >= 0")
    return args


# ---------------------------------------------------------------------------------------------
# observation / action plumbing


def make_element(obs, prompt: str, send_frames: str) -> dict:
    def frame(img):
        img = np.asarray(img, dtype=np.uint8)
        return np.ascontiguousarray(img[::-1, ::-1] if send_frames == "upright" else img)

    return {
        "observation/image": frame(obs["agentview_image"]),
        "observation/wrist_image": frame(obs["robot0_eye_in_hand_image"]),
        "observation/state": libero_env.robot_state(obs),
        "prompt": str(prompt),
    }


def action_chunk(reply) -> np.ndarray:
    if not isinstance(reply, dict) or "actions" not in reply:
        raise ValueError(f"policy reply has no 'actions': {type(reply).__name__} {list(reply)[:8] if isinstance(reply, dict) else ''}")
    chunk = np.asarray(reply["actions"], dtype=np.float64)
    if chunk.ndim == 1:
        chunk = chunk[None, :]
    if chunk.ndim != 2 or chunk.shape[0] < 1 or chunk.shape[1] < 7:
        raise ValueError(f"expected actions of shape [K, 7], got {list(chunk.shape)}")
    if not np.all(np.isfinite(chunk[:, :7])):
        raise ValueError("actions contain NaN or infinity")
    return chunk[:, :7]


def set_cameras(env, on: bool) -> None:
    """Enable/disable the camera observables.  A disabled observable keeps its sampling clock frozen,
    and toggling happens only between env steps (where that clock is always at the same phase), so the
    images of enabled steps are exactly those an always-rendering run produces (checked bit for bit)."""
    base = env.env
    for name in base.observation_names:
        if name.endswith("_image"):
            base.modify_observable(name, "enabled", on)


def upright_frame(obs) -> np.ndarray:
    return np.concatenate(
        [obs["agentview_image"][::-1, ::-1], obs["robot0_eye_in_hand_image"][::-1, ::-1]], axis=1
    ).astype(np.uint8)


def write_video(path: str, frames, fps: int = 20) -> str:
    """Write frames as gif (Pillow) or mp4 (PyAV); returns the path written."""
    if path.endswith(".gif"):
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
        return path
    import av

    with av.open(path, mode="w") as container:
        codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
        stream = container.add_stream(codec, rate=fps)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


# ---------------------------------------------------------------------------------------------
# policies


class Latency:
    def __init__(self):
        self.ms, self.actions, self.chunk_lengths = [], 0, []

    def add(self, seconds: float, chunk_len: int):
        self.ms.append(seconds * 1000.0)
        self.actions += chunk_len
        self.chunk_lengths.append(chunk_len)

    def summary(self) -> dict:
        if not self.ms:
            return {"requests": 0, "mean_ms": None, "p50_ms": None, "p95_ms": None,
                    "actions_per_s": None, "chunk_length": None}
        ms = np.asarray(self.ms)
        values, counts = np.unique(self.chunk_lengths, return_counts=True)
        return {
            "requests": int(ms.size),
            "mean_ms": round(float(ms.mean()), 3),
            "p50_ms": round(float(np.percentile(ms, 50)), 3),
            "p95_ms": round(float(np.percentile(ms, 95)), 3),
            "actions_per_s": round(self.actions / max(ms.sum() / 1000.0, 1e-9), 1),
            "chunk_length": int(values[np.argmax(counts)]),
        }


class ServerPolicy:
    """openpi's websocket client; reconnects after an error (the server may close the socket)."""

    def __init__(self, host: str, port: int, connect_timeout: float):
        import warnings

        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        # openpi_client opens its socket without a context manager; recent websockets warn about it
        warnings.filterwarnings("ignore", message=r"connect\(\) must be used as a context manager")

        self._make = lambda: WebsocketClientPolicy(host, port)
        deadline = time.monotonic() + connect_timeout
        while True:
            try:
                self._client = self._make()
                break
            except OSError as exc:  # refused / unreachable: the server may still be starting
                if time.monotonic() > deadline:
                    raise SystemExit(f"cannot connect to ws://{host}:{port}: {exc}") from exc
                time.sleep(0.5)
        self.metadata = self._client.get_server_metadata()

    def infer(self, element: dict) -> dict:
        if self._client is None:
            self._client = self._make()
        return self._client.infer(element)

    def reset(self):
        if self._client is not None:
            self._client.reset()

    def drop_connection(self):
        try:
            self._client._ws.close()  # openpi_client keeps the socket here
        except Exception:
            pass
        self._client = None


# ---------------------------------------------------------------------------------------------
# evaluation loop


def run_trial(env, policy, init_state, seed, prompt, args, max_steps, latency, frames, record):
    """One episode; keeps record["steps"] current so a trial that raises still reports its progress."""
    record["steps"] = 0
    every = frames is not None or args.render == "every"
    env.seed(seed)
    env.reset()
    set_cameras(env, True)
    obs = env.set_init_state(init_state)
    policy.reset()
    # set_init_state() samples the cameras out of phase; one enabled step (which renders nothing
    # anyway) brings their sampling clock back in phase before any toggling.
    first = True
    for i in range(args.num_steps_wait):
        set_cameras(env, every or first or i == args.num_steps_wait - 1)
        obs, _, _, _ = env.step(libero_env.NOOP_ACTION)
        first = False
    if frames is not None:
        frames.append(upright_frame(obs))
    queue, steps, done = [], 0, False
    while steps < max_steps and not done:
        if not queue:
            element = make_element(obs, prompt, args.send_frames)
            start = time.perf_counter()
            reply = policy.infer(element)
            elapsed = time.perf_counter() - start
            chunk = action_chunk(reply)
            latency.add(elapsed, len(chunk))
            queue = list(chunk[: min(args.replan_steps, len(chunk))])
        set_cameras(env, every or first or len(queue) == 1)  # images are needed only to re-plan
        first = False
        obs, _, done, _ = env.step(queue.pop(0).tolist())
        steps += 1
        record["steps"] = steps
        if frames is not None:
            frames.append(upright_frame(obs))
    return bool(done), steps


def _jsonable(value):
    """Server metadata arrives through msgpack and may hold numpy values or bytes."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    return str(value)


def atomic_write_json(path: str, data) -> None:
    tmp = f"{path}.tmp.{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2, default=_jsonable)
        f.write("\n")
    os.replace(tmp, path)


def versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("hf-libero", "robosuite", "mujoco", "numpy", "openpi-client"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def frame_size(metadata) -> int | None:
    size = metadata.get("frame_size") if isinstance(metadata, dict) else None
    if isinstance(size, (list, tuple)) and size:
        size = size[0]
    try:
        return int(size) if size else None
    except (TypeError, ValueError):
        return None


def main(argv=None) -> int:
    args = parse_args(argv)
    suites = [s.strip() for s in args.suites.split(",") if s.strip()]
    task_filter = [int(t) for t in args.tasks.split(",")] if args.tasks else None
    os.makedirs(args.out, exist_ok=True)
    if args.video != "none":
        os.makedirs(os.path.join(args.out, "videos"), exist_ok=True)

    server = ServerPolicy(args.host, args.port, args.connect_timeout) if args.policy == "server" else None
    metadata = server.metadata if server else {"policy": "scripted_pick_place"}
    resolution = args.resolution or frame_size(metadata) or 256
    seeds = [args.seed + j for j in range(args.trials)]
    latency = Latency()
    result = {
        "config": {
            "policy": args.policy, "host": args.host, "port": args.port, "suites": suites,
            "tasks": {}, "trials": args.trials, "max_steps": {}, "seeds": seeds,
            "num_steps_wait": args.num_steps_wait, "replan_steps": args.replan_steps,
            "resolution": resolution, "send_frames": args.send_frames, "video": args.video, "render": args.render,
        },
        "versions": versions(),
        "server_metadata": metadata,
        "suites": {},
    }
    out_json = os.path.join(args.out, "success.json")
    total_ok = total_n = errors = 0
    for suite_name in suites:
        suite = libero_env.get_suite(suite_name)
        task_ids = task_filter if task_filter is not None else list(range(suite.n_tasks))
        for t in task_ids:
            if not 0 <= t < suite.n_tasks:
                raise SystemExit(f"{suite_name} has tasks 0..{suite.n_tasks - 1}, not {t}")
        max_steps = args.max_steps or libero_env.MAX_STEPS.get(suite_name, 400)
        result["config"]["tasks"][suite_name] = task_ids
        result["config"]["max_steps"][suite_name] = max_steps
        entry = {"success_rate": 0.0, "successes": 0, "trials": 0, "tasks": []}
        result["suites"][suite_name] = entry
        for task_id in task_ids:
            env, prompt, init_states = libero_env.make_env(suite, task_id, resolution)
            if server is not None:
                policy = server
            else:
                from scripted_policy import ScriptedPickPlace

                policy = ScriptedPickPlace(env)
            trials = []
            for j, seed in enumerate(seeds):
                k = j % len(init_states)
                frames = [] if args.video != "none" else None
                record = {"trial": j, "seed": seed, "init_state": k, "success": False, "steps": 0}
                start = time.perf_counter()
                try:
                    ok, steps = run_trial(env, policy, init_states[k], seed, prompt, args, max_steps,
                                          latency, frames, record)
                    record.update(success=ok, steps=steps)
                except Exception as exc:  # a failed trial must not end the evaluation
                    errors += 1
                    record.update(success=False, error=f"{type(exc).__name__}: {exc}")
                    print(f"  trial {j} error: {record['error']}", file=sys.stderr)
                    traceback.print_exc(limit=3, file=sys.stderr)
                    if server is not None:
                        server.drop_connection()
                record["seconds"] = round(time.perf_counter() - start, 2)
                if frames:
                    name = f"{suite_name}_{task_id}_{j}.{args.video}"
                    try:
                        write_video(os.path.join(args.out, "videos", name), frames)
                    except Exception as exc:
                        print(f"  video {name} not written: {exc}", file=sys.stderr)
                trials.append(record)
            env.close()
            succ = sum(r["success"] for r in trials)
            entry["tasks"].append({"task_id": task_id, "instruction": prompt,
                                   "success_rate": succ / len(trials), "trials": trials})
            entry["successes"] += succ
            entry["trials"] += len(trials)
            entry["success_rate"] = entry["successes"] / entry["trials"]
            total_ok, total_n = total_ok + succ, total_n + len(trials)
            done_steps = [r["steps"] for r in trials if r["success"]]
            mean_steps = f"{np.mean(done_steps):.0f}" if done_steps else "-"
            print(f"{suite_name} task {task_id}: {succ}/{len(trials)} ({100.0 * succ / len(trials):.1f}%) "
                  f"mean steps to success {mean_steps} | {prompt}", flush=True)
            result["success_rate"] = total_ok / total_n
            result["successes"], result["trials"], result["errors"] = total_ok, total_n, errors
            result["latency"] = latency.summary()
            atomic_write_json(out_json, result)
    lat = result["latency"]
    print(f"overall: {total_ok}/{total_n} ({100.0 * total_ok / max(total_n, 1):.1f}%), errors {errors}, "
          f"infer p50 {lat['p50_ms']} ms p95 {lat['p95_ms']} ms over {lat['requests']} requests -> {out_json}")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())

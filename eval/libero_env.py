"""Runtime glue for running the LIBERO simulator from the torch-free venv that eval/install.sh builds.

Call `prepare_runtime()` before anything imports `libero`:

* points LIBERO at the config that install.sh wrote into the venv (`$VENV/libero-config/config.yaml`),
  so the first import never prompts and never reads a stale `~/.libero` left by another install;
* selects headless EGL rendering (Mesa's software rasteriser when there is no GPU);
* registers a tiny stand-in for `torch` when torch is not installed.  `libero.libero.benchmark` imports
  torch only to call `torch.load` on the fixed initial-state files, which are torch zip archives whose
  `data.pkl` holds a plain numpy array, so unpickling that member is all that is needed.
"""

from __future__ import annotations

import importlib.util
import os
import pickle
import sys
import types
import zipfile

import numpy as np

# Standard LIBERO step budgets (openpi's LIBERO example uses the same numbers).
MAX_STEPS = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
NOOP_ACTION = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]


def _load_torch_zip(path, *args, **kwargs):
    """Read a file written by torch.save that contains only numpy / builtin objects."""
    del args, kwargs
    with zipfile.ZipFile(path) as archive:
        members = [n for n in archive.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
        if not members:
            raise ValueError(f"{path}: not a torch zip archive (no data.pkl)")
        return pickle.loads(archive.read(members[0]))


def prepare_runtime() -> None:
    config_dir = os.path.join(sys.prefix, "libero-config")
    if os.path.isfile(os.path.join(config_dir, "config.yaml")):
        os.environ.setdefault("LIBERO_CONFIG_PATH", config_dir)
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    if "torch" not in sys.modules and importlib.util.find_spec("torch") is None:
        shim = types.ModuleType("torch")
        shim.load = _load_torch_zip
        shim.__deltavla_shim__ = True
        sys.modules["torch"] = shim


def get_suite(name: str):
    from libero.libero import benchmark

    suites = benchmark.get_benchmark_dict()
    if name not in suites:
        raise SystemExit(f"unknown suite {name!r}; known: {', '.join(sorted(suites))}")
    return suites[name]()


def make_env(suite, task_id: int, resolution: int):
    """Build the off-screen env of one task; returns (env, instruction, init_states)."""
    from libero.libero import get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    task = suite.get_task(task_id)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    env = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=resolution, camera_widths=resolution)
    return env, task.language, suite.get_task_init_states(task_id)


def quat_xyzw_to_axis_angle(quat) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> axis * angle with angle = 2 acos(w) in [0, 2 pi].

    The sign of q is deliberately NOT normalised: this is the convention of the LIBERO training data
    (robosuite's transform utils), where the top-down gripper sits near angle = pi and w changes sign
    while the arm moves; flipping q to w >= 0 would make the state jump between +pi and -pi axes.
    """
    q = np.asarray(quat, dtype=np.float64)
    q = q / max(np.linalg.norm(q), 1e-12)
    w = float(np.clip(q[3], -1.0, 1.0))
    sin_half = np.sqrt(1.0 - w * w)
    if sin_half < 1e-8:
        return np.zeros(3)
    return q[:3] / sin_half * (2.0 * np.arccos(w))


def robot_state(obs) -> np.ndarray:
    """The 8-d proprio vector openpi's LIBERO models use: eef pos, eef axis-angle, gripper qpos."""
    return np.concatenate(
        [
            np.asarray(obs["robot0_eef_pos"], dtype=np.float64),
            quat_xyzw_to_axis_angle(obs["robot0_eef_quat"]),
            np.asarray(obs["robot0_gripper_qpos"], dtype=np.float64),
        ]
    ).astype(np.float32)

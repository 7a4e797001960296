"""Drives a `train serve` server with openpi's own client (the `openpi-client` package from PyPI, not a
copy of it): the metadata sent on connecting, one seeded observation (its arrays and the reply written
to OUT as raw little-endian files for the Rust side to replay through Policy::act), every kind of bad
request, and the good request again on the same connection and on a new one.

Usage: openpi_client_check.py PORT OUT_DIR PROMPT
"""

import json
import os
import sys

import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy


def main() -> None:
    port, out, prompt = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    client = WebsocketClientPolicy("127.0.0.1", port)
    metadata = client.get_server_metadata()
    height, width = metadata["frame_size"]
    rng = np.random.default_rng(20261217)
    good = {
        "observation/image": rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(metadata["state_dim"]).astype(np.float32),
        "prompt": prompt,
    }
    reply = client.infer(good)
    actions = reply["actions"]
    os.makedirs(out, exist_ok=True)
    for name, array in [
        ("image", good["observation/image"]),
        ("wrist_image", good["observation/wrist_image"]),
        ("state", good["observation/state"]),
        ("actions", np.asarray(actions, dtype="<f4")),
    ]:
        with open(os.path.join(out, f"{name}.bin"), "wb") as f:
            f.write(np.ascontiguousarray(array).tobytes())

    def without(key):
        return {k: v for k, v in good.items() if k != key}

    state = good["observation/state"]
    bad = {
        "nan_state": dict(good, **{"observation/state": np.full_like(state, np.nan)}),
        "short_state": dict(good, **{"observation/state": state[:-1]}),
        "missing_prompt": without("prompt"),
        "empty_prompt": dict(good, prompt="  "),
        "missing_image": without("observation/image"),
        "flat_image": dict(good, **{"observation/image": good["observation/image"][..., 0]}),
        "float_image": dict(good, **{"observation/image": good["observation/image"].astype(np.float32)}),
        "missing_wrist_image": without("observation/wrist_image"),
        "missing_state": without("observation/state"),
    }
    errors = {}
    for name, observation in bad.items():
        try:
            client.infer(observation)
            errors[name] = None
        except RuntimeError as error:
            errors[name] = str(error)
    again = client.infer(good)["actions"]
    fresh = WebsocketClientPolicy("127.0.0.1", port).infer(good)["actions"]
    result = {
        "metadata": metadata,
        "shape": list(actions.shape),
        "dtype": actions.dtype.str,
        "finite": bool(np.isfinite(actions).all()),
        "server_timing": reply.get("server_timing"),
        "errors": errors,
        "same_after_errors": bool(np.array_equal(actions, again)),
        "same_on_a_new_connection": bool(np.array_equal(actions, fresh)),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()

"""Checks a merged LoRA checkpoint directory against its base directory and PEFT-layout adapters, with
numpy as the independent arithmetic: every adapted weight must be (W + lora_alpha/r * B @ A) in float32,
then rounded to the base tensor's dtype (ml_dtypes' bfloat16 rounds to nearest even); every other tensor,
and every tensor's dtype and shape, must equal the base's. A float32 sum taken in another order may land
on the other side of a bf16 rounding boundary, so adapted bf16 values may differ by one bf16 step.

usage: check_lora_merge.py BASE_DIR ADAPTER_DIR MERGED_DIR
Prints a JSON object {"adapted": n, "unchanged": m, "max_steps": k} or exits non-zero naming the tensor.
"""
import json
import os
import sys

import ml_dtypes
import numpy as np
from safetensors.numpy import load_file


def load_dir(d):
    with open(os.path.join(d, "model.safetensors.index.json")) as f:
        index = json.load(f)
    out = {}
    for shard in sorted(set(index["weight_map"].values())):
        out.update(load_file(os.path.join(d, shard)))
    return index, out


def main(base_dir, adapter_dir, merged_dir):
    base_index, base = load_dir(base_dir)
    merged_index, merged = load_dir(merged_dir)
    if base_index != merged_index:
        sys.exit("the merged index differs from the base index")
    with open(os.path.join(adapter_dir, "adapter_config.json")) as f:
        config = json.load(f)
    scale = config["lora_alpha"] / config["r"]
    adapters = load_file(os.path.join(adapter_dir, "adapter_model.safetensors"))
    adapted = unchanged = max_steps = 0
    for key, w in base.items():
        m = merged[key]
        if m.dtype != w.dtype or m.shape != w.shape:
            sys.exit(f"{key}: dtype/shape {m.dtype}{m.shape} differ from the base's {w.dtype}{w.shape}")
        layer = key[: -len(".weight")] if key.endswith(".weight") else None
        a = adapters.get(f"base_model.model.{layer}.lora_A.weight")
        b = adapters.get(f"base_model.model.{layer}.lora_B.weight")
        if a is None:
            if m.tobytes() != w.tobytes():
                sys.exit(f"{key}: not adapted but its bytes changed")
            unchanged += 1
            continue
        expected = (w.astype(np.float32) + np.float32(scale) * (b @ a)).astype(w.dtype)
        if w.dtype == np.float32:
            if not np.allclose(m, expected, rtol=1e-5, atol=1e-6):
                sys.exit(f"{key}: merged float32 values differ")
        else:
            # distance in representable steps of the stored dtype
            bits = lambda x: x.view(np.uint16).astype(np.int64)
            steps = np.abs(bits(m) - bits(expected))
            max_steps = max(max_steps, int(steps.max()))
            if steps.max() > 1:
                sys.exit(f"{key}: merged values are {steps.max()} steps away from numpy's")
        adapted += 1
    print(json.dumps({"adapted": adapted, "unchanged": unchanged, "max_steps": max_steps}))


if __name__ == "__main__":
    main(*sys.argv[1:4])

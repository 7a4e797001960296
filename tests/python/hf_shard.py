"""Writes a safetensors state dict as a Hugging Face sharded checkpoint directory, the layout
`save_pretrained(max_shard_size=...)` produces: model-0000i-of-0000N.safetensors shards (keys in sorted
order, split by accumulated size) and model.safetensors.index.json ({"metadata": {"total_size"},
"weight_map": key -> shard}). Tensors are written by the safetensors library itself, in float32 or in
bfloat16 (ml_dtypes' round-to-nearest-even conversion), as openvla/openvla-7b stores them.

usage: hf_shard.py SRC.safetensors OUT_DIR --shards N --dtype {f32,bf16}
"""

import argparse
import json
import os

import ml_dtypes
import numpy as np
from safetensors.numpy import load_file, save_file


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("src")
    parser.add_argument("out")
    parser.add_argument("--shards", type=int, default=3)
    parser.add_argument("--dtype", choices=["f32", "bf16"], default="bf16")
    args = parser.parse_args()

    tensors = load_file(args.src)
    if args.dtype == "bf16":
        tensors = {k: v.astype(ml_dtypes.bfloat16) for k, v in tensors.items()}
    keys = sorted(tensors)
    total = sum(tensors[k].nbytes for k in keys)
    per_shard = total / args.shards
    groups = [[] for _ in range(args.shards)]
    acc = 0
    for k in keys:
        index = min(int(acc // per_shard), args.shards - 1)
        groups[index].append(k)
        acc += tensors[k].nbytes
    groups = [g for g in groups if g]
    os.makedirs(args.out, exist_ok=True)
    weight_map = {}
    for i, group in enumerate(groups):
        name = f"model-{i + 1:05d}-of-{len(groups):05d}.safetensors"
        save_file({k: np.ascontiguousarray(tensors[k]) for k in group},
                  os.path.join(args.out, name), metadata={"format": "pt"})
        for k in group:
            weight_map[k] = name
    with open(os.path.join(args.out, "model.safetensors.index.json"), "w") as f:
        json.dump({"metadata": {"total_size": total}, "weight_map": weight_map}, f, indent=2)


if __name__ == "__main__":
    main()

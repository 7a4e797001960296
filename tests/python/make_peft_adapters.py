"""Writes LoRA adapters in PEFT's on-disk layout for every linear layer of a Hugging Face checkpoint
directory, as `peft` with target_modules="all-linear" would save them after training: adapter_model.safetensors
with float32 base_model.model.<layer>.lora_A.weight [r, in] (N(0, 1/r)) and .lora_B.weight [out, r]
(non-zero, N(0, 0.02^2), as after some steps), and adapter_config.json. Every 2-D `*.weight` is a linear
layer except the token embedding and the output layer (PEFT's all-linear leaves the output layer out).

usage: make_peft_adapters.py BASE_DIR OUT_DIR --rank R --alpha A --seed S
"""
import argparse
import json
import os

import ml_dtypes  # noqa: F401 (registers bfloat16 with numpy, for bf16 checkpoints)
import numpy as np
from safetensors.numpy import load_file, save_file


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("base")
    parser.add_argument("out")
    parser.add_argument("--rank", type=int, default=4)
    parser.add_argument("--alpha", type=float, default=8.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    with open(os.path.join(args.base, "model.safetensors.index.json")) as f:
        index = json.load(f)
    rng = np.random.default_rng(args.seed)
    adapters = {}
    for shard in sorted(set(index["weight_map"].values())):
        for key, w in sorted(load_file(os.path.join(args.base, shard)).items()):
            if w.ndim != 2 or not key.endswith(".weight"):
                continue
            if key.endswith("embed_tokens.weight") or key.endswith("lm_head.weight"):
                continue
            layer = key[: -len(".weight")]
            out_features, in_features = w.shape
            adapters[f"base_model.model.{layer}.lora_A.weight"] = rng.normal(
                0.0, 1.0 / args.rank, (args.rank, in_features)).astype(np.float32)
            adapters[f"base_model.model.{layer}.lora_B.weight"] = rng.normal(
                0.0, 0.02, (out_features, args.rank)).astype(np.float32)
    os.makedirs(args.out, exist_ok=True)
    save_file(adapters, os.path.join(args.out, "adapter_model.safetensors"))
    with open(os.path.join(args.out, "adapter_config.json"), "w") as f:
        json.dump({"peft_type": "LORA", "r": args.rank, "lora_alpha": args.alpha,
                   "target_modules": "all-linear", "init_lora_weights": "gaussian",
                   "bias": "none", "lora_dropout": 0.0}, f, indent=2)
    print(len(adapters) // 2)


if __name__ == "__main__":
    main()

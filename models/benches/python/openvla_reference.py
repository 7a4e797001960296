"""OpenVLA's own model class (prismatic/extern/hf/modeling_prismatic.py from a clone of openvla/openvla,
unmodified, with the timm and transformers versions OpenVLA pins) at the reduced sizes the `openvla`
bench gives, timed for forward + backward (every parameter trainable, loss = mean(logits²)).

usage: OPENVLA_REPO=~/ref/openvla python3 openvla_reference.py CONFIG_JSON THREADS STEPS
Prints "<tokens per second> <peak resident KiB>".
"""
import json
import os
import resource
import sys
import time
import types


def main(config_json, threads, steps):
    import timm
    import torch

    cfg = json.loads(config_json)
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    hf = os.path.join(os.environ["OPENVLA_REPO"], "prismatic", "extern", "hf")
    package = types.ModuleType("prismatic_hf")
    package.__path__ = [hf]
    sys.modules["prismatic_hf"] = package
    from prismatic_hf import modeling_prismatic
    from prismatic_hf.configuration_prismatic import OpenVLAConfig

    # timm builds each id at the bench's reduced width and depth; everything else is timm's own.
    sizes = {v["timm_id"]: v for v in (cfg["featurizer"], cfg["fused_featurizer"])}
    create = timm.create_model

    def reduced(name, **kwargs):
        s = sizes[name]
        return create(name, embed_dim=s["dim"], depth=s["depth"], num_heads=s["heads"], **kwargs)

    modeling_prismatic.timm.create_model = reduced
    llm = cfg["llm"]
    config = OpenVLAConfig(
        vision_backbone_id="dinosiglip-vit-so-224px",
        llm_backbone_id="llama2-7b-pure",
        arch_specifier="no-align+fused-gelu-mlp",
        text_config={
            "model_type": "llama", "vocab_size": llm["vocab"], "hidden_size": llm["hidden"],
            "intermediate_size": llm["intermediate"], "num_hidden_layers": llm["layers"],
            "num_attention_heads": llm["heads"], "num_key_value_heads": llm["heads"],
            "rms_norm_eps": 1e-5, "pad_token_id": llm["vocab"] - 1,
        },
    )
    config.image_sizes = [cfg["img"], cfg["img"]]
    config.text_config._attn_implementation = "sdpa"
    model = modeling_prismatic.OpenVLAForActionPrediction(config).float().train()
    b, s = cfg["batch"], cfg["text_tokens"]
    pixels = torch.randn(b, 6, cfg["img"], cfg["img"])
    ids = torch.randint(2, llm["vocab"] - 1, (b, s))
    ids[:, 0] = 1

    def step():
        model.zero_grad(set_to_none=True)
        logits = model(input_ids=ids, pixel_values=pixels, use_cache=False).logits
        logits.pow(2).mean().backward()
        return logits.shape[1]

    seq = step()  # warm-up
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    times.sort()
    median = times[len(times) // 2]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(f"{b * seq / median} {peak}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
